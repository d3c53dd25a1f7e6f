"""VQ-BeT: focal loss formula, residual VQ-VAE phase, phase contract, learning test."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

import policies
from policies.rvq import ResidualVQVAE, residual_quantize
from policies.vqbet import focal_loss


def test_focal_loss_matches_formula(rng):
    logits = rng.normal(size=(6, 3, 16)).astype(np.float32) * 3.0
    labels = rng.integers(0, 16, size=(6, 3))
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p = p / p.sum(-1, keepdims=True)
    pc = np.take_along_axis(p, labels[..., None], -1)[..., 0]
    for gamma in (0.0, 2.0):
        want = -((1.0 - pc) ** gamma) * np.log(pc)
        got = np.asarray(focal_loss(jnp.asarray(logits), jnp.asarray(labels), gamma))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_residual_quantize_is_nearest_code_per_level(rng):
    z = rng.normal(size=(32, 4)).astype(np.float32)
    cb = rng.normal(size=(2, 8, 4)).astype(np.float32)
    codes, quantized, _ = residual_quantize(jnp.asarray(z), jnp.asarray(cb))
    r = z.copy()
    for level in range(2):
        want = np.argmin(((r[:, None, :] - cb[level][None]) ** 2).sum(-1), axis=1)
        np.testing.assert_array_equal(np.asarray(codes[:, level]), want)
        r = r - cb[level][want]
    np.testing.assert_allclose(np.asarray(quantized), z - r, atol=1e-5)


def test_rvq_reconstruction_after_its_phase():
    """8 prototype chunks (+1% noise): after 400 VQ-VAE steps the mean |error| is < 0.05."""
    rng = np.random.default_rng(0)
    protos = np.cumsum(rng.normal(0, 0.3, (8, 5, 9)), axis=1)
    protos = np.clip(
        protos - protos.mean(1, keepdims=True) + rng.uniform(-0.5, 0.5, (8, 1, 9)), -1, 1
    )
    data = protos[rng.integers(0, 8, 256)] + 0.01 * rng.normal(size=(256, 5, 9))
    data = jnp.asarray(data, jnp.float32)
    spread = float(jnp.mean(jnp.abs(data - data.mean(0))))  # error of the best constant
    vq = ResidualVQVAE(5, 9, 32, 16, n_levels=2, n_codes=16, rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(vq, nnx.Param)
    opt = optax.adam(1e-3)

    def recon_error(p):
        m = nnx.merge(graphdef, p)
        _, _, zq, _ = m.encode(data)
        return jnp.mean(jnp.abs(m.decode(zq) - data))

    @jax.jit
    def fit(p):
        def step(carry, k):
            p, st = carry
            b = data[jax.random.choice(k, data.shape[0], (48,), replace=False)]
            loss = lambda p: nnx.merge(graphdef, p).loss(b, jnp.ones(b.shape[:2]), 0.25, 0.1)
            (_, m), g = jax.value_and_grad(loss, has_aux=True)(p)
            upd, st = opt.update(g, st, p)
            return (optax.apply_updates(p, upd), st), m["vqvae_codes_used"]

        (p, _), used = jax.lax.scan(
            step, (p, opt.init(p)), jax.random.split(jax.random.key(1), 400)
        )
        return recon_error(p), used[-1]

    before = float(jax.jit(recon_error)(params))
    after, used = fit(params)
    print(f"RVQ |error| before {before:.3f} after {float(after):.4f} (spread {spread:.3f})")
    assert before > 0.1
    assert float(after) < 0.05 and float(after) < 0.2 * spread
    assert float(used) >= 3  # codes per level actually in use (no collapse to one code)


def test_phase_contract():
    cfg = policies.config("vqbet", "paper")
    assert cfg.phases == (("vqvae", 20_000), ("policy", 80_000))
    assert cfg.phase_at(0) == "vqvae" and cfg.phase_at(19_999) == "vqvae"
    assert cfg.phase_at(20_000) == "policy" and cfg.phase_at(10**6) == "policy"
    assert cfg.optimizer_for("policy").lr == 1e-4 and cfg.optimizer_for("vqvae").lr == 1e-3
    assert (cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps) == (15, 5, 5)
    with pytest.raises(ValueError, match="phase"):
        cfg.optimizer_for("warmup")
    with pytest.raises(ValueError, match="horizon"):
        policies.config("vqbet", "tiny", horizon=10)
    with pytest.raises(ValueError, match="phases"):
        policies.config("vqbet", "tiny", phases=(("policy", 10), ("vqvae", 10)))


def test_missing_key_and_bad_phase_fail_with_names():
    cfg = policies.config("vqbet", "ci", "s2a2")
    model = cfg.create(jax.random.key(0))
    batch = cfg.fake_batch(2, jax.random.key(1))
    # Both are raised while tracing: eval_shape checks them without compiling.
    with pytest.raises(ValueError, match="phase"):
        jax.eval_shape(lambda: model.loss(batch, jax.random.key(2), phase="vq"))
    del batch["obs"]["spatial_map"]
    with pytest.raises(ValueError, match="spatial_map"):
        jax.eval_shape(lambda: model.loss(batch, jax.random.key(2)))


# --------------------------------------------------------------------------------------------
# Learning test (the shared acoustic-only task of conftest.py; the baseline control is in
# test_learning.py), with VQ-BeT's two phases.
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_acoustic_task_needs_acoustic_inputs(acoustic_task):
    # Few hundred CPU steps: the paper's offset weight 10000 drowns the code heads' gradients in
    # the shared trunk for thousands of steps, so this test weights the offset L1 by 10.
    cfg = policies.config(
        "vqbet", "ci", "s2a2", phases=(("vqvae", 150), ("policy", 150)), offset_weight=10.0
    )
    err, err_flip, _, (init, after_vq, final) = acoustic_task.train_and_eval(cfg, cfg.phases, 1e-3)
    print(f"vqbet: held-out |error| s2a2 {err:.3f}, acoustics flipped {err_flip:.3f}")
    model = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))

    # Each phase moves exactly the parameters model.trainable(phase) selects: the VQ-VAE phase
    # leaves the policy untouched and the policy phase leaves the VQ-VAE exactly as it was.
    def same(a, b, filt):
        la, lb = jax.tree.leaves(a.filter(filt)), jax.tree.leaves(b.filter(filt))
        return all(
            np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True)
        )

    vq, pol = model.trainable("vqvae"), model.trainable("policy")
    assert same(init, after_vq, pol) and not same(init, after_vq, vq)
    assert same(after_vq, final, vq) and not same(after_vq, final, pol)
    # ... and the policy fits the task by following the acoustic inputs.
    assert err < 0.25, err
    assert err_flip < 0.25, err_flip
