"""Learning test that can fail: the correct action depends only on the acoustic inputs.

Each sample has a hidden side c in {-1, +1}: the acoustic spatial map has its peak in the left
or right half of the workspace and the spectrogram has its energy in the low or high band; the
RGB images and the state are noise independent of c. The expert action chunk is 0.8 * c
everywhere. A policy that sees the acoustic inputs (s2a2) must fit it on held-out samples; the
baseline (RGB + state) cannot do better than chance (error ~0.8), whatever it learns.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

import policies
from policies import base

N_TRAIN, N_TEST, BATCH = 128, 64, 32
AMP = 0.8


def make_data(cfg, n, seed):
    rng = np.random.default_rng(seed)
    c = rng.choice([-1.0, 1.0], size=n)
    t = cfg.n_obs_steps
    h, w = cfg.map_hw
    yy, xx = np.mgrid[0:h, 0:w]
    cx = np.where(c > 0, 0.75, 0.25) * (w - 1) + rng.uniform(-1, 1, n)
    cy = rng.uniform(0.2, 0.8, n) * (h - 1)
    blob = np.exp(-((xx - cx[:, None, None]) ** 2 + (yy - cy[:, None, None]) ** 2) / 8.0)
    smap = blob[:, None, :, :, None] + 0.05 * rng.normal(size=(n, t, h, w, cfg.n_map_channels))
    sh, sw = cfg.spec_hw
    band = np.zeros((n, sh))
    band[c > 0, : sh // 2] = 1.0
    band[c < 0, sh // 2 :] = 1.0
    spec = band[:, None, :, None] * rng.uniform(0.5, 1.0, size=(n, t, sh, sw))
    obs = {
        "rgb": rng.uniform(0, 1, size=(n, t, cfg.n_cams, *cfg.image_hw, 3)),
        "spatial_map": smap,
        "spectrogram": spec,
        "state": rng.normal(size=(n, t, cfg.d_state)),
    }
    obs = {k: jnp.asarray(v, jnp.float32) for k, v in obs.items() if k in cfg.obs_keys}
    actions = jnp.asarray(np.broadcast_to(AMP * c[:, None, None], (n, cfg.horizon, cfg.d_action)))
    return {
        "obs": obs,
        "actions": actions.astype(jnp.float32),
        "action_is_pad": jnp.zeros((n, cfg.horizon), bool),
    }, c


def train_and_eval(cfg, steps, lr):
    model = cfg.create(jax.random.key(0))
    graphdef, params, rest = base.split(model)
    opt = optax.adam(lr)
    data, _ = make_data(cfg, N_TRAIN, seed=1)
    test, c_test = make_data(cfg, N_TEST, seed=2)

    @jax.jit
    def fit(params, rest, key):
        def step(carry, k):
            params, rest, opt_state = carry
            k_idx, k_loss = jax.random.split(k)
            idx = jax.random.choice(k_idx, N_TRAIN, (BATCH,), replace=False)
            batch = jax.tree.map(lambda x: x[idx], data)
            (loss, (_, rest)), grads = jax.value_and_grad(base.loss_fn, argnums=1, has_aux=True)(
                graphdef, params, rest, batch, k_loss
            )
            upd, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, upd), rest, opt_state), loss

        (params, rest, _), losses = jax.lax.scan(
            step, (params, rest, opt.init(params)), jax.random.split(key, steps)
        )
        model = nnx.merge(graphdef, params, rest)
        pred = model.sample_actions(test["obs"], jax.random.key(3))
        return losses, pred

    losses, pred = fit(params, rest, jax.random.key(4))
    assert np.isfinite(np.asarray(losses)).all()
    err = float(jnp.abs(pred - test["actions"]).mean())
    return err, np.asarray(losses)


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, steps, lr, overrides",
    [
        ("act", 100, 1e-3, {}),
        # x0 prediction learns in a few hundred steps; epsilon prediction (the paper) needs
        # thousands. Both share the encoders and conditioning under test.
        ("diffusion", 120, 1e-3, {"prediction_type": "sample"}),
    ],
)
def test_acoustic_task_needs_acoustic_inputs(name, steps, lr, overrides):
    err_s2a2, loss_s2a2 = train_and_eval(
        policies.config(name, "ci", "s2a2", **overrides), steps, lr
    )
    err_base, loss_base = train_and_eval(
        policies.config(name, "ci", "baseline", **overrides), steps, lr
    )
    print(f"{name}: held-out |error| s2a2 {err_s2a2:.3f} baseline {err_base:.3f}")
    assert err_s2a2 < 0.25, (err_s2a2, loss_s2a2[-10:])
    assert err_base > 0.5, (err_base, loss_base[-10:])
