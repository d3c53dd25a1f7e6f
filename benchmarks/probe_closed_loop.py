"""Where a trained policy's failed episodes lose their object: one run's checkpoint evaluated
under several execution rules, every episode's trajectory kept.

    python benchmarks/probe_closed_loop.py RUN_DIR OUT [--variants asis snap k0.3 ...]
        [--episodes 100] [--hold [--hold-demos N] [--hold-after N] [--hold-unopened]]

For each variant not already in ``OUT`` it evaluates the run's latest checkpoint on the run's
fresh evaluation scenes (the key of ``--stage eval``) with ``record_trace`` on and writes
``OUT/probe_<variant>.json`` (success, outcomes, per-episode records and the carry summary of
:func:`carry_summary`) and ``OUT/trace_<variant>.npz`` (the :data:`~s2a2_jax.evaluate.TRACE_KEYS`
arrays, (N, T, ...)) at once, so a call stopped midway continues with the next variant.

Variants: ``asis`` (the checkpoint's execution rule); ``snap`` (each finger target snapped to
fully open or shut at the midpoint of its range, the rest as trained); ``k<coeff>`` (ACT's
temporal ensembling with that coefficient); ``q<n>`` (execute ``n`` actions of each chunk; ACT:
with no ensembling).

``--hold`` (vector-only ``oracle*`` conditions): for each variant, :func:`hold_counterfactual`
on its trace, ``OUT/hold_<variant>.json``: at every episode's hold above a box, whether the
chunk predicted from its own input opens, and whether it does with one part of the input taken
from the nearest demonstration of the same sound just before its opening.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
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
    if name.startswith("q") and name[1:].isdigit():
        # ACT: its ensembling off as well.
        off = {"temporal_ensemble_coeff": None} if hasattr(pcfg, "temporal_ensemble_coeff") else {}
        return dataclasses.replace(pcfg, n_action_steps=int(name[1:]), **off)
    raise ValueError(f"unknown variant {name!r}: asis, snap, k<coeff> (ACT), q<n>")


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


#: :func:`hold_counterfactual`: the held state is read this many steps after the arrival.
HOLD_AFTER_STEPS = 10
#: ... and compared with the demonstrations' inputs this many steps before their opening.
RELEASE_LEAD_STEPS = 3


def release_step(actions: np.ndarray) -> int | None:
    """The first control step of a demonstration's opening above the box: the first finger
    target above :data:`OPEN_CMD_M` after the first one below half of it (the grasp), None
    where it never closes or never opens again."""
    f = np.asarray(actions)[:, 7]
    shut = np.nonzero(f < 0.5 * OPEN_CMD_M)[0]
    if not len(shut):
        return None
    opened = np.nonzero(f[shut[0] :] > OPEN_CMD_M)[0]
    return int(shut[0] + opened[0]) if len(opened) else None


def vector_layout(vector_keys, width: int) -> dict[str, slice]:
    """Where each of a policy's vector keys lies in its concatenated input of ``width``:
    ``state`` first, then the facts (:data:`policies.base.VECTOR_DIMS` wide each); the facts'
    parts named ``key[a:b]`` for ``heard`` (its peak and its band energies)."""
    from policies.base import VECTOR_DIMS

    facts = [k for k in vector_keys if k != "state"]
    d_state = width - sum(VECTOR_DIMS[k] for k in facts)
    if d_state <= 0:
        raise ValueError(f"vector width {width} too small for the facts {facts}")
    out, at = {"state": slice(0, d_state)}, d_state
    for k in facts:
        out[k] = slice(at, at + VECTOR_DIMS[k])
        if k == "heard":
            out["heard[peak]"] = slice(at, at + 2)
            out["heard[bands]"] = slice(at + 2, at + VECTOR_DIMS[k])
        at += VECTOR_DIMS[k]
    return out


def hold_counterfactual(
    chunk_fn,
    layout: dict,
    trace: dict,
    records: list,
    carry: dict,
    demos: list[dict],
    after_steps: int = HOLD_AFTER_STEPS,
    unopened_only: bool = False,
) -> dict:
    """Which input withholds the opening at a hold: for every episode that arrived above a
    box (with ``unopened_only``, every one that never opened there), the policy's chunk
    predicted from its own input ``after_steps`` after the arrival (default
    :data:`HOLD_AFTER_STEPS`), then with one part of that input (a key of ``layout``, or all of
    it) replaced by the same part of the nearest demonstration of the same sound (nearest in
    the state), :data:`RELEASE_LEAD_STEPS` before that demonstration's opening, whose chunk
    opens.

    ``chunk_fn``: ``(N, width)`` unnormalized inputs -> ``(N, H, action_dim)`` unnormalized
    actions. ``demos``: per demonstration ``{"vectors": (T, width), "action": (T, A),
    "sound_id": int}``. Returns per variant (``traced``, ``demo``, ``<key> from demo``) the
    share of chunks that open (a finger target above :data:`OPEN_CMD_M`), the median of their
    largest finger target and the median chunk step of the opening."""
    if isinstance(after_steps, bool) or not isinstance(after_steps, int) or after_steps < 0:
        raise ValueError(f"after_steps must be an integer >= 0, got {after_steps!r}")
    ref = []
    for d in demos:
        r = release_step(d["action"])
        if r is not None and r >= RELEASE_LEAD_STEPS:
            ref.append((d["sound_id"], d["vectors"][r - RELEASE_LEAD_STEPS]))
    if not ref:
        raise ValueError("no demonstration opens after its grasp: no hold to compare with")
    vec = np.asarray(trace["vectors"])
    st = layout["state"]
    held, alike = [], []
    for e in carry["episodes"]:
        ta = e.get("arrival_step")
        if ta is None or (unopened_only and e.get("open_delay_steps") is not None):
            continue
        t = min(ta + after_steps, vec.shape[1] - 1)
        v = vec[e["episode"], t]
        sound = records[e["episode"]].get("sound_id")
        pool = [w for s, w in ref if s == sound] or [w for _, w in ref]
        near = min(pool, key=lambda w: float(np.linalg.norm(w[st] - v[st])))
        held.append(v)
        alike.append(near)
    if not held:
        return {"episodes": 0, "hold_after_steps": after_steps,
                "unopened_only": unopened_only, "variants": {}}  # fmt: skip
    held, alike = np.stack(held), np.stack(alike)
    inputs = {"traced": held, "demo": alike}
    for name, sl in layout.items():
        x = held.copy()
        x[:, sl] = alike[:, sl]
        inputs[f"{name} from demo"] = x
    out = {}
    for name, x in inputs.items():
        fingers = np.asarray(chunk_fn(x))[..., 7]  # (n, H)
        opens = fingers > OPEN_CMD_M
        first = [int(np.argmax(o)) for o in opens if o.any()]
        out[name] = {
            "opens": float(opens.any(-1).mean()),
            "median_max_finger_m": float(np.median(fingers.max(-1))),
            "median_open_chunk_step": float(np.median(first)) if first else None,
        }
    return {"episodes": len(held), "hold_after_steps": after_steps,
            "unopened_only": unopened_only, "release_lead_steps": RELEASE_LEAD_STEPS,
            "variants": out}  # fmt: skip


def vector_chunk_fn(trained, layout: dict):
    """:func:`hold_counterfactual`'s ``chunk_fn`` for a trained vector-only run: the
    concatenated inputs (N, width) split by ``layout`` into the policy's vector keys, and the
    checkpoint's chunks predicted from them (``s2a2_jax.diagnose.chunk_predictor``)."""
    import jax.numpy as jnp

    from s2a2_jax.diagnose import chunk_predictor

    keys = trained.policy_config.vector_keys
    predict = chunk_predictor(trained)
    return lambda x: predict({k: jnp.asarray(x[:, layout[k]]) for k in keys})


def demo_vectors(dataset, vector_keys, limit: int | None = None) -> list[dict]:
    """The demonstrations' vector inputs as :func:`hold_counterfactual` takes them, read from
    the stored fields alone (no images decoded)."""
    out = []
    for i in range(len(dataset) if limit is None else min(limit, len(dataset))):
        a = dataset.stored(i)
        vec = np.concatenate([np.asarray(a[k], np.float32) for k in vector_keys], axis=-1)
        sound = int(np.argmax(np.asarray(a["truth"])[0, 2:4])) if "truth" in a else None
        out.append({"vectors": vec, "action": np.asarray(a["action"]), "sound_id": sound})
    return out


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
    ap.add_argument(
        "--hold", action="store_true",
        help="vector-only conditions: which input withholds the opening above the box "
        "(hold_counterfactual; OUT/hold_<variant>.json)",
    )  # fmt: skip
    ap.add_argument(
        "--hold-demos",
        type=int,
        default=None,
        metavar="N",
        help="compare with the first N demonstrations only (default: all)",
    )
    ap.add_argument(
        "--hold-after",
        type=int,
        default=HOLD_AFTER_STEPS,
        metavar="N",
        help=f"the hold's input N steps after arriving above the box (default {HOLD_AFTER_STEPS})",
    )
    ap.add_argument(
        "--hold-unopened",
        action="store_true",
        help="only the episodes that never opened above the box",
    )
    args = ap.parse_args(argv)
    if args.hold_after < 0:
        ap.error(f"--hold-after must be >= 0, got {args.hold_after}")

    import jax

    from policies import base as pbase
    from s2a2_jax import evaluate as ev
    from s2a2_jax import run, workspace

    cfg = workspace.load_run_config(args.run_dir)
    cfg = dataclasses.replace(cfg, out_dir=str(args.run_dir.parent), run_name=args.run_dir.name)
    trained = workspace.load_trained(cfg)
    pipeline = run.eval_pipeline(cfg)
    hold = _holder(args, cfg, trained) if args.hold else None
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.variants:
        path = args.out / f"probe_{name}.json"
        if path.exists():
            print(f"{name}: done already")
            if hold is not None and not (args.out / hold_file(name, args)).exists():
                with np.load(args.out / f"trace_{name}.npz") as z:
                    trace = {k: z[k] for k in z.files}
                hold(name, json.loads(path.read_text()), trace)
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
        if hold is not None:
            hold(name, summary, res.trace)


def hold_file(variant: str, args) -> str:
    """``hold_<variant>.json``, with ``_after<N>`` and ``_unopened`` for the other settings."""
    tail = "" if args.hold_after == HOLD_AFTER_STEPS else f"_after{args.hold_after}"
    return f"hold_{variant}{tail}{'_unopened' if args.hold_unopened else ''}.json"


def _holder(args, cfg, trained):
    """``hold(name, summary, trace)``: :func:`hold_counterfactual` on one variant's probe
    summary and trace, written to ``OUT/`` :func:`hold_file` and printed; the demonstrations and
    the compiled chunk predictor are loaded once for every variant (the chunks do not depend on
    the execution rule). None, with a message, for a condition that is not vector-only."""
    from s2a2_jax import data, vocab, workspace

    if cfg.condition not in vocab.DIAGNOSTIC_CONDITIONS:
        print(f"hold: {cfg.condition} is not a vector-only condition; skipped")
        return None
    keys = trained.policy_config.vector_keys
    demos = demo_vectors(data.Dataset(workspace.dataset_root(cfg)), keys, limit=args.hold_demos)
    # The demonstrations' vectors are concatenated as the trace's are: state, then the facts.
    layout = vector_layout(keys, demos[0]["vectors"].shape[-1])
    chunk_fn = vector_chunk_fn(trained, layout)

    def hold(name: str, summary: dict, trace: dict) -> None:
        rep = hold_counterfactual(
            chunk_fn, layout, trace, summary["records"], summary["carry"], demos,
            after_steps=args.hold_after, unopened_only=args.hold_unopened,
        )  # fmt: skip
        workspace.write_json(args.out / hold_file(name, args), {"run": args.run_dir.name, **rep})
        which = "never opened there" if args.hold_unopened else "above a box"
        print(f"hold ({name}, {rep['episodes']} episodes {which}, input {args.hold_after} "
              f"steps after arriving; parts from the nearest same-sound demonstration "
              f"{RELEASE_LEAD_STEPS} steps before its opening):")  # fmt: skip
        for v, r in rep["variants"].items():
            print(f"  {v:>22}: chunk opens {r['opens']:.0%}, largest finger target "
                  f"{r['median_max_finger_m']:.4f} m, opening at chunk step "
                  f"{r['median_open_chunk_step']}")  # fmt: skip

    return hold


if __name__ == "__main__":
    main()
