"""Tests of s2a2_jax.train.step: the functional step trains only nnx.Param, updates BatchNorm
statistics and leaves frozen buffers alone."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx
from tiny_policy import leaves, make_batches, tiny_config, to_numpy

from policies.base import OptimizerPreset
from s2a2_jax.train import optim
from s2a2_jax.train import step as step_lib


def test_train_step_trains_params_only_and_updates_batch_stats():
    opt = OptimizerPreset(name="adamw", lr=1e-2, weight_decay=0.1, schedule="constant")
    cfg = tiny_config(optimizer=opt)
    graphdef, state = step_lib.init_state(cfg, jax.random.key(0))
    tx = optim.make_optimizer(cfg, total_steps=10)
    opt_state = tx.init(state.params)
    before = jax.tree.map(to_numpy, state)
    step = step_lib.make_train_step(graphdef, tx, cfg=cfg, schedule=optim.lr_schedule(cfg, 10))
    batch = make_batches(cfg, 1)[0]
    new, opt_state, metrics = step(state, opt_state, batch, jax.random.key(5))
    flat = dict(nnx.to_flat_state(new.rest))
    old_flat = dict(nnx.to_flat_state(before.rest))
    # frozen Buffer untouched (even with weight decay), running BatchNorm stats moved
    np.testing.assert_array_equal(
        flat[("frozen_scale",)].get_value(), old_flat[("frozen_scale",)].get_value()
    )
    assert not np.allclose(flat[("bn", "mean")].get_value(), old_flat[("bn", "mean")].get_value())
    for a, b in zip(leaves(new.params), leaves(before.params), strict=True):
        assert not np.allclose(a, b)
    assert int(new.step) == 1 and int(new.nonfinite_step) == -1
    assert set(metrics) >= {"loss", "l1", "grad_norm", "lr"}
    assert float(metrics["lr"]) == pytest.approx(1e-2)
    assert np.isfinite(float(metrics["loss"]))


def test_vqvae_phase_runs_on_its_own_budget():
    """VQ-BeT's RQ-VAE steps come before the run's --steps, which all go to the policy."""
    import policies
    from s2a2_jax.config import RunConfig
    from s2a2_jax.run import run_steps_of
    from s2a2_jax.train.step import phase_bounds, phases_of, run_steps

    phases = phases_of(policies.config("vqbet", preset="paper"))
    assert [p.name for p in phases] == ["vqvae", "policy"] and phases[0].steps == 20_000
    total = run_steps(phases, 100_000)
    assert total == 120_000
    (v0, v1), (p0, p1) = phase_bounds(phases, total)
    assert (v1 - v0, p1 - p0) == (20_000, 100_000)
    cfg = RunConfig(preset="ci", policy="vqbet", steps=7).resolve()
    n_vq = phases_of(cfg.policy_config())[0].steps
    total, text = run_steps_of(cfg)
    assert total == n_vq + 7 and text == f"{total} steps (vqvae {n_vq} + policy 7)"
    # A single-phase policy trains exactly --steps.
    assert run_steps_of(RunConfig(preset="ci", policy="act", steps=7).resolve()) == (7, "7 steps")
