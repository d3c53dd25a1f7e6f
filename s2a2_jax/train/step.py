"""The functional train step: one model as a :class:`TrainState`, training phases, the jittable
step of one seed and its multi-seed (vmapped) form, and the seed keys.

Conventions:

* :class:`TrainState` holds one model functionally: ``params`` (every ``nnx.Param``, the only
  thing the optimizer touches), ``rest`` (everything else: frozen BatchNorm ``Buffer``\\ s,
  running ``nnx.BatchStat``\\ s, RNG state), the step counter and a NaN/Inf marker. A
  multi-seed run stacks states along a leading seed axis ``(S, ...)``.
* The key of step ``n`` (0-based) of seed ``s`` is ``fold_in(train_key_s, n)`` with
  ``train_key_s = fold_in(key(s), 1)``; the model is created from ``fold_in(key(s), 0)``
  (:func:`seed_keys`). So a seed trains identically alone or inside a multi-seed run, and a
  resumed run draws the same keys as an uninterrupted one.
* Batches: host or device dicts in the policy layout of ``policies.base``; ``rgb`` may come as
  uint8 (converted to [0, 1] on the device, a quarter of the transfer) and other float arrays
  in any float dtype (cast to float32).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct

from policies.encoders import traced_as_matmuls
from s2a2_jax import vocab


@struct.dataclass
class TrainState:
    """One model, functionally (add a leading seed axis ``(S, ...)`` for a multi-seed run).

    Attributes:
        params: ``nnx.State`` of every ``nnx.Param`` (trained).
        rest: ``nnx.State`` of every other variable (frozen BatchNorm buffers, running
            BatchNorm statistics, RNG state): carried through the loss, never optimized.
        step: int32 (), optimizer steps completed.
        nonfinite_step: int32 (), the first 1-based step whose loss, gradient norm or updated
            parameters were NaN or Inf, or -1 if none so far.
    """

    params: Any
    rest: Any
    step: jax.Array
    nonfinite_step: jax.Array


class NonFiniteLossError(RuntimeError):
    """Raised when a loss, gradient norm or updated parameter became NaN/Inf.

    Attributes:
        step: the 1-based training step whose loss or gradient norm was NaN/Inf.
        seed: the integer seed it happened to (the first such seed).
        last_checkpoint: the step of the last checkpoint written before it, or None.
    """

    def __init__(self, message: str, step: int, seed: int, last_checkpoint: int | None):
        super().__init__(message)
        self.step = step
        self.seed = seed
        self.last_checkpoint = last_checkpoint


def raise_if_nonfinite(
    nonfinite_step: jax.Array,
    seeds: Sequence[int],
    last_checkpoint: int | None,
    checkpoint_dir: Any = None,
) -> None:
    """Raises :class:`NonFiniteLossError` when any seed hit a NaN/Inf (fetches to the host).

    Args:
        nonfinite_step: ``TrainState.nonfinite_step`` with the seed axis, (S,) int32.
        seeds: the S integer seeds, for the message.
        last_checkpoint: step of the last checkpoint written, or None.
        checkpoint_dir: where that checkpoint lies (None: no checkpoints are written).
    """
    bad = np.asarray(jax.device_get(nonfinite_step))
    if not (bad >= 0).any():
        return
    i = int(np.argmin(np.where(bad >= 0, bad, np.iinfo(np.int32).max)))
    where = (
        f"the last good checkpoint is step {last_checkpoint} in {checkpoint_dir}"
        if checkpoint_dir is not None and last_checkpoint is not None
        else "no checkpoint was written before it"
    )
    raise NonFiniteLossError(
        f"loss, gradient or parameters became NaN/Inf at training step {int(bad[i])} (seed "
        f"{seeds[i]}); stopping; {where}",
        step=int(bad[i]),
        seed=seeds[i],
        last_checkpoint=last_checkpoint,
    )


class Phase(NamedTuple):
    """One training phase (VQ-BeT trains its VQ-VAE first, then the policy).

    Attributes:
        name: passed to ``model.loss(batch, key, phase=name)`` when the run has several phases.
        steps: optimizer steps in this phase; the last phase always runs to the end of the run.
        trainable: an NNX filter selecting the ``nnx.Param``\\ s trained in this phase (None =
            all); the others get no update at all (not even weight decay).
        optimizer: the phase's OptimizerPreset (None = the config's ``optimizer``).
    """

    name: str
    steps: int | None = None
    trainable: Any = None
    optimizer: Any = None


def phases_of(cfg: Any, model: Any = None, phases: Sequence[Any] | None = None) -> tuple:
    """The training phases of a policy config, as :class:`Phase` tuples.

    The policy contract (VQ-BeT): ``cfg.phases = ((name, steps), ...)``, the phase's optimizer
    from ``cfg.optimizer_for(name)`` and its trainable parameters from ``model.trainable(name)``
    (an NNX filter). A config without ``phases`` trains in one phase ``"train"`` with
    ``cfg.optimizer``.

    Args:
        cfg: the policy config.
        model: the model (an abstract one from ``nnx.eval_shape`` is enough) for ``trainable``.
        phases: explicit phases overriding the config's (Phase, (name, steps) or dicts).

    Raises:
        ValueError: a phase other than the last has no (or a negative) step count.
    """
    if phases is None:
        phases = getattr(cfg, "phases", None)
    if not phases:
        return (Phase("train", None, None, None),)
    out = []
    for p in phases:
        if isinstance(p, Phase):
            out.append(p)
            continue
        if isinstance(p, Mapping):
            name, steps = p["name"], p.get("steps")
        else:
            name, steps = p[0], p[1]
        trainable = model.trainable(name) if hasattr(model, "trainable") else None
        opt_for = getattr(cfg, "optimizer_for", None)
        optimizer = opt_for(name) if callable(opt_for) else None
        out.append(Phase(str(name), None if steps is None else int(steps), trainable, optimizer))
    for p in out[:-1]:
        if p.steps is None or p.steps < 0:
            raise ValueError(
                f"every phase but the last needs steps >= 0; phase {p.name!r} has steps={p.steps}"
            )
    return tuple(out)


def phase_bounds(phases: Sequence[Phase], num_steps: int) -> list[tuple[int, int]]:
    """``[(start, end), ...]``: the global step range of each phase in a run of ``num_steps``
    (the last phase runs to the end; a phase past the end is empty)."""
    bounds, start = [], 0
    for i, p in enumerate(phases):
        end = num_steps if (p.steps is None or i == len(phases) - 1) else start + p.steps
        end = min(end, num_steps)
        bounds.append((start, max(end, start)))
        start = max(end, start)
    return bounds


def run_steps(phases: Sequence[Phase], last_phase_steps: int) -> int:
    """Optimizer steps of a run whose last phase (the policy) trains ``last_phase_steps``:
    every earlier phase on its own budget first (VQ-BeT: its VQ-VAE steps, then the run's
    ``--steps`` for the policy, as the paper counts them)."""
    return sum(int(p.steps or 0) for p in phases[:-1]) + int(last_phase_steps)


def preprocess_batch(cfg: Any, batch: Mapping[str, Any], normalize: bool) -> dict[str, Any]:
    """Device-side batch preparation (jittable): uint8 ``rgb`` -> float32 in [0, 1], other
    low-precision floats -> float32, then ``policies.base.normalize_batch`` with the config's
    statistics when ``normalize``."""

    def cast(path, x):
        name = getattr(path[-1], "key", None) if path else None
        if x.dtype == jnp.uint8 and name == "rgb":
            return x.astype(jnp.float32) / 255.0
        if jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != jnp.float32:
            return x.astype(jnp.float32)
        return x

    batch = jax.tree_util.tree_map_with_path(cast, dict(batch))
    if normalize:
        from policies.base import normalize_batch

        batch = normalize_batch(cfg, batch)
    return batch


#: ``fold_in`` tag of the step key that draws :func:`add_obs_noise`'s noise (the loss gets the
#: step key itself, so a run without noise draws exactly what it drew before the option).
OBS_NOISE_STREAM = 0x0B5E


def add_obs_noise(cfg: Any, batch: Mapping[str, Any], key: jax.Array) -> dict[str, Any]:
    """``batch`` with Gaussian noise of std ``cfg.obs_noise`` on every vector observation the
    condition uses (``cfg.vector_keys``: the state and the diagnostic conditions' facts), in the
    batch's units (after :func:`preprocess_batch`); images, maps, spectrograms, actions and
    padding masks are untouched. Jittable; returns ``batch`` itself when the std is 0."""
    std = float(getattr(cfg, "obs_noise", 0.0) or 0.0)
    if std == 0.0:
        return batch
    obs = dict(batch["obs"])
    keys = jax.random.split(jax.random.fold_in(key, OBS_NOISE_STREAM), len(cfg.vector_keys))
    for k, name in zip(keys, cfg.vector_keys, strict=True):
        x = obs[name]
        obs[name] = x + jnp.asarray(std, x.dtype) * jax.random.normal(k, x.shape, x.dtype)
    return {**batch, "obs": obs}


def make_train_step(
    graphdef: Any,
    tx: optax.GradientTransformation,
    *,
    cfg: Any = None,
    schedule: optax.Schedule | None = None,
    phase: str | None = None,
    phase_start: int = 0,
    normalize: bool = False,
    jit: bool = True,
) -> Callable:
    """The train step ``(state, opt_state, batch, key) -> (state, opt_state, metrics)``.

    The model is ``nnx.merge(graphdef, state.params, state.rest)``; ``model.loss(batch, key)``
    (``phase=phase`` added when given) returns ``(loss, metrics)``; gradients are taken with
    respect to ``state.params`` only; variables in ``state.rest`` that the loss mutates (running
    BatchNorm statistics) come back updated. A NaN/Inf loss, gradient norm or parameter sets
    ``nonfinite_step`` (the step still runs; the caller stops the run).

    Args:
        graphdef: from ``nnx.split(model, nnx.Param, ...)``.
        tx: the optimizer (``optim.make_optimizer``), initialized on ``state.params``.
        cfg: the policy config; needed when ``normalize`` is True.
        schedule: learning-rate schedule, evaluated at ``state.step - phase_start`` for the
            ``lr`` metric (omit to skip the metric).
        phase: phase name passed to ``model.loss`` (None: not passed).
        phase_start: global step at which this phase's optimizer started.
        normalize: normalize the batch with ``cfg.norm_stats`` inside the step.
            ``cfg.obs_noise`` (when ``cfg`` is given) is added after it (:func:`add_obs_noise`).
        jit: return the function jitted with ``donate_argnums=(0, 1)``; False returns the plain
            function (to compose with ``vmap`` and ``jit`` yourself).

    Returns:
        The step function. ``batch``: ``{"obs": {...}, "actions": (B, horizon, d_action),
        "action_is_pad": (B, horizon)}`` (host or device arrays); ``key``: a PRNG key used as is;
        ``metrics``: dict of float32 scalars (the model's, plus ``loss``, ``grad_norm``, ``lr``).
    """
    loss_kw = {} if phase is None else {"phase": phase}

    def step(state: TrainState, opt_state, batch, key):
        batch = preprocess_batch(cfg, batch, normalize)
        if cfg is not None:
            batch = add_obs_noise(cfg, batch, key)

        def loss_of(params):
            # copy=True: fresh Variables in this trace, so BatchNorm may update its stats.
            model = nnx.merge(graphdef, params, state.rest, copy=True)
            loss, metrics = model.loss(batch, key, **loss_kw)
            _, _, new_rest = nnx.split(model, nnx.Param, ...)
            return loss, (metrics, new_rest)

        (loss, (metrics, new_rest)), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = tx.update(grads, opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        # The updated parameters too: a finite gradient can still overflow them (a huge
        # learning rate), and a checkpoint of them must never be called good.
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & tree_all_finite(params)
        first_bad = jnp.where(
            (state.nonfinite_step < 0) & ~finite, state.step + 1, state.nonfinite_step
        )
        out = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        out["loss"] = jnp.asarray(loss, jnp.float32)
        out["grad_norm"] = grad_norm.astype(jnp.float32)
        if schedule is not None:
            out["lr"] = jnp.asarray(schedule(state.step - phase_start), jnp.float32)
        new_state = TrainState(
            params=params,
            rest=new_rest,
            step=state.step + 1,
            nonfinite_step=first_bad.astype(jnp.int32),
        )
        return new_state, opt_state, out

    return jax.jit(step, donate_argnums=(0, 1)) if jit else step


def tree_all_finite(tree: Any) -> jax.Array:
    """bool (): whether every floating-point leaf of ``tree`` is finite everywhere
    (jittable; integer and key leaves count as finite)."""
    ok = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)
    ]
    return jnp.all(jnp.stack(ok)) if ok else jnp.asarray(True)


#: How the seeds of one training step are batched (``vocab.SEED_BATCHING``).
SEED_BATCHING: tuple[str, ...] = vocab.SEED_BATCHING


def check_seed_batching(seed_batching: str) -> str:
    """``seed_batching`` when it is one of :data:`SEED_BATCHING`.

    Raises:
        ValueError: naming the value and the choices.
    """
    return vocab.check_choice("seed_batching", seed_batching, SEED_BATCHING)


def make_multi_seed_step(
    one: Callable,
    *,
    n_seeds: int,
    per_seed_batch: bool,
    seed_batching: str = vocab.DEFAULT_SEED_BATCHING,
) -> Callable:
    """The step of ``n_seeds`` seeds at once, ``(state, opt_state, batch, train_keys) ->
    (state, opt_state, metrics)``, every argument and result with a leading seed axis ``(S,)``
    (``batch`` only when ``per_seed_batch``; otherwise all seeds share it).

    Each seed's step key is ``fold_in(train_keys[s], state.step[s])``. One seed runs without
    ``vmap`` (plain, not batched, convolutions and matmuls; it agrees with the vmapped form to
    float32 rounding, not bit for bit). Not jitted.

    Args:
        one: the plain one-seed step of :func:`make_train_step` (``jit=False``).
        n_seeds: S.
        per_seed_batch: batches are ``(S, B, ...)`` instead of ``(B, ...)``.
        seed_batching: ``vmap``, ``map`` or ``matmul`` (:data:`SEED_BATCHING`). Under
            ``vmap`` each convolution of a policy with its own kernel per seed is batched by
            XLA as a grouped convolution (``feature_group_count = S``), which some GPU
            libraries run far slower than S plain ones; ``map`` steps the seeds one after
            another with plain convolutions, at the cost of the parallelism across seeds of
            the matmuls and elementwise work; ``matmul`` keeps the ``vmap`` and computes every
            convolution of the policies (2-D and 1-D) as patches times kernel
            (``policies.encoders.convolutions_as_matmuls``): one matmul batched over the
            seeds, for more memory traffic (the patches are k x k copies of the image).

    Raises:
        ValueError: an unknown ``seed_batching``.
    """
    check_seed_batching(seed_batching)
    batch_axis = 0 if per_seed_batch else None

    def multi(state, opt_state, batch, train_keys):
        keys = jax.vmap(jax.random.fold_in)(train_keys, state.step)
        if n_seeds == 1:
            squeeze = lambda t: jax.tree.map(lambda x: x[0], t)
            b = squeeze(batch) if per_seed_batch else batch
            out = one(squeeze(state), squeeze(opt_state), b, keys[0])
            return jax.tree.map(lambda x: x[None], out)
        vmapped = jax.vmap(one, in_axes=(0, 0, batch_axis, 0))
        if seed_batching == "matmul":
            return traced_as_matmuls(vmapped)(state, opt_state, batch, keys)
        if seed_batching == "map":
            if per_seed_batch:
                return jax.lax.map(lambda a: one(*a), (state, opt_state, batch, keys))
            return jax.lax.map(lambda a: one(a[0], a[1], batch, a[2]), (state, opt_state, keys))
        return vmapped(state, opt_state, batch, keys)

    return multi


def init_state(cfg: Any, key: jax.Array) -> tuple[Any, TrainState]:
    """Builds the model from ``key`` and returns ``(graphdef, TrainState at step 0)``."""
    graphdef, params, rest = nnx.split(cfg.create(key), nnx.Param, ...)
    return graphdef, TrainState(params, rest, jnp.int32(0), jnp.int32(-1))


def abstract_seed_state(params: Any, rest: Any, n_seeds: int) -> TrainState:
    """Shapes and dtypes of a step-0 :class:`TrainState` of ``n_seeds`` seeds, from one
    model's (abstract) ``params`` and ``rest``; no computation."""
    add = lambda x: jax.ShapeDtypeStruct((n_seeds, *x.shape), x.dtype)
    scalar = jax.ShapeDtypeStruct((n_seeds,), jnp.int32)
    return TrainState(jax.tree.map(add, params), jax.tree.map(add, rest), scalar, scalar)


def seed_keys(seeds: Sequence[int]) -> tuple[jax.Array, jax.Array]:
    """``(init_keys (S,), train_keys (S,))`` typed PRNG keys of the given integer seeds."""
    base = jnp.stack([jax.random.key(int(s)) for s in seeds])
    fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))
    return fold(base, 0), fold(base, 1)


def unstack_seed(tree: Any, index: int) -> Any:
    """Selects seed ``index`` of a pytree with a leading seed axis."""
    return jax.tree.map(lambda x: x[index], tree)
