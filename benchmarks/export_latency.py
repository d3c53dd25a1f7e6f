"""Robot-side latency of the exported policies: ``S2A2Policy.select_action`` (front-end + policy).

For each policy (random weights, the ``paper`` preset unless ``--preset``), the policy is exported
to a temporary folder and loaded with ``S2A2Policy.from_exported``; then, on one observation of
raw sensors (two 224 x 224 cameras, the 32-channel 1.0 s audio window, the state):

  frontend    the JAX audio front-end (``real`` preset) on the CPU;
  policy      one chunk from the torch program (``policy.pt``; on cuda the twin re-traced there);
  select      ``select_action`` with a new audio window and a re-plan (the worst step);
  jax         reference in the same process: the JAX model's jitted ``sample_actions`` +
              normalization on the default JAX device; ratio = jax / policy.

Usage::

    python benchmarks/export_latency.py                       # CPU, act + diffusion, paper preset
    python benchmarks/export_latency.py --device cuda         # GPU machine (torch on cuda)
    python benchmarks/export_latency.py --policies act --threads 2 --batches 1
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._harness import parse_batches, print_table, time_fn, write_json  # noqa: E402


def _stats(cfg):
    from policies import base
    from s2a2_jax.export import convert

    data = {k: v for k, v in convert.example_inputs(cfg, 2, 0).items()}
    data["actions"] = np.random.default_rng(0).normal(size=(64, cfg.d_action))
    return base.compute_norm_stats(data)


def bench_policy(name, args, batch):
    import torch

    import policies
    from policies import base
    from s2a2_jax.export import convert
    from s2a2_jax.export import torch_modules as tm
    from s2a2_jax.export.runner import S2A2Policy

    kw = {}
    if name == "diffusion" and args.diffusion_sampler == "ddim":
        kw = dict(sampler="ddim", num_inference_steps=args.ddim_steps)
    cfg = policies.config(name, args.preset, args.condition, **kw)
    cfg = cfg.with_norm_stats(_stats(cfg))
    model = cfg.create(jax.random.key(0))
    with tempfile.TemporaryDirectory() as tmp:
        dest = convert.export_model(cfg, model, os.path.join(tmp, name), onnx=False, check=False)
        pol = S2A2Policy.from_exported(dest, device=args.device)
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
    sync = (lambda: torch.cuda.synchronize()) if args.device.startswith("cuda") else (lambda: None)
    # TorchScript profiles and re-optimizes the graph over the first calls: warm up 3 times.
    rep = dict(n_repeat=args.repeat, n_warmup=3, sync=False)
    res = {}
    if pol._frontend is not None:
        st = pol._fe_state
        res["frontend"] = time_fn(lambda: pol._frontend.update(st, raw["audio"]), **rep)
    hist = {k: v.repeat_interleave(batch, 0) for k, v in pol.history.hist.items()}
    shapes = tm.noise_shapes(pol.cfg, batch)
    noise = [torch.randn(s, device=args.device) for s in shapes.values()]

    def chunk():
        out = pol.predict_chunk(hist, noise)
        sync()
        return out

    res["policy"] = time_fn(chunk, **rep)

    def select():
        pol.queue.reset()
        return pol.select_action(raw)

    if batch == 1:
        res["select"] = time_fn(select, **rep)
    obs = {k: jax.numpy.asarray(v.numpy()) for k, v in hist.items()}

    @jax.jit
    def jax_chunk(obs, key):
        c = model.sample_actions(base.normalize_obs(cfg, obs), key)
        return base.unnormalize_actions(cfg, c)

    res["jax"] = time_fn(jax_chunk, obs, jax.random.key(0), n_repeat=args.repeat, n_warmup=1)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--policies", default="act,diffusion", help="comma-separated policy names")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--condition", default="s2a2")
    ap.add_argument("--device", default="cpu", help="torch device: cpu or cuda")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    ap.add_argument("--batches", default="1", help="policy batch sizes (select_action: batch 1)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--diffusion-sampler", default="ddpm", choices=("ddpm", "ddim"))
    ap.add_argument("--ddim-steps", type=int, default=10)
    ap.add_argument("--out", default="export_latency")
    args = ap.parse_args(argv)
    import torch

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    names = [n for n in args.policies.split(",") if n]
    rows, payload = (
        [],
        {"args": vars(args), "torch_threads": torch.get_num_threads(), "results": {}},
    )
    for name in names:
        for b in parse_batches(args.batches):
            r = bench_policy(name, args, b)
            payload["results"][f"{name}/b{b}"] = r
            ms = lambda k, r=r: 1e3 * r[k]["median_s"] if k in r else float("nan")
            rows.append(
                [
                    name,
                    b,
                    ms("frontend"),
                    ms("policy"),
                    ms("select"),
                    ms("jax"),
                    ms("jax") / ms("policy"),
                ]  # fmt: skip
            )
            print(
                f"{name} b{b}: "
                + ", ".join(f"{k} {v['median_s'] * 1e3:.1f} ms" for k, v in r.items())
            )
    print_table(
        f"export latency ({args.preset}, {args.condition}, torch on {args.device})",
        ["policy", "batch", "frontend ms", "policy ms", "select_action ms", "jax ms", "jax/torch"],
        rows,
    )
    write_json(args.out, payload)


if __name__ == "__main__":
    main()
