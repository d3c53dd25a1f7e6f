"""Damped least-squares inverse kinematics for a site pose, in JAX.

The solver moves a chain of hinge/slide joints (``Chain``: which ``qpos``/``dof`` entries, which
site, which limits) so that the site reaches a target position and orientation, with one
Levenberg-Marquardt / damped least-squares update per iteration::

    e  = [p* - p, w * log(R* R^T)]                         (6,)  metres, radians * w
    J  = [J_p; w * J_r]  restricted to the chain's dofs    (6, n)
    dq = J^T (J J^T + lambda^2 I)^-1 e  +  N (k (q_rest - q))    N: damped null-space projector

followed by a step-length cap and a clip to the joint limits, so limits are always respected.
The number of iterations is static (``lax.fori_loop``), so the solver is jittable and vmappable
(batch over targets, initial guesses or whole ``Data``); models are closed over, not batched.

Kinematics, two interchangeable sources (tests check both against MuJoCo C's ``mj_kinematics`` /
``mj_jacSite``):

- ``mjx_model=..., mjx_data=...``: ``mjx.kinematics`` + ``mjx.com_pos`` on the full model and
  ``mjx.jac``; other joints keep their values from ``mjx_data``.
- default: the chain's own forward kinematics, the same recursion as ``mj_kinematics`` on the
  path from the world to the site only, with geometric Jacobian columns. It is the default for
  speed: an MJX kinematics pass recomputes every body, geom and site of the scene, which makes
  each IK iteration cost about as much as a physics step on the CPU, while the chain's own pass
  is a handful of 3x3 products. It needs every joint on the path to belong to the chain
  (``Chain.has_fk``), as for the Panda arm.

Quaternions are MuJoCo's ``(w, x, y, z)``; rotations act on column vectors in the world frame.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from s2a2_jax.vocab import unknown

__all__ = [
    "Chain",
    "Link",
    "IKResult",
    "make_chain",
    "forward",
    "jacobian",
    "solve",
    "pose_error",
    "quat_to_mat",
    "mat_to_quat",
    "quat_mul",
    "quat_conj",
    "quat_to_rotvec",
    "axis_angle_to_quat",
]


# --------------------------------------------------------------------------------------------
# Rotation helpers (float32, jittable).


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product ``a * b`` of ``(..., 4)`` quaternions ``(w, x, y, z)``."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: jax.Array) -> jax.Array:
    """Conjugate (inverse for unit quaternions) of ``(..., 4)`` quaternions."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """``(..., 4)`` quaternion (any norm > 0) -> ``(..., 3, 3)`` rotation matrix."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def mat_to_quat(r: jax.Array) -> jax.Array:
    """``(..., 3, 3)`` rotation matrix -> unit quaternion ``(..., 4)`` with ``w >= 0``.

    Shepperd's method: all four candidate formulas are evaluated and the best-conditioned one
    (largest diagonal term) is selected with ``jnp.where``, so it is branch-free and stable.
    """
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack(
                [
                    1 + tr,
                    r[..., 2, 1] - r[..., 1, 2],
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 1, 0] - r[..., 0, 1],
                ],
                axis=-1,
            ),
            jnp.stack(
                [
                    r[..., 2, 1] - r[..., 1, 2],
                    1 + m00 - m11 - m22,
                    r[..., 0, 1] + r[..., 1, 0],
                    r[..., 0, 2] + r[..., 2, 0],
                ],
                axis=-1,
            ),
            jnp.stack(
                [
                    r[..., 0, 2] - r[..., 2, 0],
                    r[..., 0, 1] + r[..., 1, 0],
                    1 - m00 + m11 - m22,
                    r[..., 1, 2] + r[..., 2, 1],
                ],
                axis=-1,
            ),
            jnp.stack(
                [
                    r[..., 1, 0] - r[..., 0, 1],
                    r[..., 0, 2] + r[..., 2, 0],
                    r[..., 1, 2] + r[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                axis=-1,
            ),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4)
    which = jnp.argmax(jnp.stack([tr, m00, m11, m22], axis=-1), axis=-1)
    q = jnp.take_along_axis(cands, which[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_to_rotvec(q: jax.Array) -> jax.Array:
    """Unit quaternion ``(..., 4)`` -> rotation vector ``(..., 3)`` (axis * angle, angle <= pi)."""
    q = jnp.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = jnp.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    # angle / s -> 2 / w as s -> 0 (safe division keeps gradients finite).
    scale = jnp.where(s > 1e-7, angle / jnp.maximum(s, 1e-7), 2.0 / jnp.maximum(q[..., :1], 1e-7))
    return v * scale


def axis_angle_to_quat(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rotation of ``angle`` radians about ``axis`` ``(..., 3)`` -> quaternion ``(..., 4)``."""
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * jnp.asarray(angle)[..., None]
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * axis], axis=-1)


def _rot_error(target_mat: jax.Array, mat: jax.Array) -> jax.Array:
    """World-frame rotation vector taking ``mat`` to ``target_mat``: ``log(R* R^T)``, (3,)."""
    return quat_to_rotvec(mat_to_quat(target_mat @ mat.T))


# --------------------------------------------------------------------------------------------
# The chain description.


@dataclasses.dataclass(frozen=True)
class Link:
    """One body on the path from the world to the end-effector site (static numbers).

    Attributes:
        pos: body position in its parent frame (m).
        quat: body orientation in its parent frame (w, x, y, z).
        joint: index into the chain's joints of this body's joint, or -1 for a welded body.
        slide: True for a slide joint (else hinge).
        axis: joint axis in the body frame.
        anchor: joint anchor in the body frame (m).
        qpos0: joint reference value (MuJoCo rotates by ``q - qpos0``).
    """

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    joint: int = -1
    slide: bool = False
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    anchor: tuple[float, float, float] = (0.0, 0.0, 0.0)
    qpos0: float = 0.0


@dataclasses.dataclass(frozen=True)
class Chain:
    """Static description of the joints IK may move and the site it controls (hashable).

    Attributes:
        site_id: MuJoCo site index of the end effector.
        body_id: the body that site is attached to (for ``mjx.jac``).
        qpos_adr: ``(n,)`` where the chain's joint values sit in ``qpos``.
        dof_adr: ``(n,)`` the matching columns of the MJX Jacobian (``dof`` indices).
        q_min: ``(n,)`` lower joint limits (rad or m).
        q_max: ``(n,)`` upper joint limits (rad or m).
        links: bodies from the world to the site's body, for the chain's own forward
            kinematics; empty when the path holds joints outside the chain (then only the MJX
            path can be used).
        site_pos: site position in its body frame (m).
        site_quat: site orientation in its body frame.
    """

    site_id: int
    body_id: int
    qpos_adr: tuple[int, ...]
    dof_adr: tuple[int, ...]
    q_min: tuple[float, ...]
    q_max: tuple[float, ...]
    links: tuple[Link, ...] = ()
    site_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    site_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    @property
    def n(self) -> int:
        """Number of joints in the chain."""
        return len(self.qpos_adr)

    @property
    def has_fk(self) -> bool:
        """Whether the chain's own forward kinematics applies (every path joint is in it)."""
        return bool(self.links)

    def limits(self) -> tuple[jax.Array, jax.Array]:
        """``(q_min, q_max)`` as float32 arrays of shape ``(n,)``."""
        return jnp.asarray(self.q_min, jnp.float32), jnp.asarray(self.q_max, jnp.float32)


def _tup(x) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(x).reshape(-1))


def make_chain(mj_model, site: str, joints: list[str] | tuple[str, ...]) -> Chain:
    """Builds a ``Chain`` from a ``mujoco.MjModel`` by names.

    Args:
        mj_model: the C model (``mujoco.MjModel``) the MJX model was made from.
        site: name of the end-effector site.
        joints: names of the 1-dof (hinge or slide) joints IK may move, in action order; each
            must lie on the path from the world to the site.

    Raises:
        ValueError: an unknown site/joint name (with the valid names and the closest match), a
            joint that is not hinge/slide, has no limits, or does not move the site.
    """
    import mujoco

    def _lookup(objtype, name, count, what):
        idx = mujoco.mj_name2id(mj_model, objtype, name)
        if idx < 0:
            valid = [mujoco.mj_id2name(mj_model, objtype, i) for i in range(count)]
            raise unknown(what, name, [v for v in valid if v])
        return idx

    hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
    site_id = _lookup(mujoco.mjtObj.mjOBJ_SITE, site, mj_model.nsite, "site")
    body_id = int(mj_model.site_bodyid[site_id])
    path = []  # bodies from the site's body up to (excluding) the world
    b = body_id
    while b != 0:
        path.append(b)
        b = int(mj_model.body_parentid[b])
    path = path[::-1]

    jids = []
    for name in joints:
        j = _lookup(mujoco.mjtObj.mjOBJ_JOINT, name, mj_model.njnt, "joint")
        jtype = int(mj_model.jnt_type[j])
        if jtype not in (hinge, slide):
            raise ValueError(f"joint {name!r} has type {jtype}; only hinge or slide joints allowed")
        if not bool(mj_model.jnt_limited[j]):
            raise ValueError(f"joint {name!r} has no range; IK needs limited joints")
        if int(mj_model.jnt_bodyid[j]) not in path:
            raise ValueError(f"joint {name!r} does not move site {site!r}")
        jids.append(j)
    if not jids:
        raise ValueError("joints must name at least one joint")

    links, exact = [], True
    for b in path:
        bj = list(range(mj_model.body_jntadr[b], mj_model.body_jntadr[b] + mj_model.body_jntnum[b]))
        link = dict(pos=_tup(mj_model.body_pos[b]), quat=_tup(mj_model.body_quat[b]))
        if len(bj) > 1 or (bj and bj[0] not in jids) or mj_model.body_mocapid[b] >= 0:
            exact = False  # a joint the chain does not own (or a mocap body) moves the site
        elif bj:
            j = bj[0]
            link.update(
                joint=jids.index(j),
                slide=int(mj_model.jnt_type[j]) == slide,
                axis=_tup(mj_model.jnt_axis[j]),
                anchor=_tup(mj_model.jnt_pos[j]),
                qpos0=float(mj_model.qpos0[mj_model.jnt_qposadr[j]]),
            )
        links.append(Link(**link))
    return Chain(
        site_id=int(site_id),
        body_id=body_id,
        qpos_adr=tuple(int(mj_model.jnt_qposadr[j]) for j in jids),
        dof_adr=tuple(int(mj_model.jnt_dofadr[j]) for j in jids),
        q_min=tuple(float(mj_model.jnt_range[j, 0]) for j in jids),
        q_max=tuple(float(mj_model.jnt_range[j, 1]) for j in jids),
        links=tuple(links) if exact else (),
        site_pos=_tup(mj_model.site_pos[site_id]),
        site_quat=_tup(mj_model.site_quat[site_id]),
    )


# --------------------------------------------------------------------------------------------
# Forward kinematics and Jacobians: the chain's own (default) or MJX's.


def _chain_fk(chain: Chain, q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Site position (3,), rotation (3, 3) and Jacobian (6, n) from the chain's links.

    The same recursion as ``mj_kinematics`` restricted to the path: ``x_b = x_parent +
    R_parent p_b``, ``R_b = R_parent R(quat_b)``, then the joint turns ``R_b`` about its axis
    through its anchor (hinge) or shifts ``x_b`` along it (slide). Jacobian columns are the
    geometric ones: hinge ``[w x (p_site - anchor); w]``, slide ``[w; 0]`` (world axis ``w``).
    """
    pos = jnp.zeros(3, jnp.float32)
    rot = jnp.eye(3, dtype=jnp.float32)
    axes = [None] * chain.n
    anchors = [None] * chain.n
    for link in chain.links:
        pos = pos + rot @ jnp.asarray(link.pos, jnp.float32)
        rot = rot @ quat_to_mat(jnp.asarray(link.quat, jnp.float32))
        if link.joint >= 0:
            axis = jnp.asarray(link.axis, jnp.float32)
            w = rot @ axis
            val = q[link.joint] - link.qpos0
            if link.slide:
                pos = pos + w * val
                anchors[link.joint] = pos
            else:
                anchor = pos + rot @ jnp.asarray(link.anchor, jnp.float32)
                rot = rot @ quat_to_mat(axis_angle_to_quat(axis, val))
                pos = anchor - rot @ jnp.asarray(link.anchor, jnp.float32)
                anchors[link.joint] = anchor
            axes[link.joint] = w
    site_pos = pos + rot @ jnp.asarray(chain.site_pos, jnp.float32)
    site_rot = rot @ quat_to_mat(jnp.asarray(chain.site_quat, jnp.float32))
    cols = []
    for i in range(chain.n):
        slide = [lk.slide for lk in chain.links if lk.joint == i][0]
        if slide:
            cols.append(jnp.concatenate([axes[i], jnp.zeros(3, jnp.float32)]))
        else:
            cols.append(jnp.concatenate([jnp.cross(axes[i], site_pos - anchors[i]), axes[i]]))
    return site_pos, site_rot, jnp.stack(cols, axis=1)


def _set_q(d, chain: Chain, q: jax.Array):
    return d.replace(qpos=d.qpos.at[np.asarray(chain.qpos_adr)].set(q.astype(d.qpos.dtype)))


def _mjx_fk(m, d, chain: Chain, q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Same as ``_chain_fk`` through ``mjx.kinematics`` + ``mjx.com_pos`` + ``mjx.jac``."""
    from mujoco import mjx

    d = mjx.com_pos(m, mjx.kinematics(m, _set_q(d, chain, q)))
    pos = d.site_xpos[chain.site_id]
    jacp, jacr = mjx.jac(m, d, pos, chain.body_id)  # (nv, 3) each
    dofs = np.asarray(chain.dof_adr)
    return pos, d.site_xmat[chain.site_id], jnp.concatenate([jacp[dofs].T, jacr[dofs].T], 0)


def _fk_fn(chain: Chain, mjx_model, mjx_data):
    if mjx_model is None:
        if not chain.has_fk:
            raise ValueError(
                "this chain's path holds joints it does not own; pass mjx_model and mjx_data"
            )
        return lambda q: _chain_fk(chain, q)
    if mjx_data is None:
        raise ValueError("mjx_model was given without mjx_data")
    return lambda q: _mjx_fk(mjx_model, mjx_data, chain, q)


def jacobian(
    chain: Chain, q: jax.Array, *, mjx_model=None, mjx_data=None
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Site position ``(3,)``, rotation matrix ``(3, 3)`` and Jacobian ``(6, n)`` at ``q``.

    Args:
        chain: from ``make_chain``.
        q: ``(n,)`` chain joint values.
        mjx_model, mjx_data: when given, use ``mjx.kinematics`` / ``mjx.com_pos`` / ``mjx.jac``
            on the full model (other joints as in ``mjx_data``); otherwise the chain's own
            kinematics (the same numbers for a chain that owns every joint on its path, about
            the cost of a few 3x3 products instead of a pass over the whole scene).

    Returns:
        Jacobian rows are ``[d pos / dq (m per unit); d angle / dq (rad per unit)]``, world
        frame, as ``mj_jacSite``.
    """
    return _fk_fn(chain, mjx_model, mjx_data)(jnp.asarray(q, jnp.float32))


def forward(chain: Chain, q: jax.Array, *, mjx_model=None, mjx_data=None):
    """Site pose for chain joint values ``q`` ``(n,)`` -> ``(pos_m (3,), quat (4,) w >= 0)``."""
    pos, mat, _ = jacobian(chain, q, mjx_model=mjx_model, mjx_data=mjx_data)
    return pos, mat_to_quat(mat)


def pose_error(
    pos: jax.Array, quat: jax.Array, target_pos: jax.Array, target_quat: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Position error in metres and orientation error in radians (``(...)`` each, >= 0)."""
    pos_err = jnp.linalg.norm(target_pos - pos, axis=-1)
    dq = quat_mul(target_quat, quat_conj(quat))
    dq = dq / jnp.linalg.norm(dq, axis=-1, keepdims=True)
    rot_err = 2.0 * jnp.arctan2(jnp.linalg.norm(dq[..., 1:], axis=-1), jnp.abs(dq[..., 0]))
    return pos_err, rot_err


class IKResult(NamedTuple):
    """Output of ``solve``.

    Attributes:
        q: ``(n,)`` joint values within the chain's limits.
        pos_err_m: final position error (m), scalar (NaN when ``with_error=False``).
        rot_err_rad: final orientation error (rad), scalar (0 for a position-only target).
    """

    q: jax.Array
    pos_err_m: jax.Array
    rot_err_rad: jax.Array


def solve(
    chain: Chain,
    q_init: jax.Array,
    target_pos: jax.Array,
    target_quat: jax.Array | None = None,
    *,
    mjx_model=None,
    mjx_data=None,
    n_iters: int = 50,
    damping: float = 0.05,
    rot_weight: float = 0.3,
    max_step: float = 0.3,
    q_rest: jax.Array | None = None,
    rest_gain: float = 0.0,
    limit_margin: float = 0.0,
    with_error: bool = True,
) -> IKResult:
    """Damped least-squares IK for the site pose (jittable; vmap it for batches).

    Args:
        chain: which joints move and which site is controlled (``make_chain``).
        q_init: ``(n,)`` initial guess (clipped to the limits first).
        target_pos: ``(3,)`` target site position in metres, world frame.
        target_quat: ``(4,)`` target site orientation ``(w, x, y, z)``; None: position only.
        mjx_model, mjx_data: use MJX's kinematics and ``mjx.jac`` on the full model instead of
            the chain's own kinematics (see ``jacobian``).
        n_iters: fixed number of iterations (static).
        damping: lambda of the damped pseudo-inverse, in units of the weighted error (m); the
            effective ``lambda^2`` is scaled by ``min(1, |e| / 5 cm)`` so it fades near the
            solution (Levenberg-Marquardt style) and does not bias the final error.
        rot_weight: metres per radian when mixing orientation into the error (0.3: one degree
            weighs like 5 mm).
        max_step: cap on the norm of one joint update (rad or m).
        q_rest: ``(n,)`` posture pulled towards in the null space (default: mid-range).
        rest_gain: gain of that null-space pull per iteration (0 switches it off); it also keeps
            a redundant arm away from its limits.
        limit_margin: shrink the limits by this much on each side (rad or m) before clipping.
        with_error: also compute the final errors (one more forward pass); else they are NaN.

    Returns:
        ``IKResult(q, pos_err_m, rot_err_rad)``; ``q`` always lies within the (shrunk) limits.
    """
    fk = _fk_fn(chain, mjx_model, mjx_data)
    lo, hi = chain.limits()
    lo, hi = lo + limit_margin, hi - limit_margin
    q = jnp.clip(jnp.asarray(q_init, jnp.float32), lo, hi)
    target_pos = jnp.asarray(target_pos, jnp.float32)
    use_rot = target_quat is not None
    if use_rot:
        target_quat = jnp.asarray(target_quat, jnp.float32)
        target_mat = quat_to_mat(target_quat)
    rest = 0.5 * (lo + hi) if q_rest is None else jnp.asarray(q_rest, jnp.float32)
    rows = 6 if use_rot else 3
    eye = jnp.eye(rows, dtype=jnp.float32)

    def body(_, q):
        pos, mat, jac = fk(q)
        e_pos = target_pos - pos
        if use_rot:
            e = jnp.concatenate([e_pos, rot_weight * _rot_error(target_mat, mat)])
            j = jnp.concatenate([jac[:3], rot_weight * jac[3:]], axis=0)
        else:
            e, j = e_pos, jac[:3]
        lam2 = damping**2 * jnp.minimum(1.0, jnp.linalg.norm(e) / 0.05) + 1e-9
        jjt = j @ j.T + lam2 * eye
        dq = j.T @ jnp.linalg.solve(jjt, e)
        if rest_gain:
            null = jnp.eye(chain.n, dtype=jnp.float32) - j.T @ jnp.linalg.solve(jjt, j)
            dq = dq + null @ (rest_gain * (rest - q))
        dq = dq * jnp.minimum(1.0, max_step / jnp.maximum(jnp.linalg.norm(dq), 1e-12))
        return jnp.clip(q + dq, lo, hi)

    q = jax.lax.fori_loop(0, n_iters, body, q)
    if not with_error:
        nan = jnp.float32(jnp.nan)
        return IKResult(q, nan, nan)
    pos, mat, _ = fk(q)
    quat = mat_to_quat(mat)
    pos_err, rot_err = pose_error(pos, quat, target_pos, target_quat if use_rot else quat)
    return IKResult(q, pos_err, rot_err)
