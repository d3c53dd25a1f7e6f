"""The LeRobotDataset v3.0 layout as this repository writes and reads it: paths, feature keys,
the ``meta/info.json`` record and its checks. Standard library only.

A v3.0 dataset folder::

    meta/info.json                          codebase_version "v3.0", fps, robot_type, features
                                            (dtype, shape, names), totals, path templates
    meta/stats.json                         per feature: min, max, mean, std, count (+ q01..q99
                                            for vectors); images per channel, shape (C, 1, 1),
                                            in [0, 1]
    meta/tasks.parquet                      task strings (the pandas index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, tasks, its rows in
                                            data/ (dataset_from_index, dataset_to_index) and
                                            its span in each video (from/to_timestamp)
    data/chunk-000/file-000.parquet         one row per frame: vectors as fixed-size lists,
                                            images as {bytes (PNG), path}, timestamp,
                                            frame_index, episode_index, index, task_index
    videos/<video_key>/chunk-000/file-000.mp4  the episodes of a camera one after the other

Many episodes share one file; a new file starts once a file passes ``data_files_size_in_mb``
(``video_files_size_in_mb`` for videos), a new chunk after ``chunks_size`` files. LeRobot has no
audio feature yet, so this repository adds (ignored by LeRobot) ``audio_path``, one
multichannel WAV per episode, and an ``audio`` block in ``info.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

CODEBASE_VERSION = "v3.0"
FPS = 30
ROBOT_TYPE = "franka"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
AUDIO_PATH = "audio/chunk-{chunk_index:03d}/episode-{episode_index:06d}.wav"

#: Feature keys. The cameras are videos; the acoustic features are lossless PNG images.
STATE = "observation.state"
ACTION = "action"
CAMERAS = {"front": "observation.images.front", "side": "observation.images.side"}
SPATIAL_MAP = "observation.spatial_map"
SPATIAL_MAP_RANGE = "observation.spatial_map_range"
SPECTROGRAM = "observation.spectrogram"
SPECTROGRAM_RANGE = "observation.spectrogram_range"
SOURCE_POS = "sim.source_pos"
SOURCE_ACTIVE = "sim.source_active"
#: Columns every v3.0 frame row carries (LeRobot's default features).
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
#: Columns of a meta/episodes row (plus videos/<key>/{chunk_index, file_index, from_timestamp,
#: to_timestamp} per video key).
EPISODE_COLUMNS = (
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
    "meta/episodes/chunk_index",
    "meta/episodes/file_index",
)
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")

STATE_NAMES = [f"joint_{i}" for i in range(1, 8)] + ["finger_1", "finger_2"]
ACTION_NAMES = [f"joint_{i}" for i in range(1, 8)] + ["finger_1", "finger_2"]

#: A sentence per task of this repository (the v3.0 task strings).
TASK_STRINGS = {
    "localization": "put the object that makes a sound into the box",
    "identification": "put the object into the box of its sound (A: box a, B: box b)",
    "li": "put the object that makes a sound into the box of its sound (A: box a, B: box b)",
    "exploratory": "find the object that sounds when moved and put it into the box",
}


class LeRobotFormatError(ValueError):
    """A LeRobot folder that does not follow the v3.0 layout, naming the file and field."""


def image_feature(dtype: str, h: int, w: int, c: int, fps: int = FPS) -> dict[str, Any]:
    """The ``features`` entry of an image (``dtype="image"``) or video feature, shape HWC."""
    feat: dict[str, Any] = {
        "dtype": dtype,
        "shape": [h, w, c],
        "names": ["height", "width", "channels"],
    }
    if dtype == "video":
        feat["info"] = {
            "video.height": h,
            "video.width": w,
            "video.codec": "h264",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": c,
            "has_audio": False,
        }
    else:
        feat["fps"] = fps
    return feat


def vector_feature(dtype: str, names: list[str], fps: int = FPS) -> dict[str, Any]:
    """The ``features`` entry of a per-frame vector with named entries."""
    return {"dtype": dtype, "shape": [len(names)], "names": list(names), "fps": fps}


def read_info(root: Path) -> dict[str, Any]:
    """``meta/info.json`` of the v3.0 folder ``root``, checked.

    Raises:
        LeRobotFormatError: the file is missing or not JSON, or a required field is missing
            or of another version; the message names the file and the field.
    """
    path = Path(root) / INFO_PATH
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: missing (not a LeRobotDataset folder)")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise LeRobotFormatError(f"{path}: not valid JSON ({e})") from None
    check_info(info, path)
    return info


def check_info(info: dict[str, Any], path: Path | str = INFO_PATH) -> None:
    """Checks an ``info.json`` record against the v3.0 schema.

    Raises:
        LeRobotFormatError: naming ``path`` and the offending field.
    """
    required = {
        "codebase_version": str,
        "fps": (int, float),
        "total_episodes": int,
        "total_frames": int,
        "total_tasks": int,
        "chunks_size": int,
        "data_path": str,
        "features": dict,
    }
    for k, typ in required.items():
        if k not in info:
            raise LeRobotFormatError(f"{path}: field {k!r} is missing")
        if not isinstance(info[k], typ) or isinstance(info[k], bool):
            raise LeRobotFormatError(f"{path}: field {k!r} has type {type(info[k]).__name__}")
    if info["codebase_version"] != CODEBASE_VERSION:
        raise LeRobotFormatError(
            f"{path}: field 'codebase_version' is {info['codebase_version']!r}; only "
            f"{CODEBASE_VERSION!r} is read (convert older datasets with LeRobot first)"
        )
    if info["fps"] <= 0:
        raise LeRobotFormatError(f"{path}: field 'fps' is {info['fps']}, must be > 0")
    for name, feat in info["features"].items():
        for k in ("dtype", "shape"):
            if k not in feat:
                raise LeRobotFormatError(f"{path}: field 'features.{name}.{k}' is missing")
        if feat["dtype"] == "video" and "video_path" not in info:
            raise LeRobotFormatError(
                f"{path}: feature {name!r} is a video but field 'video_path' is missing"
            )
    for name in DEFAULT_FEATURES:
        if name not in info["features"]:
            raise LeRobotFormatError(f"{path}: field 'features.{name}' is missing")


def video_keys(info: dict[str, Any]) -> list[str]:
    """The features stored as videos."""
    return [k for k, f in info["features"].items() if f["dtype"] == "video"]


def image_keys(info: dict[str, Any]) -> list[str]:
    """The features stored as images inside the data parquet files."""
    return [k for k, f in info["features"].items() if f["dtype"] == "image"]
