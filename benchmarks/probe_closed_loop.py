"""Where a trained policy's failed episodes lose their object: one run's checkpoint evaluated
under several execution rules, every episode's trajectory kept.

    python benchmarks/probe_closed_loop.py RUN_DIR OUT [--variants asis snap k0.3 ...]
        [--episodes 100]

For each variant not already in ``OUT`` it evaluates the run's latest checkpoint on the run's
fresh evaluation scenes (the key of ``--stage eval``) with ``record_trace`` on and writes
``OUT/probe_<variant>.json`` (success, outcomes, per-episode records and the carry summary of
:func:`carry_summary`) and ``OUT/trace_<variant>.npz`` (the :data:`~s2a2_jax.evaluate.TRACE_KEYS`
arrays, (N, T, ...)) at once, so a call stopped midway continues with the next variant.

Variants: ``asis`` (the checkpoint's execution rule); ``snap`` (each finger target snapped to
fully open or shut at the midpoint of its range, the rest as trained); ``k<coeff>`` (ACT's
temporal ensembling with that coefficient); ``q<n>`` (no ensembling: execute ``n`` actions of
each chunk).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


class _Snapped:
    """A policy config whose executed finger targets are snapped to open or shut (the other
    dimensions as ``cfg`` executes them); everything else is ``cfg``'s."""

    def __init__(self, cfg, open_m: float):
        self._cfg, self._open = cfg, open_m

    def __getattr__(self, name):
        return getattr(self._cfg, name)

    def exec_step(self, model, state, obs, key):
        import jax.numpy as jnp

        from policies import normalize as pn

        state, a = self._cfg.exec_step(model, state, obs, key)
        world = pn.unnormalize(self._cfg, "actions", a)
        fingers = jnp.where(world[..., 7:9] > 0.5 * self._open, self._open, 0.0)
        world = world.at[..., 7:9].set(fingers)
        return state, pn.normalize(self._cfg, "actions", world)


def variant_config(pcfg, name: str):
    from envs import scene

    if name == "asis":
        return pcfg
    if name == "snap":
        return _Snapped(pcfg, scene.FINGER_MAX_M)
    if name.startswith("k") and hasattr(pcfg, "temporal_ensemble_coeff"):
        return dataclasses.replace(pcfg, temporal_ensemble_coeff=float(name[1:]))
    if name.startswith("q") and hasattr(pcfg, "temporal_ensemble_coeff"):
        return dataclasses.replace(pcfg, temporal_ensemble_coeff=None, n_action_steps=int(name[1:]))
    raise ValueError(f"unknown variant {name!r}: asis, snap, k<coeff>, q<n> (ACT)")


#: :func:`carry_summary`'s arrival above a box: the lifted target within this of its centre (m).
ARRIVAL_M = 0.02
#: A finger target above this (m) counts as opening (the squeezed cube holds them at 0.02).
OPEN_CMD_M = 0.01
#: Steps from the arrival over which the finger targets and vector inputs are summarized.
AFTER_ARRIVAL_STEPS = 40


def carry_summary(trace: dict, records: list[dict]) -> dict:
    """Per episode: the target's highest rise above its resting height, whether it fell back
    to the table away from the boxes after a lift, and the largest finger target executed while
    it was lifted and outside every box's footprint (an opening there drops it). Past the lift,
    its arrival above a box (the first lifted step with the target within :data:`ARRIVAL_M` of
    a box's centre in x, y), the steps from there to the first finger target above
    :data:`OPEN_CMD_M` (None: never opened), the largest finger target and, where the trace
    has them, the mean vector inputs over the :data:`AFTER_ARRIVAL_STEPS` steps from the
    arrival. ``arrivals`` counts the episodes that arrived and opened."""
    from envs import scene

    rest_z = scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M
    boxes = np.asarray(list(scene.BOX_CENTERS_XY_M.values()))
    pos, act = trace["target_pos"], trace["action"]
    rise = pos[..., 2] - rest_z  # (N, T)
    lifted = rise > 0.03
    d_box = np.abs(pos[:, :, None, :2] - boxes[None, None]).max(-1).min(-1)  # (N, T)
    outside = d_box > scene.BOX_INNER_HALF_M
    d_centre = np.linalg.norm(pos[:, :, None, :2] - boxes[None, None], axis=-1).min(-1)
    vectors = trace.get("vectors")
    steps = np.arange(rise.shape[1])
    out = []
    for i, r in enumerate(records):
        li = np.nonzero(lifted[i])[0]
        e = {"episode": i, "outcome": r["outcome"], "max_rise_m": float(rise[i].max())}
        if len(li):
            t0 = int(li[0])
            carry = lifted[i] & outside[i]
            e["lift_step"] = t0
            e["finger_cmd_max_carry_m"] = float(act[i, carry, 7:9].max()) if carry.any() else None
            fell = np.nonzero((~lifted[i]) & (steps > t0) & outside[i])[0]
            e["fell_step"] = int(fell[0]) if len(fell) else None
            if len(fell):
                tf = int(fell[0])
                e["fell_xy"] = [float(v) for v in pos[i, tf, :2]]
                e["rise_before_fall_m"] = float(rise[i, max(t0, tf - 5) : tf].max())
                e["finger_cmd_before_fall_m"] = float(act[i, max(t0, tf - 10) : tf, 7:9].max())
                e["fingers_before_fall_m"] = float(trace["fingers"][i, max(t0, tf - 3) : tf].mean())
            arrived = np.nonzero(lifted[i] & (d_centre[i] < ARRIVAL_M) & (steps > t0))[0]
            e["arrival_step"] = int(arrived[0]) if len(arrived) else None
            if len(arrived):
                ta = int(arrived[0])
                after = slice(ta, ta + AFTER_ARRIVAL_STEPS)
                e["finger_cmd_max_after_arrival_m"] = float(act[i, after, 7:9].max())
                opened = np.nonzero(act[i, ta:, 7:9].max(-1) > OPEN_CMD_M)[0]
                e["open_delay_steps"] = int(opened[0]) if len(opened) else None
                if vectors is not None and np.shape(vectors)[-1]:
                    e["vector_after_arrival"] = [float(v) for v in vectors[i, after].mean(0)]
        out.append(e)
    arr = [e for e in out if e.get("arrival_step") is not None]
    delays = [e["open_delay_steps"] for e in arr if e["open_delay_steps"] is not None]
    arrivals = {
        "arrived": len(arr),
        "opened": len(delays),
        "median_open_delay_steps": float(np.median(delays)) if delays else None,
    }
    return {"episodes": out, "arrivals": arrivals}


#: :func:`failure_kinds` names, in the order of an episode's phases.
FAILURE_KINDS = (
    "never lifted", "slipped at the lift", "opened mid-carry", "held above its box",
    "held above the other box", "other",
)  # fmt: skip


def failure_kinds(carry: dict, records: list[dict]) -> dict[str, int]:
    """Failed episodes per :data:`FAILURE_KINDS` entry, from :func:`carry_summary`: never
    lifted 3 cm; fell back to the table away from the boxes soon after the lift (risen less
    than 6 cm) or later in the carry; held in the air at the time limit above the box of its
    sound or the other one; anything else (a wrong placement, a cube resting on a rim)."""
    from envs import scene

    boxes = np.asarray(list(scene.BOX_CENTERS_XY_M.values()))
    counts = dict.fromkeys(FAILURE_KINDS, 0)
    for e, r in zip(carry["episodes"], records, strict=True):
        if r["success"]:
            continue
        if e["max_rise_m"] < 0.03:
            kind = "never lifted"
        elif e.get("fell_step") is not None:
            kind = "opened mid-carry" if e["rise_before_fall_m"] > 0.06 else "slipped at the lift"
        elif r["outcome"] == "time_limit_lifted" and r.get("target_pos") is not None:
            near = int(np.argmin(np.linalg.norm(boxes - np.asarray(r["target_pos"][:2]), axis=1)))
            own = near == r["sound_id"] or len(boxes) == 1
            kind = "held above its box" if own else "held above the other box"
        else:
            kind = "other"
        counts[kind] += 1
    return counts


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--variants", nargs="+", default=["asis", "snap"])
    ap.add_argument("--episodes", type=int, default=100)
    args = ap.parse_args(argv)

    import jax

    from policies import base as pbase
    from s2a2_jax import evaluate as ev
    from s2a2_jax import run, workspace

    cfg = workspace.load_run_config(args.run_dir)
    cfg = dataclasses.replace(cfg, out_dir=str(args.run_dir.parent), run_name=args.run_dir.name)
    trained = workspace.load_trained(cfg)
    pipeline = run.eval_pipeline(cfg)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.variants:
        path = args.out / f"probe_{name}.json"
        if path.exists():
            print(f"{name}: done already")
            continue
        pcfg = variant_config(trained.policy_config, name)
        t0 = time.perf_counter()
        res = ev.evaluate(
            pipeline,
            pcfg,
            pbase.split(trained.model(0)),
            jax.random.key(20_000 + cfg.seed),
            n_episodes=args.episodes,
            n_steps=cfg.eval_episode_steps,
            record_trace=True,
        )
        dt = time.perf_counter() - t0
        np.savez_compressed(args.out / f"trace_{name}.npz", **res.trace)
        summary = {
            "run": args.run_dir.name,
            "variant": name,
            "checkpoint_step": int(trained.checkpoint.step),
            "success_rate": res.success_rate,
            "ci95": list(res.ci95),
            "outcomes": res.outcomes,
            "seconds": dt,
            "records": res.records,
            "carry": carry_summary(res.trace, res.records),
        }
        summary["failure_kinds"] = failure_kinds(summary["carry"], res.records)
        workspace.write_json(path, summary)
        kinds = ", ".join(f"{v} {k}" for k, v in summary["failure_kinds"].items() if v)
        a = summary["carry"]["arrivals"]
        print(f"{name}: {res.summary()} ({dt:.0f} s); {kinds}; above a box {a['arrived']}, "
              f"opened there {a['opened']} (median {a['median_open_delay_steps']} steps "
              f"after arriving)", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
