"""Closed-loop evaluation of a policy on many environments at once.

One jitted program: ``vmap`` over episodes of the pipeline (physics, cameras, audio, front-end)
and the policy with its execution rule (ACT: temporal ensembling with k = 0.01, re-planning every
step; the others: an action queue of ``n_action_steps``), ``lax.scan`` over up to 700 control
steps. An episode counts as a success if the environment reports success at the step it ends
(placing the wrong object ends it as a failure), as the paper counts the fraction of 100 trials
in which the correct object lands in the correct box within 700 steps.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from policies import base as pbase
from s2a2_jax import vocab


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Outcome of one evaluation.

    Attributes:
        success: (N,) bool per episode.
        steps_to_done: (N,) int, control steps until the episode ended (n_steps if it never did).
        success_rate: fraction of successful episodes.
        ci95: (low, high) Wilson 95% interval of the success rate.
        records: per-episode dicts (index, success, steps, outcome (:data:`OUTCOMES`), sound
            id, source position, the target object's final position).
        frames: for a video, else None: the :data:`VIDEO_KEYS` arrays (n_video, T, ...) (the
            observation after each step, the acoustic scene before it) and ``sound_id``,
            ``sound_offset`` (n_video,) to re-render the microphone signals.
    """

    success: np.ndarray
    steps_to_done: np.ndarray
    success_rate: float
    ci95: tuple[float, float]
    records: list[dict[str, Any]]
    frames: dict[str, np.ndarray] | None = None
    latents: dict[str, np.ndarray] | None = None
    trace: dict[str, np.ndarray] | None = None
    """With ``record_trace``: per episode and control step (N, T, ...) the :data:`TRACE_KEYS`
    arrays (after each step; an ended episode repeats its last state)."""

    @property
    def outcomes(self) -> dict[str, int]:
        """Episodes per :data:`OUTCOMES` entry (all of them, zeros included)."""
        got = [r.get("outcome") for r in self.records]
        return {o: got.count(o) for o in OUTCOMES}

    def summary(self) -> str:
        lo, hi = self.ci95
        n = len(self.success)
        text = (
            f"success {self.success_rate * 100:.1f}% ({int(self.success.sum())}/{n}), "
            f"95% CI [{lo * 100:.1f}, {hi * 100:.1f}]%"
        )
        failed = {k: v for k, v in self.outcomes.items() if k != "success" and v}
        if failed:
            text += "; failures: " + ", ".join(
                f"{v} {k.replace('_', ' ')}" for k, v in failed.items()
            )
        return text


#: How an episode ended (``records[i]["outcome"]``, ``EvalResult.outcomes``): placed in the
#: right box; a wrong placement (the target in another box or another object in a box); a
#: physics error; or the time limit with the target object still lifted (more than
#: :data:`LIFTED_M` above its resting height: held, or stuck on a wall) or resting (on the
#: table or a box rim: never lifted, dropped, or put down outside).
#: ``time_limit`` where the pipeline reports no object position (stand-ins).
OUTCOMES = (
    "success", "wrong_placement", "error", "time_limit_lifted", "time_limit_resting",
    "time_limit",
)  # fmt: skip
LIFTED_M = 0.02


def outcome_codes(metrics: dict, target_pos: jax.Array) -> jax.Array:
    """(n,) int32 index into :data:`OUTCOMES` from the env's final ``metrics`` (each (n,)) and
    the target object's final position (n, 3)."""
    from envs import scene

    rest_z = scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M
    lifted = target_pos[:, 2] > rest_z + LIFTED_M
    code = jnp.where(jnp.isnan(target_pos[:, 2]), 5, jnp.where(lifted, 3, 4))
    zero = jnp.zeros_like(metrics["success"])
    code = jnp.where(metrics.get("error", zero) > 0, 2, code)
    code = jnp.where(metrics.get("failure", zero) > 0, 1, code)
    return jnp.where(metrics["success"] > 0, 0, code).astype(jnp.int32)


#: Per-step arrays of every episode kept by ``record_trace`` (``EvalResult.trace``): the
#: target object's centre (m), the fingertip centre (m), the executed action (7 joint targets,
#: 2 finger targets), the measured finger openings (m) and the vector input the policy acted on
#: (``state`` then the condition's fact vectors, unnormalized; empty for a ``policy_step``).
TRACE_KEYS = ("target_pos", "ee_pos", "action", "fingers", "vectors")

#: Per-step arrays kept for the video episodes (``EvalResult.frames``, each (n_video, T, ...)).
VIDEO_KEYS = ("rgb", "spatial_map", "spectrogram", "source_pos", "source_active")


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for k successes out of n (the 95% interval by default)."""
    if n <= 0:
        raise ValueError(f"n must be >= 1, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"k must be in [0, {n}], got {k}")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def policy_obs(cfg, obs: dict) -> dict:
    """Pipeline observation (batched) to the policy's single-step observation in [0, 1] units."""
    out = {}
    for k in cfg.obs_keys:
        v = obs[k]
        if k == "rgb":
            v = v.astype(jnp.float32) / 255.0
        out[k] = v.astype(jnp.float32)
    return out


def make_rollout(
    pipeline,
    cfg,
    n_steps: int,
    n_video: int = 0,
    policy_step=None,
    record_latents: bool = False,
    record_trace: bool = False,
    n_seeds: int = 0,
):
    """A pure function ``(graphdef, params, rest, keys) -> outputs`` rolling out episodes.

    Args:
        pipeline: an :class:`s2a2_jax.pipeline.Pipeline`.
        cfg: the policy config (with normalization statistics).
        n_steps: control steps per episode (700 in the paper).
        n_video: how many episodes (the first ones) keep their frames for a video.
        policy_step: optional override ``(obs, t, key) -> action (B, 9)`` in world units
            (for example a replay of expert actions); the model arguments are then ignored.
        record_latents: also return, per step, the model's latent features
            (``model.latents(obs_history, key) -> {"intermediate": (B, D1), "final": (B, D2)}``,
            each averaged over its sequence axis, as the paper's Appendix B defines them) and
            whether the policy re-planned at that step.
        record_trace: also return, per step and episode, the :data:`TRACE_KEYS` arrays
            (``frames["trace_<key>"]``, (T, N, ...)): where a failed episode lost its object.
        n_seeds: S > 0: ``params`` and ``rest`` carry a leading axis of S seeds of one policy,
            each played on the same N episodes (``keys``); the S x N environments step as one
            batch and the seeds' policies act one after another (``lax.map``, so each
            convolution stays a plain one: under ``vmap`` a kernel per seed makes it a grouped
            convolution). The outputs carry a leading seed axis, ``(S, N, ...)``, as
            :func:`seed_rollout`'s do. No video, latents or trace.

    Returns:
        The function; jit it (``graphdef`` static) or call :func:`evaluate`.

    Raises:
        ValueError: ``n_seeds`` with a ``policy_step``, video episodes, latents or a trace.
    """
    if n_seeds < 0:
        raise ValueError(f"n_seeds must be >= 0, got {n_seeds}")
    if n_seeds and (policy_step is not None or n_video or record_latents or record_trace):
        raise ValueError(
            "a rollout over a seed axis (n_seeds > 0) keeps no video, latents or trace and "
            f"needs the model's policy: got n_video={n_video}, record_latents={record_latents}, "
            f"record_trace={record_trace}, policy_step={policy_step is not None}"
        )
    # With seeds, environment e of the S x N batch is episode e % N of seed e // N.
    seeds = max(n_seeds, 1)
    by_seed = lambda tree: jax.tree.map(lambda x: x.reshape(n_seeds, -1, *x.shape[1:]), tree)
    flat = lambda tree: jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), tree)

    def pieces(n):
        """The pipeline's reset and step for a batch of ``n`` episodes."""
        if n == 1:
            # One environment: no vmap (on the CPU, vmapped MJX is much slower than a single
            # environment); the batch axis of one is added around the pipeline instead.
            add = lambda tree: jax.tree.map(lambda x: x[None], tree)
            drop = lambda tree: jax.tree.map(lambda x: x[0], tree)

            def step(ps, a):
                ps, obs = pipeline.step(drop(ps), a[0])
                return add(ps), add(obs)

            return (lambda k: add(pipeline.reset(k[0]))), step
        # Episodes reset together and stay in lock step: one audio branch for the batch
        # (under vmap, a per-episode cond would run the front-end at every step).
        # Pipelines without it (test stand-ins) are vmapped.
        return jax.vmap(pipeline.reset), getattr(pipeline, "step_batch", None) or jax.vmap(
            pipeline.step
        )

    def model_of(graphdef, params, rest):
        if policy_step is not None:
            return None
        from flax import nnx

        return nnx.merge(graphdef, params, rest)

    def init(graphdef, params, rest, keys, reset_keys=None):
        """The carry at t = 0: ``(pipeline state, wrapper state, done, success, t_done)``."""
        n = keys.shape[0] * seeds
        if reset_keys is None:
            reset_keys = jax.vmap(lambda k: jax.random.fold_in(k, 0))(keys)
        if n_seeds:
            reset_keys = jnp.concatenate([reset_keys] * n_seeds)
        ps = pieces(n)[0](reset_keys)
        if n_seeds:
            nobs = by_seed(pbase.normalize_obs(cfg, policy_obs(cfg, ps.obs)))
            ws = jax.vmap(cfg.exec_init)(nobs)
        elif policy_step is None:
            ws = cfg.exec_init(pbase.normalize_obs(cfg, policy_obs(cfg, ps.obs)))
        else:
            ws = jnp.zeros(())
        false = jnp.zeros((n,), bool)
        return ps, ws, false, false, jnp.full((n,), n_steps, jnp.int32)

    def body(graphdef, params, rest, keys, carry, t):
        """One control step: the policy acts on the current observation, the pipeline steps.
        Returns ``(carry, frames)``."""
        n = keys.shape[0] * seeds
        model = None if n_seeds else model_of(graphdef, params, rest)
        step = pieces(n)[1]
        ps, ws, done, success, t_done = carry
        key = jax.random.fold_in(jax.random.fold_in(keys[0], 1), t)
        vectors = jnp.zeros((n, 0), jnp.float32)  # the policy's vector input, for the trace
        if n_seeds:
            from flax import nnx

            def act(x):
                p, r, w, o = x
                return cfg.exec_step(nnx.merge(graphdef, p, r), w, o, key)

            nobs = by_seed(pbase.normalize_obs(cfg, policy_obs(cfg, ps.obs)))
            ws, a = jax.lax.map(act, (params, rest, ws, nobs))
            a = pbase.unnormalize_actions(cfg, flat(a))
        elif policy_step is None:
            pobs = policy_obs(cfg, ps.obs)
            if record_trace:
                vectors = pbase.state_vector(cfg, pobs)
            nobs = pbase.normalize_obs(cfg, pobs)
            ws, a = cfg.exec_step(model, ws, nobs, key)
            a = pbase.unnormalize_actions(cfg, a)
        else:
            a = policy_step(ps.obs, t, key)
        info = ps.env.info
        scene_before = (
            info["source_pos"],
            info.get("source_active", jnp.ones(info["source_pos"].shape[:1], bool)),
        )
        ps, obs = step(ps, a)
        env_done = ps.env.done.astype(bool)
        env_success = ps.env.metrics["success"].astype(bool)
        first = env_done & ~done
        success = jnp.where(first, env_success, success)
        t_done = jnp.where(first, t + 1, t_done)
        done = done | env_done
        frames = {}
        if n_video:
            frames = {
                "rgb": obs["rgb"][:n_video],
                "spatial_map": obs["spatial_map"][:n_video],
                "spectrogram": obs["spectrogram"][:n_video],
                # The acoustic scene before the step (state t), as the audio hop of step
                # t is rendered: enough to re-render the microphone signals afterwards.
                "source_pos": scene_before[0][:n_video],
                "source_active": scene_before[1][:n_video],
            }
        if record_latents:
            # Same history and key as the re-plan of this step: the features of the chunk
            # being executed. Computed only at re-planning steps (zeros elsewhere).
            latents = lambda: model.latents(ws.obs_hist, key)
            idx = getattr(ws, "idx", None)
            if idx is None:  # temporal ensembling: a new chunk every step
                lat, replanned = latents(), jnp.ones((n,), bool)
            else:
                zeros = lambda: jax.tree.map(
                    lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(latents)
                )
                lat = jax.lax.cond(idx == 1, latents, zeros)
                replanned = jnp.broadcast_to(idx == 1, (n,))
            frames["latent_intermediate"] = lat["intermediate"]
            frames["latent_final"] = lat["final"]
            frames["replanned"] = replanned
            frames["alive"] = ~(done & ~first)
        if record_trace:
            # The environment's own observation (the pipeline's may leave out the EE pose).
            info, eobs = ps.env.info, getattr(ps.env, "obs", ps.obs)
            frames["trace_target_pos"] = info["object_pos"][jnp.arange(n), info["target_object"]]
            ee = eobs.get("ee_pose", jnp.full((n, 3), jnp.nan, jnp.float32))
            frames["trace_ee_pos"] = ee[:, :3]
            frames["trace_action"] = a
            frames["trace_fingers"] = eobs["state"][:, 7:9]
            frames["trace_vectors"] = vectors
        return (ps, ws, done, success, t_done), frames

    def finish(carry, frames):
        """The rollout's outputs from the final carry and the stacked (T, ...) frames."""
        ps, _, done, success, t_done = carry
        info = ps.env.info
        n = done.shape[0]
        if "object_pos" in info and "target_object" in info:
            target_pos = info["object_pos"][jnp.arange(n), info["target_object"]]
        else:  # a pipeline without objects (a test stand-in): the height is unknown
            target_pos = jnp.full((n, 3), jnp.nan, jnp.float32)
        metrics = dict(ps.env.metrics, success=success.astype(jnp.float32))
        out = {
            "success": success,
            "done": done,
            "steps_to_done": t_done,
            "outcome": outcome_codes(metrics, target_pos),
            "target_pos": target_pos,
            "sound_id": info["sound_id"],
            "source_pos": info["source_pos"],
            "sound_offset": getattr(ps, "sound_offset", jnp.zeros((n,), jnp.int32)),
        }
        if n_seeds:
            out = by_seed(out)
        return dict(out, frames=frames)

    def rollout(graphdef, params, rest, keys, reset_keys=None):
        carry = init(graphdef, params, rest, keys, reset_keys)
        carry, frames = jax.lax.scan(
            lambda c, t: body(graphdef, params, rest, keys, c, t), carry, jnp.arange(n_steps)
        )
        return finish(carry, frames)

    rollout.init, rollout.body, rollout.finish = init, body, finish
    rollout.n_steps, rollout.record_latents = n_steps, record_latents
    return rollout


class StepwiseRollout:
    """:func:`make_rollout`'s episodes as one jitted control step called from Python.

    The same ``init`` / ``body`` as the scanned rollout (so the same policy, execution rule and
    pipeline), compiled for one control step, and stopped once every episode has ended (checked
    every 16 steps; the remaining frames repeat the last one, as the ended environments are
    frozen). On the CPU, with the physics substeps as a scan (``ObsConfig.unroll_physics=False``)
    it compiles far faster than the scan over control steps around unrolled substeps.

    Call it like the jitted rollout: ``(graphdef, params, rest, keys, reset_keys) -> outputs``.
    """

    def __init__(self, rollout):
        self.rollout = rollout
        self._init = jax.jit(rollout.init, static_argnums=0)
        self._body = jax.jit(rollout.body, static_argnums=0, donate_argnums=4)

    def __call__(self, graphdef, params, rest, keys, reset_keys=None):
        carry = self._init(graphdef, params, rest, keys, reset_keys)
        frames = []
        n_steps = self.rollout.n_steps
        for t in range(n_steps):
            carry, fr = self._body(graphdef, params, rest, keys, carry, jnp.asarray(t, jnp.int32))
            frames.append(fr)
            early = not self.rollout.record_latents  # latents mark each step alive or not
            if early and (t + 1) % 16 == 0 and bool(np.all(jax.device_get(carry[2]))):
                break
        frames += [frames[-1]] * (n_steps - len(frames))
        frames = jax.tree.map(lambda *x: jnp.stack(x), *frames) if frames[0] else {}
        return self.rollout.finish(carry, frames)


def compile_rollout(pipeline, rollout, stepwise: bool | None = None):
    """A reusable compiled form of ``rollout`` (:func:`make_rollout`'s result) for
    :func:`evaluate`'s ``compiled``: a :class:`StepwiseRollout` when ``stepwise`` (None: on the
    CPU when the pipeline runs its physics substeps as a scan), else ``jax.jit``."""
    if stepwise is None:
        stepwise = jax.default_backend() == "cpu" and not getattr(pipeline, "unroll_physics", True)
    if stepwise:
        return StepwiseRollout(rollout)
    return jax.jit(rollout, static_argnums=0)


def evaluate(
    pipeline,
    cfg,
    model_state,
    key: jax.Array,
    n_episodes: int = 100,
    n_steps: int = 700,
    n_video: int = 0,
    policy_step=None,
    compiled=None,
    record_latents: bool = False,
    reset_keys=None,
    on_episodes=None,
    record_trace: bool = False,
) -> EvalResult:
    """Evaluates a policy on ``n_episodes`` environments in parallel.

    Args:
        pipeline: the observation pipeline of the task.
        cfg: policy config (with ``norm_stats``).
        model_state: ``(graphdef, params, rest)`` from ``policies.base.split(model)``.
        key: evaluation key; episode ``i`` starts from ``fold_in(key, i)``.
        n_episodes: parallel episodes (the paper: 100).
        n_steps: control steps per episode (the paper: 700).
        n_video: episodes whose frames are returned for a video.
        policy_step: see :func:`make_rollout`.
        compiled: a ``jax.jit`` of :func:`make_rollout` with the same arguments, to reuse its
            compilation across calls (the trainer's periodic evaluation does).
        reset_keys: (n_episodes,) keys passed to ``pipeline.reset`` instead of
            ``fold_in(fold_in(key, i), 0)`` (e.g. to replay the episodes of a dataset).
        record_latents: see :func:`make_rollout`; the result's ``latents`` then holds
            ``intermediate`` (T, N, D1), ``final`` (T, N, D2), ``replanned`` and ``alive`` (T, N).
        record_trace: see :func:`make_rollout`; the result's ``trace`` then holds the
            :data:`TRACE_KEYS` arrays (N, T, ...).
        on_episodes: optional ``callback(done, total)`` after each compiled call (one call per
            episode on the CPU, one for all elsewhere), for a progress display.

    Returns:
        An :class:`EvalResult`.
    """
    if n_episodes < 1 or n_steps < 1:
        raise ValueError(f"n_episodes and n_steps must be >= 1, got {n_episodes}, {n_steps}")
    graphdef, params, rest = model_state
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n_episodes))
    sequential = jax.default_backend() == "cpu" and n_episodes > 1 and policy_step is None
    fn = compiled or compile_rollout(
        pipeline,
        make_rollout(
            pipeline,
            cfg,
            n_steps,
            1 if (sequential and n_video) else n_video,
            policy_step,
            record_latents,
            record_trace,
        ),
    )
    if not sequential:
        out = jax.device_get(fn(graphdef, params, rest, keys, reset_keys))
        if on_episodes is not None:
            on_episodes(n_episodes, n_episodes)
    else:
        # On the CPU one episode per call is much faster than a vmapped batch (see make_rollout);
        # episode i keeps its own keys, so the results do not depend on the batching.
        outs = []
        for i in range(n_episodes):
            rk = None if reset_keys is None else reset_keys[i : i + 1]
            o = jax.device_get(fn(graphdef, params, rest, keys[i : i + 1], rk))
            if i >= n_video:
                o["frames"] = {k_: v for k_, v in o["frames"].items() if k_ not in VIDEO_KEYS}
            outs.append(o)
            if on_episodes is not None:
                on_episodes(i + 1, n_episodes)
        out = {
            k_: np.concatenate([np.asarray(o[k_]) for o in outs])
            for k_ in (
                "success", "done", "steps_to_done", "outcome", "target_pos", "sound_id",
                "source_pos", "sound_offset",
            )
        }  # fmt: skip
        out["frames"] = {
            k_: np.concatenate([o["frames"][k_] for o in outs if k_ in o["frames"]], axis=1)
            for k_ in outs[0]["frames"]
        }
    return _result(out, n_episodes, n_video, record_latents, record_trace)


def seed_rollout(rollout):
    """``rollout`` (:func:`make_rollout`'s) over a leading seed axis of ``params`` and ``rest``:
    every seed's policy on the same episodes (the keys are shared), all seeds' environments
    stepped as one batch. Jit it with ``graphdef`` static, like the rollout."""

    def fn(graphdef, params, rest, keys, reset_keys=None):
        one = lambda p, r: rollout(graphdef, p, r, keys, reset_keys)
        return jax.vmap(one)(params, rest)

    return fn


def compile_seed_rollout(
    pipeline, cfg, n_steps: int, n_seeds: int, seed_batching: str = vocab.DEFAULT_SEED_BATCHING
):
    """The jitted rollout of ``n_seeds`` seeds on the same episodes for :func:`evaluate_seeds`'
    ``compiled``: ``(graphdef, params, rest, keys) -> outputs (S, N, ...)``, the seeds'
    policies vmapped (:func:`seed_rollout`), one after another (``map``) or vmapped with their
    convolutions as batched matmuls (``matmul``)."""
    vocab.check_choice("seed_batching", seed_batching, vocab.SEED_BATCHING)
    if seed_batching == "map":
        return jax.jit(make_rollout(pipeline, cfg, n_steps, n_seeds=n_seeds), static_argnums=0)
    fn = seed_rollout(make_rollout(pipeline, cfg, n_steps))
    if seed_batching == "matmul":
        from policies.encoders import traced_as_matmuls

        fn = traced_as_matmuls(fn)
    return jax.jit(fn, static_argnums=0)


def evaluate_seeds(
    pipeline,
    cfg,
    model_states,
    key: jax.Array,
    n_episodes: int = 100,
    n_steps: int = 700,
    compiled=None,
    vmapped: bool | None = None,
    on_episodes=None,
    seed_batching: str = vocab.DEFAULT_SEED_BATCHING,
) -> list[EvalResult]:
    """:func:`evaluate` for several seeds of one policy on the same ``n_episodes`` episodes.

    Where the episodes of one seed leave the accelerator idle (100 episodes fill a fraction of a
    GPU), the seeds run as one rollout (:func:`seed_rollout`) of ``n_seeds x n_episodes``
    environments; each seed's result is the one :func:`evaluate` gives it alone (the same keys,
    the same episodes). No video frames are kept.

    Args:
        pipeline, cfg, key, n_episodes, n_steps: as for :func:`evaluate`.
        model_states: ``(graphdef, params, rest)`` whose ``params`` and ``rest`` carry a leading
            seed axis (a multi-seed :class:`~s2a2_jax.train.step.TrainState`'s).
        compiled: the one-rollout form's compiled function to reuse
            (:func:`compile_seed_rollout`); the other form compiles one rollout for all seeds.
        vmapped: run the seeds as one rollout (None: everywhere but on the CPU, where
            :func:`evaluate` runs one episode per call and the seeds run one after another).
        on_episodes: as for :func:`evaluate`, counting the episodes of all seeds.
        seed_batching: how the one rollout batches the seeds' policies (the environments are
            one batch either way): ``vmap`` (:func:`seed_rollout`), ``map`` (one seed's policy
            after another: :func:`make_rollout` with ``n_seeds``) or ``matmul`` (vmapped, the
            convolutions as batched matmuls).

    Returns:
        One :class:`EvalResult` per seed.

    Raises:
        ValueError: no episodes or steps, ``params`` and ``rest`` without one shared seed axis,
            or an unknown ``seed_batching``.
    """
    vocab.check_choice("seed_batching", seed_batching, vocab.SEED_BATCHING)
    if n_episodes < 1 or n_steps < 1:
        raise ValueError(f"n_episodes and n_steps must be >= 1, got {n_episodes}, {n_steps}")
    graphdef, params, rest = model_states
    n_seeds = {int(x.shape[0]) for x in jax.tree.leaves((params, rest))}
    if len(n_seeds) != 1:
        raise ValueError(f"params and rest must share one leading seed axis, got {n_seeds}")
    (n_seeds,) = n_seeds
    if vmapped is None:
        vmapped = jax.default_backend() != "cpu"
    if not vmapped:
        single = compile_rollout(pipeline, make_rollout(pipeline, cfg, n_steps))
        results = []
        for s in range(n_seeds):
            one = jax.tree.map(lambda x, s=s: x[s], (params, rest))
            done = s * n_episodes
            results.append(
                evaluate(
                    pipeline,
                    cfg,
                    (graphdef, *one),
                    key,
                    n_episodes=n_episodes,
                    n_steps=n_steps,
                    compiled=single,
                    on_episodes=None
                    if on_episodes is None
                    else lambda d, _t, done=done: on_episodes(done + d, n_seeds * n_episodes),
                )
            )
        return results
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n_episodes))
    fn = compiled or compile_seed_rollout(pipeline, cfg, n_steps, n_seeds, seed_batching)
    out = jax.device_get(fn(graphdef, params, rest, keys))
    if on_episodes is not None:
        on_episodes(n_seeds * n_episodes, n_seeds * n_episodes)
    return [
        _result(jax.tree.map(lambda x, s=s: x[s], out), n_episodes, 0, False, False)
        for s in range(n_seeds)
    ]


def _result(out: dict, n_episodes: int, n_video: int, record_latents: bool, record_trace: bool):
    """The :class:`EvalResult` of a rollout's host outputs."""
    success = np.asarray(out["success"], bool)
    k = int(success.sum())
    records = [
        {
            "episode": i,
            "success": bool(success[i]),
            "steps": int(out["steps_to_done"][i]),
            "outcome": OUTCOMES[int(out["outcome"][i])],
            "sound_id": int(out["sound_id"][i]),
            "source_pos": [float(v) for v in np.asarray(out["source_pos"][i])],
            "target_pos": (
                None
                if np.isnan(out["target_pos"][i]).any()
                else [float(v) for v in np.asarray(out["target_pos"][i])]
            ),
        }
        for i in range(n_episodes)
    ]
    frames = latents = trace = None
    if record_trace:
        trace = {
            k_: np.swapaxes(np.asarray(out["frames"]["trace_" + k_]), 0, 1) for k_ in TRACE_KEYS
        }
    if n_video:
        frames = {k_: np.swapaxes(np.asarray(out["frames"][k_]), 0, 1) for k_ in VIDEO_KEYS}
        frames["sound_id"] = np.asarray(out["sound_id"])[:n_video]
        frames["sound_offset"] = np.asarray(out["sound_offset"])[:n_video]
    if record_latents:
        latents = {
            "intermediate": np.asarray(out["frames"]["latent_intermediate"]),
            "final": np.asarray(out["frames"]["latent_final"]),
            "replanned": np.asarray(out["frames"]["replanned"]),
            "alive": np.asarray(out["frames"]["alive"]),
        }
    return EvalResult(
        success=success,
        steps_to_done=np.asarray(out["steps_to_done"]),
        success_rate=k / n_episodes,
        ci95=wilson_interval(k, n_episodes),
        records=records,
        frames=frames,
        latents=latents,
        trace=trace,
    )
