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
    OPTIONAL_FIELDS,
    RANGE_OF,
    STATS_FILE,
    STEP_FIELDS,
    VECTOR_DIMS,
    DatasetError,
    check_meta,
    episode_dir,
    episode_name,
    episode_set_digest,
    file_digest,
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
            they are quantized here. Fields of ``schema.OPTIONAL_FIELDS`` (T, D) are stored
            when given.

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
    check_step_shapes({k: np.shape(steps[k]) for k in STEP_FIELDS}, f"episode {index}", ValueError)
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
    for name in OPTIONAL_FIELDS:
        if name in steps:
            arr = np.asarray(steps[name], np.float32)
            if arr.ndim != 2 or len(arr) != len(steps["action"]):
                raise ValueError(
                    f"episode {index}: {name} has shape {arr.shape}, expected "
                    f"({len(steps['action'])}, D)"
                )
            np.save(tmp / f"{name}.npy", arr)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


#: Trailing dimensions of each stored field (None: any size), after the time axis.
FIELD_NDIM = {
    "state": 1,
    "action": 1,
    "source_pos": 1,
    "source_active": 0,
    "rgb": 4,
    "spatial_map": 3,
    "spatial_map_range": 2,
    "spectrogram": 2,
    "spectrogram_range": 1,
}


def check_step_shapes(shapes: dict[str, tuple], where: str, error: type = DatasetError) -> None:
    """Checks the shapes ``(T, ...)`` of one episode's fields: one shared ``T >= 1``, the
    number of axes of each field (:data:`FIELD_NDIM`), ``rgb`` as ``(T, cams, H, W, 3)``, and
    each ``*_range`` matching its feature (``(T, C, 2)`` for the map, ``(T, 2)`` for the
    spectrogram).

    Raises:
        ``error`` (DatasetError by default): naming ``where``, the field and both shapes.
    """
    t = None
    for name, shape in shapes.items():
        shape = tuple(int(n) for n in shape)
        want = FIELD_NDIM[name] + 1
        if len(shape) != want:
            raise error(f"{where}: {name} has shape {shape}, expected {want} axes (T, ...)")
        if t is None:
            t = shape[0]
        if shape[0] != t:
            raise error(f"{where}: {name} has {shape[0]} steps, other fields {t}")
    if t is not None and t < 1:
        raise error(f"{where}: zero-length episode (an episode holds at least one step)")
    if "rgb" in shapes and tuple(shapes["rgb"])[-1] != 3:
        raise error(f"{where}: rgb has shape {tuple(shapes['rgb'])}, expected (T, cams, H, W, 3)")
    for name, rname in RANGE_OF.items():
        if name not in shapes or rname not in shapes:
            continue
        fs, rs = tuple(shapes[name]), tuple(shapes[rname])
        want = (fs[0], fs[-1], 2) if has_channels(name) else (fs[0], 2)
        if rs != want:
            raise error(f"{where}: {rname} has shape {rs}, expected {want} for {name} {fs}")


def file_digests(folder: str | os.PathLike) -> dict[str, dict[str, int]]:
    """``schema.file_digest`` of every file in an episode folder, by file name (what an episode
    record's ``files`` holds)."""
    return {f.name: file_digest(f) for f in sorted(Path(folder).iterdir()) if f.is_file()}


def verify_files(folder: Path, files: dict[str, dict[str, int]]) -> None:
    """Checks an episode folder against its record's ``files``: every file present with its
    recorded size; the plain ``.npy`` fields also by CRC-32 (``.chk`` chunks carry their own
    CRCs, checked as each chunk is read, so a large camera file is not read here).

    Raises:
        DatasetError: naming the file and what differs.
    """
    for name, want in files.items():
        p = folder / name
        if not p.is_file():
            raise DatasetError(f"{p}: missing (the record lists it)")
        size = p.stat().st_size
        if size != want["bytes"]:
            raise DatasetError(
                f"{p}: {size} bytes, the record says {want['bytes']} (truncated or replaced)"
            )
        if name.endswith(".npy"):
            got = file_digest(p)["crc32"]
            if got != want["crc32"]:
                raise DatasetError(
                    f"{p}: CRC-32 {got:#010x}, the record says {want['crc32']:#010x} (corrupted)"
                )


def stats_digest(root: str | os.PathLike, episodes: list[dict]) -> dict[str, int]:
    """What ``dataset.json``'s ``stats_digest`` holds: the episode set the statistics cover
    (``schema.episode_set_digest``) and the CRC-32 and size of ``stats.npz``."""
    d = file_digest(Path(root) / STATS_FILE)
    return {"episodes": episode_set_digest(episodes), **d}


def check_stats_digest(root: Path, meta: dict) -> None:
    """Checks that the record is complete and ``stats.npz`` matches ``meta["stats_digest"]``
    (hand-written records have none: only completeness is checked).

    Raises:
        DatasetError: the statistics are of another episode set (an extension was killed
            before they were recomputed) or the file is damaged.
    """
    want = meta.get("stats_digest")
    p = Path(root) / STATS_FILE
    if meta.get("complete") is False:
        raise DatasetError(
            f"{Path(root) / META_FILE}: the collection did not finish (statistics not computed "
            "for its episode set); run --stage collect again to complete it"
        )
    if want is None:  # a record written by hand
        return
    if want.get("episodes") != episode_set_digest(meta["episodes"]):
        raise DatasetError(
            f"{p}: statistics of another episode set than {Path(root) / META_FILE} records "
            "(an interrupted collection); run --stage collect again to recompute them"
        )
    got = file_digest(p) if p.is_file() else None
    if got is not None and (got["bytes"], got["crc32"]) != (want.get("bytes"), want.get("crc32")):
        raise DatasetError(f"{p}: size or CRC-32 differs from the record (corrupted)")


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
        trailing: dict[str, tuple] = {}
        for ep in self.episodes:
            d = episode_dir(self.root, ep["index"])
            if ep.get("files") is not None:
                verify_files(d, ep["files"])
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
            shapes = {k: tuple(a.shape) for k, a in arrs.items()}
            check_step_shapes(shapes, str(d))
            for name in OPTIONAL_FIELDS:
                p = d / f"{name}.npy"
                if p.is_file():
                    arrs[name] = np.load(p, mmap_mode="r")
                    if len(arrs[name]) != ep["length"]:
                        raise DatasetError(f"{p}: {len(arrs[name])} steps, not {ep['length']}")
                    width = tuple(arrs[name].shape[1:])
                    if width != (VECTOR_DIMS[name],):
                        raise DatasetError(
                            f"{p}: per-step shape {width}, this version stores "
                            f"({VECTOR_DIMS[name]},) (collected by an older version: collect "
                            "it again into a new --data-dir)"
                        )
            for k, shape in shapes.items():
                if k == "rgb" and tuple(shape[2:4]) != (self.meta["image_size"],) * 2:
                    raise DatasetError(
                        f"{d / 'rgb.chk'}: frames of {shape[2:4]} px, the dataset is "
                        f"{self.meta['image_size']} px"
                    )
                if trailing.setdefault(k, shape[1:]) != shape[1:]:
                    raise DatasetError(
                        f"{d / k}: per-step shape {shape[1:]}, other episodes {trailing[k]}"
                    )
            self._arrays.append(arrs)
        check_stats_digest(self.root, self.meta)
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
        ``schema.STEP_FIELDS`` (and the ``schema.OPTIONAL_FIELDS`` stored): memory-mapped
        ``np.ndarray`` (T, ...) for the plain fields,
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
        for name in OPTIONAL_FIELDS:
            if name in a:
                out[name] = np.asarray(a[name])
        return out

    def lengths(self) -> np.ndarray:
        """(N,) int: stored steps of each episode."""
        return np.array([ep["length"] for ep in self.episodes])
