"""The S2A2 manipulation scene: model loading, names and the numbers other packages share.

Coordinates: model coordinates ARE room coordinates (metres). The acoustic room is
10 m x 10 m x 3 m with a corner at the origin; the workspace centre is the room centre (5, 5) on
the table top ``z = TABLE_Z_M``; the Panda base stands 0.5 m behind it at (4.5, 5, TABLE_Z_M) and
faces +x. Sound-source positions from ``State.info["source_pos"]`` therefore need no transform.

Names in the model (``envs/assets/scene.xml`` including ``envs/assets/panda.xml``):

Bodies:
    ``link0`` (base) ... ``link7`` (DH frames of joints 1-7), ``hand``, ``left_finger``,
    ``right_finger``; objects ``obj_a``, ``obj_b`` (free bodies, 4 cm cubes); destination boxes
    ``box_a``, ``box_b`` (static bodies whose frame is the box's floor centre on the table top).
Joints (qpos order):
    ``joint1`` ... ``joint7`` (hinges), ``finger_left``, ``finger_right`` (slides, 0 closed to
    0.04 m open: the distance of each pad's inner face from the hand's centre plane), then
    ``obj_a_joint``, ``obj_b_joint`` (free joints, 7 qpos each: position, quaternion w x y z).
Actuators (ctrl order = the 9-d action):
    ``act_joint1`` ... ``act_joint7`` (joint position servos, radians), ``act_finger_left``,
    ``act_finger_right`` (finger position servos, metres).
Geoms:
    colliding: ``left_pad``, ``right_pad`` (robot, contype 4), ``obj_a_geom``, ``obj_b_geom``
    (objects, contype 2), ``table`` and ``box_{a,b}_wall_{xp,xn,yp,yn}`` (static world, contype 1);
    visual only: ``link{0..7}_housing`` / ``link{i}_shell`` (capsules), ``link0_foot``,
    ``hand_body``, ``hand_mount``, ``{left,right}_finger_body`` (boxes), ``floor``,
    ``box_{a,b}_floor`` (thin boxes), ``mic0`` ... ``mic3`` (flat ellipsoids at the array centres).
    Every geom has a material and its own rgba; there are no cylinders and no meshes.
Sites:
    ``ee`` (the fingertip centre, 0.1034 m past the hand frame along its z axis; the
    end-effector of the 9-d proprioception), ``flange`` (0.107 m past joint 7).
Cameras:
    ``front`` (from +x, looking back at the workspace centre and the robot) and ``side``
    (from -y), both aimed at the workspace centre.

Tasks remove the bodies they do not use (e.g. ``obj_b`` in identification, ``box_b`` in
localization) with ``load_mj_model(objects=..., boxes=...)``, so each task's model holds only
its own objects and boxes.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import numpy as np

from s2a2_jax.vocab import check_choice

ASSET_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
SCENE_XML = os.path.join(ASSET_DIR, "scene.xml")
PANDA_XML = os.path.join(ASSET_DIR, "panda.xml")

#: The acoustic room (m): x, y, z extents; a corner at the origin.
ROOM_SIZE_M = (10.0, 10.0, 3.0)
#: Height of the table top (m); also the plane of the microphone arrays.
TABLE_Z_M = 0.75
#: Workspace centre (m), room centre on the table top. 0.5 m in front of the robot base.
WORKSPACE_CENTER_M = (5.0, 5.0, TABLE_Z_M)
#: Workspace centre x, y (m): pass as ``audio.arrays.sim_layout(center_xy=..., z=TABLE_Z_M)``.
WORKSPACE_CENTER_XY_M = (5.0, 5.0)
#: Robot base (link0) position (m).
ROBOT_BASE_M = (4.5, 5.0, TABLE_Z_M)

#: Objects: cubes of this half edge (m) and mass (kg).
OBJECT_HALF_SIZE_M = 0.02
OBJECT_MASS_KG = 0.1
OBJECT_NAMES = ("obj_a", "obj_b")

#: Destination boxes: floor centre (x, y) on the table top (m); inner half width; wall height.
BOX_CENTERS_XY_M = {"box_a": (5.0, 5.36), "box_b": (5.0, 4.64)}
BOX_NAMES = ("box_a", "box_b")
BOX_INNER_HALF_M = 0.05
BOX_WALL_HEIGHT_M = 0.06

#: Microphone-array centres (m), the same as audio.arrays.sim_layout() (radius 0.3, from 45 deg).
MIC_ARRAY_CENTERS_M = tuple(
    (
        WORKSPACE_CENTER_XY_M[0] + 0.3 * float(np.cos(np.pi / 4 + k * np.pi / 2)),
        WORKSPACE_CENTER_XY_M[1] + 0.3 * float(np.sin(np.pi / 4 + k * np.pi / 2)),
        TABLE_Z_M,
    )
    for k in range(4)
)

CAMERA_NAMES = ("front", "side")
ARM_JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINT_NAMES = ("finger_left", "finger_right")
ACTUATOR_NAMES = tuple(f"act_joint{i}" for i in range(1, 8)) + (
    "act_finger_left",
    "act_finger_right",
)
EE_SITE = "ee"
PAD_GEOMS = ("left_pad", "right_pad")

#: Franka joint limits (rad) and finger range (m); the action is clipped to these.
Q_MIN = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
Q_MAX = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
FINGER_MAX_M = 0.04
ACTION_LOW = Q_MIN + (0.0, 0.0)
ACTION_HIGH = Q_MAX + (FINGER_MAX_M, FINGER_MAX_M)
#: Ready pose (7 joints + 2 fingers open): ee 0.49 m above the table at x = 4.81, pointing down,
#: fingers sliding along the world y axis.
HOME_QPOS = (0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4, 0.04, 0.04)

#: Object start region (m, room coordinates): inside the microphone circle, clear of both boxes.
SPAWN_X_M = (4.86, 5.14)
SPAWN_Y_M = (4.83, 5.17)


def _check_subset(kind: str, names: Sequence[str], valid: Sequence[str]) -> tuple[str, ...]:
    names = tuple(names)
    for n in names:
        check_choice(kind, n, valid)
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"{kind}s must be a non-empty list of distinct names, got {names}")
    # keep the canonical order so ids do not depend on the caller's order
    return tuple(v for v in valid if v in names)


def load_mj_model(
    objects: Sequence[str] = OBJECT_NAMES,
    boxes: Sequence[str] = BOX_NAMES,
    sim_dt: float = 0.005,
):
    """Compiles the scene with only the given objects and boxes.

    Args:
        objects: object bodies to keep (subset of ``OBJECT_NAMES``).
        boxes: destination boxes to keep (subset of ``BOX_NAMES``).
        sim_dt: physics timestep (s).

    Returns:
        mujoco.MjModel. Keyframes are dropped (object count varies); use ``HOME_QPOS``.
    """
    import mujoco

    objects = _check_subset("object", objects, OBJECT_NAMES)
    boxes = _check_subset("box", boxes, BOX_NAMES)
    if not (np.isfinite(sim_dt) and 0 < sim_dt <= 0.02):
        raise ValueError(f"sim_dt must be in (0, 0.02] s, got {sim_dt}")
    spec = mujoco.MjSpec.from_file(SCENE_XML)
    for name in OBJECT_NAMES:
        if name not in objects:
            spec.delete(spec.body(name))
    for name in BOX_NAMES:
        if name not in boxes:
            spec.delete(spec.body(name))
    for key in list(spec.keys):
        spec.delete(key)
    spec.option.timestep = float(sim_dt)
    return spec.compile()


@dataclasses.dataclass(frozen=True)
class SceneIds:
    """Indices into a compiled scene (static Python ints / tuples, safe inside jit).

    Attributes:
        objects: object names kept, in order.
        boxes: box names kept, in order.
        arm_qpos: (7,) qpos addresses of joints 1-7 (also their dof addresses).
        finger_qpos: (2,) qpos addresses of the finger slides.
        obj_qpos: per object, the qpos address of its free joint (7 entries from there).
        obj_qvel: per object, the dof address of its free joint (6 entries from there).
        obj_body: per object, its body id.
        obj_geom: per object, its geom id.
        box_body: per box, its body id.
        ee_site: site id of ``ee``.
        hand_body: body id of ``hand``.
        pad_geoms: geom ids of the two finger pads.
        cameras: camera ids of ``front`` and ``side``.
    """

    objects: tuple[str, ...]
    boxes: tuple[str, ...]
    arm_qpos: tuple[int, ...]
    finger_qpos: tuple[int, ...]
    obj_qpos: tuple[int, ...]
    obj_qvel: tuple[int, ...]
    obj_body: tuple[int, ...]
    obj_geom: tuple[int, ...]
    box_body: tuple[int, ...]
    ee_site: int
    hand_body: int
    pad_geoms: tuple[int, ...]
    cameras: tuple[int, ...]


def scene_ids(mj_model) -> SceneIds:
    """Looks up the ids of the named elements of a compiled scene."""
    import mujoco

    def jid(name):
        return int(mj_model.joint(name).id)

    objects = tuple(n for n in OBJECT_NAMES if mujoco.mj_name2id(mj_model, 1, n) >= 0)
    boxes = tuple(n for n in BOX_NAMES if mujoco.mj_name2id(mj_model, 1, n) >= 0)
    return SceneIds(
        objects=objects,
        boxes=boxes,
        arm_qpos=tuple(int(mj_model.jnt_qposadr[jid(n)]) for n in ARM_JOINT_NAMES),
        finger_qpos=tuple(int(mj_model.jnt_qposadr[jid(n)]) for n in FINGER_JOINT_NAMES),
        obj_qpos=tuple(int(mj_model.jnt_qposadr[jid(f"{n}_joint")]) for n in objects),
        obj_qvel=tuple(int(mj_model.jnt_dofadr[jid(f"{n}_joint")]) for n in objects),
        obj_body=tuple(int(mj_model.body(n).id) for n in objects),
        obj_geom=tuple(int(mj_model.geom(f"{n}_geom").id) for n in objects),
        box_body=tuple(int(mj_model.body(n).id) for n in boxes),
        ee_site=int(mj_model.site(EE_SITE).id),
        hand_body=int(mj_model.body("hand").id),
        pad_geoms=tuple(int(mj_model.geom(n).id) for n in PAD_GEOMS),
        cameras=tuple(int(mj_model.camera(n).id) for n in CAMERA_NAMES),
    )


def put_model(mj_model):
    """The MJX (JAX backend) copy of a compiled scene."""
    from mujoco import mjx

    return mjx.put_model(mj_model)
