"""Tests of s2a2_jax.train.mesh: multi-host start-up from the environment."""

from __future__ import annotations

import pytest

from s2a2_jax.train import mesh


def test_init_distributed_reads_env(monkeypatch):
    monkeypatch.delenv("JAX_COORDINATOR_ADDRESS", raising=False)
    assert mesh.init_distributed() is False
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:12345")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES must be an integer"):
        mesh.init_distributed()


def test_fsdp_axis_rule():
    n = 4
    big = mesh.FSDP_MIN_ELEMENTS
    # the largest divisible axis past the seed axis; the seed axis itself is never split
    assert mesh.fsdp_axis((3, 8, big // 8 * 4), n) == 2
    assert mesh.fsdp_axis((8, big, 6), n) == 1
    assert mesh.fsdp_axis((3, 5 * 4, 5 * 4, big), n) == 3
    # ties go to the first axis; an axis that does not divide is skipped
    assert mesh.fsdp_axis((1, 256, 256), n) == 1
    assert mesh.fsdp_axis((1, big + 1, 8), n) == 2
    # small arrays, one device, or nothing divisible: replicated
    assert mesh.fsdp_axis((3, big - 1), n) is None
    assert mesh.fsdp_axis((3, big * 4), 1) is None
    assert mesh.fsdp_axis((1, big + 1, 3), n) is None
    assert mesh.fsdp_axis((3,), n) is None


def test_state_shardings_one_device_is_replicated():
    import jax
    import jax.numpy as jnp

    m = mesh.make_mesh(jax.devices()[:1])
    tree = {"w": jax.ShapeDtypeStruct((2, 512, 64), jnp.float32), "step": jnp.zeros((2,))}
    for shard in (False, True):
        sh = mesh.state_shardings(m, tree, shard=shard)
        assert all(s.is_fully_replicated for s in jax.tree.leaves(sh))
        assert mesh.bytes_per_device(tree, sh) == 2 * 512 * 64 * 4 + 2 * 4
