"""Registry, conditions, config validation, normalization and the executed-step wrappers."""

import dataclasses
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import policies
from policies import base


def test_registry_and_presets():
    assert set(policies.names()) == {"act", "diffusion", "vqbet", "pi0"}
    assert policies.conditions() == ["baseline", "s2a2", "wo_spec", "wo_spat"]
    for name in ("act", "diffusion"):
        assert {"paper", "tiny", "quick", "ci"} <= set(policies.presets(name))
    cfg = policies.config("act")
    assert (cfg.horizon, cfg.dim_model, cfg.n_heads, cfg.dim_feedforward) == (100, 512, 8, 3200)
    assert (cfg.n_encoder_layers, cfg.n_decoder_layers, cfg.latent_dim) == (4, 1, 32)
    assert cfg.kl_weight == 10.0 and cfg.temporal_ensemble_coeff == 0.01
    assert cfg.optimizer.name == "adamw" and cfg.optimizer.lr == 1e-5
    d = policies.config("diffusion", condition="baseline")
    assert (d.n_obs_steps, d.horizon, d.n_action_steps, d.exec_start) == (2, 16, 8, 1)
    assert d.down_dims == (512, 1024, 2048) and d.kernel_size == 5 and d.n_keypoints == 32
    assert d.optimizer.schedule == "cosine" and d.optimizer.batch_size == 32
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.horizon = 3


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(name="actt"), "did you mean 'act'"),
        (dict(name="act", preset="tinyy"), "did you mean 'tiny'"),
        (dict(name="act", condition="wo_spc"), "did you mean 'wo_spec'"),
        (dict(name="act", horizn=4), "did you mean 'horizon'"),
        (dict(name="diffusion", sampler="ddmp"), "did you mean 'ddpm'"),
    ],
)
def test_unknown_names_list_valid_and_closest(kwargs, match):
    with pytest.raises(ValueError, match=match):
        policies.config(**kwargs)


def test_cross_field_checks():
    with pytest.raises(ValueError, match="n_action_steps"):
        policies.config("act", "ci", n_action_steps=2)
    with pytest.raises(ValueError, match="divisible"):
        policies.config("diffusion", horizon=15)
    with pytest.raises(ValueError, match="DDPM"):
        policies.config("diffusion", num_inference_steps=10)


@pytest.mark.parametrize("condition", policies.conditions())
def test_fake_batch_structure(condition):
    cfg = policies.config("diffusion", "ci", condition)
    batch = cfg.fake_batch(3, jax.random.key(0))
    assert set(batch["obs"]) == set(base.CONDITIONS[condition])
    t, (h, w) = cfg.n_obs_steps, cfg.image_hw
    want = {
        "rgb": (3, t, 2, h, w, 3),
        "spatial_map": (3, t, *cfg.map_hw, 4),
        "spectrogram": (3, t, *cfg.spec_hw),
        "state": (3, t, 9),
    }
    for k, v in batch["obs"].items():
        assert v.shape == want[k]
    assert batch["actions"].shape == (3, cfg.horizon, 9)
    assert batch["action_is_pad"].shape == (3, cfg.horizon)
    cfg.validate_batch(batch)


def test_missing_or_misshapen_key_is_named():
    cfg = policies.config("act", "ci", "wo_spat")
    batch = cfg.fake_batch(2, jax.random.key(0))
    obs = dict(batch["obs"])
    del obs["spectrogram"]
    with pytest.raises(ValueError, match="'spectrogram'"):
        cfg.validate_batch({**batch, "obs": obs})
    with pytest.raises(ValueError, match="'state'"):
        cfg.validate_obs({**batch["obs"], "state": jnp.zeros((2, 1, 7))})
    with pytest.raises(ValueError, match="'action_is_pad'"):
        cfg.validate_batch({"obs": batch["obs"], "actions": batch["actions"]})


def test_normalization_from_data():
    rng = np.random.default_rng(0)
    data = {
        "state": rng.normal(3.0, 2.0, size=(50, 9)),
        "actions": rng.uniform(-5, 7, size=(50, 4, 9)),
        "rgb": rng.uniform(0, 1, size=(10, 1, 2, 4, 4, 3)),
        "spectrogram": rng.uniform(0, 1, size=(10, 1, 4, 4)),
    }
    stats = base.compute_norm_stats(data)
    np.testing.assert_allclose(stats["state"].mean, data["state"].mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["rgb"].std, data["rgb"].reshape(-1, 3).std(0), rtol=1e-12)
    assert len(stats["spectrogram"].mean) == 1
    cfg = policies.config("diffusion", "ci").with_norm_stats(stats)  # min/max state + actions
    a = jnp.asarray(data["actions"], jnp.float32)
    na = base.normalize(cfg, "actions", a)
    assert float(na.min()) == pytest.approx(-1, abs=1e-5)
    assert float(na.max()) == pytest.approx(1, abs=1e-5)
    np.testing.assert_allclose(base.unnormalize_actions(cfg, na), a, atol=1e-4)
    act = policies.config("act", "ci").with_norm_stats(stats.to_dict())  # mean/std, dict form
    ns = np.asarray(base.normalize(act, "state", jnp.asarray(data["state"], jnp.float32)))
    np.testing.assert_allclose(ns.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(ns.std(0), 1, atol=1e-4)
    with pytest.raises(ValueError, match="no stats"):
        base.normalize(policies.config("act", "ci"), "state", a)
    assert hash(act) == hash(act.replace())  # stats keep configs hashable (jit static)


def _naive_ensemble(chunks, k):
    """numpy reference: action at t = sum_i exp(-k i) a_i / sum_i exp(-k i), i = 0 oldest."""
    n, _, h, _ = chunks.shape
    out = []
    for t in range(n):
        preds = [chunks[s][:, t - s] for s in range(max(0, t - h + 1), t + 1)]  # oldest first
        w = np.exp(-k * np.arange(len(preds)))
        out.append(sum(wi * p for wi, p in zip(w, preds, strict=True)) / w.sum())
    return np.stack(out)


@pytest.mark.parametrize("k", [0.01, 0.5])
def test_temporal_ensembling_matches_formula(k):
    cfg = base.PolicyConfig(condition="baseline", horizon=5, d_action=3, n_obs_steps=1)
    chunks = np.random.default_rng(0).normal(size=(12, 2, 5, 3)).astype(np.float32)
    state = base.ensemble_init(cfg, {"rgb": jnp.zeros((2, 1)), "state": jnp.zeros((2, 9))})

    @jax.jit
    def run(state, chunks):
        return jax.lax.scan(lambda s, c: base.ensemble_update(s, c, k), state, chunks)

    _, actions = run(state, jnp.asarray(chunks))
    np.testing.assert_allclose(np.asarray(actions), _naive_ensemble(chunks, k), atol=1e-5)


class _CountingModel:
    """Stub policy: the chunk encodes the newest observed state and the chunk index."""

    def __init__(self, horizon):
        self.horizon = horizon

    def sample_actions(self, obs, key):
        s = obs["state"]  # (B, T_obs, 9)
        base_val = s[:, -1, :1] * 100 + s[:, 0, :1]  # newest * 100 + oldest
        return base_val[:, None, :] + jnp.arange(self.horizon, dtype=jnp.float32)[None, :, None]


def test_action_queue_replans_every_n_action_steps():
    cfg = base.PolicyConfig(
        condition="baseline", horizon=6, n_action_steps=3, exec_start=1, n_obs_steps=2, d_action=1
    )
    model = _CountingModel(cfg.horizon)
    obs_seq = {
        "rgb": jnp.zeros((7, 1, 2, 4, 4, 3)),
        "state": jnp.broadcast_to(jnp.arange(1, 8, dtype=jnp.float32)[:, None, None], (7, 1, 9)),
    }
    first = jax.tree.map(lambda x: x[0], obs_seq)

    @jax.jit
    def run(obs_seq):
        st = cfg.exec_init(first)
        keys = jax.random.split(jax.random.key(0), 7)
        return jax.lax.scan(
            lambda s, xs: cfg.exec_step(model, s, xs[0], xs[1]), st, (obs_seq, keys)
        )

    _, acts = run(obs_seq)
    got = np.asarray(acts)[:, 0, 0]
    # re-plan at t = 0 (history [1, 1]) and t = 3 (history [3, 4]); execute indices 1, 2, 3
    want = [101 + 1, 101 + 2, 101 + 3, 403 + 1, 403 + 2, 403 + 3, 706 + 1]
    np.testing.assert_allclose(got, want)


def test_policies_do_not_import_torch():
    code = (
        "import sys, policies, policies.act, policies.diffusion, policies.encoders;"
        "policies.config('act'); assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


@pytest.mark.parametrize("name", ["act", "diffusion", "vqbet"])
def test_diagnostic_conditions_are_vector_only(name):
    """The oracle* conditions (not in the paper) feed the state and small vectors, no image."""
    assert base.DIAGNOSTIC_CONDITIONS == ("oracle", "oracle_blind", "oracle_heard")
    widths = {"oracle": 9 + 10 + 6, "oracle_blind": 9 + 10, "oracle_heard": 9 + 10 + 6}
    for cond, width in widths.items():
        cfg = policies.config(name, "ci", cond)
        assert cfg.vector_keys == cfg.obs_keys and cfg.obs_keys[0] == "state"
        assert cfg.state_dim == width
        batch = cfg.fake_batch(2, jax.random.key(0))
        assert {k: v.shape[-1] for k, v in batch["obs"].items()} == {
            k: 9 if k == "state" else base.VECTOR_DIMS[k] for k in cfg.obs_keys
        }
        assert base.state_vector(cfg, batch["obs"]).shape == (2, cfg.n_obs_steps, width)


@pytest.mark.parametrize("name", ["act", "diffusion", "vqbet"])
def test_oracle_policy_reads_the_privileged_vector(name):
    """Each vector-capable policy under ``oracle`` trains on the concatenated vector: changing
    only the ``truth`` vector changes the predicted chunk (a model that dropped it would not,
    and one that sent it to an image encoder would fail)."""
    cfg = policies.config(name, "ci", "oracle")
    model = cfg.create(jax.random.key(0))
    batch = cfg.fake_batch(2, jax.random.key(1))
    loss, _ = model.loss(batch, jax.random.key(2))
    assert np.isfinite(float(loss))
    obs = batch["obs"]
    flipped = dict(obs, truth=obs["truth"][..., ::-1])
    a = model.sample_actions(obs, jax.random.key(3))
    b = model.sample_actions(flipped, jax.random.key(3))
    assert a.shape == (2, cfg.horizon, 9)
    assert float(jnp.abs(a - b).max()) > 1e-4


def test_pi0_refuses_diagnostic_conditions():
    with pytest.raises(ValueError, match="vector-only diagnostic condition 'oracle'"):
        policies.config("pi0", "ci", "oracle")
