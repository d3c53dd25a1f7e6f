"""Training steps/s and inference latency of the policies, with XLA FLOPs and utilization.

For each policy and input condition at a preset (``paper`` on the GPU): one jitted AdamW/Adam
training step ``(params, opt_state, rest, batch, key) -> (params, opt_state, rest, loss)`` with
the parameters and optimizer state donated, and one jitted ``sample_actions`` (a chunk; for
Diffusion the full 100-step DDPM loop). MFU = the program's matmul and convolution FLOPs
(``matmul_flops``, counted from its jaxpr with every ``lax.scan`` step: :mod:`benchmarks._flops`)
/ median time / the device's dense peak for the dtype (H100 SXM: 989 TFLOP/s bf16, 495 TFLOP/s
TF32; unknown devices: not reported). XLA's own count (``flops``, ``utilization`` in the JSON)
counts a ``lax.scan``/while body once, so for Diffusion's sampling (a 100-step loop), the
pi0-style policy (its layers in a scan) and its Euler sampler it is a fraction of the work.
``--count-only`` counts the FLOPs from shapes alone, without a device.
``compile_s`` in the JSON is the first call after an explicit AOT compile,
whose own wall time is ``aot_compile_s``. ``median ms`` waits for each step before timing the
next; ``pipelined ms`` (``pipelined_s``) dispatches ``n_repeat`` steps back to back and waits
once, as a training loop does: where it is lower, the host's dispatch of a step was part of
the median. ``XLA_FLAGS`` is recorded in the JSON (compare runs with and without a flag).
``memory GB`` is the training program's device memory from XLA's buffer assignment (arguments,
outputs and temporaries less the donated buffers reused); with ``--n-seeds 3`` the step trains
3 vmapped seeds, as the trainer does, and a program larger than the device is compiled from
abstract shapes and recorded with its memory, not run.

Each row is printed as soon as it is measured and the results JSON is rewritten after every row
(a run cut short keeps what it measured); a row that fails (e.g. out of memory) records its error
and the run goes on.

Reference (:data:`LEROBOT_H100_ACT`): LeRobot 0.6.1's ACT at the paper's config (two 224 x 224
cameras, chunk 100, fp32, baseline inputs) on one H100, eager; the target is 3x faster than it.
Ratios are printed for ACT when the device is an H100 and the preset is ``paper``.

Usage::

    python benchmarks/policy_step.py                                  # CPU: tiny preset
    python benchmarks/policy_step.py --preset paper --policies act --conditions baseline,s2a2 \\
        --batch 8,64 --infer-batch 8 --dtype float32,bfloat16           # GPU
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402
from flax import nnx  # noqa: E402

import policies  # noqa: E402
from benchmarks._flops import FlopCount, matmul_flops  # noqa: E402
from benchmarks._harness import parse_batches, print_table, time_fn, write_json  # noqa: E402
from policies import base  # noqa: E402
from policies.encoders import convolutions_as_matmuls, traced_as_matmuls  # noqa: E402
from s2a2_jax import vocab  # noqa: E402

#: LeRobot 0.6.1's ACT on one H100 (eager): ms per training step and per inferred chunk, by batch.
LEROBOT_H100_ACT = {"train_ms": {8: 45.8, 64: 75.6}, "infer_ms": {8: 12.5}}
PEAK_TFLOPS = {  # dense, per device kind substring: (tf32/fp32 matmul, bf16)
    "H100": (494.7, 989.4),
    "H200": (494.7, 989.4),
    "A100": (156.0, 312.0),
}


def peak_tflops(dtype: str) -> float | None:
    kind = jax.devices()[0].device_kind
    for k, (tf32, bf16) in PEAK_TFLOPS.items():
        if k in kind:
            return bf16 if dtype == "bfloat16" else tf32
    return None


def flops_of(compiled) -> float | None:
    try:
        ca = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - some backends do not report
        return None
    if isinstance(ca, list | tuple):
        ca = ca[0] if ca else {}
    f = (ca or {}).get("flops")
    return float(f) if f is not None and f > 0 else None


def make_optimizer(cfg, flat: bool = False) -> optax.GradientTransformation:
    """The policy's optimizer; ``flat``: the same updates on all parameters concatenated into
    one vector (``optax.flatten``: a few large kernels instead of a few per parameter)."""
    o = cfg.optimizer
    opt = optax.adamw if o.name == "adamw" else optax.adam
    kw = dict(b1=o.betas[0], b2=o.betas[1], eps=o.eps)
    if o.name == "adamw":
        kw["weight_decay"] = o.weight_decay
    tx = optax.chain(optax.clip_by_global_norm(o.grad_clip_norm), opt(o.lr, **kw))
    return optax.flatten(tx) if flat else tx


#: Steps recorded by ``--trace-dir`` (pass ``--calls 3`` to ``benchmarks.trace_ops``).
TRACED_CALLS = 3


def memory_of(compiled) -> dict | None:
    """The compiled program's device memory from XLA's buffer assignment: its arguments,
    outputs and temporaries, less the donated arguments its outputs reuse (``total_bytes``)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - some backends do not report
        return None
    if m is None:
        return None
    keys = ("argument", "output", "temp", "alias", "generated_code")
    out = {f"{k}_bytes": int(getattr(m, f"{k}_size_in_bytes", 0) or 0) for k in keys}
    out["total_bytes"] = (
        out["argument_bytes"] + out["output_bytes"] + out["temp_bytes"] - out["alias_bytes"]
    )
    return out


def device_memory_limit() -> int | None:
    """Bytes the first device's allocator may use (None where the backend does not say)."""
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001
        return None
    return stats.get("bytes_limit")


def _train_program(
    cfg,
    batch_size,
    flat_optimizer=False,
    n_seeds=1,
    abstract=False,
    seed_batching=vocab.DEFAULT_SEED_BATCHING,
):
    """The jitted training step and its arguments: ``(jstep, args, batch, key, init)``.

    ``args`` are arrays for one seed, unless ``abstract``; for ``n_seeds`` > 1 or with
    ``abstract`` they are shapes only (``jax.ShapeDtypeStruct``) and ``init()`` builds them.
    ``seed_batching`` (``n_seeds`` > 1): ``vmap`` the step over the seeds, ``map`` them one
    after another in the program (``lax.map``), or ``matmul`` (vmapped, the image convolutions
    as patches times kernel), as the trainer's option of that name does.
    """
    opt = make_optimizer(cfg, flat_optimizer)
    grad_fn = jax.value_and_grad(base.loss_fn, argnums=1, has_aux=True)
    fake = lambda k: cfg.fake_batch(batch_size, k)
    batch = jax.eval_shape(fake, jax.random.key(1)) if abstract else fake(jax.random.key(1))
    graph = {}

    def init_one(key):
        graph["def"], params, rest = base.split(cfg.create(key))
        return params, rest, opt.init(params)

    def step(params, opt_state, rest, batch, key):
        (loss, (_, rest)), grads = grad_fn(graph["def"], params, rest, batch, key)
        upd, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, upd), opt_state, rest, loss

    if n_seeds == 1:
        key = jax.random.key(2)
        jstep = jax.jit(step, donate_argnums=(0, 1, 2))
        if abstract:
            p_abs, r_abs, o_abs = jax.eval_shape(init_one, jax.random.key(0))
            return jstep, (p_abs, o_abs, r_abs), batch, key, lambda: init_one(jax.random.key(0))
        params, rest, opt_state = init_one(jax.random.key(0))
        return jstep, (params, opt_state, rest), batch, key, None
    seeds = jax.random.split(jax.random.key(0), n_seeds)
    p_abs, r_abs, o_abs = jax.eval_shape(jax.vmap(init_one), seeds)
    if abstract:
        batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct((n_seeds, *x.shape), x.dtype), batch)
    else:
        batch = jax.tree.map(lambda x: jnp.stack([x] * n_seeds), batch)
    key = jax.random.split(jax.random.key(2), n_seeds)
    if seed_batching == "map":
        seeded = lambda *args: jax.lax.map(lambda a: step(*a), args)
    elif seed_batching == "matmul":
        seeded = traced_as_matmuls(jax.vmap(step))
    else:
        seeded = jax.vmap(step)
    jstep = jax.jit(seeded, donate_argnums=(0, 1, 2))
    init = lambda: jax.jit(jax.vmap(init_one))(seeds)
    return jstep, (p_abs, o_abs, r_abs), batch, key, init


def bench_train(
    cfg,
    batch_size,
    n_repeat,
    trace_dir=None,
    flat_optimizer=False,
    n_seeds=1,
    seed_batching=vocab.DEFAULT_SEED_BATCHING,
    compile_only=False,
):
    """Times one training step; ``n_seeds`` > 1: the step of that many seeds vmapped over a
    leading seed axis, as the trainer runs them. Returns ``(times, flops, n_params, memory,
    count)`` (``count``: :func:`benchmarks._flops.matmul_flops` of the step); ``times`` is None
    when the program's memory exceeds the device's or with ``compile_only`` (then only
    compiled, from abstract shapes: nothing is allocated; ``memory`` then holds
    ``aot_compile_s``)."""
    jstep, args, batch, key, init = _train_program(
        cfg, batch_size, flat_optimizer, n_seeds, abstract=compile_only, seed_batching=seed_batching
    )
    count = _count(jstep, *args, batch, key)
    t0 = time.perf_counter()
    compiled = jstep.lower(*args, batch, key).compile()
    aot_s = time.perf_counter() - t0
    flops = flops_of(compiled)
    memory = memory_of(compiled)
    n_params = base.count_params(args[0]) // n_seeds
    if compile_only:
        return None, flops, n_params, (memory or {}) | {"aot_compile_s": aot_s}, count
    limit = device_memory_limit()
    if memory and limit and memory["total_bytes"] > limit:
        return None, flops, n_params, memory | {"device_limit_bytes": limit}, count
    params, opt_state, rest = args
    if init is not None:
        params, rest, opt_state = init()
    state = {"p": params, "o": opt_state, "r": rest}

    def run():
        state["p"], state["o"], state["r"], loss = compiled(
            state["p"], state["o"], state["r"], batch, key
        )
        return loss

    t = time_fn(run, n_repeat=n_repeat, n_warmup=2)
    t["aot_compile_s"] = aot_s
    # As a training loop runs them: steps dispatched back to back, one wait at the end, so the
    # host's dispatch of a step overlaps the device's work on the one before.
    t["pipelined_s"] = statistics.median(_pipelined(run, n_repeat) for _ in range(3))
    if trace_dir is not None:
        # Three warm steps under the profiler (ranked by `python -m benchmarks.trace_ops`).
        with jax.profiler.trace(str(trace_dir)):
            for _ in range(TRACED_CALLS):
                jax.block_until_ready(run())
    return t, flops, n_params, memory, count


def _count(fn, *args):
    """:func:`benchmarks._flops.matmul_flops` of ``fn(*args)``; a jaxpr it cannot read (a
    primitive of another JAX version) is reported and gives ``FlopCount(nan, 0)``: the row is
    still timed."""
    try:
        return matmul_flops(fn, *args)
    except Exception as e:  # noqa: BLE001 - the timing must not depend on the count
        print(f"matmul FLOPs not counted: {type(e).__name__}: {e}", flush=True)
        return FlopCount(float("nan"), 0)


def _pipelined(run, n: int) -> float:
    """Seconds per call of ``n`` calls of ``run`` dispatched without waiting in between."""
    t0 = time.perf_counter()
    for _ in range(n):
        out = run()
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / n


def infer_program(cfg, batch_size, abstract=False):
    """The jitted ``sample_actions`` of one model and its arguments (shapes only with
    ``abstract``: nothing allocated)."""
    create = lambda: cfg.create(jax.random.key(0))
    graphdef, params, rest = base.split(nnx.eval_shape(create) if abstract else create())
    fake = lambda k: cfg.fake_obs(batch_size, k)
    obs = jax.eval_shape(fake, jax.random.key(1)) if abstract else fake(jax.random.key(1))
    f = jax.jit(lambda p, r, o, k: base.sample_fn(graphdef, p, r, o, k))
    return f, (params, rest, obs, jax.random.key(2))


def bench_infer(cfg, batch_size, n_repeat):
    """Times one chunk's inference: ``(times, flops, count)``."""
    f, args = infer_program(cfg, batch_size)
    count = _count(f, *args)
    t0 = time.perf_counter()
    compiled = f.lower(*args).compile()
    aot_s = time.perf_counter() - t0
    flops = flops_of(compiled)
    t = time_fn(compiled, *args, n_repeat=n_repeat, n_warmup=2)
    t["aot_compile_s"] = aot_s
    return t, flops, count


def count_rows(cfg, train_batches, infer_batches, flat_optimizer, n_seeds, skip_infer):
    """Matmul FLOPs of the training step and inference at every batch size, from shapes
    alone (traced, not compiled or run: ``--count-only``)."""
    programs = []
    for b in train_batches:
        jstep, args, batch, key, _ = _train_program(cfg, b, flat_optimizer, n_seeds, True)
        programs.append(("train", b, jstep, (*args, batch, key)))
    for b in [] if skip_infer else infer_batches:
        programs.append(("infer", b, *infer_program(cfg, b, abstract=True)))
    rows = []
    for kind, b, fn, args in programs:
        c = matmul_flops(fn, *args)
        row = dict(kind=kind, batch=b, matmul_flops=c.flops, unknown_trip_loops=c.while_loops)
        rows.append(row | ({"n_seeds": n_seeds} if kind == "train" else {}))
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policies", default="act,diffusion", help="comma list of policy names")
    p.add_argument("--conditions", default="baseline,s2a2", help="comma list of conditions")
    p.add_argument(
        "--preset", default=None, help="config preset (default: paper on GPU, else tiny)"
    )
    p.add_argument(
        "--batch",
        "--batches",
        dest="batch",
        default=None,
        help="training batch sizes (default: GPU 8,64; CPU 4)",
    )
    p.add_argument("--infer-batch", default=None, help="inference batch sizes (GPU 8, CPU 2)")
    p.add_argument("--dtype", default="float32", help="comma list: float32, bfloat16")
    p.add_argument("--n-repeat", type=int, default=None, help="timed runs (GPU 20, CPU 3)")
    p.add_argument("--no-tf32", action="store_true", help="full-fp32 matmuls on the GPU")
    p.add_argument("--skip-infer", action="store_true")
    p.add_argument(
        "--flat-optimizer",
        action="store_true",
        help="run the optimizer on all parameters as one vector (optax.flatten; same updates)",
    )
    p.add_argument(
        "--n-seeds",
        type=int,
        default=1,
        help="train this many seeds at once, vmapped over a seed axis as the trainer does (the "
        "paper's 3); a program larger than the device's memory is compiled, not run",
    )
    p.add_argument(
        "--seed-batching",
        default=vocab.DEFAULT_SEED_BATCHING,
        help="with --n-seeds > 1, comma list of how the seeds are batched, each a row: vmap "
        "(one vectorized program: a convolution with a kernel per seed becomes a grouped one), "
        "map (the seeds one after another, plain convolutions) or matmul (vmapped, the image "
        "convolutions as patches times kernel: batched matmuls); default "
        f"{vocab.DEFAULT_SEED_BATCHING}, the trainer's",
    )
    p.add_argument(
        "--compile-only",
        action="store_true",
        help="compile each training program from its shapes and record its memory (XLA's "
        "buffer assignment on this backend), FLOP counts and compile time; nothing is run",
    )
    p.add_argument(
        "--count-only",
        action="store_true",
        help="only count each program's matmul FLOPs from its shapes (traced, not compiled or "
        "run; no device memory used): the figures MFU is computed from",
    )
    p.add_argument(
        "--trace-dir",
        default=None,
        help="also record a jax.profiler trace of 3 warm training steps of every row, in "
        "TRACE_DIR/<policy>_<condition>_<dtype>_b<batch> (rank its ops with "
        "python -m benchmarks.trace_ops DIR --calls 3)",
    )
    p.add_argument(
        "--conv-matmul",
        action="store_true",
        help="one seed: every convolution as patches times kernel "
        "(encoders.convolutions_as_matmuls), training and inference; rows 'train/conv_matmul', "
        "'infer/conv_matmul' (for several seeds: --seed-batching matmul)",
    )
    a = p.parse_args(argv)
    if a.conv_matmul and a.n_seeds > 1:
        p.error("--conv-matmul is for one seed; with --n-seeds > 1 use --seed-batching matmul")
    if a.n_seeds < 1:
        p.error(f"--n-seeds must be an integer >= 1, got {a.n_seeds}")
    seed_batchings = [x for x in a.seed_batching.split(",") if x]
    bad = [x for x in seed_batchings if x not in vocab.SEED_BATCHING]
    if bad or not seed_batchings:
        p.error(
            f"--seed-batching takes a comma list of {', '.join(vocab.SEED_BATCHING)}; "
            f"got {a.seed_batching!r}"
        )
    if a.n_seeds == 1:
        seed_batchings = ["vmap"]
    if a.compile_only:
        a.skip_infer = True  # training programs only
    gpu = jax.default_backend() == "gpu"
    preset = a.preset or ("paper" if gpu else "tiny")
    train_batches = parse_batches(a.batch or ("8,64" if gpu else "4"))
    infer_batches = parse_batches(a.infer_batch or ("8" if gpu else "2"))
    n_repeat = a.n_repeat or (20 if gpu else 3)
    dtypes = [d for d in a.dtype.split(",") if d]
    if not a.no_tf32:
        jax.config.update("jax_default_matmul_precision", "tensorfloat32")
    kind = jax.devices()[0].device_kind

    rows, results = [], []
    payload = {
        "preset": preset,
        "tf32": not a.no_tf32,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "flat_optimizer": a.flat_optimizer,
        "compile_only": a.compile_only,
        "n_seeds": a.n_seeds,
        "seed_batching": seed_batchings,
        "conv_matmul": a.conv_matmul,
        "results": results,
    }
    if a.count_only:
        out = []
        payload = {"preset": preset, "n_seeds": a.n_seeds, "counts": out}
        for name in [n for n in a.policies.split(",") if n]:
            for cond in [c for c in a.conditions.split(",") if c]:
                cfg = policies.config(name, preset, cond)
                for r in count_rows(
                    cfg, train_batches, infer_batches, a.flat_optimizer, a.n_seeds, a.skip_infer
                ):
                    out.append(dict(policy=name, condition=cond, **r))
                    print(
                        f"{name} {cond} {r['kind']} batch {r['batch']}: "
                        f"{r['matmul_flops'] / 1e12:.4g} TFLOP (matmul)",
                        flush=True,
                    )
                    write_json("policy_step_counts", payload)
        return
    columns = [
        "policy",
        "condition",
        "dtype",
        "what",
        "batch",
        "median ms",
        "pipelined ms",
        "memory GB",
        "steps|actions /s",
        "TFLOP/call",
        "MFU",
        "x LeRobot",
    ]

    def emit(row, result):
        """Prints one measured row at once and rewrites the JSON: a killed run keeps it."""
        rows.append(row)
        results.append(result)
        cells = [f"{c}={_fmt_cell(v)}" for c, v in zip(columns, row, strict=True)]
        cells.append(f"aot_compile_s={result['aot_compile_s']:.1f}")
        print("  ".join(cells), flush=True)
        write_json("policy_step", payload)

    def failed(what, msg, extra=None, **key):
        """Prints and records a row that was not measured (its error, and ``extra`` facts)."""
        msg = msg[:400]
        print(f"{' '.join(str(v) for v in key.values())} {what}: failed: {msg}", flush=True)
        results.append(dict(**key, kind=what, error=msg, **(extra or {})))
        write_json("policy_step", payload)

    for name in [n for n in a.policies.split(",") if n]:
        for cond in [c for c in a.conditions.split(",") if c]:
            for dtype in dtypes:
                cfg = policies.config(name, preset, cond, dtype=dtype)
                peak = peak_tflops(dtype)
                for b, sb in itertools.product(train_batches, seed_batchings):
                    key = dict(policy=name, condition=cond, dtype=dtype, batch=b)
                    what = "train"
                    if a.n_seeds > 1:
                        key["seed_batching"] = sb
                        what = f"train/{sb}"
                    elif a.conv_matmul:
                        key["conv"] = "matmul"
                        what = "train/conv_matmul"
                    print(f"{name} {cond} {dtype} {what} batch {b}: compiling...", flush=True)
                    try:
                        tdir = None
                        if a.trace_dir:
                            tag = f"_{sb}" if a.n_seeds > 1 else "_conv_matmul" * a.conv_matmul
                            tdir = os.path.join(a.trace_dir, f"{name}_{cond}_{dtype}_b{b}{tag}")
                        with convolutions_as_matmuls(a.conv_matmul):  # traced in there
                            t, flops, n_params, mem, count = bench_train(
                                cfg,
                                b,
                                n_repeat,
                                tdir,
                                a.flat_optimizer,
                                a.n_seeds,
                                sb,
                                a.compile_only,
                            )
                    except Exception as e:  # e.g. out of memory: record it, go on
                        failed("train", f"{type(e).__name__}: {e}", **key)
                        continue
                    gb = mem["total_bytes"] / 1e9 if mem and "total_bytes" in mem else 0.0
                    if t is None and a.compile_only:
                        print(
                            f"{name} {cond} {dtype} {what} batch {b}: compiled in "
                            f"{mem['aot_compile_s']:.1f} s, {gb:.2f} GB, "
                            f"{count.flops / 1e12:.4g} TFLOP (matmul)",
                            flush=True,
                        )
                        results.append(
                            dict(
                                **key,
                                kind="train",
                                compiled_only=True,
                                n_seeds=a.n_seeds,
                                n_params=n_params,
                                flops=flops,
                                matmul_flops=None if math.isnan(count.flops) else count.flops,
                                memory=mem,
                            )
                        )
                        write_json("policy_step", payload)
                        continue
                    if t is None:
                        need, have = gb, mem["device_limit_bytes"] / 1e9
                        failed(
                            "train",
                            f"{need:.1f} GB of device memory needed (XLA's buffer assignment), "
                            f"{have:.1f} GB available: not run",
                            dict(
                                n_seeds=a.n_seeds,
                                n_params=n_params,
                                flops=flops,
                                matmul_flops=None if math.isnan(count.flops) else count.flops,
                                memory=mem,
                            ),
                            **key,
                        )
                        continue
                    ms = t["median_s"] * 1e3
                    util = flops / t["median_s"] / (peak * 1e12) if flops and peak else None
                    mfu = count.flops / t["median_s"] / (peak * 1e12) if peak else None
                    mfu = None if mfu is None or math.isnan(mfu) else mfu
                    ref = LEROBOT_H100_ACT["train_ms"].get(b) if name == "act" else None
                    ratio = ref / ms if ref and "H100" in kind and preset == "paper" else None
                    emit(
                        [
                            name,
                            cond,
                            dtype,
                            what,
                            b,
                            ms,
                            t["pipelined_s"] * 1e3,
                            gb,
                            1e3 / ms,
                            count.flops / 1e12,
                            mfu or 0.0,
                            ratio or 0.0,
                        ],
                        dict(
                            **key,
                            kind="train",
                            n_seeds=a.n_seeds,
                            n_params=n_params,
                            memory=mem,
                            flops=flops,
                            utilization=util,
                            matmul_flops=None if math.isnan(count.flops) else count.flops,
                            unknown_trip_loops=count.while_loops,
                            mfu=mfu,
                            lerobot_ms=ref,
                            speedup=ratio,
                            **t,
                        ),
                    )
                if a.skip_infer:
                    continue
                for b in infer_batches:
                    key = dict(policy=name, condition=cond, dtype=dtype, batch=b)
                    if a.conv_matmul:
                        key["conv"] = "matmul"
                    print(f"{name} {cond} {dtype} infer batch {b}: compiling...", flush=True)
                    try:
                        with convolutions_as_matmuls(a.conv_matmul):
                            t, flops, count = bench_infer(cfg, b, n_repeat)
                    except Exception as e:  # e.g. out of memory: record it, go on
                        failed("infer", f"{type(e).__name__}: {e}", **key)
                        continue
                    ms = t["median_s"] * 1e3
                    per_action = ms / cfg.n_action_steps
                    util = flops / t["median_s"] / (peak * 1e12) if flops and peak else None
                    mfu = count.flops / t["median_s"] / (peak * 1e12) if peak else None
                    mfu = None if mfu is None or math.isnan(mfu) else mfu
                    ref = LEROBOT_H100_ACT["infer_ms"].get(b) if name == "act" else None
                    ratio = ref / ms if ref and "H100" in kind and preset == "paper" else None
                    emit(
                        [
                            name,
                            cond,
                            dtype,
                            "infer/conv_matmul" if a.conv_matmul else "infer",
                            b,
                            ms,
                            0.0,
                            0.0,
                            1e3 / per_action,
                            count.flops / 1e12,
                            mfu or 0.0,
                            ratio or 0.0,
                        ],
                        dict(
                            **key,
                            kind="infer",
                            ms_per_executed_action=per_action,
                            flops=flops,
                            utilization=util,
                            matmul_flops=None if math.isnan(count.flops) else count.flops,
                            unknown_trip_loops=count.while_loops,
                            mfu=mfu,
                            lerobot_ms=ref,
                            speedup=ratio,
                            **t,
                        ),
                    )
    print_table(f"policy_step (preset {preset})", columns, rows)
    write_json("policy_step", payload)


def _fmt_cell(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


if __name__ == "__main__":
    main()
