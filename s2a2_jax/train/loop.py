"""The loop of :meth:`Trainer.fit <s2a2_jax.train.trainer.Trainer.fit>`: its state
(:class:`LoopState`), its result (:class:`TrainResult`) and :class:`FitLoop`, the part of the
Trainer that runs it (phases, metrics fetches, validation, evaluation, checkpoint saves and
resume).

:class:`FitLoop` is a base class of :class:`~s2a2_jax.train.trainer.Trainer` and uses what the
Trainer builds: its settings (``cfg``, ``seeds``, ``run_dir``, ``phases``, intervals, hooks),
its compiled functions (``init``, ``init_opt``, ``step_fn``), ``device_batch`` and the abstract
state and shardings a checkpoint restores into. The conventions are in the Trainer's module.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from s2a2_jax.train import checkpoint as ckpt_lib
from s2a2_jax.train.configio import config_to_dict
from s2a2_jax.train.metrics import MetricsLogger, progress_bar
from s2a2_jax.train.step import TrainState, phase_bounds, raise_if_nonfinite
from s2a2_jax.train.stream import batch_stream, loader_position


class TrainResult(NamedTuple):
    """What :meth:`Trainer.fit` returns.

    Attributes:
        state: final :class:`TrainState` with a leading seed axis.
        opt_state: final optimizer state (seed axis).
        step: optimizer steps completed.
        metrics: the last fetched training metrics ``{name: (S,) numpy}``.
        evals: ``[(step, eval_fn result), ...]``.
        checkpoints: steps saved by this call.
    """

    state: TrainState
    opt_state: Any
    step: int
    metrics: dict
    evals: list
    checkpoints: list


@dataclasses.dataclass
class LoopState:
    """Everything one :meth:`~s2a2_jax.train.trainer.Trainer.fit` call's loop reads and updates.

    Attributes:
        num_steps: total optimizer steps of the run.
        bounds: ``[(start, end), ...]`` global step range of each phase.
        batches: the batches as given to ``fit`` (asked for its loader position).
        stream: the endless batch stream, positioned at the start step.
        mgr: the checkpoint manager, or None (no ``run_dir``).
        logger: the metrics logger, or None.
        progress: the progress bar; ``task`` its task id.
        state, opt_state: the current train and optimizer state (seed axis).
        step: optimizer steps completed; ``consumed``: batches taken from the stream so far
            (counted from the run's start, resumed part included).
        phase: index of the current phase; ``step_fn`` its compiled step.
        last_ckpt: step of the latest checkpoint on disk, or None.
        saved, evals: checkpoint steps saved and ``(step, eval result)`` of this call.
        pending: device metrics of the steps since the last fetch; ``n_log`` their count,
            ``t_log`` when the last fetch ended; ``t_start`` when the loop started.
        last_metrics: the last fetched training metrics.
    """

    num_steps: int
    bounds: list
    batches: Any
    stream: Iterator
    mgr: Any
    logger: MetricsLogger | None
    progress: Any
    state: TrainState
    opt_state: Any
    step: int
    phase: int
    step_fn: Callable
    last_ckpt: int | None
    consumed: int
    task: Any = None
    saved: list = dataclasses.field(default_factory=list)
    evals: list = dataclasses.field(default_factory=list)
    pending: list = dataclasses.field(default_factory=list)
    n_log: int = 0
    t_log: float = dataclasses.field(default_factory=time.perf_counter)
    t_start: float = dataclasses.field(default_factory=time.perf_counter)
    last_metrics: dict = dataclasses.field(default_factory=dict)


class FitLoop:
    """:meth:`fit` and what it calls; a base class of the Trainer (see the module doc)."""

    # ---- checkpoints -----------------------------------------------------------------------

    def _save(self, run: LoopState, data_position: Any) -> None:
        """Saves the loop's current state as checkpoint ``run.step``."""
        meta = {
            "config": config_to_dict(self.cfg),
            "phase": int(run.phase),
            "phase_names": [p.name for p in self.phases],
            "num_steps": int(run.num_steps),
            "seeds": self.seeds,
            "rng_keys": np.asarray(jax.random.key_data(self.train_keys)).tolist(),
            "data_position": data_position,
            "batch_per_seed": self.batch_per_seed,
            "lr_scale": self.lr_scale,
            "flat_optimizer": self.flat_optimizer,
            **self.extra_meta,
        }
        ckpt_lib.save_checkpoint(
            run.mgr,
            run.step,
            state=run.state,
            opt_state=run.opt_state,
            norm_stats=self.norm_stats,
            meta=meta,
        )
        run.saved.append(run.step)
        run.last_ckpt = run.step

    def _restore(self, mgr, step: int, num_steps: int) -> tuple[TrainState, Any, dict]:
        """``(state, opt_state, meta)`` of checkpoint ``step``, checked against this run.

        Raises:
            ValueError: another format, other seeds, another policy config or another
                ``flat_optimizer`` setting.
        """
        meta = ckpt_lib.read_meta(mgr, step)
        ckpt_lib.check_resumable(
            meta,
            f"{mgr.directory}/{step}",
            seeds=self.seeds,
            config=config_to_dict(self.cfg),
            num_steps=num_steps,
        )
        saved_flat = bool(meta.get("flat_optimizer", False))
        if saved_flat != self.flat_optimizer:
            form = {True: "one flattened vector", False: "one array per parameter"}
            raise ckpt_lib.NotResumableError(
                f"checkpoint at {mgr.directory}/{step} holds its optimizer state as "
                f"{form[saved_flat]} (flat_optimizer={saved_flat}); this run has "
                f"flat_optimizer={self.flat_optimizer}: resume with the checkpoint's setting"
            )
        phase = int(meta.get("phase", 0))
        abstract_state = self._abstract_state()
        abstract_opt = self._abstract_opt(phase, num_steps)
        state, opt_state = ckpt_lib.restore_train_state(
            mgr,
            step,
            abstract_state=abstract_state,
            abstract_opt=abstract_opt,
            sharding=lambda shape: self._sharding_of(jax.ShapeDtypeStruct(shape, jnp.float32)),
        )
        return state, opt_state, meta

    def _open_checkpoints(self, resume: bool):
        """The run's checkpoint manager (None without ``run_dir``); a fresh run with
        ``overwrite`` first deletes the old checkpoints."""
        if self.run_dir is None:
            return None
        ckpt_dir = self.run_dir / "checkpoints"
        if self.overwrite and not resume and ckpt_dir.exists() and jax.process_index() == 0:
            shutil.rmtree(ckpt_dir)
        return ckpt_lib.checkpoint_manager(ckpt_dir, keep=self.keep_checkpoints)

    # ---- the loop --------------------------------------------------------------------------

    def fit(
        self, batches: Iterable[Mapping[str, Any]], num_steps: int, resume: bool = False
    ) -> TrainResult:
        """Trains until ``num_steps`` optimizer steps are done.

        Args:
            batches: batch dicts of host arrays (``{"obs": {...}, "actions",
                "action_is_pad"}``, leading axis B, or ``(S, B, ...)`` with batch_per_seed),
                given as a callable ``start_step -> iterator``, a restorable iterable
                (``state_dict`` / ``load_state_dict``) or any iterable: see
                :mod:`s2a2_jax.train.stream` for how each resumes.
            num_steps: total optimizer steps of the run (all phases).
            resume: continue from the latest checkpoint in ``run_dir`` if there is one.

        Returns:
            A :class:`TrainResult`.

        Raises:
            NonFiniteLossError: a loss or gradient norm became NaN/Inf (names the step; the
                checkpoints written before it are intact and loadable).
            ValueError: ``num_steps < 1``; a fresh run over existing checkpoints; a checkpoint
                of another run; bad batches.
        """
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        mgr = self._open_checkpoints(resume)
        try:
            if mgr is not None and mgr.latest_step() is not None and not resume:
                raise ValueError(
                    f"{mgr.directory} already holds checkpoints (steps {list(mgr.all_steps())}); "
                    "pass resume=True to continue that run, overwrite=True to replace it, or "
                    "use a new run directory"
                )
            start, phase, position = 0, 0, None
            if resume and mgr is not None and mgr.latest_step() is not None:
                # A damaged latest checkpoint falls back to the newest intact one (a warning).
                start, (state, opt_state, meta) = ckpt_lib.resume_newest_intact(
                    mgr, lambda s: self._restore(mgr, s, num_steps)
                )
                phase, position = int(meta.get("phase", 0)), meta.get("data_position")
            else:
                state = self.init()
                opt_state = self.init_opt(state, 0, num_steps)
            logger = None
            if self.run_dir is not None:
                logger = MetricsLogger(
                    self.run_dir,
                    self.seeds,
                    self.tensorboard,
                    resume_step=start if resume else None,
                )
            stream = batch_stream(batches, start, position)
            try:
                run = LoopState(
                    num_steps=num_steps,
                    bounds=phase_bounds(self.phases, num_steps),
                    batches=batches,
                    stream=stream,
                    mgr=mgr,
                    logger=logger,
                    progress=progress_bar(self.progress and jax.process_index() == 0),
                    state=state,
                    opt_state=opt_state,
                    step=start,
                    phase=phase,
                    step_fn=self.step_fn(num_steps, phase),
                    last_ckpt=mgr.latest_step() if mgr is not None else None,
                    consumed=start,
                )
                return self._loop(run)
            finally:
                stream.close()
                if logger is not None:
                    logger.close()
        finally:
            if mgr is not None:
                mgr.wait_until_finished()
                mgr.close()

    def _loop(self, run: LoopState) -> TrainResult:
        """Steps ``run`` to ``run.num_steps``: phases, logging, evaluation, checkpoints."""
        with run.progress:
            run.task = run.progress.add_task(
                self.phases[run.phase].name, total=run.num_steps, completed=run.step, info=""
            )
            has_next = run.step < run.num_steps
            if self.validator is not None and run.step == 0 and has_next:
                self.validator(run.state, 0, self.phases[0].name, len(self.phases) > 1)
            next_batch = self.device_batch(next(run.stream)) if has_next else None
            while run.step < run.num_steps:
                if run.step >= run.bounds[run.phase][1]:
                    self._next_phase(run)
                run.state, run.opt_state, metrics = run.step_fn(
                    run.state, run.opt_state, next_batch, self.train_keys
                )
                run.step += 1
                run.consumed += 1
                run.pending.append(metrics)
                run.n_log += 1
                step, last = run.step, run.step == run.num_steps
                if self.validator is not None and self.validator.due(step, last):
                    phase = self.phases[run.phase].name
                    self.validator(run.state, step, phase, len(self.phases) > 1)
                due = self.checkpoint_every and step % self.checkpoint_every == 0
                save_now = run.mgr is not None and (due or last)
                # The loader position is taken before the prefetch below draws the next batch.
                position = loader_position(run.batches, run.consumed) if save_now else None
                # Prefetch: the host loads and transfers the next batch while the step runs.
                next_batch = None if last else self.device_batch(next(run.stream))
                if step % self.log_every == 0 or last:
                    m = self._fetch_metrics(run)
                    if m is not None:
                        run.progress.update(run.task, info=f"loss {np.mean(m['loss']):.4g}")
                run.progress.update(run.task, advance=1)
                if self.eval_every and step % self.eval_every == 0 and not last:
                    self._fetch_metrics(run)
                    self._evaluate(run)
                if save_now:
                    self._fetch_metrics(run)
                    self._check_finite(run)
                    self._save(run, position)
            self._fetch_metrics(run)
            self._check_finite(run)
            if self.eval_fn is not None and (not run.evals or run.evals[-1][0] != run.step):
                self._evaluate(run)
        return TrainResult(
            run.state, run.opt_state, run.step, run.last_metrics, run.evals, run.saved
        )

    def _next_phase(self, run: LoopState) -> None:
        """Moves ``run`` into the phase its step has reached, with a fresh optimizer state."""
        self._fetch_metrics(run)
        while run.step >= run.bounds[run.phase][1]:
            run.phase += 1
        run.opt_state = self.init_opt(run.state, run.phase, run.num_steps)
        run.step_fn = self.step_fn(run.num_steps, run.phase)
        run.progress.update(run.task, description=self.phases[run.phase].name)

    def _check_finite(self, run: LoopState) -> None:
        directory = run.mgr.directory if run.mgr is not None else None
        raise_if_nonfinite(run.state.nonfinite_step, self.seeds, run.last_ckpt, directory)

    def _fetch_metrics(self, run: LoopState) -> dict | None:
        """Fetches the pending step metrics, checks for NaN/Inf and logs their mean (the
        learning rate of the last step). Returns the metrics, or None when none are pending."""
        if not run.pending:
            return None
        host = jax.device_get(run.pending)
        self._check_finite(run)
        dt = time.perf_counter() - run.t_log
        metrics = {k: np.mean([m[k] for m in host], axis=0) for k in host[-1]}
        if "lr" in host[-1]:
            metrics["lr"] = np.asarray(host[-1]["lr"])
        if run.logger is not None:
            timing = {
                "steps_per_s": run.n_log / max(dt, 1e-9),
                "elapsed_s": time.perf_counter() - run.t_start,
                # Wall-clock, to line the log up with outside records (GPU utilization samples).
                "time_unix": time.time(),
            }
            run.logger.log("train", run.step, self.phases[run.phase].name, metrics, timing)
        if self.validator is not None:
            self.validator.flush(run.logger)
        run.last_metrics = metrics
        run.pending, run.t_log, run.n_log = [], time.perf_counter(), 0
        return metrics

    def _evaluate(self, run: LoopState) -> None:
        """Runs ``eval_fn`` on the current state, logs and shows its result."""
        if self.eval_fn is None:
            return
        res = dict(self.eval_fn(run.state, run.step))
        run.evals.append((run.step, res))
        if run.logger is not None:
            run.logger.log("eval", run.step, self.phases[run.phase].name, res)
        shown = {
            k: np.round(np.asarray(v, np.float64), 4).tolist()
            for k, v in res.items()
            if np.size(v) <= 8 and np.issubdtype(np.asarray(v).dtype, np.number)
        }
        run.progress.console.log(f"eval @ step {run.step}: {shown}")
