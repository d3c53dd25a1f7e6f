"""Demonstration datasets: parallel expert collection, an on-disk format, a windowed sampler.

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

A ``.chk`` file is ``b"S2A2CHK1"``, an 8-byte little-endian header length, a JSON header (dtype,
shape, rows per chunk, codec, byte offset, length and CRC-32 of every chunk), then the chunks. Each
chunk is read on its own (random access, no full load), so training streams datasets far larger
than RAM; rendered frames compress well (flat shading). ``benchmarks/collect.py`` reports the
bytes per step, and so the size of the paper's largest setting (200 episodes x 700 steps, two
224 px cameras, 4-channel map and spectrogram).

Collection resumes: episode ``i`` always uses ``fold_in(key, i)``; ``dataset.json`` records how many
attempts are done, and an episode folder without its record (killed between rename and record) is
adopted or discarded by comparing with the record of attempts.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import numpy as np

FORMAT = "s2a2-dataset"
VERSION = 2
CHUNK_MAGIC = b"S2A2CHK1"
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


class DatasetError(ValueError):
    """A dataset on disk is missing, corrupted, truncated or of another task / resolution."""


# --------------------------------------------------------------------------------------------
# Chunked arrays
# --------------------------------------------------------------------------------------------


def write_chunked(path: Path, array: np.ndarray, rows_per_chunk: int = 1, level: int = 1) -> None:
    """Writes ``array`` as a chunked file, compressed row-block by row-block, atomically."""
    array = np.ascontiguousarray(array)
    if array.ndim < 1:
        raise ValueError(f"chunked arrays need at least one axis, got shape {array.shape}")
    blobs, offsets, lengths, crcs = [], [], [], []
    pos = 0
    for start in range(0, max(1, array.shape[0]), rows_per_chunk):
        raw = array[start : start + rows_per_chunk].tobytes()
        blob = zlib.compress(raw, level)
        blobs.append(blob)
        offsets.append(pos)
        lengths.append(len(blob))
        crcs.append(zlib.crc32(blob))
        pos += len(blob)
    header = json.dumps(
        {
            "dtype": array.dtype.str,
            "shape": list(array.shape),
            "rows_per_chunk": rows_per_chunk,
            "codec": "zlib",
            "offsets": offsets,
            "lengths": lengths,
            "crc32": crcs,
        }
    ).encode()
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(CHUNK_MAGIC)
        f.write(struct.pack("<Q", len(header)))
        f.write(header)
        for b in blobs:
            f.write(b)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class ChunkedArray:
    """Read-only random access to a ``.chk`` file; rows are decompressed on demand.

    Raises:
        DatasetError: the file is missing, not a chunk file, truncated, or a chunk fails its CRC.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: missing chunk file")
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            magic = f.read(8)
            if magic != CHUNK_MAGIC:
                raise DatasetError(f"{self.path}: not an S2A2 chunk file (bad magic {magic!r})")
            raw_len = f.read(8)
            if len(raw_len) != 8:
                raise DatasetError(f"{self.path}: truncated header")
            (hlen,) = struct.unpack("<Q", raw_len)
            raw = f.read(hlen)
            if len(raw) != hlen:
                raise DatasetError(f"{self.path}: truncated header ({len(raw)} of {hlen} bytes)")
        try:
            h = json.loads(raw)
        except json.JSONDecodeError as e:
            raise DatasetError(f"{self.path}: corrupted header ({e})") from None
        self._data_start = 16 + hlen
        self.dtype = np.dtype(h["dtype"])
        self.shape = tuple(h["shape"])
        self.rows_per_chunk = int(h["rows_per_chunk"])
        self._offsets = h["offsets"]
        self._lengths = h["lengths"]
        self._crc = h["crc32"]
        need = self._data_start + (self._offsets[-1] + self._lengths[-1] if self._offsets else 0)
        if size < need:
            raise DatasetError(
                f"{self.path}: truncated: {size} bytes on disk, the header promises {need}"
            )
        self._row_shape = self.shape[1:]
        self._lock = threading.Lock()
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return self.shape[0]

    def _chunk(self, c: int) -> np.ndarray:
        with self._lock:
            hit = self._cache.get(c)
        if hit is not None:
            return hit
        with open(self.path, "rb") as f:
            f.seek(self._data_start + self._offsets[c])
            blob = f.read(self._lengths[c])
        if len(blob) != self._lengths[c] or zlib.crc32(blob) != self._crc[c]:
            raise DatasetError(f"{self.path}: chunk {c} is corrupted (CRC mismatch or short read)")
        arr = np.frombuffer(zlib.decompress(blob), dtype=self.dtype).reshape(-1, *self._row_shape)
        with self._lock:
            if len(self._cache) > 8:
                self._cache.clear()
            self._cache[c] = arr
        return arr

    def rows(self, idx: np.ndarray) -> np.ndarray:
        """Rows ``idx`` (any integer array) as one array of shape ``idx.shape + row_shape``."""
        idx = np.asarray(idx)
        flat = idx.reshape(-1)
        if flat.size and (flat.min() < 0 or flat.max() >= self.shape[0]):
            raise IndexError(f"{self.path}: row index out of range [0, {self.shape[0]})")
        out = np.empty((flat.size, *self._row_shape), self.dtype)
        for j, i in enumerate(flat):
            c, r = divmod(int(i), self.rows_per_chunk)
            out[j] = self._chunk(c)[r]
        return out.reshape(*idx.shape, *self._row_shape)

    def read_all(self) -> np.ndarray:
        """The whole array (for tests and small datasets)."""
        return np.concatenate([self._chunk(c) for c in range(len(self._offsets))])[: self.shape[0]]


# --------------------------------------------------------------------------------------------
# Episodes and the dataset folder
# --------------------------------------------------------------------------------------------


def quantize_frames(x, channels_last: bool):
    """Quantizes frames to uint8 between each frame's (and channel's) min and max.

    Works on numpy and on jax arrays (the collector quantizes on the device).

    Args:
        x: (..., H, W, C) if ``channels_last`` else (..., H, W) float frames, any units.
        channels_last: whether the last axis holds channels (ranges are then per channel).

    Returns:
        ``(q, rng)``: uint8 ``q`` of the shape of ``x`` and float32 ``rng`` (..., C, 2) or
        (..., 2) holding (min, max); a constant frame stores q = 0.
    """
    xp = np if isinstance(x, np.ndarray | np.generic) else _jnp()
    x = xp.asarray(x, xp.float32)
    axes = (-3, -2) if channels_last else (-2, -1)
    lo = xp.min(x, axis=axes, keepdims=True)
    hi = xp.max(x, axis=axes, keepdims=True)
    span = hi - lo
    safe = xp.where(span > 0, span, 1.0)
    q = xp.round(xp.clip((x - lo) / safe, 0.0, 1.0) * 255.0).astype(xp.uint8)
    rng = xp.stack([xp.squeeze(lo, axes), xp.squeeze(hi, axes)], axis=-1)
    return q, rng.astype(xp.float32)


def dequantize_frames(q, rng, channels_last: bool) -> np.ndarray:
    """Inverse of :func:`quantize_frames`: float32 ``min + q / 255 * (max - min)``.

    Args:
        q: uint8 (..., H, W, C) if ``channels_last`` else (..., H, W).
        rng: (..., C, 2) or (..., 2): the (min, max) of each frame (and channel).
    """
    q = np.asarray(q, np.float32)
    rng = np.asarray(rng, np.float32)
    lo, hi = rng[..., 0], rng[..., 1]
    if channels_last:
        lo, hi = lo[..., None, None, :], hi[..., None, None, :]
    else:
        lo, hi = lo[..., None, None], hi[..., None, None]
    return lo + q * ((hi - lo) / 255.0)


def _jnp():
    import jax.numpy as jnp

    return jnp


def dataset_dir(data_dir: str | os.PathLike, task: str, image_size: int) -> Path:
    """The folder of the dataset for ``task`` at ``image_size`` px."""
    return Path(data_dir) / f"{task}_{image_size}px"


def _atomic_json(path: Path, obj: dict) -> None:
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

    ``steps`` holds every field of :data:`STEP_FIELDS`; ``spatial_map`` and ``spectrogram``
    may be given as float frames instead (without their ``*_range``): they are quantized here.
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
                np.asarray(steps[name], np.float32), channels_last=name == "spatial_map"
            )
    missing = [k for k in STEP_FIELDS if k not in steps]
    if missing:
        raise ValueError(f"episode {index} lacks fields {missing}")
    final = root / "episodes" / f"{index:06d}"
    tmp = root / "episodes" / f".tmp-{index:06d}"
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

    Args:
        root: the dataset folder.
        task: if given, the dataset must be of this task.
        image_size: if given, the dataset must have this resolution.

    Raises:
        DatasetError: naming the file and the problem (missing, corrupted, other task or size).
    """

    def __init__(self, root, task: str | None = None, image_size: int | None = None):
        self.root = Path(root)
        meta_path = self.root / "dataset.json"
        if not meta_path.is_file():
            raise DatasetError(f"{meta_path}: no dataset here (run --stage collect first)")
        try:
            self.meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{meta_path}: corrupted ({e})") from None
        if self.meta.get("format") != FORMAT:
            raise DatasetError(
                f"{meta_path}: not an S2A2 dataset (format {self.meta.get('format')})"
            )
        if self.meta.get("version") != VERSION:
            raise DatasetError(
                f"{meta_path}: format version {self.meta.get('version')}, expected {VERSION}"
            )
        if task is not None and self.meta["task"] != task:
            raise DatasetError(
                f"{meta_path}: dataset of task {self.meta['task']!r}, but task {task!r} was asked"
            )
        if image_size is not None and self.meta["image_size"] != image_size:
            raise DatasetError(
                f"{meta_path}: dataset at {self.meta['image_size']} px, but {image_size} px was "
                "asked (collect again at that size)"
            )
        self.episodes = list(self.meta["episodes"])
        if not self.episodes:
            raise DatasetError(f"{meta_path}: the dataset holds no successful episode")
        self._arrays: list[dict[str, Any]] = []
        for ep in self.episodes:
            d = self.root / "episodes" / f"{ep['index']:06d}"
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
                v = dequantize_frames(v, a[RANGE_OF[name]], name == "spatial_map")
            out[name] = v
        return out

    def lengths(self) -> np.ndarray:
        return np.array([ep["length"] for ep in self.episodes])


# --------------------------------------------------------------------------------------------
# Normalization statistics
# --------------------------------------------------------------------------------------------


def compute_stats(ds_root: Path, episodes: list[dict], max_image_samples: int = 256) -> dict:
    """Normalization statistics in the policies' layout (``policies.base.NormStats.from_dict``).

    ``state`` and ``actions``: mean/std/min/max per dimension over every stored step. ``rgb``
    (per colour channel, in [0, 1]), ``spatial_map`` (per array channel) and ``spectrogram`` (one
    scalar): the same over up to ``max_image_samples`` frames drawn evenly from all episodes.
    """
    rng = np.random.default_rng(0)
    states, actions = [], []
    frames: dict[str, list[np.ndarray]] = {"rgb": [], "spatial_map": [], "spectrogram": []}
    per_ep = max(1, max_image_samples // max(1, len(episodes)))
    for ep in episodes:
        d = ds_root / "episodes" / f"{ep['index']:06d}"
        states.append(np.load(d / "state.npy"))
        actions.append(np.load(d / "action.npy"))
        for name in frames:
            arr = ChunkedArray(d / f"{name}.chk")
            k = min(len(arr), per_ep)
            idx = np.sort(rng.choice(len(arr), size=k, replace=False))
            rows = arr.rows(idx)
            if name in RANGE_OF:
                rng_ = np.load(d / f"{RANGE_OF[name]}.npy")[idx]
                rows = dequantize_frames(rows, rng_, name == "spatial_map")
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

    return {
        "state": block(np.concatenate(states), 1),
        "actions": block(np.concatenate(actions), 1),
        "rgb": block(np.concatenate(frames["rgb"]), 1),
        "spatial_map": block(np.concatenate(frames["spatial_map"]), 1),
        "spectrogram": block(np.concatenate(frames["spectrogram"]), 0),
    }


def save_stats(root: Path, stats: dict) -> None:
    flat = {f"{k}/{s}": v for k, d in stats.items() for s, v in d.items()}
    tmp = root / "stats.tmp.npz"
    np.savez(tmp, **flat)
    os.replace(tmp, root / "stats.npz")


def load_stats(root: Path) -> dict:
    p = Path(root) / "stats.npz"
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


# --------------------------------------------------------------------------------------------
# Sampler
# --------------------------------------------------------------------------------------------


def window_indices(
    t: np.ndarray, length: np.ndarray, n_obs: int, horizon: int, exec_start: int = 0
):
    """Observation-history and action-chunk indices for steps ``t`` of episodes of ``length``.

    Observation indices ``t - n_obs + 1 .. t`` are clamped at 0; action indices
    ``t - exec_start .. t - exec_start + horizon - 1`` (the policy contract: ``actions[:, h]`` is
    the action at ``t_last_obs - exec_start + h``) are clamped to ``[0, length - 1]`` and flagged
    as padding past the end of the episode (indices before its start repeat the first action and
    are not padding, as in LeRobot).

    Returns:
        (obs_idx (B, n_obs), act_idx (B, horizon), action_is_pad (B, horizon) bool).
    """
    t = np.asarray(t)[:, None]
    length = np.asarray(length)[:, None]
    obs_idx = np.maximum(t + np.arange(-n_obs + 1, 1)[None], 0)
    raw = t - exec_start + np.arange(horizon)[None]
    return obs_idx, np.clip(raw, 0, length - 1), raw >= length


class Sampler:
    """Random (episode, step) windows as policy batches, prepared on host threads.

    Each batch is ``{"obs": {...}, "actions": (B, horizon, 9), "action_is_pad": (B, horizon)}``
    with observation arrays of shape (B, n_obs, ...): ``rgb`` float32 in [0, 1]
    (B, n_obs, 2, H, W, 3),
    ``spatial_map`` float32 (B, n_obs, H, W, N), ``spectrogram`` float32 (B, n_obs, H, W)
    (both dequantized to the pipeline's units),
    ``state`` float32 (B, n_obs, 9). Normalization is the policy's business (stats in
    ``dataset.stats``).

    Args:
        dataset: an open :class:`Dataset`.
        obs_keys: which observation keys to produce (the policy condition's).
        batch_size, n_obs, horizon: batch shape.
        seed: sampling seed (same seed, same batch sequence).
        prefetch: batches prepared ahead on ``workers`` threads.
    """

    def __init__(
        self,
        dataset: Dataset,
        obs_keys,
        batch_size: int,
        n_obs: int,
        horizon: int,
        seed: int = 0,
        prefetch: int = 4,
        workers: int = 2,
        exec_start: int = 0,
    ):
        bad = [k for k in obs_keys if k not in OBS_KEYS]
        if bad:
            raise ValueError(f"unknown observation keys {bad}; valid: {OBS_KEYS}")
        if batch_size < 1 or n_obs < 1 or horizon < 1:
            raise ValueError(
                f"batch_size, n_obs, horizon must be >= 1: {batch_size, n_obs, horizon}"
            )
        self.ds = dataset
        self.obs_keys = tuple(obs_keys)
        self.batch_size, self.n_obs, self.horizon = batch_size, n_obs, horizon
        self.seed = seed
        self.exec_start = exec_start
        self._lengths = dataset.lengths()
        self._cum = np.concatenate([[0], np.cumsum(self._lengths)])
        self.prefetch, self.workers = prefetch, workers

    @property
    def n_steps(self) -> int:
        """Total stored steps (sampling is uniform over them)."""
        return int(self._cum[-1])

    def batch(self, i: int) -> dict:
        """Batch number ``i`` (deterministic in ``seed`` and ``i``)."""
        rng = np.random.default_rng([self.seed, i])
        flat = rng.integers(0, self.n_steps, size=self.batch_size)
        ep = np.searchsorted(self._cum, flat, side="right") - 1
        t = flat - self._cum[ep]
        obs_idx, act_idx, pad = window_indices(
            t, self._lengths[ep], self.n_obs, self.horizon, self.exec_start
        )
        obs: dict[str, list] = {k: [] for k in self.obs_keys}
        actions = []
        for b in range(self.batch_size):
            arrs = self.ds._arrays[ep[b]]
            for k in self.obs_keys:
                src = arrs[k]
                v = src.rows(obs_idx[b]) if isinstance(src, ChunkedArray) else src[obs_idx[b]]
                if k in RANGE_OF:
                    v = dequantize_frames(v, arrs[RANGE_OF[k]][obs_idx[b]], k == "spatial_map")
                elif k == "rgb":
                    v = np.asarray(v, np.float32) / 255.0
                obs[k].append(np.asarray(v))
            actions.append(np.asarray(arrs["action"][act_idx[b]]))
        return {
            "obs": {k: np.stack(v) for k, v in obs.items()},
            "actions": np.stack(actions).astype(np.float32),
            "action_is_pad": pad,
        }

    def iterate(self, start: int = 0, stop: int | None = None) -> Iterator[dict]:
        """Batches ``start, start + 1, ...`` prepared ahead on background threads.

        Workers take batch indices at most ``prefetch + workers`` ahead of the consumer, so at
        most that many batches wait in memory, and the batch the consumer waits for is never
        held back by later ones that finished first.
        """
        stop_flag = threading.Event()
        state = {"next": start, "consumed": start}
        results: dict[int, Any] = {}
        cond = threading.Condition()
        ahead = self.prefetch + self.workers

        def work():
            while True:
                with cond:
                    while state["next"] >= state["consumed"] + ahead and not stop_flag.is_set():
                        cond.wait(0.1)
                    i = state["next"]
                    if stop_flag.is_set() or (stop is not None and i >= stop):
                        return
                    state["next"] = i + 1
                try:
                    b = self.batch(i)
                except Exception as e:  # surfaced in the consumer
                    b = e
                with cond:
                    results[i] = b
                    cond.notify_all()

        threads = [threading.Thread(target=work, daemon=True) for _ in range(self.workers)]
        for th in threads:
            th.start()
        i = start
        try:
            while stop is None or i < stop:
                with cond:
                    while i not in results:
                        cond.wait(0.1)
                    b = results.pop(i)
                    state["consumed"] = i + 1
                    cond.notify_all()
                if isinstance(b, Exception):
                    raise b
                yield b
                i += 1
        finally:
            stop_flag.set()


# --------------------------------------------------------------------------------------------
# Collection
# --------------------------------------------------------------------------------------------


def _open_or_create(root: Path, task: str, image_size: int, seed: int, audio_rate_hz: int) -> dict:
    meta_path = root / "dataset.json"
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(
                f"{meta_path}: corrupted ({e}); delete the folder to start over"
            ) from None
        for k, want in (
            ("task", task),
            ("image_size", image_size),
            ("seed", seed),
            ("audio_rate_hz", audio_rate_hz),
        ):
            if meta.get(k) != want:
                raise DatasetError(
                    f"{meta_path}: existing dataset has {k}={meta.get(k)!r}, this collection asks "
                    f"{want!r}; use another --data-dir or delete the folder"
                )
        return meta
    root.mkdir(parents=True, exist_ok=True)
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


def collect(
    task: str,
    n_episodes: int,
    key: jax.Array | int,
    out_dir: str | os.PathLike,
    *,
    image_size: int = 224,
    episode_steps: int = 700,
    batch: int = 64,
    audio_rate_hz: int = 10,
    seed: int | None = None,
    env_overrides: dict | None = None,
    progress: bool = True,
    max_attempts: int | None = None,
    segment_steps: int | None = None,
) -> Path:
    """Collects ``n_episodes`` successful expert demonstrations of ``task`` into ``out_dir``.

    The scripted expert (``envs.expert``) plans with privileged truth and acts on the environment
    inside the full :class:`~s2a2_jax.pipeline.Pipeline` (physics, both cameras, room acoustics,
    front-end). Episodes are played in jitted segments of ``segment_steps`` control steps (a
    ``lax.scan``; maps quantized on the device), so an episode stops being simulated soon after
    it ends and the host never holds more than the running episodes. On an accelerator ``batch``
    episodes run at once (vmapped, one compiled shape); on the CPU one episode runs per call
    (vmapped MJX is far slower there) and each round plays only the episodes still needed.
    Stored episodes are written on background threads while the next ones play.

    Only successful episodes are stored (``n_failed`` counts the others); an episode is stored up
    to the step at which it ended. Resumable: a killed run continues from the attempts recorded
    in ``dataset.json`` (attempt ``i`` always replays the same episode, and an episode folder
    without its record is discarded, so nothing is duplicated).

    Args:
        task: ``envs.names()``.
        n_episodes: successful episodes wanted in total.
        key: a ``jax.random`` key or an int seed; attempt ``i`` uses ``fold_in(key, i)``.
        out_dir: the dataset folder.
        image_size: stored resolution of cameras, map and spectrogram (px).
        episode_steps: control steps per attempt (700 in the paper).
        batch: episodes simulated in parallel (accelerator) or per round (CPU).
        audio_rate_hz: acoustic update rate.
        seed: recorded seed (default: the int ``key``, else 0).
        env_overrides: passed to ``envs.make``.
        progress: show a progress bar.
        max_attempts: give up (DatasetError) after this many attempts (default 4 x n_episodes + 2
            batches).
        segment_steps: control steps per compiled segment (default: about 32, dividing
            ``episode_steps`` evenly).

    Returns:
        The dataset folder.
    """
    from concurrent.futures import ThreadPoolExecutor

    import jax.numpy as jnp

    if n_episodes < 1 or batch < 1 or episode_steps < 1:
        raise ValueError(
            f"n_episodes, batch and episode_steps must be >= 1, got {n_episodes}, {batch}, "
            f"{episode_steps}"
        )
    if segment_steps is not None and segment_steps < 1:
        raise ValueError(f"segment_steps must be >= 1, got {segment_steps}")
    if isinstance(key, int):
        seed = key if seed is None else seed
        key = jax.random.key(key)
    seed = 0 if seed is None else int(seed)
    root = Path(out_dir)
    meta = _open_or_create(root, task, image_size, seed, audio_rate_hz)
    max_attempts = max_attempts or 4 * n_episodes + 2 * batch
    seg = segment_steps or default_segment_steps(episode_steps)
    cache_key = (task, tuple(sorted((env_overrides or {}).items())), image_size, audio_rate_hz, seg)
    if cache_key not in _COLLECT_CACHE:
        _COLLECT_CACHE[cache_key] = _Collector(task, env_overrides, image_size, audio_rate_hz, seg)
    collector = _COLLECT_CACHE[cache_key]
    eps_dir = root / "episodes"
    if eps_dir.is_dir():
        # A folder a killed run was writing (.tmp-*), or one renamed into place whose record
        # never reached dataset.json: the attempt is replayed, so the folder goes.
        recorded = {f"{e['index']:06d}" for e in meta["episodes"]}
        for d in eps_dir.iterdir():
            if d.name not in recorded:
                shutil.rmtree(d) if d.is_dir() else d.unlink()
    bar = _progress(progress, f"collect {task}", n_episodes, len(meta["episodes"]))
    pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="s2a2-write")
    try:
        while len(meta["episodes"]) < n_episodes:
            if meta["n_attempts"] >= max_attempts:
                raise DatasetError(
                    f"{root}: only {len(meta['episodes'])} of {n_episodes} successful episodes "
                    f"after {meta['n_attempts']} attempts; the expert fails too often"
                )
            first = meta["n_attempts"]
            needed = n_episodes - len(meta["episodes"])
            n_play = batch if collector.batched else min(batch, needed, max_attempts - first)
            idx = jnp.arange(first, first + n_play)
            keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(idx)
            written: dict[int, tuple[Any, dict]] = {}
            for j, ep in collector.play(keys, episode_steps):
                if not ep["success"]:
                    meta["n_failed"] += 1
                    continue
                index = first + j
                written[index] = (pool.submit(write_episode, root, index, ep["steps"]), ep)
                if len(written) <= needed:
                    bar.advance()
            # Keep the first ``needed`` successes in attempt order (a batch can hold more).
            for n_kept, index in enumerate(sorted(written)):
                future, ep = written[index]
                path = future.result()
                if n_kept >= needed:
                    shutil.rmtree(path)
                    continue
                meta["episodes"].append(
                    {
                        "index": index,
                        "length": ep["length"],
                        "seed": seed,
                        "attempt": index,
                        "success": True,
                        "sound_id": ep["sound_id"],
                        "source_pos_start": ep["source_pos_start"],
                        "bytes": _folder_bytes(path),
                    }
                )
            meta["n_attempts"] = first + n_play
            _atomic_json(root / "dataset.json", meta)
    finally:
        pool.shutdown(wait=True)
        bar.close()
    save_stats(root, compute_stats(root, meta["episodes"]))
    meta["complete"] = True
    _atomic_json(root / "dataset.json", meta)
    return root


def default_segment_steps(episode_steps: int, target: int = 32) -> int:
    """About ``target`` control steps per compiled segment, tiling ``episode_steps`` evenly."""
    n_seg = -(-episode_steps // target)
    return -(-episode_steps // n_seg)


_COLLECT_CACHE: dict = {}

#: Per-step fields a collection segment returns (besides ``done`` and ``success``).
_REC_FIELDS = tuple(STEP_FIELDS) + ("sound_id",)


class _Collector:
    """The expert playing through the pipeline, compiled once per shape.

    ``play(keys, episode_steps)`` yields ``(j, episode)`` for each key as its episode ends (in
    any order when batched): ``episode["success"]`` and, for a success, ``length``, ``steps``
    (the :data:`STEP_FIELDS` arrays, truncated to the episode), ``sound_id`` and
    ``source_pos_start``.
    """

    def __init__(self, task, env_overrides, image_size, audio_rate_hz, segment_steps, batched=None):
        import jax.numpy as jnp

        import envs
        from envs import expert
        from s2a2_jax.pipeline import ObsConfig, Pipeline

        # On the CPU, vmapped MJX runs far slower than one environment per call (measured in
        # benchmarks/env_throughput.py), so episodes are played one at a time there, one jitted
        # control step per call: measured here (2-core CPU, 16 px) that compiles in about 60 s
        # and runs about 35 ms per step, while a scanned segment (physics substeps unrolled,
        # see ``ObsConfig.unroll_physics``) compiles in about 170 s for about 25 ms per step,
        # which only pays beyond some 10,000 steps.
        self.batched = jax.default_backend() != "cpu" if batched is None else bool(batched)
        env = envs.make(task, **(env_overrides or {}))
        obs_config = ObsConfig(
            image_size=image_size,
            audio_rate_hz=audio_rate_hz,
            unroll_physics=None if self.batched else False,
        )
        pipe = Pipeline(env, obs_config=obs_config)
        ex = expert.make_expert(env)
        self.pipeline = pipe
        self.segment_steps = int(segment_steps) if self.batched else 1

        def init(k):
            # The expert is seeded as ``envs.expert.rollout`` seeds it, so the episode is the one
            # ``expert.rollout(env, pipe.env_key(k))`` would play (physics runs once, in the
            # pipeline).
            ps = pipe.reset(k)
            return ps, ex.init(ps.env, jax.random.fold_in(pipe.env_key(k), 1))

        def record(ps, action):
            o = ps.obs
            smap, smap_rng = quantize_frames(o["spatial_map"], channels_last=True)
            spec, spec_rng = quantize_frames(o["spectrogram"], channels_last=False)
            return {
                "state": o["state"],
                "action": action,
                "source_pos": ps.env.info["source_pos"],
                "source_active": ps.env.info["source_active"],
                "rgb": o["rgb"],
                "spatial_map": smap,
                "spatial_map_range": smap_rng,
                "spectrogram": spec,
                "spectrogram_range": spec_rng,
                "sound_id": ps.env.info["sound_id"],
                "success": ps.env.metrics["success"] > 0,
                "done": ps.env.done > 0,
            }

        def act(es, env_state):
            es_new, action = ex.act(es, env_state)
            live = env_state.done <= 0
            return jax.tree.map(lambda a, b: jnp.where(live, a, b), es_new, es), action

        def body(carry, _):  # one environment
            ps, es = carry
            es_new, action = act(es, ps.env)
            rec = record(ps, action)
            ps, _ = pipe.step(ps, action)
            return (ps, es_new), rec

        def body_batch(carry, _):  # a batch in lock step, time-major records
            ps, es = carry
            es_new, action = jax.vmap(act)(es, ps.env)
            rec = jax.vmap(record)(ps, action)
            ps, _ = pipe.step_batch(ps, action)
            return (ps, es_new), rec

        def segment(carry):  # one environment, one control step (a length-1 time axis)
            carry, rec = body(carry, None)
            env_state = carry[0].env
            rec = jax.tree.map(lambda x: x[None], rec)
            return carry, rec, (env_state.done > 0, env_state.metrics["success"] > 0)

        def segment_batch(carry):
            carry, rec = jax.lax.scan(body_batch, carry, None, length=self.segment_steps)
            env_state = carry[0].env
            rec = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), rec)  # (B, S, ...)
            return carry, rec, (env_state.done > 0, env_state.metrics["success"] > 0)

        if self.batched:
            self._init = jax.jit(jax.vmap(init))
            self._segment = jax.jit(segment_batch, donate_argnums=0)
        else:
            self._init = jax.jit(init)
            self._segment = jax.jit(segment)

    def play(self, keys, episode_steps: int):
        if self.batched:
            yield from self._play(keys, episode_steps, single=False)
            return
        for j in range(keys.shape[0]):
            for _, ep in self._play(keys[j], episode_steps, single=True):
                yield j, ep

    def _play(self, keys, episode_steps: int, single: bool):
        carry = self._init(keys)
        n = 1 if single else int(keys.shape[0])
        chunks: list[dict] = []
        pending = set(range(n))
        t = 0
        while pending:
            carry, rec, fin = self._segment(carry)
            rec, fin = jax.device_get((rec, fin))
            if single:
                rec, fin = jax.tree.map(lambda x: np.asarray(x)[None], (rec, fin))
            chunks.append(rec)
            t += self.segment_steps
            for j in sorted(pending):
                if fin[0][j] or t >= episode_steps:
                    pending.discard(j)
                    yield j, self._episode(chunks, fin, j, episode_steps)

    @staticmethod
    def _episode(chunks, fin, j, episode_steps):
        done = np.concatenate([c["done"][j] for c in chunks] + [fin[0][j : j + 1]])
        success = np.concatenate([c["success"][j] for c in chunks] + [fin[1][j : j + 1]])
        # Index t of the records is the state after t actions; the last entry is the state
        # after the final segment. The episode ended at the first done state.
        ended = np.where(done[: episode_steps + 1])[0]
        if not len(ended) or not success[ended[0]]:
            return {"success": False}
        t_end = int(ended[0])
        steps = {k: np.concatenate([c[k][j] for c in chunks])[:t_end] for k in STEP_FIELDS}
        first = chunks[0]
        return {
            "success": True,
            "length": t_end,
            "steps": steps,
            "sound_id": int(first["sound_id"][j, 0]),
            "source_pos_start": np.asarray(first["source_pos"][j, 0]).tolist(),
        }


def _folder_bytes(d: Path) -> int:
    return int(sum(f.stat().st_size for f in d.iterdir()))


class _Bar:
    def __init__(self, enabled: bool, title: str, total: int, done: int):
        self._p = None
        if enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._p = Progress(
                "[progress.description]{task.description}",
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
            )
            self._p.start()
            self._t = self._p.add_task(title, total=total, completed=done)

    def advance(self, n: int = 1):
        if self._p is not None:
            self._p.advance(self._t, n)

    def close(self):
        if self._p is not None:
            self._p.stop()


def _progress(enabled: bool, title: str, total: int, done: int) -> _Bar:
    return _Bar(enabled, title, total, done)
