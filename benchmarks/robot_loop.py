"""The robot's 30 Hz control loop on a replayed session: loop period and policy-call latency.

An ACT policy (random weights; ``--preset``, default ``paper``) is exported with the ``real``
front-end and the shipped ``real_rectangle`` layout, loaded with the paper's robot execution
(``chunk_steps=30``, no temporal ensembling) and run on a recorded session: the 32-channel WAV
through ``audio.replay.FileSource`` in real time (features on their own thread at 10 Hz,
``s2a2_jax.export.planner.AudioThread``) and the stored camera frames and states at 30 Hz, the
next chunk planned on a worker thread (``ChunkExecutor``; ``--sync`` plans in the loop instead).
A session folder (``--session``: ``audio.wav`` + ``frames.npz`` with ``rgb`` (T, n_cams, H, W, 3)
uint8 and ``state`` (T, 9)) is replayed as given; without one, a synthetic session (noise
recording, random frames) of ``--seconds`` is written first.

Reported: control-loop period (time between loop iterations, mean / p99 / max; also without
the first period, which waits for the first plan: ``period_steady``), the step
latency (``ChunkExecutor.step``), plan latency (one chunk), front-end latency (one window), late
plans and the audio source's counters. Usage::

    python benchmarks/robot_loop.py                              # paper config, CPU
    python benchmarks/robot_loop.py --preset quick --seconds 10  # reduced config
    python benchmarks/robot_loop.py --device cuda --frontend-device gpu
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from s2a2_jax.export import runner  # first: sets OMP_WAIT_POLICY before torch loads


def _stats_ms(xs) -> dict:
    a = np.asarray(xs, np.float64) * 1e3
    if not a.size:
        return {}
    return {
        "mean_ms": float(a.mean()),
        "p50_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "n": int(a.size),
    }


def export_act(preset: str, condition: str, dest: Path) -> Path:
    """ACT of ``preset`` (random weights, statistics from random data) exported with the
    ``real`` front-end record at its map size and the ``real_rectangle`` layout."""
    import jax

    import policies
    from audio import arrays, frontend
    from policies import base
    from s2a2_jax import frontend_record
    from s2a2_jax.export import convert

    cfg = policies.config("act", preset, condition)
    data = {k: np.asarray(v) for k, v in convert.example_inputs(cfg, 4, 7).items()}
    data["actions"] = np.random.default_rng(0).normal(0.0, 1.0, (64, cfg.d_action))
    cfg = cfg.with_norm_stats(base.compute_norm_stats(data))
    ac = dataclasses.replace(
        frontend.AudioConfig.preset("real"),
        map_height=cfg.map_hw[0],
        map_width=cfg.map_hw[1],
        spec_height=cfg.spec_hw[0],
        spec_width=cfg.spec_hw[1],
    )
    rec = frontend_record.make(ac, arrays.real_layout(), "real_rectangle", "benchmark")
    model = cfg.create(jax.random.key(0))
    return convert.export_model(cfg, model, dest, onnx=False, check=False, frontend=rec)


def write_session(folder: Path, seconds: float, meta: dict) -> Path:
    """A synthetic session: 32-channel noise + tone recording and random frames at 30 Hz."""
    import soundfile as sf

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    n = int(16000 * (seconds + 1.0))
    t = np.arange(n) / 16000
    x = 0.01 * rng.normal(size=(n, 32)) + 0.1 * np.sin(2 * np.pi * 800 * t)[:, None]
    sf.write(str(folder / "audio.wav"), x.astype(np.float32), 16000, subtype="PCM_24")
    rgb_shape = meta["inputs"]["rgb"][2:]
    steps = int(seconds * 30)
    np.savez(
        folder / "frames.npz",
        rgb=rng.integers(0, 256, (steps, *rgb_shape), dtype=np.uint8),
        state=rng.normal(size=(steps, meta["inputs"]["state"][-1])).astype(np.float32),
    )
    return folder


def run_loop(pol, session: Path, args) -> dict:
    """Replays ``session`` through ``pol`` at 30 Hz; returns the figures."""
    from audio import calibration
    from audio.replay import FileSource
    from s2a2_jax.export.planner import AudioThread, ChunkExecutor

    setup = calibration.load_setup("real_rectangle")
    frames = np.load(session / "frames.npz")
    rgb, state = frames["rgb"], frames["state"]
    ex = ChunkExecutor(pol, lead_steps=args.lead_steps, asynchronous=not args.sync)
    audio_thread = None
    if pol.frontend_config is not None:
        src = FileSource(
            session / "audio.wav", setup, window_s=pol.frontend_config.window_s, realtime=True
        )
        pol.attach_source(src)
        audio_thread = AudioThread(pol).start()
        while audio_thread.updates == 0:  # the first features (one hop, 0.1 s) before acting
            if audio_thread.ended.is_set():
                raise RuntimeError(f"audio thread ended: {audio_thread.last_error}")
            time.sleep(0.005)
    period, step_s = [], []
    dt = 1.0 / 30
    t_next = time.perf_counter()
    last = None
    for i in range(len(rgb)):
        now = time.perf_counter()
        if last is not None:
            period.append(now - last)
        last = now
        t0 = time.perf_counter()
        a = ex.step({"rgb": rgb[i], "state": state[i]})
        step_s.append(time.perf_counter() - t0)
        assert np.all(np.isfinite(a))
        t_next += dt
        time.sleep(max(0.0, t_next - time.perf_counter()))
        if time.perf_counter() > t_next + dt:  # hopelessly late: do not try to catch up
            t_next = time.perf_counter()
    ex.close()
    # The first step has no chunk to execute yet and plans in the loop (the robot holds still
    # until the first plan lands); ``period_steady`` leaves that one period out.
    out = {
        "period": _stats_ms(period),
        "period_steady": _stats_ms(period[1:]),
        "step": _stats_ms(step_s),
    }
    out["executor"] = ex.stats.as_dict()
    out["plan"] = _stats_ms(ex.stats.plan_latency_s)
    if audio_thread is not None:
        audio_thread.stop()
        out["frontend"] = _stats_ms(audio_thread.update_latency_s)
        out["audio_updates"] = audio_thread.updates
        out["audio_errors"] = audio_thread.errors
        out["source"] = pol.source.stats.as_dict()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--condition", default="s2a2")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--session", type=Path, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--frontend-device", default="cpu")
    p.add_argument("--lead-steps", type=int, default=20)
    p.add_argument("--chunk-steps", type=int, default=runner.ROBOT_CHUNK_STEPS)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--sync", action="store_true", help="plan in the loop (no worker thread)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        dest = export_act(args.preset, args.condition, tmp / "export")
        export_s = time.perf_counter() - t
        pol = runner.S2A2Policy.from_exported(
            dest,
            device=args.device,
            frontend_device=args.frontend_device,
            threads=args.threads,
            chunk_steps=args.chunk_steps,
        )
        session = args.session or write_session(tmp / "session", args.seconds, pol.meta)
        res = run_loop(pol, session, args)
    res.update(
        preset=args.preset,
        condition=args.condition,
        device=str(pol.device),
        asynchronous=not args.sync,
        chunk_steps=args.chunk_steps,
        lead_steps=args.lead_steps,
        export_s=export_s,
    )
    print(json.dumps(res, indent=1))
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
