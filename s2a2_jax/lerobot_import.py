"""Reading a LeRobotDataset v3.0 folder: per-episode arrays (:func:`read_lerobot`; one at a time:
:func:`iter_lerobot`), and conversion into this repository's dataset format
(:func:`import_dataset`). ``s2a2_jax.import_demos`` reads teleoperated demonstrations with the
same reader.

The reader accepts folders written by :mod:`s2a2_jax.lerobot_export` and teleoperation
recordings with the same keys (``observation.state``, ``action``,
``observation.images.front`` / ``.side``); the acoustic features, the simulation truth and the
microphone WAV are optional. Every problem fails with a
:class:`~s2a2_jax.lerobot_layout.LeRobotFormatError` naming the file and the field: a missing
camera, lengths that disagree between ``meta/episodes``, ``data/`` and the videos, timestamps
off the ``fps`` grid, or another fps than asked.
"""

from __future__ import annotations

import dataclasses
import io
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from s2a2_jax import lerobot_layout as L
from s2a2_jax.lerobot_layout import LeRobotFormatError


@dataclasses.dataclass
class LeRobotEpisode:
    """One episode of a LeRobot folder.

    Attributes:
        episode_index: its ``episode_index``.
        task: its (first) task string.
        timestamps: (T,) float64 seconds from the episode's start.
        state: (T, D) float32 ``observation.state`` (the state column read).
        action: (T, A) float32 ``action`` (the action column read).
        frames: ``{camera: (T, H, W, 3) uint8}`` for each camera read (``"front"``, ``"side"``).
        wav_path: the episode's microphone WAV, or None.
        extra: the other per-frame features present, by key (for example
            ``observation.spatial_map`` (T, H, W, 4) uint8 decoded from PNG and
            ``observation.spatial_map_range`` (T, 8) float32).
        columns: the episode's ``meta/episodes`` row.
    """

    episode_index: int
    task: str
    timestamps: np.ndarray
    state: np.ndarray
    action: np.ndarray
    frames: dict[str, np.ndarray]
    wav_path: Path | None
    extra: dict[str, np.ndarray]
    columns: dict[str, Any]

    def __len__(self) -> int:
        return len(self.timestamps)


def _parquet_files(root: Path, sub: str) -> list[Path]:
    return sorted((root / sub).glob("chunk-*/file-*.parquet"))


def read_lerobot(
    root: str | os.PathLike,
    *,
    cameras: tuple[str, ...] = ("front", "side"),
    fps: int | None = L.FPS,
    episodes: list[int] | None = None,
    tolerance_s: float = 1e-3,
    state_key: str = L.STATE,
    action_key: str = L.ACTION,
) -> list[LeRobotEpisode]:
    """Reads the episodes of a LeRobotDataset v3.0 folder.

    Args:
        root: the folder (``meta/info.json`` inside).
        cameras: which ``observation.images.<camera>`` videos to decode (each must exist).
        fps: the frame rate the folder must have (None: any).
        episodes: the ``episode_index`` values to read (None: all).
        tolerance_s: allowed deviation of a timestamp from ``frame_index / fps``.
        state_key, action_key: the per-frame features read as the state and the action.

    Returns:
        The episodes, in ``episode_index`` order.

    Raises:
        LeRobotFormatError: naming the file and field of the first problem found.
    """
    return list(
        iter_lerobot(
            root,
            cameras=cameras,
            fps=fps,
            episodes=episodes,
            tolerance_s=tolerance_s,
            state_key=state_key,
            action_key=action_key,
        )
    )


def iter_lerobot(
    root: str | os.PathLike,
    *,
    cameras: tuple[str, ...] = ("front", "side"),
    fps: int | None = L.FPS,
    episodes: list[int] | None = None,
    tolerance_s: float = 1e-3,
    state_key: str = L.STATE,
    action_key: str = L.ACTION,
) -> Iterator[LeRobotEpisode]:
    """:func:`read_lerobot` one episode at a time (its videos decoded when it is reached).

    The folder-wide checks (``meta/info.json``, the totals, the columns) run when the first
    episode is asked for; an episode's own checks when it is reached.

    Raises:
        LeRobotFormatError: as :func:`read_lerobot`.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    info = L.read_info(root)
    info_path = root / L.INFO_PATH
    if fps is not None and int(round(info["fps"])) != fps:
        raise LeRobotFormatError(
            f"{info_path}: field 'fps' is {info['fps']}, this repository runs at {fps} "
            "frames/s (resample the recording first)"
        )
    rate = float(info["fps"])
    feats = info["features"]
    for key in (state_key, action_key, *(f"observation.images.{c}" for c in cameras)):
        if key not in feats:
            raise LeRobotFormatError(
                f"{info_path}: field 'features.{key}' is missing (features present: "
                f"{', '.join(sorted(feats))})"
            )
    for c in cameras:
        if feats[f"observation.images.{c}"]["dtype"] != "video":
            raise LeRobotFormatError(
                f"{info_path}: field 'features.observation.images.{c}.dtype' is "
                f"{feats[f'observation.images.{c}']['dtype']!r}; only 'video' cameras are read"
            )
    ep_files = _parquet_files(root, "meta/episodes")
    if not ep_files:
        raise LeRobotFormatError(f"{root / 'meta/episodes'}: no chunk-*/file-*.parquet")
    rows: list[dict[str, Any]] = []
    for f in ep_files:
        t = pq.read_table(f)
        for k in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
            if k not in t.column_names:
                raise LeRobotFormatError(f"{f}: column {k!r} is missing")
        rows += [r | {"_file": f} for r in t.to_pylist()]
    rows.sort(key=lambda r: r["episode_index"])
    if len(rows) != info["total_episodes"]:
        raise LeRobotFormatError(
            f"{info_path}: field 'total_episodes' is {info['total_episodes']}, meta/episodes "
            f"holds {len(rows)}"
        )
    data_files = _parquet_files(root, "data")
    if not data_files:
        raise LeRobotFormatError(f"{root / 'data'}: no chunk-*/file-*.parquet")
    tables = []
    for f in data_files:
        t = pq.read_table(f)
        for k in (state_key, action_key, "timestamp", "frame_index", "episode_index", "index"):
            if k not in t.column_names:
                raise LeRobotFormatError(f"{f}: column {k!r} is missing")
        tables.append(t.append_column("_file", pa.array([str(f)] * t.num_rows)))
    table = pa.concat_tables(tables, promote_options="default")
    if table.num_rows != info["total_frames"]:
        raise LeRobotFormatError(
            f"{info_path}: field 'total_frames' is {info['total_frames']}, data/ holds "
            f"{table.num_rows} rows"
        )
    index = table.column("index").to_numpy()
    order = np.argsort(index, kind="stable")
    want = None if episodes is None else set(int(e) for e in episodes)
    for r in rows:
        e = int(r["episode_index"])
        if want is not None and e not in want:
            continue
        lo, hi, n = int(r["dataset_from_index"]), int(r["dataset_to_index"]), int(r["length"])
        sel = order[np.searchsorted(index[order], lo) : np.searchsorted(index[order], hi)]
        ep = table.take(pa.array(sel))
        where = f"{ep.column('_file')[0].as_py() if ep.num_rows else root / 'data'}"
        if hi - lo != n or ep.num_rows != n:
            raise LeRobotFormatError(
                f"{where}: episode {e} has {ep.num_rows} frame rows (index {lo}..{hi}), "
                f"{r['_file']} field 'length' says {n}"
            )
        if not np.all(ep.column("episode_index").to_numpy() == e):
            raise LeRobotFormatError(f"{where}: rows {lo}..{hi} are not all of episode {e}")
        ts = ep.column("timestamp").to_numpy().astype(np.float64)
        fi = ep.column("frame_index").to_numpy()
        bad = np.abs(ts - fi / rate) > tolerance_s
        if bad.any():
            j = int(np.argmax(bad))
            raise LeRobotFormatError(
                f"{where}: field 'timestamp' of episode {e} frame {int(fi[j])} is {ts[j]:.4f} "
                f"s, {fi[j] / rate:.4f} s expected at fps {info['fps']}"
            )
        frames = {c: _camera(root, info, r, c, n, e) for c in cameras}
        extra = {}
        for k in ep.column_names:
            if k in (state_key, action_key, "_file") or k in L.DEFAULT_FEATURES:
                continue
            extra[k] = _column(ep.column(k), feats.get(k, {}))
        task = (r.get("tasks") or [""])[0]
        wav = r.get("audio/path") or None
        if wav is None and info.get("audio_path"):
            wav = info["audio_path"].format(chunk_index=e // info["chunks_size"], episode_index=e)
        wav_path = root / wav if wav else None
        if wav_path is not None and not wav_path.is_file():
            raise LeRobotFormatError(f"{wav_path}: missing (episode {e}'s field 'audio/path')")
        yield LeRobotEpisode(
            episode_index=e,
            task=task,
            timestamps=ts,
            state=_vectors(ep.column(state_key)),
            action=_vectors(ep.column(action_key)),
            frames=frames,
            wav_path=wav_path,
            extra=extra,
            columns={k: v for k, v in r.items() if k != "_file"},
        )


def _vectors(col) -> np.ndarray:
    """A fixed-size or variable list column (or a scalar one) -> (T, D) float32."""
    a = col.to_numpy(zero_copy_only=False)
    if a.dtype == object:
        a = np.stack([np.asarray(x) for x in a]) if len(a) else np.zeros((0, 0))
    a = np.asarray(a, np.float32)
    return a[:, None] if a.ndim == 1 else a


def _column(col, feat: dict) -> np.ndarray:
    """A data column as an array: images decoded from their PNG bytes (uint8 (T, H, W, C)),
    vectors as (T, D), scalars as (T,)."""
    if feat.get("dtype") == "image":
        from PIL import Image

        imgs = [np.asarray(Image.open(io.BytesIO(x["bytes"]))) for x in col.to_pylist()]
        a = np.stack(imgs)
        return a[..., None] if a.ndim == 3 else a
    a = col.to_numpy(zero_copy_only=False)
    if a.dtype == object:
        a = np.stack([np.asarray(x) for x in a])
    return a


def _camera(root: Path, info: dict, row: dict, camera: str, n: int, e: int) -> np.ndarray:
    from s2a2_jax import video

    key = f"observation.images.{camera}"
    cols = [f"videos/{key}/{c}" for c in L.VIDEO_COLUMNS]
    for c in cols:
        if c not in row:
            raise LeRobotFormatError(f"{row['_file']}: column {c!r} is missing (camera {camera})")
    path = root / info["video_path"].format(
        video_key=key, chunk_index=row[cols[0]], file_index=row[cols[1]]
    )
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: missing video of feature {key!r} (episode {e})")
    span = (row[cols[3]] - row[cols[2]]) * float(info["fps"])
    if abs(span - n) > 0.5:
        raise LeRobotFormatError(
            f"{row['_file']}: fields 'videos/{key}/from_timestamp'..'to_timestamp' of episode {e} "
            f"span {span:.1f} frames, its length is {n}"
        )
    try:
        return video.read_span(path, float(row[cols[2]]), n)
    except ValueError as err:
        raise LeRobotFormatError(f"{err} (feature {key!r}, episode {e})") from None


# ------------------------------------------------------------------------------ import


def import_dataset(
    root: str | os.PathLike,
    dest: str | os.PathLike,
    *,
    task: str | None = None,
    image_size: int | None = None,
    overwrite: bool = False,
) -> Path:
    """Converts a LeRobotDataset v3.0 folder into a dataset folder of :mod:`s2a2_jax.data`.

    Features the folder lacks are stored as zeros: the acoustic features (a teleoperation
    recording without them suits the ``baseline`` condition only) and the source position and
    activity.

    Args:
        root: the LeRobot folder.
        dest: the dataset folder to write (atomically: a temporary folder, then a rename).
        task: the task (``s2a2_jax.vocab.TASKS``); default the one recorded by our export.
        image_size: resize the cameras to this square size (px); default their size, which must
            then be square and equal for both cameras.
        overwrite: replace an existing ``dest``.

    Returns:
        ``dest``.

    Raises:
        LeRobotFormatError: the folder is not a readable v3.0 dataset with our keys.
        ValueError: an unknown task, or cameras that need ``image_size``.
        FileExistsError: ``dest`` exists and ``overwrite`` is off.
    """
    from s2a2_jax import data, vocab
    from s2a2_jax.data import schema
    from s2a2_jax.data.format import file_digests

    root, dest = Path(root), Path(dest)
    if dest.exists() and not overwrite:
        raise FileExistsError(f"{dest} exists; pass overwrite=True (--overwrite) to replace it")
    info = L.read_info(root)
    ours = info.get("s2a2") or {}
    task = task or ours.get("task")
    if task is None:
        raise ValueError(f"{root / L.INFO_PATH}: records no s2a2 task; pass task= (--task)")
    vocab.check_choice("task", task, vocab.TASKS)
    eps = read_lerobot(root)
    h, w = eps[0].frames["front"].shape[1:3]
    if image_size is None:
        if h != w or eps[0].frames["side"].shape[1:3] != (h, w):
            raise ValueError(
                f"{root}: cameras of {h}x{w} and {eps[0].frames['side'].shape[1:3]} px; pass "
                "image_size= (--image-size) to resize them to a square"
            )
        image_size = int(h)
    seed = int(ours.get("seed") or 0)
    meta = schema.new_meta(task, image_size, int(ours.get("audio_rate_hz") or 10), seed)
    tmp = dest.with_name(f".tmp-{dest.name}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        for ep in eps:
            steps = _steps(ep, image_size)
            index = int(ep.columns.get("s2a2/source_index", ep.episode_index))
            path = data.write_episode(tmp, index, steps)
            sound = int(ep.columns.get("s2a2/sound_id", 0))
            meta["episodes"].append(
                schema.episode_record(
                    index,
                    len(ep),
                    seed,
                    max(sound, 0),
                    np.asarray(steps["source_pos"][0]).tolist(),
                    int(sum(f.stat().st_size for f in path.iterdir())),
                    files=file_digests(path),
                )
            )
        meta["n_attempts"] = int(ours.get("n_attempts") or len(eps))
        meta["source"] = {"lerobot": str(root), "codebase_version": info["codebase_version"]}
        data.save_stats(tmp, data.compute_stats(tmp, meta["episodes"]))
        meta["complete"] = True
        data.atomic_json(tmp / schema.META_FILE, meta)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if dest.exists():
        old = dest.with_name(f".old-{dest.name}-{os.getpid()}")
        os.replace(dest, old)
        os.replace(tmp, dest)
        shutil.rmtree(old)
    else:
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, dest)
    return dest


def _resize(frames: np.ndarray, size: int) -> np.ndarray:
    if frames.shape[1:3] == (size, size):
        return frames
    from PIL import Image

    return np.stack(
        [np.asarray(Image.fromarray(f).resize((size, size), Image.BILINEAR)) for f in frames]
    )


def _steps(ep: LeRobotEpisode, size: int) -> dict[str, np.ndarray]:
    """The ``schema.STEP_FIELDS`` arrays of one episode."""
    t = len(ep)
    rgb = np.stack([_resize(ep.frames["front"], size), _resize(ep.frames["side"], size)], 1)
    x = ep.extra
    steps: dict[str, np.ndarray] = {
        "state": ep.state,
        "action": ep.action,
        "rgb": rgb,
        "source_pos": np.asarray(x.get(L.SOURCE_POS, np.zeros((t, 3))), np.float32),
        "source_active": np.asarray(x.get(L.SOURCE_ACTIVE, np.zeros(t)), bool).reshape(t),
    }
    if L.SPATIAL_MAP in x and L.SPATIAL_MAP_RANGE in x:
        m = x[L.SPATIAL_MAP]
        steps["spatial_map"] = m
        steps["spatial_map_range"] = np.asarray(x[L.SPATIAL_MAP_RANGE], np.float32).reshape(
            t, m.shape[-1], 2
        )
    else:
        steps["spatial_map"] = np.zeros((t, size, size, 4), np.float32)
    if L.SPECTROGRAM in x and L.SPECTROGRAM_RANGE in x:
        steps["spectrogram"] = x[L.SPECTROGRAM][..., 0]
        steps["spectrogram_range"] = np.asarray(x[L.SPECTROGRAM_RANGE], np.float32).reshape(t, 2)
    else:
        steps["spectrogram"] = np.zeros((t, size, size), np.float32)
    return steps
