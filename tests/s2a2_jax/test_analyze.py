"""Latent analysis end to end on a stand-in pipeline: evaluation records the policy's latents at
its re-planning steps (the features of the executed chunk), and the analysis writes the points,
labels, t-SNE embeddings and plots."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import policies
from policies import base
from s2a2_jax import analyze
from s2a2_jax import evaluate as ev


@struct.dataclass
class _Env:
    done: jax.Array
    metrics: dict
    info: dict


@struct.dataclass
class _PS:
    env: _Env
    obs: dict
    t: jax.Array
    u: jax.Array
    end: jax.Array


class FakePipeline:
    """Observations are a smooth function of a per-episode number u ~ U(0, 1) and the step t;
    the episode ends after ``3 + floor(5 u)`` steps, a success iff its sound id (u > 0.5) is 1."""

    def __init__(self, cfg):
        self.cfg = cfg

    def obs_at(self, u, t):
        cfg = self.cfg
        h, w = cfg.image_hw
        tt = jnp.asarray(t, jnp.float32)
        ramp = jnp.linspace(0.0, 1.0, h * w * 3).reshape(h, w, 3)
        img = (ramp + u + 0.1 * tt) % 1.0
        rgb = jnp.stack([img, 1.0 - img]) * 255.0
        mh, mw = cfg.map_hw
        yy, xx = jnp.mgrid[0:mh, 0:mw] / max(mh, mw)
        smap = jnp.sin(3.0 * (xx + u) + 0.2 * tt + yy)[..., None] * jnp.arange(
            1, cfg.n_map_channels + 1
        )
        sh, sw = cfg.spec_hw
        spec = jnp.cos(jnp.arange(sh * sw).reshape(sh, sw) * 0.1 * (1 + u) + tt)
        state = jnp.sin(jnp.arange(cfg.d_state) + 4.0 * u + 0.3 * tt)
        return {
            "rgb": rgb.astype(jnp.uint8),
            "spatial_map": smap.astype(jnp.float32),
            "spectrogram": spec.astype(jnp.float32),
            "state": state.astype(jnp.float32),
        }

    def reset(self, key):
        u = jax.random.uniform(key)
        sound = (u > 0.5).astype(jnp.int32)
        info = {"sound_id": sound, "source_pos": jnp.stack([0.1, u - 0.5, 0.02])}
        env = _Env(done=jnp.zeros((), bool), metrics={"success": jnp.zeros((), bool)}, info=info)
        end = 3 + jnp.floor(5 * u).astype(jnp.int32)
        return _PS(env=env, obs=self.obs_at(u, 0), t=jnp.zeros((), jnp.int32), u=u, end=end)

    def step(self, ps, action):
        del action
        t = ps.t + 1
        done = t >= ps.end
        env = ps.env.replace(done=done, metrics={"success": done & (ps.env.info["sound_id"] == 1)})
        obs = self.obs_at(ps.u, t)
        return ps.replace(env=env, obs=obs, t=t), obs


@pytest.fixture(scope="module")
def evaluated():
    cfg = policies.config(
        "act",
        "ci",
        "s2a2",
        image_norm="identity",
        state_norm="identity",
        action_norm="identity",
        temporal_ensemble_coeff=None,
        n_action_steps=2,
    )
    model = cfg.create(jax.random.key(0))
    pipe = FakePipeline(cfg)
    res = ev.evaluate(
        pipe,
        cfg,
        base.split(model),
        jax.random.key(1),
        n_episodes=6,
        n_steps=8,
        record_latents=True,
    )
    return cfg, model, pipe, res


def test_evaluation_records_the_latents_of_each_replan(evaluated):
    cfg, model, pipe, res = evaluated
    lat = res.latents
    n_steps, n_ep = 8, 6
    assert lat["intermediate"].shape == (n_steps, n_ep, cfg.dim_model)
    assert lat["final"].shape == (n_steps, n_ep, cfg.dim_model)
    # A chunk of n_action_steps = 2 is planned at steps 0, 2, 4, ...
    want = np.broadcast_to((np.arange(n_steps) % 2 == 0)[:, None], (n_steps, n_ep))
    np.testing.assert_array_equal(lat["replanned"], want)
    # Alive up to and including the step at which the episode ended.
    want_alive = np.arange(n_steps)[:, None] < res.steps_to_done[None, :]
    np.testing.assert_array_equal(lat["alive"], want_alive)
    assert 0 < res.success_rate < 1
    # Recompute the features of each re-planning step from the observation the policy saw.
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(1), i))(jnp.arange(n_ep))
    us = jax.vmap(lambda k: pipe.reset(jax.random.fold_in(k, 0)).u)(keys)
    steps = np.arange(0, n_steps, 2)

    @jax.jit
    def expected(u, t):
        o = pipe.obs_at(u, t)
        o = ev.policy_obs(cfg, jax.tree.map(lambda x: x[None], o))
        return model.latents({k: v[:, None] for k, v in o.items()}, jax.random.key(0))

    for e in range(n_ep):
        for t in steps:
            want = expected(us[e], t)
            np.testing.assert_allclose(lat["final"][t, e], np.asarray(want["final"][0]), atol=1e-5)
            np.testing.assert_allclose(
                lat["intermediate"][t, e], np.asarray(want["intermediate"][0]), atol=1e-5
            )
    np.testing.assert_array_equal(lat["final"][1::2], 0.0)  # not computed between re-plans


def test_analysis_writes_points_embeddings_and_plots(evaluated, tmp_path):
    _, _, _, res = evaluated
    info = analyze.analyze_result(res, tmp_path, "fake / act / s2a2", seed=0)
    keep = res.latents["replanned"] & res.latents["alive"]
    assert info["points"] == int(keep.sum())
    with np.load(tmp_path / "latents.npz") as z:
        assert z["tsne_intermediate"].shape == z["tsne_final"].shape == (info["points"], 2)
        t_idx, e_idx = np.nonzero(keep)
        np.testing.assert_array_equal(z["episode"], e_idx)
        np.testing.assert_array_equal(z["step"], t_idx)
        np.testing.assert_allclose(z["final"], res.latents["final"][t_idx, e_idx])
        src_y = np.array([r["source_pos"][1] for r in res.records])
        np.testing.assert_allclose(z["source_y"], src_y[e_idx], rtol=1e-6)
        np.testing.assert_array_equal(z["success"], res.success[e_idx])
    names = ["tsne.png"] + [f"tsne_{lab}.png" for lab in analyze.LABELS]
    for name in names:
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert not list(tmp_path.glob("*.tmp*"))


def test_tsne_keeps_clusters_apart():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(2, 16)) * 5.0
    x = np.concatenate([c + rng.normal(size=(20, 16)) for c in centres])
    lab = np.repeat([0, 1], 20)
    e1 = analyze.tsne(x, seed=3)
    # 1-nearest neighbour in the embedding has the same cluster label for every point.
    d = ((e1[:, None] - e1[None]) ** 2).sum(-1) + np.eye(len(x)) * 1e9
    assert (lab[d.argmin(1)] == lab).all()
    with pytest.raises(ValueError, match="at least 5"):
        analyze.tsne(x[:3])


def test_collect_latents_needs_recorded_latents(evaluated):
    _, _, _, res = evaluated
    import dataclasses

    with pytest.raises(ValueError, match="record_latents"):
        analyze.collect_latents(dataclasses.replace(res, latents=None))
