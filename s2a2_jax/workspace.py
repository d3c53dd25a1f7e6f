"""Run folders: where a run lives, its saved config, its checkpoints, and loading a trained run.

A run lives in ``<out_dir>/<run name>/``: ``run_config.json`` (the resolved
:class:`~s2a2_jax.config.RunConfig`, written when training starts), ``checkpoints/<step>/``,
``metrics.jsonl``, ``tb/``, ``eval.json``, ``summary.json``, ``analyze.json``, the plots, the
video and ``export/``. Its dataset lives in ``<data_dir>/<task>_<size>px`` (see
``s2a2_jax.data.dataset_dir``). The stages after training (:data:`~s2a2_jax.config.AFTER_TRAIN`)
rebuild the run from ``run_config.json``, never from the command line alone
(:func:`resolve_stage`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

from s2a2_jax.config import AFTER_TRAIN, RunConfig
from s2a2_jax.config_groups import AudioSettings, frontend_config, resolve_audio

#: The run's saved config, inside its folder.
RUN_CONFIG = "run_config.json"


@functools.cache
def console():
    """The ``rich`` console every stage prints to."""
    from rich.console import Console

    return Console()


def write_json(path: Path, obj: Any) -> None:
    """Writes ``obj`` as JSON to ``path`` atomically (a temporary file renamed into place)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    os.replace(tmp, path)


def run_dir(cfg: RunConfig) -> Path:
    """The run's folder, ``<out_dir>/<run name>``."""
    return Path(cfg.out_dir) / cfg.name


def checkpoint_dir(cfg: RunConfig) -> Path:
    """The run's checkpoint folder."""
    return run_dir(cfg) / "checkpoints"


def latest_step(ckpt_dir: Path) -> int | None:
    """The step of the newest checkpoint in ``ckpt_dir``, or None when it holds none."""
    if not ckpt_dir.is_dir():
        return None
    steps = [int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit()]
    return max(steps) if steps else None


def save_run_config(cfg: RunConfig) -> Path:
    """Writes the resolved ``cfg`` into its run folder; returns the file."""
    out = run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / RUN_CONFIG, cfg.to_dict())
    return out / RUN_CONFIG


def load_run_config(out: Path) -> RunConfig:
    """The config saved in the run folder ``out``.

    Raises:
        FileNotFoundError: ``out`` holds no ``run_config.json`` (the run was never trained).
    """
    path = Path(out) / RUN_CONFIG
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found: {out} is not a trained run (train it with --stage train, or "
            "name an existing run with --run-name and --out-dir)"
        )
    return RunConfig.from_dict(json.loads(path.read_text()))


def resolve_stage(cfg: RunConfig) -> RunConfig:
    """The resolved config a stage runs with.

    ``collect``, ``train`` and ``all`` resolve the command line (:meth:`RunConfig.resolve`); the
    stages after training take the run's saved config with the command line's safe fields
    (:meth:`RunConfig.with_saved`).

    Raises:
        FileNotFoundError: a stage after training on a run that has no saved config.
        ValueError: a flag that contradicts the saved config (names both values).
    """
    if cfg.stage in ("table", "sweep"):
        cfg.resolve()  # every cell shares these flags: fail now on a bad combination
        return cfg
    if cfg.stage not in AFTER_TRAIN:
        return cfg.resolve()
    return cfg.with_saved(load_run_config(run_dir(cfg)))


def default_audio() -> Any:
    """The resolved audio settings nobody changed (the pipeline's own defaults)."""
    return resolve_audio(AudioSettings())


def dataset_root(cfg: RunConfig) -> Path:
    """The run's dataset folder: ``s2a2_jax.data.dataset_dir``, with a suffix naming a hash of
    the audio settings when they are not the defaults and one naming the audio update rate
    when it is not 10 Hz (such a dataset holds other features, ``s2a2_jax.featurize``)."""
    root = default_dataset_root(cfg)
    suffix = ""
    if cfg.audio != default_audio():
        blob = json.dumps(dataclasses.asdict(cfg.audio), sort_keys=True).encode()
        suffix += f"_audio{hashlib.sha1(blob).hexdigest()[:8]}"
    if cfg.audio_rate_hz not in (None, DEFAULT_AUDIO_RATE_HZ):
        suffix += f"_{cfg.audio_rate_hz}hz"
    return root.with_name(root.name + suffix)


#: The audio update rate of the default dataset (the paper's 10 Hz).
DEFAULT_AUDIO_RATE_HZ = 10


def default_dataset_root(cfg: RunConfig) -> Path:
    """The folder of the dataset collected with the default audio settings and rate: the
    source a dataset of other audio settings is re-featurized from (named after the action
    noise of its collection, ``RunConfig.action_noise``, when there is one)."""
    from s2a2_jax import data

    root = data.dataset_dir(cfg.data_dir, cfg.task, cfg.image_size)
    from envs.action_noise import suffix

    # Demonstrations collected with action noise are other episodes.
    return root.with_name(root.name + suffix(cfg.action_noise))


def _dataset_preroll(cfg: RunConfig) -> bool:
    """The audio pre-roll of the run's dataset when it exists (the policy is evaluated with the
    features it was trained on), else the current default (on)."""
    from s2a2_jax.collect import dataset_preroll
    from s2a2_jax.data.schema import META_FILE, read_meta

    path = dataset_root(cfg) / META_FILE
    return dataset_preroll(read_meta(path)) if path.is_file() else True


def make_pipeline(cfg: RunConfig):
    """The task's environment inside the observation pipeline at the run's resolution, with
    the run's arrays, room and front-end (the pipeline's defaults when they are unchanged)."""
    import envs
    from s2a2_jax.pipeline import ObsConfig, Pipeline

    env = envs.make(cfg.task, **cfg.env_overrides)
    obs = ObsConfig(
        image_size=cfg.image_size,
        audio_rate_hz=cfg.audio_rate_hz,
        audio_preroll=_dataset_preroll(cfg),
    )
    if cfg.audio == default_audio():
        return Pipeline(env, obs_config=obs)
    from audio import arrays
    from audio import room as room_lib
    from envs import scene

    fe = frontend_config(cfg.audio, cfg.image_size)
    geometry = arrays.sim_layout(
        center_xy=scene.WORKSPACE_CENTER_XY_M, z=scene.TABLE_Z_M, n_arrays=cfg.audio.n_arrays
    )
    room = room_lib.ShoeBox(
        size_m=scene.ROOM_SIZE_M,
        absorption=cfg.audio.absorption,
        max_order=cfg.audio.max_order,
        fs=fe.fs_hz,
    )
    return Pipeline(env, audio_config=fe, geometry=geometry, obs_config=obs, room=room)


class TrainedRun(NamedTuple):
    """A trained run: its resolved config, latest checkpoint and policy config.

    Attributes:
        cfg: the run's config.
        checkpoint: the latest checkpoint (``s2a2_jax.train.Checkpoint``).
        policy_config: the policy config stored with the checkpoint (with its statistics).
    """

    cfg: RunConfig
    checkpoint: Any
    policy_config: Any

    @property
    def n_seeds(self) -> int:
        """Seeds trained together in this checkpoint."""
        seeds = getattr(self.checkpoint, "seeds", None)
        return 1 if seeds is None else len(seeds)

    def model(self, seed_index: int = 0):
        """The NNX model of seed ``seed_index``."""
        from s2a2_jax.train import restore_model

        return restore_model(self.checkpoint, seed_index=seed_index, cfg=self.policy_config)


def load_trained(cfg: RunConfig) -> TrainedRun:
    """The latest checkpoint of the run of ``cfg``, with its policy config.

    Raises:
        FileNotFoundError: the run has no checkpoint.
        ValueError: the checkpoint holds another policy than ``cfg.policy``.
    """
    from s2a2_jax.train import config_from_dict, load_checkpoint

    ckpt = load_checkpoint(checkpoint_dir(cfg))
    stored = ckpt.config.get("policy")
    if stored is not None and stored != cfg.policy:
        raise ValueError(
            f"{checkpoint_dir(cfg)} holds a {stored!r} checkpoint but the run's config names "
            f"policy {cfg.policy!r}"
        )
    pcfg = config_from_dict(ckpt.config)
    if pcfg.norm_stats is None and getattr(ckpt, "norm_stats", None) is not None:
        pcfg = pcfg.with_norm_stats(ckpt.norm_stats)
    return TrainedRun(cfg, ckpt, with_execution(cfg, pcfg))


#: Policy config fields that only decide how a trained policy is executed (not its weights).
EXECUTION_FIELDS = ("temporal_ensemble_coeff", "n_action_steps")


def execution(pcfg) -> dict[str, Any]:
    """The execution rule of a policy config (the :data:`EXECUTION_FIELDS` it has)."""
    return {f: getattr(pcfg, f) for f in EXECUTION_FIELDS if hasattr(pcfg, f)}


def with_execution(cfg: RunConfig, pcfg):
    """``pcfg`` (a checkpoint's policy config) executed as the run config ``cfg`` asks: its
    :data:`EXECUTION_FIELDS` (``--model.temporal-ensemble-coeff``, ``--model.n-action-steps``)
    replace the checkpoint's, so a trained policy is evaluated under another execution rule
    without retraining (a note names both)."""
    want = execution(cfg.policy_config())
    have = execution(pcfg)
    changes = {k: v for k, v in want.items() if k in have and have[k] != v}
    if not changes:
        return pcfg
    console().print(
        f"[yellow]execution[/]: {changes} (the checkpoint was trained with "
        f"{ {k: have[k] for k in changes} })"
    )
    return dataclasses.replace(pcfg, **changes)
