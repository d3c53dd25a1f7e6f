"""The learning ladder at the smallest size that still proves the closed loop.

Rung 1 (``oracle``, a diagnostic condition, not in the paper): ACT trained on a few localization
demonstrations from vectors only (joint positions, object centres, which object sounds) must
succeed in closed loop through the real stages (collection, trainer, ``evaluate`` with temporal
ensembling, the pipeline). The full-size figures come from ``python -m s2a2_jax.ladder``.
"""

import json
import os

import pytest

from s2a2_jax import ladder

#: The margin the trained policy must beat both baselines by (success-rate points).
MARGIN = 0.25


def test_ladder_config_refuses_paper_conditions():
    with pytest.raises(ValueError, match="did you mean 'oracle'"):
        ladder.LadderConfig(conditions=("oracel",))
    with pytest.raises(ValueError, match="unknown condition 's2a2'"):
        ladder.LadderConfig(conditions=("s2a2",))


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("S2A2_LADDER_TEST") != "1",
    reason="trains ACT for 1,500 steps (over 10 minutes on 2 cores): S2A2_LADDER_TEST=1 runs it",
)
def test_oracle_act_beats_do_nothing_and_random_object(tmp_path):
    lc = ladder.LadderConfig(
        tasks=("localization",),
        policies=("act",),
        conditions=("oracle",),
        episodes=8,
        eval_episodes=4,
        replay_episodes=2,
        steps=1500,
        data_dir=str(tmp_path / "data"),
        out_dir=str(tmp_path / "runs"),
    )
    out = ladder.run_ladder(lc)
    cells = {c["policy"]: c for c in out["cells"]}
    assert cells["replay"]["k"] == cells["replay"]["n"], cells["replay"]
    oracle = cells["act"]["success_rate_mean"]
    do_nothing = cells["do_nothing"]["success_rate_mean"]
    random_object = cells["random_object"]["success_rate_mean"]
    assert do_nothing == 0.0
    assert random_object <= 0.5
    assert oracle >= do_nothing + MARGIN and oracle >= random_object + MARGIN, cells
    # The table is written, and a second call reads the finished cells back.
    saved = json.loads((tmp_path / "runs" / "ladder.json").read_text())
    assert saved["cells"] == ladder.run_ladder(lc)["cells"]
