"""Batched closed-loop evaluation: a replay of the expert reaches the expert's success rate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import expert
from s2a2_jax import evaluate as ev
from s2a2_jax.pipeline import ObsConfig, Pipeline


def test_wilson_interval_matches_formula():
    lo, hi = ev.wilson_interval(73, 100)
    # Reference values of the Wilson score interval for 73/100 at 95%.
    assert abs(lo - 0.6357) < 1e-3 and abs(hi - 0.8073) < 1e-3
    assert ev.wilson_interval(0, 10)[0] == 0.0
    assert ev.wilson_interval(10, 10)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        ev.wilson_interval(3, 2)


@pytest.mark.slow
def test_expert_replay_reaches_expert_success():
    n, steps = 3, 400
    env = envs.make("localization")
    pipe = Pipeline(env, obs_config=ObsConfig(image_size=16))
    key = jax.random.key(5)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    # evaluate() resets episode i with fold_in(keys[i], 0) and the pipeline passes env_key(.)
    env_keys = jax.vmap(lambda k: Pipeline.env_key(jax.random.fold_in(k, 0)))(keys)
    traj = jax.jit(jax.vmap(lambda k: expert.rollout(env, k, n_steps=steps)))(env_keys)
    actions = traj["actions"]

    def replay(obs, t, k):
        return actions[:, t]

    res = ev.evaluate(
        pipe, None, (None, None, None), key, n_episodes=n, n_steps=steps, policy_step=replay
    )
    np.testing.assert_array_equal(res.success, np.asarray(traj["success"]))
    assert res.success_rate == float(np.mean(traj["success"]))
    assert res.success.any(), "the expert should succeed on some of these episodes"
    ended = np.asarray(traj["length"]) < steps
    np.testing.assert_array_equal(res.steps_to_done[ended], np.asarray(traj["length"])[ended])
