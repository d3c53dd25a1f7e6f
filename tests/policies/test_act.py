"""ACT: loss masking, gradients reach every encoder, missing keys, execution wrapper."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import policies
from policies import base

_vg = jax.jit(jax.value_and_grad(base.loss_fn, argnums=1, has_aux=True), static_argnums=0)


@pytest.fixture(scope="module")
def ci():
    cfg = policies.config("act", "ci", "s2a2")
    return cfg, cfg.create(jax.random.key(0))


def test_loss_masking_and_gradients(ci):
    cfg, model = ci
    g, p, r = base.split(model)
    batch = cfg.fake_batch(3, jax.random.key(1))
    pad = jnp.zeros((3, cfg.horizon), bool).at[:, -1].set(True).at[1, 1:].set(True)
    batch = {**batch, "action_is_pad": pad}
    garbage = {**batch, "actions": jnp.where(pad[..., None], 100.0, batch["actions"])}
    changed = {**batch, "actions": batch["actions"].at[:, 0].add(0.5)}
    key = jax.random.key(2)
    (l0, (m0, _)), grads = _vg(g, p, r, batch, key)
    (l1, (m1, _)), _ = _vg(g, p, r, garbage, key)
    (l2, _), _ = _vg(g, p, r, changed, key)
    # padded steps are masked out of the L1 and out of the CVAE encoder's keys
    assert float(l1) == pytest.approx(float(l0), rel=1e-5, abs=1e-6)
    assert float(m1["kld_loss"]) == pytest.approx(float(m0["kld_loss"]), rel=1e-4, abs=1e-6)
    assert abs(float(l2) - float(l0)) > 1e-4
    assert float(l0) == pytest.approx(float(m0["l1_loss"] + cfg.kl_weight * m0["kld_loss"]))
    # every input pathway (RGB, spatial map, spectrogram, state, CVAE) gets a gradient
    for name in ("rgb", "spatial_map", "spectrogram"):
        gnorm = sum(float(jnp.abs(x).sum()) for x in jax.tree.leaves(grads["encoders"][name]))
        assert gnorm > 0, name
    for name in ("state_proj", "vae_action_proj", "action_head"):
        assert float(jnp.abs(grads[name]["kernel"][...]).sum()) > 0, name
    # frozen BatchNorm is not trainable
    assert all(not isinstance(v, base.Buffer) for v in jax.tree.leaves(p, is_leaf=lambda x: True))


def test_missing_key_named(ci):
    cfg, model = ci
    batch = cfg.fake_batch(2, jax.random.key(0))
    obs = {k: v for k, v in batch["obs"].items() if k != "spectrogram"}
    with pytest.raises(ValueError, match="'spectrogram'"):
        model.loss({**batch, "obs": obs}, jax.random.key(0))
    with pytest.raises(ValueError, match="'spectrogram'"):
        model.sample_actions(obs, jax.random.key(0))


def test_temporal_ensembling_wrapper_in_scan(ci):
    cfg, model = ci
    g, p, r = base.split(model)
    obs = cfg.fake_obs(2, jax.random.key(3))
    first = jax.tree.map(lambda x: x[:, 0], obs)

    @jax.jit
    def run(p, r):
        m = nnx.merge(g, p, r)
        chunk = m.sample_actions(obs, jax.random.key(0))
        st = cfg.exec_init(first)
        st, acts = jax.lax.scan(
            lambda s, k: cfg.exec_step(m, s, first, k), st, jax.random.split(jax.random.key(5), 6)
        )
        return chunk, st, acts

    chunk, st, acts = run(p, r)
    assert chunk.shape == (2, cfg.horizon, 9) and acts.shape == (6, 2, 9)
    # constant observation -> every chunk is the same, so the ensemble of the predictions for
    # time t is chunk[t - s] averaged over s with weights exp(-k i)
    c = np.asarray(chunk)
    k = cfg.temporal_ensemble_coeff
    for t in range(6):
        preds = [c[:, t - s] for s in range(max(0, t - cfg.horizon + 1), t + 1)]
        w = np.exp(-k * np.arange(len(preds)))
        want = sum(wi * pi for wi, pi in zip(w, preds, strict=True)) / w.sum()
        np.testing.assert_allclose(np.asarray(acts[t]), want, atol=1e-5)
    assert np.asarray(st.count).tolist() == [
        cfg.horizon - 1 - i for i in range(cfg.horizon - 1)
    ] + [0]


def test_paper_config_shapes():
    cfg = policies.config("act", "paper", "baseline")
    model = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    n_res = base.count_params(nnx.state(model.encoders["rgb"], nnx.Param))
    assert n_res == 11_176_512 - 9_600  # frozen BN: only conv kernels are trainable
    g, state = nnx.split(model)
    obs = jax.eval_shape(lambda: cfg.fake_obs(8, jax.random.key(0)))
    out = jax.eval_shape(lambda s, o: nnx.merge(g, s).sample_actions(o, None), state, obs)
    assert out.shape == (8, 100, 9)
