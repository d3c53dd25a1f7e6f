"""Tests of the scripted experts (envs/expert.py).

Fast tests drive the expert's decision logic on real reset states (small compiled programs).
The slow ones run complete expert episodes on the environment's own MJX physics at its default
solver settings, on the CPU: one compiled single-episode program per task, called once per
episode (``batch_rollout(batch="one")``, the fast way on CPU), episodes just long enough for the
expert's phases. Every episode must succeed, and MuJoCo C, replaying the episode's actions from
the same initial state on the same model, must reach the same outcome (the engines agree).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import expert, scene, tasks

#: Control steps per episode: the expert's phases take 9.4 s (282 steps) for a pick and place,
#: 20 s (600 steps) for exploratory when the first object is silent; plus a margin.
N_STEPS = {"localization": 310, "identification": 310, "li": 310, "exploratory": 630}


@pytest.fixture(scope="module")
def explo():
    env = envs.make("exploratory")
    return env, expert.make_expert(env)


def test_config_validation(explo):
    env, _ = explo
    with pytest.raises(ValueError, match="lift_s"):
        expert.ExpertConfig(lift_s=0.0)
    with pytest.raises(ValueError, match="did you mean 'lift_s'"):
        expert.make_expert(env, lfit_s=1.0)
    with pytest.raises(ValueError, match="n_steps"):
        expert.rollout(env, jax.random.key(0), n_steps=0)


def test_action_noise_is_smooth_knots_on_the_arm_only():
    key = jax.random.key(3)
    noise = jax.jit(expert.action_noise, static_argnums=3)
    period, scale = 10, 0.01
    offsets = np.stack([np.asarray(noise(key, t, scale, period)) for t in range(31)])
    # The fingers are never perturbed.
    assert np.all(offsets[:, 7:] == 0)
    # At the knots: the scaled standard normal drawn from the knot's key.
    for i in range(4):
        want = scale * np.asarray(jax.random.normal(jax.random.fold_in(key, i), (7,)))
        np.testing.assert_allclose(offsets[i * period, :7], want, atol=2**-16)
    # On the 2^-16 rad grid (bit-exact across programs).
    np.testing.assert_array_equal(offsets * 2**16, np.round(offsets * 2**16))
    # Between them: linear (second differences vanish inside a period, not across a knot).
    second = offsets[2:] - 2 * offsets[1:-1] + offsets[:-2]
    inside = [t for t in range(29) if (t + 1) % period != 0]
    np.testing.assert_allclose(second[inside], 0, atol=2**-14)
    assert np.abs(second[period - 1]).max() > 1e-5
    # A pure function of (key, step); another episode's key gives other offsets; 0 is off.
    np.testing.assert_array_equal(np.asarray(noise(key, 17, scale, period)), offsets[17])
    assert np.abs(np.asarray(noise(jax.random.key(4), 17, scale, period)) - offsets[17]).max() > 0
    assert np.all(np.asarray(noise(key, 17, 0.0, period)) == 0)
    with pytest.raises(ValueError, match="joint_rad"):
        expert.ActionNoise(joint_rad=0.5)
    with pytest.raises(ValueError, match="period_steps"):
        expert.ActionNoise(joint_rad=0.01, period_steps=0)
    rec = expert.ActionNoise(0.01, 7).record()
    assert expert.ActionNoise.from_record(rec) == expert.ActionNoise(0.01, 7)
    assert expert.ActionNoise.from_record(None).joint_rad == 0.0


def test_first_object_is_a_listeners_choice(explo):
    """Exploratory: the first object tried does not depend on which one sounds."""
    env, ex = explo
    keys = jax.random.split(jax.random.key(3), 64)

    @jax.jit
    @jax.vmap
    def first(k):
        s = env.reset(k)
        return ex.init(s, jax.random.fold_in(k, 1)).obj, s.info["target_object"]

    obj, target = jax.device_get(first(keys))
    same = obj == target
    assert 0.25 < same.mean() < 0.75  # both branches occur, neither is preferred
    assert set(np.unique(obj)) == {0, 1}


def test_decisions_and_speed_limits(explo):
    """Shake end: heard -> carry, silent -> put back; rise end: next object or done."""
    env, ex = explo
    state = jax.jit(env.reset)(jax.random.key(0))
    es0 = ex.init(state, jax.random.key(1))
    act = jax.jit(ex.act)
    dur = ex.durations

    def at(phase, t, active, **kw):
        info = dict(state.info, source_active=jnp.asarray(active))
        es = es0._replace(phase=jnp.int32(phase), t=jnp.int32(t), **kw)
        return act(es, state.replace(info=info))

    es, _ = at(expert.SHAKE, dur[expert.SHAKE] - 1, True)
    assert int(es.phase) == expert.CARRY and bool(es.heard) and int(es.tried) == 1
    es, _ = at(expert.SHAKE, dur[expert.SHAKE] - 1, False)
    assert int(es.phase) == expert.PLACE and not bool(es.heard)
    # A sound outside the shake is not taken as the answer (the expert listens while shaking).
    es, _ = at(expert.LIFT, 3, True)
    assert int(es.phase) == expert.LIFT and not bool(es.heard)
    es, _ = at(expert.RISE, dur[expert.RISE] - 1, False, tried=jnp.int32(1))
    assert int(es.phase) == expert.APPROACH and int(es.obj) == 1 - int(es0.obj)
    es, _ = at(expert.RISE, dur[expert.RISE] - 1, False, tried=jnp.int32(2))
    assert int(es.phase) == expert.DONE
    # Joint targets move within the speed limit even when the IK goal is far away.
    q_far = es0.q_cmd + 1.0
    _, a = at(expert.APPROACH, 0, False, q_ik=q_far)
    step = np.asarray(expert.PANDA_MAX_JOINT_SPEED) * ex.config.speed_fraction * env.ctrl_dt
    assert np.all(np.abs(np.asarray(a[:7] - es0.q_cmd)) <= step * (1 + 1e-5))
    assert 0 <= float(a[7]) <= scene.FINGER_MAX_M


def _c_replay(env, s, actions):
    """MuJoCo C replays (T, 9) actions from the reset State ``s`` (numpy leaves, one env).

    Returns (success, failure, steps): the episode's end as ``envs.tasks`` defines it (an object
    resting on a box floor: success if it is the target in the target box).
    """
    import mujoco

    m, ids, info = env.mj_model, env.ids, s.info
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos)
    d.ctrl[:] = np.asarray(s.data.ctrl)
    mujoco.mj_forward(m, d)
    target, tbox = int(info["target_object"]), int(info["target_box"])
    box = np.asarray(info["box_pos"])
    lo, hi = np.asarray(scene.ACTION_LOW), np.asarray(scene.ACTION_HIGH)
    prev = np.stack([d.xpos[b] for b in ids.obj_body])
    for t, a in enumerate(np.asarray(actions)):
        d.ctrl[:] = np.clip(a, lo, hi)
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
        pos = np.stack([d.xpos[b] for b in ids.obj_body])
        speed = np.linalg.norm(pos - prev, axis=-1) / env.ctrl_dt
        prev = pos
        rel = pos[:, None, :] - box[None]
        inside = np.all(np.abs(rel[..., :2]) < scene.BOX_INNER_HALF_M, -1)
        inside &= rel[..., 2] < scene.OBJECT_HALF_SIZE_M + 0.01
        inside &= (speed < env.config.rest_speed_m_s)[:, None]
        if inside.any():
            ok = bool(inside[target, tbox])
            return ok, not ok, t + 1
    return False, False, len(actions)


def _pick_keys(env, want, n=32, seed=11):
    """Keys whose reset / expert choice satisfy each predicate in ``want`` (one key each)."""
    ex = expert.make_expert(env)
    keys = jax.random.split(jax.random.key(seed), n)

    @jax.jit
    @jax.vmap
    def facts(k):
        s = env.reset(k)
        first = ex.init(s, jax.random.fold_in(k, 1)).obj
        return s.info["target_object"], s.info["target_box"], first

    target, box, first = jax.device_get(facts(keys))
    chosen = []
    for pred in want:
        ok = np.flatnonzero(pred(target, box, first))
        assert len(ok), "no key satisfies the episode choice"
        chosen.append(keys[int(ok[0])])
    return jnp.stack(chosen)


def _check_episode(env, o, i, keys, task, n_steps):
    assert o["actions"].shape[1:] == (n_steps, 9)
    assert o["phase"].shape[1:] == (n_steps,)
    assert o["obs"]["state"].shape[1:] == (n_steps, 9)
    assert np.all(np.isfinite(o["actions"][i]))
    low, high = np.asarray(scene.ACTION_LOW), np.asarray(scene.ACTION_HIGH)
    assert np.all(o["actions"][i] >= low - 1e-6) and np.all(o["actions"][i] <= high + 1e-6)
    assert bool(o["success"][i]), (
        f"{task} episode {i} failed in phase {expert.PHASE_NAMES[int(o['fail_phase'][i])]}"
    )
    n = int(o["length"][i])
    assert int(o["success_step"][i]) == n and int(o["fail_phase"][i]) == -1
    assert bool(o["done"][i, n - 1]) and not bool(o["done"][i, n - 2])
    assert float(o["reward"][i, n - 1]) == 1.0 and float(o["reward"][i].sum()) == 1.0
    # Smooth joint targets: per-step changes within the Panda's speed limits while live.
    dq = np.abs(np.diff(o["actions"][i, :n, :7], axis=0))
    limit = np.asarray(expert.PANDA_MAX_JOINT_SPEED) / 30.0
    assert np.all(dq <= limit + 1e-5)
    phases = o["phase"][i, :n]
    seen = [p for j, p in enumerate(phases) if j == 0 or p != phases[j - 1]]
    names = [expert.PHASE_NAMES[p] for p in seen]
    assert names[:4] == ["approach", "descend", "grasp", "lift"]
    assert names[-2:] in (["lower", "release"], ["release", "retreat"]), names
    # MuJoCo C on the same model and actions ends the same way (within a few steps).
    # (MuJoCo C may need a few more steps for the cube to come to rest: hold the last action.)
    s0 = jax.tree_util.tree_map(lambda x: x[i], jax.device_get(tasks.batch_reset(env, keys)))
    acts = np.concatenate([o["actions"][i, :n], np.repeat(o["actions"][i, n - 1 : n], 15, 0)])
    ok, failed, n_c = _c_replay(env, s0, acts)
    assert ok and not failed, f"{task} episode {i}: MuJoCo C replay did not succeed ({n_c} steps)"
    assert abs(n_c - n) <= 15
    return names


#: Longest stretch of control steps the expert may stand still (joints and fingers move less
#: than :data:`STILL_TOL` per step): well below the quick preset's 20-step ACT chunk. The first
#: expert stood still 32 steps above the box; with settling holds capped, 19-22 (the grasp's
#: squeeze, the top of the lift, above the box); with the short grasp, the lift's lead and no
#: hold at the end of the carry, at most 13 (measured on localization: 7).
MAX_STILL_STEPS = 13
STILL_TOL = 5e-4


def _longest_still_run(state: np.ndarray) -> int:
    still = np.abs(np.diff(state, axis=0)).max(axis=1) < STILL_TOL
    best = cur = 0
    for v in still:
        cur = cur + 1 if v else 0
        best = max(best, cur)
    return best


@pytest.mark.slow
@pytest.mark.parametrize("task", ["localization", "identification", "li"])
def test_expert_succeeds(task):
    """Two MJX episodes: both objects (localization, li) and both sounds / boxes (identification,
    li) are covered."""
    env = envs.make(task)
    if task == "localization":
        want = [lambda t, b, f: t == 0, lambda t, b, f: t == 1]
    elif task == "identification":
        want = [lambda t, b, f: b == 0, lambda t, b, f: b == 1]
    else:
        want = [lambda t, b, f: (t == 0) & (b == 1), lambda t, b, f: (t == 1) & (b == 0)]
    keys = _pick_keys(env, want)
    n_steps = N_STEPS[task]
    o = jax.device_get(expert.batch_rollout(env, keys, n_steps=n_steps, batch="one"))
    for i in range(len(keys)):
        names = _check_episode(env, o, i, keys, task, n_steps)
        assert "shake" not in names and "place" not in names
        # The expert carried the object it was told is the target.
        assert int(o["first_object"][i]) == int(o["target_object"][i])
        # No wait longer than an action chunk: a policy seeing only the present cannot time one
        # (the old 31-step hold above the box left every trained policy holding the cube there).
        still = _longest_still_run(o["obs"]["state"][i, : int(o["length"][i])])
        assert still <= MAX_STILL_STEPS, f"{task} episode {i}: the arm stood still {still} steps"
    if task != "localization":
        # Identification-type tasks: the box follows the sound (A -> box 0, B -> box 1).
        assert np.all(o["target_box"] == o["sound_id"][:, 0])
        assert set(o["target_box"].tolist()) == {0, 1}


@pytest.mark.slow
def test_exploratory_both_branches():
    env = envs.make("exploratory")
    keys = _pick_keys(env, [lambda t, b, f: f == t, lambda t, b, f: f != t])  # sounding, silent
    n_steps = N_STEPS["exploratory"]
    o = jax.device_get(expert.batch_rollout(env, keys, n_steps=n_steps, batch="one"))
    sounding = _check_episode(env, o, 0, keys, "exploratory", n_steps)
    silent = _check_episode(env, o, 1, keys, "exploratory", n_steps)
    assert int(o["first_object"][0]) == int(o["target_object"][0])
    assert int(o["first_object"][1]) != int(o["target_object"][1])
    # First object sounding: shake once, then straight to the box.
    assert sounding.count("shake") == 1 and "place" not in sounding
    # First object silent: shake, put it back, go to the other one, shake it, carry it.
    assert silent.count("shake") == 2 and silent.count("place") == 1
    assert silent.index("place") < silent.index("carry")
    ph = o["phase"][1]
    first_shake = np.flatnonzero(ph == expert.SHAKE)
    first_shake = first_shake[first_shake < np.flatnonzero(ph == expert.PLACE)[0]]
    assert not np.any(o["source_active"][1, first_shake])  # it really was silent
    # The put-back object rests where it was picked up (within 1 cm) and is not in the box.
    first = int(o["first_object"][1])
    start, end = o["object_pos"][1, 0, first], o["object_pos"][1, int(o["length"][1]) - 1, first]
    assert np.linalg.norm(end[:2] - start[:2]) < 0.01 and abs(end[2] - start[2]) < 0.005
    # The sounding object sounded while it was shaken (what the expert listened to).
    assert np.any(o["source_active"][0, o["phase"][0] == expert.SHAKE])
