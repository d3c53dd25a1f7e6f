"""The Panda MJCF against Franka's DH table, and the scene's layout rules (MuJoCo C only)."""

import mujoco
import numpy as np
import pytest

from envs import scene

# Craig's modified DH (a, d, alpha) of joints 1-7 (Franka's published values), not the MJCF.
DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
]


def _rotx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rotz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x, y, z):
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def dh_fk(q):
    """Base -> flange, base -> ee (fingertip centre) 4x4 transforms from the DH table."""
    t = np.eye(4)
    for (a, d, alpha), qi in zip(DH, q, strict=True):
        t = t @ _rotx(alpha) @ _trans(a, 0, 0) @ _rotz(qi) @ _trans(0, 0, d)
    flange = t @ _trans(0, 0, 0.107)
    ee = flange @ _rotz(-np.pi / 4) @ _trans(0, 0, 0.1034)
    return flange, ee


@pytest.fixture(scope="module")
def model():
    return scene.load_mj_model()


def _site_pose(m, d, name):
    t = np.eye(4)
    t[:3, :3] = d.site(name).xmat.reshape(3, 3)
    t[:3, 3] = d.site(name).xpos
    return t


def test_kinematics_match_dh_table(model, rng):
    m = model
    d = mujoco.MjData(m)
    ids = scene.scene_ids(m)
    base = np.eye(4)
    base[:3, 3] = scene.ROBOT_BASE_M
    lo, hi = np.array(scene.Q_MIN), np.array(scene.Q_MAX)
    for _ in range(25):
        q = rng.uniform(lo, hi)
        d.qpos[list(ids.arm_qpos)] = q
        mujoco.mj_kinematics(m, d)
        flange, ee = dh_fk(q)
        np.testing.assert_allclose(_site_pose(m, d, "flange"), base @ flange, atol=2e-6)
        np.testing.assert_allclose(_site_pose(m, d, "ee"), base @ ee, atol=2e-6)
        # every hinge turns about the z axis of its DH frame
        t = np.eye(4)
        for i, ((a, dd, alpha), qi) in enumerate(zip(DH, q, strict=True)):
            t = t @ _rotx(alpha) @ _trans(a, 0, 0) @ _rotz(qi) @ _trans(0, 0, dd)
            j = m.joint(f"joint{i + 1}").id
            np.testing.assert_allclose(d.xaxis[j], (base @ t)[:3, 2], atol=2e-6)
            np.testing.assert_allclose(d.xanchor[j], (base @ t)[:3, 3], atol=2e-6)


def test_limits_and_actuators(model):
    m = model
    ids = scene.scene_ids(m)
    np.testing.assert_allclose(
        m.jnt_range[[m.joint(n).id for n in scene.ARM_JOINT_NAMES]].T, [scene.Q_MIN, scene.Q_MAX]
    )
    assert m.nu == 9
    assert [m.actuator(i).name for i in range(m.nu)] == list(scene.ACTUATOR_NAMES)
    np.testing.assert_allclose(m.actuator_ctrlrange.T, [scene.ACTION_LOW, scene.ACTION_HIGH])
    assert ids.finger_qpos == (7, 8) and ids.arm_qpos == tuple(range(7))
    # force limits: 87 N m on joints 1-4, 12 N m on 5-7
    np.testing.assert_allclose(m.actuator_forcerange[:7, 1], [87] * 4 + [12] * 3)


def test_geoms_are_renderable_and_collide_as_documented(model):
    m = model
    g_t = mujoco.mjtGeom
    allowed = {
        int(g_t.mjGEOM_BOX),
        int(g_t.mjGEOM_CAPSULE),
        int(g_t.mjGEOM_ELLIPSOID),
        int(g_t.mjGEOM_SPHERE),
    }
    colliding = set()
    for g in range(m.ngeom):
        assert m.geom_matid[g] >= 0, f"geom {m.geom(g).name} has no material"
        assert int(m.geom_type[g]) in allowed, f"geom {m.geom(g).name} type {m.geom_type[g]}"
        if m.geom_contype[g] or m.geom_conaffinity[g]:
            colliding.add(m.geom(g).name)
    walls = {f"{b}_wall_{w}" for b in scene.BOX_NAMES for w in ("xp", "xn", "yp", "yn")}
    expected = {"left_pad", "right_pad", "obj_a_geom", "obj_b_geom", "table"} | walls
    assert colliding == expected
    # the two objects look identical; the other roles are distinguishable
    rgba = {m.geom(g).name: tuple(m.geom_rgba[g]) for g in range(m.ngeom)}
    assert rgba["obj_a_geom"] == rgba["obj_b_geom"]
    others = {
        rgba[n]
        for n in (
            "table",
            "floor",
            "box_a_wall_xp",
            "box_b_wall_xp",
            "left_pad",
            "hand_body",
            "link1_housing",
            "mic0",
        )
    }
    assert len(others) == 8 and rgba["obj_a_geom"] not in others


def test_layout_matches_audio_and_constants(model):
    from audio.arrays import sim_layout

    m = model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    centers = sim_layout(center_xy=scene.WORKSPACE_CENTER_XY_M, z=scene.TABLE_Z_M).centers
    mics = np.array([d.geom(f"mic{i}").xpos for i in range(4)])
    np.testing.assert_allclose(mics, centers, atol=1e-6)
    np.testing.assert_allclose(scene.MIC_ARRAY_CENTERS_M, centers, atol=1e-9)
    assert np.all(m.geom_contype[[m.geom(f"mic{i}").id for i in range(4)]] == 0)
    # table top, robot base 0.5 m behind the workspace centre, room bounds
    t = m.geom("table")
    assert abs(t.pos[2] + t.size[2] - scene.TABLE_Z_M) < 1e-9
    np.testing.assert_allclose(d.body("link0").xpos, scene.ROBOT_BASE_M)
    wc = np.array(scene.WORKSPACE_CENTER_M)
    np.testing.assert_allclose(wc - d.body("link0").xpos, [0.5, 0, 0], atol=1e-12)
    np.testing.assert_allclose(wc, np.array(scene.ROOM_SIZE_M) * [0.5, 0.5, 0] + [0, 0, 0.75])
    for name, xy in scene.BOX_CENTERS_XY_M.items():
        np.testing.assert_allclose(d.body(name).xpos, [*xy, scene.TABLE_Z_M])
    # spawn region keeps whole objects off the boxes and the microphone arrays
    corners = np.array([[x, y] for x in scene.SPAWN_X_M for y in scene.SPAWN_Y_M])
    for xy in scene.BOX_CENTERS_XY_M.values():
        gap = np.abs(corners - xy).max(axis=1)
        assert np.all(gap > scene.BOX_INNER_HALF_M + 0.01 + scene.OBJECT_HALF_SIZE_M)
    for c in centers:
        dist = np.linalg.norm(corners - c[:2], axis=1)
        assert np.all(dist > 0.045 + np.sqrt(2) * scene.OBJECT_HALF_SIZE_M)
    # cameras look at the workspace centre
    for cam in scene.CAMERA_NAMES:
        pos, mat = d.cam(cam).xpos, d.cam(cam).xmat.reshape(3, 3)
        view = -mat[:, 2]
        to_c = wc - pos
        miss = np.linalg.norm(to_c - view * (to_c @ view))
        assert miss < 1e-3, (cam, miss)


def test_home_pose_points_down_and_is_above_workspace(model):
    m = model
    d = mujoco.MjData(m)
    d.qpos[:9] = scene.HOME_QPOS
    mujoco.mj_kinematics(m, d)
    ee = d.site("ee")
    assert ee.xpos[2] > scene.TABLE_Z_M + 0.3
    np.testing.assert_allclose(ee.xmat.reshape(3, 3)[:, 2], [0, 0, -1], atol=1e-6)


def test_task_variants_compile_for_mjx():
    from mujoco import mjx

    for objects, boxes in [(("obj_a",), scene.BOX_NAMES), (scene.OBJECT_NAMES, ("box_a",))]:
        m = scene.load_mj_model(objects=objects, boxes=boxes)
        assert m.nq == 9 + 7 * len(objects)
        ids = scene.scene_ids(m)
        assert ids.objects == tuple(objects) and ids.boxes == tuple(boxes)
        mjx.put_model(m)
    with pytest.raises(ValueError, match="obj_a"):
        scene.load_mj_model(objects=("obj_c",))
    with pytest.raises(ValueError, match="sim_dt"):
        scene.load_mj_model(sim_dt=-1.0)
