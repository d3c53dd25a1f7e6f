"""Collect, train and evaluate one run through the stages of ``train.py``, from Python.

What ``python train.py --preset ci --data-dir D/data --out-dir D/runs`` does, as library calls:
``s2a2_jax.config.preset`` builds the resolved run config and ``s2a2_jax.run.run`` runs its
stages (``stage="all"``: collect, train, eval). The ``ci`` preset is the smallest (32 px, the
smallest networks, 2 demonstrations, 4 training steps), so the success rate printed says nothing
about learning; ``--preset quick`` or ``paper`` are the real sizes.

    JAX_PLATFORMS=cpu python examples/train_and_eval.py [--workdir DIR] [--preset ci]

Everything is written under ``--workdir`` (default: a new temporary folder): the dataset in
``data/<task>_<size>px/`` and the run in ``runs/<task>_<policy>_<condition>_s<seed>/``
(checkpoints, ``metrics.jsonl``, ``eval.json``, ``loss.png``, ``eval.mp4``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from s2a2_jax import run, workspace
from s2a2_jax.config import RUN_PRESETS, preset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", default=None, help="output folder (default: a temporary one)")
    p.add_argument("--preset", default="ci", choices=RUN_PRESETS)
    p.add_argument("--task", default="localization")
    p.add_argument("--policy", default="act")
    p.add_argument("--condition", default="s2a2")
    args = p.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="s2a2_example_"))

    run.enable_compilation_cache()  # as train.py does: a second run does not recompile
    cfg = preset(
        args.preset,
        task=args.task,
        policy=args.policy,
        condition=args.condition,
        data_dir=str(work / "data"),
        out_dir=str(work / "runs"),
    )
    out = run.run(cfg)  # stage "all": collect -> train -> eval

    summary = out["eval"]
    print(f"dataset:  {out['dataset']}")
    print(f"run:      {workspace.run_dir(cfg)}")
    print(
        f"success:  {summary['success_rate_mean']:.2f} over {summary['episodes_per_seed']} "
        f"episodes per seed (checkpoint step {summary['checkpoint_step']})"
    )
    print("stage seconds:", json.dumps({k: round(v, 1) for k, v in out["stage_seconds"].items()}))


if __name__ == "__main__":
    main()
