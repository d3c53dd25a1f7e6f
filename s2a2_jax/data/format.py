"""The dataset folder: atomic writes of records and episodes, and :class:`Dataset` for reading.

The layout and the fields are described in :mod:`s2a2_jax.data.schema`.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from s2a2_jax.data.chunked import ChunkedArray, dequantize_frames, quantize_frames, write_chunked
from s2a2_jax.data.schema import (
    EPISODES_DIR,
    META_FILE,
    RANGE_OF,
    STEP_FIELDS,
    DatasetError,
    check_meta,
    episode_dir,
    episode_name,
    has_channels,
    read_meta,
)
from s2a2_jax.data.stats import load_stats


def dataset_dir(data_dir: str | os.PathLike, task: str, image_size: int) -> Path:
    """The folder of the dataset for ``task`` at ``image_size`` px."""
    return Path(data_dir) / f"{task}_{image_size}px"


def atomic_json(path: Path, obj: dict) -> None:
    """Writes ``obj`` as JSON to ``path`` through a temporary file and a rename, so a reader
    never sees a partial file (numpy scalars and arrays are written as numbers and lists)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=_json_default))
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o)}")


def write_episode(root: Path, index: int, steps: dict[str, np.ndarray]) -> Path:
    """Writes one episode folder atomically (temporary folder, then rename).

    Args:
        root: the dataset folder.
        index: the episode's attempt index (its folder name, ``schema.episode_name``).
        steps: every field of ``schema.STEP_FIELDS``, each (T, ...); ``spatial_map`` and
            ``spectrogram`` may be given as float frames instead (without their ``*_range``):
            they are quantized here.

    Returns:
        The episode folder (an existing one of that index is replaced).

    Raises:
        ValueError: a field is missing, or a uint8 feature comes without its range.
    """
    steps = dict(steps)
    for name, rname in RANGE_OF.items():
        # Float features are quantized here; uint8 ones must come with their ranges.
        if name in steps and rname not in steps:
            if np.asarray(steps[name]).dtype == np.uint8:
                raise ValueError(
                    f"episode {index}: {name} is uint8 but {rname} is missing (pass float "
                    "features, or quantize_frames' output with its range)"
                )
            steps[name], steps[rname] = quantize_frames(
                np.asarray(steps[name], np.float32), channels_last=has_channels(name)
            )
    missing = [k for k in STEP_FIELDS if k not in steps]
    if missing:
        raise ValueError(f"episode {index} lacks fields {missing}")
    final = episode_dir(root, index)
    tmp = root / EPISODES_DIR / f".tmp-{episode_name(index)}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for name, (dtype, chunked) in STEP_FIELDS.items():
        arr = np.asarray(steps[name]).astype(dtype, copy=False)
        if chunked:
            write_chunked(tmp / f"{name}.chk", arr)
        else:
            np.save(tmp / f"{name}.npy", arr)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


class Dataset:
    """A dataset folder opened for reading (arrays are memory-mapped or chunk-read on demand).

    Every stored file is opened and its length checked against the record here, so a damaged
    dataset fails on opening, naming the file (a corrupted chunk fails when it is read).

    Args:
        root: the dataset folder.
        task: if given, the dataset must be of this task.
        image_size: if given, the dataset must have this resolution.

    Raises:
        DatasetError: naming the file and the problem (missing, corrupted, other task or size).
    """

    def __init__(self, root, task: str | None = None, image_size: int | None = None):
        self.root = Path(root)
        meta_path = self.root / META_FILE
        if not meta_path.is_file():
            raise DatasetError(f"{meta_path}: no dataset here (run --stage collect first)")
        self.meta = read_meta(meta_path)
        check_meta(self.meta, meta_path, task=task, image_size=image_size)
        self.episodes = list(self.meta["episodes"])
        if not self.episodes:
            raise DatasetError(f"{meta_path}: the dataset holds no successful episode")
        self._arrays: list[dict[str, Any]] = []
        for ep in self.episodes:
            d = episode_dir(self.root, ep["index"])
            arrs: dict[str, Any] = {}
            for name, (_dtype, chunked) in STEP_FIELDS.items():
                if chunked:
                    arrs[name] = ChunkedArray(d / f"{name}.chk")
                else:
                    p = d / f"{name}.npy"
                    if not p.is_file():
                        raise DatasetError(f"{p}: missing")
                    try:
                        arrs[name] = np.load(p, mmap_mode="r")
                    except (ValueError, OSError) as e:
                        raise DatasetError(f"{p}: unreadable or truncated ({e})") from None
                n = len(arrs[name])
                if n != ep["length"]:
                    raise DatasetError(
                        f"{d / name}: {n} steps stored, the record says {ep['length']} "
                        "(truncated or mixed-up file)"
                    )
            self._arrays.append(arrs)
        self.stats = load_stats(self.root)

    @property
    def task(self) -> str:
        return self.meta["task"]

    @property
    def image_size(self) -> int:
        return self.meta["image_size"]

    def __len__(self) -> int:
        return len(self.episodes)

    def stored(self, i: int) -> dict[str, Any]:
        """The stored arrays of episode ``i`` as they are on disk, by field of
        ``schema.STEP_FIELDS``: memory-mapped ``np.ndarray`` (T, ...) for the plain fields,
        :class:`ChunkedArray` for the chunked ones (features still quantized, ranges apart).
        Read-only; for random access to single steps without loading the episode."""
        return self._arrays[i]

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """All steps of stored episode ``i`` (maps and spectrograms dequantized to float32, in
        the pipeline's units; the ``*_range`` fields are folded into them)."""
        a = self._arrays[i]
        out = {}
        for name, (_d, chunked) in STEP_FIELDS.items():
            if name in RANGE_OF.values():
                continue
            v = a[name].read_all() if chunked else np.asarray(a[name])
            if name in RANGE_OF:
                v = dequantize_frames(v, a[RANGE_OF[name]], has_channels(name))
            out[name] = v
        return out

    def lengths(self) -> np.ndarray:
        """(N,) int: stored steps of each episode."""
        return np.array([ep["length"] for ep in self.episodes])
