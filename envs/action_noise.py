"""Collection-time action noise for the scripted experts (DART-style; off by default)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["ActionNoise", "action_noise", "suffix"]


@dataclasses.dataclass(frozen=True)
class ActionNoise:
    """Perturbation of the *executed* arm commands during collection (DART-style noise
    injection; off by default, not in the paper).

    A policy that imitates only the expert's own path never sees a state off it, and its first
    small error compounds: it meets states the demonstrations never showed. Collected with this
    noise, the arm is pushed off the nominal path while the stored action stays the expert's
    clean command, which leads back towards it; the demonstrations then hold corrective labels
    around the path. The noise is a smooth random offset of each of the 7 arm joint targets
    (independent Gaussian knots every ``period_steps`` control steps, linearly interpolated), a
    pure function of the episode's key and the step, so a replay can add it again
    (:func:`action_noise`). The fingers are never perturbed. At 0.01 rad the localization
    expert still succeeds in every attempt (6 of 6 measured); at 0.02 rad in 6 of 10.
    """

    joint_rad: float = 0.0
    """Standard deviation of each arm joint's offset at the knots (rad); 0 turns it off."""
    period_steps: int = 10
    """Control steps between knots (10 at 30 Hz: a third of a second)."""

    def __post_init__(self):
        if not (np.isfinite(self.joint_rad) and 0.0 <= self.joint_rad <= 0.2):
            raise ValueError(
                f"action noise joint_rad must be in [0, 0.2] rad, got {self.joint_rad}"
            )
        if int(self.period_steps) < 1:
            raise ValueError(f"action noise period_steps must be >= 1, got {self.period_steps}")

    def record(self) -> dict:
        """As stored in a dataset's record (``dataset.json``)."""
        return {"joint_rad": float(self.joint_rad), "period_steps": int(self.period_steps)}

    @classmethod
    def from_record(cls, rec: dict | None) -> ActionNoise:
        """From a dataset's record (``None``: a dataset collected without noise)."""
        return cls() if rec is None else cls(float(rec["joint_rad"]), int(rec["period_steps"]))


def action_noise(
    key: jax.Array, step: jax.Array, joint_rad: jax.Array | float, period_steps: int
) -> jax.Array:
    """The (9,) offset added to the expert's command at control ``step`` of the episode whose
    noise key is ``key`` (collection uses ``fold_in(env_key, 2)``), for ``ActionNoise`` fields
    ``joint_rad`` (may be traced) and ``period_steps`` (static); zeros for the fingers. Jittable
    and vmappable."""
    p = int(period_steps)
    step = jnp.asarray(step, jnp.int32)
    i, f = step // p, (step % p).astype(jnp.float32) / p
    knot = lambda j: jax.random.normal(jax.random.fold_in(key, j), (7,), jnp.float32)
    arm = jnp.asarray(joint_rad, jnp.float32) * ((1.0 - f) * knot(i) + f * knot(i + 1))
    # On a grid of 2^-16 rad (1.5e-5): the float rounding of two differently compiled programs
    # (collection and a replay) then gives the same offsets, bit for bit.
    arm = jnp.round(arm * _NOISE_GRID) / _NOISE_GRID
    return jnp.concatenate([arm, jnp.zeros((2,), jnp.float32)])


_NOISE_GRID = float(2**16)


def suffix(joint_rad: float) -> str:
    """The name suffix of datasets and runs collected with this noise (``""`` when off)."""
    return f"_noise{round(joint_rad * 1000)}mrad" if joint_rad > 0 else ""
