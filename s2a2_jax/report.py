"""What a run shows a reader: the loss and success plots, the evaluation video (mp4 with
sound), the summary table.

Everything here reads and writes files of the run folder (see :mod:`s2a2_jax.workspace`):
``metrics.jsonl`` and ``eval.json`` in, ``loss.png``, ``success.png`` and ``eval.mp4`` out.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def read_metrics(out: Path) -> list[dict]:
    """The records of ``out/metrics.jsonl`` (an empty list when there is none)."""
    p = Path(out) / "metrics.jsonl"
    if not p.is_file():
        return []
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


#: Prefix of the per-dimension held-out action error keys of ``"val"`` rows.
MAE_PREFIX = "action_mae_"


def loss_figure(recs: list[dict]):
    """The figure of ``loss.png`` from metrics records, or None without training rows.

    Panel 1: training loss (solid) and held-out validation loss (dashed, ``"val"`` rows) per
    seed, against steps, on one log axis. Panel 2, when there are ``"val"`` rows: the
    open-loop action error of every action dimension (mean over seeds; each in the unit its
    name ends with) against steps, log axis.
    """
    import matplotlib.pyplot as plt

    train = [r for r in recs if r.get("kind") == "train" and "loss" in r]
    if not train:
        return None
    val = [r for r in recs if r.get("kind") == "val" and "loss" in r]
    n_panels = 2 if val else 1
    fig, axes = plt.subplots(1, n_panels, figsize=(6 * n_panels, 3.5), squeeze=False)
    ax = axes[0, 0]
    for i, s in enumerate(sorted({r["seed"] for r in train})):
        color = f"C{i % 10}"
        pts = [(r["step"], r["loss"]) for r in train if r["seed"] == s]
        ax.plot(*zip(*pts, strict=True), color=color, label=f"train, seed {s}")
        vpts = sorted((r["step"], r["loss"]) for r in val if r["seed"] == s)
        if vpts:
            ax.plot(*zip(*vpts, strict=True), "--o", color=color, ms=3, label=f"val, seed {s}")
    ax.set_xlabel("training step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if val:
        ax = axes[0, 1]
        dims = [k for k in val[0] if k.startswith(MAE_PREFIX) and k != MAE_PREFIX + "normalized"]
        steps = sorted({r["step"] for r in val})
        for j, k in enumerate(dims):
            mean = [np.mean([r[k] for r in val if r["step"] == t]) for t in steps]
            style = "-" if j < 10 else "--"
            ax.plot(steps, mean, style, color=f"C{j % 10}", label=k[len(MAE_PREFIX) :])
        ax.set_xlabel("training step")
        ax.set_ylabel("held-out open-loop action MAE")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def plot_run(out: Path) -> list[Path]:
    """``loss.png`` (:func:`loss_figure`: training and validation loss, per-dimension held-out
    action error) and ``success.png`` (evaluation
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
    fig = loss_figure(recs)
    if fig is not None:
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
    from s2a2_jax import video

    return video.heat(x)


#: Frames the last frame of an episode is held in the evaluation video (with its outcome).
HOLD_FRAMES = 15


def episode_clip(
    frames: dict, e: int, record: dict | None = None, pipeline=None, scale: int = 2
) -> tuple[np.ndarray, np.ndarray | None]:
    """The frames and the microphone mix of episode ``e`` of a video.

    Args:
        frames: ``EvalResult.frames`` (``evaluate.VIDEO_KEYS`` arrays (E, T, ...), ``sound_id``
            and ``sound_offset`` (E,)).
        e: the episode.
        record: its ``EvalResult.records`` entry (steps, success), for the caption; without it
            the whole rollout is shown, uncaptioned outcome.
        pipeline: the evaluation pipeline, to re-render the microphone signals (None: silent).
        scale: integer upscaling of each frame.

    Returns:
        ``(video (T', H', W', 3) uint8, mix (N,) float32 at pipeline.room.fs or None)``: the
        episode up to its end, its last frame held :data:`HOLD_FRAMES` frames showing the
        outcome.
    """
    from s2a2_jax import mic_audio, video

    n_t = np.asarray(frames["rgb"]).shape[1]
    t_end = max(1, min(n_t, int(record["steps"]) if record else n_t))
    outcome = np.full(t_end, "", dtype=object)
    if record is not None:
        outcome[-1] = "success" if record["success"] else "failure"
    spec = frames.get("spectrogram")
    clip = video.episode_frames(
        frames["rgb"][e, :t_end],
        frames["spatial_map"][e, :t_end],
        None if spec is None else spec[e, :t_end],
        title=f"episode {e}",
        outcome=outcome,
        scale=scale,
    )
    clip = np.concatenate([clip, np.repeat(clip[-1:], HOLD_FRAMES, 0)])
    mix = None
    if pipeline is not None and "source_pos" in frames:
        sig = mic_audio.render_episode(
            pipeline,
            frames["source_pos"][e, :t_end],
            frames["source_active"][e, :t_end],
            int(frames["sound_id"][e]),
            int(frames["sound_offset"][e]),
        )
        n_total = round(len(clip) * pipeline.room.fs / 30)
        mix = np.pad(mic_audio.mix(sig), (0, max(0, n_total - len(sig))))
    return clip, mix


def write_video(
    path: Path, frames: dict, records: list[dict] | None = None, pipeline=None, scale: int = 2
) -> Path:
    """The evaluation video: an H.264 mp4 at 30 frames/s of the video episodes one after the
    other, each frame front camera | side camera | acoustic spatial map (summed over arrays,
    top-down view of the workspace) | Spotforming spectrogram, captioned with the episode,
    the step and, on its held last frame, success or failure; the audio track is the
    microphone mix re-rendered from the episode's acoustic scene (silent without
    ``pipeline``).

    Args:
        path: the mp4 to write (atomically).
        frames: ``EvalResult.frames``.
        records: ``EvalResult.records`` (the first E are the video episodes), for the outcome.
        pipeline: the evaluation pipeline (for the audio), or None.
        scale: integer upscaling of each frame.
    """
    from s2a2_jax import video

    clips, mixes = [], []
    for e in range(np.asarray(frames["rgb"]).shape[0]):
        clip, mix = episode_clip(frames, e, records[e] if records else None, pipeline, scale)
        clips.append(clip)
        mixes.append(mix)
    audio = np.concatenate(mixes) if mixes and all(m is not None for m in mixes) else None
    rate = pipeline.room.fs if pipeline is not None else 16000
    return video.write_mp4(path, np.concatenate(clips), 30, audio=audio, audio_rate_hz=rate)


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
    console.print(f"outputs in {out}/ (eval.json, loss.png, success.png, eval.mp4, tb/)")
