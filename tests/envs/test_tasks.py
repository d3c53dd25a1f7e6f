"""Registry, reset rules and batched random-action rollouts of the four tasks.

One compiled single-environment rollout program per task (50 steps), run for a batch of 4
environments one after the other (the fast way on CPU), shared with test_physics.py via
``envs.tasks.rollout_one``'s cache. vmap over ``step`` is checked by tracing (no compile).
"""

import mujoco
import numpy as np
import pytest

import envs
from envs import scene, tasks

B, T = 4, 50


def test_registry_and_config_errors():
    assert envs.names() == ("localization", "identification", "li", "exploratory")
    with pytest.raises(ValueError, match="did you mean 'localization'"):
        envs.make("locallization")
    with pytest.raises(ValueError, match="valid: localization, identification, li, exploratory"):
        envs.make("pick")
    with pytest.raises(ValueError, match="episode_lenght"):
        envs.make("li", episode_lenght=10)
    with pytest.raises(ValueError, match="sim_dt"):
        tasks.TaskConfig(sim_dt=0.1)
    with pytest.raises(ValueError, match="episode_length"):
        tasks.TaskConfig(episode_length=0)
    cfg = tasks.TaskConfig()
    assert cfg.n_substeps == 7
    assert abs(cfg.ctrl_dt / cfg.n_substeps - 1 / 210) < 1e-12


@pytest.mark.parametrize("name", envs.names())
def test_reset_rules(name):
    import jax

    env = envs.make(name)
    spec = tasks.SPECS[name]
    n_obj, n_box = len(spec.objects), len(spec.boxes)
    assert env.action_size == 9 and env.n_objects == n_obj and env.n_boxes == n_box
    assert abs(env.n_substeps * env.sim_dt - 1 / 30) < 1e-9
    n = 64
    s = tasks.batch_reset(env, jax.random.split(jax.random.PRNGKey(0), n))
    info = {k: np.asarray(v) for k, v in s.info.items()}
    assert s.obs["state"].shape == (n, 9)
    assert info["source_pos"].shape == (n, 3) and info["source_pos"].dtype == np.float32
    assert info["object_pos"].shape == (n, n_obj, 3) and info["box_pos"].shape == (n, n_box, 3)
    assert info["source_active"].dtype == bool and info["sound_id"].dtype == np.int32
    pos = info["object_pos"]
    # inside the spawn region, on the table, never in a box, pairwise separated
    assert np.all((pos[..., 0] >= scene.SPAWN_X_M[0]) & (pos[..., 0] <= scene.SPAWN_X_M[1]))
    assert np.all((pos[..., 1] >= scene.SPAWN_Y_M[0]) & (pos[..., 1] <= scene.SPAWN_Y_M[1]))
    np.testing.assert_allclose(pos[..., 2], scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M, atol=1e-6)
    for b in range(n_box):
        gap = np.abs(pos[..., :2] - info["box_pos"][:, b : b + 1, :2]).max(-1)
        assert np.all(gap > scene.BOX_INNER_HALF_M + scene.OBJECT_HALF_SIZE_M)
    if n_obj == 2:
        sep = np.linalg.norm(pos[:, 0] - pos[:, 1], axis=-1)
        assert sep.min() >= env.config.min_object_separation_m - 1e-6
    # randomized across keys; truth consistent with the task table
    assert np.unique(pos.reshape(n, -1), axis=0).shape[0] == n
    assert set(np.unique(info["target_object"])) == set(range(n_obj))
    assert set(np.unique(info["sound_id"])) == set(range(spec.n_sounds))
    if n_box == 2:
        np.testing.assert_array_equal(info["target_box"], info["sound_id"])
    else:
        assert np.all(info["target_box"] == 0)
    np.testing.assert_array_equal(info["source_pos"], pos[np.arange(n), info["target_object"]])
    assert np.all(info["source_active"] == (not spec.exploratory))
    # the reset Data agrees with MuJoCo C's forward kinematics of the same qpos
    m = env.mj_model
    d = mujoco.MjData(m)
    for i in (0, 1):
        d.qpos[:] = np.asarray(s.data.qpos[i])
        mujoco.mj_forward(m, d)
        for field in ("xpos", "xquat", "geom_xpos", "geom_xmat", "site_xpos"):
            np.testing.assert_allclose(
                np.asarray(getattr(s.data, field)[i]).reshape(getattr(d, field).shape),
                getattr(d, field),
                atol=1e-5,
                err_msg=field,
            )
        # state: the 9 joint positions (arm, then fingers); ee_pose: the site and hand frame
        joints = [m.joint(f"joint{j}").qposadr[0] for j in range(1, 8)]
        fingers = [m.joint(n).qposadr[0] for n in scene.FINGER_JOINT_NAMES]
        np.testing.assert_allclose(
            np.asarray(s.obs["state"][i]), d.qpos[joints + fingers], atol=1e-6
        )
        ee = np.r_[d.site("ee").xpos, d.body("hand").xquat]
        np.testing.assert_allclose(np.asarray(s.obs["ee_pose"][i]), ee, atol=1e-5)


def _actions(key_seed):
    rng = np.random.default_rng(key_seed)
    home = np.asarray(scene.HOME_QPOS, np.float32)
    a = home + rng.uniform(-0.3, 0.3, (B, T, 9)).astype(np.float32)
    a[:, :, 7:] = rng.uniform(0.0, 0.04, (B, T, 2))
    # env 2: far outside the limits (must be clipped); env 3: a NaN at step 10
    a[2] = home + rng.uniform(-6.0, 6.0, (T, 9))
    a[3, 10:, 4] = np.nan
    return a


@pytest.mark.slow
@pytest.mark.parametrize("name", envs.names())
def test_random_rollout(name):
    import jax

    env = envs.make(name)
    state = tasks.batch_reset(env, jax.random.split(jax.random.PRNGKey(1), B))
    acts = _actions(1)
    outs = [
        tasks.rollout_one(env, jax.tree_util.tree_map(lambda x, b=b: x[b], state), acts[b])
        for b in range(B)
    ]
    final = jax.tree_util.tree_map(lambda *x: np.stack(x), *[o[0] for o in outs])
    traj = {k: np.stack([np.asarray(o[1][k]) for o in outs]) for k in outs[0][1]}
    # the batched step traces under vmap with the documented shapes
    shapes = jax.eval_shape(jax.vmap(env.step), state, acts[:, 0])
    assert shapes.obs["state"].shape == (B, 9) and shapes.done.shape == (B,)
    assert traj["obs_state"].shape == (B, T, 9)
    assert traj["object_pos"].shape == (B, T, env.n_objects, 3)
    assert traj["source_active"].shape == (B, T) and traj["done"].shape == (B, T)
    assert final.obs["state"].shape == (B, 9) and final.reward.shape == (B,)
    for k, v in traj.items():
        assert np.all(np.isfinite(v)), k
    assert np.all(np.isfinite(np.asarray(final.data.qpos)))
    np.testing.assert_allclose(np.linalg.norm(traj["obs_ee_pose"][..., 3:7], axis=-1), 1, atol=1e-4)
    assert np.all((traj["obs_state"][..., 7:] > -2e-3) & (traj["obs_state"][..., 7:] < 0.042))
    # out-of-limit commands are clipped to the joint limits
    lo, hi = np.asarray(scene.ACTION_LOW), np.asarray(scene.ACTION_HIGH)
    np.testing.assert_allclose(traj["ctrl"][:3], np.clip(acts[:3], lo, hi), atol=1e-6)
    assert (acts[2] > hi).any() and (acts[2] < lo).any()
    # the NaN action ends env 3's episode with the error flag and freezes its state
    m = {k: np.asarray(v) for k, v in final.metrics.items()}
    assert m["error"][3] == 1 and final.done[3] == 1
    assert traj["done"][3, 9] == 0 and np.all(traj["done"][3, 10:] == 1)
    assert np.ptp(traj["obs_state"][3, 10:], axis=0).max() == 0
    assert np.all(m["error"][:3] == 0) and np.all(np.asarray(final.done[:2]) == 0)
    # the robot moved and nothing was placed by chance
    assert np.ptp(traj["obs_ee_pose"][0, :, :3], axis=0).max() > 0.01
    assert np.all(m["success"] == 0)


def _summary(s):
    """The fields of ``rollout_one``'s trajectory that this test compares, from a State."""
    keys = ("obs_state", "ctrl", "object_pos", "done", "error")
    vals = (s.obs["state"], s.data.ctrl, s.info["object_pos"], s.done, s.metrics["error"])
    return {k: np.asarray(v) for k, v in zip(keys, vals, strict=True)}


@pytest.mark.slow
def test_step_forms_agree():
    """``env.step`` with the substeps scanned or unrolled, and the flat rollout (one scan over
    physics steps, ``Env.scan_steps``), compute the same steps, a bad action included.

    They are different XLA programs, so continuous values may differ by float32 rounding;
    commands, flags and counters are exact.
    """
    import jax

    env = envs.make("localization", sim_dt=1 / 60)  # 2 substeps: a small unrolled program
    assert env.n_substeps == 2
    # Jitted, as the step is: an eagerly built state's arrays are uncommitted, and the step's
    # second call (on its own committed output) would compile the step a second time.
    state0 = jax.jit(env.reset)(jax.random.PRNGKey(2))
    rng = np.random.default_rng(0)
    acts = (np.asarray(scene.HOME_QPOS) + rng.uniform(-0.3, 0.3, (3, 9))).astype(np.float32)
    acts[2, 4] = np.nan  # the last step is refused: error, physics state kept, step counted
    scanned = jax.jit(env.step)
    unrolled = jax.jit(lambda s, a: env.step(s, a, unroll=True))
    final, traj = tasks.rollout_one(env, state0, acts)

    s_scan = s_unroll = state0
    for t in range(len(acts)):
        s_scan, s_unroll = scanned(s_scan, acts[t]), unrolled(s_unroll, acts[t])
        ref = _summary(s_scan)
        flat = {k: np.asarray(traj[k][t]) for k in ref}
        for name, got in (("unrolled", _summary(s_unroll)), ("flat", flat)):
            msg = f"step {t}: {name} vs scanned"
            for k in ("obs_state", "object_pos"):
                np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=1e-6, err_msg=msg)
            for k in ("ctrl", "done", "error"):
                np.testing.assert_array_equal(got[k], ref[k], err_msg=msg)
        np.testing.assert_allclose(s_unroll.data.qpos, s_scan.data.qpos, rtol=0, atol=1e-6)
        np.testing.assert_allclose(s_unroll.data.qvel, s_scan.data.qvel, rtol=0, atol=1e-3)
        assert int(s_unroll.info["step"]) == int(s_scan.info["step"])
        assert float(s_scan.metrics["error"]) == (t == 2)
    np.testing.assert_allclose(final.data.qpos, s_scan.data.qpos, rtol=0, atol=1e-6)
    assert float(final.done) == 1 and int(final.info["step"]) == int(s_scan.info["step"]) == 3
