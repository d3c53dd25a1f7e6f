"""Robot-side latency of the exported policies: ``S2A2Policy.select_action`` (front-end + policy).

For each policy (random weights, the ``paper`` preset unless ``--preset``; ``--pi0-preset``
overrides it for pi0, whose paper shapes need ~11 GB per float32 copy), the policy is exported
to a temporary folder and loaded with ``S2A2Policy.from_exported`` (``--in-memory``: the twin is
built from the JAX weights and traced on the device, no files); then, at batch 1, on one
observation of raw sensors (the cameras, the 32-channel 1.0 s audio window, the state):

  frontend    the JAX audio front-end (``real`` preset) on ``--frontend-device`` (default the CPU);
  policy      one chunk from the torch program (``policy.pt``, frozen + optimize_for_inference on
              the CPU; on cuda the twin traced there);
  select      ``select_action`` with a new audio window and a re-plan (the worst step);
  ... cpu     the process CPU time of the same calls (all threads; robust to other load on a
              shared machine, where wall times are inflated);
  jax         reference in the same process: the JAX model's jitted ``sample_actions`` +
              normalization on the default JAX device, in the config's dtype (pi0 paper: bf16;
              the torch twin computes float32); ratio = jax / torch policy.

Usage::

    python benchmarks/export_latency.py                       # CPU, all four, paper preset
    python benchmarks/export_latency.py --pi0-preset quick    # what fits a 23 GB CPU machine
    python benchmarks/export_latency.py --device cuda         # GPU machine (torch on cuda)
    python benchmarks/export_latency.py --device cuda --frontend-device gpu --policies pi0 \
        --in-memory
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

# Before torch is imported: OpenMP threads sleep instead of spinning at barriers (see runner.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# JAX and torch share the GPU: no 75 % preallocation by JAX.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._harness import parse_batches, print_table, time_fn, write_json  # noqa: E402

POLICIES = ("act", "diffusion", "vqbet", "pi0")


def _stats(cfg):
    from policies import base
    from s2a2_jax.export import convert

    data = {k: v for k, v in convert.example_inputs(cfg, 2, 0).items()}
    data["actions"] = np.random.default_rng(0).normal(size=(64, cfg.d_action))
    return base.compute_norm_stats(data)


def _with_cpu_time(fn):
    """``fn`` wrapped to record the process CPU time of each call in ``wrapped.cpu_s``."""

    def wrapped():
        c = time.process_time()
        out = fn()
        wrapped.cpu_s.append(time.process_time() - c)
        return out

    wrapped.cpu_s = []
    return wrapped


def _load(cfg, model, args, tmp):
    import torch

    from s2a2_jax.export import convert
    from s2a2_jax.export.runner import S2A2Policy, _example_inputs

    if not args.in_memory:
        dest = convert.export_model(
            cfg, model, os.path.join(tmp, cfg.name), onnx=False, check=False
        )
        return S2A2Policy.from_exported(dest, device=args.device, frontend_device=args.fe_device)
    meta = convert.export_meta(cfg)
    dev = torch.device(args.device)
    prog = convert.build_program(cfg, model).to(dev)
    example = _example_inputs(meta, dev)
    with torch.no_grad():
        prog = torch.jit.freeze(torch.jit.trace(prog, example, check_trace=False))
    pol = S2A2Policy(meta, prog, device=args.device, frontend_device=args.fe_device)
    pol.warmup(example)
    return pol


def bench_policy(name, args, batch):
    import torch
    from flax import nnx

    import policies
    from policies import base
    from s2a2_jax.export import twins

    kw = {}
    if name == "diffusion" and args.diffusion_sampler == "ddim":
        kw = dict(sampler="ddim", num_inference_steps=args.ddim_steps)
    preset = args.pi0_preset if name == "pi0" and args.pi0_preset else args.preset
    cfg = policies.config(name, preset, args.condition, **kw)
    cfg = cfg.with_norm_stats(_stats(cfg))
    model = cfg.create(jax.random.key(0))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        pol = _load(cfg, model, args, tmp)
    load_s = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    n_mics = len(pol.meta["geometry"]["mic_pos"])
    n_samples = int(round(pol.meta["audio"]["window_s"] * pol.meta["audio"]["fs_hz"]))
    raw = {
        "rgb": rng.integers(0, 256, (cfg.n_cams, *cfg.image_hw, 3), dtype=np.uint8),
        "audio": rng.normal(size=(n_mics, n_samples)).astype(np.float32),
        "state": rng.normal(size=(cfg.d_state,)).astype(np.float32),
    }
    pol.reset()
    pol.select_action(raw)
    cuda = args.device.startswith("cuda")
    sync = (lambda: torch.cuda.synchronize()) if cuda else (lambda: None)
    # from_exported already warmed the program up; the first timed call is reported apart.
    rep = dict(n_repeat=args.repeat, n_warmup=0, sync=False)
    res = {"preset": preset, "dtype_jax": cfg.dtype, "load_s": load_s}
    if pol._frontend is not None:
        st = pol._fe_state
        res["frontend"] = time_fn(lambda: pol._frontend.update(st, raw["audio"]), **rep)
        res["frontend_device"] = pol._frontend.device
    hist = {k: v.repeat_interleave(batch, 0) for k, v in pol.history.hist.items()}
    shapes = twins.noise_shapes(pol.cfg, batch)
    noise = [torch.randn(s, device=args.device) for s in shapes.values()]

    def chunk():
        out = pol.predict_chunk(hist, noise)
        sync()
        return out

    timed_chunk = _with_cpu_time(chunk)
    res["policy"] = time_fn(timed_chunk, **rep)
    res["policy_cpu_ms"] = 1e3 * float(np.median(timed_chunk.cpu_s[1:]))

    def select():
        pol.queue.reset()
        return pol.select_action(raw)

    if batch == 1:
        timed = _with_cpu_time(select)
        res["select"] = time_fn(timed, **rep)
        res["select_cpu_ms"] = 1e3 * float(np.median(timed.cpu_s[1:]))
    if args.partial is not None:  # torch figures first: the JAX reference can be slow
        args.partial[f"{name}/b{batch}"] = res
        write_json(args.out, args.payload)
    obs = {k: jax.numpy.asarray(v.numpy()) for k, v in hist.items()}
    graphdef, state = nnx.split(model)

    @jax.jit
    def jax_chunk(state, obs, key):
        m = nnx.merge(graphdef, state)
        return base.unnormalize_actions(cfg, m.sample_actions(base.normalize_obs(cfg, obs), key))

    key = jax.random.key(0)
    timed_jax = _with_cpu_time(lambda: jax.block_until_ready(jax_chunk(state, obs, key)))
    res["jax"] = time_fn(timed_jax, n_repeat=args.repeat, n_warmup=1)
    res["jax_cpu_ms"] = 1e3 * float(np.median(timed_jax.cpu_s[1:]))
    res["jax_device"] = str(jax.devices()[0].platform)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--policies", default=",".join(POLICIES), help="comma-separated names")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--pi0-preset", default=None, help="preset for pi0 (default: --preset)")
    ap.add_argument("--condition", default="s2a2")
    ap.add_argument("--device", default="cpu", help="torch device: cpu or cuda")
    ap.add_argument(
        "--frontend-device",
        dest="fe_device",
        default="cpu",
        help="JAX platform of the audio front-end: cpu (the robot's CPU) or gpu",
    )
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    ap.add_argument("--batches", default="1", help="policy batch sizes (select_action: batch 1)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--diffusion-sampler", default="ddpm", choices=("ddpm", "ddim"))
    ap.add_argument("--ddim-steps", type=int, default=10)
    ap.add_argument("--in-memory", action="store_true", help="no export files (faster at scale)")
    ap.add_argument("--out", default="export_latency")
    args = ap.parse_args(argv)
    import torch

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    names = [n for n in args.policies.split(",") if n]
    for n in names:
        if n not in POLICIES:
            raise SystemExit(f"unknown policy {n!r}; valid: {list(POLICIES)}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch has no CUDA device here")
    payload = {
        "args": dict(vars(args)),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "results": {},
    }
    rows = []
    args.payload, args.partial = payload, payload["results"]
    for name in names:
        for b in parse_batches(args.batches):
            r = bench_policy(name, args, b)
            payload["results"][f"{name}/b{b}"] = r
            ms = lambda k, r=r: 1e3 * r[k]["median_s"] if k in r else float("nan")
            rows.append(
                [
                    name,
                    r["preset"],
                    b,
                    ms("frontend"),
                    ms("policy"),
                    r["policy_cpu_ms"],
                    ms("select"),
                    r.get("select_cpu_ms", float("nan")),
                    ms("jax"),
                    r["jax_cpu_ms"],
                    ms("jax") / ms("policy"),
                ]
            )
            timings = ", ".join(
                f"{k} {v['median_s'] * 1e3:.1f} ms" for k, v in r.items() if isinstance(v, dict)
            )
            print(f"{name} b{b}: {timings}; load {r['load_s']:.1f} s", flush=True)
            write_json(args.out, payload)  # after every row: a killed run keeps what it measured
    print_table(
        f"export latency ({args.condition}; torch on {args.device}, "
        f"{torch.get_num_threads()} threads; audio front-end JAX on {args.fe_device}; "
        f"jax reference on {jax.devices()[0].platform})",
        [
            "policy",
            "preset",
            "batch",
            "frontend ms",
            "policy ms",
            "policy cpu ms",
            "select_action ms",
            "select cpu ms",
            "jax ms",
            "jax cpu ms",
            "jax/torch",
        ],
        rows,
    )
    write_json(args.out, payload)


if __name__ == "__main__":
    main()
