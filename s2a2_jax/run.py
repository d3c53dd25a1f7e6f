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

import contextlib
import os
import time
from pathlib import Path

import numpy as np

from s2a2_jax import report, workspace
from s2a2_jax.config import RunConfig
from s2a2_jax.evaluator import CPU_STEPWISE_MAX_STEPS, RunEvaluator, eval_pipeline  # noqa: F401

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

    from envs import expert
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
    if root != workspace.default_dataset_root(cfg):
        # Other arrays, room, front-end or rate: collect the default dataset (physics and
        # cameras run once), then compute this config's features from its source track.
        import dataclasses

        default = dataclasses.replace(
            cfg, audio=workspace.default_audio(), audio_rate_hz=workspace.DEFAULT_AUDIO_RATE_HZ
        )
        stage_collect(default)
        return stage_featurize(cfg)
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
        action_noise=expert.ActionNoise(cfg.action_noise),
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


def stage_featurize(cfg: RunConfig) -> Path:
    """Writes the dataset of the run's ``--audio.*`` settings and ``--audio-rate-hz`` from the
    default dataset's source track (:mod:`s2a2_jax.featurize`: no physics, no cameras);
    returns its folder. Episodes already featurized are kept.

    Raises:
        ValueError: the run asks for the default settings (that dataset is the source).
        DatasetError: the default dataset is missing or incomplete.
    """
    import dataclasses

    from s2a2_jax import featurize

    src, dst = workspace.default_dataset_root(cfg), workspace.dataset_root(cfg)
    if src == dst:
        raise ValueError(
            "--stage featurize computes the features of other audio settings: give --audio.* "
            "flags or an --audio-rate-hz other than the defaults (the default dataset, "
            f"{src}, is the source)"
        )
    config = {"audio": dataclasses.asdict(cfg.audio), "audio_rate_hz": cfg.audio_rate_hz}
    t0 = time.perf_counter()
    featurize.featurize(
        src, dst, workspace.make_pipeline(cfg), config=config, batch=cfg.collect_batch
    )
    workspace.console().print(
        f"[green]featurized[/] {src.name} -> {dst} in {time.perf_counter() - t0:.1f} s"
    )
    return dst


# ---------------------------------------------------------------------------------- train


def run_steps_of(cfg: RunConfig) -> tuple[int, str]:
    """The run's optimizer steps (``--steps`` for the policy, after the budgets of any earlier
    phase: VQ-BeT's VQ-VAE) and their description."""
    from s2a2_jax.train.step import phases_of, run_steps

    phases = phases_of(cfg.policy_config())
    total = run_steps(phases, cfg.steps)
    if len(phases) == 1:
        return total, f"{total} steps"
    parts = [f"{p.name} {p.steps}" for p in phases[:-1]] + [f"{phases[-1].name} {cfg.steps}"]
    return total, f"{total} steps ({' + '.join(parts)})"


def _check_map_channels(ds, pcfg) -> None:
    """The policy takes the spatial map's channels of the run's ``--audio.*`` settings; the
    dataset must hold maps of that many (one per array; 3 for variant E)."""
    if "spatial_map" not in pcfg.obs_keys:
        return
    have = int(ds.stored(0)["spatial_map"].shape[-1])
    if have != int(pcfg.n_map_channels):
        raise ValueError(
            f"{ds.root}: spatial maps of {have} channels, but the run's audio settings give "
            f"{pcfg.n_map_channels} (--audio.n-arrays / --audio.map-variant); collect or "
            "re-featurize (--stage featurize) the dataset for these settings"
        )


def stage_train(cfg: RunConfig):
    """Trains ``n_seeds`` seeds of the policy on the dataset; returns the TrainResult (None when
    the run already holds a finished checkpoint)."""
    import jax

    from s2a2_jax import data, frontend_record, holdout
    from s2a2_jax.train import Trainer

    out = workspace.run_dir(cfg)
    total, steps_text = run_steps_of(cfg)
    if not cfg.resume and not cfg.overwrite:
        done = workspace.latest_step(workspace.checkpoint_dir(cfg))
        if done is not None and done >= total:
            workspace.console().print(
                f"[yellow]train[/] {out} already holds a checkpoint at step {done} >= "
                f"{steps_text}: keeping it (--overwrite retrains, --resume --steps N continues)"
            )
            return None
        if done is not None:
            raise ValueError(
                f"{workspace.checkpoint_dir(cfg)} holds an unfinished run (step {done} of "
                f"{steps_text}): pass --resume to continue it or --overwrite to start again"
            )
    ds = data.Dataset(workspace.dataset_root(cfg), task=cfg.task, image_size=cfg.image_size)
    pcfg = cfg.policy_config(ds.stats)
    _check_map_channels(ds, pcfg)
    seeds = list(range(cfg.seed, cfg.seed + cfg.n_seeds))
    out.mkdir(parents=True, exist_ok=True)
    split, validator = holdout.setup(cfg, ds, pcfg, out)
    from s2a2_jax.data import device_sampler

    where = device_sampler.choose_sampler(cfg.sampler, split.train, pcfg.obs_keys)
    t_load = time.perf_counter()
    # The host sampler decompresses on all cores but two (the training loop, the system).
    extra = {} if where == "device" else {"workers": max(2, min(8, (os.cpu_count() or 2) - 2))}
    sampler = (device_sampler.DeviceSampler if where == "device" else data.Sampler)(
        split.train,
        pcfg.obs_keys,
        cfg.batch_size,
        pcfg.n_obs_steps,
        pcfg.horizon,
        seed=cfg.seed,
        exec_start=pcfg.exec_start,
        # Seeds of a multi-seed run are independent runs: each draws its own batches.
        seeds=seeds if len(seeds) > 1 else None,
        **extra,
    )
    if where == "device":
        workspace.console().print(
            f"[bold]train[/] sampler: the dataset's {sampler.nbytes / 1e9:.2f} GB loaded onto "
            f"{sampler.device} in {time.perf_counter() - t_load:.1f} s"
        )
    workspace.save_run_config(cfg)
    eval_fn = None
    if cfg.eval_every:
        evaluator = RunEvaluator(cfg, pcfg, eval_pipeline(cfg))

        def eval_fn(state, step):
            rates, lows, highs = [], [], []
            # The rollout compiles at the first evaluation only (``RunEvaluator``): the later
            # ones log xla_compiles 0.
            with CompileStats() as comp:
                key = jax.random.key(10_000 + cfg.seed)
                for res in evaluator.seeds(tr.graphdef, state.params, state.rest, key):
                    rates.append(res.success_rate)
                    lows.append(res.ci95[0])
                    highs.append(res.ci95[1])
            return {
                "success_rate": rates,
                "ci_low": lows,
                "ci_high": highs,
                "xla_compiles": comp.compiles,
                "compile_seconds": comp.compile_seconds,
            }

    tr = Trainer(
        pcfg,
        seeds=seeds,
        run_dir=out,
        checkpoint_every=cfg.checkpoint_every,
        keep_checkpoints=cfg.keep_checkpoints,
        log_every=cfg.log_every,
        eval_every=cfg.eval_every,
        eval_fn=eval_fn,
        validator=validator,
        lr_scale=cfg.lr_scale,
        overwrite=cfg.overwrite,
        extra_meta={"frontend": frontend_record.of_dataset(ds.meta)},
        batch_per_seed=len(seeds) > 1,
        shard_params=cfg.shard_params,
        flat_optimizer=cfg.flat_optimizer,
        seed_batching=cfg.seed_batching,
    )
    workspace.console().print(
        f"[bold]train[/] {cfg.policy} ({cfg.policy_preset}) / {cfg.condition} on {cfg.task}: "
        f"{len(split.train)} demos ({len(split.val_positions)} held out), "
        f"{sampler.n_steps} steps, batch {cfg.batch_size}, {steps_text}, {where} sampler, "
        f"seeds {seeds}, devices {jax.device_count()}"
    )
    t0 = time.perf_counter()
    result = tr.fit(sampler.iterate, total, resume=cfg.resume)
    workspace.console().print(
        f"[green]trained[/] {result.step} steps in {time.perf_counter() - t0:.1f} s"
    )
    if validator is not None and validator.history:
        workspace.console().print(holdout.summary(validator))
    report.plot_run(out)
    return result


# ---------------------------------------------------------------------------------- eval


def stage_eval(cfg: RunConfig) -> dict:
    """Evaluates every seed of the run's latest checkpoint; writes eval.json, a video, plots."""
    import jax

    out = workspace.run_dir(cfg)
    trained = workspace.load_trained(cfg)
    n_video = min(cfg.video_episodes, cfg.eval_episodes)
    evaluator = RunEvaluator(cfg, trained.policy_config, eval_pipeline(cfg), n_video)
    results = []
    t0 = time.perf_counter()
    for i in range(trained.n_seeds):
        res = evaluator(trained.model(i), jax.random.key(20_000 + cfg.seed), progress=True)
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
        "execution": workspace.execution(trained.policy_config),
        "episodes_per_seed": cfg.eval_episodes,
        "steps_per_episode": cfg.eval_episode_steps,
        "success_rate_per_seed": rates.tolist(),
        "ci95_per_seed": [list(r.ci95) for r in results],
        "outcomes_per_seed": [r.outcomes for r in results],
        "success_rate_mean": float(rates.mean()),
        "success_rate_std": float(rates.std()),
        "eval_seconds": dt,
        "episodes": [r.records for r in results],
    }
    workspace.write_json(out / "eval.json", summary)
    if results and results[0].frames is not None:
        _eval_media(out, cfg, trained, results[0], evaluator.pipeline)
    report.plot_run(out)
    report.print_summary(workspace.console(), cfg, summary, out)
    return summary


def _eval_media(out: Path, cfg: RunConfig, trained, result, pipeline) -> None:
    """``eval.mp4`` (both cameras, map, spectrogram, outcome; the microphone mix as sound) and,
    in TensorBoard (seed 0's run), the first video episode's map and spectrogram at its
    middle step, the video as a frame grid, and a histogram of the episodes' lengths."""
    from s2a2_jax.train import metrics

    c = workspace.console()
    c.print("writing eval.mp4 (re-rendering the microphone signals) ...")
    report.write_video(out / "eval.mp4", result.frames, result.records, pipeline)
    f, step = result.frames, int(trained.checkpoint.step)
    t_mid = max(0, min(int(result.records[0]["steps"]), f["rgb"].shape[1]) // 2 - 1)
    clip, _ = report.episode_clip(f, 0, result.records[0], None, scale=1)
    metrics.write_media(
        out,
        cfg.seed,
        step,
        images={
            "eval/spatial_map": report.heat(f["spatial_map"][0, t_mid].sum(-1)),
            "eval/spectrogram": report.heat(f["spectrogram"][0, t_mid][::-1]),
        },
        videos={"eval/episode_0": clip},
        histograms={"eval/steps_to_done": result.steps_to_done},
    )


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


def stage_sweep(cfg: RunConfig) -> list[dict]:
    """Runs the sensitivity grid of ``cfg.sweep`` (each point: collect or re-featurize, train,
    evaluate) and draws its figure; finished points (``<results>/cells``) are skipped.

    ``cfg`` stays unresolved, as for :func:`stage_table`: each point resolves the same flags
    with its own audio setting.
    """
    from s2a2_jax import sweep

    results = Path(cfg.sweep.results_dir or f"results/sweep_{cfg.preset or 'quick'}")
    c = workspace.console()
    todo = sweep.points(cfg.sweep)
    c.print(f"[bold]sweep[/] {len(todo)} points ({', '.join(cfg.sweep.axes)}) -> {results}/")
    cells = sweep.run_sweep(cfg, results, run_cell=lambda point: run(point)["eval"], log=c.print)
    c.print(f"[green]sweep[/] {len(cells)} points in {results}/ (sweep.csv, sweep.png)")
    return cells


def stage_export_dataset(cfg: RunConfig) -> Path:
    """Writes the task's dataset as a LeRobotDataset v3.0 folder (``--export-dir``, default
    ``<dataset>_lerobot``; :mod:`s2a2_jax.lerobot_export`); returns it. ``--overwrite``
    replaces an existing export once the new one is complete."""
    from s2a2_jax import lerobot_export

    src = workspace.dataset_root(cfg)
    dest = Path(cfg.export_dir) if cfg.export_dir else src.with_name(src.name + "_lerobot")
    t0 = time.perf_counter()
    lerobot_export.export_dataset(src, dest, overwrite=cfg.overwrite)
    workspace.console().print(
        f"[green]exported[/] {src} as LeRobotDataset v3.0 to {dest} in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return dest


def stage_export(cfg: RunConfig) -> Path:
    """Exports seed 0 of the run's latest checkpoint to PyTorch (and ONNX); returns the folder.

    ``--setup``: the rig's calibration, read first (a missing or invalid file fails naming
    it), checked against the policy and written into the export (``convert.export_model``).

    Raises:
        ValueError: a ``--setup`` that is missing, unreadable or invalid, naming its value.
    """
    from s2a2_jax.export import convert

    setup = None
    if cfg.setup:
        from audio import calibration

        try:
            setup = calibration.load_setup(cfg.setup)
        except (OSError, ValueError) as e:
            raise ValueError(f"--setup {cfg.setup!r}: {e}") from None
    dest = Path(cfg.export_dir) if cfg.export_dir else workspace.run_dir(cfg) / "export"
    path = convert.export_run(workspace.run_dir(cfg), dest, setup=setup)
    rig = f" for the rig {setup.name!r} ({cfg.setup})" if setup is not None else ""
    workspace.console().print(f"[green]exported[/] to {dest}{rig}")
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
    if cfg.stage == "sweep":
        return {"sweep": stage_sweep(cfg)}
    c = workspace.console()
    dev = jax.devices()[0]
    c.print(
        f"[bold]S2A2-JAX[/] stage={cfg.stage} preset={cfg.preset} task={cfg.task} "
        f"policy={cfg.policy}/{cfg.policy_preset} condition={cfg.condition} "
        f"image={cfg.image_size}px on {jax.device_count()} x {dev.device_kind} ({dev.platform})"
    )
    out: dict = {}
    t0 = time.perf_counter()
    stage_times: dict[str, float] = {}
    stage_comp: dict[str, dict] = {}

    @contextlib.contextmanager
    def timed(name):
        """The stage's wall time and its own XLA compilation (inside the run's totals)."""
        t = time.perf_counter()
        with CompileStats() as sc:
            yield
        stage_times[name] = time.perf_counter() - t
        stage_comp[name] = sc.as_dict()

    with CompileStats() as comp:
        if cfg.stage in ("collect", "all"):
            with timed("collect"):
                out["dataset"] = str(stage_collect(cfg))
        if cfg.stage == "featurize":
            with timed("featurize"):
                out["dataset"] = str(stage_featurize(cfg))
        if cfg.stage in ("train", "all"):
            with timed("train"):
                result = stage_train(cfg)
                out["train_steps"] = result.step if result is not None else cfg.steps
        if cfg.stage in ("eval", "all"):
            with timed("eval"):
                out["eval"] = stage_eval(cfg)
        if cfg.stage == "analyze":
            from s2a2_jax import analyze

            out["analyze"] = analyze.run(cfg)
        if cfg.stage == "export":
            out["export"] = str(stage_export(cfg))
        if cfg.stage == "export-dataset":
            out["lerobot"] = str(stage_export_dataset(cfg))
    stage_times["total"] = time.perf_counter() - t0
    out["stage_seconds"] = stage_times
    out["compilation"] = comp.as_dict()
    out["compilation_per_stage"] = stage_comp
    c.print(
        "stage wall-clock: "
        + ", ".join(
            f"{k} {v:.1f} s"
            + (f" (compiling {stage_comp[k]['compile_seconds']:.1f} s)" if k in stage_comp else "")
            for k, v in stage_times.items()
        )
        + f"; XLA compiled {comp.compiles} programs in {comp.compile_seconds:.1f} s, "
        f"{comp.cache_hits} read from the compilation cache"
    )
    if cfg.stage in ("train", "eval", "all"):
        workspace.write_json(workspace.run_dir(cfg) / "summary.json", out)
    return out
