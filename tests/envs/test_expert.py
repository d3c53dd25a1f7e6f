"""Tests of the scripted experts (envs/expert.py).

Fast tests drive the expert's decision logic on real reset states (one small compiled program);
the slow ones run complete MJX episodes on the CPU (one compiled rollout per task, ``lax.map``
over a few keys) and require every episode to succeed.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import expert, scene

_MJX_GRASP = pytest.mark.skipif(
    os.environ.get("S2A2_MJX_EXPERT_TESTS") != "1",
    reason="MJX episodes need the env's solver at iterations=30, ls_iterations=20 (the default 5/8 "
    "drops or ejects the grasped cube in about half of the episodes) and 2-3 min of CPU compile "
    "per task, beyond this file's CI share; set S2A2_MJX_EXPERT_TESTS=1 to run them. The expert "
    "is checked on MuJoCo C physics of the same model below.",
)
#: Env overrides for MJX expert episodes (see _MJX_GRASP).
MJX_SOLVER = {"iterations": 30, "ls_iterations": 20}

N_STEPS = {"localization": 330, "identification": 330, "li": 330, "exploratory": 700}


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


def _run_on_mujoco_c(env, ex, act, key, n_steps):
    """One episode: the JAX expert (``ex.act``) driving MuJoCo C's physics of the same model.

    The env's reset state is copied into MuJoCo C; per control step the expert sees the same
    observation and info the MJX env would give (object poses, exploratory emission rule) and
    the episode ends as ``envs.tasks`` defines it. Returns (success, steps, phases, first, target,
    source_active per step, phase per step).
    """
    import mujoco

    from envs.base import State

    s = jax.jit(env.reset)(key)
    info = jax.device_get(s.info)
    m, ids = env.mj_model, env.ids
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos)
    d.ctrl[:] = np.asarray(s.data.ctrl)
    mujoco.mj_forward(m, d)
    es = ex.init(s, jax.random.fold_in(key, 1))
    first, target, tbox = int(es.obj), int(info["target_object"]), int(info["target_box"])
    box = np.asarray(info["box_pos"])
    prev = np.stack([d.xpos[b] for b in ids.obj_body])
    active = not env.spec.exploratory
    phases, actives = [], []
    for t in range(n_steps):
        pos = np.stack([d.xpos[b] for b in ids.obj_body])
        obs = np.r_[d.site_xpos[ids.ee_site], d.xquat[ids.hand_body], d.qpos[list(ids.finger_qpos)]]
        inf = dict(info, object_pos=pos.astype(np.float32), source_active=np.asarray(active))
        inf["object_quat"] = np.stack([d.xquat[b] for b in ids.obj_body]).astype(np.float32)
        st = State(None, {"state": obs.astype(np.float32)}, 0.0, 0.0, {}, inf)
        phases.append(int(es.phase))
        actives.append(bool(active))
        es, a = act(es, st)
        d.ctrl[:] = np.asarray(a)
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
        pos = np.stack([d.xpos[b] for b in ids.obj_body])
        speed = np.linalg.norm(pos - prev, axis=-1) / env.ctrl_dt
        prev = pos
        active = bool(speed[target] > env.config.explore_speed_threshold_m_s) or not (
            env.spec.exploratory
        )
        rel = pos[:, None, :] - box[None]
        inside = np.all(np.abs(rel[..., :2]) < scene.BOX_INNER_HALF_M, -1)
        inside &= rel[..., 2] < scene.OBJECT_HALF_SIZE_M + 0.01
        inside &= (speed < env.config.rest_speed_m_s)[:, None]
        if inside.any():
            return bool(inside[target, tbox]), t + 1, phases, first, target, actives
    return False, n_steps, phases, first, target, actives


def _phase_names(phases):
    seen = [p for j, p in enumerate(phases) if j == 0 or p != phases[j - 1]]
    return [expert.PHASE_NAMES[p] for p in seen]


@pytest.mark.slow
@pytest.mark.parametrize("task", ["localization", "identification", "li"])
def test_expert_succeeds_on_mujoco_c(task):
    env = envs.make(task)
    ex = expert.make_expert(env)
    act = jax.jit(ex.act)
    for i in range(2):
        ok, n, phases, *_ = _run_on_mujoco_c(env, ex, act, jax.random.key(100 + i), 700)
        names = _phase_names(phases)
        assert ok, f"{task} episode {i} failed after {n} steps; phases {names}"
        assert names[:4] == ["approach", "descend", "grasp", "lift"]
        assert "carry" in names and "shake" not in names and "place" not in names


@pytest.mark.slow
def test_exploratory_both_branches_on_mujoco_c(explo):
    env, ex = explo
    act = jax.jit(ex.act)
    keys = jax.random.split(jax.random.key(5), 32)

    @jax.jit
    @jax.vmap
    def branch(k):
        s = env.reset(k)
        return ex.init(s, jax.random.fold_in(k, 1)).obj == s.info["target_object"]

    b = np.asarray(branch(keys))
    for want_sounding in (True, False):
        key = keys[int(np.argmax(b == want_sounding))]
        ok, n, phases, first, target, actives = _run_on_mujoco_c(env, ex, act, key, 700)
        names = _phase_names(phases)
        assert (first == target) == want_sounding
        assert ok, f"exploratory (first sounding={want_sounding}) failed at {n}: {names}"
        ph, actives = np.asarray(phases), np.asarray(actives)
        if want_sounding:
            assert names.count("shake") == 1 and "place" not in names
            assert actives[ph == expert.SHAKE].any()  # it heard the shaken object
        else:
            assert names.count("shake") == 2 and names.count("place") == 1
            assert names.index("place") < names.index("carry")
            first_shake = (ph == expert.SHAKE) & (
                np.arange(len(ph)) < np.argmax(ph == expert.PLACE)
            )
            assert not actives[first_shake].any()  # the first object really was silent


def _check_episode(o, i, task, n_steps):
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
    # Smooth joint targets: per-step changes within the Panda's speed limits while live.
    dq = np.abs(np.diff(o["actions"][i, :n, :7], axis=0))
    limit = np.asarray(expert.PANDA_MAX_JOINT_SPEED) / 30.0
    assert np.all(dq <= limit + 1e-5)
    phases = o["phase"][i, :n]
    seen = [p for j, p in enumerate(phases) if j == 0 or p != phases[j - 1]]
    assert [expert.PHASE_NAMES[p] for p in seen[:3]] == ["approach", "descend", "grasp"]
    assert expert.RELEASE in seen or expert.LOWER in seen
    return [expert.PHASE_NAMES[p] for p in seen]


@_MJX_GRASP
@pytest.mark.slow
@pytest.mark.parametrize("task", ["localization", "identification", "li"])
def test_expert_succeeds(task):
    env = envs.make(task, **MJX_SOLVER)
    keys = jax.random.split(jax.random.key(11), 2)
    o = jax.device_get(expert.batch_rollout(env, keys, n_steps=N_STEPS[task], batch="map"))
    for i in range(len(keys)):
        seen = _check_episode(o, i, task, N_STEPS[task])
        assert "shake" not in seen and "place" not in seen
    if task != "localization":
        # Identification-type tasks: the box follows the sound (A -> box 0, B -> box 1).
        assert np.all(o["target_box"] == o["sound_id"][:, 0])


@_MJX_GRASP
@pytest.mark.slow
def test_exploratory_both_branches():
    env = envs.make("exploratory", **MJX_SOLVER)
    ex = expert.make_expert(env)
    keys = jax.random.split(jax.random.key(5), 32)

    @jax.jit
    @jax.vmap
    def branch(k):
        s = env.reset(k)
        return ex.init(s, jax.random.fold_in(k, 1)).obj == s.info["target_object"]

    b = np.asarray(branch(keys))
    chosen = jnp.stack([keys[int(np.argmax(b))], keys[int(np.argmax(~b))]])  # sounding, silent
    n_steps = N_STEPS["exploratory"]
    o = jax.device_get(expert.batch_rollout(env, chosen, n_steps=n_steps, batch="map"))
    sounding = _check_episode(o, 0, "exploratory", n_steps)
    silent = _check_episode(o, 1, "exploratory", n_steps)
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
    # The sounding object sounded while it was shaken (what the expert listened to).
    assert np.any(o["source_active"][0, o["phase"][0] == expert.SHAKE])
