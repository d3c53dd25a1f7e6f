"""The sensitivity study of the audio representation: success against the number of microphone
arrays, the audio update rate and the spatial-map variant (A-E), one setting at a time with the
others at their defaults (4 arrays, 10 Hz, variant A), for the S2A2 model (ACT on the
localization task unless the run says otherwise).

Every point is a run through ``train.py``'s stages (collect, or re-featurize the default
dataset for other audio settings, then train and evaluate). It is stored as a cell of
:mod:`s2a2_jax.table` (:func:`~s2a2_jax.table.cell_record`, plus ``axis`` and ``value``) under
``<results>/cells/``; a later call skips finished cells, so a killed sweep continues. The default
point is run once and shared by the three panels. ``sweep.csv`` and ``sweep.png`` (one panel per
axis) are rewritten after each cell.

Run it as ``python -m s2a2_jax.sweep [train.py flags] [--sweep.* flags]`` or
``train.py --stage sweep``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from s2a2_jax import table
from s2a2_jax.vocab import check_choice

#: The default of each swept setting (the paper's choice, the centre of every panel).
DEFAULTS: dict[str, Any] = {"n_arrays": 4, "audio_rate_hz": 10, "map_variant": "A"}
#: Axis labels of the figure.
AXIS_LABELS = {
    "n_arrays": "number of microphone arrays",
    "audio_rate_hz": "audio update rate (Hz)",
    "map_variant": "spatial-map representation",
}
#: Name of the cell every axis shares (all settings at their defaults).
DEFAULT_CELL = "default"


def points(settings: Any) -> list[tuple[str, str, Any]]:
    """``(cell name, axis, value)`` of every point of ``settings`` (a ``SweepSettings``), the
    shared default point first, each other point once.

    Raises:
        ValueError: an unknown axis, an empty axis, or a value out of range.
    """
    out = [(DEFAULT_CELL, "default", None)]
    for axis in settings.axes:
        check_choice("sweep axis", axis, tuple(DEFAULTS))
        values = tuple(getattr(settings, axis))
        if not values:
            raise ValueError(f"--sweep.{axis.replace('_', '-')} is empty; give at least one value")
        for v in values:
            _check_value(axis, v)
            if v == DEFAULTS[axis]:
                continue
            name = f"{axis}_{v}"
            if name not in [p[0] for p in out]:
                out.append((name, axis, v))
    return out


def _check_value(axis: str, v: Any) -> None:
    if axis == "n_arrays" and not (isinstance(v, int) and 1 <= v <= 8):
        raise ValueError(f"--sweep.n-arrays values must be in 1..8, got {v!r}")
    if axis == "audio_rate_hz" and not (isinstance(v, int) and 1 <= v <= 30 and 30 % v == 0):
        raise ValueError(
            f"--sweep.audio-rate-hz values must divide 30 (1, 2, 3, 5, 6, 10, 15, 30), got {v!r}"
        )
    if axis == "map_variant":
        check_choice("map variant", v, ("A", "B", "C", "D", "E"))


def point_config(base_cfg, name: str, axis: str, value: Any):
    """The run config of one point: ``base_cfg`` with the setting changed, the S2A2 condition,
    ``stage="all"`` and the run named after the point."""
    cfg = dataclasses.replace(
        base_cfg,
        condition="s2a2",
        stage="all",
        run_name=f"sweep_{name}",
        sweep=type(base_cfg.sweep)(),
    )
    if axis == "audio_rate_hz":
        return dataclasses.replace(cfg, audio_rate_hz=value)
    if axis in ("n_arrays", "map_variant"):
        return dataclasses.replace(cfg, audio=dataclasses.replace(cfg.audio, **{axis: value}))
    return cfg


def run_sweep(
    base_cfg,
    results_dir: str | os.PathLike,
    run_cell: Callable[[Any], dict],
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Runs every unfinished point of ``base_cfg.sweep``; writes the CSV and the figure.

    Args:
        base_cfg: the unresolved run config (the flags given) every point shares.
        results_dir: where ``cells/*.json``, ``sweep.csv`` and ``sweep.png`` go.
        run_cell: ``cfg -> eval summary`` (``eval.json``'s content): the stages of
            ``train.py`` for a real sweep, a stand-in in tests.
        log: progress messages.

    Returns:
        The records of every finished point of the grid.
    """
    from s2a2_jax import workspace

    results_dir = Path(results_dir)
    todo = points(base_cfg.sweep)
    for i, (name, axis, value) in enumerate(todo):
        path = results_dir / "cells" / f"{name}.json"
        tag = f"[{i + 1}/{len(todo)}] {name}"
        if path.is_file():
            log(f"{tag}: done, skipped")
            continue
        cfg = point_config(base_cfg, name, axis, value)
        log(f"{tag}: running")
        t0 = time.perf_counter()
        summary = run_cell(cfg)
        resolved = cfg.resolve() if hasattr(cfg, "resolve") else cfg
        rec = table.cell_record(resolved.task, resolved.policy, "s2a2", resolved, summary)
        rec.update(
            axis=axis,
            value=value,
            settings=settings_of(resolved),
            wall_seconds=time.perf_counter() - t0,
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        workspace.write_json(path, rec)
        log(f"{tag}: {rec['success_rate_mean'] * 100:.1f}% ± {rec['success_rate_std'] * 100:.1f}")
        write_outputs(_grid_cells(results_dir, todo), results_dir)
    cells = _grid_cells(results_dir, todo)
    write_outputs(cells, results_dir)
    return cells


def settings_of(cfg) -> dict[str, Any]:
    """The swept settings of a resolved run config."""
    return {
        "n_arrays": cfg.audio.n_arrays,
        "audio_rate_hz": cfg.audio_rate_hz,
        "map_variant": cfg.audio.map_variant,
    }


def _grid_cells(results_dir: Path, todo: Sequence[tuple]) -> list[dict]:
    names = {p[0] for p in todo}
    return [c for c in table.load_cells(results_dir) if _name_of(c) in names]


def _name_of(rec: dict) -> str:
    axis, value = rec.get("axis"), rec.get("value")
    return DEFAULT_CELL if axis == "default" else f"{axis}_{value}"


def panel_series(cells: Sequence[dict], axis: str) -> list[tuple[Any, dict]]:
    """``(value, record)`` of one panel in axis order: the points of ``axis`` and the shared
    default point at the default value."""
    rows = []
    for c in cells:
        if c.get("axis") == axis:
            rows.append((c["value"], c))
        elif c.get("axis") == "default":
            rows.append((DEFAULTS[axis], c))
    return sorted(rows, key=lambda r: (str(type(r[0])), r[0]))


def sweep_csv(cells: Sequence[dict]) -> str:
    """One row per point and axis it belongs to: axis, value, success mean/std, interval."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(
        ["axis", "value", "success_rate_mean", "success_rate_std", "ci95_low", "ci95_high",
         "success_rate_per_seed", "trials", "steps", "episodes", "image_size"]
    )  # fmt: skip
    for axis in DEFAULTS:
        for value, c in panel_series(cells, axis):
            b = c.get("budget", {})
            w.writerow(
                [axis, value, f"{c['success_rate_mean']:.4f}", f"{c['success_rate_std']:.4f}",
                 f"{c['ci95_pooled'][0]:.4f}", f"{c['ci95_pooled'][1]:.4f}",
                 " ".join(f"{r:.3f}" for r in c["success_rate_per_seed"]), c.get("trials"),
                 b.get("steps"), b.get("episodes"), b.get("image_size")]
            )  # fmt: skip
    return buf.getvalue()


def plot_sweep(cells: Sequence[dict], path: str | os.PathLike) -> Path:
    """The figure: one panel per axis holding points, success (%) ± std over seeds against the
    number of arrays and the update rate (lines), and per map variant (bars)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_present = [a for a in DEFAULTS if any(c.get("axis") == a for c in cells)] or ["n_arrays"]
    fig, axs = plt.subplots(1, len(axes_present), figsize=(4.2 * len(axes_present), 3.6))
    axs = [axs] if len(axes_present) == 1 else list(axs)
    for ax, axis in zip(axs, axes_present, strict=True):
        rows = panel_series(cells, axis)
        xs = [r[0] for r in rows]
        ys = [r[1]["success_rate_mean"] * 100 for r in rows]
        es = [r[1]["success_rate_std"] * 100 for r in rows]
        if axis == "map_variant":
            ax.bar(range(len(xs)), ys, yerr=es, color="#d62728", capsize=3)
            ax.set_xticks(range(len(xs)), xs)
        else:
            ax.errorbar(xs, ys, yerr=es, marker="o", color="#d62728", capsize=3)
            if axis == "audio_rate_hz":
                ax.set_xscale("log")
                ax.set_xticks(xs, [str(x) for x in xs])
        if DEFAULTS[axis] in xs:  # the paper's choice
            at = xs.index(DEFAULTS[axis]) if axis == "map_variant" else DEFAULTS[axis]
            ax.axvline(at, color="#888888", ls=":", lw=1)
        ax.set_ylim(0, 100)
        ax.set_xlabel(AXIS_LABELS[axis])
        ax.set_ylabel("success (%)")
    fig.suptitle("Sensitivity of the audio representation (S2A2, ± std over seeds)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_outputs(cells: Sequence[dict], results_dir: str | os.PathLike) -> list[Path]:
    """Writes ``sweep.csv`` and ``sweep.png`` under ``results_dir`` (nothing without cells)."""
    results_dir = Path(results_dir)
    if not cells:
        return []
    results_dir.mkdir(parents=True, exist_ok=True)
    csv_path = results_dir / "sweep.csv"
    tmp = csv_path.with_name(csv_path.name + ".tmp")
    tmp.write_text(sweep_csv(cells))
    os.replace(tmp, csv_path)
    return [csv_path, plot_sweep(cells, results_dir / "sweep.png")]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m s2a2_jax.sweep``: ``train.py --stage sweep`` with the same flags."""
    try:
        import train
    except ImportError:  # run from another folder: train.py sits beside the package
        import importlib.util

        path = Path(__file__).resolve().parents[1] / "train.py"
        spec = importlib.util.spec_from_file_location("train", path)
        train = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(train)
    args = list(sys.argv[1:] if argv is None else argv)
    return train.main(["--stage", "sweep", *args])


if __name__ == "__main__":
    raise SystemExit(main())
