"""Demonstration-collection throughput, stage by stage, and the dataset loader's batches/s.

For each batch size, control steps per second of:
  physics   ``env.step`` (MJX, n_substeps physics steps per control step), vmapped;
  cameras   both cameras rendered at the stored resolution (``envs.render``);
  audio     one 0.1 s block for 32 microphones (``audio.room`` streaming), counted per control
            step at the 10 Hz update (one block every 3 control steps);
  frontend  the whole audio front-end on the 1.0 s window, likewise per control step;
  pipeline  the complete ``Pipeline.step`` (all of the above) in a ``lax.scan`` of 3 steps;
and, in the same run, MuJoCo's C engine stepping the same model on one core (reference for the
physics column). Then the loader: batches per second of ``data.Sampler`` (ACT's window shapes) over
a dataset collected here with the expert, with the bytes per stored step and the size this gives
for the paper's largest setting (200 episodes x 700 steps at 224 px).

Usage::

    python benchmarks/collect.py                                  # CPU defaults (small)
    python benchmarks/collect.py --batches 64,256,1024 --size 224 # GPU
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


def _stack(tree, b):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (b, *x.shape)).copy(), tree)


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


def bench_stages(task: str, size: int, batches, n_repeat: int):
    import envs
    from s2a2_jax.pipeline import ObsConfig, Pipeline

    env = envs.make(task)
    pipe = Pipeline(env, obs_config=ObsConfig(image_size=size))
    ps1 = jax.jit(pipe.reset)(jax.random.key(0))
    ref = mujoco_c_steps_per_s(env)
    rows, out = [], []
    for b in batches:
        ps = _stack(ps1, b)
        act = jnp.broadcast_to(ps1.env.data.qpos[:9], (b, 9))
        r = {"batch": b}
        f_phys = jax.jit(jax.vmap(env.step))
        r["physics"] = b / time_fn(f_phys, ps.env, act, n_repeat=n_repeat)["median_s"]
        f_cam = jax.jit(jax.vmap(lambda s: envs.render(env, s, (size, size))))
        r["cameras"] = b / time_fn(f_cam, ps.env, n_repeat=n_repeat)["median_s"]
        window = jnp.zeros((b, pipe.geometry.n_mics, pipe.window_samples), jnp.float32)
        f_audio = jax.jit(
            jax.vmap(lambda st, e, t, o: pipe._audio_update(st, ps1.frontend, e, t, o)[0])
        )
        t_audio = time_fn(
            f_audio,
            ps.stream,
            ps.env,
            jnp.zeros((b,), jnp.int32),
            ps.sound_offset,
            n_repeat=n_repeat,
        )["median_s"]
        f_fe = jax.jit(pipe.frontend.update)
        fe_state = pipe.frontend.init(b)
        t_fe = time_fn(f_fe, fe_state, window + 1e-3, n_repeat=n_repeat)["median_s"]
        k = pipe.obs_config.steps_per_audio_update
        r["audio"] = k * b / max(t_audio - 0.0, 1e-12)
        r["frontend"] = k * b / t_fe

        def three(ps, a, k=k):
            def body(ps, _):
                ps, obs = jax.vmap(pipe.step)(ps, a)
                return ps, obs["state"][:, 0]

            return jax.lax.scan(body, ps, None, length=k)

        f_pipe = jax.jit(three)
        r["pipeline"] = k * b / time_fn(f_pipe, ps, act, n_repeat=n_repeat)["median_s"]
        r["mujoco_c_1core"] = ref
        r["pipeline_vs_c"] = r["pipeline"] / ref
        out.append(r)
        rows.append(
            [
                b,
                r["physics"],
                r["cameras"],
                r["audio"],
                r["frontend"],
                r["pipeline"],
                ref,
                r["pipeline_vs_c"],
            ]
        )
        print_table(
            f"collection stages, control steps/s ({task}, {size} px)",
            [
                "batch",
                "physics",
                "cameras",
                "audio",
                "frontend",
                "pipeline",
                "MuJoCo C 1 core",
                "pipeline / C",
            ],
            rows,
        )
    return out


def bench_loader(task: str, size: int, episodes: int, collect_batch: int, steps: int):
    from s2a2_jax import data

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        root = data.collect(
            task,
            episodes,
            0,
            os.path.join(tmp, "ds"),
            image_size=size,
            episode_steps=steps,
            batch=collect_batch,
            progress=False,
        )
        collect_s = time.perf_counter() - t0
        ds = data.Dataset(root)
        n_steps = int(ds.lengths().sum())
        nbytes = sum(e["bytes"] for e in ds.episodes)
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
        "stored_steps": n_steps,
        "collect_s": collect_s,
        "bytes_per_step": per_step,
        "paper_li_dataset_gb_at_this_size": per_step * 200 * 700 / 1e9,
        "loader_batches_per_s_act_b8": bps,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--task", default="li")
    ap.add_argument("--size", type=int, default=32, help="stored resolution (px)")
    ap.add_argument("--batches", default="1,4", help="comma-separated batch sizes")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--loader-episodes", type=int, default=2, help="0 skips the loader part")
    ap.add_argument("--loader-steps", type=int, default=700)
    args = ap.parse_args(argv)
    stages = bench_stages(args.task, args.size, parse_batches(args.batches), args.repeat)
    payload = {"task": args.task, "size": args.size, "stages": stages}
    if args.loader_episodes:
        loader = bench_loader(
            args.task, args.size, args.loader_episodes, args.loader_episodes, args.loader_steps
        )
        payload["loader"] = loader
        print_table(
            "dataset",
            ["episodes", "steps", "collect s", "bytes/step", "paper L&I GB", "loader batch/s"],
            [
                [
                    loader["episodes"],
                    loader["stored_steps"],
                    loader["collect_s"],
                    loader["bytes_per_step"],
                    loader["paper_li_dataset_gb_at_this_size"],
                    loader["loader_batches_per_s_act_b8"],
                ]
            ],
        )
    write_json("collect", payload)


if __name__ == "__main__":
    main()
