"""Diffusion Policy: DDPM schedule and samplers vs a numpy reference, loss masking, wiring."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import policies
from policies import base
from policies import diffusion as D


def _ref_betas(n):
    """diffusers' betas_for_alpha_bar with the squaredcos_cap_v2 alpha_bar, written as a loop."""
    abar = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    return np.array([min(1 - abar((i + 1) / n) / abar(i / n), 0.999) for i in range(n)])


def test_squaredcos_schedule_matches_reference():
    for n in (10, 100):
        np.testing.assert_allclose(D.make_betas(n), _ref_betas(n), rtol=1e-12)
    ac = D.alphas_cumprod(D.make_betas(100))
    np.testing.assert_allclose(ac, np.cumprod(1 - _ref_betas(100)), rtol=1e-12)
    assert ac[0] > 0.999 and ac[-1] < 1e-6


def _eps_np(x, t):
    return 0.3 * x + 0.05 * t - 0.1 * np.roll(x, 1, axis=1)


def _eps_jax(x, t):
    return 0.3 * x + 0.05 * t[:, None, None] - 0.1 * jnp.roll(x, 1, axis=1)


def _ref_ddpm(x, noises, betas, clip):
    """diffusers DDPMScheduler.step (epsilon, fixed_small, clip_sample) in numpy float64."""
    ac = np.cumprod(1 - betas)
    for i, t in enumerate(range(len(betas) - 1, -1, -1)):
        eps = _eps_np(x, t)
        a_t, a_prev = ac[t], (ac[t - 1] if t > 0 else 1.0)
        cur_alpha = a_t / a_prev
        cur_beta = 1 - cur_alpha
        x0 = np.clip((x - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t), -clip, clip)
        mean = (np.sqrt(a_prev) * cur_beta / (1 - a_t)) * x0 + (
            np.sqrt(cur_alpha) * (1 - a_prev) / (1 - a_t)
        ) * x
        if t > 0:
            var = max((1 - a_prev) / (1 - a_t) * cur_beta, 1e-20)
            x = mean + np.sqrt(var) * noises[i]
        else:
            x = mean
    return x


def _ref_ddim(x, betas, n_inf, clip):
    ac = np.cumprod(1 - betas)
    step = len(betas) // n_inf
    for t in (np.arange(n_inf) * step)[::-1]:
        eps = _eps_np(x, t)
        a_prev = ac[t - step] if t - step >= 0 else 1.0
        x0 = np.clip((x - np.sqrt(1 - ac[t]) * eps) / np.sqrt(ac[t]), -clip, clip)
        x = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps
    return x


@pytest.mark.parametrize("clip", [1.0, 0.5])
def test_ddpm_and_ddim_samplers_match_numpy(clip):
    n, shape = 10, (2, 4, 3)
    betas = D.make_betas(n)
    key = jax.random.key(7)
    keys = jax.random.split(key, n + 1)
    x_t = np.asarray(jax.random.normal(keys[0], shape), np.float64)
    noises = [np.asarray(jax.random.normal(k, shape), np.float64) for k in keys[1:]]
    got = jax.jit(lambda k: D.ddpm_sample(_eps_jax, k, shape, betas, clip))(key)
    np.testing.assert_allclose(np.asarray(got), _ref_ddpm(x_t, noises, betas, clip), atol=2e-4)
    x_t = np.asarray(jax.random.normal(key, shape), np.float64)
    got = jax.jit(lambda k: D.ddim_sample(_eps_jax, k, shape, betas, 5, clip))(key)
    np.testing.assert_allclose(np.asarray(got), _ref_ddim(x_t, betas, 5, clip), atol=2e-4)
    assert np.abs(np.asarray(got)).max() <= 1.0 + clip  # clipped x0 bounds the samples


_loss = jax.jit(base.loss_fn, static_argnums=0)


@pytest.fixture(scope="module")
def ci_model():
    cfg = policies.config("diffusion", "ci", "baseline", mask_loss=True)
    return cfg, cfg.create(jax.random.key(0))


def test_loss_masking_ignores_padded_steps(ci_model):
    cfg, model = ci_model
    g, p, r = base.split(model)
    batch = cfg.fake_batch(3, jax.random.key(1))
    key = jax.random.key(2)
    pad = jnp.zeros((3, cfg.horizon), bool).at[:, -1].set(True).at[0, 1:].set(True)
    loss = lambda is_pad: float(_loss(g, p, r, {**batch, "action_is_pad": is_pad}, key)[0])
    l_none, l_pad, l_rest = loss(jnp.zeros_like(pad)), loss(pad), loss(~pad)
    # the forward pass ignores the mask, so the unpadded and padded parts add up exactly
    assert l_none > 0 and 0 < l_pad < l_none
    assert l_pad + l_rest == pytest.approx(l_none, rel=1e-5)
    assert loss(jnp.ones_like(pad)) == 0.0


def test_sampling_queue_and_missing_key(ci_model):
    cfg, model = ci_model
    obs = cfg.fake_obs(2, jax.random.key(3))
    g, p, r = base.split(model)
    a = jax.jit(base.sample_fn, static_argnums=0)(g, p, r, obs, jax.random.key(4))
    assert a.shape == (2, cfg.horizon, 9)
    assert float(jnp.abs(a).max()) <= 1.0 + 1e-6  # samples clipped to [-1, 1]

    first = jax.tree.map(lambda x: x[:, -1], obs)

    @jax.jit
    def run(p, r):
        m = nnx.merge(g, p, r)
        st = cfg.exec_init(first)
        return jax.lax.scan(
            lambda s, k: cfg.exec_step(m, s, first, k), st, jax.random.split(jax.random.key(5), 4)
        )

    st, acts = run(p, r)
    assert acts.shape == (4, 2, 9) and int(st.idx) == cfg.n_action_steps
    assert np.isfinite(np.asarray(acts)).all()
    with pytest.raises(ValueError, match="'rgb'"):
        model.sample_actions({"state": obs["state"]}, jax.random.key(0))
    with pytest.raises(ValueError, match="'spatial_map'"):
        policies.config("diffusion", "ci", "s2a2").validate_obs(obs)


def test_unet_shapes_and_param_scale():
    cfg = policies.config("diffusion", "paper", "s2a2")
    model = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    n_unet = base.count_params(nnx.state(model.unet, nnx.Param))
    n_enc = base.count_params(nnx.state(model.encoders, nnx.Param))
    # LeRobot's Diffusion U-Net with (512, 1024, 2048) is ~2.5e8 parameters; 3 ResNet-18 trunks
    assert 2.0e8 < n_unet < 3.0e8, n_unet
    assert 3 * 11.0e6 < n_enc < 3 * 11.3e6, n_enc
    # global conditioning: 2 steps x (9 + 64 x (2 cams + map + spec))
    assert model.global_cond_dim == 2 * (9 + 64 * 4)


def test_only_camera_images_are_resized():
    """The paper resizes only the camera images to 84 px; the acoustic views keep theirs."""
    from s2a2_jax.export import convert

    cfg = policies.config(
        "diffusion", preset="ci", condition="s2a2", image_hw=(16, 16), resize_hw=(8, 8)
    )
    model = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    assert model.encoders["rgb"].resize_hw == (8, 8)
    assert model.encoders["spatial_map"].resize_hw is None
    assert model.encoders["spectrogram"].resize_hw is None
    assert set(convert.resize_matrices(cfg)) == {"encoders.rgb"}
