"""The stages behind ``train.py``: collect, train, eval (and all three), analyze, export.

Each stage reads and writes plain folders, so stages can run separately and a killed stage
resumes: the dataset (``<data_dir>/<task>_<size>px``, :mod:`s2a2_jax.data`) and the run folder
(:mod:`s2a2_jax.workspace`). Every stage takes a resolved config
(``s2a2_jax.workspace.resolve_stage``); the stages after training get the run's saved one.
Plots, the video and the summary table are :mod:`s2a2_jax.report`'s.

JAX's persistent compilation cache (:func:`enable_compilation_cache`) keeps compiled programs
between processes, so a second stage or a second run of the same shapes does not recompile.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from s2a2_jax import report, workspace
from s2a2_jax.config import RunConfig

#: Environment variable naming the compilation cache folder ("off", "0" or "" disables it).
CACHE_ENV = "S2A2_COMPILATION_CACHE"


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/s2a2_jax/jax``, else ``~/.cache/s2a2_jax/jax``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "s2a2_jax" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turns on JAX's persistent compilation cache; call it before anything compiles.

    Args:
        path: the cache folder; default ``$S2A2_COMPILATION_CACHE`` if set, else
            :func:`default_cache_dir`. ``"off"``, ``"0"`` or ``""`` leave the cache off.

    Returns:
        The folder in use, or None when the cache stays off.
    """
    import jax

    if path is None:
        path = os.environ.get(CACHE_ENV, str(default_cache_dir()))
    if str(path).strip().lower() in ("", "0", "off", "false", "no"):
        return None
    folder = Path(path).expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # JAX's default threshold (1 s) skips most CPU compiles; cache everything but the trivial.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


class CompileStats:
    """Totals of XLA compilation while used as a context manager (``jax.monitoring`` events).

    Attributes:
        compile_seconds: time in the backend compile step (a cache hit counts its read).
        compiles: programs that went through it.
        cache_hits: programs read from the persistent compilation cache.
        saved_seconds: compile time the cache hits saved (as the cache recorded it).
    """

    _COMPILE = "/jax/core/compile/backend_compile_duration"
    _SAVED = "/jax/compilation_cache/compile_time_saved_sec"
    _HIT = "/jax/compilation_cache/cache_hits"

    def __init__(self):
        self.compile_seconds = 0.0
        self.compiles = 0
        self.cache_hits = 0
        self.saved_seconds = 0.0

    def _on_duration(self, event: str, seconds: float, **_):
        if event == self._COMPILE:
            self.compile_seconds += seconds
            self.compiles += 1
        elif event == self._SAVED:
            self.saved_seconds += seconds

    def _on_event(self, event: str, **_):
        if event == self._HIT:
            self.cache_hits += 1

    def __enter__(self) -> CompileStats:
        import jax

        jax.monitoring.register_event_duration_secs_listener(self._on_duration)
        jax.monitoring.register_event_listener(self._on_event)
        return self

    def __exit__(self, *exc) -> None:
        import jax

        jax.monitoring.unregister_event_duration_listener(self._on_duration)
        jax.monitoring.unregister_event_listener(self._on_event)

    def as_dict(self) -> dict[str, float]:
        return {
            "compile_seconds": self.compile_seconds,
            "compiles": self.compiles,
            "cache_hits": self.cache_hits,
            "saved_seconds": self.saved_seconds,
        }


# ---------------------------------------------------------------------------------- collect


def stage_collect(cfg: RunConfig) -> Path:
    """Collects (or completes) the task's dataset; returns its folder."""
    import json

    from s2a2_jax import collect

    root = workspace.dataset_root(cfg)
    meta_path = root / "dataset.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        have = len(meta.get("episodes", []))
        if meta.get("complete") and have >= cfg.episodes:
            workspace.console().print(
                f"[green]dataset[/] {root}: {have} episodes already collected"
            )
            return root
    if cfg.audio != workspace.default_audio():
        raise ValueError(
            "collection records the default arrays, room and front-end; --audio.* flags other "
            "than the defaults reach evaluation only (collect with the defaults)"
        )
    t0 = time.perf_counter()
    collect.collect(
        cfg.task,
        cfg.episodes,
        cfg.seed,
        root,
        image_size=cfg.image_size,
        episode_steps=cfg.episode_steps,
        batch=cfg.collect_batch,
        audio_rate_hz=cfg.audio_rate_hz,
        env_overrides=cfg.env_overrides,
    )
    meta = json.loads(meta_path.read_text())
    dt = time.perf_counter() - t0
    steps = sum(e["length"] for e in meta["episodes"])
    size = sum(e.get("bytes", 0) for e in meta["episodes"])
    workspace.console().print(
        f"[green]collected[/] {len(meta['episodes'])} demonstrations ({meta['n_failed']} failed "
        f"attempts dropped), {steps} steps in {dt:.1f} s, {size / 1e6:.1f} MB -> {root}"
    )
    return root


# ---------------------------------------------------------------------------------- train


class _Evaluator:
    """Compiles the evaluation rollout once and reuses it at every ``--eval-every``."""

    def __init__(self, cfg: RunConfig, pcfg, pipeline, n_video: int = 0):
        self.cfg, self.pcfg, self.pipeline, self.n_video = cfg, pcfg, pipeline, n_video
        self._fn = None

    def __call__(self, model, key):
        import jax

        from policies import base as pbase
        from s2a2_jax import evaluate as ev

        gd, params, rest = pbase.split(model)
        if self._fn is None:
            self._fn = jax.jit(
                ev.make_rollout(self.pipeline, self.pcfg, self.cfg.episode_steps, self.n_video),
                static_argnums=0,
            )
        return ev.evaluate(
            self.pipeline,
            self.pcfg,
            (gd, params, rest),
            key,
            n_episodes=self.cfg.eval_episodes,
            n_steps=self.cfg.episode_steps,
            n_video=self.n_video,
            compiled=self._fn,
        )


def stage_train(cfg: RunConfig):
    """Trains ``n_seeds`` seeds of the policy on the dataset; returns the TrainResult (None when
    the run already holds a finished checkpoint)."""
    import jax

    from s2a2_jax import data
    from s2a2_jax.train import Trainer

    out = workspace.run_dir(cfg)
    if not cfg.resume and not cfg.overwrite:
        done = workspace.latest_step(workspace.checkpoint_dir(cfg))
        if done is not None and done >= cfg.steps:
            workspace.console().print(
                f"[yellow]train[/] {out} already holds a checkpoint at step {done} >= --steps "
                f"{cfg.steps}: keeping it (--overwrite retrains, --resume --steps N continues)"
            )
            return None
        if done is not None:
            raise ValueError(
                f"{workspace.checkpoint_dir(cfg)} holds an unfinished run (step {done} of "
                f"{cfg.steps}): pass --resume to continue it or --overwrite to start again"
            )
    ds = data.Dataset(workspace.dataset_root(cfg), task=cfg.task, image_size=cfg.image_size)
    pcfg = cfg.policy_config(ds.stats)
    seeds = list(range(cfg.seed, cfg.seed + cfg.n_seeds))
    sampler = data.Sampler(
        ds,
        pcfg.obs_keys,
        cfg.batch_size,
        pcfg.n_obs_steps,
        pcfg.horizon,
        seed=cfg.seed,
        exec_start=pcfg.exec_start,
    )
    workspace.save_run_config(cfg)
    eval_fn = None
    if cfg.eval_every:
        evaluator = _Evaluator(cfg, pcfg, workspace.make_pipeline(cfg))

        def eval_fn(state, step):
            rates, lows, highs = [], [], []
            for i in range(len(seeds)):
                res = evaluator(tr.model(state, i), jax.random.key(10_000 + cfg.seed))
                rates.append(res.success_rate)
                lows.append(res.ci95[0])
                highs.append(res.ci95[1])
            return {"success_rate": rates, "ci_low": lows, "ci_high": highs}

    tr = Trainer(
        pcfg,
        seeds=seeds,
        run_dir=out,
        checkpoint_every=cfg.checkpoint_every,
        keep_checkpoints=cfg.keep_checkpoints,
        log_every=cfg.log_every,
        eval_every=cfg.eval_every,
        eval_fn=eval_fn,
        lr_scale=cfg.lr_scale,
        overwrite=cfg.overwrite,
    )
    workspace.console().print(
        f"[bold]train[/] {cfg.policy} ({cfg.policy_preset}) / {cfg.condition} on {cfg.task}: "
        f"{len(ds)} demos, {sampler.n_steps} steps, batch {cfg.batch_size}, {cfg.steps} steps, "
        f"seeds {seeds}, devices {jax.device_count()}"
    )
    t0 = time.perf_counter()
    result = tr.fit(sampler.iterate, cfg.steps, resume=cfg.resume)
    workspace.console().print(
        f"[green]trained[/] {result.step} steps in {time.perf_counter() - t0:.1f} s"
    )
    return result


# ---------------------------------------------------------------------------------- eval


def stage_eval(cfg: RunConfig) -> dict:
    """Evaluates every seed of the run's latest checkpoint; writes eval.json, a video, plots."""
    import jax

    out = workspace.run_dir(cfg)
    trained = workspace.load_trained(cfg)
    n_video = min(cfg.video_episodes, cfg.eval_episodes)
    evaluator = _Evaluator(cfg, trained.policy_config, workspace.make_pipeline(cfg), n_video)
    results = []
    t0 = time.perf_counter()
    for i in range(trained.n_seeds):
        res = evaluator(trained.model(i), jax.random.key(20_000 + cfg.seed))
        results.append(res)
        workspace.console().print(f"seed {i}: {res.summary()}")
    dt = time.perf_counter() - t0
    rates = np.array([r.success_rate for r in results])
    summary = {
        "task": cfg.task,
        "policy": cfg.policy,
        "condition": cfg.condition,
        "image_size": cfg.image_size,
        "checkpoint_step": int(trained.checkpoint.step),
        "episodes_per_seed": cfg.eval_episodes,
        "success_rate_per_seed": rates.tolist(),
        "ci95_per_seed": [list(r.ci95) for r in results],
        "success_rate_mean": float(rates.mean()),
        "success_rate_std": float(rates.std()),
        "eval_seconds": dt,
        "episodes": [r.records for r in results],
    }
    workspace.write_json(out / "eval.json", summary)
    if results and results[0].frames is not None:
        report.write_video(out / "eval.gif", results[0].frames)
    report.plot_run(out)
    report.print_summary(workspace.console(), cfg, summary, out)
    return summary


def stage_table(cfg: RunConfig) -> list[dict]:
    """Runs the grid of ``cfg.table`` (each cell: collect if needed, train, evaluate) and writes
    the results table; finished cells (their JSON under ``<results>/cells``) are skipped.

    ``cfg`` stays unresolved: every cell resolves the same flags for its own task and policy
    (``--preset paper`` gives each its paper steps, demonstrations and batch).
    """
    import dataclasses

    from s2a2_jax import table

    settings = cfg.table
    grid = table.Grid(
        tasks=tuple(settings.tasks),
        policies=tuple(settings.policies),
        conditions=tuple(settings.conditions),
    )
    results = Path(settings.results_dir or f"results/table_{cfg.preset or 'quick'}")
    c = workspace.console()
    c.print(
        f"[bold]table[/] {len(grid.cells())} cells ({', '.join(grid.tasks)} x "
        f"{', '.join(grid.policies)} x {', '.join(grid.conditions)}) -> {results}/"
    )
    base = dataclasses.replace(cfg, table=type(settings)())
    cells = table.run_grid(
        base, grid, results, run_cell=lambda cell: run(cell)["eval"], log=c.print
    )
    c.print(f"[green]table[/] {len(cells)} cells in {results}/ (table.md, table.csv, table.png)")
    return cells


def stage_export(cfg: RunConfig) -> Path:
    """Exports seed 0 of the run's latest checkpoint to PyTorch (and ONNX); returns the folder."""
    from s2a2_jax.export import convert

    dest = Path(cfg.export_dir) if cfg.export_dir else workspace.run_dir(cfg) / "export"
    path = convert.export_run(workspace.run_dir(cfg), dest)
    workspace.console().print(f"[green]exported[/] to {dest}")
    return path


# ---------------------------------------------------------------------------------- entry


def run(cfg: RunConfig) -> dict:
    """Runs the stage(s) of ``cfg``; returns what they produced.

    ``cfg`` is resolved first (``workspace.resolve_stage``; a no-op for a config that already
    is), so a stage after training runs the run's saved config.
    """
    import jax

    cfg = workspace.resolve_stage(cfg)
    if cfg.stage == "table":
        return {"table": stage_table(cfg)}
    c = workspace.console()
    dev = jax.devices()[0]
    c.print(
        f"[bold]S2A2-JAX[/] stage={cfg.stage} preset={cfg.preset} task={cfg.task} "
        f"policy={cfg.policy}/{cfg.policy_preset} condition={cfg.condition} "
        f"image={cfg.image_size}px on {jax.device_count()} x {dev.device_kind} ({dev.platform})"
    )
    out: dict = {}
    t0 = time.perf_counter()
    stage_times = {}
    with CompileStats() as comp:
        if cfg.stage in ("collect", "all"):
            t = time.perf_counter()
            out["dataset"] = str(stage_collect(cfg))
            stage_times["collect"] = time.perf_counter() - t
        if cfg.stage in ("train", "all"):
            t = time.perf_counter()
            result = stage_train(cfg)
            out["train_steps"] = result.step if result is not None else cfg.steps
            stage_times["train"] = time.perf_counter() - t
        if cfg.stage in ("eval", "all"):
            t = time.perf_counter()
            out["eval"] = stage_eval(cfg)
            stage_times["eval"] = time.perf_counter() - t
        if cfg.stage == "analyze":
            from s2a2_jax import analyze

            out["analyze"] = analyze.run(cfg)
        if cfg.stage == "export":
            out["export"] = str(stage_export(cfg))
    stage_times["total"] = time.perf_counter() - t0
    out["stage_seconds"] = stage_times
    out["compilation"] = comp.as_dict()
    c.print(
        "stage wall-clock: "
        + ", ".join(f"{k} {v:.1f} s" for k, v in stage_times.items())
        + f"; XLA compiled {comp.compiles} programs in {comp.compile_seconds:.1f} s, "
        f"{comp.cache_hits} read from the compilation cache"
    )
    if cfg.stage in ("train", "eval", "all"):
        workspace.write_json(workspace.run_dir(cfg) / "summary.json", out)
    return out
