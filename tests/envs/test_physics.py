"""Physics behaviour of the MJX tasks under scripted joint-space motions.

A batch of 4 environments runs one scripted episode each in chunks of 50 control steps (one
compiled program per task, shared with tests/envs/test_tasks.py through ``envs.tasks.rollout``'s
cache). Joint targets come from a numpy damped-least-squares IK on MuJoCo C (test-only code).
"""

import mujoco
import numpy as np
import pytest

import envs
from envs import scene, tasks

CHUNK = 50
B = 4
R_DOWN = np.diag([1.0, -1.0, -1.0])  # the home orientation: ee z down, fingers along world y


def ik(m, target, q0, iters=60):
    """7 joint angles putting the ee site at ``target`` with the home orientation."""
    d = mujoco.MjData(m)
    q = np.array(q0, float)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    site = m.site("ee").id
    for _ in range(iters):
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        r = d.site_xmat[site].reshape(3, 3)
        e = np.r_[
            target - d.site_xpos[site], 0.5 * sum(np.cross(r[:, i], R_DOWN[:, i]) for i in range(3))
        ]
        mujoco.mj_jacSite(m, d, jp, jr, site)
        j = np.vstack([jp[:, :7], jr[:, :7]])
        q = np.clip(
            q + j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), e), scene.Q_MIN, scene.Q_MAX
        )
    assert np.linalg.norm(e) < 1e-4, f"IK did not converge for {target}"
    return q


def _segment(qa, qb, fa, fb, n):
    t = np.linspace(0, 1, n + 1)[1:, None]
    q = qa + (qb - qa) * t
    f = np.full((n, 2), fa) + (fb - fa) * t
    return np.concatenate([q, f], 1)


def pick_script(m, obj_pos, place_pos=None, lift_m=0.10):
    """(T, 9) actions: above the object, down, close, lift ``lift_m``, [carry, open].

    Returns the actions and the step index at which the lift (and its hold) ends.
    """
    home = np.array(scene.HOME_QPOS[:7])
    q_above = ik(m, obj_pos + [0, 0, 0.15], home)
    q_at = ik(m, obj_pos, q_above)
    q_lift = ik(m, obj_pos + [0, 0, lift_m], q_at)
    parts = [
        _segment(home, q_above, 0.04, 0.04, 40),
        _segment(q_above, q_above, 0.04, 0.04, 10),
        _segment(q_above, q_at, 0.04, 0.04, 30),
        _segment(q_at, q_at, 0.04, 0.04, 10),
        _segment(q_at, q_at, 0.04, 0.0, 15),
        _segment(q_at, q_at, 0.0, 0.0, 10),
        _segment(q_at, q_lift, 0.0, 0.0, 30),
        _segment(q_lift, q_lift, 0.0, 0.0, 20),
    ]
    lifted = sum(len(p) for p in parts)
    if place_pos is not None:
        q_box = ik(m, place_pos + [0, 0, 0.15], q_lift)
        parts += [
            _segment(q_lift, q_box, 0.0, 0.0, 40),
            _segment(q_box, q_box, 0.0, 0.0, 10),
            _segment(q_box, q_box, 0.0, 0.04, 10),
            _segment(q_box, q_box, 0.04, 0.04, 25),
        ]
    return np.concatenate(parts).astype(np.float32), lifted


def run_chunks(env, state, actions):
    """Runs (B, T, 9) actions, env by env (fastest on CPU) in chunks of CHUNK steps.

    Returns the final batched State and a dict of (B, T, ...) trajectories.
    """
    import jax

    t_total = actions.shape[1]
    pad = (-t_total) % CHUNK
    actions = np.concatenate([actions, np.repeat(actions[:, -1:], pad, 1)], 1)
    finals, trajs = [], []
    for b in range(actions.shape[0]):
        s = jax.tree_util.tree_map(lambda x, b=b: x[b], state)
        parts = []
        for c in range(0, actions.shape[1], CHUNK):
            s, tr = tasks.rollout_one(env, s, actions[b, c : c + CHUNK])
            parts.append({k: np.asarray(v) for k, v in tr.items()})
        finals.append(s)
        trajs.append({k: np.concatenate([p[k] for p in parts])[:t_total] for k in parts[0]})
    final = jax.tree_util.tree_map(lambda *x: np.stack(x), *finals)
    traj = {k: np.stack([t[k] for t in trajs]) for k in trajs[0]}
    return final, traj


def _idle(t):
    return np.tile(np.asarray(scene.HOME_QPOS, np.float32), (t, 1))


@pytest.fixture(scope="module")
def pick_and_place():
    """Localization: env 0 puts the target in the box, env 1 the other object, 2-3 idle."""
    import jax

    env = envs.make("localization")
    state = tasks.batch_reset(env, jax.random.split(jax.random.PRNGKey(7), B))
    obj0 = np.asarray(state.info["object_pos"])
    target = np.asarray(state.info["target_object"])
    box = np.asarray(state.info["box_pos"])[0, 0]
    s0, lifted = pick_script(env.mj_model, obj0[0, target[0]], box)
    s1, _ = pick_script(env.mj_model, obj0[1, 1 - target[1]], box)
    t = len(s0)
    actions = np.stack([s0, s1, _idle(t), _idle(t)])
    final, traj = run_chunks(env, state, actions)
    return dict(env=env, obj0=obj0, target=target, final=final, traj=traj, lifted=lifted)


@pytest.mark.slow
def test_grasp_and_lift_keeps_object(pick_and_place):
    p = pick_and_place
    i = p["target"][0]
    pos = p["traj"]["object_pos"][0, :, i]  # (T, 3)
    ee = p["traj"]["obs_ee_pose"][0, :, :3]
    t = p["lifted"] - 1
    # lifted by 10 cm (servo tracking error allowed) and still between the pads
    assert 0.085 < pos[t, 2] - p["obj0"][0, i, 2] < 0.11
    assert np.linalg.norm(pos[t] - ee[t]) < 0.015
    # held during the 20-step hold after the lift: moves with the hand, does not slip
    hold = slice(t - 19, t + 1)
    assert np.ptp(pos[hold] - ee[hold], axis=0).max() < 0.002
    fingers = p["traj"]["obs_state"][0, t, 7:]
    np.testing.assert_allclose(fingers, scene.OBJECT_HALF_SIZE_M, atol=0.002)


@pytest.mark.slow
def test_release_above_box_lands_inside(pick_and_place):
    p = pick_and_place
    box = np.asarray(p["final"].info["box_pos"])[0, 0]
    for b, obj in ((0, p["target"][0]), (1, 1 - p["target"][1])):
        end = np.asarray(p["final"].info["object_pos"])[b, obj]
        assert np.all(np.abs(end[:2] - box[:2]) < scene.BOX_INNER_HALF_M), (b, end, box)
        assert end[2] < scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M + 0.005
    m = p["final"].metrics
    # env 0 placed the sounding object: success; env 1 the silent one: failure, episode over
    assert m["success"][0] == 1 and m["failure"][0] == 0 and p["final"].done[0] == 1
    assert m["failure"][1] == 1 and m["success"][1] == 0 and p["final"].done[1] == 1
    assert p["traj"]["reward"][0].sum() == 1 and p["traj"]["reward"][1].sum() == 0
    # after the episode ended the state is frozen
    done1 = int(np.argmax(p["traj"]["done"][1]))
    assert np.ptp(p["traj"]["object_pos"][1, done1:], axis=0).max() == 0


@pytest.mark.slow
def test_objects_at_rest_stay_put_for_5_s(pick_and_place):
    p = pick_and_place
    n = int(round(5.0 / p["env"].ctrl_dt))
    assert p["traj"]["object_pos"].shape[1] >= n
    for b in (2, 3):
        drift = np.linalg.norm(p["traj"]["object_pos"][b, :n] - p["obj0"][b], axis=-1)
        assert drift.max() < 1e-3, (b, drift.max())
        assert p["final"].metrics["success"][b] == 0 and p["final"].done[b] == 0


@pytest.mark.slow
def test_exploratory_emission_follows_speed():
    import jax

    env = envs.make("exploratory")
    state = tasks.batch_reset(env, jax.random.split(jax.random.PRNGKey(3), B))
    assert not np.any(np.asarray(state.info["source_active"]))
    obj0 = np.asarray(state.info["object_pos"])
    target = np.asarray(state.info["target_object"])
    s0, lifted = pick_script(env.mj_model, obj0[0, target[0]])  # moves the sounding object
    s1, _ = pick_script(env.mj_model, obj0[1, 1 - target[1]])  # moves the silent one
    t = len(s0)
    _, traj = run_chunks(env, state, np.stack([s0, s1, _idle(t), _idle(t)]))
    pos = traj["object_pos"][np.arange(B), :, target]  # (B, T, 3) sounding object
    prev = np.concatenate([obj0[np.arange(B), target][:, None], pos[:, :-1]], 1)
    speed = np.linalg.norm(pos.astype(np.float64) - prev, axis=-1) / env.ctrl_dt
    thr = env.config.explore_speed_threshold_m_s
    active = traj["source_active"]
    clear = np.abs(speed - thr) > 2e-5  # ignore float32 ties at the threshold
    clear[:, : env.config.explore_settle_steps] = False
    assert not active[:, : env.config.explore_settle_steps].any()  # settling: silent
    np.testing.assert_array_equal(active[clear], speed[clear] > thr)
    assert active[0].sum() >= 20  # lifted for 30 steps at about 0.1 m/s
    assert not active[0, :40].any()  # before the hand arrives, the object is still
    assert not active[1:].any()  # silent object moved, or nothing moved: no sound
    np.testing.assert_allclose(traj["source_pos"], pos, atol=1e-6)
