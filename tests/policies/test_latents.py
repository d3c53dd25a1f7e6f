"""``model.latents``: shapes for every policy and condition, and per policy a check that the
features are the layers the paper's Appendix B names (recomputed from the model's own pieces or
from its action output), that they depend on the observation, and that they vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import policies
from policies import base
from policies.diffusion import ddpm_sample


def _abstract(cfg, batch):
    """Latent shapes of ``cfg`` by tracing only (no parameter init, no compile)."""
    graphdef, state = nnx.split(nnx.eval_shape(lambda: cfg.create(jax.random.key(0))))
    obs = jax.eval_shape(lambda: cfg.fake_obs(batch, jax.random.key(1)))
    fn = lambda st, o: nnx.merge(graphdef, st).latents(o, jax.random.key(2))
    return jax.eval_shape(fn, state, obs)


_WIDTHS = {  # (intermediate, final) feature sizes per policy, from the config
    "act": lambda c: (c.dim_model, c.dim_model),
    "diffusion": lambda c: (c.down_dims[-1], c.down_dims[0]),
    "vqbet": lambda c: (c.gpt_width, c.gpt_width),
    "pi0": lambda c: (c.width, c.expert_width),
}


@pytest.mark.parametrize("name", policies.names())
def test_shapes_and_dtypes_for_every_condition(name):
    for condition in policies.conditions():
        cfg = policies.config(name, "tiny", condition)
        out = _abstract(cfg, 3)
        d1, d2 = _WIDTHS[name](cfg)
        assert set(out) == {"intermediate", "final"}, (name, condition)
        assert out["intermediate"].shape == (3, d1), (name, condition)
        assert out["final"].shape == (3, d2), (name, condition)
        assert out["intermediate"].dtype == out["final"].dtype == jnp.float32


def _obs_pair(cfg):
    """Two different observations, as a batch of 2."""
    return cfg.fake_obs(2, jax.random.key(11))


def _assert_differ(lat):
    for k in ("intermediate", "final"):
        x = np.asarray(lat[k])
        assert np.isfinite(x).all(), k
        assert np.abs(x[0] - x[1]).max() > 1e-4 * (np.abs(x).max() + 1e-8), k


def test_act_final_is_the_action_head_input():
    cfg = policies.config("act", "ci", "baseline")
    model = cfg.create(jax.random.key(0))
    graphdef, params, rest = base.split(model)
    before = jax.tree.map(np.asarray, (params, rest))
    obs = _obs_pair(cfg)

    @jax.jit
    def run(params, rest, obs):
        key = jax.random.key(5)
        lat = base.latents_fn(graphdef, params, rest, obs, key)  # the functional form
        m = nnx.merge(graphdef, params, rest)
        tok = m.latent_tokens(obs, key)
        chunk = m.sample_actions(obs, key)
        per_token = m.action_head(tok["final"])  # (B, horizon, d_action)
        # vmapped over single examples gives the batched result
        one = jax.tree.map(lambda x: x[:, None], obs)
        vm = jax.vmap(lambda o: m.latents(o, key))(one)
        return lat, tok, chunk, per_token, m.action_head(lat["final"]), vm

    lat, tok, chunk, per_token, head_of_mean, vm = run(params, rest, obs)
    # Applying the action head to each final token reproduces the chunk; on the mean it gives
    # the chunk's mean (the head is affine).
    np.testing.assert_allclose(np.asarray(per_token), np.asarray(chunk), atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(head_of_mean), np.asarray(chunk).mean(1), rtol=1e-4, atol=1e-5
    )
    n_tokens = 2 + cfg.n_cams  # latent, state, one token per camera (16 px -> 1 x 1 map)
    assert tok["intermediate"].shape == (2, n_tokens, cfg.dim_model)
    np.testing.assert_allclose(
        np.asarray(lat["intermediate"]), np.asarray(tok["intermediate"]).mean(1), atol=1e-6
    )
    for k in ("intermediate", "final"):
        np.testing.assert_allclose(np.asarray(vm[k])[:, 0], np.asarray(lat[k]), atol=1e-5)
    _assert_differ(lat)
    # No parameter or statistic changed.
    _, p2, r2 = base.split(model)
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves((p2, r2)), strict=True):
        np.testing.assert_array_equal(x, np.asarray(y))


def test_diffusion_features_are_bottleneck_mid_step_and_pre_projection_last_step():
    # x0 prediction without clipping: the last DDPM step (t = 0) returns the U-Net output itself,
    # so the final 1x1 convolution of the "final" features must give the chunk's time-mean.
    cfg = policies.config("diffusion", "ci", "baseline", prediction_type="sample", clip_sample=None)
    model = cfg.create(jax.random.key(0))
    obs = _obs_pair(cfg)
    n = cfg.num_train_timesteps

    @jax.jit
    def run(obs):
        key = jax.random.key(5)
        lat = model.latents(obs, key)
        chunk = model.sample_actions(obs, key)
        # Independent record of the sampler's inputs: x_t and t at every step (same key).
        cond = model.global_cond(obs).astype(cfg.compute_dtype)
        shape = (2, cfg.horizon, cfg.d_action)
        eps = lambda x, t: (model.unet(x, t, cond), (x, t))
        _, (xs, ts) = ddpm_sample(eps, key, shape, cfg.betas, None, "sample", has_aux=True)
        _, mid, _ = model.unet.features(xs[n // 2], ts[n // 2], cond)
        return lat, chunk, model.unet.final(lat["final"][:, None])[:, 0], mid.mean(1), ts

    lat, chunk, proj, mid_mean, ts = run(obs)
    np.testing.assert_allclose(np.asarray(proj), np.asarray(chunk).mean(1), rtol=1e-4, atol=1e-5)
    assert int(ts[n // 2][0]) == n - 1 - n // 2
    np.testing.assert_allclose(np.asarray(lat["intermediate"]), np.asarray(mid_mean), atol=1e-5)
    _assert_differ(lat)


def test_vqbet_final_feeds_the_heads_and_intermediate_is_the_middle_block():
    cfg = policies.config("vqbet", "ci", "baseline", gpt_layers=2)  # the middle is block 0
    model = cfg.create(jax.random.key(0))
    obs = _obs_pair(cfg)

    @jax.jit
    def run(obs):
        lat = model.latents(obs, jax.random.key(5))
        tok = model.latent_tokens(obs)
        logits, offsets = model.heads(obs, None, train=False)
        b = logits.shape[0]
        seq = jnp.concatenate(
            [
                model.tokens(obs, False),
                jnp.broadcast_to(model.query_tokens[...], (b, *model.query_tokens.shape)),
            ],
            axis=1,
        )
        gpt = model.gpt
        middle = gpt.blocks[0](gpt.embed(seq) + gpt.pos[...][: seq.shape[1]])
        re_logits = model.code_head(tok["final"]).reshape(logits.shape)
        re_offsets = model.offset_head(tok["final"]).reshape(offsets.shape)
        return lat, tok, logits, offsets, re_logits, re_offsets, middle

    lat, tok, logits, offsets, re_logits, re_offsets, middle = run(obs)
    np.testing.assert_allclose(np.asarray(re_logits), np.asarray(logits), atol=1e-5)
    np.testing.assert_allclose(np.asarray(re_offsets), np.asarray(offsets), atol=1e-5)
    np.testing.assert_allclose(np.asarray(tok["intermediate"]), np.asarray(middle), atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(lat["final"]), np.asarray(tok["final"]).mean(1), atol=1e-6
    )
    _assert_differ(lat)


def test_vqbet_one_layer_gpt_has_a_middle_block():
    cfg = policies.config("vqbet", "ci", "s2a2")
    assert cfg.gpt_layers == 1
    out = _abstract(cfg, 2)
    assert out["intermediate"].shape == (2, cfg.gpt_width)


def test_pi0_final_is_the_action_expert_output_at_the_last_euler_step():
    cfg = policies.config("pi0", "ci", "baseline", n_inference_steps=2)
    model = cfg.create(jax.random.key(0))
    obs = _obs_pair(cfg)

    @jax.jit
    def run(obs):
        key = jax.random.key(5)
        lat = model.latents(obs, key)
        actions = model.sample_actions(obs, key)
        # The last Euler step goes from t = 1/2 to 0: v_last = (x_half - x_0) / (1/2).
        x1 = jax.random.normal(key, (2, cfg.horizon, cfg.max_action_dim))
        state = obs["state"][:, -1]
        kv = model.prefix_kv(obs)
        x_half = x1 - 0.5 * model.velocity_cached(kv, state, x1, jnp.ones((2,)))
        v_last = 2.0 * (x_half[..., : cfg.d_action] - actions)
        proj = model.action_out_proj(lat["final"])[..., : cfg.d_action]
        return lat, proj, v_last.mean(1)

    lat, proj, v_mean = run(obs)
    np.testing.assert_allclose(np.asarray(proj), np.asarray(v_mean), rtol=1e-4, atol=1e-4)
    _assert_differ(lat)
