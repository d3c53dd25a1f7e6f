"""Demonstration datasets: the on-disk format, its reader, statistics and the training sampler.

Modules, each importing only those listed before it, ``s2a2_jax.vocab``, numpy and the
standard library (no simulator, no audio, no pipeline; jax only when a jax array is quantized):

* :mod:`~s2a2_jax.data.schema`: format name and version, stored fields, folder layout, the
  checks of a ``dataset.json`` record, :class:`DatasetError`.
* :mod:`~s2a2_jax.data.chunked`: the ``.chk`` codec and the per-frame uint8 quantization.
* :mod:`~s2a2_jax.data.stats`: normalization statistics (``stats.npz``).
* :mod:`~s2a2_jax.data.format`: atomic writes of records and episodes, :class:`Dataset`.
* :mod:`~s2a2_jax.data.sampler`: :func:`window_indices` and the prefetching :class:`Sampler`.
* :mod:`~s2a2_jax.data.device_sampler`: :class:`DeviceSampler`, the same batches gathered on
  the accelerator from the dataset held in its memory. It imports JAX, so it is not imported
  here: ``from s2a2_jax.data.device_sampler import DeviceSampler``.
* :mod:`~s2a2_jax.data.split`: held-out demonstrations (a deterministic episode split, a view of
  some episodes, the fixed validation batches).

Collection (the scripted expert playing through the simulator) is :mod:`s2a2_jax.collect`.
"""

from s2a2_jax.data.chunked import (
    CHUNK_MAGIC,
    ChunkedArray,
    dequantize_frames,
    quantize_frames,
    write_chunked,
)
from s2a2_jax.data.format import Dataset, atomic_json, dataset_dir, write_episode
from s2a2_jax.data.sampler import Sampler, window_indices
from s2a2_jax.data.schema import (
    FORMAT,
    OBS_KEYS,
    OPTIONAL_FIELDS,
    RANGE_OF,
    STEP_FIELDS,
    VERSION,
    DatasetError,
)
from s2a2_jax.data.stats import compute_stats, load_stats, save_stats

__all__ = [
    "CHUNK_MAGIC",
    "FORMAT",
    "OBS_KEYS",
    "OPTIONAL_FIELDS",
    "RANGE_OF",
    "STEP_FIELDS",
    "VERSION",
    "ChunkedArray",
    "Dataset",
    "DatasetError",
    "Sampler",
    "atomic_json",
    "compute_stats",
    "dataset_dir",
    "dequantize_frames",
    "load_stats",
    "quantize_frames",
    "save_stats",
    "window_indices",
    "write_chunked",
    "write_episode",
]
