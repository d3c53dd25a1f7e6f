"""What a run shows a reader: the loss and success plots, the evaluation GIF, the summary table.

Everything here reads and writes files of the run folder (see :mod:`s2a2_jax.workspace`):
``metrics.jsonl`` and ``eval.json`` in, ``loss.png``, ``success.png`` and ``eval.gif`` out.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def read_metrics(out: Path) -> list[dict]:
    """The records of ``out/metrics.jsonl`` (an empty list when there is none)."""
    p = Path(out) / "metrics.jsonl"
    if not p.is_file():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def plot_run(out: Path) -> list[Path]:
    """``loss.png`` (training loss against steps, per seed) and ``success.png`` (evaluation
    success rate against steps, as the paper's Fig. 3) from ``metrics.jsonl`` and eval.json.

    Returns:
        The files written (none when there is nothing to plot).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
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


def heat(x: np.ndarray) -> np.ndarray:
    """(H, W) in any range -> (H, W, 3) uint8 with a perceptual colormap (inferno)."""
    import matplotlib

    x = np.asarray(x, np.float64)
    lo, hi = float(x.min()), float(x.max())
    x = (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)
    return (matplotlib.colormaps["inferno"](x)[..., :3] * 255).astype(np.uint8)


def write_video(path: Path, frames: dict, every: int = 3, scale: int = 2) -> Path:
    """A GIF of evaluation episodes: front camera | side camera | acoustic spatial map (summed
    over arrays, top-down view of the workspace), one row per episode, at 10 frames/s.

    Args:
        path: the GIF to write (atomically).
        frames: ``rgb`` (E, T, 2, H, W, 3) uint8 and ``spatial_map`` (E, T, H, W, N).
        every: keep every this many control steps (3: 10 frames/s at 30 Hz).
        scale: integer upscaling of each frame.
    """
    from PIL import Image

    rgb = np.asarray(frames["rgb"])
    smap = np.asarray(frames["spatial_map"])
    n_ep, n_t = rgb.shape[:2]
    images = []
    for t in range(0, n_t, every):
        rows = []
        for e in range(n_ep):
            m = heat(smap[e, t].sum(-1))
            rows.append(np.concatenate([rgb[e, t, 0], rgb[e, t, 1], m], axis=1))
        img = np.concatenate(rows, axis=0)
        if scale > 1:
            img = img.repeat(scale, 0).repeat(scale, 1)
        images.append(Image.fromarray(img))
    tmp = path.with_name(path.name + ".tmp.gif")
    images[0].save(tmp, save_all=True, append_images=images[1:], duration=100, loop=0)
    os.replace(tmp, path)
    return path


def print_summary(console, cfg, summary: dict, out: Path) -> None:
    """Prints the evaluation table (one row per seed and the mean) of ``eval.json``'s dict."""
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
    console.print(t)
    console.print(f"outputs in {out}/ (eval.json, loss.png, success.png, eval.gif, tb/)")
