"""Device layout of training: multi-host start-up, the ``("data",)`` mesh, and batch sharding.

By default parameters and optimizer state are replicated over the mesh; the batch is split along
its batch axis (axis 0, or axis 1 when batches carry a leading seed axis), so XLA inserts the
gradient all-reduce. In a multi-process run each process feeds its own ``B / n_processes`` slice
of the global batch.

Sharded state (FSDP-style, :func:`state_shardings` with ``shard=True``): every large array of
the parameters and the optimizer state is split over the ``"data"`` axis along one of its
dimensions, so each device keeps ``1 / n_devices`` of it; XLA gathers a parameter where the step
uses it and reduce-scatters its gradient. The result of a step is the same as replicated.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P


def init_distributed() -> bool:
    """Calls ``jax.distributed.initialize`` when ``JAX_COORDINATOR_ADDRESS`` is set.

    ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` (integers) are passed on when set; otherwise
    ``jax.distributed`` detects them from the cluster environment (SLURM, Open MPI, ...). Must
    run before any other JAX computation. Idempotent.

    Returns:
        True when this process is (now) part of a multi-process run.

    Raises:
        ValueError: ``JAX_NUM_PROCESSES`` or ``JAX_PROCESS_ID`` is not an integer.
    """
    if jax.distributed.is_initialized():
        return True
    address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    if not address:
        return False
    kw: dict[str, Any] = {"coordinator_address": address}
    for env, name in (("JAX_NUM_PROCESSES", "num_processes"), ("JAX_PROCESS_ID", "process_id")):
        v = os.environ.get(env)
        if v is not None:
            try:
                kw[name] = int(v)
            except ValueError:
                raise ValueError(f"{env} must be an integer, got {v!r}") from None
    try:
        jax.distributed.initialize(**kw)
    except RuntimeError as e:
        raise RuntimeError(
            f"jax.distributed.initialize({kw}) failed: {e}. Call "
            "s2a2_jax.train.init_distributed() at program start, before any JAX computation."
        ) from e
    return True


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis ``"data"`` over ``devices`` (default: all devices of all hosts)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("make_mesh needs at least one device")
    return Mesh(np.asarray(devices), ("data",))


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding of parameters, optimizer state and keys: a full copy on every device."""
    return NamedSharding(mesh, P())


FSDP_MIN_ELEMENTS = 2**14
"""Arrays with fewer elements per seed than this stay replicated when the state is sharded
(biases, norms, counters: splitting them saves little and costs one collective each)."""


def fsdp_axis(shape: Sequence[int], n_devices: int, *, skip: int = 1) -> int | None:
    """The axis of an array of ``shape`` that sharded state splits over ``n_devices``.

    The largest axis at or after ``skip`` (the seed axis is never split) whose length divides
    by ``n_devices`` (the first of equal ones); None (replicate) when there is one device, the
    array has fewer than :data:`FSDP_MIN_ELEMENTS` elements past ``skip``, or no axis divides.
    """
    dims = [int(d) for d in shape[skip:]]
    if n_devices <= 1 or not dims or int(np.prod(dims)) < FSDP_MIN_ELEMENTS:
        return None
    best = None
    for i, d in enumerate(dims):
        if d % n_devices == 0 and (best is None or d > dims[best]):
            best = i
    return None if best is None else best + skip


def state_shardings(mesh: Mesh, tree: Any, *, shard: bool, skip: int = 1) -> Any:
    """The sharding of every leaf of ``tree`` (arrays or ``jax.ShapeDtypeStruct``\\ s):
    replicated, or with ``shard`` split over ``"data"`` along :func:`fsdp_axis`. ``skip`` leading
    axes (the seed axis) are never split."""
    n = mesh.devices.size

    def one(x):
        axis = fsdp_axis(np.shape(x), n, skip=skip) if shard else None
        if axis is None:
            return NamedSharding(mesh, P())
        return NamedSharding(mesh, P(*([None] * axis), "data"))

    return jax.tree.map(one, tree)


def bytes_per_device(tree: Any, shardings: Any) -> int:
    """Bytes that one device holds of ``tree`` (arrays or ``jax.ShapeDtypeStruct``\\ s) placed
    with ``shardings`` (a tree of the same structure, as from :func:`state_shardings`)."""
    total = 0
    for x, s in zip(jax.tree.leaves(tree), jax.tree.leaves(shardings), strict=True):
        total += int(np.prod(s.shard_shape(tuple(np.shape(x))))) * np.dtype(x.dtype).itemsize
    return total


def batch_sharding(mesh: Mesh, per_seed: bool = False) -> NamedSharding:
    """The sharding of a batch: axis ``B`` of ``(B, ...)``, or of ``(S, B, ...)`` when
    ``per_seed``, split over the mesh's ``"data"`` axis."""
    return NamedSharding(mesh, P(None, "data") if per_seed else P("data"))


def host_batch(batch: Mapping[str, Any]) -> dict[str, Any]:
    """Host numpy view of a batch (float64 -> float32; every other dtype kept); ``jax.Array``
    leaves (a batch gathered on the device) stay where they are."""

    def conv(x):
        if isinstance(x, jax.Array):
            return x
        a = np.asarray(x)
        return a.astype(np.float32) if a.dtype == np.float64 else a

    return jax.tree.map(conv, dict(batch))


def shard_batch(
    batch: Mapping[str, Any], sharding: NamedSharding, *, n_seeds: int, per_seed: bool
) -> Any:
    """Puts a host batch on the devices of ``sharding`` (from :func:`batch_sharding`).

    Args:
        batch: nested dict of arrays, ``(B, ...)`` leaves, or ``(S, B, ...)`` when ``per_seed``;
            in a multi-process run, this process's slice of the global batch.
        sharding: the batch sharding over the data mesh.
        n_seeds: ``S``, checked against the leading axis when ``per_seed``.
        per_seed: the leaves carry a leading seed axis.

    Returns:
        The batch as global ``jax.Array``\\ s (float64 leaves as float32).

    Raises:
        ValueError: a leaf lacks the seed axis, or the global batch size does not divide by the
            number of devices of the mesh.
    """
    host = host_batch(batch)
    n_dev = sharding.mesh.devices.size
    axis = 1 if per_seed else 0
    for path, x in jax.tree_util.tree_leaves_with_path(host):
        if per_seed and (x.ndim < 2 or x.shape[0] != n_seeds):
            raise ValueError(
                f"batch_per_seed: batch{jax.tree_util.keystr(path)} must have a leading "
                f"seed axis of {n_seeds}, got shape {x.shape}"
            )
        global_b = x.shape[axis] * jax.process_count()
        if global_b % n_dev:
            raise ValueError(
                f"global batch size {global_b} (batch{jax.tree_util.keystr(path)}) must be "
                f"divisible by the {n_dev} devices of the data mesh"
            )
    if jax.process_count() == 1:  # one batched transfer (device arrays: moved on the devices)
        return jax.device_put(host, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), host)
