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
