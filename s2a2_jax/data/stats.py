"""Normalization statistics of a dataset: computed once after collection, stored as
``stats.npz`` beside ``dataset.json``, in the layout of ``policies.base.NormStats.from_dict``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from s2a2_jax.data.chunked import ChunkedArray, dequantize_frames
from s2a2_jax.data.schema import (
    OPTIONAL_FIELDS,
    RANGE_OF,
    STATS_FILE,
    DatasetError,
    episode_dir,
    has_channels,
)


def compute_stats(ds_root: Path, episodes: list[dict], max_image_samples: int = 256) -> dict:
    """Normalization statistics in the policies' layout (``policies.base.NormStats.from_dict``).

    ``state``, ``actions`` and the optional vectors (``schema.OPTIONAL_FIELDS``, where every
    episode stores them): mean/std/min/max per dimension over every stored step. ``rgb``
    (per colour channel, in [0, 1]), ``spatial_map`` (per array channel) and ``spectrogram`` (one
    scalar): the same over up to ``max_image_samples`` frames drawn evenly from all episodes
    (a fixed seed, so the same dataset gives the same statistics).

    Args:
        ds_root: the dataset folder.
        episodes: the episode records of ``dataset.json`` to include.
        max_image_samples: frames drawn in total for the image-like fields.

    Returns:
        ``{field: {"mean", "std", "min", "max"}}`` of float32 arrays, each (D,) (``(1,)`` for
        the spectrogram).
    """
    rng = np.random.default_rng(0)
    states, actions = [], []
    vectors: dict[str, list[np.ndarray]] = {k: [] for k in OPTIONAL_FIELDS}
    frames: dict[str, list[np.ndarray]] = {"rgb": [], "spatial_map": [], "spectrogram": []}
    per_ep = max(1, max_image_samples // max(1, len(episodes)))
    for ep in episodes:
        d = episode_dir(ds_root, ep["index"])
        states.append(np.load(d / "state.npy"))
        actions.append(np.load(d / "action.npy"))
        for name in OPTIONAL_FIELDS:
            if (d / f"{name}.npy").is_file():
                vectors[name].append(np.load(d / f"{name}.npy"))
        for name in frames:
            arr = ChunkedArray(d / f"{name}.chk")
            k = min(len(arr), per_ep)
            idx = np.sort(rng.choice(len(arr), size=k, replace=False))
            rows = arr.rows(idx)
            if name in RANGE_OF:
                rng_ = np.load(d / f"{RANGE_OF[name]}.npy")[idx]
                rows = dequantize_frames(rows, rng_, has_channels(name))
            else:
                rows = rows.astype(np.float32) / 255.0
            frames[name].append(rows)

    def block(x, channel_axes):
        x = np.asarray(x, np.float64)
        axes = tuple(range(x.ndim - channel_axes))
        return {
            "mean": np.atleast_1d(x.mean(axes)).astype(np.float32),
            "std": np.atleast_1d(x.std(axes)).astype(np.float32),
            "min": np.atleast_1d(x.min(axes)).astype(np.float32),
            "max": np.atleast_1d(x.max(axes)).astype(np.float32),
        }

    out = {
        "state": block(np.concatenate(states), 1),
        "actions": block(np.concatenate(actions), 1),
        "rgb": block(np.concatenate(frames["rgb"]), 1),
        "spatial_map": block(np.concatenate(frames["spatial_map"]), 1),
        "spectrogram": block(np.concatenate(frames["spectrogram"]), 0),
    }
    for name, v in vectors.items():  # the optional vectors, where every episode has them
        if v and len(v) == len(episodes):
            out[name] = block(np.concatenate(v), 1)
    return out


def save_stats(root: Path, stats: dict) -> None:
    """Writes :func:`compute_stats`' output to ``<root>/stats.npz`` atomically (temporary file,
    then rename)."""
    flat = {f"{k}/{s}": v for k, d in stats.items() for s, v in d.items()}
    tmp = root / "stats.tmp.npz"
    np.savez(tmp, **flat)
    os.replace(tmp, root / STATS_FILE)


def load_stats(root: Path) -> dict:
    """The statistics :func:`save_stats` wrote in the dataset folder ``root``.

    Raises:
        DatasetError: the file is missing (the collection did not finish) or unreadable.
    """
    p = Path(root) / STATS_FILE
    if not p.is_file():
        raise DatasetError(f"{p}: missing normalization statistics (collection did not finish)")
    try:
        with np.load(p) as z:
            out: dict[str, dict[str, np.ndarray]] = {}
            for k in z.files:
                a, b = k.split("/")
                out.setdefault(a, {})[b] = z[k]
    except (ValueError, OSError, KeyError) as e:
        raise DatasetError(f"{p}: unreadable ({e})") from None
    return out
