"""The learning ladder at CI size: rung 1 (``oracle``, a diagnostic condition, not in the paper)
trained through the real stages and checked against its own demonstrations by
``s2a2_jax.diagnose``. The full-size closed-loop figures come from ``python -m s2a2_jax.ladder``
(docs/learning.md).
"""

import dataclasses
import json

import numpy as np
import pytest

from s2a2_jax import ladder

#: Training steps and batch of the small closed-loop test (the ladder trains at batch 32; at 16
#: the open-loop joint error over the first 7 positions measured 0.0046 rad against the bound's
#: 0.0060, half of copying the state, in 64% of the batch-32 training time; at batch 8, 0.0058).
STEPS = 3000
BATCH = 16


def test_ladder_config_refuses_paper_conditions():
    with pytest.raises(ValueError, match="did you mean 'oracle'"):
        ladder.LadderConfig(conditions=("oracel",))
    with pytest.raises(ValueError, match="unknown condition 's2a2'"):
        ladder.LadderConfig(conditions=("s2a2",))
    with pytest.raises(ValueError, match="--replay-episodes must be an integer >= 1, got 0"):
        ladder.LadderConfig(replay_episodes=0)


def test_ladder_passes_its_budget_to_the_run():
    """The ladder's own budget flags reach each cell's RunConfig (li gets twice the
    demonstrations); unset, the quick preset's held-out cadence stays."""
    default = ladder.run_config(ladder.LadderConfig(), "li", "diffusion", "oracle")
    lc = ladder.LadderConfig(episodes=7, steps=123, val_every=2500)
    cfg = ladder.run_config(lc, "li", "diffusion", "oracle")
    assert (cfg.episodes, cfg.steps, cfg.val_every) == (14, 123, 2500)
    assert default.val_every != 2500 and default.episodes == 2 * ladder.LadderConfig().episodes
    with pytest.raises(ValueError, match="--val-every must be >= 0"):
        ladder.run_config(ladder.LadderConfig(val_every=-1), "li", "act", "oracle")


@pytest.mark.slow
def test_trained_oracle_policy_matches_its_own_demonstrations(tmp_path):
    """Rung 1 at CI size, through the real collection and trainer, checked by the diagnosis:
    the environment replayed with a demonstration's actions reproduces the stored observations
    exactly (timing, units), and the execution rule fed them tracks the stored actions better
    than copying the state does (normalization, chunk alignment, ensembling). The closed-loop
    success figures are the full-size ladder's (docs/learning.md): with 3 demonstrations the
    policy is too brittle to succeed even from its own training starts."""
    from s2a2_jax import diagnose, run

    lc = ladder.LadderConfig(
        tasks=("localization",),
        policies=("act",),
        conditions=("oracle",),
        episodes=3,
        steps=STEPS,
        data_dir=str(tmp_path / "data"),
        out_dir=str(tmp_path / "runs"),
    )
    cfg = ladder.run_config(lc, "localization", "act", "oracle")
    cfg = dataclasses.replace(cfg, batch_size=BATCH)
    run.stage_collect(cfg)
    run.stage_train(cfg)
    run_dir = tmp_path / "runs" / "localization_act_oracle_s0"
    rep = diagnose.diagnose(run_dir, positions=[_train_position(run_dir)])["episodes"][0]
    assert all(v == 0.0 for v in rep["obs_max_abs_diff"].values()), rep
    open_err, copy_err = np.mean(rep["open_loop_mae"][:7]), np.mean(rep["copy_state_mae"][:7])
    assert open_err < copy_err / 2, rep
    assert (run_dir / "diagnose.json").is_file()
    assert "closed loop from its start" in diagnose.format_report({"episodes": [rep]})
    # The stored demonstration succeeded: its target was lifted and ended inside the box.
    from envs import scene

    demo = rep["demo_milestones"]
    assert demo["lift_step"] is not None and demo["max_lift_m"] > diagnose.LIFT_M, demo
    assert demo["final_dist_to_target_box_m"] < scene.BOX_INNER_HALF_M * np.sqrt(2), demo
    assert rep["closed_loop_end"] in ("success", "failure", "error", "time limit"), rep

    # The swap probe on the same run: exchanging an entry with itself changes nothing,
    # exchanging the target object's one-hot moves the chunks, and a key the run does not
    # read is refused by name.
    from s2a2_jax import workspace

    run_cfg = workspace.load_run_config(run_dir)
    pos = [_train_position(run_dir)]
    same = diagnose.swap_sensitivity(run_cfg, pos, "truth", 0, 0, every=40)[0]["steps"]
    assert same and all(r["chunk_shift_rad"] == 0.0 for r in same), same
    assert same[0]["err_stored_rad"] == same[0]["err_swapped_rad"]
    moved = diagnose.swap_sensitivity(run_cfg, pos, "truth", 0, 1, every=40)[0]["steps"]
    assert max(r["chunk_shift_rad"] for r in moved) > 1e-4, moved
    with pytest.raises(ValueError, match="'heard' is not a fact vector of this run"):
        diagnose.swap_sensitivity(run_cfg, pos, "heard", 0, 1)

    # The closed-loop probe's hold counterfactual on the same model, its "trace" the
    # demonstration itself held 3 steps before its opening: the nearest same-sound
    # demonstration is that one, so no part taken from it changes the chunk (the inputs are
    # split into the model's keys in the order the model reads them).
    from benchmarks import probe_closed_loop as probe
    from s2a2_jax import data

    trained = workspace.load_trained(run_cfg)
    pcfg = trained.policy_config
    demos = probe.demo_vectors(data.Dataset(workspace.dataset_root(run_cfg)), pcfg.vector_keys)
    d = demos[pos[0]]
    r = probe.release_step(d["action"])
    layout = probe.vector_layout(pcfg.vector_keys, d["vectors"].shape[-1])
    assert r is not None and layout["state"] == slice(0, pcfg.d_state)
    held = r - probe.RELEASE_LEAD_STEPS - probe.HOLD_AFTER_STEPS
    carry = {"episodes": [{"episode": 0, "arrival_step": held}]}
    rep = probe.hold_counterfactual(
        probe.vector_chunk_fn(trained, layout), layout, {"vectors": d["vectors"][None]},
        [{"sound_id": d["sound_id"]}], carry, demos,
    )  # fmt: skip
    v = rep["variants"]
    assert rep["episodes"] == 1 and set(v) == {
        "traced",
        "demo",
        *(f"{k} from demo" for k in layout),
    }
    assert all(x == v["demo"] for x in v.values()), v


def _train_position(run_dir) -> int:
    split = run_dir / "split.json"  # absent when no demonstration was held out
    return json.loads(split.read_text())["train_positions"][0] if split.is_file() else 0
