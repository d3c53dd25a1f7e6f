"""A small pure environment interface (Brax / MuJoCo Playground style).

``Env.reset(key) -> State`` and ``Env.step(state, action) -> State`` are pure functions of
arrays: jit them, vmap them over a batch of keys / states, or ``lax.map`` them (faster on CPU).

A control step is: the command from the action (``_control``), ``n_substeps`` MJX physics steps
holding it, then the task's bookkeeping (``_finish``). Subclasses implement those two hooks;
:meth:`Env.step` and :meth:`Env.scan_steps` are the only code that joins them, so every way of
stepping (substeps in a ``lax.scan``, substeps unrolled, or one flat scan over the physics steps
of a whole rollout) runs the same operations (up to float32 rounding, as different programs).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class State:
    """One environment's state (add a leading batch axis to every leaf for a batch).

    Attributes:
        data: the ``mujoco.mjx.Data`` after the last control step.
        obs: observation dict; ``obs["state"]`` is (9,) float32: the 7 arm joint positions (rad)
            and the 2 finger openings (m), the layout of the action; ``obs["ee_pose"]`` is (7,)
            float32: end-effector position (3, m) and quaternion (4, w x y z).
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


def _select(cond, a, b):
    """``a`` where ``cond`` else ``b``, leaf by leaf (``cond`` a () bool)."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


class Env:
    """Base class: an MJX model plus fixed control timing.

    Subclasses set ``self._mj_model`` (mujoco.MjModel), ``self._mjx_model``, ``self._n_substeps``
    and ``self._ctrl_dt``, and implement ``reset``, ``_control`` and ``_finish``.
    """

    _mj_model: Any
    _mjx_model: Any
    _n_substeps: int
    _ctrl_dt: float

    def reset(self, key: jax.Array) -> State:
        """Starts an episode from a PRNG key. Pure; vmappable over keys."""
        raise NotImplementedError

    def _control(self, state: State, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The command for ``action`` from ``state``: (ctrl (nu,), () bool bad action)."""
        raise NotImplementedError

    def _finish(self, state: State, data: Any, bad_action: jax.Array) -> State:
        """The State after a control step from ``state`` whose physics ended in ``data``."""
        raise NotImplementedError

    def step(self, state: State, action: jax.Array, unroll: bool = False) -> State:
        """Advances one control step: ``n_substeps`` physics steps holding the command.

        Pure; vmappable over (state, action). Both forms run the same operations; being
        different XLA programs, their continuous results may differ by float32 rounding.

        Args:
            state: current State.
            action: (action_size,) command (see the subclass for its meaning and clipping).
            unroll: False runs the physics substeps in one ``lax.scan`` (a small program);
                True writes them out as straight-line code (``n_substeps`` copies of the
                physics step: compiles longer, but inside a scan over control steps it avoids a
                loop nested in a loop, which XLA runs slowly on CPU).

        Returns:
            The next State (the subclass says what an ended episode or a bad action does).
        """
        from mujoco import mjx

        ctrl, bad_action = self._control(state, action)
        data = state.data.replace(ctrl=ctrl)
        if unroll:
            for _ in range(self._n_substeps):
                data = mjx.step(self._mjx_model, data)
        else:

            def body(d, _):
                return mjx.step(self._mjx_model, d), None

            data, _ = jax.lax.scan(body, data, None, length=self._n_substeps)
        return self._finish(state, data, bad_action)

    def scan_steps(
        self,
        state: State,
        policy: Callable[[Any, State, Any], tuple[Any, jax.Array]],
        carry: Any = (),
        xs: Any = None,
        length: int | None = None,
        record: Callable[[State, Any, jax.Array, State], Any] | None = None,
    ):
        """Runs T control steps as ONE ``lax.scan`` over their physics substeps.

        The same operations as T calls of :meth:`step` with the actions ``policy`` chooses
        (equal up to float32 rounding: a different XLA program), but as a single flat loop: XLA
        on CPU runs a scan over control steps around the substep scan (both around MJX's solver
        loop) far slower per physics step. The policy acts on the first
        substep of each control step and the bookkeeping (``_finish``) is kept from the last;
        the policy and bookkeeping run on every substep and are selected, so keep them cheap.

        Args:
            state: State before the first step (no batch axis; vmap for batches).
            policy: ``policy(carry, state, x) -> (carry, action)``: chooses the action of a
                control step from the State before it and that step's slice of ``xs`` (None
                when ``xs`` is None). Its carry stops changing once the episode has ended.
            carry: the policy's initial carry (a pytree of arrays; ``()`` for none).
            xs: pytree of per-step inputs with leading axis T, or None.
            length: T, required when ``xs`` is None (static).
            record: ``record(before, policy_carry, action, after) -> pytree`` of what to keep
                per control step (``policy_carry``: the carry that chose ``action``); default
                nothing.

        Returns:
            ``((final State, final policy carry), records)``, every leaf of ``records`` with a
            leading axis T.
        """
        from mujoco import mjx

        n = self._n_substeps
        if xs is None:
            if length is None:
                raise ValueError("scan_steps needs xs or length, got neither")
            t = int(length)
            xs_sub = None
        else:
            t = int(jax.tree_util.tree_leaves(xs)[0].shape[0])
            xs_sub = jax.tree_util.tree_map(lambda x: jnp.repeat(x, n, axis=0), xs)
        if record is None:
            record = lambda before, c, a, after: ()

        def body(c, inp):
            state, carry, chooser, data, action = c
            k, x = inp
            first, last = k == 0, k == n - 1
            carry_new, action_new = policy(carry, state, x)
            chooser = _select(first, carry, chooser)
            carry = _select(first & (state.done <= 0), carry_new, carry)
            action = jnp.where(first, action_new, action)
            ctrl, bad_action = self._control(state, action)
            data = mjx.step(self._mjx_model, data.replace(ctrl=ctrl))
            after = self._finish(state, data, bad_action)
            rec = record(state, chooser, action, after)
            state = _select(last, after, state)
            data = _select(last, after.data, data)
            return (state, carry, chooser, data, action), rec

        ks = jnp.tile(jnp.arange(n, dtype=jnp.int32), t)
        action0 = jnp.zeros((self.action_size,), jnp.float32)
        init = (state, carry, carry, state.data, action0)
        (state, carry, *_), recs = jax.lax.scan(body, init, (ks, xs_sub))
        # Records are final on the last substep of each control step.
        recs = jax.tree_util.tree_map(lambda r: r[n - 1 :: n], recs)
        return (state, carry), recs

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


def float_flag(x) -> jax.Array:
    """Bool array -> float32 array of 0/1."""
    return jnp.asarray(x, dtype=jnp.float32)
