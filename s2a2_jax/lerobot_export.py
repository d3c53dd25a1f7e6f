"""A collected dataset (:mod:`s2a2_jax.data`) written as a LeRobotDataset v3.0 folder.

Written with pyarrow and PyAV directly (LeRobot itself need not be installed); the layout is
:mod:`s2a2_jax.lerobot_layout`'s. What goes where:

* both cameras: H.264 mp4 videos ``observation.images.front`` / ``.side`` (lossy, yuv420p);
* state and action: float32 vectors with their entry names;
* the acoustic spatial map and the spectrogram: lossless PNG images (the map's N = 4 arrays as
  the 4 channels of an RGBA PNG, the spectrogram as a grey PNG) holding the stored 0..255
  quantization, with each frame's (min, max) as the float vectors ``*_range``;
* the source position and activity (simulation truth) as ``sim.*`` vectors;
* the 32-microphone signals of each episode as a float32 WAV under ``audio/``, re-rendered
  from the stored acoustic scene (:mod:`s2a2_jax.mic_audio`), referenced by ``audio_path``
  in ``info.json`` and the ``audio/path`` column of ``meta/episodes``.

The folder is written under a temporary name beside ``dest`` and renamed into place at the
end, so a killed export never leaves a half-written folder where a good one was.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from s2a2_jax import lerobot_layout as L


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("LeRobot export needs pyarrow: pip install -e '.[lerobot]'") from e
    return pa, pq


def png_bytes(img: np.ndarray) -> bytes:
    """(H, W), (H, W, 1), (H, W, 3) or (H, W, 4) uint8 -> PNG bytes (lossless)."""
    from PIL import Image

    a = np.asarray(img, np.uint8)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


class _Rolling:
    """(chunk, file) indices of files that roll over once one passes ``limit_mb``."""

    def __init__(self, limit_mb: float, chunks_size: int):
        self.limit, self.chunks_size, self.n = limit_mb * 1e6, chunks_size, 0

    def index(self) -> tuple[int, int]:
        return divmod(self.n, self.chunks_size)

    def roll(self, nbytes: int) -> bool:
        """Whether the file of ``nbytes`` is full (the next episode opens a new one)."""
        if nbytes >= self.limit:
            self.n += 1
            return True
        return False


class _Video:
    """One camera's rolling mp4 files; episodes appended frame after frame."""

    def __init__(self, root: Path, key: str, fps: int, crf: int, limit_mb: float):
        self.root, self.key, self.fps, self.crf = root, key, fps, crf
        self.files = _Rolling(limit_mb, L.CHUNKS_SIZE)
        self._c = None
        self._t = 0  # frames in the open file

    def _open(self, h: int, w: int):
        import av

        c, f = self.files.index()
        path = self.root / L.VIDEO_PATH.format(video_key=self.key, chunk_index=c, file_index=f)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._path = path
        self._c = av.open(str(path), mode="w", format="mp4")
        s = self._c.add_stream("libx264", rate=self.fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        from fractions import Fraction

        s.time_base = Fraction(1, self.fps)
        s.options = {"crf": str(self.crf), "g": "2", "bf": "0"}
        self._s, self._t = s, 0

    def append(self, frames: np.ndarray) -> dict[str, Any]:
        """Appends (T, H, W, 3) uint8 frames; returns the episode's ``videos/<key>/*`` row."""
        import av

        if self._c is None:
            self._open(frames.shape[1], frames.shape[2])
        c, f = self.files.index()
        start = self._t
        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self._t
            self._t += 1
            for p in self._s.encode(frame):
                self._c.mux(p)
        row = {
            f"videos/{self.key}/chunk_index": c,
            f"videos/{self.key}/file_index": f,
            f"videos/{self.key}/from_timestamp": start / self.fps,
            f"videos/{self.key}/to_timestamp": self._t / self.fps,
        }
        if self.files.roll(self._path.stat().st_size):
            self.close()
        return row

    def close(self):
        if self._c is not None:
            for p in self._s.encode():
                self._c.mux(p)
            self._c.close()
            self._c = None


class _Stats:
    """Running min, max, sum, sum of squares and count per feature (per channel for images),
    plus all rows of vector features for their quantiles."""

    def __init__(self):
        self.acc: dict[str, dict[str, Any]] = {}

    def add(self, key: str, x: np.ndarray, image: bool = False) -> None:
        x = np.asarray(x, np.float64)
        if image:  # (T, H, W, C) 0..255 -> per-channel rows in [0, 1]
            x = x.reshape(-1, x.shape[-1]) / 255.0
        else:
            x = x.reshape(len(x), -1)
        a = self.acc.setdefault(key, {"image": image, "rows": [], "n": 0})
        a["min"] = np.minimum(a.get("min", np.inf), x.min(0))
        a["max"] = np.maximum(a.get("max", -np.inf), x.max(0))
        a["sum"] = a.get("sum", 0.0) + x.sum(0)
        a["sq"] = a.get("sq", 0.0) + (x * x).sum(0)
        a["n"] += len(x)
        if not image:
            a["rows"].append(x)

    def as_json(self, n_frames: int) -> dict[str, dict[str, list]]:
        out = {}
        for key, a in self.acc.items():
            mean = a["sum"] / a["n"]
            std = np.sqrt(np.maximum(a["sq"] / a["n"] - mean * mean, 0.0))
            shape = (-1, 1, 1) if a["image"] else (-1,)
            s = {
                "min": a["min"],
                "max": a["max"],
                "mean": mean,
                "std": std,
            }
            if not a["image"]:
                rows = np.concatenate(a["rows"])
                for q in (1, 10, 50, 90, 99):
                    s[f"q{q:02d}"] = np.quantile(rows, q / 100, axis=0)
            out[key] = {k: np.asarray(v).reshape(shape).tolist() for k, v in s.items()}
            out[key]["count"] = [int(n_frames)]
        return out


def export_dataset(
    src: str | os.PathLike,
    dest: str | os.PathLike,
    *,
    overwrite: bool = False,
    audio: bool = True,
    crf: int = 18,
    progress: bool = True,
) -> Path:
    """Writes the dataset folder ``src`` as a LeRobotDataset v3.0 folder ``dest``.

    Args:
        src: a dataset folder of :mod:`s2a2_jax.data` (``--stage collect``'s output).
        dest: the LeRobot folder to write (its parent is created).
        overwrite: replace an existing ``dest`` (only once the new one is complete).
        audio: also write each episode's 32-microphone WAV (re-rendered; about 1 s per 10 s of
            audio on a CPU core).
        crf: x264 constant rate factor of the camera videos (lower: larger, closer).
        progress: show a progress bar with ETA.

    Returns:
        ``dest``.

    Raises:
        FileExistsError: ``dest`` exists and ``overwrite`` is off.
        s2a2_jax.data.DatasetError: ``src`` is missing or damaged.
    """
    from s2a2_jax import data
    from s2a2_jax.train.metrics import progress_bar

    pa, pq = _pa()
    dest = Path(dest)
    if dest.exists() and not overwrite:
        raise FileExistsError(f"{dest} exists; pass overwrite=True (--overwrite) to replace it")
    ds = data.Dataset(src)
    meta = ds.meta
    task = L.TASK_STRINGS.get(meta["task"], meta["task"])
    tmp = dest.with_name(f".tmp-{dest.name}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    fps = L.FPS
    videos = {
        name: _Video(tmp, key, fps, crf, L.VIDEO_FILES_SIZE_MB) for name, key in L.CAMERAS.items()
    }
    data_files = _Rolling(L.DATA_FILES_SIZE_MB, L.CHUNKS_SIZE)
    writer, writer_path = None, None
    stats = _Stats()
    episodes: list[dict[str, Any]] = []
    pipe = None
    if audio:
        from s2a2_jax import mic_audio

        pipe = mic_audio.audio_pipeline(meta["image_size"], meta.get("audio_rate_hz", 10))
    total = 0
    try:
        with progress_bar(progress) as bar:
            job = bar.add_task("export LeRobot v3", total=len(ds), info="")
            for i, rec in enumerate(ds.episodes):
                st = ds.stored(i)
                arr = {
                    k: (v.read_all() if hasattr(v, "read_all") else np.asarray(v))
                    for k, v in st.items()
                }
                t = int(rec["length"])
                table = _frame_table(pa, arr, i, total, fps)
                if writer is None:
                    c, f = data_files.index()
                    writer_path = tmp / L.DATA_PATH.format(chunk_index=c, file_index=f)
                    writer_path.parent.mkdir(parents=True, exist_ok=True)
                    writer = pq.ParquetWriter(str(writer_path), table.schema)
                c, f = data_files.index()
                writer.write_table(table)
                row: dict[str, Any] = {
                    "episode_index": i,
                    "tasks": [task],
                    "length": t,
                    "data/chunk_index": c,
                    "data/file_index": f,
                    "dataset_from_index": total,
                    "dataset_to_index": total + t,
                }
                for name, v in videos.items():
                    row.update(v.append(arr["rgb"][:, 0 if name == "front" else 1]))
                row["meta/episodes/chunk_index"] = 0
                row["meta/episodes/file_index"] = 0
                row["s2a2/source_index"] = int(rec["index"])
                row["s2a2/sound_id"] = int(rec.get("sound_id", -1))
                row["audio/path"] = ""
                if pipe is not None:
                    row["audio/path"] = _write_audio(tmp, pipe, meta, rec, arr, i)
                episodes.append(row)
                for key, x, img in (
                    (L.STATE, arr["state"], False),
                    (L.ACTION, arr["action"], False),
                    (L.CAMERAS["front"], arr["rgb"][:, 0], True),
                    (L.CAMERAS["side"], arr["rgb"][:, 1], True),
                    (L.SPATIAL_MAP, arr["spatial_map"], True),
                    (L.SPECTROGRAM, arr["spectrogram"][..., None], True),
                    (L.SPATIAL_MAP_RANGE, arr["spatial_map_range"], False),
                    (L.SPECTROGRAM_RANGE, arr["spectrogram_range"], False),
                    (L.SOURCE_POS, arr["source_pos"], False),
                    (L.SOURCE_ACTIVE, arr["source_active"], False),
                ):
                    stats.add(key, x, img)
                total += t
                if data_files.roll(writer_path.stat().st_size):
                    writer.close()
                    writer = None
                bar.advance(job)
        if writer is not None:
            writer.close()
        for v in videos.values():
            v.close()
        first = ds.stored(0)
        info = _info(meta, first, len(episodes), total, pipe)
        _write_meta(pa, pq, tmp, info, episodes, task, stats.as_json(total))
    except BaseException:
        for v in videos.values():
            v.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if dest.exists():
        old = dest.with_name(f".old-{dest.name}-{os.getpid()}")
        os.replace(dest, old)
        os.replace(tmp, dest)
        shutil.rmtree(old)
    else:
        os.replace(tmp, dest)
    return dest


def _frame_table(pa, arr: dict[str, np.ndarray], episode: int, first_index: int, fps: int):
    """The data rows of one episode as a pyarrow table (vectors as fixed-size lists)."""
    t = len(arr["state"])

    def vec(x, dtype=pa.float32()):
        # Shape (1,) features are plain columns in v3.0 (LeRobot reads them as scalars).
        x = np.asarray(x).reshape(t, -1)
        flat = pa.array(x.reshape(-1), type=dtype)
        return flat if x.shape[1] == 1 else pa.FixedSizeListArray.from_arrays(flat, x.shape[1])

    img_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])

    def images(frames):
        return pa.array([{"bytes": png_bytes(f), "path": None} for f in frames], type=img_type)

    frame_index = np.arange(t, dtype=np.int64)
    cols = {
        L.STATE: vec(arr["state"]),
        L.ACTION: vec(arr["action"]),
        L.SPATIAL_MAP: images(arr["spatial_map"]),
        L.SPATIAL_MAP_RANGE: vec(arr["spatial_map_range"]),
        L.SPECTROGRAM: images(arr["spectrogram"]),
        L.SPECTROGRAM_RANGE: vec(arr["spectrogram_range"]),
        L.SOURCE_POS: vec(arr["source_pos"]),
        L.SOURCE_ACTIVE: vec(arr["source_active"], pa.bool_()),
        "timestamp": pa.array((frame_index / fps).astype(np.float32)),
        "frame_index": pa.array(frame_index),
        "episode_index": pa.array(np.full(t, episode, np.int64)),
        "index": pa.array(first_index + frame_index),
        "task_index": pa.array(np.zeros(t, np.int64)),
    }
    return pa.table(cols)


def _write_audio(root: Path, pipe, meta: dict, rec: dict, arr: dict, episode: int) -> str:
    import soundfile as sf

    from s2a2_jax import mic_audio

    key = mic_audio.episode_key(rec.get("seed", meta["seed"]), rec["index"])
    sig = mic_audio.render_episode(
        pipe,
        arr["source_pos"],
        arr["source_active"],
        int(rec.get("sound_id", 0)),
        mic_audio.sound_offset(pipe, key),
    )
    rel = L.AUDIO_PATH.format(chunk_index=episode // L.CHUNKS_SIZE, episode_index=episode)
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    sf.write(str(path), sig, pipe.room.fs, subtype="FLOAT", format="WAV")
    return rel


def _info(meta: dict, first: dict, n_episodes: int, n_frames: int, pipe) -> dict[str, Any]:
    h, w = first["rgb"].shape[2:4]
    n_arrays = first["spatial_map"].shape[-1]
    sh, sw = first["spectrogram"].shape[1:3]
    mh, mw = first["spatial_map"].shape[1:3]
    feats = {
        L.STATE: L.vector_feature("float32", L.STATE_NAMES),
        L.ACTION: L.vector_feature("float32", L.ACTION_NAMES),
        **{key: L.image_feature("video", h, w, 3) for key in L.CAMERAS.values()},
        L.SPATIAL_MAP: L.image_feature("image", mh, mw, n_arrays),
        L.SPATIAL_MAP_RANGE: L.vector_feature(
            "float32", [f"array_{a}_{m}" for a in range(n_arrays) for m in ("min", "max")]
        ),
        L.SPECTROGRAM: L.image_feature("image", sh, sw, 1),
        L.SPECTROGRAM_RANGE: L.vector_feature("float32", ["min", "max"]),
        L.SOURCE_POS: L.vector_feature("float32", ["x", "y", "z"]),
        L.SOURCE_ACTIVE: L.vector_feature("bool", ["active"]),
        **{k: {**v, "fps": L.FPS} for k, v in L.DEFAULT_FEATURES.items()},
    }
    info: dict[str, Any] = {
        "codebase_version": L.CODEBASE_VERSION,
        "robot_type": L.ROBOT_TYPE,
        "total_episodes": n_episodes,
        "total_frames": n_frames,
        "total_tasks": 1,
        "chunks_size": L.CHUNKS_SIZE,
        "data_files_size_in_mb": L.DATA_FILES_SIZE_MB,
        "video_files_size_in_mb": L.VIDEO_FILES_SIZE_MB,
        "fps": L.FPS,
        "splits": {"train": f"0:{n_episodes}"},
        "data_path": L.DATA_PATH,
        "video_path": L.VIDEO_PATH,
        "features": feats,
        "s2a2": {
            k: meta.get(k) for k in ("format", "version", "task", "image_size", "audio_rate_hz")
        }
        | {"seed": meta.get("seed"), "n_attempts": meta.get("n_attempts")},
    }
    if pipe is not None:
        info["audio_path"] = L.AUDIO_PATH
        info["audio"] = {
            "sample_rate_hz": int(pipe.room.fs),
            "channels": int(pipe.geometry.mic_pos.shape[0]),
            "subtype": "FLOAT",
            "mic_positions_m": np.asarray(pipe.geometry.mic_pos).round(5).tolist(),
            "origin": "re-rendered from sim.source_pos / sim.source_active",
        }
    return info


def _write_meta(pa, pq, root: Path, info, episodes, task, stats) -> None:
    ep_path = root / L.EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    cols = {k: [e[k] for e in episodes] for k in episodes[0]}
    pq.write_table(pa.table(cols), ep_path)
    pq.write_table(tasks_table(pa, [task]), root / L.TASKS_PATH)
    (root / L.STATS_PATH).write_text(json.dumps(stats, indent=1))
    (root / L.INFO_PATH).write_text(json.dumps(info, indent=1))


def tasks_table(pa, tasks: list[str]):
    """``meta/tasks.parquet``: a ``task_index`` column indexed by the task strings, with the
    pandas metadata that makes ``pandas.read_parquet`` return ``task`` as the index (what
    LeRobot reads), written without pandas."""
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks)}
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
