"""Scripted experts that demonstrate the four S2A2 tasks (paper Appendix "Simulation Setup").

The paper's expert "uses privileged information such as the position of the sound-emitting
object and the sound label to specify the target end-effector pose at fixed time intervals",
reached by damped least-squares IK. Here each task is a small state machine of phases with fixed
durations; every phase has a goal end-effector pose (position + yaw about the vertical, the
gripper always pointing down) and a gripper command. Per control step the expert:

1. interpolates the end-effector target from the pose at the start of the phase to the phase's
   goal (a minimum-jerk profile over most of the phase, then held),
2. solves IK (``envs.ik.solve``, a few damped least-squares iterations warm-started from the
   previous solution, null-space pull towards the home posture),
3. moves the 7 joint targets towards the IK solution by at most ``speed_fraction`` times the
   Panda's maximum joint speed per control step, and the finger targets at ``finger_speed_m_s``.

Phases (``PHASE_NAMES``; grasp and release are explicit phases)::

    approach -> descend -> grasp -> lift -> [shake] -> carry -> lower -> release -> retreat -> done
                                             exploratory, silent object: -> place -> unclasp -> rise
                                                                                -> approach (other)

What the expert knows, per task (its *choices* are ones a listener could make):

- ``localization`` / ``li``: the sounding object (``info["target_object"]``: a listener localizes
  it) and, for ``li``, the box of the sound (``info["target_box"]``: a listener identifies it).
- ``identification``: the single object; the box of the sound.
- ``exploratory``: the first object to try is drawn at random from the rollout key (independent of
  the truth); after grasping it the expert lifts and shakes it and *listens*: if
  ``info["source_active"]`` was on during the shake it carries the object to the box, otherwise it
  puts the object back where it was and does the same with the other one. It never goes straight
  to the sounding object.

``rollout(env, key, n_steps)`` runs one episode in one flat ``lax.scan`` over physics steps (jit
it, vmap it over keys; on the CPU call it once per episode: ``batch_rollout(batch="one")``).
``env.reset(key)`` uses exactly the given key, so the actions can be replayed from
``env.reset(key)`` (``s2a2_jax.data`` does this); the expert's own randomness comes from
``fold_in(key, 1)``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import ik, scene
from envs.action_noise import ActionNoise, action_noise

# The phase table and the settings, re-exported.
from envs.expert_config import (  # noqa: F401
    _CLOSED,
    _HOLDING,
    APPROACH,
    CARRY,
    DESCEND,
    DONE,
    GRASP,
    LIFT,
    LOWER,
    PANDA_MAX_JOINT_SPEED,
    PHASE_NAMES,
    PLACE,
    RELEASE,
    RETREAT,
    RISE,
    SHAKE,
    UNCLASP,
    ExpertConfig,
)
from s2a2_jax.vocab import check_choice

__all__ = [
    "PHASE_NAMES",
    "ExpertConfig",
    "Expert",
    "make_expert",
    "rollout",
    "batch_rollout",
    "ActionNoise",
    "action_noise",
]


class ExpertState(NamedTuple):
    """The expert's memory (the scan carry next to the env State); all leaves are arrays.

    Attributes:
        phase: () int32 index into ``PHASE_NAMES``.
        t: () int32 control steps spent in the phase.
        start_pos: (3,) end-effector target (m) at the start of the phase.
        start_yaw: () gripper yaw (rad) at the start of the phase.
        q_ik: (7,) last IK solution (warm start).
        q_cmd: (7,) joint targets sent last step (rad).
        finger_cmd: () finger target sent last step (m).
        obj: () int32 object being handled.
        tried: () int32 objects already grasped and shaken (exploratory).
        heard: () bool, sound heard while shaking the held object.
        grasp_xy: (2,) where the held object was picked up (for putting it back).
        fault_phase: () int32 phase in which a fault was first seen (-1: none).
    """

    phase: jax.Array
    t: jax.Array
    start_pos: jax.Array
    start_yaw: jax.Array
    q_ik: jax.Array
    q_cmd: jax.Array
    finger_cmd: jax.Array
    obj: jax.Array
    tried: jax.Array
    heard: jax.Array
    grasp_xy: jax.Array
    fault_phase: jax.Array


def _min_jerk(x):
    """Minimum-jerk profile 10 x^3 - 15 x^4 + 6 x^5 on [0, 1] (zero speed and acceleration at
    both ends: gentle on a held object)."""
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _wrap_quarter(yaw):
    """A cube looks the same every 90 degrees: wrap a yaw into [-pi/4, pi/4)."""
    return jnp.mod(yaw + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4


def _yaw_of_quat(q):
    """Heading of the body x axis in the world xy plane, from a (4,) quaternion (w x y z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class Expert:
    """The scripted expert of one task (built by ``make_expert``; pure methods, jittable).

    Args:
        env: an ``envs.tasks.S2A2Task``.
        config: timing and geometry.
    """

    def __init__(self, env, config: ExpertConfig | None = None):
        import mujoco

        self.env = env
        self.config = cfg = config or ExpertConfig()
        self.task = env.name
        self.exploratory = bool(env.spec.exploratory)
        self.n_objects = int(env.n_objects)
        mj = env.mj_model
        self.chain = ik.make_chain(mj, scene.EE_SITE, scene.ARM_JOINT_NAMES)
        self.dt = float(env.ctrl_dt)
        self.home_q = np.asarray(scene.HOME_QPOS[:7], np.float32)
        d = mujoco.MjData(mj)
        d.qpos[list(self.chain.qpos_adr)] = self.home_q
        mujoco.mj_kinematics(mj, d)
        self.home_pos = np.asarray(d.site_xpos[self.chain.site_id], np.float32)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[self.chain.site_id])
        #: Pointing-down orientation at yaw 0 (the home orientation of the ``ee`` site).
        self.down_quat = quat.astype(np.float32)
        self.durations = np.maximum(1, np.round(np.asarray(cfg.durations_s()) / self.dt)).astype(
            np.int64
        )
        # Interpolation length of each phase (steps): a moving phase ends with a settling hold of
        # at most max_hold_s; the lift and the carry have none and end their lead before their
        # goal.
        dur = self.durations.astype(np.float64)
        self.moves = np.maximum(cfg.move_fraction * dur, dur - cfg.max_hold_s / self.dt)
        for p, lead_s in ((LIFT, cfg.lift_lead_s), (CARRY, cfg.carry_lead_s)):
            self.moves[p] = dur[p]
            lead = int(round(lead_s / self.dt))
            self.durations[p] = max(1, int(self.durations[p]) - lead)
        self.moves = self.moves.astype(np.float32)
        self.durations[DONE] = np.iinfo(np.int32).max // 2
        self.max_step = np.asarray(PANDA_MAX_JOINT_SPEED, np.float32) * cfg.speed_fraction * self.dt

    # ------------------------------------------------------------------ pieces
    def target_quat(self, yaw):
        """Gripper pointing down, turned by ``yaw`` (rad) about the world z axis -> (4,)."""
        rz = ik.axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), yaw)
        return ik.quat_mul(rz, jnp.asarray(self.down_quat))

    def init(self, state, key) -> ExpertState:
        """The expert's memory at the start of an episode.

        Args:
            state: the env State returned by ``env.reset``.
            key: PRNG key for the expert's own choices (exploratory: which object first).
        """
        info = state.info
        if self.exploratory:
            first = jax.random.randint(key, (), 0, self.n_objects)
        elif self.n_objects == 1:
            first = jnp.zeros((), jnp.int32)
        else:
            first = info["target_object"]
        q = state.data.qpos[np.asarray(self.chain.qpos_adr)].astype(jnp.float32)
        return ExpertState(
            phase=jnp.asarray(APPROACH, jnp.int32),
            t=jnp.zeros((), jnp.int32),
            start_pos=state.obs["ee_pose"][:3],
            start_yaw=jnp.zeros((), jnp.float32),
            q_ik=q,
            q_cmd=q,
            finger_cmd=jnp.asarray(self.config.finger_open_m, jnp.float32),
            obj=first.astype(jnp.int32),
            tried=jnp.zeros((), jnp.int32),
            heard=jnp.zeros((), bool),
            grasp_xy=info["object_pos"][first, :2],
            fault_phase=jnp.asarray(-1, jnp.int32),
        )

    def _goal(self, es: ExpertState, info) -> tuple[jax.Array, jax.Array]:
        """Goal (pos (3,), yaw ()) of the current phase."""
        cfg = self.config
        obj_pos = info["object_pos"][es.obj]
        obj_yaw = _wrap_quarter(_yaw_of_quat(info["object_quat"][es.obj]))
        box_xy = info["box_pos"][info["target_box"], :2]
        sp, sy = es.start_pos, es.start_yaw
        z_rest = scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M
        xyz = lambda xy, z: jnp.concatenate([xy, jnp.reshape(z, (1,))]).astype(jnp.float32)
        goals = [
            (xyz(obj_pos[:2], obj_pos[2] + cfg.hover_m), obj_yaw),  # approach
            (xyz(obj_pos[:2], obj_pos[2] + cfg.grasp_offset_m), obj_yaw),  # descend
            (sp, sy),  # grasp
            (xyz(sp[:2], cfg.lift_z_m), sy),  # lift
            (sp, sy),  # shake (offsets added below)
            (xyz(es.grasp_xy, z_rest + cfg.grasp_offset_m + cfg.place_clearance_m), sy),  # place
            (sp, sy),  # unclasp
            (xyz(sp[:2], sp[2] + cfg.hover_m), sy),  # rise
            (xyz(box_xy, cfg.lift_z_m), sy),  # carry
            (xyz(box_xy, cfg.release_z_m), sy),  # lower
            (sp, sy),  # release
            (xyz(sp[:2], sp[2] + cfg.hover_m), sy),  # retreat
            (sp, sy),  # done
        ]
        pos = jnp.stack([g[0] for g in goals])[es.phase]
        yaw = jnp.stack([jnp.asarray(g[1], jnp.float32) for g in goals])[es.phase]
        return pos, yaw

    def _target(self, es: ExpertState, info) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Interpolated target (pos, yaw) for this step and the phase goal position."""
        cfg = self.config
        goal_pos, goal_yaw = self._goal(es, info)
        dur = jnp.asarray(self.durations)[es.phase].astype(jnp.float32)
        move = jnp.asarray(self.moves)[es.phase]
        s = _min_jerk((es.t.astype(jnp.float32) + 1.0) / jnp.maximum(1.0, move))
        pos = es.start_pos + s * (goal_pos - es.start_pos)
        yaw = es.start_yaw + s * (goal_yaw - es.start_yaw)
        # Shake: a lateral sine with a sin^2 envelope (starts and ends at rest).
        tau = (es.t.astype(jnp.float32) + 1.0) * self.dt
        frac = jnp.clip(tau / (dur * self.dt), 0.0, 1.0)
        shake = (
            cfg.shake_amplitude_m
            * jnp.sin(2 * jnp.pi * cfg.shake_hz * tau)
            * jnp.sin(jnp.pi * frac) ** 2
        )
        pos = pos + jnp.where(es.phase == SHAKE, 1.0, 0.0) * jnp.array([0.0, 1.0, 0.0]) * shake
        return pos, yaw, goal_pos

    def _next_phase(self, es: ExpertState):
        """Phase after the current one ends (a listener's decision at the end of the shake)."""
        p = es.phase
        last_object = es.tried >= self.n_objects  # tried counts the shaken objects
        after_lift = SHAKE if self.exploratory else CARRY
        after_shake = jnp.where(es.heard, CARRY, PLACE)
        after_rise = jnp.where(last_object, DONE, APPROACH)
        table = jnp.asarray(
            [
                DESCEND,  # approach
                GRASP,  # descend
                LIFT,  # grasp
                after_lift,  # lift
                0,  # shake: below
                UNCLASP,  # place
                RISE,  # unclasp
                0,  # rise: below
                LOWER,  # carry
                RELEASE,  # lower
                RETREAT,  # release
                DONE,  # retreat
                DONE,  # done
            ],
            jnp.int32,
        )
        nxt = table[p]
        nxt = jnp.where(p == SHAKE, after_shake, nxt)
        nxt = jnp.where(p == RISE, after_rise, nxt)
        return nxt.astype(jnp.int32)

    def act(self, es: ExpertState, state) -> tuple[ExpertState, jax.Array]:
        """One control step of the expert: the 9-d action for ``state`` and the new memory.

        Args:
            es: expert memory.
            state: current env State (uses ``data``, ``obs["state"]`` and ``info``).

        Returns:
            ``(new memory, action (9,) float32)``.
        """
        cfg = self.config
        info = state.info
        pos, yaw, goal_pos = self._target(es, info)
        res = ik.solve(
            self.chain,
            es.q_ik,
            pos,
            self.target_quat(yaw),
            n_iters=int(cfg.ik_iters),
            damping=cfg.ik_damping,
            q_rest=jnp.asarray(self.home_q),
            rest_gain=cfg.ik_rest_gain,
            with_error=False,
        )
        step = jnp.asarray(self.max_step)
        q_cmd = es.q_cmd + jnp.clip(res.q - es.q_cmd, -step, step)
        closed = jnp.isin(es.phase, jnp.asarray(_CLOSED))
        finger_goal = jnp.where(closed, cfg.finger_closed_m, cfg.finger_open_m)
        df = cfg.finger_speed_m_s * self.dt
        # Opening starts from the fingers' measured opening: the command squeezing a held cube
        # lies below it, and ramping up through that gap would be steps of change invisible in
        # the observation.
        opening = finger_goal > es.finger_cmd
        measured = jnp.min(state.obs["state"][7:9])
        base = jnp.where(opening, jnp.maximum(es.finger_cmd, measured), es.finger_cmd)
        finger_cmd = base + jnp.clip(finger_goal - base, -df, df)
        action = jnp.concatenate([q_cmd, jnp.stack([finger_cmd, finger_cmd])]).astype(jnp.float32)

        # Listening (exploratory) and diagnosis.
        heard = es.heard | ((es.phase == SHAKE) & info["source_active"])
        ee_pos = state.obs["ee_pose"][:3]
        obj_pos = info["object_pos"][es.obj]
        held_ok = jnp.linalg.norm(obj_pos - ee_pos) < cfg.hold_tolerance_m
        fingers = state.obs["state"][7:9]
        grasp_ok = jnp.min(fingers) > 0.25 * scene.OBJECT_HALF_SIZE_M
        fault = jnp.isin(es.phase, jnp.asarray(_HOLDING)) & (es.t > 2) & ~held_ok
        fault = fault | ((es.phase == GRASP) & (es.t == self.durations[GRASP] - 1) & ~grasp_ok)
        fault_phase = jnp.where((es.fault_phase < 0) & fault, es.phase, es.fault_phase)

        # Phase bookkeeping.
        t_next = es.t + 1
        end = t_next >= jnp.asarray(self.durations)[es.phase]
        nxt = self._next_phase(es._replace(heard=heard))
        new_phase = jnp.where(end, nxt, es.phase)
        # Leaving descend: remember where the object was taken (to put it back there).
        grasp_xy = jnp.where(end & (es.phase == DESCEND), obj_pos[:2], es.grasp_xy)
        # Leaving rise towards the other object (exploratory): switch objects, forget the sound.
        to_other = end & (es.phase == RISE) & (nxt == APPROACH)
        obj = jnp.where(to_other, (es.obj + 1) % self.n_objects, es.obj)
        tried = jnp.where(end & (es.phase == SHAKE), es.tried + 1, es.tried)
        heard = jnp.where(to_other, False, heard)
        # The next phase starts from this phase's goal (shake returns to its start).
        start_pos = jnp.where(
            end, jnp.where(es.phase == SHAKE, es.start_pos, goal_pos), es.start_pos
        )
        _, goal_yaw = self._goal(es, info)
        start_yaw = jnp.where(end, goal_yaw, es.start_yaw)
        new = ExpertState(
            phase=new_phase.astype(jnp.int32),
            t=jnp.where(end, 0, t_next).astype(jnp.int32),
            start_pos=start_pos.astype(jnp.float32),
            start_yaw=start_yaw.astype(jnp.float32),
            q_ik=res.q,
            q_cmd=q_cmd,
            finger_cmd=finger_cmd,
            obj=obj.astype(jnp.int32),
            tried=tried.astype(jnp.int32),
            heard=heard,
            grasp_xy=grasp_xy.astype(jnp.float32),
            fault_phase=fault_phase.astype(jnp.int32),
        )
        return new, action


def make_expert(env, config: ExpertConfig | None = None, **overrides) -> Expert:
    """The scripted expert of ``env``'s task; ``overrides`` replace ``ExpertConfig`` fields."""
    fields = {f.name for f in dataclasses.fields(ExpertConfig)}
    for k in overrides:
        check_choice("ExpertConfig field", k, sorted(fields))
    config = dataclasses.replace(config or ExpertConfig(), **overrides)
    return Expert(env, config)


_EXPERTS: dict = {}


def _expert_for(env, config: ExpertConfig | None) -> Expert:
    key = (id(env), config)
    ex = _EXPERTS.get(key)
    if ex is None or ex.env is not env:
        ex = Expert(env, config)
        _EXPERTS[key] = ex
    return ex


def rollout(
    env, key: jax.Array, n_steps: int = 700, config: ExpertConfig | None = None
) -> dict[str, Any]:
    """One expert episode, as one flat ``lax.scan`` over physics steps (jittable, vmappable).

    ``env.scan_steps`` runs it: the expert acts on the first physics substep of each control
    step and the env's bookkeeping is kept from the last, so the episode is ``env.step`` applied
    once per action (up to float32 rounding); a single loop around MJX's solver loop runs much
    faster on the CPU than a control-step loop around the substep loop.

    The env is reset with exactly ``key`` (so ``env.reset(key)`` and the returned actions replay
    the episode); the expert's choices use ``fold_in(key, 1)``. The scan always runs ``n_steps``
    steps; once the episode has ended (``done``: success, failure, error or time limit) the env
    state is frozen by ``env.step`` and the flags below tell which steps were live.

    Args:
        env: an ``envs.make(...)`` task.
        key: PRNG key.
        n_steps: control steps (static); 700 in the paper (about 23 s at 30 Hz).
        config: expert timing and geometry (default ``ExpertConfig()``).

    Returns:
        dict of arrays (``T = n_steps``; step ``t`` shows the state *before* action ``t``):
            ``obs``: dict like ``State.obs``, each leaf (T, ...); ``obs["state"]`` (T, 9).
            ``actions``: (T, 9) float32 joint targets (rad) and finger targets (m).
            ``phase``: (T,) int32 expert phase (``PHASE_NAMES``) when choosing action ``t``.
            ``source_pos`` (T, 3) float32 m, ``source_active`` (T,) bool, ``sound_id`` (T,)
                int32: the acoustic scene at step ``t`` (room coordinates).
            ``object_pos``: (T, n_objects, 3) float32 object centres (m).
            ``done``: (T,) bool, the episode had ended *after* action ``t``.
            ``reward``: (T,) float32 env reward after action ``t``.
            ``success``: () bool, the episode ended in success.
            ``failure``, ``error``, ``timeout``: () bool, the env's final flags.
            ``success_step``: () int32, number of actions until success (-1: none).
            ``length``: () int32, actions taken until the episode ended (``n_steps`` if never).
            ``fail_phase``: () int32, for an unsuccessful episode the phase where the expert
                first saw a fault (object not in the hand), else the phase it was in when the
                episode ended; -1 for a success.
            ``target_object``, ``target_box``: () int32 privileged truth of the episode.
            ``first_object``: () int32 the object the expert tried first.
    """
    n_steps = int(n_steps)
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    ex = _expert_for(env, config)
    state0 = env.reset(key)
    es0 = ex.init(state0, jax.random.fold_in(key, 1))

    def record(before, es, action, after):
        return {
            "obs": before.obs,
            "actions": action,
            "phase": es.phase,  # the phase that chose this step's action
            "source_pos": before.info["source_pos"],
            "source_active": jnp.asarray(before.info["source_active"], bool),
            "sound_id": before.info["sound_id"],
            "object_pos": before.info["object_pos"],
            "done": after.done > 0,
            "reward": after.reward,
        }

    # One flat scan over physics steps; the expert's memory is frozen once the episode has
    # ended (keeps the phase of the ending).
    policy = lambda es, state, _x: ex.act(es, state)
    (state, es), traj = env.scan_steps(state0, policy, es0, length=n_steps, record=record)
    m = state.metrics
    success = m["success"] > 0
    done = traj["done"]
    length = jnp.where(jnp.any(done), jnp.argmax(done) + 1, n_steps).astype(jnp.int32)
    end_phase = traj["phase"][jnp.clip(length - 1, 0, n_steps - 1)]
    fail_phase = jnp.where(es.fault_phase >= 0, es.fault_phase, end_phase)
    traj.update(
        success=success,
        failure=m["failure"] > 0,
        error=m["error"] > 0,
        timeout=m["timeout"] > 0,
        success_step=jnp.where(success, length, -1).astype(jnp.int32),
        length=length,
        fail_phase=jnp.where(success, -1, fail_phase).astype(jnp.int32),
        target_object=state0.info["target_object"],
        target_box=state0.info["target_box"],
        first_object=es0.obj,
    )
    return traj


_JIT: dict = {}


def batch_rollout(
    env,
    keys: jax.Array,
    n_steps: int = 700,
    config: ExpertConfig | None = None,
    batch: str = "vmap",
) -> dict[str, Any]:
    """``rollout`` over (B,) keys, cached per (env, n_steps, config, batch).

    Args:
        batch: ``"vmap"`` (one jitted program, all episodes in lock step: the fast choice on
            GPU), ``"map"`` (one jitted program, ``lax.map``: episodes one after the other inside
            it) or ``"one"`` (one jitted single-episode program called once per key: the fast
            choice on CPU, where vmapped MJX and loops nested around the physics loop run slowly).

    Returns:
        The ``rollout`` dict with a leading batch axis B on every leaf.
    """
    if batch not in ("vmap", "map", "one"):
        raise ValueError(f"batch must be 'vmap', 'map' or 'one', got {batch!r}")
    ck = (id(env), int(n_steps), config, batch)
    fn = _JIT.get(ck)
    if fn is None:
        one = lambda k: rollout(env, k, n_steps, config)
        if batch == "vmap":
            fn = jax.jit(jax.vmap(one))
        elif batch == "map":
            fn = jax.jit(lambda ks: jax.lax.map(one, ks))
        else:
            single = jax.jit(one)

            def fn(ks):
                outs = [single(ks[i]) for i in range(ks.shape[0])]
                return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *outs)

        _JIT[ck] = fn
    return fn(keys)
