"""The learning ladder on a CPU: does a policy trained by this stack succeed, and because it hears?

Each rung runs through the real stages of ``s2a2_jax.run`` (the same collection, trainer,
``evaluate``, execution rule and pipeline as ``train.py``); only the input condition changes.
The ``oracle*`` conditions are diagnostics of this stack, NOT conditions of the paper: the policy
sees vectors only (no image, no audio encoder), the 9 joint positions of ``state`` plus:

* rung 1, ``oracle``: the object centres and the simulator's acoustic facts (which object
  sounds, which sound).
* rung 1b, ``oracle_blind``: the acoustic facts removed (nothing in their place): a policy that
  cannot hear, at about chance. ``oracle_heard``: in their place the front-end's live estimate
  computed by the pipeline in the closed loop (spatial-map peak position, spectrogram band
  energies).
* rung 0, ``replay``: the stored expert actions of the first demonstrations, replayed through
  ``evaluate`` from their own reset keys.
* baselines: ``do_nothing`` (hold the home pose, measured) and ``random_object`` (chance: the
  replay rate over the task's (object, sound) choices; computed, not simulated).

Every rate comes with its Wilson 95% interval. Finished cells are kept as JSON under
``<out-dir>/cells``, so a killed run continues::

    python -m s2a2_jax.ladder --tasks localization --policies act --conditions oracle
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from s2a2_jax import vocab

RUNGS = {"oracle": "1", "oracle_blind": "1b", "oracle_heard": "1b"}
#: Training steps between a cell's checkpoints.
CHECKPOINT_EVERY = 2_500
#: :attr:`LadderConfig.eval_on` choices.
EVAL_ON = ("new", "demos")
#: Training settings per policy for the vector-only conditions on a CPU: a cosine schedule
#: (fits more precisely at the end of a short run than ACT's constant rate) and, for ACT, no
#: dropout (on 23 numbers of input it only blurs the fit).
#: ACT executes with temporal ensembling k = 0.1, not the paper's 0.01 (heavier weight on the
#: older predictions of each step): on the 100-demonstration localization oracle policy it
#: measured 29/40 fresh scenes against 22/40 (two sets of 20; k = 0.05: 12/20, 0.3: 6/20,
#: no ensembling: 1/20; docs/learning.md).
POLICY_SETTINGS = {
    "act": dict(policy_preset="quick", steps=10_000, batch_size=32, lr_scale=5.0,
                lr_schedule="cosine", model={"dropout": 0.0, "temporal_ensemble_coeff": 0.1}),
    "diffusion": dict(policy_preset="quick", steps=10_000, batch_size=32, lr_scale=1.0,
                      lr_schedule="cosine"),
}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class LadderConfig:
    """The ladder's grid and budget (defaults: the full-size CPU ladder)."""

    tasks: tuple[str, ...] = ("localization", "li")
    policies: tuple[str, ...] = ("act", "diffusion")
    conditions: tuple[str, ...] = vocab.DIAGNOSTIC_CONDITIONS
    episodes: int = 200
    """Demonstrations per task (li: twice as many). Localization's oracle measured 11/20 fresh
    scenes with 100, 16/20 with 200 (k = 0.01), 18/20 with 200 at the ladder's k = 0.1 (and 19/20
    on a second set of scenes)."""
    eval_episodes: int = 20
    episode_steps: int = 400
    image_size: int = 32
    collect_batch: int | None = None
    """Demonstrations collected in parallel (None: the quick preset's 8, sized for a CPU; on a
    GPU, 100 or more)."""
    steps: int | None = None
    """Training steps (None: :data:`POLICY_SETTINGS`)."""
    val_every: int | None = None
    """Held-out check every this many training steps (None: the quick preset's 500).
    Diffusion's check samples every held-out chunk in full, which on a 2-core CPU tripled its
    training time at a check every 50 steps; a few checks (e.g. 2,500) keep the curve and cost
    little."""
    replay_episodes: int = 2
    eval_on: str = "new"
    """Where evaluation episodes start: ``new`` (fresh scenes, as ``train.py`` evaluates: the
    rung's figure) or ``demos`` (the reset keys of the training demonstrations: no
    generalization asked, so a small run proves the closed loop itself: normalization, chunk
    execution, ensembling, gripper units, success detection)."""
    action_noise: float = 0.0
    """Collect the demonstrations with this action noise (rad, ``RunConfig.action_noise``)."""
    obs_noise: float = 0.0
    """Train the policies with this observation noise (``--model.obs-noise``: std on the
    normalized state and facts; 0 off). Its cells are named ``..._obsnoise<std>``."""
    data_dir: str = "data/ladder"
    out_dir: str = "runs/ladder"
    seed: int = 0

    def __post_init__(self):
        for kind, values, valid in (
            ("task", self.tasks, vocab.TASKS),
            ("policy", self.policies, tuple(POLICY_SETTINGS)),
            ("condition", self.conditions, vocab.DIAGNOSTIC_CONDITIONS),
            ("eval_on", (self.eval_on,), EVAL_ON),
        ):
            for v in values:
                vocab.check_choice(kind, v, valid)
        for name in ("episodes", "eval_episodes", "episode_steps", "image_size", "replay_episodes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag} must be an integer >= 1, got {v!r}")
        if not (np.isfinite(self.obs_noise) and self.obs_noise >= 0):
            raise ValueError(f"obs_noise must be a finite std >= 0, got {self.obs_noise}")


def wilson(k: int, n: int) -> list[float]:
    from s2a2_jax.evaluate import wilson_interval

    return list(wilson_interval(k, n))


def run_config(lc: LadderConfig, task: str, policy: str, condition: str):
    """The resolved ``RunConfig`` of one cell (the quick preset with the ladder's budget)."""
    from s2a2_jax.config import preset
    from s2a2_jax.config_groups import ModelOverrides

    s = dict(POLICY_SETTINGS[policy])
    if lc.steps is not None:
        s["steps"] = lc.steps
    if lc.val_every is not None:
        s["val_every"] = lc.val_every
    model = dict(s.pop("model", {}))
    if lc.obs_noise > 0:
        model["obs_noise"] = lc.obs_noise
    s["model"] = ModelOverrides(**model)
    if lc.collect_batch is not None:
        s["collect_batch"] = lc.collect_batch
    return preset(
        "quick",
        task=task,
        policy=policy,
        condition=condition,
        episodes=lc.episodes * (2 if task == "li" else 1),
        episode_steps=lc.episode_steps,
        image_size=lc.image_size,
        eval_episodes=lc.eval_episodes,
        video_episodes=0,
        # A killed cell (a GPU call's time limit) continues from its last checkpoint.
        checkpoint_every=CHECKPOINT_EVERY,
        resume=True,
        log_every=250,
        data_dir=lc.data_dir,
        out_dir=lc.out_dir,
        seed=lc.seed,
        action_noise=lc.action_noise,
        **s,
    ).resolve()


def _cached(lc: LadderConfig, name: str, make) -> dict:
    path = Path(lc.out_dir) / "cells" / f"{name}.json"
    if path.is_file():
        return json.loads(path.read_text())
    cell = make()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(cell, indent=1))
    tmp.replace(path)
    return cell


def _cell(task, rung, policy, condition, k, n, **extra) -> dict:
    rate = None if n is None else k / n
    ci = None if n is None else wilson(k, n)
    return dict(task=task, rung=rung, policy=policy, condition=condition, k=k, n=n,
                success_rate_mean=rate, ci95=ci, **extra)  # fmt: skip


def scripted_cells(lc: LadderConfig, task: str) -> list[dict]:
    """Rung 0 (replay of stored demonstrations), the do-nothing and random-object baselines."""
    import jax
    import jax.numpy as jnp

    from envs import scene
    from s2a2_jax import data, run, workspace
    from s2a2_jax import evaluate as ev
    from s2a2_jax.collect import executed_actions

    cfg = run_config(lc, task, "act", "oracle")
    run.stage_collect(cfg)
    pipe = run.eval_pipeline(cfg)

    def replay():
        ds = data.Dataset(workspace.dataset_root(cfg))
        n, steps = min(lc.replay_episodes, len(ds)), lc.episode_steps
        keys, _ = _demo_reset_keys(cfg, n, train_only=False)
        # The commands the arm executed (the stored ones plus any collection noise).
        acts = [np.asarray(executed_actions(ds.meta, keys[i], ds.episode(i)["action"]))
                for i in range(n)]  # fmt: skip
        acts = jnp.asarray(
            np.stack([np.concatenate([a, np.repeat(a[-1:], steps - len(a), 0)]) for a in acts])
        )
        t0 = time.perf_counter()
        res = ev.evaluate(
            pipe, None, (None, None, None), jax.random.key(0), n_episodes=n, n_steps=steps,
            policy_step=lambda obs, t, k: jax.lax.dynamic_index_in_dim(acts, t, 1, False),
            reset_keys=keys,
        )  # fmt: skip
        k = int(res.success.sum())
        return _cell(task, "0", "replay", "expert actions", k, n,
                     seconds=time.perf_counter() - t0)  # fmt: skip

    def do_nothing():
        home = jnp.asarray(scene.HOME_QPOS[:9], jnp.float32)
        n = min(lc.eval_episodes, 4)
        res = ev.evaluate(
            pipe, None, (None, None, None), jax.random.key(20_000 + cfg.seed), n_episodes=n,
            n_steps=lc.episode_steps,
            policy_step=lambda obs, t, k: jnp.broadcast_to(home, (obs["state"].shape[0], 9)),
        )  # fmt: skip
        return _cell(task, "baseline", "do_nothing", "hold home", int(res.success.sum()), n)

    from envs.action_noise import suffix

    rep = _cached(lc, f"{task}_replay{suffix(lc.action_noise)}", replay)
    cells = [rep, _cached(lc, f"{task}_do_nothing", do_nothing)]
    import envs

    spec = envs.tasks.SPECS[task]
    choices = len(spec.objects) * spec.n_sounds
    chance = _cell(task, "baseline", "random_object", f"1/{choices} x replay", None, None)
    chance["success_rate_mean"] = rep["success_rate_mean"] / choices
    return cells + [chance]


def policy_cell(lc: LadderConfig, task: str, policy: str, condition: str) -> dict:
    """Collects (if needed), trains and evaluates one (task, policy, condition) cell."""
    from s2a2_jax import run, workspace

    cfg = run_config(lc, task, policy, condition)

    def make():
        t0 = time.perf_counter()
        run.stage_collect(cfg)
        run.stage_train(cfg)
        t_train = time.perf_counter() - t0
        outcomes = None
        if lc.eval_on == "demos":
            k, n, eval_s = _eval_on_demos(lc, cfg)
        else:
            summary = run.stage_eval(cfg)
            n = cfg.eval_episodes
            k = int(round(summary["success_rate_mean"] * n))
            eval_s = summary["eval_seconds"]
            outcomes = summary["outcomes_per_seed"][0]
        return _cell(
            task, RUNGS[condition], policy, condition, k, n, train_steps=cfg.steps,
            batch_size=cfg.batch_size, lr_scale=cfg.lr_scale, episodes=cfg.episodes,
            image_size=cfg.image_size, train_seconds=t_train, eval_seconds=eval_s,
            eval_on=lc.eval_on, outcomes=outcomes,
        )  # fmt: skip

    suffix = "_on_demos" if lc.eval_on == "demos" else ""
    return _cached(lc, workspace.run_dir(cfg).name + suffix, make)


def _demo_reset_keys(cfg, n: int, train_only: bool = True):
    """Reset keys of the first ``n`` stored demonstrations (the training ones when
    ``train_only``: those the run's ``split.json`` did not hold out)."""
    import jax

    from s2a2_jax import data, workspace
    from s2a2_jax.collect import episode_reset_key

    ds = data.Dataset(workspace.dataset_root(cfg))
    positions = list(range(len(ds)))
    split = workspace.run_dir(cfg) / "split.json"
    if train_only and split.is_file():
        positions = json.loads(split.read_text())["train_positions"]
    positions = positions[:n]
    root = jax.random.key(cfg.seed)
    keys = [episode_reset_key(root, ds.episodes[i]["index"]) for i in positions]
    return jax.numpy.stack(keys), positions


def _eval_on_demos(lc: LadderConfig, cfg) -> tuple[int, int, float]:
    """The trained policy through ``evaluate`` from the reset keys of its own training
    demonstrations: ``(successes, episodes, seconds)``."""
    import jax

    from policies import base as pbase
    from s2a2_jax import evaluate as ev
    from s2a2_jax import run, workspace

    trained = workspace.load_trained(cfg)
    keys, _ = _demo_reset_keys(cfg, cfg.eval_episodes)
    t0 = time.perf_counter()
    res = ev.evaluate(
        run.eval_pipeline(cfg), trained.policy_config, pbase.split(trained.model(0)),
        jax.random.key(20_000 + cfg.seed), n_episodes=len(keys), n_steps=cfg.episode_steps,
        reset_keys=keys,
    )  # fmt: skip
    return int(res.success.sum()), len(keys), time.perf_counter() - t0


def table(cells: list[dict]) -> str:
    """The cells as a fixed-width text table (success %, k/n, Wilson 95% interval)."""
    lines = [f"{'task':<13} {'rung':<8} {'policy':<13} {'condition':<18} {'success':>8} "
             f"{'k/n':>7}  95% CI"]  # fmt: skip
    for c in cells:
        ci = c.get("ci95")
        ci_s = f"[{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]" if ci else "-"
        kn = f"{c['k']}/{c['n']}" if c.get("n") else "-"
        lines.append(
            f"{c['task']:<13} {c['rung']:<8} {c['policy']:<13} {c['condition']:<18} "
            f"{100 * c['success_rate_mean']:>7.1f}% {kn:>7}  {ci_s}"
        )
    return "\n".join(lines)


def run_ladder(lc: LadderConfig) -> dict:
    """Every cell of the grid (finished ones read back); writes ``<out_dir>/ladder.json``."""
    cells = []
    for task in lc.tasks:
        cells += scripted_cells(lc, task)
        for policy in lc.policies:
            for cond in lc.conditions:
                cells.append(policy_cell(lc, task, policy, cond))
                print(table(cells[-1:]).splitlines()[-1], flush=True)
    out = {"config": dataclasses.asdict(lc), "cells": cells}
    path = Path(lc.out_dir) / "ladder.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(table(cells))
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(
        description="The CPU learning ladder (rung 0 replay, rung 1 oracle, rung 1b "
        "oracle_blind / oracle_heard, with do-nothing and random-object baselines). The "
        "oracle* conditions are diagnostics of this stack, NOT in the paper: the policy sees "
        "vectors only (the joint positions, object centres, and the acoustic facts from the "
        "simulator, nothing, or the front-end's live estimate)."
    )
    d = LadderConfig()
    p.add_argument("--tasks", nargs="+", default=list(d.tasks))
    p.add_argument("--policies", nargs="+", default=list(d.policies))
    p.add_argument("--conditions", nargs="+", default=list(d.conditions))
    for f in ("episodes", "eval_episodes", "episode_steps", "image_size", "replay_episodes"):
        p.add_argument(f"--{f.replace('_', '-')}", type=int, default=getattr(d, f))
    p.add_argument(
        "--eval-on", choices=EVAL_ON, default=d.eval_on,
        help="new: fresh scenes (the rung's figure); demos: the training demonstrations' own "
        "starts (proves the closed loop without asking for generalization)",
    )  # fmt: skip
    p.add_argument("--steps", type=int, default=None, help="training steps (default: per policy)")
    p.add_argument(
        "--val-every", type=int, default=None, metavar="STEPS",
        help="held-out check every STEPS training steps (default: the quick preset's 500; "
        "Diffusion's samples in full, so on a CPU pass e.g. 2500)",
    )  # fmt: skip
    p.add_argument(
        "--collect-batch", type=int, default=None, metavar="N",
        help="demonstrations collected in parallel (default: the quick preset's 8; on a GPU, 100+)",
    )  # fmt: skip
    p.add_argument(
        "--action-noise", type=float, default=d.action_noise, metavar="RAD",
        help="collect with DART-style noise on the executed arm commands (std in rad; the "
        "stored actions stay the expert's clean commands)",
    )  # fmt: skip
    p.add_argument(
        "--obs-noise", type=float, default=d.obs_noise, metavar="STD",
        help="train with Gaussian noise of this std on the normalized state and facts (the "
        "targets stay the demonstrations' absolute joint targets; 0: off)",
    )  # fmt: skip
    p.add_argument("--data-dir", default=d.data_dir)
    p.add_argument("--out-dir", default=d.out_dir)
    p.add_argument("--seed", type=int, default=d.seed)
    a = vars(p.parse_args(argv))
    for k in ("tasks", "policies", "conditions"):
        a[k] = tuple(a[k])
    return run_ladder(LadderConfig(**a))


if __name__ == "__main__":
    main()
