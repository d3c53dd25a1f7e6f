"""Training batches gathered on the accelerator from a dataset held in its memory.

The host :class:`~s2a2_jax.data.sampler.Sampler` decompresses every sampled frame on host
threads and sends float32 batches to the device: at the paper's scale (two 224 px cameras) that
is about 1 ms of host work per sample and four bytes per stored one. :class:`DeviceSampler`
loads the stored arrays once, still quantized (uint8 frames and maps, their per-frame ranges),
into the device's memory, and each batch is then one jitted gather and dequantization on the
device: the host draws only the indices (the host sampler's own, so both samplers give the same
batches, and a run resumes the same with either).

This module imports JAX (the rest of :mod:`s2a2_jax.data` does not).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from s2a2_jax.data.chunked import ChunkedArray
from s2a2_jax.data.sampler import Sampler
from s2a2_jax.data.schema import RANGE_OF, DatasetError, has_channels

if TYPE_CHECKING:
    from s2a2_jax.data.format import Dataset

#: Share of the device's memory the dataset may take when ``--sampler auto`` chooses. The
#: paper's L&I dataset (200 demonstrations at 224 px) takes 24.9 GB of its training split
#: (measured on an H200); ACT's paper-preset step at batch 8 x 3 seeds needs a few GB beside it.
AUTO_MEMORY_SHARE = 0.5


def fields_of(obs_keys: Sequence[str]) -> tuple[str, ...]:
    """The stored fields a sampler of ``obs_keys`` reads: each key, its range field for the
    quantized features, and ``action``."""
    out = []
    for k in obs_keys:
        out.append(k)
        if k in RANGE_OF:
            out.append(RANGE_OF[k])
    return (*out, "action")


def dataset_bytes(dataset: Dataset, obs_keys: Sequence[str]) -> int:
    """Bytes the fields :func:`fields_of` ``obs_keys`` take uncompressed, over all episodes."""
    total = 0
    for i in range(len(dataset)):
        arrs = dataset.stored(i)
        for name in fields_of(obs_keys):
            a = arrs[name]
            total += math.prod(a.shape) * np.dtype(a.dtype).itemsize
    return total


def device_memory_limit(device: jax.Device) -> int | None:
    """The bytes the device's allocator may use (None where the backend does not say)."""
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    return None if not stats else stats.get("bytes_limit")


def choose_sampler(choice: str, dataset: Dataset, obs_keys: Sequence[str], device=None) -> str:
    """``host`` or ``device`` for ``--sampler choice`` (``auto``, ``host`` or ``device``).

    ``auto`` picks ``device`` on an accelerator (GPU, TPU) of a single-process run when the
    dataset takes at most :data:`AUTO_MEMORY_SHARE` of its memory, else ``host``. On a CPU
    backend it picks ``host``: there the step is compute-bound and both samplers train at the
    same rate (ACT, quick preset, 2 cores: 18-20 steps/s either way), and the host sampler
    needs no copy of the dataset in memory.

    Raises:
        ValueError: an unknown choice; ``device`` in a multi-process run.
    """
    if choice not in ("auto", "host", "device"):
        raise ValueError(f"--sampler must be one of auto, host, device; got {choice!r}")
    if choice == "device" and jax.process_count() > 1:
        raise ValueError(
            f"--sampler device holds the dataset on one process's device; this run has "
            f"{jax.process_count()} processes: use --sampler host"
        )
    if choice != "auto":
        return choice
    if jax.process_count() > 1:
        return "host"
    device = device or jax.local_devices()[0]
    limit = device_memory_limit(device)
    if device.platform == "cpu" or limit is None:
        return "host"
    return "device" if dataset_bytes(dataset, obs_keys) <= AUTO_MEMORY_SHARE * limit else "host"


def _load_field(dataset: Dataset, name: str, starts: np.ndarray, pool) -> np.ndarray:
    """Field ``name`` of every episode, concatenated (decompressed on ``pool``'s threads)."""
    first = dataset.stored(0)[name]
    out = np.empty((int(starts[-1]), *first.shape[1:]), np.dtype(first.dtype))

    def fill(i):
        a = dataset.stored(i)[name]
        out[starts[i] : starts[i + 1]] = a.read_all() if isinstance(a, ChunkedArray) else a

    list(pool.map(fill, range(len(dataset))))
    return out


def _gather(store: dict, obs_idx, act_idx, pad, obs_keys: tuple[str, ...]) -> dict:
    """The batch of flat step indices ``obs_idx`` (..., n_obs) and ``act_idx`` (..., horizon),
    dequantized as the host sampler does (``rgb / 255``, ``lo + q * ((hi - lo) / 255)``)."""
    obs = {}
    for k in obs_keys:
        v = store[k][obs_idx]
        if k in RANGE_OF:
            rng = store[RANGE_OF[k]][obs_idx]
            lo, hi = rng[..., 0], rng[..., 1]
            tail = (None, None, slice(None)) if has_channels(k) else (None, None)
            lo, hi = lo[(..., *tail)], hi[(..., *tail)]
            v = lo + v.astype(jnp.float32) * ((hi - lo) / 255.0)
        elif k == "rgb":
            v = v.astype(jnp.float32) / 255.0
        obs[k] = v.astype(jnp.float32)
    return {
        "obs": obs,
        "actions": store["action"][act_idx].astype(jnp.float32),
        "action_is_pad": pad,
    }


class DeviceSampler(Sampler):
    """:class:`~s2a2_jax.data.sampler.Sampler`'s batches, gathered on the device.

    The same arguments and the same batches (batch ``i`` of a seed reads the same stored steps;
    values equal to float32 rounding), as ``jax.Array`` s on ``device``. The dataset's fields
    are read once here (threads decompress the episodes) and kept on the device quantized.

    Args:
        dataset, obs_keys, batch_size, n_obs, horizon, seed, exec_start, seeds: as for
            :class:`~s2a2_jax.data.sampler.Sampler`.
        device: where the dataset lives and batches are gathered (default: the first local
            device).
        max_bytes: refuse a dataset larger than this (default: the device's memory limit where
            the backend reports one).
        threads: decompression threads while loading.

    Raises:
        ValueError: as the host sampler; the dataset does not fit ``max_bytes``.
    """

    def __init__(
        self,
        dataset: Dataset,
        obs_keys,
        batch_size: int,
        n_obs: int,
        horizon: int,
        seed: int = 0,
        exec_start: int = 0,
        seeds: Sequence[int] | None = None,
        device=None,
        max_bytes: int | None = None,
        threads: int = 8,
    ):
        super().__init__(
            dataset,
            obs_keys,
            batch_size,
            n_obs,
            horizon,
            seed=seed,
            exec_start=exec_start,
            seeds=seeds,
            prefetch=0,
            workers=1,
        )
        self.device = device or jax.local_devices()[0]
        self.nbytes = dataset_bytes(dataset, self.obs_keys)
        limit = max_bytes if max_bytes is not None else device_memory_limit(self.device)
        if limit is not None and self.nbytes > limit:
            raise DatasetError(
                f"{dataset.root}: the dataset's {self.nbytes / 1e9:.2f} GB do not fit the "
                f"{limit / 1e9:.2f} GB of {self.device}: use the host sampler (--sampler host)"
            )
        starts = self._cum
        store = {}
        with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
            for name in fields_of(self.obs_keys):
                host = _load_field(dataset, name, starts, pool)
                store[name] = jax.device_put(host, self.device)
                del host
        self.store = store
        keys = self.obs_keys
        self._gather = jax.jit(lambda st, o, a, p: _gather(st, o, a, p, keys))

    def _flat(self, seed: int, i: int):
        ep, obs_idx, act_idx, pad = self.indices(seed, i)
        base = self._cum[ep][:, None]
        return (obs_idx + base).astype(np.int32), (act_idx + base).astype(np.int32), pad

    def batch(self, i: int) -> dict:
        """Batch ``i`` as device arrays (with ``seeds``, one batch per seed stacked on a leading
        axis), the values :meth:`Sampler.batch` gives."""
        if self.seeds is None:
            o, a, p = self._flat(self.seed, i)
        else:
            flat = [self._flat(s, i) for s in self.seeds]
            o, a, p = (np.stack([f[j] for f in flat]) for j in range(3))
        o, a, p = jax.device_put((o, a, p), self.device)
        return self._gather(self.store, o, a, p)

    def iterate(self, start: int = 0, stop: int | None = None):
        """Batches ``start, start + 1, ...``; each is dispatched to the device asynchronously,
        so no host threads are needed to stay ahead of the training step."""
        i = start
        while stop is None or i < stop:
            yield self.batch(i)
            i += 1
