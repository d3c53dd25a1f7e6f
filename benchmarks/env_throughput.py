"""Control steps per second of the MJX tasks, against MuJoCo C stepping the same model.

A control step is 1/30 s of simulation (``env.n_substeps`` physics steps). Modes:
    vmap: ``envs.tasks.rollout(batch="vmap")``, all environments in lock step (the GPU way).
    map:  ``envs.tasks.rollout(batch="map")``, lax.map over environments (nested loops).
    one-by-one: ``envs.tasks.rollout_one`` called once per environment (the CPU way).
Rendering columns (both cameras, each control step) use ``envs.render`` when it exists:
steps/s with rendering = B / (rollout time per control step + render time of the batch).

CPU (quick):  python benchmarks/env_throughput.py
GPU:          python benchmarks/env_throughput.py --batches 1,64,1024,4096 --modes vmap
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from benchmarks._harness import parse_batches, print_table, time_fn, write_json  # noqa: E402
from envs import scene, tasks  # noqa: E402


def mujoco_c_steps_per_s(env, n_ctrl: int) -> float:
    """Control steps per second of MuJoCo C (one thread) on the same model and commands."""
    import mujoco

    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:9] = scene.HOME_QPOS
    d.ctrl[:] = scene.HOME_QPOS
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    acts = np.asarray(scene.HOME_QPOS) + rng.uniform(-0.2, 0.2, (n_ctrl, 9))
    acts[:, 7:] = 0.04
    t0 = time.perf_counter()
    for a in acts:
        d.ctrl[:] = a
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
    return n_ctrl / (time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", default="localization", choices=envs.names())
    ap.add_argument("--batches", default="1,4", help="comma-separated batch sizes")
    ap.add_argument("--steps", type=int, default=20, help="control steps per timed call")
    ap.add_argument(
        "--modes",
        default="vmap,one-by-one",
        help="comma-separated subset of vmap,map,one-by-one (one-by-one only for batch <= 16)",
    )
    ap.add_argument("--render-sizes", default="96,224", help="square image sizes; '' for none")
    ap.add_argument("--n-repeat", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=None, help="override TaskConfig.iterations")
    ap.add_argument(
        "--ls-iterations", type=int, default=None, help="override TaskConfig.ls_iterations"
    )
    args = ap.parse_args(argv)
    batches = parse_batches(args.batches)
    modes = [m for m in args.modes.split(",") if m]
    for m in modes:
        if m not in ("vmap", "map", "one-by-one"):
            raise ValueError(f"unknown mode {m!r}; valid: vmap, map, one-by-one")
    sizes = [int(s) for s in args.render_sizes.split(",") if s.strip()]

    overrides = {}
    if args.iterations is not None:
        overrides["iterations"] = args.iterations
    if args.ls_iterations is not None:
        overrides["ls_iterations"] = args.ls_iterations
    env = envs.make(args.task, **overrides)
    c_rate = mujoco_c_steps_per_s(env, 300)
    try:
        importlib.import_module("envs.camera")
        have_render = True
    except ImportError:
        have_render = False
        print("note: envs.render is not available; rendering columns skipped")

    rows, results = [], []
    for b in batches:
        state = tasks.batch_reset(env, jax.random.split(jax.random.PRNGKey(0), b))
        rng = np.random.default_rng(1)
        acts = np.asarray(scene.HOME_QPOS, np.float32) + rng.uniform(
            -0.2, 0.2, (b, args.steps, 9)
        ).astype(np.float32)
        acts[..., 7:] = 0.04
        acts = jnp.asarray(acts)
        for mode in modes:
            if mode == "one-by-one":
                if b > 16:
                    continue
                singles = [jax.tree_util.tree_map(lambda x, i=i: x[i], state) for i in range(b)]

                def fn(singles=singles, acts=acts):
                    return [tasks.rollout_one(env, s, acts[i]) for i, s in enumerate(singles)]
            else:

                def fn(state=state, mode=mode, acts=acts):
                    return tasks.rollout(env, state, acts, batch=mode)

            t = time_fn(fn, n_repeat=args.n_repeat, n_warmup=0)
            rate = b * args.steps / t["median_s"]
            row = {"batch": b, "mode": mode, "compile_s": t["compile_s"], "steps_per_s": rate}
            per_step_s = t["median_s"] / args.steps
            if have_render and mode == "vmap":
                final = fn()[0]
                for sz in sizes:
                    rfn = jax.jit(lambda s, sz=sz: envs.render(env, s, (sz, sz)))
                    tr = time_fn(rfn, final, n_repeat=args.n_repeat, n_warmup=0)
                    row[f"render{sz}_steps_per_s"] = b / (per_step_s + tr["median_s"])
            results.append(row)
            rows.append(
                [b, mode, round(t["compile_s"], 1), round(rate, 1), round(rate / c_rate, 4)]
                + [round(row.get(f"render{sz}_steps_per_s", float("nan")), 1) for sz in sizes]
            )
    cols = ["batch", "mode", "compile s", "ctrl steps/s", "vs MuJoCo C"] + [
        f"steps/s +2 cams {sz}px" for sz in sizes
    ]
    solver = f"solver {env.config.iterations}/{env.config.ls_iterations}"
    print_table(
        f"{args.task}, {solver}: MJX control steps/s (MuJoCo C: {c_rate:.0f}/s)", cols, rows
    )
    write_json(
        "env_throughput" + ("" if not overrides else f"_it{env.config.iterations}"),
        {
            "task": args.task,
            "iterations": env.config.iterations,
            "ls_iterations": env.config.ls_iterations,
            "control_steps_per_call": args.steps,
            "n_substeps": env.n_substeps,
            "mujoco_c_steps_per_s": c_rate,
            "results": results,
        },
    )


if __name__ == "__main__":
    main()
