"""One JSON from the records of ``benchmarks/cell_paper_gpu.sh``: a paper-scale results-table
cell, stage by stage, and the time the whole cell would take at the paper's step count.

For each training variant: the steps/s of every log interval but the first (which holds the
compile), the milliseconds per step they give, the GPU's utilization (nvidia-smi's share of
time a kernel ran) sampled over those same intervals, the peak memory in use, and the time the
paper's step count would take at that rate. With the collection's and the evaluation's wall
times, the projected cell: collect + train (the fastest variant) + evaluate.

Usage::

    python benchmarks/cell_paper_summary.py CELL_DIR [CELL_DIR ...] --out results.json

Several CELL_DIRs (calls of one campaign on one machine kind) are merged; a later directory's
record of a stage or variant replaces an earlier one's.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import re
import statistics
from pathlib import Path

#: The paper's training steps per task (``s2a2_jax.config.PAPER_STEPS``; repeated here so the
#: summary runs without the package's dependencies).
PAPER_STEPS = {"localization": 100_000, "identification": 100_000, "li": 200_000}
#: The issue's goals: collection on one GPU, and training plus evaluation.
GOAL_COLLECT_S = 5 * 60
GOAL_TRAIN_EVAL_S = 60 * 60
#: The paper preset's evaluations during training (every tenth of the steps) and its episodes'
#: step limit (``s2a2_jax.config``).
PERIODIC_EVALS = 10
EPISODE_STEPS = 700


def _records(path: Path, kind: str = "train") -> list[dict]:
    """The ``kind`` records of a metrics.jsonl, of its first seed (every seed shares the step's
    timing)."""
    out = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    out = [r for r in out if r.get("kind") == kind]
    seeds = sorted({r["seed"] for r in out})
    return [r for r in out if r["seed"] == seeds[0]] if seeds else []


def _util(path: Path, t0: float, t1: float) -> dict:
    """nvidia-smi samples (``timestamp, utilization %, memory MiB``) between ``t0`` and ``t1``."""
    util, mem = [], []
    for line in path.read_text().splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 3:
            continue
        try:
            when = dt.datetime.strptime(parts[0], "%Y/%m/%d %H:%M:%S.%f")
            u = float(parts[1].split()[0])
            m = float(parts[2].split()[0])
        except ValueError:
            continue
        t = when.replace(tzinfo=dt.UTC).timestamp()
        mem.append(m)
        if t0 <= t <= t1:
            util.append(u)
    return {
        "gpu_utilization_pct_mean": statistics.fmean(util) if util else None,
        "gpu_utilization_samples": len(util),
        "gpu_memory_used_mib_peak": max(mem) if mem else None,
    }


def _variant(cell: Path, name: str, task: str) -> dict:
    recs = _records(cell / f"metrics_{name}.jsonl")
    steady = recs[1:]
    rates = [r["steps_per_s"] for r in steady]
    out: dict = {"log_intervals": len(recs), "steps": recs[-1]["step"] if recs else 0}
    if rates:
        rate = statistics.median(rates)
        out.update(
            steps_per_s=rate,
            ms_per_step=1e3 / rate,
            steps_per_s_intervals=rates,
            paper_steps=PAPER_STEPS[task],
            projected_train_s=PAPER_STEPS[task] / rate,
        )
        # Utilization over the steady intervals: from the end of the first to the last log.
        util = cell / f"util_{name}.csv"
        if util.is_file() and "time_unix" in recs[0]:
            out.update(_util(util, recs[0]["time_unix"], recs[-1]["time_unix"]))
    log = cell / f"train_{name}.log"
    if log.is_file():
        text = log.read_text()
        m = re.search(r"loaded onto \S+ in ([\d.]+) s", text)
        out["dataset_load_s"] = float(m.group(1)) if m else None
        m = re.search(r"the dataset's ([\d.]+) GB", text)
        out["dataset_gb_on_device"] = float(m.group(1)) if m else None
    summ = cell / f"summary_train_{name}.json"
    if summ.is_file():
        s = json.loads(summ.read_text())
        out["stage_seconds"] = s.get("stage_seconds")
        out["compile_seconds"] = s.get("compilation", {}).get("compile_seconds")
    return out


def _eval(cell: Path) -> dict:
    """The eval stage: its wall time from train.py's record when the stage finished (the record
    is written after the video), else the rollouts' own time from ``eval.json``."""
    s = (
        json.loads((cell / "summary_eval.json").read_text())
        if (cell / "summary_eval.json").is_file()
        else {}
    )
    ev = (
        json.loads((cell / "eval.json").read_text())
        if (cell / "eval.json").is_file()
        else s.get("eval", {})
    )
    return {
        "wall_s": s.get("stage_seconds", {}).get("eval"),
        "compile_seconds": (s.get("compilation_per_stage", {}).get("eval") or {}).get(
            "compile_seconds"
        ),
        "rollouts_s": ev.get("eval_seconds"),
        "episodes_per_seed": ev.get("episodes_per_seed"),
        "steps_per_episode": ev.get("steps_per_episode"),
        "success_rate_per_seed": ev.get("success_rate_per_seed"),
    }


def _periodic_eval_s(seeds: dict | None) -> float | None:
    """The paper preset's periodic evaluations (every tenth of the steps: :data:`PERIODIC_EVALS`
    of them, every seed's episodes of up to :data:`EPISODE_STEPS` steps), from the warm time of
    the faster form measured by ``benchmarks/eval_seeds.py`` scaled to full-length episodes."""
    if not seeds or not seeds.get("steps_per_episode"):
        return None
    forms = ("together_warm_s", "together_map_warm_s", "together_matmul_warm_s", "per_seed_warm_s")
    warm = min(seeds[k] for k in forms if k in seeds)
    return PERIODIC_EVALS * warm * EPISODE_STEPS / seeds["steps_per_episode"]


def summarize(cells: list[Path]) -> dict:
    res: dict = {"benchmark": "cell_paper", "cells": [str(c) for c in cells], "variants": {}}
    for cell in cells:
        if (cell / "gpu.txt").is_file():
            res["gpu"] = (cell / "gpu.txt").read_text().strip()
        if (cell / "setup.txt").is_file():
            res["setup"] = (cell / "setup.txt").read_text().strip()
    task = re.search(r"task (\S+)", res.get("setup", "task li")).group(1)
    res["task"] = task
    for cell in cells:
        log = cell / "collect.log"
        if log.is_file():
            text = log.read_text()
            c: dict = {}
            m = re.search(
                r"collected (\d+) demonstrations \((\d+) failed.*?(\d+) steps in ([\d.]+) s",
                text,
                re.S,
            )
            if m:
                c.update(
                    episodes=int(m.group(1)),
                    failed_attempts=int(m.group(2)),
                    steps=int(m.group(3)),
                    collect_s=float(m.group(4)),
                )
            m = re.search(r"collect wall (\d+) s", text)
            if m:
                c["wall_s"] = float(m.group(1))
            if (cell / "dataset_bytes.txt").is_file():
                c["dataset_bytes"] = int((cell / "dataset_bytes.txt").read_text().split()[0])
            if c:
                res["collect"] = c
        for f in sorted(cell.glob("metrics_*.jsonl")):
            name = f.stem[len("metrics_") :]
            res["variants"][name] = _variant(cell, name, task)
        if (cell / "summary_eval.json").is_file() or (cell / "eval.json").is_file():
            res["eval"] = _eval(cell)
        if (cell / "eval_seeds.json").is_file():
            res["eval_seeds"] = json.loads((cell / "eval_seeds.json").read_text())
    fast = [
        (v["projected_train_s"], k) for k, v in res["variants"].items() if "projected_train_s" in v
    ]
    if fast:
        train_s, best = min(fast)
        proj = {"train_variant": best, "train_s": train_s}
        if "collect" in res and "wall_s" in res["collect"]:
            proj["collect_s"] = res["collect"]["wall_s"]
            proj["collect_goal_s"] = GOAL_COLLECT_S
        final = (res.get("eval") or {}).get("wall_s") or (res.get("eval") or {}).get("rollouts_s")
        periodic = _periodic_eval_s(res.get("eval_seeds"))
        if final is not None:
            proj["final_eval_s"] = final
        if periodic is not None:
            proj["periodic_evals"] = PERIODIC_EVALS
            proj["periodic_eval_s"] = periodic
        if final is not None and periodic is not None:
            proj["train_eval_s"] = train_s + periodic + final
            proj["train_eval_goal_s"] = GOAL_TRAIN_EVAL_S
            proj["train_eval_over_goal"] = proj["train_eval_s"] / GOAL_TRAIN_EVAL_S
        res["projected_cell"] = proj
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cells", nargs="+", type=Path, help="OUTDIR/cell folders of the GPU script")
    ap.add_argument("--out", type=Path, required=True, help="the JSON to write")
    args = ap.parse_args()
    missing = [str(c) for c in args.cells if not c.is_dir()]
    if missing:
        raise SystemExit(f"not a folder: {', '.join(missing)}")
    res = summarize(args.cells)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2))
    print(json.dumps(res.get("projected_cell", {}), indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
