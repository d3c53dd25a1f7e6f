"""Device memory of the training state, replicated and sharded (FSDP-style) over N devices.

For each policy at a preset and input condition, the trainer's own layout
(``Trainer(..., shard_params=True).layout()``, from shapes alone: nothing is allocated) on meshes
of 1, 2, 4 and 8 devices, with ``--n-seeds`` vmapped seeds: the bytes one device holds of the
parameters, of their gradients (the same layout: reduce-scattered) and of the optimizer state
(of the phase whose state is largest), against the replicated layout's. The sharding rule is
:func:`s2a2_jax.train.mesh.fsdp_axis`.

With ``--compile`` the trainer's multi-seed step is also lowered and compiled from the abstract
shapes on the largest mesh (sharded, then replicated), and XLA's buffer assignment gives the
program's memory per device (arguments, outputs and temporaries less the donated buffers:
activations included). On a CPU the devices are host devices (this script asks XLA for 8 when
the backend is the CPU), so that figure is the CPU backend's estimate of the same program, not
a GPU measurement.

Usage::

    python benchmarks/sharded_state.py                                   # tiny preset, quick
    python benchmarks/sharded_state.py --preset paper --policies pi0,act --n-seeds 3
    python benchmarks/sharded_state.py --preset paper --policies pi0 --compile --batch 4
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

MESH_SIZES = (1, 2, 4, 8)

if "host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):  # CPU only
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_force_host_platform_device_count={max(MESH_SIZES)}"
    ).strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import policies  # noqa: E402
from benchmarks._harness import parse_policies, print_table, write_json  # noqa: E402
from s2a2_jax.train import Trainer  # noqa: E402
from s2a2_jax.train.mesh import bytes_per_device  # noqa: E402


def _with_sharding(tree, shardings):
    return jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings
    )


def state_row(cfg, n_seeds: int, devices, shard: bool) -> dict:
    """Per-device bytes of parameters, gradients and optimizer state of ``n_seeds`` seeds."""
    tr = Trainer(cfg, seeds=range(n_seeds), devices=devices, shard_params=shard, progress=False)
    # the largest optimizer state of the training phases (VQ-BeT's first trains a part only)
    lays = [tr.layout(phase_index=i) for i in range(len(tr.phases))]
    opts = [bytes_per_device(la["opt_state"], la["opt_sharding"]) for la in lays]
    opt, lay = max(zip(opts, lays, strict=True), key=lambda t: t[0])
    params = bytes_per_device(lay["state"].params, lay["state_sharding"].params)
    rest = bytes_per_device(lay["state"].rest, lay["state_sharding"].rest)
    full = sum(
        int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(lay["state"].params)
    )
    return {
        "n_devices": len(devices),
        "sharded": shard,
        "params_bytes": params,
        "grads_bytes": params,
        "opt_bytes": opt,
        "rest_bytes": rest,
        "total_bytes": 2 * params + opt + rest,
        "params_bytes_all_devices": full,
    }


def compile_row(cfg, n_seeds: int, devices, shard: bool, batch_size: int) -> dict:
    """XLA's memory per device of the trainer's compiled step (compiled, not run)."""
    from benchmarks.policy_step import memory_of

    tr = Trainer(cfg, seeds=range(n_seeds), devices=devices, shard_params=shard, progress=False)
    lay = tr.layout()
    state = _with_sharding(lay["state"], lay["state_sharding"])
    opt = _with_sharding(lay["opt_state"], lay["opt_sharding"])
    batch = jax.eval_shape(lambda k: cfg.fake_batch(batch_size, k), jax.random.key(0))
    bsh = lay["batch_sharding"]
    batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=bsh), batch)
    t0 = time.perf_counter()
    compiled = tr.step_fn().lower(state, opt, batch, tr.train_keys).compile()
    return {
        "n_devices": len(devices),
        "sharded": shard,
        "batch": batch_size,
        "compile_s": time.perf_counter() - t0,
        "memory": memory_of(compiled),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--preset", default="tiny", help="policy preset (default tiny)")
    p.add_argument("--policies", default="act,diffusion,vqbet,pi0")
    p.add_argument("--condition", default="s2a2")
    p.add_argument("--n-seeds", type=int, default=3)
    p.add_argument(
        "--compile", action="store_true", help="also compile the step on the largest mesh"
    )
    p.add_argument("--batch", type=int, default=8, help="global batch of --compile")
    p.add_argument("--out", default="sharded_state")
    a = p.parse_args(argv)
    if a.n_seeds < 1:
        p.error(f"--n-seeds must be an integer >= 1, got {a.n_seeds}")
    devices = jax.devices()
    sizes = [n for n in MESH_SIZES if n <= len(devices)]
    if a.compile and a.batch % sizes[-1]:
        p.error(f"--batch must divide by the {sizes[-1]} devices of the mesh, got {a.batch}")
    try:
        names = parse_policies(a.policies)
    except ValueError as e:
        p.error(str(e))
    payload = {
        "preset": a.preset,
        "condition": a.condition,
        "n_seeds": a.n_seeds,
        "backend": jax.default_backend(),
        "results": [],
    }
    rows = []
    for name in names:
        cfg = policies.config(name, a.preset, a.condition)
        for n in sizes:
            for shard in (False, True) if n > 1 else (False,):
                r = {"policy": name, **state_row(cfg, a.n_seeds, devices[:n], shard)}
                payload["results"].append(r)
                rows.append(
                    [name, n, "sharded" if shard else "replicated"]
                    + [round(r[k] / 1e9, 3) for k in ("params_bytes", "opt_bytes", "total_bytes")]
                )
                write_json(a.out, payload)
        if a.compile:
            for shard in (True, False):
                print(f"{name}: compiling the {a.n_seeds}-seed step on {sizes[-1]} devices...")
                r = {"policy": name, "what": "compiled step"}
                r |= compile_row(cfg, a.n_seeds, devices[: sizes[-1]], shard, a.batch)
                payload["results"].append(r)
                mem = (r["memory"] or {}).get("total_bytes")
                print(
                    f"  {'sharded' if shard else 'replicated'}: "
                    f"{mem / 1e9 if mem else float('nan'):.3f} GB per device "
                    f"(compiled in {r['compile_s']:.1f} s)"
                )
                write_json(a.out, payload)
    print_table(
        f"training state per device ({a.preset}, {a.condition}, {a.n_seeds} seeds)",
        ["policy", "devices", "layout", "params GB", "optimizer GB", "state GB"],
        rows,
    )


if __name__ == "__main__":
    main()
