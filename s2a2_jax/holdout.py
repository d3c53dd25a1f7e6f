"""The held-out demonstrations of a training run: which are held out (``split.json`` in the run
folder), the :class:`~s2a2_jax.train.validation.Validator` that measures the policy on them,
and the names of the action dimensions its per-dimension error is logged under.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from s2a2_jax import workspace
from s2a2_jax.config import RunConfig
from s2a2_jax.data import split as split_lib


def action_dim_names() -> tuple[str, ...]:
    """Names (with units) of the 9 action dimensions: 7 joint targets (rad), 2 fingers (m)."""
    from envs import scene

    return tuple(f"{n}_rad" for n in scene.ARM_JOINT_NAMES) + tuple(
        f"{n}_m" for n in scene.FINGER_JOINT_NAMES
    )


def setup(cfg: RunConfig, ds: Any, pcfg: Any, out: Path) -> tuple[Any, Any]:
    """``(split, validator or None)``: the run's held-out demonstrations (recorded in
    ``out/split.json``; a resumed run must find the same) and their :class:`Validator`.

    Raises:
        ValueError: ``--val-episodes`` leaves nothing to train on, or a resumed run's dataset
            now splits differently.
    """
    from s2a2_jax.train.validation import Validator

    split = split_lib.holdout(ds, cfg.val_episodes, cfg.seed)
    record = {"seed": cfg.seed, "val_episodes_asked": cfg.val_episodes, **split.record()}
    path = out / "split.json"
    if cfg.resume and path.is_file():
        keys = ("train_episode_indices", "val_episode_indices")
        old = json.loads(path.read_text())
        if [old.get(k) for k in keys] != [record[k] for k in keys]:
            raise ValueError(
                f"{path}: the run held out episodes {old.get('val_episode_indices')}, the dataset "
                f"now gives {record['val_episode_indices']} (it changed): --overwrite retrains"
            )
    workspace.write_json(path, record)
    if split.val is None:
        if cfg.val_episodes:
            workspace.console().print(
                f"[yellow]validation off[/]: {len(ds)} demonstrations (holding out needs at "
                f"least {split_lib.MIN_EPISODES_TO_HOLD_OUT})"
            )
        return split, None
    batches = split_lib.validation_batches(
        split.val,
        pcfg.obs_keys,
        split_lib.validation_batch_size(cfg.batch_size),
        pcfg.n_obs_steps,
        pcfg.horizon,
        exec_start=pcfg.exec_start,
        seed=cfg.seed,
    )
    names = action_dim_names() if pcfg.d_action == 9 else None
    return split, Validator(pcfg, batches, every=cfg.val_every, dim_names=names)


def summary(validator: Any) -> str:
    """One line: the held-out loss and action error (seed mean) at the first and last
    validation."""
    (s0, first), (s1, last) = validator.history[0], validator.history[-1]
    mae = np.asarray(last["action_mae"]).mean(0)
    names = validator.dim_names
    joints = [m for m, n in zip(mae, names, strict=True) if n.endswith("_rad")]
    text = (
        f"held-out loss {np.mean(first['loss']):.4g} (step {s0}) -> "
        f"{np.mean(last['loss']):.4g} (step {s1}); action MAE "
    )
    if len(joints) == 7:
        return text + f"joints {np.mean(joints):.4g} rad, fingers {1e3 * np.mean(mae[7:]):.3g} mm"
    return text + ", ".join(f"{n} {m:.3g}" for n, m in zip(names, mae, strict=True))
