"""The closed-loop probe's reading of a trajectory: where a failed episode lost its object."""

import numpy as np

from benchmarks import probe_closed_loop as probe
from envs import scene

REST_Z = scene.TABLE_Z_M + scene.OBJECT_HALF_SIZE_M
T = 60


def _episode(lift_at=None, rise=0.085, open_at=None, fall_at=None, end_xy=(5.0, 5.1)):
    """A target that rests at (5.0, 5.0), rises by ``rise`` from ``lift_at``, moves in a
    straight line to ``end_xy`` and, from ``fall_at``, lies on the table where it is; the finger
    targets are shut from the lift on and open from ``open_at``."""
    pos = np.tile([5.0, 5.0, REST_Z], (T, 1)).astype(np.float32)
    act = np.zeros((T, 9), np.float32)
    act[:, 7:9] = scene.FINGER_MAX_M
    if lift_at is not None:
        act[lift_at:, 7:9] = 0.0
        for t in range(lift_at, T):
            f = min(1.0, (t - lift_at) / 20)
            pos[t] = [5.0 + f * (end_xy[0] - 5.0), 5.0 + f * (end_xy[1] - 5.0), REST_Z + rise]
        if fall_at is not None:
            pos[fall_at:, 2] = REST_Z
            pos[fall_at:, :2] = pos[fall_at - 1, :2]
    if open_at is not None:
        act[open_at:, 7:9] = scene.FINGER_MAX_M
    fingers = np.minimum(act[:, 7:9], scene.FINGER_MAX_M) + 0.0
    return pos, act, fingers


def test_carry_summary_and_failure_kinds_tell_the_phases_apart():
    box_b = scene.BOX_CENTERS_XY_M["box_b"]
    eps = [
        _episode(lift_at=10, end_xy=box_b),  # a success (its record says so)
        _episode(),  # never lifted
        _episode(lift_at=10, open_at=30, fall_at=32),  # let go on the way
        _episode(lift_at=10, rise=0.035, fall_at=13),  # slipped out right after the lift
        _episode(lift_at=10, end_xy=box_b),  # held above box B, its sound's box
        _episode(lift_at=10, end_xy=scene.BOX_CENTERS_XY_M["box_a"]),  # above the other box
        _episode(lift_at=10, end_xy=box_b, open_at=40),  # a success that opened above box B
    ]
    trace = {
        "target_pos": np.stack([e[0] for e in eps]),
        "action": np.stack([e[1] for e in eps]),
        "fingers": np.stack([e[2] for e in eps]),
        # state then facts: here a ramp per episode, to read its mean after the arrival
        "vectors": np.broadcast_to(np.arange(T, dtype=np.float32)[None, :, None], (7, T, 2)),
    }
    records = [
        {"success": o == "success", "outcome": o, "sound_id": 1,
         "target_pos": trace["target_pos"][i, -1].tolist()}
        for i, o in enumerate(["success", "time_limit_resting", "time_limit_resting",
                               "time_limit_resting", "time_limit_lifted", "time_limit_lifted",
                               "success"])
    ]  # fmt: skip
    summary = probe.carry_summary(trace, records)
    carry = summary["episodes"]
    assert carry[1]["max_rise_m"] < 0.01 and "lift_step" not in carry[1]
    assert carry[2]["lift_step"] == 10 and carry[2]["fell_step"] == 32
    assert carry[2]["finger_cmd_before_fall_m"] == np.float32(scene.FINGER_MAX_M)
    assert carry[2]["rise_before_fall_m"] > 0.08
    assert carry[3]["fell_step"] == 13 and carry[3]["rise_before_fall_m"] < 0.04
    # Held shut all the way: the largest finger target outside the boxes is the shut one.
    assert carry[4]["fell_step"] is None and carry[4]["finger_cmd_max_carry_m"] == 0.0
    # The arrival: the straight 0.36 m line to box B's centre comes within 2 cm of it once
    # 0.34 m of it is done, 0.34 / 0.36 * 20 = 18.9 -> 19 steps after the lift (box A is as
    # far from the start); the episodes that never reach a box (1-3) have none.
    ramp_to = 10 + int(np.ceil((0.36 - probe.ARRIVAL_M) / 0.36 * 20))
    for i in (0, 4, 5, 6):
        assert carry[i]["arrival_step"] == ramp_to, carry[i]
    assert carry[2]["arrival_step"] is None and carry[3]["arrival_step"] is None
    assert "arrival_step" not in carry[1]
    assert carry[4]["open_delay_steps"] is None and carry[4]["finger_cmd_max_after_arrival_m"] == 0
    assert carry[6]["open_delay_steps"] == 40 - ramp_to
    assert carry[6]["finger_cmd_max_after_arrival_m"] == np.float32(scene.FINGER_MAX_M)
    window = np.arange(ramp_to, min(T, ramp_to + probe.AFTER_ARRIVAL_STEPS))
    assert carry[4]["vector_after_arrival"] == [float(window.mean())] * 2
    assert summary["arrivals"] == {"arrived": 4, "opened": 1, "median_open_delay_steps": 11.0}
    kinds = probe.failure_kinds({"episodes": carry}, records)
    assert kinds == {
        "never lifted": 1, "slipped at the lift": 1, "opened mid-carry": 1,
        "held above its box": 1, "held above the other box": 1, "other": 0,
    }  # fmt: skip


def test_variants_refuse_unknown_names():
    import pytest

    with pytest.raises(ValueError, match="unknown variant 'x'"):
        probe.variant_config(object(), "x")


def test_q_variant_executes_more_of_each_chunk():
    """``q<n>``: ACT with its ensembling off, a policy without one (VQ-BeT) as it is; a count
    past the chunk is refused by the config's own check."""
    import pytest

    from policies.act import ACTConfig
    from policies.vqbet import VQBeTConfig

    vq = VQBeTConfig()
    got = probe.variant_config(vq, "q15")
    assert (got.n_action_steps, got.horizon, vq.n_action_steps) == (15, 15, 5)
    act = probe.variant_config(ACTConfig(temporal_ensemble_coeff=0.1), "q10")
    assert act.n_action_steps == 10 and act.temporal_ensemble_coeff is None
    with pytest.raises(ValueError, match="n_action_steps"):
        probe.variant_config(vq, "q16")


def test_release_step_is_the_opening_after_the_grasp():
    act = np.zeros((30, 9), np.float32)
    act[:, 7] = scene.FINGER_MAX_M  # open at the start, as an episode begins
    act[8:20, 7] = 0.0  # the grasp
    assert probe.release_step(act) == 20
    act[20:, 7] = 0.004  # never past the opening threshold again
    assert probe.release_step(act) is None
    assert probe.release_step(np.full((5, 9), 0.03, np.float32)) is None  # never closed


def test_hold_counterfactual_names_the_input_that_withholds_the_opening():
    """A policy that opens only where its band energies read high: the held episodes' own
    inputs (low bands) never open; taking the bands, or the whole heard vector, or everything
    from the demonstration opens; the state, the objects or the peak alone do not."""
    layout = probe.vector_layout(("state", "objects", "heard"), 3 + 10 + 6)
    assert layout["heard[bands]"] == slice(15, 19) and layout["state"] == slice(0, 3)
    bands = layout["heard[bands]"]

    def chunk_fn(x):
        open_ = x[:, bands].mean(-1) > 0.5
        f = np.where(open_[:, None] & (np.arange(20)[None] >= 4), 0.03, 0.001)
        a = np.zeros((len(x), 20, 9), np.float32)
        a[..., 7] = f
        return a

    t_len, width = 60, 19
    demo_act = np.zeros((t_len, 9), np.float32)
    demo_act[:, 7] = 0.03
    demo_act[10:40, 7] = 0.0  # grasped at 10, opened at 40
    demos = []
    for sound in (0, 1):
        v = np.zeros((t_len, width), np.float32)
        v[:, bands] = 0.9 if sound == 1 else 0.1  # only sound B's demonstration reads high
        v[:, 0] = np.arange(t_len)  # a state that tells the steps apart
        demos.append({"vectors": v, "action": demo_act, "sound_id": sound})
    trace = {"vectors": np.zeros((3, t_len, width), np.float32)}
    trace["vectors"][:, :, 0] = 37.0
    carry = {
        "episodes": [
            {"episode": 0, "arrival_step": 20},
            {"episode": 1, "arrival_step": None},  # never arrived: left out
            {"episode": 2, "arrival_step": 25},
        ]
    }
    records = [{"sound_id": 1}] * 3
    rep = probe.hold_counterfactual(chunk_fn, layout, trace, records, carry, demos)
    v = rep["variants"]
    assert rep["episodes"] == 2
    assert v["traced"]["opens"] == 0.0 and v["traced"]["median_open_chunk_step"] is None
    for name in ("demo", "heard from demo", "heard[bands] from demo"):
        assert v[name]["opens"] == 1.0 and v[name]["median_open_chunk_step"] == 4.0, name
        assert v[name]["median_max_finger_m"] == np.float32(0.03)
    for name in ("state from demo", "objects from demo", "heard[peak] from demo"):
        assert v[name]["opens"] == 0.0, name
    # The same holds compared with sound A's demonstration (low bands) find nothing to swap.
    rep_a = probe.hold_counterfactual(chunk_fn, layout, trace, [{"sound_id": 0}] * 3, carry, demos)
    assert rep_a["variants"]["demo"]["opens"] == 0.0
    import pytest

    with pytest.raises(ValueError, match="no demonstration opens"):
        probe.hold_counterfactual(chunk_fn, layout, trace, records, carry, demos[:0])
    with pytest.raises(ValueError, match="too small"):
        probe.vector_layout(("state", "objects", "heard"), 16)


def test_hold_counterfactual_reads_the_input_when_asked_and_can_keep_the_unopened():
    """The hold's input is read ``after_steps`` after each arrival (clipped to the trace), and
    ``unopened_only`` keeps the episodes that never opened above the box; a policy that opens
    from step 40 on tells the three settings apart."""
    import pytest

    layout = probe.vector_layout(("state", "objects", "heard"), 3 + 10 + 6)

    def chunk_fn(x):
        a = np.zeros((len(x), 20, 9), np.float32)
        a[..., 7] = np.where(x[:, :1] >= 40, 0.03, 0.0)
        return a

    t_len, width = 60, 19
    demo_act = np.zeros((t_len, 9), np.float32)
    demo_act[:, 7] = 0.03
    demo_act[10:40, 7] = 0.0
    demo = {"vectors": np.zeros((t_len, width), np.float32), "action": demo_act, "sound_id": 0}
    trace = {"vectors": np.zeros((2, t_len, width), np.float32)}
    trace["vectors"][:, :, 0] = np.arange(t_len)  # the state reads the step
    carry = {
        "episodes": [
            {"episode": 0, "arrival_step": 20, "open_delay_steps": 25},
            {"episode": 1, "arrival_step": 30, "open_delay_steps": None},
        ]
    }
    records = [{"sound_id": 0}] * 2
    hold = lambda **kw: probe.hold_counterfactual(  # noqa: E731
        chunk_fn, layout, trace, records, carry, [demo], **kw
    )
    assert hold()["variants"]["traced"]["opens"] == 0.5  # steps 30 and 40: the default 10
    assert hold(after_steps=0)["variants"]["traced"]["opens"] == 0.0  # steps 20 and 30
    at20 = hold(after_steps=20)
    assert at20["hold_after_steps"] == 20 and at20["variants"]["traced"]["opens"] == 1.0
    late = hold(after_steps=10, unopened_only=True)
    assert late["episodes"] == 1 and late["unopened_only"] is True
    assert late["variants"]["traced"]["opens"] == 1.0  # episode 1 alone, step 40
    assert hold(after_steps=500)["variants"]["traced"]["opens"] == 1.0  # the last step
    with pytest.raises(ValueError, match="after_steps must be an integer >= 0, got -1"):
        hold(after_steps=-1)
