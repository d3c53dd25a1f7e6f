"""Tests of s2a2_jax.train.step: the functional step trains only nnx.Param, updates BatchNorm
statistics and leaves frozen buffers alone."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from tiny_policy import leaves, make_batches, tiny_config, to_numpy

from policies.base import OptimizerPreset
from policies.encoders import conv2d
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


def test_obs_noise_perturbs_only_the_vector_inputs_at_its_std():
    """``add_obs_noise``: the state and the diagnostic facts move by noise of the configured std
    (checked against the sample std), images and actions do not; off returns the batch as is."""
    import policies

    key = jax.random.key(3)
    for condition, noisy, still in (
        ("oracle", ("state", "objects", "truth"), ()),
        ("s2a2", ("state",), ("rgb", "spatial_map", "spectrogram")),
    ):
        cfg = policies.config("act", preset="ci", condition=condition)
        batch = step_lib.preprocess_batch(cfg, cfg.fake_batch(256, jax.random.key(1)), False)
        assert step_lib.add_obs_noise(cfg, batch, key) is batch  # obs_noise 0: off
        out = step_lib.add_obs_noise(cfg.replace(obs_noise=0.3), batch, key)
        for name in noisy:
            d = np.asarray(out["obs"][name] - batch["obs"][name]).ravel()
            assert d.size >= 256 and abs(d.std() / 0.3 - 1) < 0.15, (name, d.std())
            assert abs(d.mean()) < 0.1
        for name in still:
            np.testing.assert_array_equal(out["obs"][name], batch["obs"][name])
        for name in ("actions", "action_is_pad"):
            np.testing.assert_array_equal(out[name], batch[name])
        # the keys draw independent noise per input, and another step key other noise
        again = step_lib.add_obs_noise(cfg.replace(obs_noise=0.3), batch, jax.random.key(4))
        assert not np.allclose(again["obs"]["state"], out["obs"]["state"])
    with pytest.raises(ValueError, match="obs_noise must be a finite std >= 0, got -0.1"):
        policies.config("act", preset="ci", obs_noise=-0.1)


def test_train_step_takes_its_loss_on_the_noisy_batch():
    """With ``obs_noise`` the step's loss is the model's loss on ``add_obs_noise``'s batch (the
    same step key), not on the clean one; without it, on the clean batch."""
    cfg = tiny_config()
    graphdef, state = step_lib.init_state(cfg, jax.random.key(0))
    batch = make_batches(cfg, 1)[0]
    key = jax.random.key(9)

    def loss_on(c, b):
        model = nnx.merge(graphdef, state.params, state.rest, copy=True)
        return float(model.loss(step_lib.preprocess_batch(c, b, False), key)[0])

    def step_loss(c):
        tx = optim.make_optimizer(c, total_steps=10)
        fn = step_lib.make_train_step(graphdef, tx, cfg=c, jit=False)
        return float(fn(state, tx.init(state.params), batch, key)[2]["loss"])

    noisy_cfg = cfg.replace(obs_noise=0.5)
    noisy = step_lib.add_obs_noise(noisy_cfg, step_lib.preprocess_batch(cfg, batch, False), key)
    assert step_loss(cfg) == pytest.approx(loss_on(cfg, batch), rel=1e-5)
    assert step_loss(noisy_cfg) == pytest.approx(loss_on(noisy_cfg, noisy), rel=1e-5)
    assert abs(step_loss(noisy_cfg) - step_loss(cfg)) > 1e-4


def _conv_seed_step(state, opt_state, batch, key):
    """A one-seed step of two convolutions with their own kernels: SGD on a squared error (the
    second layer's input differs per seed even when the batch is shared)."""

    def loss(p):
        y = conv2d(jnp.tanh(conv2d(batch["x"], p["w1"], 2, 1)), p["w2"], 1, 1)
        return jnp.mean((y - jax.random.normal(key, y.shape)) ** 2)

    value, g = jax.value_and_grad(loss)(state.params)
    params = jax.tree.map(lambda p, d: p - 0.1 * d, state.params, g)
    return state.replace(params=params, step=state.step + 1), opt_state, {"loss": value}


@pytest.mark.parametrize("per_seed_batch", [True, False])
def test_seed_batching_forms_make_the_same_updates_without_grouped_convolutions(per_seed_batch):
    """Under vmap the seeds' convolutions (kernels differing per seed) are grouped
    convolutions; the map form has only plain ones, the matmul form none (batched matmuls), and
    both give the vmapped form's updates and losses."""
    n = 3
    ks = jax.random.split(jax.random.key(0), 4)
    state = step_lib.TrainState(
        {
            "w1": jax.random.normal(ks[0], (n, 3, 3, 2, 4)),
            "w2": jax.random.normal(ks[3], (n, 3, 3, 4, 4)),
        },
        {},
        jnp.zeros((n,), jnp.int32),
        jnp.full((n,), -1, jnp.int32),
    )
    shape = (n, 2, 6, 6, 2) if per_seed_batch else (2, 6, 6, 2)
    batch = {"x": jax.random.normal(ks[1], shape)}
    keys = jax.random.split(ks[2], n)
    out, text = {}, {}
    for form in step_lib.SEED_BATCHING:
        fn = jax.jit(
            step_lib.make_multi_seed_step(
                _conv_seed_step, n_seeds=n, per_seed_batch=per_seed_batch, seed_batching=form
            )
        )
        text[form] = fn.lower(state, {}, batch, keys).as_text()
        out[form] = jax.tree.map(np.asarray, fn(state, {}, batch, keys))
    groups = {
        f: [int(g) for g in re.findall(r"feature_group_count = (\d+)", t)] for f, t in text.items()
    }
    assert groups["vmap"] and max(groups["vmap"]) == n
    assert groups["map"] and max(groups["map"]) == 1
    assert groups["matmul"] == [] and "dot_general" in text["matmul"]
    s_v, _, m_v = out["vmap"]
    for form in ("map", "matmul"):
        s_f, _, m_f = out[form]
        for name in ("w1", "w2"):
            np.testing.assert_allclose(s_f.params[name], s_v.params[name], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(m_f["loss"], m_v["loss"], rtol=1e-5)
        np.testing.assert_array_equal(s_f.step, np.ones(n))
        # the seeds differ (distinct kernels and keys): a form that reused one would fail here
        assert not np.allclose(m_f["loss"][0], m_f["loss"][1])
    with pytest.raises(ValueError, match=r"unknown seed_batching 'loop'; valid: vmap, map, matmul"):
        step_lib.make_multi_seed_step(
            _conv_seed_step, n_seeds=n, per_seed_batch=True, seed_batching="loop"
        )
