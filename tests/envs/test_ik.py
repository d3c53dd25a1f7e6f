"""Tests of envs/ik.py against MuJoCo's C engine (FK, Jacobians) on a toy arm and the Panda."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import ik

# A 6-dof anthropomorphic toy arm (z-y-y-z-y-z) with a free box in the scene, so that the chain's
# qpos/dof addresses are not simply 0..n-1.
TOY_XML = """
<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <body name="box" pos="0.6 0 0.05">
      <freejoint/>
      <geom type="box" size="0.02 0.02 0.02" mass="0.1"/>
    </body>
    <body name="l0" pos="0 0 0.1">
      <joint name="j0" type="hinge" axis="0 0 1" range="-2.8 2.8"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.2" size="0.04" contype="0" conaffinity="0"/>
      <body name="l1" pos="0 0 0.2">
        <joint name="j1" type="hinge" axis="0 1 0" range="-1.7 1.7"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.3" size="0.04" contype="0" conaffinity="0"/>
        <body name="l2" pos="0 0 0.3">
          <joint name="j2" type="hinge" axis="0 1 0" range="-2.5 2.5"/>
          <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.035" contype="0" conaffinity="0"/>
          <body name="l3" pos="0.3 0 0">
            <joint name="j3" type="hinge" axis="1 0 0" range="-2.8 2.8"/>
            <geom type="capsule" fromto="0 0 0 0.05 0 0" size="0.03" contype="0" conaffinity="0"/>
            <body name="l4" pos="0.05 0 0">
              <joint name="j4" type="hinge" axis="0 1 0" range="-2.0 2.0"/>
              <geom type="capsule" fromto="0 0 0 0.08 0 0" size="0.03" contype="0"
                    conaffinity="0"/>
              <body name="l5" pos="0.08 0 0">
                <joint name="j5" type="hinge" axis="1 0 0" range="-2.8 2.8"/>
                <geom type="box" size="0.02 0.04 0.01" contype="0" conaffinity="0"/>
                <site name="tcp" pos="0.05 0.01 0.0" quat="0.9 0.1 0.3 0.2"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
TOY_JOINTS = [f"j{i}" for i in range(6)]


@pytest.fixture(scope="module")
def toy():
    mj = mujoco.MjModel.from_xml_string(TOY_XML)
    chain = ik.make_chain(mj, "tcp", TOY_JOINTS)
    return mj, mjx.put_model(mj), chain


def _c_site_pose(mj, chain, q, qpos0=None):
    d = mujoco.MjData(mj)
    if qpos0 is not None:
        d.qpos[:] = qpos0
    d.qpos[list(chain.qpos_adr)] = q
    mujoco.mj_kinematics(mj, d)
    mujoco.mj_comPos(mj, d)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, d.site_xmat[chain.site_id])
    return d, d.site_xpos[chain.site_id].copy(), quat


def _sample_q(rng, chain, n, shrink=0.85):
    lo, hi = np.array(chain.q_min), np.array(chain.q_max)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * shrink
    return (mid + half * rng.uniform(-1, 1, size=(n, len(lo)))).astype(np.float32)


def test_rotation_helpers_match_mujoco(rng):
    for _ in range(20):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat)
        np.testing.assert_allclose(ik.quat_to_mat(jnp.asarray(quat)), mat.reshape(3, 3), atol=1e-5)
        q_back = np.asarray(ik.mat_to_quat(jnp.asarray(mat.reshape(3, 3), jnp.float32)))
        np.testing.assert_allclose(q_back, quat * np.sign(quat[0]), atol=1e-5)
        vel = np.zeros(3)
        mujoco.mju_quat2Vel(vel, quat * np.sign(quat[0]), 1.0)
        np.testing.assert_allclose(ik.quat_to_rotvec(jnp.asarray(quat)), vel, atol=1e-4)
    # Near-180-degree rotations pick the well-conditioned branch.
    q180 = np.array([1e-4, 0.0, 1.0, 0.0])
    q180 /= np.linalg.norm(q180)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, q180)
    np.testing.assert_allclose(ik.mat_to_quat(jnp.asarray(mat.reshape(3, 3))), q180, atol=1e-4)


def _check_jacobian(mj, chain, q, pos, mat, jac, qpos0=None):
    dc, pos_c, _ = _c_site_pose(mj, chain, q, qpos0)
    jacp, jacr = np.zeros((3, mj.nv)), np.zeros((3, mj.nv))
    mujoco.mj_jacSite(mj, dc, jacp, jacr, chain.site_id)
    dofs = list(chain.dof_adr)
    np.testing.assert_allclose(pos, pos_c, atol=1e-5)
    np.testing.assert_allclose(mat, dc.site_xmat[chain.site_id].reshape(3, 3), atol=1e-5)
    np.testing.assert_allclose(jac[:3], jacp[:, dofs], atol=1e-5)
    np.testing.assert_allclose(jac[3:], jacr[:, dofs], atol=1e-5)


def test_chain_forward_and_jacobian_match_mujoco_c(toy, rng):
    mj, _, chain = toy
    assert chain.has_fk
    fk = jax.jit(jax.vmap(lambda q: (ik.jacobian(chain, q), ik.forward(chain, q)[1])))
    qs = _sample_q(rng, chain, 6)
    (pos, mat, jac), quat = fk(jnp.asarray(qs))
    for i, q in enumerate(qs):
        _check_jacobian(mj, chain, q, pos[i], mat[i], jac[i])
        quat_c = _c_site_pose(mj, chain, q)[2]
        assert abs(abs(float(np.dot(quat[i], quat_c))) - 1) < 1e-5


def _check_ik_batch(mj, chain, q_goal, q_start, n_iters, extra=None, **kw):
    """Targets from C FK at q_goal; solve from q_start; verify the answer with C FK.

    ``extra(q_start)`` is evaluated in the same compiled program and returned too.
    """
    targets = [_c_site_pose(mj, chain, q)[1:] for q in q_goal]
    tpos = jnp.asarray(np.stack([t[0] for t in targets]), jnp.float32)
    tquat = jnp.asarray(np.stack([t[1] for t in targets]), jnp.float32)

    def one(q0, p, r):
        res = ik.solve(chain, q0, p, r, n_iters=n_iters, **kw)
        return res, (None if extra is None else extra(q0))

    res, extra_out = jax.jit(jax.vmap(one))(jnp.asarray(q_start), tpos, tquat)
    q_sol = np.asarray(res.q)
    lo, hi = np.array(chain.q_min), np.array(chain.q_max)
    assert np.all(q_sol >= lo - 1e-6) and np.all(q_sol <= hi + 1e-6)
    missed = []
    for i, q in enumerate(q_sol):
        _, pos_c, quat_c = _c_site_pose(mj, chain, q)
        pos_err = np.linalg.norm(pos_c - targets[i][0])
        rot_err = 2 * np.arccos(min(1.0, abs(float(np.dot(quat_c, targets[i][1])))))
        if not (pos_err < 2e-3 and np.degrees(rot_err) < 1.0):
            missed.append((i, pos_err, np.degrees(rot_err)))
        # The solver's own error report agrees with the C engine.
        assert abs(float(res.pos_err_m[i]) - pos_err) < 1e-4
    # Damped least squares is a local method: a start far from the goal can end in a local
    # minimum (seen: 1 of 32 random Panda poses in CI). At most 1 in 16 may miss.
    assert len(missed) <= len(q_sol) // 16, missed
    return res if extra is None else (res, extra_out)


@pytest.mark.slow
def test_ik_reaches_random_poses_toy_mjx(toy, rng):
    """The MJX-Jacobian path (mjx.kinematics + mjx.com_pos + mjx.jac) on the toy arm."""
    mj, m, chain = toy
    q_goal = _sample_q(rng, chain, 4, shrink=0.8)
    q_start = np.clip(q_goal + rng.uniform(-0.5, 0.5, q_goal.shape), chain.q_min, chain.q_max)
    # Non-trivial values of the joints outside the chain (the free box) must not matter.
    qpos0 = mj.qpos0.copy()
    qpos0[:3] = [0.3, -0.2, 0.4]
    d = mjx.put_data(mj, mujoco.MjData(mj)).replace(qpos=jnp.asarray(qpos0, jnp.float32))
    kw = {"mjx_model": m, "mjx_data": d}
    res, (pos, mat, jac) = _check_ik_batch(
        mj,
        chain,
        q_goal,
        q_start.astype(np.float32),
        40,
        extra=lambda q0: ik.jacobian(chain, q0, **kw),
        **kw,
    )
    assert float(jnp.max(jnp.abs(res.q - q_start))) > 0.2  # it really moved
    for i, q in enumerate(q_start):
        _check_jacobian(mj, chain, q, pos[i], mat[i], jac[i], qpos0)


def test_ik_reaches_random_poses_panda():
    """Random reachable Panda poses (FK of random joint values) within 2 mm and 1 degree."""
    from envs import scene

    # Its own generator: the session-wide one's draws depend on which tests ran before in the
    # same worker, which made the sampled poses (and the 1-in-16 miss allowance) vary by run.
    rng = np.random.default_rng(20261215)
    mj = scene.load_mj_model()
    chain = ik.make_chain(mj, scene.EE_SITE, scene.ARM_JOINT_NAMES)
    assert chain.has_fk and chain.n == 7
    n = 32
    q_goal = _sample_q(rng, chain, n, shrink=0.9)
    # Start from clearly different joint values (up to 1 rad away per joint).
    q_start = np.clip(q_goal + rng.uniform(-1.0, 1.0, q_goal.shape), chain.q_min, chain.q_max)
    res = _check_ik_batch(mj, chain, q_goal, q_start.astype(np.float32), 100)
    assert float(jnp.max(jnp.abs(res.q - q_start))) > 0.5


def test_ik_respects_limits_for_unreachable_target(toy):
    _, _, chain = toy
    # A target 3 m away cannot be reached: the arm stretches towards it but stays within limits.
    res = jax.jit(lambda: ik.solve(chain, jnp.zeros(6), jnp.array([3.0, 0.0, 0.5]), n_iters=40))()
    lo, hi = np.array(chain.q_min), np.array(chain.q_max)
    assert np.all(np.asarray(res.q) >= lo) and np.all(np.asarray(res.q) <= hi)
    assert float(res.pos_err_m) > 1.0
    assert np.all(np.isfinite(np.asarray(res.q)))


def test_make_chain_bad_names(toy):
    mj, _, _ = toy
    with pytest.raises(ValueError, match="did you mean 'tcp'"):
        ik.make_chain(mj, "tcpp", TOY_JOINTS)
    with pytest.raises(ValueError, match="unknown joint 'j9'"):
        ik.make_chain(mj, "tcp", ["j0", "j9"])
    # A chain that does not own every joint on its path needs the MJX kinematics.
    partial = ik.make_chain(mj, "tcp", TOY_JOINTS[1:])
    assert not partial.has_fk
    with pytest.raises(ValueError, match="pass mjx_model"):
        ik.solve(partial, jnp.zeros(5), jnp.zeros(3))
