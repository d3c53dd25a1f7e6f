"""The ``.chk`` codec (arrays compressed row-block by row-block, read back row by row) and the
per-frame uint8 quantization of the acoustic features.

A ``.chk`` file is ``b"S2A2CHK1"``, an 8-byte little-endian header length, a JSON header (dtype,
shape, rows per chunk, codec, byte offset, length and CRC-32 of every chunk), then the chunks. Each
chunk is read on its own (random access, no full load), so training streams datasets far larger
than RAM; rendered frames compress well (flat shading). ``benchmarks/collect.py`` reports the
bytes per step, and so the size of the paper's largest setting (200 episodes x 700 steps, two
224 px cameras, 4-channel map and spectrogram).
"""

from __future__ import annotations

import json
import os
import struct
import threading
import zlib
from pathlib import Path

import numpy as np

from s2a2_jax.data.schema import DatasetError

CHUNK_MAGIC = b"S2A2CHK1"
#: Decompressed chunks each open file keeps (the cache is dropped when it grows past this).
_CACHE_CHUNKS = 8


def write_chunked(path: Path, array: np.ndarray, rows_per_chunk: int = 1, level: int = 1) -> None:
    """Writes ``array`` as a chunked file, compressed row-block by row-block, atomically.

    Args:
        path: the ``.chk`` file (written as ``<path>.tmp``, then renamed into place).
        array: (T, ...) any dtype, at least one axis.
        rows_per_chunk: rows of the first axis per compressed chunk.
        level: zlib compression level.

    Raises:
        ValueError: ``array`` is a scalar.
    """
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

    Safe to read from several threads (the chunk cache is locked).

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
            if len(self._cache) > _CACHE_CHUNKS:
                self._cache.clear()
            self._cache[c] = arr
        return arr

    def rows(self, idx: np.ndarray) -> np.ndarray:
        """Rows ``idx`` (any integer array) as one array of shape ``idx.shape + row_shape``.

        Raises:
            IndexError: an index outside ``[0, len(self))``.
            DatasetError: a chunk read fails its CRC.
        """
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


def quantize_frames(x, channels_last: bool):
    """Quantizes frames to uint8 between each frame's (and channel's) min and max.

    Works on numpy and on jax arrays (the collector quantizes on the device); jax is imported
    only for a jax input.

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
        channels_last: as for :func:`quantize_frames`.

    Returns:
        float32 of the shape of ``q``.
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
