"""The evaluation of a multi-seed run: every seed in one rollout against the seeds one after
another (the reference, in the same process).

Loads a trained run (its latest checkpoint and saved config), then evaluates all its seeds on
the same episodes three times: with ``evaluate.evaluate`` per seed (one compiled rollout of
``--episodes`` environments, called once per seed) and with ``evaluate.evaluate_seeds`` (one
compiled rollout of ``n_seeds x --episodes`` environments) in each of its forms: the seeds'
policies vmapped (``together``), one after another on the one batch of environments
(``together_map``, ``--seed-batching map``: plain convolutions instead of grouped ones) and
vmapped with their image convolutions as batched matmuls (``together_matmul``).
Reports the compile time and the warm wall time of each, their ratios, and each seed's success
rate every way (they must agree).

Usage::

    python benchmarks/eval_seeds.py runs/paper/li_act_s2a2_device --steps 200 --out r.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", type=Path, help="a trained run's folder")
    ap.add_argument("--episodes", type=int, default=0, help="per seed (0: the run's)")
    ap.add_argument("--steps", type=int, default=0, help="per episode (0: the run's)")
    ap.add_argument("--out", type=Path, required=True, help="the JSON to write")
    args = ap.parse_args()

    import dataclasses

    import jax

    from benchmarks._harness import device_info
    from policies import base as pbase
    from s2a2_jax import evaluate as ev
    from s2a2_jax import run, workspace

    if not args.run_dir.is_dir():
        raise SystemExit(f"{args.run_dir}: no such run folder")
    cfg = workspace.load_run_config(args.run_dir)
    over = {}
    if args.episodes:
        over["eval_episodes"] = args.episodes
    if args.steps:
        over["eval_steps"] = args.steps
    cfg = dataclasses.replace(cfg, **over)
    trained = workspace.load_trained(cfg)
    pcfg, n_seeds = trained.policy_config, trained.n_seeds
    n, t = cfg.eval_episodes, cfg.eval_episode_steps
    pipeline = run.eval_pipeline(cfg)
    splits = [pbase.split(trained.model(i)) for i in range(n_seeds)]
    graphdef = splits[0][0]
    stacked = [jax.tree.map(lambda *x: jax.numpy.stack(x), *(s[j] for s in splits)) for j in (1, 2)]
    key = jax.random.key(20_000 + cfg.seed)
    res: dict = {
        "benchmark": "eval_seeds",
        "device": device_info(),
        "run": args.run_dir.name,
        "commit": os.environ.get("S2A2_COMMIT"),
        "n_seeds": n_seeds,
        "episodes_per_seed": n,
        "steps_per_episode": t,
        "image_size": cfg.image_size,
    }

    def write():
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2))

    one = ev.compile_rollout(pipeline, ev.make_rollout(pipeline, pcfg, t))

    def each_seed():
        return [
            ev.evaluate(pipeline, pcfg, s, key, n_episodes=n, n_steps=t, compiled=one)
            for s in splits
        ]

    t0 = time.perf_counter()
    each_seed()
    res["per_seed_first_s"] = time.perf_counter() - t0  # the compile and one warm seed after it
    t0 = time.perf_counter()
    alone = each_seed()
    res["per_seed_warm_s"] = time.perf_counter() - t0
    res["per_seed_success"] = [r.success_rate for r in alone]
    write()
    print(f"seeds one after another: {res['per_seed_warm_s']:.1f} s warm", flush=True)

    for form, name in (
        ("vmap", "together"),
        ("map", "together_map"),
        ("matmul", "together_matmul"),
    ):
        fn = ev.compile_seed_rollout(pipeline, pcfg, t, n_seeds, form)

        def together(fn=fn, form=form):
            return ev.evaluate_seeds(
                pipeline,
                pcfg,
                (graphdef, *stacked),
                key,
                n,
                t,
                compiled=fn,
                vmapped=True,
                seed_batching=form,
            )

        t0 = time.perf_counter()
        together()
        res[f"{name}_first_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        joint = together()
        res[f"{name}_warm_s"] = warm = time.perf_counter() - t0
        res[f"{name}_success"] = [r.success_rate for r in joint]
        res[f"{name}_speedup"] = res["per_seed_warm_s"] / warm
        res[f"{name}_same_outcomes"] = all(
            (a.success == b.success).all() and (a.steps_to_done == b.steps_to_done).all()
            for a, b in zip(alone, joint, strict=True)
        )
        res[f"env_steps_per_s_{name}"] = n_seeds * n * t / warm
        write()
        print(f"{name}: {warm:.1f} s warm", flush=True)
    res["env_steps_per_s_per_seed"] = n_seeds * n * t / res["per_seed_warm_s"]
    write()
    print(json.dumps({k: v for k, v in res.items() if k != "device"}, indent=2))


if __name__ == "__main__":
    main()
