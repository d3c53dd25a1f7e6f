"""Real (teleoperated) demonstrations into the dataset format, featurized as the robot runs.

Each episode (:class:`DemoEpisode`: camera frames, state, action, their timestamps and a
multichannel WAV of the rig) is written as a dataset episode (:mod:`s2a2_jax.data`) whose
acoustic features come from the front-end (the ``real`` preset by default) with the rig's
calibration (an ``audio.calibration`` setup file), at the 10 Hz hop schedule of
``audio.replay.FileSource``: the frame at time ``t`` (seconds after the WAV's first sample) gets
the features of the newest window ending at or before ``t`` (the first window for frames before
it), the NMF warm-started window to window, as the runner computes them on the robot. The
dataset's ``frontend`` record names that config and geometry, so a policy trained on it
(``train.py --stage train``) is exported with them. The source position is unknown for real
demonstrations: ``source_pos`` is stored as zeros and ``source_active`` as False.

:func:`read_lerobot_v3` reads a LeRobotDataset v3.0 folder with the repository's one LeRobot
reader (``s2a2_jax.lerobot_import.iter_lerobot``: ``meta/info.json``, ``meta/episodes``, the
``data/`` parquet files and the camera videos, every problem named by file and field) plus one
WAV per episode (``<wav_dir>/episode_<index:06d>.wav``, or the folder's own ``audio/`` WAVs);
it needs pyarrow and PyAV.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from s2a2_jax import frontend_record
from s2a2_jax.data import atomic_json, compute_stats, save_stats, write_episode
from s2a2_jax.data.format import file_digests, stats_digest
from s2a2_jax.data.schema import META_FILE, episode_record, new_meta


@dataclasses.dataclass
class DemoEpisode:
    """One teleoperated episode.

    Attributes:
        frames: (T, n_cams, H, W, 3) uint8 camera frames (the cameras in the policy's order).
        state: (T, d_state) float robot state.
        action: (T, d_action) float commanded action.
        timestamps_s: (T,) float seconds of each frame on the episode clock.
        wav: the episode's multichannel recording (the setup's channel layout).
        wav_start_s: time of the WAV's first sample on the episode clock.
    """

    frames: np.ndarray
    state: np.ndarray
    action: np.ndarray
    timestamps_s: np.ndarray
    wav: str | os.PathLike
    wav_start_s: float = 0.0


def _check_episode(ep: DemoEpisode, i: int) -> int:
    t = len(ep.timestamps_s)
    for name in ("frames", "state", "action"):
        if len(getattr(ep, name)) != t:
            raise ValueError(
                f"episode {i}: {name} has {len(getattr(ep, name))} steps, timestamps have {t}"
            )
    if t < 1:
        raise ValueError(f"episode {i}: no frames")
    if np.asarray(ep.frames).ndim != 5 or np.asarray(ep.frames).shape[-1] != 3:
        raise ValueError(
            f"episode {i}: frames have shape {np.shape(ep.frames)}, expected (T, n_cams, H, W, 3)"
        )
    ts = np.asarray(ep.timestamps_s, np.float64)
    if not np.all(np.isfinite(ts)) or np.any(np.diff(ts) < 0):
        raise ValueError(f"episode {i}: timestamps must be finite and non-decreasing")
    return t


def _resize(frames: np.ndarray, size: int) -> np.ndarray:
    """(T, C, H, W, 3) uint8 -> (T, C, size, size, 3) uint8 (bilinear)."""
    if frames.shape[2:4] == (size, size):
        return np.asarray(frames, np.uint8)
    import jax
    import jax.numpy as jnp

    t, c = frames.shape[:2]
    out = jax.image.resize(
        jnp.asarray(frames, jnp.float32), (t, c, size, size, 3), "bilinear", antialias=True
    )
    return np.asarray(jnp.clip(jnp.round(out), 0, 255), np.uint8)


def episode_features(ep: DemoEpisode, setup, config, audio_rate_hz: int = 10) -> dict:
    """The acoustic features of every frame of ``ep`` (see the module docstring).

    Args:
        ep: the episode.
        setup: the rig's ``audio.calibration.Setup``.
        config: the ``audio.frontend.AudioConfig``.
        audio_rate_hz: windows per second.

    Returns:
        ``{"spatial_map": (T, H, W, C), "spectrogram": (T, H, W)}`` float32, plus
        ``"window_index"`` (T,) int (0-based window each frame took) and ``"source_stats"``.
    """
    import jax

    from audio import frontend, replay

    src = replay.FileSource(ep.wav, setup, window_s=config.window_s, rate_hz=audio_rate_hz)
    src.check_config(config)
    fe = frontend.FrontEnd(config, setup.geometry)
    update = jax.jit(fe.update)
    state = fe.init(None)
    maps, specs = [], []
    with src:
        for window, _ in src:
            state, f = update(state, window)
            maps.append(np.asarray(f["spatial_map"]))
            specs.append(np.asarray(f["spectrogram"]))
    if not maps:
        raise ValueError(f"{ep.wav}: shorter than one hop ({src.hop} samples)")
    t_rel = np.asarray(ep.timestamps_s, np.float64) - float(ep.wav_start_s)
    # Window k (1-based) ends at k / rate s; the newest ending at or before t, at least the first.
    k = np.floor(t_rel * audio_rate_hz + 1e-9).astype(np.int64)
    idx = np.clip(k - 1, 0, len(maps) - 1)
    return {
        "spatial_map": np.stack(maps)[idx],
        "spectrogram": np.stack(specs)[idx],
        "window_index": idx,
        "source_stats": src.stats.as_dict(),
    }


def import_demos(
    episodes: Iterable[DemoEpisode],
    out_dir: str | os.PathLike,
    *,
    task: str,
    setup,
    image_size: int,
    config=None,
    audio_rate_hz: int = 10,
) -> Path:
    """Writes ``episodes`` as a dataset in ``out_dir`` (replaced if it exists).

    Args:
        episodes: the episodes (e.g. :func:`read_lerobot_v3`).
        out_dir: the dataset folder (e.g. ``s2a2_jax.data.dataset_dir(data_dir, task, size)``,
            where ``train.py --stage train --task <task> --image-size <size>`` reads it).
        task: the task name recorded.
        setup: the rig (``audio.calibration.Setup``, a setup file or a shipped setup's name).
        image_size: stored side (px) of cameras, maps and spectrograms.
        config: the ``audio.frontend.AudioConfig`` (default the ``real`` preset); its map and
            spectrogram sizes are set to ``image_size``.
        audio_rate_hz: acoustic update rate (the paper: 10).

    Returns:
        The dataset folder.

    Raises:
        ValueError: an inconsistent episode (named), a recording that does not match the setup.
    """
    import shutil

    from audio import calibration, frontend

    if not isinstance(setup, calibration.Setup):
        setup = calibration.load_setup(setup)
    config = frontend.AudioConfig.preset("real") if config is None else config
    config = dataclasses.replace(
        config,
        map_height=image_size,
        map_width=image_size,
        spec_height=image_size,
        spec_width=image_size,
    )
    if config.fs_hz != setup.fs_hz:
        raise ValueError(
            f"front-end at {config.fs_hz} Hz but setup {setup.name!r} at {setup.fs_hz}"
        )
    root = Path(out_dir)
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    record = frontend_record.make(config, setup.geometry, setup.name, "import_demos")
    meta = new_meta(task, image_size, audio_rate_hz, 0, frontend=record)
    meta["imported"] = {"setup": setup.to_dict(), "source_pos": "unknown (zeros)"}
    for i, ep in enumerate(episodes):
        t = _check_episode(ep, i)
        feats = episode_features(ep, setup, config, audio_rate_hz)
        steps = {
            "state": np.asarray(ep.state, np.float32),
            "action": np.asarray(ep.action, np.float32),
            "source_pos": np.zeros((t, 3), np.float32),
            "source_active": np.zeros((t,), bool),
            "rgb": _resize(np.asarray(ep.frames), image_size),
            "spatial_map": feats["spatial_map"],
            "spectrogram": feats["spectrogram"],
        }
        path = write_episode(root, i, steps)
        nbytes = int(sum(f.stat().st_size for f in path.iterdir()))
        rec = episode_record(i, t, 0, -1, [0.0, 0.0, 0.0], nbytes, file_digests(path))
        rec["audio_stats"] = feats["source_stats"]
        meta["episodes"].append(rec)
        meta["n_attempts"] = i + 1
        atomic_json(root / META_FILE, meta)
    if not meta["episodes"]:
        raise ValueError("no episode to import")
    save_stats(root, compute_stats(root, meta["episodes"]))
    meta["stats_digest"] = stats_digest(root, meta["episodes"])
    meta["complete"] = True
    atomic_json(root / META_FILE, meta)
    return root


def read_lerobot_v3(
    root: str | os.PathLike,
    wav_dir: str | os.PathLike | None,
    cameras: list[str],
    *,
    state_key: str = "observation.state",
    action_key: str = "action",
    fps: int | None = None,
) -> Iterator[DemoEpisode]:
    """The episodes of a LeRobotDataset v3.0 folder with one WAV per episode, one at a time.

    Args:
        root: the LeRobot folder (``meta/info.json``, ``meta/episodes/``, ``data/``,
            ``videos/``), read by ``s2a2_jax.lerobot_import.iter_lerobot``.
        wav_dir: folder of ``episode_<index:06d>.wav`` (the WAV starts at the episode's
            timestamp 0); None: each episode's WAV in the folder itself (``audio_path``, as
            ``s2a2_jax.lerobot_export`` writes them).
        cameras: the cameras in the policy's camera order, as ``observation.images.<name>``
            video keys or their names (``front``, ``side``).
        state_key, action_key: the per-frame features of state and action.
        fps: the frame rate the folder must have (None: any; the timestamps place the audio).

    Yields:
        :class:`DemoEpisode` per ``episode_index``, in that order.

    Raises:
        s2a2_jax.lerobot_layout.LeRobotFormatError: the folder is not a readable v3.0 dataset
            (naming the file and field).
        ValueError: an episode without a WAV (naming the path looked for).
    """
    from s2a2_jax import lerobot_import

    prefix = "observation.images."
    names = tuple(c[len(prefix) :] if c.startswith(prefix) else c for c in cameras)
    for ep in lerobot_import.iter_lerobot(
        root, cameras=names, fps=fps, state_key=state_key, action_key=action_key
    ):
        e = ep.episode_index
        wav = ep.wav_path if wav_dir is None else Path(wav_dir) / f"episode_{e:06d}.wav"
        if wav is None or not Path(wav).is_file():
            where = "the folder records none (pass wav_dir)" if wav is None else f"{wav} missing"
            raise ValueError(f"{root}: episode {e} has no WAV: {where}")
        yield DemoEpisode(
            frames=np.stack([ep.frames[c] for c in names], axis=1),
            state=ep.state,
            action=ep.action,
            timestamps_s=ep.timestamps,
            wav=wav,
        )
