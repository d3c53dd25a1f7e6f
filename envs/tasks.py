"""The four acoustic-aware manipulation tasks (paper Sec. 3.2 and Appendix "Simulation Setup").

Every task: a Franka Panda, visually identical 4 cm cubes and fixed open-top boxes on a table
(``envs/scene.py``). The robot must put the correct object into the correct box within
``episode_length`` control steps (700 at 30 Hz in the paper, about 23 s).

=================  ========  =====  ======================================================
task               objects   boxes  acoustic scene
=================  ========  =====  ======================================================
``localization``   2         1      the target object emits sound A continuously
``identification`` 1         2      the object emits A or B; A belongs in ``box_a``, B in
                                    ``box_b``
``li``             2         2      the target object emits A or B (box as above)
``exploratory``    2         1      the target emits A only while its speed exceeds 0.5 mm/s
=================  ========  =====  ======================================================

Action: (9,) float32 position command, 7 joint targets (rad) then 2 finger openings (m, 0 to
0.04). Values outside ``scene.ACTION_LOW`` / ``scene.ACTION_HIGH`` (the Franka joint limits) are
clipped. An action with any NaN or inf entry is not applied: that environment's episode ends
with ``metrics["error"] = 1`` and its state is kept as it was (no NaN spreads). The same happens
if the physics itself produces a non-finite state.

Episode end (``State.done = 1``, after which ``step`` leaves the state unchanged):
success (the target object rests on the floor of the target box), failure (any other object,
or the target in another box, rests in a box: a wrong placement), error, or the time limit.

Timing: ``n_substeps = round(ctrl_dt / sim_dt)`` physics steps per control step, and the model
timestep is set to ``ctrl_dt / n_substeps`` (1/210 s = 4.76 ms for the defaults) so that a
control step is exactly 1/30 s, matching the 30 FPS camera and the 10 Hz audio blocks.

State.info (room coordinates, metres):
    ``source_pos`` (3,) float32: position of the sounding (target) object's centre.
    ``source_active`` () bool: whether the source emits during this control step.
    ``sound_id`` () int32: 0 = sound A (bird call), 1 = sound B (buzzer).
    ``target_object`` () int32: index into ``env.object_names`` of the sounding object.
    ``target_box`` () int32: index into ``env.box_names`` of the correct box.
    ``object_pos`` (n_objects, 3) float32: object centres; ``object_quat`` (n_objects, 4).
    ``box_pos`` (n_boxes, 3) float32: box floor centres on the table top (fixed).
    ``target_speed`` () float32: mean speed of the target object over the last control step
        (m/s), the exploratory task's emission criterion.
    ``step`` () int32: control steps taken.
State.metrics: ``success``, ``failure``, ``error``, ``timeout`` () float32 0/1, sticky.
State.reward: 1.0 on the control step at which the episode succeeds, else 0.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene
from envs.base import Env, State
from s2a2_jax.vocab import TASKS, check_choice


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Task settings; ``envs.make(name, **overrides)`` replaces any field."""

    ctrl_dt: float = 1.0 / 30.0
    """Control period (s): one action per camera frame (30 FPS)."""
    sim_dt: float = 0.005
    """Nominal physics timestep (s); the model uses ctrl_dt / round(ctrl_dt / sim_dt)."""
    episode_length: int = 700
    """Maximum control steps per episode (paper: 700, about 23 s)."""
    explore_speed_threshold_m_s: float = 0.0005
    """Exploratory task: the target emits while its speed exceeds this (paper: 0.5 mm/s)."""
    explore_settle_steps: int = 3
    """Exploratory task: no emission during the first control steps, while the objects settle
    onto the table (MJX's soft contacts move them by some micrometres per step at first)."""
    min_object_separation_m: float = 0.12
    """Minimum centre distance of the two objects at reset (room for the open gripper)."""
    rest_speed_m_s: float = 0.02
    """An object counts as resting in a box when slower than this."""
    object_yaw_range_rad: float = 0.0
    """Objects start with yaw uniform in [-range, range] (0: aligned with the table)."""
    iterations: int = 5
    """Constraint solver iterations (MuJoCo Playground's Panda recipe)."""
    ls_iterations: int = 8
    """Line-search iterations (MuJoCo Playground's Panda recipe)."""

    def __post_init__(self):
        if not (np.isfinite(self.ctrl_dt) and 0 < self.ctrl_dt <= 1.0):
            raise ValueError(f"ctrl_dt must be in (0, 1] s, got {self.ctrl_dt}")
        if not (np.isfinite(self.sim_dt) and 0 < self.sim_dt <= self.ctrl_dt):
            raise ValueError(f"sim_dt must be in (0, ctrl_dt={self.ctrl_dt}] s, got {self.sim_dt}")
        if int(self.episode_length) < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if not self.explore_speed_threshold_m_s > 0:
            raise ValueError(
                f"explore_speed_threshold_m_s must be > 0, got {self.explore_speed_threshold_m_s}"
            )
        if int(self.explore_settle_steps) < 0:
            raise ValueError(f"explore_settle_steps must be >= 0, got {self.explore_settle_steps}")
        if not 0 <= self.min_object_separation_m <= 0.25:
            raise ValueError(
                f"min_object_separation_m must be in [0, 0.25] m, got "
                f"{self.min_object_separation_m}"
            )
        if not self.rest_speed_m_s > 0:
            raise ValueError(f"rest_speed_m_s must be > 0, got {self.rest_speed_m_s}")
        if not 0 <= self.object_yaw_range_rad <= np.pi:
            raise ValueError(
                f"object_yaw_range_rad must be in [0, pi], got {self.object_yaw_range_rad}"
            )
        if int(self.iterations) < 1 or int(self.ls_iterations) < 1:
            raise ValueError(
                f"iterations and ls_iterations must be >= 1, got {self.iterations}, "
                f"{self.ls_iterations}"
            )

    @property
    def n_substeps(self) -> int:
        return max(1, int(round(self.ctrl_dt / self.sim_dt)))


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """What distinguishes the four tasks."""

    objects: tuple[str, ...]
    boxes: tuple[str, ...]
    n_sounds: int
    """1: always sound A; 2: A or B, and the box follows the sound."""
    exploratory: bool
    """Emission only while the target moves."""


#: What distinguishes each task of ``s2a2_jax.vocab.TASKS``, in the same order.
SPECS: dict[str, TaskSpec] = {
    "localization": TaskSpec(("obj_a", "obj_b"), ("box_a",), 1, False),
    "identification": TaskSpec(("obj_a",), ("box_a", "box_b"), 2, False),
    "li": TaskSpec(("obj_a", "obj_b"), ("box_a", "box_b"), 2, False),
    "exploratory": TaskSpec(("obj_a", "obj_b"), ("box_a",), 1, True),
}
if tuple(SPECS) != TASKS:
    raise RuntimeError(f"envs.tasks.SPECS {tuple(SPECS)} do not match vocab.TASKS {TASKS}")

_N_CANDIDATES = 32  # object-layout candidates drawn at reset; the first valid one is used


def _yaw_quat(yaw):
    """(..., ) yaw (rad) -> (..., 4) quaternion w x y z about +z."""
    return jnp.stack(
        [jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1
    )


class S2A2Task(Env):
    """One S2A2 task on the MJX scene (see the module docstring for the contract)."""

    def __init__(self, name: str, config: TaskConfig | None = None):
        from mujoco import mjx

        check_choice("task", name, TASKS)
        self.name = name
        self.spec = SPECS[name]
        self.config = config or TaskConfig()
        cfg = self.config
        self._ctrl_dt = float(cfg.ctrl_dt)
        self._n_substeps = cfg.n_substeps
        m = scene.load_mj_model(self.spec.objects, self.spec.boxes, cfg.ctrl_dt / cfg.n_substeps)
        m.opt.iterations = int(cfg.iterations)
        m.opt.ls_iterations = int(cfg.ls_iterations)
        self._mj_model = m
        self._mjx_model = mjx.put_model(m)
        self.ids = scene.scene_ids(m)
        self._data0 = self._home_data(m)
        self._low = jnp.asarray(scene.ACTION_LOW, jnp.float32)
        self._high = jnp.asarray(scene.ACTION_HIGH, jnp.float32)
        self._home = jnp.asarray(scene.HOME_QPOS, jnp.float32)
        self._box_pos = jnp.asarray(
            [[*scene.BOX_CENTERS_XY_M[b], scene.TABLE_Z_M] for b in self.ids.boxes], jnp.float32
        )

    def _home_data(self, m):
        """mjx.Data of the home pose from MuJoCo C's forward pass (objects at their XML spot).

        ``reset`` only overwrites qpos and the object bodies' / geoms' poses, so it compiles to
        a few scatters instead of a second MJX forward pass (MJX compiles slowly on CPU). The
        remaining fields are recomputed by the first ``mjx.step``.
        """
        import mujoco
        from mujoco import mjx

        d = mujoco.MjData(m)
        d.qpos[: len(scene.HOME_QPOS)] = scene.HOME_QPOS
        d.ctrl[:] = scene.HOME_QPOS
        mujoco.mj_forward(m, d)
        return mjx.put_data(m, d)

    # ------------------------------------------------------------------ properties
    @property
    def object_names(self) -> tuple[str, ...]:
        return self.ids.objects

    @property
    def box_names(self) -> tuple[str, ...]:
        return self.ids.boxes

    @property
    def n_objects(self) -> int:
        return len(self.ids.objects)

    @property
    def n_boxes(self) -> int:
        return len(self.ids.boxes)

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return {"state": (9,), "ee_pose": (7,)}

    # ------------------------------------------------------------------ helpers
    def _object_pos(self, data) -> jax.Array:
        """(n_objects, 3) object centres (m)."""
        return data.xpos[jnp.asarray(self.ids.obj_body)]

    def _object_quat(self, data) -> jax.Array:
        return data.xquat[jnp.asarray(self.ids.obj_body)]

    def _obs(self, data) -> dict[str, jax.Array]:
        # The paper's simulated proprioception: the Panda's 9 joint positions (7 arm joints,
        # rad; 2 finger slides, m), the same layout as the 9-d position command. The
        # end-effector pose is kept beside it for the expert and diagnostics.
        qpos = data.qpos[jnp.asarray(self.ids.arm_qpos + self.ids.finger_qpos)]
        ee_pos = data.site_xpos[self.ids.ee_site]
        ee_quat = data.xquat[self.ids.hand_body]  # the ee site is not rotated in the hand
        return {
            "state": qpos.astype(jnp.float32),
            "ee_pose": jnp.concatenate([ee_pos, ee_quat]).astype(jnp.float32),
        }

    def _sample_layout(self, key) -> jax.Array:
        """(n_objects, 2) start x, y: uniform in the spawn region, pairwise separated."""
        n = self.n_objects
        lo = jnp.asarray([scene.SPAWN_X_M[0], scene.SPAWN_Y_M[0]], jnp.float32)
        hi = jnp.asarray([scene.SPAWN_X_M[1], scene.SPAWN_Y_M[1]], jnp.float32)
        cand = jax.random.uniform(key, (_N_CANDIDATES, n, 2), minval=lo, maxval=hi)
        if n == 1:
            return cand[0]
        diff = cand[:, :, None, :] - cand[:, None, :, :]
        dist = jnp.sqrt(jnp.sum(diff**2, -1) + jnp.eye(n) * 1e6)
        ok = jnp.min(dist, axis=(1, 2)) >= self.config.min_object_separation_m
        return cand[jnp.argmax(ok)]

    def _in_boxes(self, obj_pos, obj_speed) -> jax.Array:
        """(n_objects, n_boxes) bool: object rests on the floor of the box."""
        d = obj_pos[:, None, :] - self._box_pos[None, :, :]
        inside = jnp.all(jnp.abs(d[..., :2]) < scene.BOX_INNER_HALF_M, -1)
        low = d[..., 2] < scene.OBJECT_HALF_SIZE_M + 0.01
        slow = (obj_speed < self.config.rest_speed_m_s)[:, None]
        return inside & low & slow

    def _place_objects(self, data, xy, yaw):
        """Sets the object bodies' and geoms' world poses (objects resting on the table)."""
        n = self.n_objects
        pos = jnp.concatenate(
            [xy, jnp.full((n, 1), scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M)], -1
        )
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        zero, one = jnp.zeros_like(c), jnp.ones_like(c)
        mat = jnp.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).reshape(n, 3, 3)
        body = jnp.asarray(self.ids.obj_body)
        geom = jnp.asarray(self.ids.obj_geom)
        return data.replace(
            xpos=data.xpos.at[body].set(pos),
            xquat=data.xquat.at[body].set(_yaw_quat(yaw)),
            xmat=data.xmat.at[body].set(mat),
            xipos=data.xipos.at[body].set(pos),
            ximat=data.ximat.at[body].set(mat),
            geom_xpos=data.geom_xpos.at[geom].set(pos),
            geom_xmat=data.geom_xmat.at[geom].set(mat),
        )

    # ------------------------------------------------------------------ API
    def reset(self, key: jax.Array) -> State:
        """Samples the object layout, the target object and the sound; robot at home.

        Args:
            key: PRNG key.

        Returns:
            State with the leaves documented in the module docstring.
        """
        k_layout, k_yaw, k_target, k_sound = jax.random.split(key, 4)
        xy = self._sample_layout(k_layout)
        yaw = jax.random.uniform(
            k_yaw,
            (self.n_objects,),
            minval=-self.config.object_yaw_range_rad,
            maxval=self.config.object_yaw_range_rad,
        )
        z = jnp.full((self.n_objects, 1), scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M)
        obj_qpos = jnp.concatenate([xy, z, _yaw_quat(yaw)], -1).reshape(-1)
        qpos = jnp.concatenate([self._home, obj_qpos]).astype(jnp.float32)
        data = self._place_objects(self._data0.replace(qpos=qpos, ctrl=self._home), xy, yaw)

        target_object = jax.random.randint(k_target, (), 0, self.n_objects)
        sound_id = jax.random.randint(k_sound, (), 0, self.spec.n_sounds)
        target_box = sound_id if self.spec.n_sounds == 2 else jnp.zeros((), jnp.int32)

        obj_pos = self._object_pos(data)
        info = {
            "source_pos": obj_pos[target_object],
            "source_active": jnp.asarray(not self.spec.exploratory),
            "sound_id": sound_id.astype(jnp.int32),
            "target_object": target_object.astype(jnp.int32),
            "target_box": target_box.astype(jnp.int32),
            "object_pos": obj_pos,
            "object_quat": self._object_quat(data),
            "box_pos": self._box_pos,
            "target_speed": jnp.zeros((), jnp.float32),
            "step": jnp.zeros((), jnp.int32),
        }
        zero = jnp.zeros((), jnp.float32)
        metrics = {"success": zero, "failure": zero, "error": zero, "timeout": zero}
        return State(data, self._obs(data), zero, zero, metrics, info)

    def _control(self, state: State, action: jax.Array):
        """(clipped ctrl (9,), bad_action ()) for a position command.

        ``Env.step`` calls this and ``_finish`` around the physics substeps: ``step(state,
        action)`` takes (9,) joint targets (rad) and finger openings (m), clipped to the limits,
        and returns the next State, unchanged if ``state.done`` was already 1.
        """
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (9,):
            raise ValueError(f"action must have shape (9,), got {action.shape}")
        bad_action = ~jnp.all(jnp.isfinite(action))
        ctrl = jnp.clip(jnp.where(bad_action, state.data.ctrl, action), self._low, self._high)
        return ctrl, bad_action

    def _finish(self, state: State, data, bad_action) -> State:
        """Bookkeeping after the physics of one control step: errors, freeze, metrics, info."""
        bad_physics = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
        error = bad_action | bad_physics
        # A failed step keeps the previous state; an ended episode is frozen.
        keep = error | (state.done > 0)
        data = jax.tree_util.tree_map(lambda old, new: jnp.where(keep, old, new), state.data, data)

        info = state.info
        obj_pos = self._object_pos(data)
        obj_speed = jnp.linalg.norm(obj_pos - info["object_pos"], axis=-1) / self._ctrl_dt
        target = info["target_object"]
        target_speed = obj_speed[target]
        if self.spec.exploratory:
            active = (target_speed > self.config.explore_speed_threshold_m_s) & (
                info["step"] + 1 > self.config.explore_settle_steps
            )
        else:
            active = jnp.asarray(True)

        in_box = self._in_boxes(obj_pos, obj_speed)
        correct = (jnp.arange(self.n_objects)[:, None] == target) & (
            jnp.arange(self.n_boxes)[None, :] == info["target_box"]
        )
        success = jnp.any(in_box & correct)
        failure = jnp.any(in_box & ~correct) & ~success
        step_i = info["step"] + 1
        timeout = step_i >= self.config.episode_length

        was_done = state.done > 0
        m = state.metrics
        new_success = (~was_done) & (~error) & success
        metrics = {
            "success": jnp.maximum(m["success"], new_success.astype(jnp.float32)),
            "failure": jnp.maximum(
                m["failure"], ((~was_done) & (~error) & failure).astype(jnp.float32)
            ),
            "error": jnp.maximum(m["error"], ((~was_done) & error).astype(jnp.float32)),
            "timeout": jnp.maximum(m["timeout"], ((~was_done) & timeout).astype(jnp.float32)),
        }
        done = jnp.maximum(state.done, (error | success | failure | timeout).astype(jnp.float32))
        new_info = dict(info)
        new_info.update(
            source_pos=jnp.where(was_done, info["source_pos"], obj_pos[target]),
            source_active=jnp.where(was_done, info["source_active"], active),
            object_pos=obj_pos,
            object_quat=self._object_quat(data),
            target_speed=jnp.where(was_done, info["target_speed"], target_speed),
            step=jnp.where(was_done, info["step"], step_i),
        )
        return State(
            data, self._obs(data), new_success.astype(jnp.float32), done, metrics, new_info
        )


def make_task(name: str, **overrides) -> S2A2Task:
    """Builds task ``name`` with ``TaskConfig`` fields replaced by ``overrides``."""
    fields = {f.name for f in dataclasses.fields(TaskConfig)}
    for k in overrides:
        check_choice("TaskConfig field", k, sorted(fields))
    return S2A2Task(name, TaskConfig(**overrides))


# ---------------------------------------------------------------------- batched helpers
_JIT_CACHE: dict = {}


def _trajectory(state: State) -> dict[str, jax.Array]:
    return {
        "obs_state": state.obs["state"],
        "obs_ee_pose": state.obs["ee_pose"],
        "ctrl": state.data.ctrl,
        "object_pos": state.info["object_pos"],
        "source_pos": state.info["source_pos"],
        "source_active": state.info["source_active"],
        "target_speed": state.info["target_speed"],
        "reward": state.reward,
        "done": state.done,
        "success": state.metrics["success"],
        "error": state.metrics["error"],
    }


def batch_reset(env: S2A2Task, keys: jax.Array) -> State:
    """Jitted, vmapped ``env.reset`` over (B,) keys -> State with a leading batch axis."""
    key = ("reset", env.name, env.config)
    if key not in _JIT_CACHE:
        _JIT_CACHE[key] = jax.jit(jax.vmap(env.reset))
    return _JIT_CACHE[key](keys)


def rollout(env: S2A2Task, state: State, actions: jax.Array, batch: str = "vmap"):
    """Steps a batch of environments through an action sequence in one jitted program.

    Args:
        env: the task.
        state: State with a leading batch axis B.
        actions: (B, T, 9) position commands.
        batch: ``"vmap"`` (all environments in lock step, one flat loop over physics steps:
            use this on GPU and on CPU) or ``"map"`` (``lax.map`` over environments around
            the per-environment loop; a nested loop, which XLA runs slowly on CPU).

    Returns:
        (final State, trajectory dict of (B, T, ...) arrays: ``obs_state``, ``ctrl``,
        ``object_pos``, ``source_pos``, ``source_active``, ``target_speed``, ``reward``,
        ``done``, ``success``, ``error``).

    Compiled programs are cached per (task, config, batch mode), so environments made with
    the same name and overrides share them.
    """
    if batch not in ("vmap", "map"):
        raise ValueError(f"batch must be 'vmap' or 'map', got {batch!r}")
    actions = jnp.asarray(actions, jnp.float32)
    if actions.ndim != 3 or actions.shape[-1] != env.action_size:
        raise ValueError(f"actions must have shape (B, T, {env.action_size}), got {actions.shape}")
    key = ("rollout", env.name, env.config, batch)
    if key not in _JIT_CACHE:
        _JIT_CACHE[key] = jax.jit(_flat_rollout_fn(env, batch))
    return _JIT_CACHE[key](state, actions)


def _flat_rollout_fn(env: S2A2Task, batch: str):
    """One environment's rollout as ONE scan over physics steps (``Env.scan_steps``).

    XLA on CPU runs a loop nested in another loop (a scan over control steps around the
    substep scan, both around MJX's solver loop) far slower per physics step than a single flat
    loop; it runs the operations of ``env.step`` applied T times (equal up to float32 rounding).
    """

    def one(state: State, actions):
        (state, _), traj = env.scan_steps(
            state,
            lambda carry, _state, action: (carry, action),
            xs=actions,
            record=lambda _before, _carry, _action, after: _trajectory(after),
        )
        return state, traj

    if batch == "one":
        return one
    if batch == "vmap":
        return jax.vmap(one)
    return lambda s, acts: jax.lax.map(lambda sa: one(*sa), (s, acts))


def rollout_one(env: S2A2Task, state: State, actions: jax.Array):
    """``rollout`` for ONE environment (no batch axis): state, (T, 9) actions.

    The fastest way to run a few environments on CPU is to call this once per environment:
    MJX under vmap, and loops nested in loops, run far slower there (see benchmarks/
    env_throughput.py). Returns (final State, trajectory dict of (T, ...) arrays).
    """
    actions = jnp.asarray(actions, jnp.float32)
    if actions.ndim != 2 or actions.shape[-1] != env.action_size:
        raise ValueError(f"actions must have shape (T, {env.action_size}), got {actions.shape}")
    key = ("rollout_one", env.name, env.config)
    if key not in _JIT_CACHE:
        _JIT_CACHE[key] = jax.jit(_flat_rollout_fn(env, "one"))
    return _JIT_CACHE[key](state, actions)
