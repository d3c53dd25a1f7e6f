"""pi0-style policy: block attention mask, KV cache, Euler sampler, flow matching, learning test."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

import policies
from policies import base
from policies.pi0 import (
    euler_integrate,
    flow_matching_targets,
    make_attn_mask,
    sample_flow_time,
)
from policies.pi0_blocks import RMSNorm, apply_rope


@pytest.fixture(scope="module")
def tiny():
    cfg = policies.config("pi0", "ci", "s2a2")
    return cfg, cfg.create(jax.random.key(0))


def test_attention_mask_has_the_pi0_block_pattern(tiny):
    cfg, model = tiny
    lp, h = cfg.prefix_len, cfg.horizon
    mask = np.asarray(model.attn_mask(2))
    n = lp + 1 + h
    assert mask.shape == (2, n, n)
    want = np.zeros((n, n), bool)
    for i in range(n):
        for j in range(n):
            if i < lp:  # prefix: bidirectional over the prefix only
                want[i, j] = j < lp
            elif i == lp:  # state token: the prefix and itself
                want[i, j] = j <= lp
            else:  # action tokens: everything
                want[i, j] = True
    np.testing.assert_array_equal(mask[0], want)
    np.testing.assert_array_equal(mask[1], want)
    # The generic rule also drops padded tokens as queries and keys.
    valid = jnp.asarray([[True, True, False, True]])
    m = np.asarray(make_attn_mask(valid, jnp.asarray([0, 0, 1, 1])))[0]
    np.testing.assert_array_equal(m[:, 2], False)
    np.testing.assert_array_equal(m[2], False)
    np.testing.assert_array_equal(m[[0, 1]][:, [0, 1, 3]], [[1, 1, 0], [1, 1, 0]])


def test_backbone_respects_the_mask(tiny):
    """Changing the noised actions changes nothing in the prefix or the state token."""
    cfg, model = tiny
    obs = cfg.fake_obs(2, jax.random.key(1))

    @jax.jit
    def run(obs, x_t):
        xp = model.embed_prefix(obs)
        xs, _ = model.embed_suffix(obs["state"][:, -1], x_t, jnp.full((2,), 0.5))
        lp, ls = xp.shape[1], xs.shape[1]
        pos = jnp.broadcast_to(jnp.arange(lp + ls), (2, lp + ls))
        return model.backbone(xp, xs, pos[:, :lp], pos[:, lp:], model.attn_mask(2))[:2]

    shape = (2, cfg.horizon, cfg.max_action_dim)
    outs = [run(obs, jax.random.normal(jax.random.key(seed), shape)) for seed in (2, 3)]
    (p1, s1), (p2, s2) = outs
    np.testing.assert_array_equal(np.asarray(p1), np.asarray(p2))
    np.testing.assert_allclose(np.asarray(s1[:, 0]), np.asarray(s2[:, 0]), atol=1e-6)
    assert float(jnp.abs(s1[:, 1:] - s2[:, 1:]).max()) > 1e-3


def test_kv_cache_equals_full_recomputation(tiny):
    cfg, model = tiny
    obs = cfg.fake_obs(3, jax.random.key(4))
    x_t = jax.random.normal(jax.random.key(5), (3, cfg.horizon, cfg.max_action_dim))
    t = jnp.asarray([0.9, 0.5, 0.1])

    @jax.jit
    def both(obs, x_t, t):
        full = model.velocity_full(obs, x_t, t)
        cached = model.velocity_cached(model.prefix_kv(obs), obs["state"][:, -1], x_t, t)
        a_cache = model.sample_actions(obs, jax.random.key(6))
        a_full = model.sample_actions(obs, jax.random.key(6), use_cache=False)
        return full, cached, a_cache, a_full

    full, cached, a_cache, a_full = both(obs, x_t, t)
    assert float(jnp.abs(full).max()) > 1e-2
    np.testing.assert_allclose(np.asarray(cached), np.asarray(full), atol=1e-5, rtol=1e-5)
    assert a_cache.shape == (3, cfg.horizon, cfg.d_action)
    np.testing.assert_allclose(np.asarray(a_cache), np.asarray(a_full), atol=1e-4, rtol=1e-4)


def test_euler_integrates_a_linear_field_exactly(rng):
    """v(x, t) = (x - a) / t is linear in x with straight trajectories x_t = t e + (1 - t) a:
    Euler steps follow them exactly, so 10 steps from x_1 = e land on a."""
    a = jnp.asarray(rng.normal(size=(4, 6, 3)), jnp.float32)
    e = jnp.asarray(rng.normal(size=(4, 6, 3)), jnp.float32)
    vel = lambda x, t: (x - a) / t[:, None, None]
    for n in (1, 10):
        np.testing.assert_allclose(np.asarray(euler_integrate(vel, e, n)), np.asarray(a), atol=1e-5)
    # A field that is not constant along trajectories is *not* integrated exactly: numpy Euler
    # reference for dx/dt = -x (the exact solution is e * exp(1) at t = 0).
    x = np.asarray(e, np.float64)
    for _ in range(10):
        x = x + (-0.1) * (-x)
    got = np.asarray(euler_integrate(lambda x, t: -x, e, 10))
    np.testing.assert_allclose(got, x, rtol=1e-5)
    assert np.abs(got - np.asarray(e) * np.e).max() > 1e-2


def test_flow_matching_targets_and_time_distribution():
    a = jnp.ones((2, 3, 4))
    e = -jnp.ones((2, 3, 4))
    x, u = flow_matching_targets(a, e, jnp.asarray([0.25, 1.0]))
    np.testing.assert_allclose(np.asarray(x[0]), 0.25 * -1 + 0.75 * 1)
    np.testing.assert_allclose(np.asarray(x[1]), -1.0)
    np.testing.assert_allclose(np.asarray(u), -2.0)
    t = np.asarray(sample_flow_time(jax.random.key(0), 20_000))
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1): mean 0.6, P(b < 0.5) = 0.5 ** 1.5.
    assert abs(t.mean() - (0.999 * 0.6 + 0.001)) < 0.01
    assert abs((t < 0.999 * 0.5 + 0.001).mean() - 0.5**1.5) < 0.01


def test_rope_depends_only_on_relative_position(rng):
    q = jnp.asarray(rng.normal(size=(1, 1, 1, 16)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(1, 1, 1, 16)), jnp.float32)
    dot = lambda m, n: float(
        jnp.sum(apply_rope(q, jnp.asarray([[m]])) * apply_rope(k, jnp.asarray([[n]])))
    )
    assert abs(dot(3, 1) - dot(12, 10)) < 1e-4
    assert abs(dot(3, 1) - dot(1, 3)) > 1e-3
    np.testing.assert_allclose(np.asarray(apply_rope(q, jnp.asarray([[0]]))), np.asarray(q))


def test_rmsnorm_matches_numpy(rng):
    x = rng.normal(size=(3, 8)).astype(np.float32)
    norm = RMSNorm(8)
    norm.scale[...] = jnp.asarray(rng.normal(size=8), jnp.float32)
    want = x / np.sqrt((x**2).mean(-1, keepdims=True) + 1e-6) * (1 + np.asarray(norm.scale[...]))
    np.testing.assert_allclose(np.asarray(norm(jnp.asarray(x))), want, rtol=1e-5, atol=1e-6)


def test_bf16_and_remat_match_float32():
    # baseline inputs (ViT + backbone) keep the two compiles small.
    cfg32 = policies.config("pi0", "ci", "baseline")
    cfg16 = policies.config("pi0", "ci", "baseline", dtype="bfloat16", remat=True)
    batch = cfg32.fake_batch(2, jax.random.key(1))
    key = jax.random.key(3)
    out = []
    for cfg in (cfg32, cfg16):
        graphdef, params, rest = base.split(cfg.create(jax.random.key(0)))
        lossf = lambda p, graphdef=graphdef, rest=rest: nnx.merge(graphdef, p, rest).loss(
            batch, jax.random.key(2)
        )[0]
        loss, grads = jax.jit(jax.value_and_grad(lossf))(params)
        out.append((float(loss), optax.global_norm(grads), params))
    # Inference with remat on (the Euler loop is a lax.scan) runs and gives finite actions.
    act = jax.jit(lambda p: nnx.merge(graphdef, p, rest).sample_actions(batch["obs"], key))(params)
    assert act.shape == (2, cfg16.horizon, cfg16.d_action) and np.isfinite(np.asarray(act)).all()
    (l32, g32, p32), (l16, g16, p16) = out
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(p16))  # params stay float32
    assert np.isfinite(l16) and np.isfinite(float(g16))
    assert abs(l16 - l32) < 0.05 * abs(l32)
    assert abs(float(g16) - float(g32)) < 0.1 * float(g32)


def test_paper_preset_has_the_pretrained_shapes():
    cfg = policies.config("pi0", "paper", depth=1, vit_depth=1)
    model = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    layer = model.backbone.layers[0]
    # Gemma-2B layer: q 2048x2048, kv 2048x2x256, o 2048x2048, gated MLP 3x2048x16384, 2 norms.
    assert base.count_params(nnx.state(layer.prefix, nnx.Param)) == (
        2048 * 2048 * 2 + 2048 * 512 + 3 * 2048 * 16384 + 2 * 2048
    )
    # Gemma-300M expert layer: width 1024, same heads, MLP 4096.
    assert base.count_params(nnx.state(layer.suffix, nnx.Param)) == (
        1024 * 2048 * 2 + 1024 * 512 + 3 * 1024 * 4096 + 2 * 1024
    )
    assert cfg.prefix_len == 2 * 16 * 16 + 2 * 7 * 7
    assert (cfg.dtype, cfg.remat, cfg.optimizer.grad_clip_norm) == ("bfloat16", True, 1.0)
    assert (cfg.horizon, cfg.max_action_dim, cfg.n_inference_steps) == (50, 32, 10)


def test_missing_key_fails_with_its_name(tiny):
    cfg, model = tiny
    batch = cfg.fake_batch(2, jax.random.key(1))
    del batch["obs"]["spectrogram"]
    with pytest.raises(ValueError, match="spectrogram"):
        jax.eval_shape(lambda: model.loss(batch, jax.random.key(2)))


# --------------------------------------------------------------------------------------------
# Learning test (the shared acoustic-only task of conftest.py; the baseline control is in
# test_learning.py).
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_acoustic_task_needs_acoustic_inputs(acoustic_task):
    cfg = policies.config("pi0", "ci", "s2a2")
    err, err_flip, (loss,), _ = acoustic_task.train_and_eval(cfg, ((None, 250),), 1e-3)
    print(f"pi0: held-out |error| s2a2 {err:.3f}, acoustics flipped {err_flip:.3f}")
    # Flow-matching samples are still noisy after 250 CPU steps, hence a looser bound than the
    # deterministic policies' 0.25 (chance is 0.8).
    assert err < 0.35, (err, loss[-10:])
    assert err_flip < 0.35, err_flip
