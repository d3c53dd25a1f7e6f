"""Executed-step wrappers: how a policy that predicts action chunks acts one step at a time.

Pure (state in, state out), jittable and usable inside ``lax.scan``; observations are single
steps ``{key: (B, ...)}`` in normalized units, actions come out normalized.

* :func:`queue_init` / :func:`queue_step`: the action queue. Predict a chunk every
  ``n_action_steps`` steps, execute ``n_action_steps`` of it from index ``exec_start``, keep
  the last ``n_obs_steps`` observations.
* :func:`ensemble_init` / :func:`ensemble_step`: ACT's temporal ensembling. Predict a chunk
  every step and execute the weighted mean of every prediction for now, weights ``exp(-k i)``
  with i = 0 the oldest prediction.

A config ``cfg`` here is any :class:`policies.base.PolicyConfig` (``obs_keys``,
``n_obs_steps``, ``n_action_steps``, ``exec_start``, ``horizon``, ``d_action``); a model is
anything with ``sample_actions(obs_history, key) -> (B, horizon, d_action)``.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class QueueState:
    """State of the action-queue wrapper.

    Attributes:
        obs_hist: ``{key: (B, T_obs, ...)}`` the last T_obs observations (oldest first).
        actions: (B, n_action_steps, d_action) the queued chunk.
        idx: int32 scalar, index of the next queued action; ``n_action_steps`` = empty.
    """

    obs_hist: dict
    actions: jax.Array
    idx: jax.Array


def queue_init(cfg, obs: Mapping[str, jax.Array]) -> QueueState:
    """Starts an episode from the first single-step observation ``{key: (B, ...)}``; the history
    is filled with copies of it (as LeRobot does)."""
    hist = {k: jnp.repeat(obs[k][:, None], cfg.n_obs_steps, axis=1) for k in cfg.obs_keys}
    b = jax.tree.leaves(hist)[0].shape[0]
    return QueueState(
        obs_hist=hist,
        actions=jnp.zeros((b, cfg.n_action_steps, cfg.d_action), jnp.float32),
        idx=jnp.asarray(cfg.n_action_steps, jnp.int32),
    )


def push_obs(cfg, hist: dict, obs: Mapping[str, jax.Array]) -> dict:
    """Drops the oldest step of ``hist`` ``{key: (B, T_obs, ...)}`` and appends ``obs``."""
    return {k: jnp.concatenate([hist[k][:, 1:], obs[k][:, None]], axis=1) for k in cfg.obs_keys}


def queue_step(cfg, model, state: QueueState, obs, key):
    """One executed step: push ``obs`` (single step, ``{key: (B, ...)}``), re-plan when the
    queue is empty, pop one action.

    Returns:
        ``(new_state, action (B, d_action))`` (normalized units). The whole batch re-plans in
        lockstep (``idx`` is shared), so call :func:`queue_init` for all envs at episode start.
    """
    hist = push_obs(cfg, state.obs_hist, obs)

    def replan(_):
        chunk = model.sample_actions(hist, key)
        return jax.lax.dynamic_slice_in_dim(chunk, cfg.exec_start, cfg.n_action_steps, axis=1)

    empty = state.idx >= cfg.n_action_steps
    actions = jax.lax.cond(empty, replan, lambda _: state.actions, None)
    idx = jnp.where(empty, 0, state.idx)
    action = jax.lax.dynamic_index_in_dim(actions, idx, axis=1, keepdims=False)
    return QueueState(obs_hist=hist, actions=actions, idx=idx + 1), action


@struct.dataclass
class EnsembleState:
    """State of ACT's temporal ensembler (online form of LeRobot's ACTTemporalEnsembler).

    Attributes:
        obs_hist: ``{key: (B, T_obs, ...)}`` last observations.
        sum_wa: (B, horizon, d_action) sum over earlier chunks of w * a for each future offset.
        sum_w: (horizon,) sum of weights for each future offset.
        count: (horizon,) int32 number of predictions so far for each future offset.
    """

    obs_hist: dict
    sum_wa: jax.Array
    sum_w: jax.Array
    count: jax.Array


def ensemble_init(cfg, obs: Mapping[str, jax.Array]) -> EnsembleState:
    """Starts an episode from the first single-step observation ``{key: (B, ...)}``."""
    hist = {k: jnp.repeat(obs[k][:, None], cfg.n_obs_steps, axis=1) for k in cfg.obs_keys}
    b = jax.tree.leaves(hist)[0].shape[0]
    return EnsembleState(
        obs_hist=hist,
        sum_wa=jnp.zeros((b, cfg.horizon, cfg.d_action), jnp.float32),
        sum_w=jnp.zeros((cfg.horizon,), jnp.float32),
        count=jnp.zeros((cfg.horizon,), jnp.int32),
    )


def ensemble_update(state: EnsembleState, chunk: jax.Array, coeff: float):
    """Adds a new chunk (B, horizon, d) predicted now and pops the action for now.

    The action executed at time t is ``sum_i w_i a_i / sum_i w_i`` over every chunk that
    predicted time t, with ``w_i = exp(-coeff * i)`` and i = 0 the oldest such chunk.

    Returns:
        ``(state shifted by one step, action (B, d))``.
    """
    w = jnp.exp(-coeff * state.count.astype(jnp.float32))  # (H,)
    sum_wa = state.sum_wa + w[None, :, None] * chunk.astype(jnp.float32)
    sum_w = state.sum_w + w
    action = sum_wa[:, 0] / sum_w[0]
    count = state.count + 1
    shift = lambda x: jnp.concatenate([x[:, 1:], jnp.zeros_like(x[:, :1])], axis=1)
    new = state.replace(
        sum_wa=shift(sum_wa),
        sum_w=jnp.concatenate([sum_w[1:], jnp.zeros((1,), sum_w.dtype)]),
        count=jnp.concatenate([count[1:], jnp.zeros((1,), count.dtype)]),
    )
    return new, action


def ensemble_step(cfg, model, state: EnsembleState, obs, key, coeff: float = 0.01):
    """One executed step with temporal ensembling: predict a chunk every step and average.

    Returns:
        ``(new_state, action (B, d_action))`` (normalized units).
    """
    hist = push_obs(cfg, state.obs_hist, obs)
    chunk = model.sample_actions(hist, key)
    state = state.replace(obs_hist=hist)
    return ensemble_update(state, chunk, coeff)
