"""Batched closed-loop evaluation: a replay of the expert reaches the expert's success rate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs import scene
from s2a2_jax import evaluate as ev


def test_wilson_interval_matches_formula():
    lo, hi = ev.wilson_interval(73, 100)
    # Reference values of the Wilson score interval for 73/100 at 95%.
    assert abs(lo - 0.6357) < 1e-3 and abs(hi - 0.8073) < 1e-3
    assert ev.wilson_interval(0, 10)[0] == 0.0
    assert ev.wilson_interval(10, 10)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        ev.wilson_interval(3, 2)


REST_Z = scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M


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
        # The "object" rides 5 cm above its resting height while its goal is out of reach.
        z = REST_Z + jnp.where(goal > 1.5, 0.05, 0.0)
        info = {"sound_id": jnp.int32(0), "source_pos": jnp.stack([goal, goal, goal])}
        info |= {"object_pos": jnp.stack([x, goal, z])[None], "target_object": jnp.int32(0)}
        near = jnp.abs(x - goal) < 0.05
        done = near | (x > 2.0)
        obs = {"state": jnp.stack([x, goal]), "rgb": x[None], "spatial_map": x[None]}
        obs |= {"spectrogram": x[None]}
        metrics = {"success": near * 1.0, "failure": (x > 2.0) * 1.0, "error": 0.0 * x}
        return _ToyState(_ToyEnv(info, done.astype(jnp.float32), metrics), obs)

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
    for k in (
        "success",
        "done",
        "steps_to_done",
        "outcome",
        "target_pos",
        "sound_id",
        "source_pos",
    ):
        np.testing.assert_array_equal(stepwise[k], scanned[k])
    # Reached goals are successes; the unreachable ones run out of time with the object lifted.
    names = [ev.OUTCOMES[c] for c in scanned["outcome"]]
    assert names == ["success" if o else "time_limit_lifted" for o in ok]
    for k, v in scanned["frames"].items():
        np.testing.assert_array_equal(stepwise["frames"][k], v)


def test_outcome_codes_rank_success_over_failure_over_error_over_height():
    rest = REST_Z
    m = {
        "success": jnp.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
        "failure": jnp.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0]),
        "error": jnp.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0]),
    }
    z = jnp.array([rest, rest, rest + 0.1, rest + ev.LIFTED_M + 1e-3, rest + ev.LIFTED_M - 1e-3, 0])
    pos = jnp.stack([jnp.zeros(6), jnp.zeros(6), z], -1)
    got = [ev.OUTCOMES[c] for c in np.asarray(ev.outcome_codes(m, pos))]
    assert got == ["success", "wrong_placement", "error", "time_limit_lifted",
                   "time_limit_resting", "success"]  # fmt: skip
    res = ev.EvalResult(np.array([True, False]), np.array([3, 9]), 0.5, (0.1, 0.9),
                        [{"outcome": "success"}, {"outcome": "time_limit_resting"}])  # fmt: skip
    assert res.outcomes["time_limit_resting"] == 1 and sum(res.outcomes.values()) == 2
    assert res.summary().endswith("failures: 1 time limit resting")


def test_trace_records_every_step_of_every_episode():
    """``record_trace`` keeps per episode and step the executed action and the target object's
    position: the last traced position is the rollout's final one, the traced actions are the
    policy's, and an ended episode's trace holds still."""
    pipe = _ToyPipeline()
    n_steps = 50

    def act(obs, t, key):
        x, goal = obs["state"][:, 0], obs["state"][:, 1]
        return jnp.stack([jnp.minimum(goal - x, 1.5 - x)] * 9, -1)

    res = ev.evaluate(
        pipe, None, (None, None, None), jax.random.key(1), n_episodes=5, n_steps=n_steps,
        policy_step=act, record_trace=True,
    )  # fmt: skip
    tr = res.trace
    assert set(tr) == set(ev.TRACE_KEYS)
    assert tr["target_pos"].shape == (5, n_steps, 3) and tr["action"].shape == (5, n_steps, 9)
    assert tr["vectors"].shape == (5, n_steps, 0)  # a policy_step override reads no vectors
    final = np.asarray([r["target_pos"] for r in res.records])
    np.testing.assert_allclose(tr["target_pos"][:, -1], final)
    # The toy's object x is the point; each step moves it by the clipped action.
    x = tr["target_pos"][:, :, 0]
    step = np.diff(np.concatenate([np.zeros((5, 1)), x], 1), axis=1)
    alive = np.arange(n_steps)[None] < res.steps_to_done[:, None]
    np.testing.assert_allclose(
        step[alive], np.clip(tr["action"][:, :, 0], 0, 0.03)[alive], atol=1e-6
    )
    ended = res.steps_to_done < n_steps
    assert ended.any()
    for i in np.nonzero(ended)[0]:
        assert np.all(x[i, res.steps_to_done[i] - 1 :] == x[i, -1])


class _PolicyPipeline(_ToyPipeline):
    """The toy line driven by a policy's first action dimension (``x += 0.03 (1 + tanh(a0))``:
    a fast policy may step past its goal's window and fail past 2.0), with
    observations in a policy config's shapes that change with ``x`` and the goal."""

    def __init__(self, cfg):
        self.cfg = cfg

    def _state(self, x, goal):
        ps = super()._state(x, goal)
        cfg = self.cfg
        (h, w), (mh, mw), (sh, sw) = cfg.image_hw, cfg.map_hw, cfg.spec_hw
        ramp = jnp.linspace(0.0, 1.0, h * w * 3).reshape(h, w, 3)
        img = (ramp + x + goal) % 1.0
        obs = {
            "rgb": (jnp.stack([img, 1.0 - img]) * 255.0).astype(jnp.uint8),
            "spatial_map": jnp.sin(jnp.arange(mh * mw * cfg.n_map_channels) * goal + x).reshape(
                mh, mw, cfg.n_map_channels
            ),
            "spectrogram": jnp.cos(jnp.arange(sh * sw) * 0.1 * (1 + goal) + x).reshape(sh, sw),
            "state": jnp.sin(jnp.arange(cfg.d_state) + 4.0 * goal) + x,
            "pos": jnp.stack([x, goal]),
        }
        return ps.replace(obs=obs)

    def step(self, ps, action):
        x, goal = ps.obs["pos"]
        x = jnp.where(ps.env.done > 0, x, x + 0.03 * (1.0 + jnp.tanh(action[0])))
        new = self._state(x, goal)
        return new.replace(
            env=new.env.replace(done=jnp.maximum(new.env.done, ps.env.done))
        ), new.obs


def test_seeds_in_one_rollout_equal_each_seed_alone():
    """Three seeds' policies stepped as one rollout (vmapped, their policies one after another
    on one batch of environments, or vmapped with matmul convolutions) give each seed the
    outcome, end step and records that evaluating it alone on the same episodes gives (and the
    seeds differ, so a rollout that ran one seed's parameters for all would fail)."""
    import policies
    from policies import base

    cfg = policies.config(
        "act", "ci", "s2a2", image_norm="identity", state_norm="identity",
        action_norm="identity", temporal_ensemble_coeff=None, n_action_steps=2,
    )  # fmt: skip
    pipe = _PolicyPipeline(cfg)
    splits = [base.split(cfg.create(jax.random.key(s))) for s in range(3)]
    graphdef = splits[0][0]
    params, rest = (
        jax.tree.map(lambda *x: jnp.stack(x), *(sp[j] for sp in splits)) for j in (1, 2)
    )
    key, n, t = jax.random.key(4), 5, 40
    together = ev.evaluate_seeds(pipe, cfg, (graphdef, params, rest), key, n, t, vmapped=True)
    apart = ev.evaluate_seeds(pipe, cfg, (graphdef, params, rest), key, n, t, vmapped=False)
    mapped, matmul = (
        ev.evaluate_seeds(
            pipe, cfg, (graphdef, params, rest), key, n, t, vmapped=True, seed_batching=form
        )
        for form in ("map", "matmul")
    )
    assert len(together) == len(apart) == len(mapped) == len(matmul) == 3
    one = ev.compile_rollout(pipe, ev.make_rollout(pipe, cfg, t))  # compiled once for all
    for s in range(3):
        alone = ev.evaluate(pipe, cfg, splits[s], key, n_episodes=n, n_steps=t, compiled=one)
        np.testing.assert_array_equal(apart[s].steps_to_done, alone.steps_to_done)
        for res in (together[s], mapped[s], matmul[s]):
            np.testing.assert_array_equal(res.success, alone.success)
            np.testing.assert_array_equal(res.steps_to_done, alone.steps_to_done)
            for a, b in zip(res.records, alone.records, strict=True):
                a, b = dict(a), dict(b)
                np.testing.assert_allclose(a.pop("target_pos"), b.pop("target_pos"), rtol=1e-5)
                assert a == b
    assert len({tuple(r.steps_to_done) for r in together}) > 1, "the seeds acted alike"
    with pytest.raises(ValueError, match="leading seed axis"):
        ev.evaluate_seeds(pipe, cfg, (graphdef, params, splits[0][2]), key, n, t, vmapped=True)
    with pytest.raises(ValueError, match="unknown seed_batching 'scan'"):
        ev.evaluate_seeds(pipe, cfg, (graphdef, params, rest), key, n, t, seed_batching="scan")
    with pytest.raises(ValueError, match="keeps no video"):
        ev.make_rollout(pipe, cfg, t, n_video=1, n_seeds=3)
