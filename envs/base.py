"""A small pure environment interface (Brax / MuJoCo Playground style).

``Env.reset(key) -> State`` and ``Env.step(state, action) -> State`` are pure functions of
arrays: jit them, vmap them over a batch of keys / states, or ``lax.map`` them (faster on CPU).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class State:
    """One environment's state (add a leading batch axis to every leaf for a batch).

    Attributes:
        data: the ``mujoco.mjx.Data`` after the last control step.
        obs: observation dict; ``obs["state"]`` is (9,) float32: end-effector position (3, m),
            end-effector quaternion (4, w x y z), finger openings (2, m).
        reward: () float32.
        done: () float32, 1.0 once the episode has ended (success, failure, time limit or error).
        metrics: dict of () float32 scalars (``"success"``, ``"error"``, ...).
        info: dict of per-episode arrays (acoustic scene, privileged truth, step counter, rng).
    """

    data: Any
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array] = struct.field(default_factory=dict)
    info: dict[str, Any] = struct.field(default_factory=dict)


class Env:
    """Base class: an MJX model plus fixed control timing.

    Subclasses set ``self._mj_model`` (mujoco.MjModel), ``self._mjx_model`` and
    ``self._n_substeps`` and implement ``reset`` and ``step``.
    """

    _mj_model: Any
    _mjx_model: Any
    _n_substeps: int
    _ctrl_dt: float

    def reset(self, key: jax.Array) -> State:
        """Starts an episode from a PRNG key. Pure; vmappable over keys."""
        raise NotImplementedError

    def step(self, state: State, action: jax.Array) -> State:
        """Advances one control step. Pure; vmappable over (state, action)."""
        raise NotImplementedError

    @property
    def mj_model(self):
        """The compiled ``mujoco.MjModel`` (for MuJoCo C, rendering, ids)."""
        return self._mj_model

    @property
    def mjx_model(self):
        """The ``mujoco.mjx.Model`` used by ``step``."""
        return self._mjx_model

    @property
    def action_size(self) -> int:
        return int(self._mj_model.nu)

    @property
    def ctrl_dt(self) -> float:
        """Control period (s)."""
        return self._ctrl_dt

    @property
    def sim_dt(self) -> float:
        """Physics timestep (s) actually used: ``ctrl_dt / n_substeps``."""
        return float(self._mj_model.opt.timestep)

    @property
    def n_substeps(self) -> int:
        return self._n_substeps

    def _physics(self, data, ctrl: jax.Array):
        """Runs ``n_substeps`` physics steps holding ``ctrl``, in one ``lax.scan``."""
        from mujoco import mjx

        data = data.replace(ctrl=ctrl)

        def body(d, _):
            return mjx.step(self._mjx_model, d), None

        data, _ = jax.lax.scan(body, data, None, length=self._n_substeps)
        return data


def float_flag(x) -> jax.Array:
    """Bool array -> float32 array of 0/1."""
    return jnp.asarray(x, dtype=jnp.float32)
