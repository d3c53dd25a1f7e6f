"""Environment-updates per second of the streaming room renderer vs. pyroomacoustics.

One environment-update = one 0.1 s block (1600 samples at 16 kHz) for 32 microphones (the paper's
four 8-microphone arrays) in the 10 x 10 x 3 m room at reflection order 3: the RIRs for the
source's current position, the block convolved with them, the reverberant tail carried (overlap-
add) and the 1.0 s ring buffer updated (`audio.room.render_block`, vmapped over environments).

The reference, in the same process on one core (``pra.constants.set("num_threads", 1)``):
pyroomacoustics 0.10.1 doing the same update for one environment: build the ShoeBox with the
source (carrying the block) and the 32 microphones, ``simulate()`` (ISM + RIRs + convolution; the
full convolution output is the block plus its tail). HPF off, as in the oracle tests.

Two ratios per batch, because a shared machine is noisy: ``x pra`` compares the JAX median with
the reference timed in its own loop just before; ``alt:`` columns time the two alternately (one
JAX batch, a 50 ms pause, one pyroomacoustics update, repeated) so that load changes hit both.

Usage::

    python benchmarks/audio_render.py                         # quick CPU defaults
    python benchmarks/audio_render.py --batches 1,16,256,1024,4096   # GPU
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from audio import room as R  # noqa: E402
from audio import sources  # noqa: E402
from audio.arrays import sim_layout  # noqa: E402
from benchmarks._harness import parse_batches, print_table, time_fn, write_json  # noqa: E402

HOP = 1600


def state_bytes(state) -> int:
    return int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state)))


def make_batch(room, mic_pos, batch: int, seed: int = 0):
    """Batched states, source positions near the workspace, activity flags and signal blocks."""
    rng = np.random.default_rng(seed)
    one = R.init_stream(room, mic_pos, hop=HOP, window_s=1.0)
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)).copy(), one)
    src = rng.uniform([4.6, 4.6, 0.76], [5.4, 5.4, 1.3], (batch, 3)).astype(np.float32)
    sound = sources.sound_a(seed, room.fs)
    starts = jnp.asarray(rng.integers(0, len(sound), batch), jnp.int32)
    blocks = jax.vmap(lambda s: sources.loop_block(sound, s, HOP))(starts)
    return states, jnp.asarray(src), jnp.ones((batch,), bool), blocks, state_bytes(one)


def make_jax_update(room, mic_pos, batch: int):
    """A no-argument function doing one batched update (the state is carried and donated)."""
    states, src, active, blocks, _ = make_batch(room, mic_pos, batch)
    step = jax.jit(
        jax.vmap(functools.partial(R._render_block_core, room)),  # validated once, below
        donate_argnums=0,
    )
    R.render_block(room, jax.tree_util.tree_map(lambda x: x[0], states), src[0], True, blocks[0])
    holder = {"s": states}

    def update():
        holder["s"], out = step(holder["s"], src, active, blocks)
        return out

    return update


def make_pra_update(mic_pos, seed: int = 0):
    """A no-argument function doing the same update for one environment with pyroomacoustics."""
    import pyroomacoustics as pra

    pra.constants.set("rir_hpf_enable", False)
    pra.constants.set("num_threads", 1)
    rng = np.random.default_rng(seed)
    block = sources.sound_a(seed)[8000 : 8000 + HOP].astype(np.float64)
    mics = np.asarray(mic_pos, np.float64).T

    def update():
        src = rng.uniform([4.6, 4.6, 0.76], [5.4, 5.4, 1.3])
        r = pra.ShoeBox([10.0, 10.0, 3.0], fs=16000, materials=pra.Material(0.3), max_order=3)
        r.add_source(src, signal=block)
        r.add_microphone_array(mics)
        r.simulate()
        return r.mic_array.signals

    update()
    return update


def interleaved(jax_update, pra_update, rounds: int):
    """Median seconds of one JAX update and of one pyroomacoustics update, timed alternately so
    that a shared, noisy machine slows both alike."""
    jt, pt = [], []
    for _ in range(rounds):
        t = time.perf_counter()
        jax.block_until_ready(jax_update())
        jt.append(time.perf_counter() - t)
        time.sleep(0.05)  # let XLA's worker threads stop spinning before timing the reference
        t = time.perf_counter()
        pra_update()
        pt.append(time.perf_counter() - t)
    return float(np.median(jt)), float(np.median(pt))


def main(argv=None):
    on_gpu = jax.default_backend() != "cpu"
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--batches",
        default="1,16,256,1024,4096" if on_gpu else "1,4,16,64",
        help="comma-separated numbers of environments",
    )
    p.add_argument("--n-repeat", type=int, default=20 if on_gpu else 5, help="timed JAX runs")
    p.add_argument("--pra-repeat", type=int, default=20, help="timed pyroomacoustics updates")
    p.add_argument(
        "--rounds", type=int, default=20 if on_gpu else 8, help="interleaved JAX/pra rounds"
    )
    p.add_argument("--name", default="audio_render", help="results/<name>.json")
    args = p.parse_args(argv)
    batches = parse_batches(args.batches)

    room = R.ShoeBox((10.0, 10.0, 3.0), absorption=0.3, max_order=3, fs=16000)
    mic_pos = sim_layout().mic_pos  # (32, 3)
    pra_update = make_pra_update(mic_pos)
    rows, results, pra_times = [], [], []
    for b in batches:
        pra_sep = time_fn(pra_update, n_repeat=args.pra_repeat, n_warmup=1, sync=False)
        jax_update = make_jax_update(room, mic_pos, b)
        t = time_fn(jax_update, n_repeat=args.n_repeat, n_warmup=1)
        jax_s, pra_s = interleaved(jax_update, pra_update, args.rounds)
        pra_times.append(pra_sep["median_s"])
        ups = b / t["median_s"]
        ratio_sep = ups * pra_sep["median_s"]
        ratio_int = b / jax_s * pra_s
        rows.append(
            [
                b,
                t["median_s"] * 1e3,
                t["compile_s"],
                ups,
                pra_sep["median_s"] * 1e3,
                ratio_sep,
                jax_s * 1e3,
                pra_s * 1e3,
                ratio_int,
            ]
        )
        results.append(
            {
                "batch": b,
                **t,
                "env_updates_per_s": ups,
                "pra_median_s_per_update": pra_sep["median_s"],
                "ratio_vs_pra": ratio_sep,
                "interleaved": {
                    "jax_median_s": jax_s,
                    "pra_median_s_per_update": pra_s,
                    "ratio_vs_pra": ratio_int,
                },
            }
        )
        print(
            f"batch {b}: {ups:,.0f} env-updates/s ({ratio_sep:.2f}x pyroomacoustics timed just "
            f"before; {ratio_int:.2f}x timed alternately)"
        )
    pra_s = float(np.median(pra_times))
    pra_ups = 1.0 / pra_s
    print_table(
        "audio_render: one 0.1 s block, 32 mics, order 3 (pyroomacoustics "
        f"median {pra_ups:,.1f} updates/s on one core)",
        [
            "batch",
            "median ms",
            "compile s",
            "env-updates/s",
            "pra ms",
            "x pra",
            "alt: ms",
            "alt: pra ms",
            "alt: x pra",
        ],
        rows,
    )
    write_json(
        args.name,
        {
            "config": {
                "room_m": room.size_m,
                "max_order": room.max_order,
                "n_images": room.n_images,
                "n_taps": room.n_taps,
                "n_mics": int(mic_pos.shape[0]),
                "hop": HOP,
                "window_s": 1.0,
                "state_bytes_per_env": state_bytes(R.init_stream(room, mic_pos, hop=HOP)),
            },
            "pyroomacoustics": {"median_s_per_update": pra_s, "updates_per_s": pra_ups},
            "jax": results,
        },
    )


if __name__ == "__main__":
    main()
