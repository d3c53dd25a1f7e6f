"""Tells a closed-loop bug from too little training: a trained run against its own demonstrations.

For stored demonstrations of the run's dataset (training ones by default) it measures, through
the same pipeline and execution rule as ``evaluate``:

1. **Observation match**: the environment reset from the demonstration's own key and driven by
   its stored actions must reproduce the stored observations the policy trained on (max
   absolute difference per key). A mismatch is a collection/evaluation timing or units bug.
2. **Open-loop error**: the execution rule (temporal ensembling or the action queue) fed the
   stored observations, against the stored actions (mean absolute error per action dimension),
   next to the error of copying the current state as the action. A policy worse than the copy
   has not learned the task's motion.
3. **Closed loop from the demonstration's start**: the policy acting alone from the same
   reset: success, the step it ended, and the largest joint deviation from the demonstration
   in its first 50 steps. Failing here with a small open-loop error points at the closed loop
   (or at a wait the observation cannot time), not at generalization.
4. **Where it falls off**: for the demonstration and for the closed loop, the target object's
   milestones (the step it is first lifted :data:`LIFT_M` off the table, its highest point, and
   its distance from the target box at the end), the step the closed loop first deviates more
   than :data:`DIVERGE_RAD` from the demonstration, and how the closed loop ended. A grasp that
   never lifts, a carry that stops short and a release over the wrong box read differently.

5. **Does it read an input?** (``--swap KEY I J``): the chunks the model predicts from the
   stored observations every few steps, once as stored and once with entries ``I`` and ``J``
   of the vector ``KEY`` exchanged (``truth 2 3``: the sound's one-hot, i.e. the other box),
   each against the demonstration's next actions. A policy that ignores the fact predicts the
   same chunk both ways; one that reads it follows the other branch where the demonstrations
   of the two values part.

Usage::

    python -m s2a2_jax.diagnose runs/localization_act_oracle_s0 --episodes 0 1
    python -m s2a2_jax.diagnose runs/li_act_oracle_s0 --swap truth 2 3

prints a table and writes ``diagnose.json`` in the run folder.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: Steps over which the closed loop's early deviation from the demonstration is measured.
EARLY_STEPS = 50
#: The target object counts as lifted this far (m) above its resting height.
LIFT_M = 0.03
#: A joint deviation (rad) from the demonstration that counts as the closed loop diverging.
DIVERGE_RAD = 0.1


class _Milestones:
    """The target object's lift step, highest point and final distance from the target box,
    from the environment states of one episode."""

    def __init__(self, env_state):
        info = env_state.info
        self.target = int(info["target_object"])
        boxes = np.asarray(info["box_pos"])[:, :2]
        self.box_xy = boxes[int(info["target_box"])]
        self.other_xy = np.delete(boxes, int(info["target_box"]), axis=0)
        self.z0 = float(np.asarray(info["object_pos"])[self.target, 2])
        self.lift_step, self.max_z, self.pos = None, self.z0, None

    def update(self, t: int, env_state) -> None:
        self.pos = np.asarray(env_state.info["object_pos"])[self.target]
        self.max_z = max(self.max_z, float(self.pos[2]))
        if self.lift_step is None and self.pos[2] > self.z0 + LIFT_M:
            self.lift_step = t

    def record(self) -> dict:
        dist = lambda xy: (
            None if self.pos is None else round(float(np.linalg.norm(self.pos[:2] - xy)), 4)
        )
        return {
            "lift_step": self.lift_step,
            "max_lift_m": round(self.max_z - self.z0, 4),
            "final_dist_to_target_box_m": dist(self.box_xy),
            # The nearest wrong box (None on a one-box task): a carry to the wrong box.
            "final_dist_to_other_box_m": min((dist(xy) for xy in self.other_xy), default=None),
        }


def _executor(cfg):
    """Jitted ``(wrapper state, obs {k: (1, ...)}, key) -> (state, action (1, 9) world units)``
    and the wrapper's init, for the trained run ``cfg``."""
    import jax
    from flax import nnx

    from policies import base as pbase
    from s2a2_jax import workspace
    from s2a2_jax.evaluate import policy_obs

    trained = workspace.load_trained(cfg)
    pcfg = trained.policy_config
    gd, params, rest = pbase.split(trained.model(0))

    def step(ws, obs, key):
        model = nnx.merge(gd, params, rest)
        ws, a = pcfg.exec_step(model, ws, pbase.normalize_obs(pcfg, policy_obs(pcfg, obs)), key)
        return ws, pbase.unnormalize_actions(pcfg, a)

    init = lambda obs: pcfg.exec_init(pbase.normalize_obs(pcfg, policy_obs(pcfg, obs)))
    return pcfg, jax.jit(step), jax.jit(init)


def diagnose_episode(cfg, position: int, executor=None, pipeline=None) -> dict:
    """The three measurements for the stored episode at ``position`` of the run's dataset."""
    import jax
    import jax.numpy as jnp

    from s2a2_jax import data, run, workspace
    from s2a2_jax.collect import episode_reset_key, executed_actions

    pcfg, step, init = executor or _executor(cfg)
    pipe = pipeline or run.eval_pipeline(cfg)
    ds = data.Dataset(workspace.dataset_root(cfg))
    ep = ds.episode(position)
    n = len(ep["action"])
    reset_key = episode_reset_key(jax.random.key(cfg.seed), ds.episodes[position]["index"])
    executed = np.asarray(executed_actions(ds.meta, reset_key, ep["action"]))
    reset, pstep = jax.jit(pipe.reset), jax.jit(pipe.step)
    keys = [k for k in pcfg.obs_keys if k in ep]
    batch1 = lambda o: {k: jnp.asarray(o[k])[None] for k in pcfg.obs_keys}

    # 1 + 2: the demonstration's executed commands drive the env; the policy sees the stored
    # observations.
    ps = reset(reset_key)
    demo_marks = _Milestones(ps.env)
    stored = lambda t: {k: ep[k][t] for k in pcfg.obs_keys}
    ws = init(batch1(stored(0)))
    obs_diff = dict.fromkeys(keys, 0.0)
    open_loop = np.zeros_like(ep["action"])
    for t in range(n):
        for k in keys:
            live = np.asarray(ps.obs[k], np.float32)
            obs_diff[k] = max(obs_diff[k], float(np.abs(live - ep[k][t]).max()))
        ws, a = step(ws, batch1(stored(t)), jax.random.key(t))
        open_loop[t] = np.asarray(a[0])
        ps, _ = pstep(ps, jnp.asarray(executed[t]))
        demo_marks.update(t + 1, ps.env)
    open_err = np.abs(open_loop - ep["action"]).mean(0)
    copy_err = np.abs(ep["state"] - ep["action"]).mean(0)

    # 3: the policy alone from the same start.
    ps = reset(reset_key)
    ws = init(batch1(ps.obs))
    marks = _Milestones(ps.env)
    early_dev, t_end, diverged = 0.0, cfg.episode_steps, None
    for t in range(cfg.episode_steps):
        dev = float(np.abs(np.asarray(ps.obs["state"][:7]) - ep["state"][min(t, n - 1)][:7]).max())
        if t < min(EARLY_STEPS, n):
            early_dev = max(early_dev, dev)
        if diverged is None and dev > DIVERGE_RAD:
            diverged = t
        ws, a = step(ws, batch1(ps.obs), jax.random.key(10_000 + t))
        ps, _ = pstep(ps, a[0])
        marks.update(t + 1, ps.env)
        if bool(ps.env.done):
            t_end = t + 1
            break
    return {
        "position": int(position),
        "length": int(n),
        "obs_max_abs_diff": obs_diff,
        "open_loop_mae": open_err.round(5).tolist(),
        "copy_state_mae": copy_err.round(5).tolist(),
        "closed_loop_success": bool(ps.env.metrics["success"]),
        "closed_loop_steps": int(t_end),
        "closed_loop_early_max_joint_dev_rad": round(early_dev, 4),
        "closed_loop_end": next(
            (k for k in ("success", "failure", "error") if bool(ps.env.metrics[k])), "time limit"
        ),
        "closed_loop_diverged_step": diverged,
        "demo_milestones": demo_marks.record(),
        "closed_loop_milestones": marks.record(),
    }


def swap_sensitivity(cfg, positions, key: str, i: int, j: int, every: int = 5) -> list[dict]:
    """Chunks predicted from the stored observations of the episodes at ``positions``, as
    stored and with entries ``i`` and ``j`` of the vector ``key`` exchanged, every ``every``
    steps (the model is loaded once for all of them).

    Returns one record per episode with, per probed step ``t``: ``chunk_shift_rad`` (mean
    |swapped - stored| over the chunk's steps and the 7 arm joints), ``err_stored_rad`` and
    ``err_swapped_rad`` (the same against the demonstration's actions from ``t`` on; steps past
    its end are left out).
    """
    from policies import base as pbase
    from s2a2_jax import data, workspace

    trained = workspace.load_trained(cfg)
    pcfg = trained.policy_config
    if key not in pcfg.vector_keys or key == "state":
        allowed = [k for k in pcfg.vector_keys if k != "state"]
        raise ValueError(f"--swap key {key!r} is not a fact vector of this run; it has {allowed}")
    width = pbase.VECTOR_DIMS[key]
    if not (0 <= i < width and 0 <= j < width):
        raise ValueError(f"--swap entries {i}, {j} must lie in [0, {width}) for {key!r}")
    chunk = chunk_predictor(trained)
    ds = data.Dataset(workspace.dataset_root(cfg))
    return [_swap_episode(ds.episode(p), int(p), chunk, pcfg, key, i, j, every) for p in positions]


def chunk_predictor(trained):
    """A jitted ``obs -> chunk``: a trained run's action chunks (N, H, action_dim), in world
    units, predicted from a batch of pipeline observations (N, ...) by the checkpoint's model
    with key 0 (ACT: z = 0), as seen after a still history of ``n_obs_steps`` such frames."""
    import jax
    import jax.numpy as jnp

    from policies import base as pbase
    from s2a2_jax.evaluate import policy_obs

    pcfg = trained.policy_config
    model = trained.model(0)
    hist = getattr(pcfg, "n_obs_steps", 1)

    @jax.jit
    def chunk(obs):
        o = pbase.normalize_obs(pcfg, policy_obs(pcfg, obs))
        o = {k: jnp.repeat(v[:, None], hist, axis=1) for k, v in o.items()}  # a still history
        return pbase.unnormalize_actions(pcfg, model.sample_actions(o, jax.random.key(0)))

    return chunk


def _swap_episode(ep, position, chunk, pcfg, key, i, j, every) -> dict:
    import jax.numpy as jnp

    n = len(ep["action"])
    steps = np.arange(0, n - 1, every)
    stored = {k: jnp.asarray(ep[k][steps]) for k in pcfg.obs_keys}
    vec = np.array(ep[key][steps])
    vec[:, [i, j]] = vec[:, [j, i]]
    a_st = np.asarray(chunk(stored))[..., :7]
    a_sw = np.asarray(chunk({**stored, key: jnp.asarray(vec)}))[..., :7]
    h = a_st.shape[1]
    rows = []
    for r, t in enumerate(steps):
        m = min(h, n - t)
        demo = ep["action"][t : t + m, :7]
        rows.append({
            "step": int(t),
            "chunk_shift_rad": round(float(np.abs(a_sw[r] - a_st[r]).mean()), 5),
            "err_stored_rad": round(float(np.abs(a_st[r, :m] - demo).mean()), 5),
            "err_swapped_rad": round(float(np.abs(a_sw[r, :m] - demo).mean()), 5),
        })  # fmt: skip
    return {"position": position, "key": key, "swap": [int(i), int(j)], "steps": rows}


def format_swap(rep: dict) -> str:
    rows = rep["steps"]
    shift = np.array([r["chunk_shift_rad"] for r in rows])
    top = rows[int(shift.argmax())]
    return "\n".join([
        f"episode at position {rep['position']}: {rep['key']}[{rep['swap'][0]}] <-> "
        f"[{rep['swap'][1]}] moves the predicted chunk by {shift.mean():.4f} rad on average, "
        f"most at step {top['step']} ({top['chunk_shift_rad']:.4f} rad; against the "
        f"demonstration there: stored {top['err_stored_rad']:.4f}, swapped "
        f"{top['err_swapped_rad']:.4f})",
        "  step  shift  err(stored)  err(swapped)",
        *(f"  {r['step']:4d}  {r['chunk_shift_rad']:.4f}  {r['err_stored_rad']:.4f}       "
          f"{r['err_swapped_rad']:.4f}" for r in rows[:: max(1, len(rows) // 25)]),
    ])  # fmt: skip


def diagnose(out_dir: str | Path, positions=None, train_only: bool = True) -> dict:
    """Every requested stored episode of the run in ``out_dir``; writes ``diagnose.json``.

    Args:
        out_dir: the run folder (``run_config.json`` and checkpoints).
        positions: dataset positions (default: the first two training demonstrations).
        train_only: with ``positions`` None, take them from the run's training split.
    """
    from s2a2_jax import run, workspace

    out = Path(out_dir)
    cfg = workspace.load_run_config(out)
    if positions is None:
        split = out / "split.json"
        pool = json.loads(split.read_text())["train_positions"] if split.is_file() else [0, 1]
        positions = pool[:2] if train_only else [0, 1]
    ex, pipe = _executor(cfg), run.eval_pipeline(cfg)
    rows = [diagnose_episode(cfg, int(p), ex, pipe) for p in positions]
    report = {"run": str(out), "episodes": rows}
    (out / "diagnose.json").write_text(json.dumps(report, indent=1))
    return report


def format_report(report: dict) -> str:
    lines = []
    for r in report["episodes"]:
        obs = ", ".join(f"{k} {v:.2g}" for k, v in r["obs_max_abs_diff"].items())
        ol, cp = np.asarray(r["open_loop_mae"]), np.asarray(r["copy_state_mae"])
        lines += [
            f"episode at position {r['position']} ({r['length']} steps)",
            f"  replayed observations vs stored (max |diff|): {obs}",
            f"  open-loop |action error| joints {ol[:7].mean():.4f} rad (copying the state: "
            f"{cp[:7].mean():.4f}), fingers {ol[7:].mean() * 1000:.2f} mm",
            f"  closed loop from its start: {'success' if r['closed_loop_success'] else 'FAIL'}"
            f" after {r['closed_loop_steps']} steps; largest joint deviation from the "
            f"demonstration in the first {EARLY_STEPS} steps "
            f"{r['closed_loop_early_max_joint_dev_rad']:.3f} rad",
            f"  closed loop ended by {r['closed_loop_end']}; first deviation > {DIVERGE_RAD} rad "
            f"at step {r['closed_loop_diverged_step']}",
        ]
        for who in ("demo", "closed_loop"):
            m = r[f"{who}_milestones"]
            lines.append(
                f"  {who.replace('_', ' ')}: target lifted at step {m['lift_step']}, highest "
                f"{100 * m['max_lift_m']:.1f} cm, ends {100 * m['final_dist_to_target_box_m']:.1f}"
                " cm from the target box"
                + (
                    f" ({100 * m['final_dist_to_other_box_m']:.1f} cm from the other)"
                    if m["final_dist_to_other_box_m"] is not None
                    else ""
                )
            )
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", help="the run folder (holds run_config.json and checkpoints)")
    p.add_argument(
        "--episodes", type=int, nargs="+", default=None,
        help="dataset positions (default: the first two training demonstrations)",
    )  # fmt: skip
    p.add_argument(
        "--swap", nargs=3, metavar=("KEY", "I", "J"), default=None,
        help="instead: the chunks with entries I and J of the fact vector KEY exchanged "
        "(e.g. truth 2 3, the sound's one-hot), against the stored ones",
    )  # fmt: skip
    a = p.parse_args(argv)
    if not (Path(a.run_dir) / "run_config.json").is_file():
        p.error(f"{a.run_dir!r} holds no run_config.json (not a trained run folder)")
    if a.swap is not None:
        from s2a2_jax import workspace

        key, i, j = a.swap[0], *_ints(p, a.swap[1:])
        cfg = workspace.load_run_config(a.run_dir)
        reps = swap_sensitivity(cfg, a.episodes or [0, 1], key, i, j)
        (Path(a.run_dir) / "swap.json").write_text(json.dumps(reps, indent=1))
        print("\n".join(format_swap(r) for r in reps))
        return {"swap": reps}
    report = diagnose(a.run_dir, a.episodes)
    print(format_report(report))
    return report


def _ints(p, xs) -> list[int]:
    try:
        return [int(x) for x in xs]
    except ValueError:
        p.error(f"--swap KEY I J: I and J must be integers, got {xs}")


if __name__ == "__main__":
    main()
