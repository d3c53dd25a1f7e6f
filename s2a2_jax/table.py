"""The paper's results table (success rate per task, policy and input condition) regenerated.

A grid of cells (task x policy x condition, each trained with ``n_seeds`` vmapped seeds and
evaluated on ``eval_episodes`` trials per seed) runs through the same stages as ``train.py``
(collect, train, eval). Each finished cell's JSON is written at once under ``<results>/cells/``
and a later call skips it, so a campaign killed mid-way continues where it stopped. The table is
written in the paper's layout (rows: condition x policy; columns: tasks) as markdown and CSV, with
the paper's figures beside ours, plus a bar chart.

Each cell's JSON names ``task``, ``policy``, ``condition``, the ``budget`` (demonstrations, steps,
resolution, batch, seeds, trials), ``success_rate_per_seed``, ``success_rate_mean`` and
``success_rate_std`` (0 to 1, std over seeds as the paper reports), the Wilson 95 % interval of
all trials pooled, the device and the commit.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from s2a2_jax.evaluate import wilson_interval
from s2a2_jax.vocab import CONDITIONS, POLICIES, TASKS, check_choice

#: The paper's results table: success rate in percent, (mean, std over 3 seeds of 100 trials),
#: keyed by (condition, policy, task).
PAPER_TABLE: dict[tuple[str, str, str], tuple[float, float]] = {}


def _paper_rows() -> None:
    rows = {
        "baseline": {
            "act": [(20.3, 7.2), (39.3, 4.0), (11.0, 3.5), (35.0, 5.3)],
            "diffusion": [(13.3, 1.2), (41.3, 2.5), (9.3, 6.1), (26.3, 0.6)],
            "vqbet": [(12.7, 6.8), (24.0, 6.9), (7.7, 1.2), (17.3, 5.8)],
            "pi0": [(18.3, 2.3), (32.3, 2.1), (7.0, 4.0), (9.0, 1.0)],
        },
        "s2a2": {
            "act": [(73.0, 5.6), (76.7, 1.2), (78.7, 2.1), (77.3, 5.7)],
            "diffusion": [(68.0, 3.6), (67.7, 7.2), (89.7, 2.1), (44.0, 3.6)],
            "vqbet": [(40.3, 4.5), (32.3, 10.0), (55.3, 11.7), (32.7, 12.7)],
            "pi0": [(32.0, 9.9), (73.3, 8.4), (45.7, 8.1), (18.7, 4.2)],
        },
        "wo_spec": {
            "act": [(74.7, 4.7), (44.3, 2.3), (45.0, 3.6), (75.3, 5.0)],
            "diffusion": [(68.3, 13.7), (32.7, 3.1), (46.0, 5.3), (37.3, 8.1)],
            "vqbet": [(44.7, 5.5), (32.7, 3.1), (32.3, 7.5), (20.0, 20.0)],
            "pi0": [(17.3, 5.0), (40.0, 11.4), (14.3, 2.9), (26.7, 3.2)],
        },
        "wo_spat": {
            "act": [(15.3, 4.0), (74.3, 7.0), (25.7, 3.1), (72.3, 8.4)],
            "diffusion": [(15.3, 1.2), (80.3, 3.8), (8.7, 3.8), (6.3, 2.3)],
            "vqbet": [(12.3, 3.8), (49.3, 9.8), (19.0, 1.0), (25.0, 3.6)],
            "pi0": [(14.7, 5.7), (78.7, 6.0), (19.7, 3.8), (9.3, 10.4)],
        },
    }
    for cond, by_policy in rows.items():
        for policy, cells in by_policy.items():
            for task, cell in zip(TASKS, cells, strict=True):
                PAPER_TABLE[(cond, policy, task)] = cell


_paper_rows()

CONDITION_LABELS = {
    "baseline": "Baseline",
    "s2a2": "S2A2",
    "wo_spec": "w/o Spec.",
    "wo_spat": "w/o Spat.",
}
POLICY_LABELS = {"act": "ACT", "diffusion": "Diffusion Policy", "vqbet": "VQ-BeT", "pi0": "π0"}
TASK_LABELS = {
    "localization": "localization",
    "identification": "identification",
    "li": "L&I",
    "exploratory": "exploratory",
}


@dataclasses.dataclass(frozen=True)
class Grid:
    """Which cells of the table to run."""

    tasks: tuple[str, ...] = ("localization",)
    """Tasks (columns of the table)."""
    policies: tuple[str, ...] = ("act",)
    """Policies (rows within each condition)."""
    conditions: tuple[str, ...] = ("baseline", "s2a2")
    """Input conditions (row groups)."""

    def __post_init__(self):
        for kind, values, valid in (
            ("task", self.tasks, TASKS),
            ("policy", self.policies, POLICIES),
            ("condition", self.conditions, CONDITIONS),
        ):
            if not values:
                raise ValueError(f"the grid needs at least one {kind}; valid: {', '.join(valid)}")
            for v in values:
                check_choice(kind, v, valid)

    def cells(self) -> list[tuple[str, str, str]]:
        """(task, policy, condition) in run order: a task's dataset is collected once."""
        return [(t, p, c) for t in self.tasks for p in self.policies for c in self.conditions]


def cell_name(task: str, policy: str, condition: str) -> str:
    """The file stem of a cell's JSON (and its run folder)."""
    return f"{task}_{policy}_{condition}"


def budget_of(cfg) -> dict:
    """The fields of a run config that make up a cell's budget."""
    keys = (
        "preset",
        "policy_preset",
        "episodes",
        "episode_steps",
        "steps",
        "batch_size",
        "lr_scale",
        "lr_schedule",
        "image_size",
        "n_seeds",
        "eval_episodes",
        "eval_steps",
        "audio_rate_hz",
        "seed",
    )
    return {k: getattr(cfg, k) for k in keys if hasattr(cfg, k)}


def commit_hash() -> str:
    """``S2A2_COMMIT`` if set (a copy without git history), else ``git rev-parse HEAD``."""
    env = os.environ.get("S2A2_COMMIT")
    if env:
        return env
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).resolve().parent,
            timeout=10,
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def device_name() -> str:
    """The first JAX device's kind and the device count, e.g. ``1 x NVIDIA H100 80GB HBM3``."""
    import jax

    return f"{jax.device_count()} x {jax.devices()[0].device_kind}"


def cell_record(task: str, policy: str, condition: str, cfg, eval_summary: dict) -> dict:
    """A cell's JSON from the run config and the evaluation summary (``eval.json``)."""
    rates = [float(r) for r in eval_summary["success_rate_per_seed"]]
    n = int(eval_summary["episodes_per_seed"])
    k = sum(round(r * n) for r in rates)
    lo, hi = wilson_interval(k, n * len(rates))
    mean = sum(rates) / len(rates)
    std = (sum((r - mean) ** 2 for r in rates) / len(rates)) ** 0.5
    paper = PAPER_TABLE.get((condition, policy, task))
    per_seed = eval_summary.get("outcomes_per_seed")  # older eval.json files lack it
    outcomes = None
    if per_seed:
        outcomes = {o: sum(int(s.get(o, 0)) for s in per_seed) for o in per_seed[0]}
    return {
        "task": task,
        "policy": policy,
        "condition": condition,
        "budget": budget_of(cfg),
        "checkpoint_step": eval_summary.get("checkpoint_step"),
        "execution": eval_summary.get("execution"),
        "episodes_per_seed": n,
        "success_rate_per_seed": rates,
        "ci95_per_seed": eval_summary.get("ci95_per_seed"),
        "success_rate_mean": mean,
        "success_rate_std": std,
        "successes": k,
        "trials": n * len(rates),
        "ci95_pooled": [lo, hi],
        "outcomes": outcomes,
        "paper_percent": list(paper) if paper else None,
        "device": device_name(),
        "commit": commit_hash(),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def _atomic_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    os.replace(tmp, path)


def load_cells(results_dir: str | os.PathLike) -> list[dict]:
    """Every finished cell under ``results_dir/cells`` (a damaged file fails naming it)."""
    cells = []
    d = Path(results_dir) / "cells"
    if not d.is_dir():
        return cells
    for p in sorted(d.glob("*.json")):
        try:
            rec = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(
                f"{p}: not a valid cell JSON ({e}); delete it to rerun the cell"
            ) from None
        for key in ("task", "policy", "condition", "success_rate_per_seed", "success_rate_mean"):
            if key not in rec:
                raise ValueError(f"{p}: cell JSON lacks {key!r}; delete it to rerun the cell")
        cells.append(rec)
    return cells


def run_grid(
    base_cfg,
    grid: Grid,
    results_dir: str | os.PathLike,
    run_cell: Callable[[object], dict],
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Runs every unfinished cell of ``grid`` and writes the table; returns all cells' records.

    Args:
        base_cfg: the run config (an unresolved ``RunConfig``: the flags given) whose budget
            every cell shares; its ``task``, ``policy``, ``condition``, ``stage`` and
            ``run_name`` are set per cell, and each cell resolves it for its own task and policy.
        grid: the cells.
        results_dir: where ``cells/*.json`` and the table files go.
        run_cell: ``cfg -> eval summary`` (``eval.json``'s content): ``train.py``'s stages
            for the real grid (``s2a2_jax.run.stage_table``), a stand-in in tests.
        log: progress messages.
    """
    results_dir = Path(results_dir)
    todo = grid.cells()
    for i, (task, policy, cond) in enumerate(todo):
        path = results_dir / "cells" / f"{cell_name(task, policy, cond)}.json"
        if path.is_file():
            log(f"[{i + 1}/{len(todo)}] {path.stem}: done, skipped")
            continue
        cfg = dataclasses.replace(
            base_cfg,
            task=task,
            policy=policy,
            condition=cond,
            stage="all",
            run_name=cell_name(task, policy, cond),
        )
        log(f"[{i + 1}/{len(todo)}] {path.stem}: running")
        t0 = time.perf_counter()
        summary = run_cell(cfg)
        resolved = cfg.resolve() if hasattr(cfg, "resolve") else cfg
        rec = cell_record(task, policy, cond, resolved, summary)
        rec["wall_seconds"] = time.perf_counter() - t0
        _atomic_json(path, rec)
        log(
            f"[{i + 1}/{len(todo)}] {path.stem}: {rec['success_rate_mean'] * 100:.1f}% "
            f"± {rec['success_rate_std'] * 100:.1f} in {rec['wall_seconds']:.0f} s"
        )
        write_table(load_cells(results_dir), results_dir)
    cells = load_cells(results_dir)
    write_table(cells, results_dir)
    return cells


def _fmt(rec: dict | None) -> str:
    if rec is None:
        return "—"
    lo, hi = rec["ci95_pooled"]
    return (
        f"{rec['success_rate_mean'] * 100:.1f} ± {rec['success_rate_std'] * 100:.1f} "
        f"[{lo * 100:.0f}, {hi * 100:.0f}]"
    )


def _index(cells: Sequence[dict]) -> dict[tuple[str, str, str], dict]:
    return {(c["condition"], c["policy"], c["task"]): c for c in cells}


def _present(cells: Sequence[dict]) -> tuple[list[str], list[str], list[str]]:
    tasks = [t for t in TASKS if any(c["task"] == t for c in cells)]
    policies = [p for p in POLICIES if any(c["policy"] == p for c in cells)]
    conds = [k for k in CONDITIONS if any(c["condition"] == k for c in cells)]
    return tasks, policies, conds


def table_markdown(cells: Sequence[dict]) -> str:
    """The paper's layout: rows condition x policy, one column per task, ours then the paper's.

    Each cell reads ``mean ± std [pooled Wilson 95 % interval]`` in percent (ours), then the
    paper's ``mean ± std``.
    """
    idx = _index(cells)
    tasks, policies, conds = _present(cells)
    head = ["Model", "Policy"]
    for t in tasks:
        head += [f"{TASK_LABELS[t]} (ours)", f"{TASK_LABELS[t]} (paper)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for cond in conds:
        for j, pol in enumerate(policies):
            row = [CONDITION_LABELS[cond] if j == 0 else "", POLICY_LABELS[pol]]
            for t in tasks:
                paper = PAPER_TABLE.get((cond, pol, t))
                row += [_fmt(idx.get((cond, pol, t))), f"{paper[0]} ± {paper[1]}" if paper else ""]
            lines.append("| " + " | ".join(row) + " |")
    budgets = {json.dumps(c.get("budget", {}), sort_keys=True) for c in cells}
    lines.append("")
    lines.append(
        "Success rate in percent: mean ± std over seeds, [Wilson 95 % interval of all trials]."
    )
    for b in sorted(budgets):
        lines.append(f"Budget: `{b}`")
    execs = {json.dumps(c["execution"], sort_keys=True) for c in cells if c.get("execution")}
    for e in sorted(execs):
        lines.append(f"Execution: `{e}`")
    devices = sorted({c.get("device", "?") for c in cells})
    commits = sorted({c.get("commit", "?") for c in cells})
    lines.append(f"Device: {', '.join(devices)}; commit: {', '.join(commits)}")
    return "\n".join(lines) + "\n"


def table_csv(cells: Sequence[dict]) -> str:
    """One row per cell: ids, budget, per-seed rates, mean, std, pooled interval, paper figure."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(
        [
            "task",
            "policy",
            "condition",
            "success_rate_mean",
            "success_rate_std",
            "ci95_low",
            "ci95_high",
            "success_rate_per_seed",
            "trials",
            "paper_mean_percent",
            "paper_std_percent",
            "steps",
            "episodes",
            "image_size",
            "device",
            "commit",
        ]
    )
    for c in sorted(cells, key=lambda c: (c["task"], c["policy"], c["condition"])):
        paper = PAPER_TABLE.get((c["condition"], c["policy"], c["task"]), (None, None))
        b = c.get("budget", {})
        w.writerow(
            [
                c["task"],
                c["policy"],
                c["condition"],
                f"{c['success_rate_mean']:.4f}",
                f"{c['success_rate_std']:.4f}",
                f"{c['ci95_pooled'][0]:.4f}",
                f"{c['ci95_pooled'][1]:.4f}",
                " ".join(f"{r:.3f}" for r in c["success_rate_per_seed"]),
                c.get("trials"),
                paper[0],
                paper[1],
                b.get("steps"),
                b.get("episodes"),
                b.get("image_size"),
                c.get("device"),
                c.get("commit"),
            ]
        )
    return buf.getvalue()


def plot_table(cells: Sequence[dict], path: str | os.PathLike) -> Path:
    """Bar chart: one panel per task, bars per policy and condition, ours solid, paper hatched."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    idx = _index(cells)
    tasks, policies, conds = _present(cells)
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 4.2), squeeze=False)
    width = 0.8 / max(len(conds), 1)
    colors = {"baseline": "#888888", "s2a2": "#d62728", "wo_spec": "#1f77b4", "wo_spat": "#2ca02c"}
    for ax, task in zip(axes[0], tasks, strict=True):
        x = np.arange(len(policies))
        for j, cond in enumerate(conds):
            ours = [idx.get((cond, p, task)) for p in policies]
            mean = [r["success_rate_mean"] * 100 if r else np.nan for r in ours]
            std = [r["success_rate_std"] * 100 if r else 0.0 for r in ours]
            paper = [PAPER_TABLE.get((cond, p, task), (np.nan, 0))[0] for p in policies]
            off = x - 0.4 + width * (j + 0.5)
            ax.bar(
                off, mean, width * 0.5, yerr=std, color=colors[cond], label=CONDITION_LABELS[cond]
            )
            ax.bar(
                off + width * 0.5,
                paper,
                width * 0.5,
                color="none",
                edgecolor=colors[cond],
                hatch="///",
            )
        ax.set_xticks(x, [POLICY_LABELS[p] for p in policies], fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_title(TASK_LABELS[task])
        ax.set_ylabel("success (%)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="lower center",
        ncol=len(conds),
        fontsize=8,
        title="ours (solid, ± std over seeds) beside the paper (hatched)",
        title_fontsize=8,
    )
    fig.tight_layout(rect=(0, 0.16, 1, 1))
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_table(cells: Sequence[dict], results_dir: str | os.PathLike) -> list[Path]:
    """Writes ``table.md``, ``table.csv`` and ``table.png`` under ``results_dir``."""
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    if not cells:
        return []
    md, cs = results_dir / "table.md", results_dir / "table.csv"
    for p, text in ((md, table_markdown(cells)), (cs, table_csv(cells))):
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, p)
    png = plot_table(cells, results_dir / "table.png")
    return [md, cs, png]
