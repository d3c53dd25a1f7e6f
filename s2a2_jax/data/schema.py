"""The dataset format's vocabulary: its name and version, the stored fields, the folder layout and
the checks of a ``dataset.json`` record. Standard library only (a leaf every data module imports).

On-disk format (one folder per task and resolution, ``<data_dir>/<task>_<size>px``)::

    dataset.json            format, version, task, resolution, field specs, per-episode records
                            (seed, length, sound id, source positions, success), failed count,
                            "frontend": the front-end config and array geometry the features
                            were computed with (``s2a2_jax.frontend_record``; a dataset
                            without it is read as the simulator's defaults)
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
import zlib
from pathlib import Path
from typing import Any

from s2a2_jax.vocab import VECTOR_DIMS

FORMAT = "s2a2-dataset"
#: Version 3: ``state`` is the 9 joint positions (7 arm joints in rad, 2 finger slides in m, the
#: layout of the action), and each episode record has ``files`` (name -> byte size and CRC-32 of
#: every stored file, taken at write time), and the top ``stats_digest`` (which episode set and
#: which ``stats.npz`` bytes the statistics belong to). Version 2 stored the end-effector pose as
#: the state, so it cannot train or evaluate a policy of this version: collect it again.
VERSION = 3
#: Versions :class:`~s2a2_jax.data.format.Dataset` reads.
READABLE_VERSIONS = (3,)
#: Why an older version is not readable (named in the error).
UNREADABLE_WHY = {
    1: "it quantized maps and spectrograms to a fixed [0, 1] scale",
    2: "its state is the end-effector pose, not the 9 joint positions",
}
#: Seeds are stored as unsigned 32-bit integers (larger ones would collide after truncation).
SEED_LIMIT = 2**32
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
#: Optional per-step fields, float32 (T, D) as plain ``.npy``: the vectors of the diagnostic
#: ``oracle*`` conditions (``vocab.VECTOR_DIMS``; not in the paper). Collection stores them; a
#: dataset without them (imported demonstrations) still loads but cannot train those conditions.
OPTIONAL_FIELDS: tuple[str, ...] = tuple(VECTOR_DIMS)
#: Observation keys of the policy contract and the stored field each comes from.
OBS_KEYS = ("rgb", "spatial_map", "spectrogram", "state", *OPTIONAL_FIELDS)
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
        meta = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: corrupted ({e}){hint}") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: not a JSON object (found {type(meta).__name__}){hint}")
    return meta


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
    if meta.get("version") not in READABLE_VERSIONS:
        why = UNREADABLE_WHY.get(meta.get("version"))
        raise DatasetError(
            f"{path}: format version {meta.get('version')}, expected {VERSION} (readable: "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
            + (f"; {why}" if why else "")
            + "); collect it again with this version"
        )
    validate_meta(meta, path)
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


def new_meta(
    task: str, image_size: int, audio_rate_hz: int, seed: int, frontend: dict | None = None
) -> dict[str, Any]:
    """The record of a dataset that holds no episode yet (incomplete, no attempt made).

    ``frontend`` is the record of the front-end config and array geometry the acoustic
    features are computed with (``s2a2_jax.frontend_record``); stored as ``"frontend"``.
    """
    meta = {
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
    if frontend is not None:
        meta["frontend"] = frontend
    return meta


def episode_record(
    index: int,
    length: int,
    seed: int,
    sound_id: int,
    source_pos_start: list,
    nbytes: int,
    files: dict[str, dict[str, int]] | None = None,
) -> dict[str, Any]:
    """The record of one stored (successful) episode in ``dataset.json``.

    Args:
        index: the attempt that played it (also its folder, :func:`episode_name`).
        length: stored steps.
        seed: the collection's seed.
        sound_id: the source's sound.
        source_pos_start: the source's position (m) at the first step, ``[x, y, z]``.
        nbytes: bytes of its folder on disk.
        files: :func:`file_digest` of every stored file by name (``write_episode`` returns
            them); verified on load.
    """
    rec = {
        "index": index,
        "length": length,
        "seed": seed,
        "attempt": index,
        "success": True,
        "sound_id": sound_id,
        "source_pos_start": source_pos_start,
        "bytes": nbytes,
    }
    if files is not None:
        rec["files"] = files
    return rec


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def validate_meta(meta: dict[str, Any], path: Path) -> None:
    """Checks the structure of a ``dataset.json`` record: the keys a reader needs, their types,
    and the episode records (``index`` an int >= 0, unique; ``length`` an int >= 1; ``files``,
    when present, a mapping of file name -> ``{"bytes", "crc32"}``).

    Raises:
        DatasetError: naming ``path``, the key (``episodes[3].length``), what was found and
            what is allowed.
    """

    def bad(key: str, found: Any, allowed: str) -> DatasetError:
        return DatasetError(f"{path}: {key} is {found!r}, expected {allowed}")

    for key, kind, ok in (
        ("task", "a string", lambda v: isinstance(v, str)),
        ("image_size", "an integer >= 1", lambda v: _is_int(v) and v >= 1),
        ("episodes", "a list of episode records", lambda v: isinstance(v, list)),
    ):
        if key not in meta:
            raise DatasetError(f"{path}: missing key {key!r} (expected {kind})")
        if not ok(meta[key]):
            raise bad(key, meta[key], kind)
    for key in ("n_attempts", "n_failed", "seed"):
        if key in meta and not (_is_int(meta[key]) and meta[key] >= 0):
            raise bad(key, meta[key], "an integer >= 0")
    seen: dict[int, int] = {}
    for i, ep in enumerate(meta["episodes"]):
        where = f"episodes[{i}]"
        if not isinstance(ep, dict):
            raise bad(where, ep, "an episode record (a JSON object)")
        for key, low in (("index", 0), ("length", 1)):
            if key not in ep:
                raise DatasetError(f"{path}: {where} lacks {key!r}")
            if not (_is_int(ep[key]) and ep[key] >= low):
                raise bad(f"{where}.{key}", ep[key], f"an integer >= {low}")
        if ep["index"] in seen:
            raise DatasetError(
                f"{path}: {where} repeats episode index {ep['index']} of "
                f"episodes[{seen[ep['index']]}] (a duplicated record would train twice)"
            )
        seen[ep["index"]] = i
        files = ep.get("files")
        if files is not None and not (
            isinstance(files, dict)
            and all(
                isinstance(v, dict) and _is_int(v.get("bytes")) and _is_int(v.get("crc32"))
                for v in files.values()
            )
        ):
            raise bad(f"{where}.files", files, 'a mapping name -> {"bytes": int, "crc32": int}')


def check_seed(seed: Any, what: str = "seed") -> int:
    """``seed`` as an int, checked to be in ``[0, 2**32)``.

    Raises:
        ValueError: naming the value and the allowed range.
    """
    if not _is_int(seed) or not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"{what} must be an integer in [0, 2**32), got {seed!r}")
    return int(seed)


def file_digest(path: str | os.PathLike) -> dict[str, int]:
    """``{"bytes": size, "crc32": CRC-32}`` of a file (read in 1 MiB blocks)."""
    crc, n = 0, 0
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            crc = zlib.crc32(block, crc)
            n += len(block)
    return {"bytes": n, "crc32": crc}


def episode_set_digest(episodes: list[dict[str, Any]]) -> int:
    """A CRC-32 of the (index, length) pairs of the episode records, in order: what the
    normalization statistics were computed over."""
    pairs = [[int(e["index"]), int(e["length"])] for e in episodes]
    return zlib.crc32(json.dumps(pairs).encode())
