"""Latent analysis (paper Sec. 4.1.2 and Appendix B): t-SNE of the policy's features.

``python train.py --stage analyze`` evaluates the run's latest checkpoint with latent recording on:
at every inference the policy's intermediate-layer and final-layer features (each averaged over its
sequence axis; the layers per policy are the paper's, implemented by each model's ``latents``
method) are stored with the episode's success, the sounding object's y coordinate and the sound
type. Each set is embedded with t-SNE (2-D, PCA initialization, automatic learning rate, fixed
seed) and drawn coloured by each label (success, with failed episodes' points shaded by episode
progress; source y; sound type) into ``<run>/tsne.png`` (the paper's layout: rows labels, columns
layers) and one ``<run>/tsne_<label>.png`` per label; the points, labels and embeddings go to
``<run>/latents.npz``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from s2a2_jax import vocab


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


LABELS = ("success", "source_y", "sound_id")
"""The labels each embedding is coloured by (the paper's Appendix B rows)."""
LAYERS = ("intermediate", "final")


def _draw(ax, fig, e: np.ndarray, points: dict[str, np.ndarray], label: str) -> None:
    """One scatter of the embedding ``e`` (M, 2) coloured by ``label``."""
    if label == "success":
        # Successful points blue; failed ones blue -> white -> red along the episode.
        ok = points["success"].astype(bool)
        ax.scatter(e[ok, 0], e[ok, 1], s=4, c="tab:blue", label="success")
        if (~ok).any():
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
            fig.colorbar(sc, ax=ax, fraction=0.04)
        ax.legend(fontsize=7, loc="best")
    elif label == "source_y":
        sc = ax.scatter(e[:, 0], e[:, 1], s=4, c=points["source_y"], cmap="viridis")
        fig.colorbar(sc, ax=ax, fraction=0.04, label="sounding object y (m)")
    else:
        for sid, col, name in ((0, "tab:orange", "sound A"), (1, "tab:blue", "sound B")):
            m = points["sound_id"] == sid
            if m.any():
                ax.scatter(e[m, 0], e[m, 1], s=4, c=col, label=name)
        ax.legend(fontsize=7)
    ax.set_xticks([])
    ax.set_yticks([])


_TITLES = {"success": "success", "source_y": "source position", "sound_id": "sound type"}


def plot(
    points: dict[str, np.ndarray],
    emb: dict[str, np.ndarray],
    path: Path,
    title: str,
    labels: tuple[str, ...] = LABELS,
) -> Path:
    """The paper's Appendix B layout: rows = labels, columns = intermediate and final layer.

    Sound A is orange and sound B blue, as in the paper's Fig. 4.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for lab in labels:
        vocab.check_choice("label", lab, LABELS)
    fig, axes = plt.subplots(len(labels), 2, figsize=(9, 3.6 * len(labels)), squeeze=False)
    for r, lab in enumerate(labels):
        for c, layer in enumerate(LAYERS):
            _draw(axes[r, c], fig, emb[layer], points, lab)
            axes[r, c].set_title(f"{layer}: {_TITLES[lab]}")
    fig.suptitle(title)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def analyze_result(result, out: Path, title: str, seed: int = 0, max_points: int = 4000) -> dict:
    """t-SNE of an evaluation's latents: writes the points, labels and embeddings to
    ``out/latents.npz``, all labels to ``out/tsne.png`` and one figure per label to
    ``out/tsne_<label>.png``.

    Returns:
        ``{"points", "success_rate", "npz", "plot", "plots"}``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pts = collect_latents(result, max_points=max_points, seed=seed)
    emb = {k: tsne(pts[k], seed=seed) for k in LAYERS}
    npz = out / "latents.npz"
    tmp = out / "latents.tmp.npz"
    np.savez(tmp, **pts, **{f"tsne_{k}": v for k, v in emb.items()})
    tmp.replace(npz)
    png = plot(pts, emb, out / "tsne.png", title)
    per_label = [plot(pts, emb, out / f"tsne_{lab}.png", title, (lab,)) for lab in LABELS]
    return {
        "points": int(len(pts["final"])),
        "success_rate": float(result.success_rate),
        "npz": str(npz),
        "plot": str(png),
        "plots": [str(p) for p in per_label],
    }


def run(cfg) -> dict:
    """The ``analyze`` stage: evaluate seed 0 of a trained run with latents, t-SNE, plot.

    Args:
        cfg: the run's resolved config (``s2a2_jax.workspace.resolve_stage``).

    Returns:
        :func:`analyze_result`'s dict with ``seconds``; also written to ``<run>/analyze.json``.
    """
    import jax

    from policies import base as pbase
    from s2a2_jax import evaluate as ev
    from s2a2_jax import workspace

    out = workspace.run_dir(cfg)
    trained = workspace.load_trained(cfg)
    model = trained.model(0)
    if not hasattr(model, "latents"):
        raise ValueError(
            f"policy {cfg.policy!r} does not expose latents(obs, key); the analyze stage needs it"
        )
    t0 = time.perf_counter()
    res = ev.evaluate(
        workspace.make_pipeline(cfg),
        trained.policy_config,
        pbase.split(model),
        jax.random.key(30_000 + cfg.seed),
        n_episodes=cfg.eval_episodes,
        n_steps=cfg.eval_episode_steps,
        record_latents=True,
    )
    title = f"{cfg.task} / {cfg.policy} / {cfg.condition}"
    info = analyze_result(res, out, title, seed=cfg.seed)
    info["seconds"] = time.perf_counter() - t0
    workspace.write_json(out / "analyze.json", info)
    workspace.console().print(f"[green]t-SNE[/] of {info['points']} inferences -> {info['plot']}")
    return info
