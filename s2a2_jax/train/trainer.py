"""The training loop: :class:`Trainer` (and the one-call :func:`train`) trains one policy config
for several seeds at once, data-parallel over all devices, with checkpoints and exact resume
(the loop of ``fit`` is :class:`s2a2_jax.train.loop.FitLoop`).

Conventions:

* Several seeds train at once by vmapping the step over a leading seed axis of the state,
  optimizer state and keys; the batch is sharded over a ``("data",)`` mesh of all devices
  (parameters replicated; XLA inserts the gradient all-reduce).
* Multi-seed batches: by default all seeds see the *same* batch each step (one data stream, one
  host-to-device copy; the seeds differ in initialization and in every random draw of the loss).
  With ``batch_per_seed=True`` the iterator yields arrays with a leading seed axis
  ``(S, B, ...)`` and each seed trains on its own data order.
* ``shard_params=True`` splits the large arrays of the parameters and optimizer state over the
  mesh (FSDP-style, :func:`s2a2_jax.train.mesh.state_shardings`): each device holds
  ``1 / n_devices`` of them, for a policy whose seeds do not fit one device; the steps compute
  the same values as replicated. Checkpoints restore under either layout.
* Step numbers count completed optimizer steps: checkpoint ``N`` holds the state after ``N``
  steps, and "step N" in an error message is the N-th step (1-based).
* Phases (VQ-BeT): ``cfg.phases = ((name, steps), ...)`` run in order, each with a fresh
  optimizer state (``cfg.optimizer_for(name)``), only ``model.trainable(name)`` updated, and
  ``model.loss(batch, key, phase=name)``. The phase is stored with each checkpoint; a resume
  inside or at the end of a phase continues exactly.
* When the config carries ``norm_stats``, the step normalizes the batch on the device.
* Starting a fresh run in a folder that holds checkpoints is refused unless ``resume`` or
  ``overwrite``.
* No host round trip inside the loop except the metrics fetch every ``log_every`` steps (which
  also checks the NaN/Inf marker), checkpoint saves and evaluation.
* Compiled functions are cached per (config, mesh, schedule, seed-count) setup, so a second
  Trainer of the same setup in one process (a resume, a sweep) does not compile again.
* Multi-host: set ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` (or
  run under a cluster manager that ``jax.distributed`` detects and set only the address); the
  Trainer calls ``mesh.init_distributed``, which must come before any other JAX call. Each
  process then feeds its own ``B / n_processes`` slice of the global batch, and only process 0
  writes logs. Checkpoints need a folder all processes share.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from s2a2_jax import vocab
from s2a2_jax.train.loop import FitLoop, TrainResult
from s2a2_jax.train.mesh import (
    batch_sharding,
    init_distributed,
    make_mesh,
    replicated,
    shard_batch,
    state_shardings,
)
from s2a2_jax.train.optim import lr_schedule, make_optimizer, masked_optimizer, optimizer_preset
from s2a2_jax.train.step import (
    TrainState,
    abstract_seed_state,
    check_seed_batching,
    make_multi_seed_step,
    make_train_step,
    phase_bounds,
    phases_of,
    seed_keys,
    unstack_seed,
)

#: Compiled init / optimizer-init / step functions of recent Trainer setups (so a second
#: Trainer of the same config, seeds count, mesh and schedule does not compile again).
_JIT_CACHE: dict = {}
_JIT_CACHE_SIZE = 16


class Trainer(FitLoop):
    """Trains one policy config for several seeds at once, data-parallel over devices.

    Args:
        cfg: a policy config (``create``, ``optimizer``; ``norm_stats`` used when present).
        seeds: integer seeds trained together (vmapped); the paper runs 3.
        run_dir: output folder: ``checkpoints/``, ``metrics.jsonl``, ``tb/seed_<s>/``. None
            writes nothing (no checkpoints, no logs).
        checkpoint_every: save every this many steps (0: only at the end); the end of the run
            is always saved.
        keep_checkpoints: how many of the latest checkpoints to keep.
        log_every: fetch metrics (and check for NaN/Inf) every this many steps.
        eval_every: call ``eval_fn`` every this many steps (0: only at the end, if given).
        eval_fn: ``eval_fn(state, step) -> dict``; ``state`` is the :class:`TrainState` with
            the seed axis (use :meth:`model` or ``step.unstack_seed``); values may be scalars or
            length-S sequences (one per seed). Logged with kind ``"eval"``.
        validator: a :class:`~s2a2_jax.train.validation.Validator` (held-out loss and action
            error): called before the first step of a fresh run and after each step it is due
            at, its results fetched and logged (kind ``"val"``) with the next training metrics.
        norm_stats: normalization statistics to store with the checkpoints (any pytree of
            arrays); default ``cfg.norm_stats.to_dict()`` when the config has them.
        normalize: normalize batches inside the step with ``cfg.norm_stats``; default: when
            the config carries stats.
        batch_per_seed: batches carry a leading seed axis ``(S, B, ...)`` (see module doc).
        devices: devices of the data mesh (default all); the global batch must divide evenly.
        shard_params: split the large arrays of the state over the mesh (see module doc).
        flat_optimizer: run the optimizer on all trainable parameters concatenated into one
            vector (``optax.flatten``): the same updates in a few large kernels instead of a
            few per parameter array (ACT's paper-preset step at batch 64 on an H200: 52.6 ->
            47.1 ms, pipelined 54.3 -> 43.7 ms). Its optimizer state is that vector, so a run
            resumes only with the setting it was saved with (stored in the checkpoint).
        seed_batching: how the seeds of a step are batched, ``vmap``, ``map`` or ``matmul``
            (``step.SEED_BATCHING``; see ``step.make_multi_seed_step``): the same updates to
            float32 rounding, so a run resumes under any. Default ``matmul``
            (``vocab.DEFAULT_SEED_BATCHING``), the fastest measured on a GPU.
        lr_scale: multiplier on the preset's learning rates.
        grad_clip_norm: override of the preset's clip (``-1``: the preset's; None: off).
        phases: override of the config's phases (see ``step.phases_of``).
        progress: show a rich progress bar (process 0 only).
        tensorboard: write TensorBoard event files.
        overwrite: a fresh (not resumed) run deletes checkpoints already in ``run_dir``
            instead of refusing to start.
        extra_meta: JSON fields added to every checkpoint's meta (e.g. ``"frontend"``, the
            record of the features the policy is trained on; ``s2a2_jax.frontend_record``).

    Raises:
        ValueError: repeated or no seeds, a negative interval, or ``log_every`` or
            ``keep_checkpoints`` below 1.
    """

    def __init__(
        self,
        cfg: Any,
        *,
        seeds: Sequence[int] = (0,),
        run_dir: str | Path | None = None,
        checkpoint_every: int = 1000,
        keep_checkpoints: int = 3,
        log_every: int = 50,
        eval_every: int = 0,
        eval_fn: Callable[[TrainState, int], Mapping[str, Any]] | None = None,
        validator: Any = None,
        norm_stats: Any = None,
        normalize: bool | None = None,
        batch_per_seed: bool = False,
        devices: Sequence[jax.Device] | None = None,
        shard_params: bool = False,
        flat_optimizer: bool = False,
        seed_batching: str = vocab.DEFAULT_SEED_BATCHING,
        lr_scale: float = 1.0,
        grad_clip_norm: float | None = -1.0,
        phases: Sequence[Any] | None = None,
        progress: bool = True,
        tensorboard: bool = True,
        overwrite: bool = False,
        extra_meta: Mapping[str, Any] | None = None,
    ):
        seeds = [int(s) for s in seeds]
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds}")
        for name, v in (("checkpoint_every", checkpoint_every), ("eval_every", eval_every)):
            if v < 0:
                raise ValueError(f"{name} must be >= 0, got {v}")
        if log_every < 1 or keep_checkpoints < 1:
            raise ValueError(
                f"log_every and keep_checkpoints must be >= 1, got {log_every}, {keep_checkpoints}"
            )
        init_distributed()
        self.cfg = cfg
        self.seeds = seeds
        self.run_dir = None if run_dir is None else Path(run_dir)
        self.checkpoint_every = checkpoint_every
        self.keep_checkpoints = keep_checkpoints
        self.log_every = log_every
        self.eval_every = eval_every
        self.eval_fn = eval_fn
        self.validator = validator
        if norm_stats is None and getattr(cfg, "norm_stats", None) is not None:
            norm_stats = cfg.norm_stats.to_dict()
        self.norm_stats = norm_stats
        has_stats = getattr(cfg, "norm_stats", None) is not None
        self.normalize = has_stats if normalize is None else bool(normalize)
        self.batch_per_seed = batch_per_seed
        self.mesh = make_mesh(devices)
        self.shard_params = bool(shard_params)
        self.flat_optimizer = bool(flat_optimizer)
        self.seed_batching = check_seed_batching(seed_batching)
        self.lr_scale = lr_scale
        self.grad_clip_norm = grad_clip_norm
        self.progress = progress
        self.tensorboard = tensorboard
        self.overwrite = overwrite
        self.extra_meta = dict(extra_meta or {})
        self._repl = replicated(self.mesh)
        self._batch_sharding = batch_sharding(self.mesh, batch_per_seed)
        abstract = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
        self.graphdef, self._abs_params, self._abs_rest = nnx.split(abstract, nnx.Param, ...)
        self.phases = phases_of(cfg, abstract, phases)
        self.init_keys, self.train_keys = seed_keys(seeds)

    # ---- setup -----------------------------------------------------------------------------

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    def model(self, state: TrainState, seed_index: int = 0) -> nnx.Module:
        """The NNX model of one seed of ``state`` (for evaluation)."""
        one = unstack_seed(state, seed_index) if np.ndim(state.step) else state
        return nnx.merge(self.graphdef, one.params, one.rest)

    def _phase_optimizer(self, phase_index: int) -> Any:
        """The optimizer preset (or the config holding it) of phase ``phase_index``."""
        phase = self.phases[phase_index]
        return phase.optimizer if phase.optimizer is not None else self.cfg

    def _tx(self, phase_index: int, num_steps: int):
        """``(optimizer, lr schedule, start step)`` of phase ``phase_index``."""
        start, end = phase_bounds(self.phases, num_steps)[phase_index]
        opt = self._phase_optimizer(phase_index)
        length = max(end - start, 1)
        tx = make_optimizer(opt, length, lr_scale=self.lr_scale, grad_clip_norm=self.grad_clip_norm)
        if self.flat_optimizer:
            tx = optax.flatten(tx)
        tx = masked_optimizer(tx, self._abs_params, self.phases[phase_index].trainable)
        return tx, lr_schedule(opt, length, self.lr_scale), start

    def _schedule_key(self, phase_index: int, num_steps: int) -> tuple:
        """What a phase's compiled step depends on besides the setup: its start step, and its
        length only where the schedule uses it (``cosine``)."""
        start, end = phase_bounds(self.phases, num_steps)[phase_index]
        opt = optimizer_preset(self._phase_optimizer(phase_index))
        return (phase_index, start, end - start if opt.schedule == "cosine" else None)

    def _cached(self, build: Callable[[], Callable], *parts: Any) -> Callable:
        """``build()``, cached across Trainers of the same setup under the key ``parts``
        (built anew when the setup is unhashable)."""
        key = (
            type(self.cfg),
            self.cfg,
            self.graphdef,
            tuple(self.mesh.devices.flat),
            self.normalize,
            self.batch_per_seed,
            self.shard_params,
            self.flat_optimizer,
            self.seed_batching,
            self.lr_scale,
            self.grad_clip_norm,
            self.phases,
            *parts,
        )
        try:
            hash(key)
        except TypeError:
            return build()
        fn = _JIT_CACHE.get(key)
        if fn is None:
            fn = _JIT_CACHE[key] = build()
            while len(_JIT_CACHE) > _JIT_CACHE_SIZE:
                _JIT_CACHE.pop(next(iter(_JIT_CACHE)))
        return fn

    def init(self) -> TrainState:
        """The step-0 state of every seed (seed axis; replicated over the mesh, or split with
        ``shard_params``).

        Single process: each seed's model is created eagerly and the states are stacked (on
        CPU this costs less than compiling the initializer; the values match ``cfg.create``).
        Multi-process: one jitted, vmapped initializer with replicated outputs.
        """
        cfg = self.cfg

        def one(key):
            _, params, rest = nnx.split(cfg.create(key), nnx.Param, ...)
            return TrainState(params, rest, jnp.int32(0), jnp.int32(-1))

        if jax.process_count() == 1:
            states = [one(k) for k in self.init_keys]
            stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
            return jax.device_put(stacked, self._sharding_of(stacked))
        build = lambda: jax.jit(
            jax.vmap(one), out_shardings=self._sharding_of(self._abstract_state())
        )
        return self._cached(build, "init")(self.init_keys)

    def layout(self, num_steps: int = 1, phase_index: int = 0) -> dict[str, Any]:
        """Where the training state lives, from shapes alone (nothing allocated): the abstract
        ``state`` and ``opt_state`` (seed axis first) of phase ``phase_index`` of a
        ``num_steps`` run, their shardings over this Trainer's mesh (``state_sharding``,
        ``opt_sharding``) and the batch's (``batch_sharding``)."""
        state, opt = self._abstract_state(), self._abstract_opt(phase_index, num_steps)
        return {
            "state": state,
            "opt_state": opt,
            "state_sharding": self._sharding_of(state),
            "opt_sharding": self._sharding_of(opt),
            "batch_sharding": self._batch_sharding,
        }

    def _abstract_state(self) -> TrainState:
        return abstract_seed_state(self._abs_params, self._abs_rest, self.n_seeds)

    def _sharding_of(self, tree: Any) -> Any:
        """The sharding of each leaf of ``tree`` (seed axis first): replicated, or split over
        the mesh with ``shard_params``."""
        return state_shardings(self.mesh, tree, shard=self.shard_params)

    def _abstract_opt(self, phase_index: int, num_steps: int) -> Any:
        tx, _, _ = self._tx(phase_index, num_steps)
        return jax.eval_shape(jax.vmap(tx.init), self._abstract_state().params)

    def init_opt(self, state: TrainState, phase_index: int = 0, num_steps: int = 1):
        """Fresh optimizer state (seed axis) for phase ``phase_index`` of a ``num_steps`` run."""

        def build():
            tx, _, _ = self._tx(phase_index, num_steps)
            out = self._sharding_of(self._abstract_opt(phase_index, num_steps))
            return jax.jit(jax.vmap(tx.init), out_shardings=out)

        return self._cached(build, "opt", self._schedule_key(phase_index, num_steps))(state.params)

    def step_fn(self, num_steps: int = 1, phase_index: int = 0) -> Callable:
        """The jitted multi-seed step ``(state, opt_state, batch, keys) -> (state, opt_state,
        metrics)`` of phase ``phase_index`` of a ``num_steps`` run, state and optimizer state
        donated: what :meth:`fit` runs (``.lower`` / ``.compile`` it from :meth:`layout`'s
        abstract shapes)."""

        def build():
            tx, sched, start = self._tx(phase_index, num_steps)
            one = make_train_step(
                self.graphdef,
                tx,
                cfg=self.cfg,
                schedule=sched,
                phase=self.phases[phase_index].name if len(self.phases) > 1 else None,
                phase_start=start,
                normalize=self.normalize,
                jit=False,
            )
            multi = make_multi_seed_step(
                one,
                n_seeds=self.n_seeds,
                per_seed_batch=self.batch_per_seed,
                seed_batching=self.seed_batching,
            )
            state_sh = self._sharding_of(self._abstract_state())
            opt_sh = self._sharding_of(self._abstract_opt(phase_index, num_steps))
            return jax.jit(
                multi,
                donate_argnums=(0, 1),
                in_shardings=(state_sh, opt_sh, self._batch_sharding, self._repl),
                out_shardings=(state_sh, opt_sh, self._repl),
            )

        schedule = self._schedule_key(phase_index, num_steps)
        return self._cached(build, "step", schedule, self.n_seeds == 1)

    def device_batch(self, batch: Mapping[str, Any]) -> Any:
        """A host batch sharded over the data mesh as this Trainer's step expects it.

        Raises:
            ValueError: a leaf without the seed axis (``batch_per_seed``), or a global batch
                size that does not divide by the number of devices.
        """
        return shard_batch(
            batch, self._batch_sharding, n_seeds=self.n_seeds, per_seed=self.batch_per_seed
        )


def train(
    cfg: Any,
    batches: Iterable[Mapping[str, Any]],
    num_steps: int,
    *,
    resume: bool = False,
    **trainer_kwargs,
) -> TrainResult:
    """``Trainer(cfg, **trainer_kwargs).fit(batches, num_steps, resume)`` (see :class:`Trainer`)."""
    return Trainer(cfg, **trainer_kwargs).fit(batches, num_steps, resume=resume)
