"""Re-featurization throughput: seconds per 100 demonstrations of ``s2a2_jax.featurize``.

The featurizer renders the audio of stored source tracks again and runs the front-end at the
update rate (no physics, no cameras), so its cost is ``n_updates x (room render + front-end)``
per episode. This times :class:`s2a2_jax.featurize.Featurizer` on synthetic tracks of
``--steps`` control steps (a localization demonstration is about 280) at ``--size`` px and
extrapolates to 100 demonstrations; the compile is timed apart. Disk writes are not included.

CPU (quick): python benchmarks/featurize.py --size 64 --steps 30 --batch 1
GPU:         python benchmarks/featurize.py --size 224 --steps 280 --batch 16
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._harness import device_label, write_json  # noqa: E402


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64, help="map / spectrogram side (px)")
    ap.add_argument("--steps", type=int, default=30, help="control steps per episode")
    ap.add_argument("--batch", type=int, default=1, help="episodes per call")
    ap.add_argument("--rate", type=int, default=10, help="audio update rate (Hz)")
    ap.add_argument("--n-arrays", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)

    from s2a2_jax.config import RunConfig
    from s2a2_jax.featurize import Featurizer
    from s2a2_jax.workspace import make_pipeline

    cfg = RunConfig(image_size=args.size, audio_rate_hz=args.rate, stage="collect")
    cfg = dataclasses.replace(cfg, audio=dataclasses.replace(cfg.audio, n_arrays=args.n_arrays))
    cfg = cfg.resolve()
    fz = Featurizer(make_pipeline(cfg), args.steps)
    b, t = args.batch, fz.n_steps
    from envs import scene

    x0, y0 = scene.WORKSPACE_CENTER_XY_M
    line = np.linspace([x0 - 0.1, y0, scene.TABLE_Z_M + 0.03], [x0 + 0.1, y0 + 0.1, 0.8], t)
    pos = np.broadcast_to(line, (b, t, 3)).astype(np.float32)
    act = np.ones((b, t), bool)
    sid, off = np.zeros(b, np.int32), np.arange(b, dtype=np.int32) * 997
    t0 = time.perf_counter()
    jax.block_until_ready(fz(pos, act, sid, off))
    compile_s = time.perf_counter() - t0
    runs = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fz(pos, act, sid, off))
        runs.append(time.perf_counter() - t0)
    per_call = min(runs)
    per_episode = per_call / b
    res = {
        "device": device_label(),
        "size_px": args.size,
        "steps_per_episode": t,
        "updates_per_episode": fz.n_updates,
        "batch": b,
        "n_arrays": args.n_arrays,
        "audio_rate_hz": args.rate,
        "compile_and_first_call_s": compile_s,
        "seconds_per_call": per_call,
        "seconds_per_update": per_call / (b * fz.n_updates),
        "seconds_per_100_demos_of_these_steps": 100 * per_episode,
        "seconds_per_100_demos_of_280_steps": 100 * per_call / (b * fz.n_updates) * -(-280 // fz.k),
    }
    for k, v in res.items():
        print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    write_json(f"featurize_{args.size}px", res)
    return res


if __name__ == "__main__":
    main()
