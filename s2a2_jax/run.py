"""The stages behind ``train.py``: collect, train, eval (and all three), analyze, export.

Each stage reads and writes plain folders, so stages can run separately and a killed stage
resumes: ``<data_dir>/<task>_<size>px`` (the dataset, :mod:`s2a2_jax.data`) and
``<out_dir>/<run_name>/`` (``checkpoints/``, ``metrics.jsonl``, ``tb/``, ``eval.json``,
``summary.json``, ``loss.png``, ``success.png``, ``eval.gif``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from s2a2_jax.config import RunConfig


def _console():
    from rich.console import Console

    return Console()


def policy_config(cfg: RunConfig, norm_stats=None):
    """The policy config of a run: its preset and condition at the run's resolution."""
    import policies

    s = cfg.image_size
    pcfg = policies.config(
        cfg.policy,
        preset=cfg.policy_preset,
        condition=cfg.condition,
        image_hw=(s, s),
        map_hw=(s, s),
        spec_hw=(s, s),
    )
    if norm_stats is not None:
        pcfg = pcfg.with_norm_stats(norm_stats)
    return pcfg


def make_pipeline(cfg: RunConfig):
    """The task's environment inside the observation pipeline at the run's resolution."""
    import envs
    from s2a2_jax.pipeline import ObsConfig, Pipeline

    env = envs.make(cfg.task, **cfg.env_overrides)
    return Pipeline(
        env, obs_config=ObsConfig(image_size=cfg.image_size, audio_rate_hz=cfg.audio_rate_hz)
    )


def run_dir(cfg: RunConfig) -> Path:
    return Path(cfg.out_dir) / cfg.name


# ---------------------------------------------------------------------------------- collect


def stage_collect(cfg: RunConfig) -> Path:
    """Collects (or completes) the task's dataset; returns its folder."""
    from s2a2_jax import data

    root = data.dataset_dir(cfg.data_dir, cfg.task, cfg.image_size)
    meta_path = root / "dataset.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        have = len(meta.get("episodes", []))
        if meta.get("complete") and have >= cfg.episodes:
            _console().print(f"[green]dataset[/] {root}: {have} episodes already collected")
            return root
    t0 = time.perf_counter()
    data.collect(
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
    _console().print(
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
    """Trains ``n_seeds`` seeds of the policy on the dataset; returns the TrainResult."""
    import jax

    from s2a2_jax import data, trainer

    out = run_dir(cfg)
    ckpt_dir = out / "checkpoints"
    if not cfg.resume and not cfg.overwrite and ckpt_dir.is_dir():
        done = _latest_step(ckpt_dir)
        if done is not None and done >= cfg.steps:
            _console().print(
                f"[yellow]train[/] {out} already holds a checkpoint at step {done} >= --steps "
                f"{cfg.steps}: keeping it (--overwrite retrains, --resume --steps N continues)"
            )
            return None
        if done is not None:
            raise ValueError(
                f"{ckpt_dir} holds an unfinished run (step {done} of {cfg.steps}): pass --resume "
                "to continue it or --overwrite to start again"
            )
    root = data.dataset_dir(cfg.data_dir, cfg.task, cfg.image_size)
    ds = data.Dataset(root, task=cfg.task, image_size=cfg.image_size)
    pcfg = policy_config(cfg, ds.stats)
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
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "run_config.json", dataclasses.asdict(cfg))
    evaluator = None
    eval_fn = None
    if cfg.eval_every:
        evaluator = _Evaluator(cfg, pcfg, make_pipeline(cfg))

        def eval_fn(state, step):
            rates, lows, highs = [], [], []
            for i in range(len(seeds)):
                res = evaluator(tr.model(state, i), jax.random.key(10_000 + cfg.seed))
                rates.append(res.success_rate)
                lows.append(res.ci95[0])
                highs.append(res.ci95[1])
            return {"success_rate": rates, "ci_low": lows, "ci_high": highs}

    tr = trainer.Trainer(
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
    _console().print(
        f"[bold]train[/] {cfg.policy} ({cfg.policy_preset}) / {cfg.condition} on {cfg.task}: "
        f"{len(ds)} demos, {sampler.n_steps} steps, batch {cfg.batch_size}, {cfg.steps} steps, "
        f"seeds {seeds}, devices {jax.device_count()}"
    )
    t0 = time.perf_counter()
    result = tr.fit(sampler.iterate, cfg.steps, resume=cfg.resume)
    _console().print(f"[green]trained[/] {result.step} steps in {time.perf_counter() - t0:.1f} s")
    return result


# ---------------------------------------------------------------------------------- eval


def _latest_step(ckpt_dir: Path) -> int | None:
    steps = [int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit()]
    return max(steps) if steps else None


def stage_eval(cfg: RunConfig) -> dict:
    """Evaluates every seed of the run's latest checkpoint; writes eval.json, a video, plots."""
    import jax

    from s2a2_jax import trainer

    out = run_dir(cfg)
    ckpt = trainer.load_checkpoint(out / "checkpoints")
    pcfg = trainer.config_from_dict(ckpt.config)
    pipeline = make_pipeline(cfg)
    n_seeds = _n_seeds(ckpt)
    results = []
    t0 = time.perf_counter()
    evaluator = _Evaluator(cfg, pcfg, pipeline, n_video=min(cfg.video_episodes, cfg.eval_episodes))
    for i in range(n_seeds):
        model = trainer.restore_model(ckpt, seed_index=i, cfg=pcfg)
        res = evaluator(model, jax.random.key(20_000 + cfg.seed))
        results.append(res)
        _console().print(f"seed {i}: {res.summary()}")
    dt = time.perf_counter() - t0
    rates = np.array([r.success_rate for r in results])
    summary = {
        "task": cfg.task,
        "policy": cfg.policy,
        "condition": cfg.condition,
        "checkpoint_step": int(ckpt.step),
        "episodes_per_seed": cfg.eval_episodes,
        "success_rate_per_seed": rates.tolist(),
        "ci95_per_seed": [list(r.ci95) for r in results],
        "success_rate_mean": float(rates.mean()),
        "success_rate_std": float(rates.std()),
        "eval_seconds": dt,
        "episodes": [r.records for r in results],
    }
    _write_json(out / "eval.json", summary)
    if results and results[0].frames is not None:
        write_video(out / "eval.gif", results[0].frames)
    plot_run(out)
    _print_summary(cfg, summary, out)
    return summary


def _n_seeds(ckpt) -> int:
    seeds = getattr(ckpt, "seeds", None)
    if seeds is not None:
        return len(seeds)
    return 1


def _print_summary(cfg: RunConfig, summary: dict, out: Path) -> None:
    from rich.table import Table

    t = Table(title=f"S2A2 {cfg.task} / {cfg.policy} / {cfg.condition}")
    for c in ("seed", "success", "95% CI", "episodes"):
        t.add_column(c, justify="right")
    for i, (r, ci) in enumerate(
        zip(summary["success_rate_per_seed"], summary["ci95_per_seed"], strict=True)
    ):
        t.add_row(
            str(cfg.seed + i),
            f"{r * 100:.1f}%",
            f"[{ci[0] * 100:.1f}, {ci[1] * 100:.1f}]%",
            str(summary["episodes_per_seed"]),
        )
    t.add_row(
        "mean",
        f"{summary['success_rate_mean'] * 100:.1f}% ± {summary['success_rate_std'] * 100:.1f}",
        "",
        "",
    )
    c = _console()
    c.print(t)
    c.print(f"outputs in {out}/ (eval.json, loss.png, success.png, eval.gif, tb/)")


# ---------------------------------------------------------------------------------- outputs


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    os.replace(tmp, path)


def read_metrics(out: Path) -> list[dict]:
    p = out / "metrics.jsonl"
    if not p.is_file():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def plot_run(out: Path) -> list[Path]:
    """``loss.png`` (training loss against steps, per seed) and ``success.png`` (evaluation
    success rate against steps, as the paper's Fig. 3) from ``metrics.jsonl`` and eval.json."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read_metrics(out)
    written = []
    train = [r for r in recs if r.get("kind") == "train" and "loss" in r]
    if train:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for s in sorted({r["seed"] for r in train}):
            pts = [(r["step"], r["loss"]) for r in train if r["seed"] == s]
            ax.plot(*zip(*pts, strict=True), label=f"seed {s}")
        ax.set_xlabel("training step")
        ax.set_ylabel("loss")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "loss.png", dpi=120)
        plt.close(fig)
        written.append(out / "loss.png")
    evals = [r for r in recs if r.get("kind") == "eval" and "success_rate" in r]
    final = None
    if (out / "eval.json").is_file():
        final = json.loads((out / "eval.json").read_text())
    if evals or final:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for s in sorted({r["seed"] for r in evals}):
            pts = sorted((r["step"], 100 * r["success_rate"]) for r in evals if r["seed"] == s)
            ax.plot(*zip(*pts, strict=True), marker="o", label=f"seed {s}")
        if final:
            for i, rate in enumerate(final["success_rate_per_seed"]):
                ax.scatter(
                    [final["checkpoint_step"]],
                    [100 * rate],
                    marker="*",
                    s=80,
                    zorder=3,
                    label="final" if i == 0 else None,
                )
        ax.set_xlabel("training step")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "success.png", dpi=120)
        plt.close(fig)
        written.append(out / "success.png")
    return written


def _heat(x: np.ndarray) -> np.ndarray:
    """(H, W) in any range -> (H, W, 3) uint8 with a perceptual colormap."""
    import matplotlib

    x = np.asarray(x, np.float64)
    lo, hi = float(x.min()), float(x.max())
    x = (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)
    return (matplotlib.colormaps["inferno"](x)[..., :3] * 255).astype(np.uint8)


def write_video(path: Path, frames: dict, every: int = 3, scale: int = 2) -> Path:
    """A GIF of evaluation episodes: front camera | side camera | acoustic spatial map (summed
    over arrays, top-down view of the workspace), one row per episode, at 10 frames/s."""
    from PIL import Image

    rgb = np.asarray(frames["rgb"])  # (E, T, 2, H, W, 3)
    smap = np.asarray(frames["spatial_map"])  # (E, T, H, W, N)
    n_ep, n_t = rgb.shape[:2]
    images = []
    for t in range(0, n_t, every):
        rows = []
        for e in range(n_ep):
            # The map's row 0 is the +y edge; flip so +x points up like a top-down view.
            m = _heat(smap[e, t].sum(-1))
            rows.append(np.concatenate([rgb[e, t, 0], rgb[e, t, 1], m], axis=1))
        img = np.concatenate(rows, axis=0)
        if scale > 1:
            img = img.repeat(scale, 0).repeat(scale, 1)
        images.append(Image.fromarray(img))
    tmp = path.with_name(path.name + ".tmp.gif")
    images[0].save(tmp, save_all=True, append_images=images[1:], duration=100, loop=0)
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------- entry


def run(cfg: RunConfig) -> dict:
    """Runs the stage(s) of ``cfg``; returns what they produced."""
    import jax

    c = _console()
    dev = jax.devices()[0]
    c.print(
        f"[bold]S2A2-JAX[/] stage={cfg.stage} preset={cfg.preset} task={cfg.task} "
        f"policy={cfg.policy}/{cfg.policy_preset} condition={cfg.condition} "
        f"image={cfg.image_size}px on {jax.device_count()} x {dev.device_kind} ({dev.platform})"
    )
    out: dict = {}
    t0 = time.perf_counter()
    stage_times = {}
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
        from s2a2_jax.export import convert

        dest = Path(cfg.export_dir) if cfg.export_dir else run_dir(cfg) / "export"
        out["export"] = str(convert.export_run(run_dir(cfg), dest))
        c.print(f"[green]exported[/] to {dest}")
    stage_times["total"] = time.perf_counter() - t0
    out["stage_seconds"] = stage_times
    c.print("stage wall-clock: " + ", ".join(f"{k} {v:.1f} s" for k, v in stage_times.items()))
    if cfg.stage in ("train", "eval", "all"):
        _write_json(run_dir(cfg) / "summary.json", out)
    return out
