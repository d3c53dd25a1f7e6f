"""Scripted-expert success rate, time to success and failing phases, per task.

For every task, ``--episodes`` expert episodes (``envs.expert.rollout``) run in jitted batches of
``--batch`` on the current device; the table gives the success rate, the time to success
(control steps and seconds: median, p10, p90, max) and, for failures, which expert phase failed
most (the phase where the expert first saw the object leave the hand, else the phase it was in
when the episode ended). Reference in the same run: MuJoCo's C engine replays the same actions
on the same initial states (success agreement and episodes/s ratio).

On the CPU episodes run one per jitted call (``--mode one``, what ``auto`` picks there): vmapped
MJX and loops nested around the physics loop run far slower on the CPU.

Usage (CPU, quick):   python benchmarks/expert_success.py --episodes 4
Usage (GPU, paper):   python benchmarks/expert_success.py --episodes 200 --batch 200 --mode vmap
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks._harness import device_info, print_table, write_json

_RESET: dict = {}


def _c_replay(env, key, actions: np.ndarray) -> tuple[bool, float]:
    """Replays (T, 9) actions with MuJoCo C from ``env.reset(key)``; returns (success, wall s)."""
    import jax
    import mujoco

    if id(env) not in _RESET:
        _RESET[id(env)] = jax.jit(env.reset)
    s = jax.device_get(_RESET[id(env)](key))
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s.data.qpos)
    d.ctrl[:] = np.asarray(s.data.ctrl)
    mujoco.mj_forward(m, d)
    ids = env.ids
    info = s.info
    tgt, tb = int(info["target_object"]), int(info["target_box"])
    box = np.asarray(info["box_pos"])
    prev = np.stack([d.xpos[b] for b in ids.obj_body]).copy()
    t0 = time.perf_counter()
    for a in actions:
        d.ctrl[:] = np.clip(a, m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1])
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
        pos = np.stack([d.xpos[b] for b in ids.obj_body])
        speed = np.linalg.norm(pos - prev, axis=-1) / env.ctrl_dt
        prev = pos.copy()
        rel = pos[:, None, :] - box[None]
        inside = np.all(np.abs(rel[..., :2]) < 0.05, -1) & (rel[..., 2] < 0.03)
        inside &= (speed < env.config.rest_speed_m_s)[:, None]
        if inside.any():
            return bool(inside[tgt, tb]), time.perf_counter() - t0
    return False, time.perf_counter() - t0


def run_task(
    task: str,
    episodes: int,
    batch: int,
    mode: str,
    n_steps: int,
    seed: int,
    n_c: int,
    overrides: dict | None = None,
):
    import jax

    import envs
    from envs import expert

    env = envs.make(task, **(overrides or {}))
    root = jax.random.key(seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(np.arange(episodes))
    outs, times, compile_s = [], [], None
    for start in range(0, episodes, batch):
        k = keys[start : start + batch]
        if k.shape[0] < batch:  # keep one compiled shape: pad the last batch
            k = jax.numpy.concatenate([k, keys[: batch - k.shape[0]]])
        t0 = time.perf_counter()
        o = jax.device_get(expert.batch_rollout(env, k, n_steps=n_steps, batch=mode))
        dt = time.perf_counter() - t0
        if compile_s is None:
            compile_s = dt
        else:
            times.append(dt)
        outs.append(
            {
                n: o[n]
                for n in (
                    "success",
                    "success_step",
                    "fail_phase",
                    "first_object",
                    "target_object",
                    "actions",
                    "length",
                )
            }
        )
    cat = {n: np.concatenate([o[n] for o in outs])[:episodes] for n in outs[0]}
    succ = cat["success"].astype(bool)
    steps = cat["success_step"][succ]
    fails = collections.Counter(expert.PHASE_NAMES[p] for p in cat["fail_phase"][~succ])
    branch = cat["first_object"] == cat["target_object"]
    if not times:  # a single batch: time a second (compiled) run of it
        t0 = time.perf_counter()
        jax.block_until_ready(expert.batch_rollout(env, keys[:batch], n_steps=n_steps, batch=mode))
        times.append(time.perf_counter() - t0)
    run_s = float(np.median(times))
    # MuJoCo C replays of the first n_c episodes' actions.
    c_ok, c_s = [], []
    for i in range(min(n_c, episodes)):
        ok, s = _c_replay(env, keys[i], cat["actions"][i])
        c_ok.append(ok)
        c_s.append(s)
    agree = float(np.mean(np.asarray(c_ok) == succ[: len(c_ok)])) if c_ok else float("nan")
    return {
        "task": task,
        "episodes": episodes,
        "success_rate": float(succ.mean()),
        "steps_to_success": {
            "median": float(np.median(steps)) if len(steps) else None,
            "p10": float(np.percentile(steps, 10)) if len(steps) else None,
            "p90": float(np.percentile(steps, 90)) if len(steps) else None,
            "max": int(steps.max()) if len(steps) else None,
            "histogram_50": np.bincount(steps // 50, minlength=n_steps // 50 + 1).tolist()
            if len(steps)
            else [],
        },
        "ctrl_dt_s": env.ctrl_dt,
        "failed_phases": dict(fails.most_common()),
        "most_failed_phase": fails.most_common(1)[0][0] if fails else None,
        "first_object_sounding_fraction": float(branch.mean()),
        "success_first_sounding": float(succ[branch].mean()) if branch.any() else None,
        "success_first_silent": float(succ[~branch].mean()) if (~branch).any() else None,
        "batch": batch,
        "batch_mode": mode,
        "n_steps": n_steps,
        "compile_plus_first_batch_s": compile_s,
        "batch_median_s": run_s,
        "episodes_per_s": batch / run_s,
        "c_replays": len(c_ok),
        "c_replay_success_rate": float(np.mean(c_ok)) if c_ok else None,
        "c_agreement": agree,
        "c_episodes_per_s": 1.0 / float(np.median(c_s)) if c_s else None,
    }


def main(argv=None):
    import jax

    import envs

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", default=",".join(envs.names()), help="comma-separated task names")
    p.add_argument("--episodes", type=int, default=4, help="episodes per task (>= 200 on GPU)")
    p.add_argument("--batch", type=int, default=2, help="episodes per jitted call")
    p.add_argument("--batches", default=None, help="alias of --batch (first value used)")
    p.add_argument(
        "--mode",
        default="auto",
        choices=["auto", "vmap", "map", "one"],
        help="vmap (GPU), map (lax.map) or one (one episode per call, CPU); auto: by backend",
    )
    p.add_argument("--n-steps", type=int, default=700, help="control steps per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--c-replays", type=int, default=8, help="episodes replayed by MuJoCo C")
    p.add_argument(
        "--iterations",
        type=int,
        default=None,
        help="override the env's constraint-solver iterations (TaskConfig.iterations)",
    )
    p.add_argument(
        "--ls-iterations", type=int, default=None, help="override TaskConfig.ls_iterations"
    )
    p.add_argument("--tag", default="", help="suffix of the JSON file name (results/<name>_<tag>)")
    args = p.parse_args(argv)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    for t in tasks:
        if t not in envs.names():
            raise ValueError(f"unknown task {t!r}; valid: {list(envs.names())}")
    batch = int(args.batches.split(",")[0]) if args.batches else args.batch
    if args.episodes < 1 or batch < 1 or args.n_steps < 1:
        raise ValueError("--episodes, --batch and --n-steps must be >= 1")
    batch = min(batch, args.episodes)
    mode = args.mode
    if mode == "auto":
        mode = "one" if jax.default_backend() == "cpu" else "vmap"

    overrides = {}
    if args.iterations is not None:
        overrides["iterations"] = args.iterations
    if args.ls_iterations is not None:
        overrides["ls_iterations"] = args.ls_iterations
    results = []
    for t in tasks:
        r = run_task(
            t, args.episodes, batch, mode, args.n_steps, args.seed, args.c_replays, overrides
        )
        r["env_overrides"] = overrides
        results.append(r)
        hist = r["steps_to_success"]["histogram_50"]
        dist = ", ".join(
            f"{50 * i * r['ctrl_dt_s']:.1f}-{50 * (i + 1) * r['ctrl_dt_s']:.1f}s: {c}"
            for i, c in enumerate(hist)
            if c
        )
        print(
            f"{t}: success {r['success_rate']:.3f} of {r['episodes']}, failed phases "
            f"{r['failed_phases'] or '-'}; time to success {dist or '-'}",
            flush=True,
        )

    rows = []
    for r in results:
        s = r["steps_to_success"]
        dt = r["ctrl_dt_s"]
        fmt = lambda v, dt=dt: "-" if v is None else f"{v * dt:.2f}"
        rows.append(
            [
                r["task"],
                r["episodes"],
                f"{100 * r['success_rate']:.1f}%",
                fmt(s["median"]),
                fmt(s["p10"]),
                fmt(s["p90"]),
                fmt(s["max"]),
                r["most_failed_phase"] or "-",
                r["episodes_per_s"],
                "-" if r["c_replay_success_rate"] is None else f"{r['c_agreement']:.2f}",
                "-"
                if r["c_episodes_per_s"] is None
                else r["episodes_per_s"] / r["c_episodes_per_s"],
            ]
        )
    print_table(
        "expert success",
        [
            "task",
            "episodes",
            "success",
            "t_succ med s",
            "p10 s",
            "p90 s",
            "max s",
            "most failed phase",
            "episodes/s",
            "C agree",
            "MJX/C speed",
        ],
        rows,
    )
    name = "expert_success" + (
        "" if not overrides else f"_it{args.iterations}_ls{args.ls_iterations}"
    )
    if args.tag:
        name += f"_{args.tag}"
    write_json(name, {"args": vars(args), "device": device_info(), "results": results})


if __name__ == "__main__":
    main()
