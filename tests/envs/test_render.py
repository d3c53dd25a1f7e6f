"""The JAX ray-cast renderer against MuJoCo's C ray caster (``mujoco.mj_multiRay``).

Oracle: for the same camera rays, MuJoCo C's first-hit geom id, distance and surface normal. The
renderer must agree on >= 98% of the pixels (ids), and on matched pixels the distance and normal
must agree too.
"""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import camera as R

_TOY_XML = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>
    <material name="blue" rgba="0.1 0.2 0.9 1"/>
    <material name="invisible" rgba="1 1 1 0"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.8 0.8 0.8 1"/>
    <geom name="table" type="box" size="0.4 0.3 0.02" pos="0 0 0.3" rgba="0.6 0.4 0.2 1"/>
    <geom name="tile" type="plane" size="0.16 0.08 0.01" pos="0.7 0.55 0.001" euler="0 0 30"
          rgba="0 1 0 1"/>
    <geom name="leg" type="cylinder" size="0.03 0.15" pos="0.3 -0.2 0.15" rgba="0.3 0.3 0.3 1"/>
    <geom name="hidden" type="box" size="0.3 0.3 0.3" pos="0 0 0.6" group="3"/>
    <geom name="clear" type="sphere" size="0.2" pos="0 0 0.6" material="invisible"/>
    <body name="arm" pos="-0.25 0 0.32">
      <joint name="j1" type="hinge" axis="0 0 1"/>
      <geom name="link1" type="capsule" fromto="0 0 0 0 0 0.3" size="0.04" rgba="1 1 1 1"/>
      <body pos="0 0 0.3">
        <joint name="j2" type="hinge" axis="0 1 0"/>
        <geom name="link2" type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" material="blue"/>
        <geom name="hand" type="box" size="0.02 0.05 0.03" pos="0.32 0 0" rgba="1 0 0 1"/>
      </body>
    </body>
    <body name="cube" pos="0.1 0 0.4">
      <freejoint/>
      <geom name="cube" type="box" size="0.03 0.04 0.05" rgba="0.9 0.9 0.1 1"/>
    </body>
    <body name="ball" pos="-0.05 0.1 0.4">
      <freejoint/>
      <geom name="ball" type="sphere" size="0.04" rgba="0.1 0.9 0.9 1"/>
    </body>
    <body name="egg" pos="0.05 -0.12 0.4">
      <freejoint/>
      <geom name="egg" type="ellipsoid" size="0.03 0.05 0.07" rgba="0.9 0.1 0.9 1"/>
    </body>
    <body name="can" pos="-0.1 -0.1 0.4">
      <freejoint/>
      <geom name="can" type="cylinder" size="0.035 0.06" rgba="0.5 0.9 0.3 1"/>
    </body>
    <body name="pill" pos="0.15 0.12 0.4">
      <freejoint/>
      <geom name="pill" type="capsule" size="0.025 0.05" rgba="0.9 0.5 0.1 1"/>
    </body>
    <camera name="front" pos="1.2 0 0.9" xyaxes="0 1 0 -0.6 0 0.8" fovy="45"/>
    <camera name="side" pos="0 -1.2 0.9" xyaxes="1 0 0 0 0.6 0.8" fovy="60"/>
    <camera name="top" pos="0 0 2" fovy="50"/>
  </worldbody>
</mujoco>
"""

_GEOMGROUP = np.array(R.DEFAULT_GEOMGROUP, np.uint8)
_SIZE = (24, 32)


def _random_state(m: mujoco.MjModel, rng: np.random.Generator) -> mujoco.MjData:
    """Random hinge angles and free-body poses above the table, after C forward kinematics."""
    d = mujoco.MjData(m)
    for j in range(m.njnt):
        adr = m.jnt_qposadr[j]
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            d.qpos[adr : adr + 3] = rng.uniform([-0.3, -0.25, 0.35], [0.3, 0.25, 0.6])
            q = rng.normal(size=4)
            d.qpos[adr + 3 : adr + 7] = q / np.linalg.norm(q)
        elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            d.qpos[adr] = rng.uniform(-2.0, 2.0)
    mujoco.mj_forward(m, d)
    return d


def _mujoco_rays(m, d, cam_names, size, geomgroup=_GEOMGROUP):
    """MuJoCo C's first hit (geom id, distance, normal) for every pixel ray of every camera."""
    spec = R.build_spec(m, cam_names, tuple(int(g) for g in geomgroup))
    u, v = R.pixel_rays(spec.cam_fovy_deg, size)
    h, w = size
    ids = np.empty((len(cam_names), h, w), np.int32)
    dist = np.empty((len(cam_names), h, w))
    normal = np.empty((len(cam_names), h, w, 3))
    for c, cam in enumerate(spec.cam_ids):
        d_cam = np.stack(
            np.broadcast_arrays(u[c][None, :], v[c][:, None], -np.ones((h, 1))), axis=-1
        ).astype(np.float64)
        d_world = d_cam @ d.cam_xmat[cam].reshape(3, 3).T
        d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
        n = h * w
        gid = np.zeros(n, np.int32)
        dst = np.zeros(n)
        nrm = np.zeros(3 * n)
        mujoco.mj_multiRay(
            m, d, d.cam_xpos[cam].copy(), d_world.reshape(-1), geomgroup, 1, -1, gid, dst, nrm,
            n, 1e10,
        )  # fmt: skip
        ids[c] = gid.reshape(h, w)
        dist[c] = dst.reshape(h, w)
        normal[c] = nrm.reshape(h, w, 3)
    return ids, dist, normal


@pytest.fixture(scope="module")
def toy():
    m = mujoco.MjModel.from_xml_string(_TOY_XML)
    rng = np.random.default_rng(7)
    datas = [_random_state(m, rng) for _ in range(4)]
    return m, datas


@pytest.fixture(scope="module")
def toy_cast(toy):
    """JAX rays for the 4 toy states, one jitted vmap (one compile)."""
    m, datas = toy
    cams = ("front", "side", "top")
    spec = R.build_spec(m, cams)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *[mjx.put_data(m, d) for d in datas])

    @jax.jit
    def f(b):
        return jax.vmap(lambda d: R.cast_rays(spec, d, _SIZE))(b)

    return cams, spec, jax.tree.map(np.asarray, f(batch))


def test_spec_skips_hidden_and_transparent_geoms(toy):
    m, _ = toy
    spec = R.build_spec(m)
    names = [m.geom(int(g)).name for g in spec.geom_ids]
    assert "hidden" not in names and "clear" not in names
    assert {"floor", "table", "link2", "egg", "can", "pill", "tile"} <= set(names)
    # Material colour used when the geom rgba is the default; geom rgba otherwise.
    np.testing.assert_allclose(spec.geom_rgb[names.index("link2")], [0.1, 0.2, 0.9], atol=1e-6)
    np.testing.assert_allclose(spec.geom_rgb[names.index("hand")], [1, 0, 0], atol=1e-6)
    assert spec.cam_ids == (0, 1)
    # The same static description from the MJX model (no static precomputation there).
    spec_mjx = R.build_spec(mjx.put_model(m))
    np.testing.assert_array_equal(spec_mjx.geom_ids, spec.geom_ids)
    np.testing.assert_allclose(spec_mjx.geom_rgb, spec.geom_rgb)
    np.testing.assert_allclose(spec_mjx.geom_size, spec.geom_size)
    assert spec_mjx.geom_types == spec.geom_types and spec_mjx.static_index.size == 0
    static_names = {names[j] for j in spec.static_index}
    assert {"floor", "table", "tile", "leg"} <= static_names and "cube" not in static_names
    assert "link1" not in static_names
    # A mocap body moves without joints; a tracking camera moves: neither counts as static.
    xml = """<mujoco><worldbody><geom name="ground" type="plane" size="1 1 .1"/>
      <body name="m" mocap="true"><geom name="mocap_box" type="box" size=".1 .1 .1"/></body>
      <camera name="front" pos="0 0 2"/><camera name="side" pos="1 0 2" mode="trackcom"/>
      </worldbody></mujoco>"""
    m2 = mujoco.MjModel.from_xml_string(xml)
    spec2 = R.build_spec(m2, cameras=("front",))
    assert [m2.geom(int(spec2.geom_ids[j])).name for j in spec2.static_index] == ["ground"]
    assert R.build_spec(m2).static_index.size == 0
    # Showing group 3 brings the hidden geom back.
    spec3 = R.build_spec(m, geomgroup=(1, 1, 1, 1, 0, 0))
    assert "hidden" in [m.geom(int(g)).name for g in spec3.geom_ids]


def test_geom_ids_distances_normals_match_mujoco(toy, toy_cast):
    m, datas = toy
    cams, _, out = toy_cast
    for b, d in enumerate(datas):
        ids_ref, dist_ref, n_ref = _mujoco_rays(m, d, cams, _SIZE)
        ids = out["geom_id"][b]
        agree = np.mean(ids == ids_ref)
        assert agree >= 0.98, f"state {b}: only {agree:.3f} of pixels agree with mj_multiRay"
        # The scene must actually be in view: many distinct geoms and few empty pixels.
        assert len(np.unique(ids_ref[ids_ref >= 0])) >= 6
        both = (ids == ids_ref) & (ids >= 0)
        np.testing.assert_allclose(out["dist"][b][both], dist_ref[both], rtol=1e-3, atol=1e-4)
        cos = np.abs(np.sum(out["normal"][b][both] * n_ref[both], axis=-1))
        assert np.mean(cos > 0.999) > 0.99, f"state {b}: normals disagree with MuJoCo"
        miss = ids_ref < 0
        assert np.all(np.isinf(out["dist"][b][miss & (ids < 0)]))


def test_segmentation_and_rgb_vmap_over_states(toy, toy_cast):
    m, datas = toy
    cams, spec, out = toy_cast
    batch = jax.tree.map(lambda *x: jnp.stack(x), *[mjx.put_data(m, d) for d in datas[:2]])

    @jax.jit
    def f(b):
        rgb = jax.vmap(lambda d: R.render_data(m, d, _SIZE, cams))(b)
        seg = jax.vmap(lambda d: R.render_segmentation_data(m, d, _SIZE, cams))(b)
        return rgb, seg

    rgb, seg = jax.tree.map(np.asarray, f(batch))
    assert rgb.shape == (2, len(cams), *_SIZE, 3) and rgb.dtype == np.uint8
    assert seg.shape == (2, len(cams), *_SIZE) and seg.dtype == np.int32
    np.testing.assert_array_equal(seg, out["geom_id"][:2])
    # The other nearest-hit search, with every geom traced (no precomputed static hits), gives
    # the same ids.
    assert spec.static_index.size >= 3
    spec_dyn = dataclasses.replace(spec, static_index=np.zeros(0, np.int64))
    seg_grouped = jax.jit(
        jax.vmap(lambda d: R.cast_rays(spec_dyn, d, _SIZE, method="grouped")["geom_id"])
    )(batch)
    np.testing.assert_array_equal(np.asarray(seg_grouped), seg)
    # Colour is the geom colour times a light level in [ambient, 1]; background where no hit.
    for g, rgb_g in zip(spec.geom_ids, spec.geom_rgb, strict=True):
        px = rgb[seg == g].astype(np.float64) / 255.0
        if px.size == 0:
            continue
        level = px.max(axis=-1) / max(rgb_g.max(), 1e-6)
        assert np.all(level >= R.AMBIENT - 0.01) and np.all(level <= 1.0 + 0.01)
        np.testing.assert_allclose(px, level[:, None] * rgb_g[None], atol=3 / 255)
    bg = np.round(np.asarray(R.BACKGROUND_RGB) * 255)
    np.testing.assert_array_equal(rgb[seg < 0], np.broadcast_to(bg, rgb[seg < 0].shape))
    # Different states give different pictures.
    assert np.mean(seg[0] != seg[1]) > 0.01


def test_bad_input(toy):
    m, datas = toy
    d = mjx.put_data(m, datas[0])
    with pytest.raises(ValueError, match="did you mean 'front'"):
        R.render_data(m, d, _SIZE, cameras=("frnt", "side"))
    with pytest.raises(ValueError, match="size"):
        R.render_data(m, d, (0, 32))
    with pytest.raises(ValueError, match="size"):
        R.render_data(m, d, (24,))
    with pytest.raises(ValueError, match="geomgroup"):
        R.build_spec(m, geomgroup=(1, 1))
    with pytest.raises(ValueError, match="sequence of camera names"):
        R.build_spec(m, cameras="front")
    mesh_xml = """<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
      <worldbody><geom name="tet" type="mesh" mesh="t"/><camera name="front"/>
      <camera name="side"/></worldbody></mujoco>"""
    with pytest.raises(ValueError, match="mesh"):
        R.build_spec(mujoco.MjModel.from_xml_string(mesh_xml))


def test_camera_convention_pinhole_projection(toy, toy_cast):
    """MuJoCo's camera convention, checked without the renderer's own ray formula: the top camera
    (at z = 2, identity orientation, looking down -z) must show the floor tile at the pinhole
    projection of its centre (+x world to the right, +y world up in the image, fovy vertical)."""
    m, _ = toy
    cams, _, out = toy_cast
    h, w = _SIZE
    tile, top = m.geom("tile").id, m.camera("top").id
    for b in range(out["geom_id"].shape[0]):
        rows, cols = np.nonzero(out["geom_id"][b, cams.index("top")] == tile)
        assert rows.size >= 5
        cam_z, (tx, ty, tz) = m.cam_pos[top][2], m.geom_pos[tile]
        focal_px = (h / 2) / np.tan(np.deg2rad(m.cam_fovy[top]) / 2)
        col_ref = w / 2 + focal_px * tx / (cam_z - tz) - 0.5
        row_ref = h / 2 - focal_px * ty / (cam_z - tz) - 0.5
        assert abs(cols.mean() - col_ref) < 1.0 and abs(rows.mean() - row_ref) < 1.0


_GL_SCRIPT = """
import sys, numpy as np, mujoco
xml, qpos_path, out_path, h, w = sys.argv[1:6]
m = mujoco.MjModel.from_xml_string(open(xml).read())
r = mujoco.Renderer(m, int(h), int(w))
r.enable_segmentation_rendering()
out = []
for q in np.load(qpos_path):
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    segs = []
    for cam in sys.argv[6:]:
        r.update_scene(d, cam)
        s = r.render()
        segs.append(np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1))
    out.append(segs)
r.close()
np.save(out_path, np.asarray(out, np.int32))
"""


def test_matches_mujoco_opengl_segmentation(toy, toy_cast, tmp_path):
    """A second oracle, independent of the renderer's ray formula: MuJoCo's own OpenGL
    segmentation rendering (``mujoco.Renderer``, EGL), run in a subprocess so the GL backend can
    be chosen. Skipped where no OpenGL context can be made."""
    m, datas = toy
    cams, _, out = toy_cast
    xml, qpos, res = tmp_path / "toy.xml", tmp_path / "qpos.npy", tmp_path / "seg.npy"
    xml.write_text(_TOY_XML)
    np.save(qpos, np.stack([d.qpos for d in datas]))
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    cmd = [sys.executable, "-c", _GL_SCRIPT, str(xml), str(qpos), str(res), *map(str, _SIZE)]
    try:
        proc = subprocess.run(cmd + list(cams), env=env, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.skip("MuJoCo OpenGL rendering timed out")
    if proc.returncode != 0:
        pytest.skip(f"no MuJoCo OpenGL rendering here: {proc.stderr.strip()[-200:]}")
    gl = np.load(res)
    assert gl.shape == out["geom_id"].shape
    agree = np.mean(gl == out["geom_id"], axis=(1, 2, 3))
    assert np.all(agree >= 0.98), f"agreement with MuJoCo's GL segmentation: {agree}"


def _scene_state(m, rng, home=False):
    """A random Panda pose within Franka's joint limits and random object poses over the table."""
    from envs import scene

    d = mujoco.MjData(m)
    ids = scene.scene_ids(m)
    if home:
        q = np.asarray(scene.HOME_QPOS)
    else:
        q = np.concatenate(
            [rng.uniform(scene.Q_MIN, scene.Q_MAX), rng.uniform(0, scene.FINGER_MAX_M, 2)]
        )
    d.qpos[list(ids.arm_qpos + ids.finger_qpos)] = q
    for adr in ids.obj_qpos:
        d.qpos[adr : adr + 3] = [
            rng.uniform(*scene.SPAWN_X_M),
            rng.uniform(*scene.SPAWN_Y_M),
            scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M,
        ]
        yaw = rng.uniform(-np.pi, np.pi)
        d.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    mujoco.mj_forward(m, d)
    return d


@pytest.mark.slow
def test_real_scene_matches_mujoco():
    """The S2A2 scene of the ``li`` task (two objects, two boxes) through ``envs.render``: ids vs
    mj_multiRay at 24 x 32 for the home pose and random arm poses; at home the arm, table,
    objects, boxes and microphone arrays are in view."""
    import envs
    from envs.base import State

    try:
        env = envs.make("li")
    except ImportError as e:  # pragma: no cover - only while envs/tasks.py is not in the tree
        pytest.skip(f"envs.make is not available yet: {e}")
    m = env.mj_model
    rng = np.random.default_rng(3)
    datas = [_scene_state(m, rng, home=True)] + [_scene_state(m, rng) for _ in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *[mjx.put_data(m, d) for d in datas])
    zeros = jnp.zeros(len(datas))
    states = State(data=batch, obs={}, reward=zeros, done=zeros)

    @jax.jit
    def f(s):
        rgb = jax.vmap(lambda x: envs.render(env, x, _SIZE))(s)
        seg = R.render_segmentation(env, s, _SIZE)  # a batch, vmapped inside
        return rgb, seg

    rgb, seg = jax.tree.map(np.asarray, f(states))
    assert rgb.shape == (len(datas), 2, *_SIZE, 3) and rgb.dtype == np.uint8
    assert seg.shape == (len(datas), 2, *_SIZE)
    for b, d in enumerate(datas):
        ids_ref, _, _ = _mujoco_rays(m, d, R.CAMERAS, _SIZE)
        agree = np.mean(seg[b] == ids_ref)
        assert agree >= 0.98, f"state {b}: only {agree:.3f} of pixels agree with mj_multiRay"
    seen = {m.geom(int(g)).name for g in np.unique(seg[0]) if g >= 0}
    for name in ("table", "obj_a_geom", "obj_b_geom", "box_a_wall_xp", "box_b_wall_xp"):
        assert name in seen, f"{name} not visible at the home pose; seen {sorted(seen)}"
    assert any(n.startswith("mic") for n in seen) and any(n.startswith("link") for n in seen)
