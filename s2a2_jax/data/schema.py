"""The dataset format's vocabulary: its name and version, the stored fields, the folder layout and
the checks of a ``dataset.json`` record. Standard library only (a leaf every data module imports).

On-disk format (one folder per task and resolution, ``<data_dir>/<task>_<size>px``)::

    dataset.json            format, version, task, resolution, field specs, per-episode records
                            (seed, length, sound id, source positions, success), failed count
    stats.npz               normalization statistics (mean/std/min/max of state, actions and,
                            per channel, rgb, spatial map, spectrogram), computed once after
                            collection, in the layout of ``policies.base.NormStats.from_dict``
    episodes/000017/        one folder per stored (successful) episode, written under a temporary
                            name and renamed into place, so a killed run never leaves a partial one
        state.npy           float32 (T, 9)          memory-mapped on load
        action.npy          float32 (T, 9)          memory-mapped on load
        source_pos.npy      float32 (T, 3)
        source_active.npy   bool (T,)
        rgb.chk             uint8 (T, 2, H, W, 3)   chunked: one zlib-compressed frame per chunk
        spatial_map.chk     uint8 (T, H, W, N)      map quantized per frame and channel to 0..255
                                                    between that frame's min and max
        spatial_map_range.npy  float32 (T, N, 2)    the (min, max) of each frame and channel
        spectrogram.chk     uint8 (T, H, W)         quantized likewise, per frame
        spectrogram_range.npy  float32 (T, 2)

The acoustic features keep their own units: the simulation map (log-DOA scores normalized by
their sum over 360 azimuths, times the 1 / (d + 10 m) attenuation) peaks near 0.003, so a fixed
[0, 1] -> 0..255 scale would store it as zeros. Loading returns ``min + q / 255 * (max - min)``,
the values the live pipeline feeds a policy in closed-loop evaluation, to within 1/510 of each
frame's range.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

FORMAT = "s2a2-dataset"
VERSION = 2
#: Fields stored per step, their dtype, and whether they use the chunked codec.
STEP_FIELDS = {
    "state": ("float32", False),
    "action": ("float32", False),
    "source_pos": ("float32", False),
    "source_active": ("bool", False),
    "rgb": ("uint8", True),
    "spatial_map": ("uint8", True),
    "spatial_map_range": ("float32", False),
    "spectrogram": ("uint8", True),
    "spectrogram_range": ("float32", False),
}
#: Quantized feature fields and the field holding each one's per-frame (min, max).
RANGE_OF = {"spatial_map": "spatial_map_range", "spectrogram": "spectrogram_range"}
#: Observation keys of the policy contract and the stored field each comes from.
OBS_KEYS = ("rgb", "spatial_map", "spectrogram", "state")
#: The dataset's record, in the dataset folder.
META_FILE = "dataset.json"
#: The normalization statistics, in the dataset folder.
STATS_FILE = "stats.npz"
#: The folder of the episode folders, in the dataset folder.
EPISODES_DIR = "episodes"


class DatasetError(ValueError):
    """A dataset on disk is missing, corrupted, truncated or of another task / resolution."""


def has_channels(name: str) -> bool:
    """Whether the quantized feature ``name`` (a key of :data:`RANGE_OF`) has a channel axis
    last, so its ranges are per frame and channel (``spatial_map``), not per frame only."""
    return name == "spatial_map"


def episode_name(index: int) -> str:
    """The folder name of stored episode ``index`` (``"000017"``)."""
    return f"{index:06d}"


def episode_dir(root: str | os.PathLike, index: int) -> Path:
    """The folder of stored episode ``index`` in the dataset folder ``root``."""
    return Path(root) / EPISODES_DIR / episode_name(index)


def read_meta(path: Path, hint: str = "") -> dict[str, Any]:
    """The parsed ``dataset.json`` at ``path`` (which must exist).

    Raises:
        DatasetError: the file is not valid JSON (``hint`` is appended to the message).
    """
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: corrupted ({e}){hint}") from None


def check_meta(
    meta: dict[str, Any], path: Path, task: str | None = None, image_size: int | None = None
) -> None:
    """Checks a ``dataset.json`` record for reading: format, version and, if given, the task and
    resolution (px) asked for.

    Raises:
        DatasetError: naming ``path``, the value found and the value expected.
    """
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{path}: not an S2A2 dataset (format {meta.get('format')})")
    if meta.get("version") != VERSION:
        raise DatasetError(f"{path}: format version {meta.get('version')}, expected {VERSION}")
    if task is not None and meta["task"] != task:
        raise DatasetError(f"{path}: dataset of task {meta['task']!r}, but task {task!r} was asked")
    if image_size is not None and meta["image_size"] != image_size:
        raise DatasetError(
            f"{path}: dataset at {meta['image_size']} px, but {image_size} px was "
            "asked (collect again at that size)"
        )


def check_settings(meta: dict[str, Any], path: Path, **want: Any) -> None:
    """Checks that an existing record has the settings ``want`` (record keys such as ``task``,
    ``image_size``, ``seed``, ``audio_rate_hz``) that a collection continuing it asks for.

    Raises:
        DatasetError: naming the first differing setting, both values and the way out.
    """
    for k, value in want.items():
        if meta.get(k) != value:
            raise DatasetError(
                f"{path}: existing dataset has {k}={meta.get(k)!r}, this collection asks "
                f"{value!r}; use another --data-dir or delete the folder"
            )


def new_meta(task: str, image_size: int, audio_rate_hz: int, seed: int) -> dict[str, Any]:
    """The record of a dataset that holds no episode yet (incomplete, no attempt made)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "task": task,
        "image_size": image_size,
        "audio_rate_hz": audio_rate_hz,
        "seed": seed,
        "fields": {k: v[0] for k, v in STEP_FIELDS.items()},
        "episodes": [],
        "n_attempts": 0,
        "n_failed": 0,
        "complete": False,
    }


def episode_record(
    index: int, length: int, seed: int, sound_id: int, source_pos_start: list, nbytes: int
) -> dict[str, Any]:
    """The record of one stored (successful) episode in ``dataset.json``.

    Args:
        index: the attempt that played it (also its folder, :func:`episode_name`).
        length: stored steps.
        seed: the collection's seed.
        sound_id: the source's sound.
        source_pos_start: the source's position (m) at the first step, ``[x, y, z]``.
        nbytes: bytes of its folder on disk.
    """
    return {
        "index": index,
        "length": length,
        "seed": seed,
        "attempt": index,
        "success": True,
        "sound_id": sound_id,
        "source_pos_start": source_pos_start,
        "bytes": nbytes,
    }
