"""Demonstration-collection throughput, stage by stage, the projected time of the paper's L&I
dataset, and the dataset loader's batches/s.

For each batch size, control steps per second of:
  physics   ``Pipeline.env_step`` (MJX, 7 physics steps per control step, solver 30/20 as the
            run collects), vmapped (one environment per call at batch 1, as the CPU collects);
  cameras   both cameras rendered at the stored resolution (``envs.render``);
  audio     one 0.1 s block for 32 microphones (``audio.room`` streaming), counted per control
            step at the 10 Hz update (one block every 3 control steps);
  frontend  the whole audio front-end on the 1.0 s window, likewise per control step;
  expert    the scripted expert's action (IK on the current state);
  pipeline  the complete collection step (``Pipeline.step_batch``: all of the above but the
            expert) in a ``lax.scan`` of 3 control steps (one ``Pipeline.step`` per call at
            batch 1);
and, in the same run, MuJoCo's C engine stepping the same model on one core (reference for the
physics column). From these, the projected time to collect the paper's largest dataset (L&I:
200 episodes, two 224 px cameras; episodes are capped at 700 steps, the expert ends them
earlier) per stage and in total. Then the loader: a few episodes collected here end to end with
``collect.collect`` (compile included), the bytes per stored step and the size this gives for the
paper's L&I dataset, and batches per second of ``data.Sampler`` (ACT's window shapes).

Results are written after every batch size, so a run cut short still leaves its rows.

Usage::

    python benchmarks/collect.py                                   # CPU defaults (small)
    python benchmarks/collect.py --batches 64,256 --size 224       # GPU, about 5 minutes
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks._harness import parse_batches, print_table, time_fn, write_json  # noqa: E402

#: The paper's largest setting (L&I): demonstrations and the per-episode step cap.
PAPER_LI_EPISODES = 200
PAPER_EPISODE_STEPS = 700
STAGES = ("physics", "cameras", "audio", "frontend", "expert", "pipeline")


def _stack(tree, b):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (b, *x.shape)).copy(), tree)


def _batched(fn, b):
    """``fn`` jitted for one environment at batch 1 (the CPU path), else vmapped."""
    return jax.jit(fn) if b == 1 else jax.jit(jax.vmap(fn))


def mujoco_c_steps_per_s(env, seconds: float = 1.0) -> float:
    """Control steps/s of MuJoCo C on one core, same model, same substeps."""
    import mujoco

    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetData(m, d)
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
        n += 1
    return n / (time.perf_counter() - t0)


def bench_batch(pipe, ex, ps1, es1, b: int, n_repeat: int, stages) -> dict:
    """Control steps/s of each stage at batch ``b`` (and each stage's compile time)."""
    import envs

    env, size = pipe.env, pipe.obs_config.image_size
    one = b == 1
    ps = ps1 if one else _stack(ps1, b)
    es = es1 if one else _stack(es1, b)
    act = ps1.env.data.qpos[:9] if one else jnp.broadcast_to(ps1.env.data.qpos[:9], (b, 9))
    k = pipe.obs_config.steps_per_audio_update
    r: dict = {"batch": b, "compile_s": {}}

    def rate(name, fn, *args, per_call_steps=1.0):
        t = time_fn(fn, *args, n_repeat=n_repeat)
        r["compile_s"][name] = t["compile_s"]
        r[name] = per_call_steps * b / t["median_s"]

    if "physics" in stages:
        rate("physics", _batched(pipe.env_step, b), ps.env, act)
    if "cameras" in stages:
        rate("cameras", _batched(lambda s: envs.render(env, s, (size, size)), b), ps.env)
    if "audio" in stages:
        # The room's block rendering alone (the front-end output is dropped, so XLA removes it).
        f = _batched(lambda st, e, o: pipe._audio_update(st, ps1.frontend, e, 0, o)[0], b)
        rate("audio", f, ps.stream, ps.env, ps.sound_offset, per_call_steps=k)
    if "frontend" in stages:
        window = jnp.full((b, pipe.geometry.n_mics, pipe.window_samples), 1e-3, jnp.float32)
        fe = pipe.frontend.init(b)
        if one:
            window, fe = window[0], pipe.frontend.init(None)
        rate("frontend", jax.jit(pipe.frontend.update), fe, window, per_call_steps=k)
    if "expert" in stages:
        rate("expert", _batched(ex.act, b), es, ps.env)
    if "pipeline" in stages:
        if one:
            rate("pipeline", jax.jit(lambda p, a: pipe.step(p, a)[0]), ps, act)
        else:

            def three(p, a):
                def body(p, _):
                    p, obs = pipe.step_batch(p, a)
                    return p, obs["state"][:, 0]

                return jax.lax.scan(body, p, None, length=k)

            rate("pipeline", jax.jit(three), ps, act, per_call_steps=k)
    return r


def projection(r: dict, n_steps: float) -> dict:
    """Seconds per stage and in total to collect ``n_steps`` control steps at these rates."""
    out = {s: n_steps / r[s] for s in STAGES if s in r}
    if "pipeline" in r:
        out["total"] = n_steps / r["pipeline"] + (n_steps / r["expert"] if "expert" in r else 0)
    return out


def bench_loader(task: str, size: int, episodes: int, steps: int, overrides: dict) -> dict:
    from s2a2_jax import collect, data

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        root = collect.collect(
            task,
            episodes,
            0,
            os.path.join(tmp, "ds"),
            image_size=size,
            episode_steps=steps,
            batch=episodes,
            progress=False,
            env_overrides=overrides,
        )
        collect_s = time.perf_counter() - t0
        ds = data.Dataset(root)
        lengths = ds.lengths()
        n_steps = int(lengths.sum())
        nbytes = sum(e["bytes"] for e in ds.episodes)
        attempts = ds.meta["n_attempts"]
        sampler = data.Sampler(ds, ("rgb", "spatial_map", "spectrogram", "state"), 8, 1, 100)
        it = sampler.iterate(0)
        next(it)
        t0 = time.perf_counter()
        n = 20
        for _ in range(n):
            next(it)
        bps = n / (time.perf_counter() - t0)
    per_step = nbytes / n_steps
    return {
        "episodes": episodes,
        "attempts": attempts,
        "stored_steps": n_steps,
        "mean_episode_steps": float(lengths.mean()),
        "collect_s_incl_compile": collect_s,
        "bytes_per_step": per_step,
        "paper_li_dataset_gb_at_this_size": per_step
        * PAPER_LI_EPISODES
        * float(lengths.mean())
        / 1e9,
        "paper_li_dataset_gb_at_700_steps": per_step
        * PAPER_LI_EPISODES
        * PAPER_EPISODE_STEPS
        / 1e9,
        "loader_batches_per_s_act_b8": bps,
    }


def _print_projection(title, rows):
    print_table(
        title,
        ["batch", *STAGES, "total (pipeline + expert)"],
        [
            [
                r["batch"],
                *[r["proj"].get(s, float("nan")) / 60 for s in STAGES],
                r["proj"]["total"] / 60,
            ]
            for r in rows
            if "total" in r["proj"]
        ],
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", default="li")
    ap.add_argument("--size", type=int, default=32, help="stored resolution (px)")
    ap.add_argument("--batches", default="1", help="comma-separated batch sizes")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--stages", default=",".join(STAGES), help="subset of " + ",".join(STAGES))
    ap.add_argument("--iterations", type=int, default=30, help="MJX solver iterations (run: 30)")
    ap.add_argument("--ls-iterations", type=int, default=20, help="line search (run: 20)")
    ap.add_argument(
        "--unroll-physics",
        choices=("auto", "on", "off"),
        default="auto",
        help="physics substeps unrolled in the pipeline (auto: as the collector: off)",
    )
    ap.add_argument("--loader-episodes", type=int, default=1, help="0 skips the loader part")
    ap.add_argument("--loader-steps", type=int, default=PAPER_EPISODE_STEPS)
    args = ap.parse_args(argv)
    stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ValueError(f"unknown stages {bad}; valid: {', '.join(STAGES)}")

    import envs
    from envs import expert
    from s2a2_jax.pipeline import ObsConfig, Pipeline

    overrides = {"iterations": args.iterations, "ls_iterations": args.ls_iterations}
    env = envs.make(args.task, **overrides)
    on_cpu = jax.default_backend() == "cpu"
    batches = parse_batches(args.batches)
    # As the collector runs: one environment per call on the CPU (physics substeps as a scan),
    # batches in lock step elsewhere (substeps as a scan there too; "on" measures the unrolled
    # alternative, which avoids a scan nested in the pipeline's scan).
    unroll = {"auto": False if on_cpu else None, "on": True, "off": False}[args.unroll_physics]
    pipe = Pipeline(env, obs_config=ObsConfig(image_size=args.size, unroll_physics=unroll))
    ex = expert.make_expert(env)
    ps1 = jax.jit(pipe.reset)(jax.random.key(0))
    es1 = jax.jit(ex.init)(ps1.env, jax.random.key(1))
    ref = mujoco_c_steps_per_s(env)
    upper = PAPER_LI_EPISODES * PAPER_EPISODE_STEPS
    payload = {
        "task": args.task,
        "size": args.size,
        "solver": overrides,
        "unroll_physics": pipe.unroll_physics,
        "mujoco_c_1core_steps_per_s": ref,
        "paper_li_steps_upper_bound": upper,
        "stages": [],
    }
    rows = []
    for b in batches:
        r = bench_batch(pipe, ex, ps1, es1, b, args.repeat, stages)
        r["proj"] = projection(r, upper)
        payload["stages"].append(r)
        rows.append(r)
        print_table(
            f"collection stages, control steps/s ({args.task}, {args.size} px; MuJoCo C 1 core: "
            f"{ref:,.0f})",
            ["batch", *STAGES, "compile s (max)"],
            [
                [
                    x["batch"],
                    *[x.get(s, float("nan")) for s in STAGES],
                    max(x["compile_s"].values()),
                ]
                for x in rows
            ],
        )
        _print_projection(
            f"projected minutes for the paper's L&I dataset at {upper:,} steps "
            f"({PAPER_LI_EPISODES} x {PAPER_EPISODE_STEPS}, the cap)",
            rows,
        )
        write_json("collect", payload)
    if args.loader_episodes:
        loader = bench_loader(
            args.task, args.size, args.loader_episodes, args.loader_steps, overrides
        )
        payload["loader"] = loader
        # The expert ends episodes early: project with its measured length and success rate
        # (a batch runs until its longest episode ends, so this is a lower bound there).
        expected = (
            PAPER_LI_EPISODES
            * loader["mean_episode_steps"]
            * loader["attempts"]
            / loader["episodes"]
        )
        payload["paper_li_steps_expected"] = expected
        for r in rows:
            r["proj_expected"] = projection(r, expected)
        write_json("collect", payload)
        _print_projection(
            f"projected minutes for the paper's L&I dataset at the expert's length "
            f"({expected:,.0f} steps)",
            [{"batch": r["batch"], "proj": r["proj_expected"]} for r in rows],
        )
        print_table(
            "dataset (collected here end to end, compile included)",
            [
                "episodes",
                "steps",
                "collect s",
                "bytes/step",
                "L&I GB (expert len)",
                "GB (700)",
                "loader batch/s",
            ],
            [
                [
                    loader["episodes"],
                    loader["stored_steps"],
                    loader["collect_s_incl_compile"],
                    loader["bytes_per_step"],
                    loader["paper_li_dataset_gb_at_this_size"],
                    loader["paper_li_dataset_gb_at_700_steps"],
                    loader["loader_batches_per_s_act_b8"],
                ]
            ],
        )
    write_json("collect", payload)


if __name__ == "__main__":
    main()
