"""Batched closed-loop evaluation: a replay of the expert reaches the expert's success rate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from s2a2_jax import evaluate as ev


def test_wilson_interval_matches_formula():
    lo, hi = ev.wilson_interval(73, 100)
    # Reference values of the Wilson score interval for 73/100 at 95%.
    assert abs(lo - 0.6357) < 1e-3 and abs(hi - 0.8073) < 1e-3
    assert ev.wilson_interval(0, 10)[0] == 0.0
    assert ev.wilson_interval(10, 10)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        ev.wilson_interval(3, 2)


@struct.dataclass
class _ToyEnv:
    info: dict
    done: jax.Array
    metrics: dict


@struct.dataclass
class _ToyState:
    env: _ToyEnv
    obs: dict


class _ToyPipeline:
    """A point on a line driven towards a goal drawn at reset: the episode ends (a success)
    within 0.05 of the goal, or as a failure past 2.0; goals beyond 1.5 are never reached."""

    unroll_physics = False

    def _state(self, x, goal):
        info = {"sound_id": jnp.int32(0), "source_pos": jnp.stack([goal, goal, goal])}
        near = jnp.abs(x - goal) < 0.05
        done = near | (x > 2.0)
        obs = {"state": jnp.stack([x, goal]), "rgb": x[None], "spatial_map": x[None]}
        obs |= {"spectrogram": x[None]}
        return _ToyState(_ToyEnv(info, done.astype(jnp.float32), {"success": near * 1.0}), obs)

    def reset(self, key):
        return self._state(jnp.float32(0.0), jax.random.uniform(key, (), jnp.float32, 0.2, 1.7))

    def step(self, ps, action):
        x, goal = ps.obs["state"]
        frozen = ps.env.done > 0
        x = jnp.where(frozen, x, x + jnp.clip(action[0], 0.0, 0.03))
        new = self._state(x, goal)
        new = new.replace(env=new.env.replace(done=jnp.maximum(new.env.done, ps.env.done)))
        return new, new.obs


def test_stepwise_rollout_equals_scanned():
    """The CPU's stepwise rollout (one jitted control step per call, early stop) gives the same
    outcome, end steps and frames as the scanned rollout on the same keys."""
    pipe = _ToyPipeline()
    n_steps = 70  # goals up to ~1.2 are reached by 0.03 per step within 40 steps

    def act(obs, t, key):
        x, goal = obs["state"][:, 0], obs["state"][:, 1]
        return jnp.stack([jnp.minimum(goal - x, 1.5 - x)] * 9, -1)

    fn = ev.make_rollout(pipe, None, n_steps, n_video=2, policy_step=act)
    keys = jax.random.split(jax.random.key(0), 6)
    scanned = jax.device_get(jax.jit(fn, static_argnums=0)(None, None, None, keys))
    stepwise = jax.device_get(ev.compile_rollout(pipe, fn, stepwise=True)(None, None, None, keys))
    assert isinstance(ev.compile_rollout(pipe, fn), ev.StepwiseRollout) == (
        jax.default_backend() == "cpu"
    )
    ok = np.asarray(scanned["success"])
    assert 0 < ok.sum() < len(ok)  # some goals reached, some not: both branches are covered
    for k in ("success", "done", "steps_to_done", "sound_id", "source_pos"):
        np.testing.assert_array_equal(stepwise[k], scanned[k])
    for k, v in scanned["frames"].items():
        np.testing.assert_array_equal(stepwise["frames"][k], v)
