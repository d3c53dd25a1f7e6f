"""Program size and compile time of a policy's training step and inference, from shapes alone.

For each policy at a preset and input condition: the trainer's training step (the one
``Trainer.fit`` runs, ``--n-seeds`` vmapped seeds, global batch ``--batch``) and the policy's
``sample_actions`` at ``--infer-batch`` are lowered from abstract shapes (nothing is allocated,
nothing runs), their StableHLO ops counted, then compiled by XLA for this machine's default
backend, and XLA's memory per device read from the compiled program.

The pi0-style policy runs its backbone and ViT layers in one ``lax.scan`` each
(``policies.pi0_blocks.LayerStack``). Its reference row, ``layers=unrolled``, lowers the same
model with the scan fully unrolled (``LayerStack.unroll = True``): every layer in the program,
as the Python loop over layers before the scan had it. The printed ratio is unrolled / scanned.

Usage::

    python benchmarks/compile_time.py                                 # pi0, tiny preset
    python benchmarks/compile_time.py --preset paper --batch 4        # pi0 at the paper preset
    python benchmarks/compile_time.py --preset paper --policies act,pi0 --skip-compile
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

import policies  # noqa: E402
from benchmarks._harness import parse_policies, print_table, write_json  # noqa: E402
from benchmarks.policy_step import infer_program, memory_of  # noqa: E402
from policies.pi0_blocks import LayerStack  # noqa: E402
from s2a2_jax.train import Trainer  # noqa: E402

LAYERS = ("scan", "unrolled")


def count_ops(lowered) -> int:
    """StableHLO operations in a lowered program's text (one per line that applies one)."""
    return sum(1 for line in lowered.as_text().splitlines() if "stablehlo." in line)


def program_row(lower, compile_too: bool) -> dict:
    """Lowering time and op count of ``lower()``; with ``compile_too`` its XLA compile time and
    memory per device."""

    jax.clear_caches()  # a jitted step traced before (other layers setting) is not reused
    t0 = time.perf_counter()
    lowered = lower()
    row = {"lower_s": time.perf_counter() - t0, "stablehlo_ops": count_ops(lowered)}
    if compile_too:
        t0 = time.perf_counter()
        compiled = lowered.compile()
        row["compile_s"] = time.perf_counter() - t0
        row["memory"] = memory_of(compiled)
    return row


def train_lowering(cfg, n_seeds: int, batch_size: int):
    """A thunk lowering the trainer's step for ``n_seeds`` seeds at ``batch_size``."""
    tr = Trainer(cfg, seeds=range(n_seeds), devices=jax.devices()[:1], progress=False)
    lay = tr.layout()
    batch = jax.eval_shape(lambda k: cfg.fake_batch(batch_size, k), jax.random.key(0))
    if n_seeds > 1:
        batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct((n_seeds, *x.shape), x.dtype), batch)
    return lambda: tr.step_fn().lower(lay["state"], lay["opt_state"], batch, tr.train_keys)


def infer_lowering(cfg, batch_size: int):
    """A thunk lowering ``sample_actions`` of one model at ``batch_size`` (from shapes)."""
    f, args = infer_program(cfg, batch_size, abstract=True)
    return lambda: f.lower(*args)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policies", default="pi0", help="comma-separated policy names")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--condition", default="s2a2")
    p.add_argument("--batch", type=int, default=4, help="global training batch")
    p.add_argument("--infer-batch", type=int, default=1)
    p.add_argument("--n-seeds", type=int, default=1)
    p.add_argument(
        "--layers", default="scan,unrolled", help=f"pi0 rows, comma-separated of {LAYERS}"
    )
    p.add_argument("--skip-compile", action="store_true", help="lower and count only")
    p.add_argument("--skip-infer", action="store_true")
    p.add_argument("--out", default="compile_time")
    a = p.parse_args(argv)
    layers = [x for x in a.layers.split(",") if x]
    bad = [x for x in layers if x not in LAYERS]
    if bad or not layers:
        p.error(f"--layers {a.layers!r}: allowed values are {', '.join(LAYERS)}")
    for name, v in (("--batch", a.batch), ("--infer-batch", a.infer_batch)):
        if v < 1:
            p.error(f"{name} must be >= 1, got {v}")
    if a.n_seeds < 1:
        p.error(f"--n-seeds must be >= 1, got {a.n_seeds}")
    try:
        names = parse_policies(a.policies)
    except ValueError as e:
        p.error(str(e))

    payload = {
        "preset": a.preset,
        "condition": a.condition,
        "batch": a.batch,
        "infer_batch": a.infer_batch,
        "n_seeds": a.n_seeds,
        "backend": jax.default_backend(),
        "rows": [],
    }
    for name in names:
        cfg = policies.config(name, a.preset, a.condition)
        for lay in layers if name == "pi0" else ["-"]:
            LayerStack.unroll = lay == "unrolled" or 1
            try:
                programs = [("train", lambda cfg=cfg: train_lowering(cfg, a.n_seeds, a.batch))]
                if not a.skip_infer:
                    programs.append(("infer", lambda cfg=cfg: infer_lowering(cfg, a.infer_batch)))
                for what, make in programs:
                    row = {"policy": name, "layers": lay, "program": what}
                    row |= program_row(make(), not a.skip_compile)
                    payload["rows"].append(row)
                    write_json(a.out, payload)
                    extra = f", compiled in {row['compile_s']:.1f} s" if "compile_s" in row else ""
                    print(
                        f"{name} {what} layers={lay}: {row['stablehlo_ops']:,} StableHLO ops "
                        f"(lowered in {row['lower_s']:.1f} s{extra})",
                        flush=True,
                    )
            finally:
                LayerStack.unroll = 1
    rows = payload["rows"]
    ratios = []
    for what in ("train", "infer"):
        sc = [r for r in rows if (r["policy"], r["layers"], r["program"]) == ("pi0", "scan", what)]
        un = [
            r for r in rows if (r["policy"], r["layers"], r["program"]) == ("pi0", "unrolled", what)
        ]
        if sc and un:
            r = {"program": what, "ops_ratio": un[0]["stablehlo_ops"] / sc[0]["stablehlo_ops"]}
            if "compile_s" in sc[0]:
                r["compile_ratio"] = un[0]["compile_s"] / sc[0]["compile_s"]
            ratios.append(r)
    payload["unrolled_over_scan"] = ratios
    write_json(a.out, payload)
    cols = ["policy", "layers", "program", "stablehlo_ops", "lower_s"]
    if not a.skip_compile:
        cols.append("compile_s")
    print_table("compile time", cols, [[r.get(c, "") for c in cols] for r in rows])
    for r in ratios:
        line = f"pi0 {r['program']}: unrolled / scan = {r['ops_ratio']:.2f}x ops"
        if "compile_ratio" in r:
            line += f", {r['compile_ratio']:.2f}x compile time"
        print(line)


if __name__ == "__main__":
    main()
