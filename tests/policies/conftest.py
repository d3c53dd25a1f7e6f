"""Shared learning task of the policy tests: the correct action depends only on the acoustics.

Each sample has a hidden side c in {-1, +1}: the acoustic spatial map has its peak in the left or
right half of the workspace and the spectrogram has its energy in the low or high band; the RGB
images and the state are noise independent of c. The expert action chunk is ``AMP * c``
everywhere. A policy that sees the acoustic inputs (s2a2) must fit it on held-out samples; the
baseline (RGB + state) cannot do better than chance (error ~AMP), whatever it learns.

The test modules get it through the ``acoustic_task`` fixture (``make_data``,
``train_and_eval``).
"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from policies import base

N_TRAIN, N_TEST, BATCH = 128, 64, 32
AMP = 0.8


def make_data(cfg, n: int, seed: int, flip: bool = False):
    """``(batch, c)``: n samples of the task for ``cfg`` (its obs keys, shapes, horizon).

    With ``flip`` the same seed gives the same RGB images, state and noise but the acoustic
    inputs (and the actions, which follow them) of the opposite side: ``c`` is returned negated.
    """
    rng = np.random.default_rng(seed)
    c = rng.choice([-1.0, 1.0], size=n)
    if flip:
        c = -c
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
    actions = np.broadcast_to(AMP * c[:, None, None], (n, cfg.horizon, cfg.d_action))
    batch = {
        "obs": obs,
        "actions": jnp.asarray(actions, jnp.float32),
        "action_is_pad": jnp.zeros((n, cfg.horizon), bool),
    }
    return batch, c


def train_and_eval(
    cfg, phases, lr: float, batch_size: int = BATCH, n_train: int = N_TRAIN, eval_at=()
):
    """Trains ``cfg``'s model from key 0 with Adam, then predicts the held-out set.

    One jitted training step per phase, called in a Python loop: on the CPU this runs about
    twice as fast per step as the same step inside ``lax.scan``, for the same compile time.

    Args:
        cfg: policy config.
        phases: ``((phase, steps), ...)``: ``phase`` is passed to ``model.loss(..., phase=)``
            (None: not passed); every phase starts with a fresh optimizer state, as the
            trainer does.
        lr: Adam learning rate.
        batch_size: training batch (sampled without replacement from ``n_train`` samples).
        n_train: training set size.
        eval_at: steps of the last phase after which the held-out error is also measured
            (returned in ``curves`` as ``{"eval": [(step, err, err_flip), ...]}``).

    Returns:
        ``(err, err_flip, curves, params)``: held-out mean |error|; the same on the held-out
        set with the acoustic inputs (and so the targets) of the opposite side but the same
        RGB and state (:func:`make_data` with ``flip``), so a policy that fits both follows
        the acoustics; per-phase loss curves (numpy); the parameters at the start and after
        each phase (``[init, after phase 0, ...]``, host copies).
    """
    model = cfg.create(jax.random.key(0))
    graphdef, params, rest = base.split(model)
    data, _ = make_data(cfg, n_train, seed=1)
    test, _ = make_data(cfg, N_TEST, seed=2)
    flipped, _ = make_data(cfg, N_TEST, seed=2, flip=True)
    both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), test["obs"], flipped["obs"])
    opt = optax.adam(lr)

    def loss_of(params, rest, batch, key, phase):
        m = nnx.merge(graphdef, params, rest)
        loss, _ = m.loss(batch, key) if phase is None else m.loss(batch, key, phase=phase)
        return loss, nnx.split(m, nnx.Param, ...)[2]

    def make_step(phase):
        @jax.jit
        def step(carry, k):
            params, rest, opt_state = carry
            k_idx, k_loss = jax.random.split(k)
            idx = jax.random.choice(k_idx, n_train, (batch_size,), replace=False)
            batch = jax.tree.map(lambda x: x[idx], data)
            (loss, rest), grads = jax.value_and_grad(loss_of, has_aux=True)(
                params, rest, batch, k_loss, phase
            )
            upd, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, upd), rest, opt_state), loss

        return step

    @jax.jit
    def predict(params, rest):
        pred = nnx.merge(graphdef, params, rest).sample_actions(both, jax.random.key(3))
        err = jnp.abs(pred[:N_TEST] - test["actions"]).mean()
        return err, jnp.abs(pred[N_TEST:] - flipped["actions"]).mean()

    key = jax.random.key(4)
    keys = [key] if len(phases) == 1 else list(jax.random.split(key, len(phases)))
    host = lambda tree: jax.tree.map(np.asarray, tree)
    snaps, curves, evals = [host(params)], [], []
    for i, ((phase, steps), k) in enumerate(zip(phases, keys, strict=True)):
        step = make_step(phase)
        carry, losses = (params, rest, opt.init(params)), []
        for j, kk in enumerate(jax.random.split(k, steps)):
            carry, loss = step(carry, kk)
            losses.append(loss)
            if i == len(phases) - 1 and j + 1 in eval_at:
                evals.append((j + 1, *map(float, predict(carry[0], carry[1]))))
        params, rest, _ = carry
        snaps.append(host(params))
        curves.append(np.asarray(jnp.stack(losses)))
    assert all(np.isfinite(c).all() for c in curves)
    err, err_flip = map(float, predict(params, rest))
    if eval_at:
        curves.append({"eval": evals})
    return err, err_flip, curves, snaps


@pytest.fixture(scope="session")
def acoustic_task():
    """The shared learning task (see the module docstring)."""
    return types.SimpleNamespace(
        make_data=make_data, train_and_eval=train_and_eval, AMP=AMP, N_TEST=N_TEST
    )
