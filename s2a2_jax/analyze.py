"""Latent analysis (paper Sec. 4.1.2 and Appendix B): t-SNE of the policy's features.

``python train.py --stage analyze`` evaluates the run's latest checkpoint with latent recording on:
at every inference the policy's intermediate-layer and final-layer features (each averaged over its
sequence axis; the layers per policy are the paper's, implemented by each model's ``latents``
method) are stored with the episode's success, the sounding object's y coordinate and the sound
type. Each set is embedded with t-SNE (2-D, PCA initialization, automatic learning rate, fixed
seed) and drawn three times, coloured by each label, into ``<run>/tsne.png``; the points and labels
go to ``<run>/latents.npz``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def collect_latents(result, max_points: int = 4000, seed: int = 0) -> dict[str, np.ndarray]:
    """Flattens an ``EvalResult`` with latents to points with labels.

    Keeps the steps at which the policy re-planned while its episode was running; subsamples to at
    most ``max_points`` points (evenly at random, fixed seed).
    """
    lat = result.latents
    if lat is None:
        raise ValueError("the evaluation result holds no latents (record_latents=False)")
    keep = lat["replanned"] & lat["alive"]  # (T, N)
    t_idx, e_idx = np.nonzero(keep)
    if len(t_idx) == 0:
        raise ValueError("no inference step was recorded while an episode was running")
    rng = np.random.default_rng(seed)
    if len(t_idx) > max_points:
        sel = np.sort(rng.choice(len(t_idx), max_points, replace=False))
        t_idx, e_idx = t_idx[sel], e_idx[sel]
    success = np.array([r["success"] for r in result.records])
    src_y = np.array([r["source_pos"][1] for r in result.records])
    sound = np.array([r["sound_id"] for r in result.records])
    steps = np.array([r["steps"] for r in result.records])
    return {
        "intermediate": lat["intermediate"][t_idx, e_idx].astype(np.float32),
        "final": lat["final"][t_idx, e_idx].astype(np.float32),
        "success": success[e_idx],
        "progress": t_idx / np.maximum(steps[e_idx], 1),
        "source_y": src_y[e_idx],
        "sound_id": sound[e_idx],
        "episode": e_idx,
        "step": t_idx,
    }


def tsne(x: np.ndarray, seed: int = 0) -> np.ndarray:
    """2-D t-SNE with PCA initialization, automatic learning rate and a fixed seed."""
    from sklearn.manifold import TSNE

    x = np.asarray(x, np.float64)
    if len(x) < 5:
        raise ValueError(f"t-SNE needs at least 5 points, got {len(x)}")
    perplexity = float(min(30.0, max(2.0, (len(x) - 1) / 3)))
    return TSNE(
        n_components=2, init="pca", learning_rate="auto", perplexity=perplexity, random_state=seed
    ).fit_transform(x)


def plot(points: dict[str, np.ndarray], emb: dict[str, np.ndarray], path: Path, title: str) -> Path:
    """Rows: intermediate, final layer; columns: success, source y, sound type."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 8))
    for r, layer in enumerate(("intermediate", "final")):
        e = emb[layer]
        # Success: successful points blue; failed ones blue -> white -> red along the episode.
        ax = axes[r, 0]
        ok = points["success"].astype(bool)
        ax.scatter(e[ok, 0], e[ok, 1], s=4, c="tab:blue", label="success")
        sc = ax.scatter(
            e[~ok, 0],
            e[~ok, 1],
            s=4,
            c=points["progress"][~ok],
            cmap="bwr",
            vmin=0,
            vmax=1,
            label="failure (colour: episode progress)",
        )
        if (~ok).any():
            fig.colorbar(sc, ax=ax, fraction=0.04)
        ax.legend(fontsize=7, loc="best")
        ax.set_title(f"{layer}: success")
        ax = axes[r, 1]
        sc = ax.scatter(e[:, 0], e[:, 1], s=4, c=points["source_y"], cmap="viridis")
        fig.colorbar(sc, ax=ax, fraction=0.04, label="sounding object y (m)")
        ax.set_title(f"{layer}: source position")
        ax = axes[r, 2]
        for sid, col, name in ((0, "tab:orange", "sound A"), (1, "tab:green", "sound B")):
            m = points["sound_id"] == sid
            if m.any():
                ax.scatter(e[m, 0], e[m, 1], s=4, c=col, label=name)
        ax.legend(fontsize=7)
        ax.set_title(f"{layer}: sound type")
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(cfg) -> dict:
    """The ``analyze`` stage: evaluate with latents, t-SNE, plot."""
    import jax

    from s2a2_jax import evaluate as ev
    from s2a2_jax import trainer
    from s2a2_jax.run import _console, make_pipeline, run_dir

    out = run_dir(cfg)
    ckpt = trainer.load_checkpoint(out / "checkpoints")
    pcfg = trainer.config_from_dict(ckpt.config)
    model = trainer.restore_model(ckpt, seed_index=0, cfg=pcfg)
    if not hasattr(model, "latents"):
        raise ValueError(
            f"policy {cfg.policy!r} does not expose latents(obs, key); the analyze stage needs it"
        )
    from policies import base as pbase

    t0 = time.perf_counter()
    res = ev.evaluate(
        make_pipeline(cfg),
        pcfg,
        pbase.split(model),
        jax.random.key(30_000 + cfg.seed),
        n_episodes=cfg.eval_episodes,
        n_steps=cfg.episode_steps,
        record_latents=True,
    )
    pts = collect_latents(res, seed=cfg.seed)
    emb = {k: tsne(pts[k], seed=cfg.seed) for k in ("intermediate", "final")}
    np.savez(out / "latents.npz", **pts, **{f"tsne_{k}": v for k, v in emb.items()})
    png = plot(pts, emb, out / "tsne.png", f"{cfg.task} / {cfg.policy} / {cfg.condition}")
    info = {
        "points": int(len(pts["final"])),
        "success_rate": res.success_rate,
        "seconds": time.perf_counter() - t0,
        "plot": str(png),
    }
    (out / "analyze.json").write_text(json.dumps(info, indent=1))
    _console().print(f"[green]t-SNE[/] of {info['points']} inferences -> {png}")
    return info
