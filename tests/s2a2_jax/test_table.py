"""The results-table grid: resumable cells, the paper's layout, bad grids rejected."""

import dataclasses
import json

import pytest

from s2a2_jax import table


@dataclasses.dataclass(frozen=True)
class _Cfg:
    task: str = "localization"
    policy: str = "act"
    condition: str = "s2a2"
    stage: str = "all"
    run_name: str = ""
    preset: str = "ci"
    steps: int = 4
    episodes: int = 2
    image_size: int = 32
    n_seeds: int = 2
    eval_episodes: int = 10


def _fake_run(calls):
    def run_cell(cfg):
        calls.append((cfg.task, cfg.policy, cfg.condition, cfg.run_name, cfg.stage))
        # Distinct per-seed rates so mean and std are checkable: s2a2 hears, baseline does not.
        rates = [0.7, 0.9] if cfg.condition == "s2a2" else [0.1, 0.3]
        return {
            "success_rate_per_seed": rates,
            "episodes_per_seed": cfg.eval_episodes,
            "ci95_per_seed": [[0, 1], [0, 1]],
            "checkpoint_step": cfg.steps,
            "execution": {"temporal_ensemble_coeff": 0.1, "n_action_steps": 1},
        }

    return run_cell


def test_grid_runs_each_cell_once_and_resumes(tmp_path):
    grid = table.Grid(tasks=("localization",), policies=("act", "vqbet"))
    calls = []
    cells = table.run_grid(_Cfg(), grid, tmp_path, run_cell=_fake_run(calls), log=lambda s: None)
    assert len(calls) == 4 and len(cells) == 4
    assert {c[3] for c in calls} == {
        "localization_act_baseline",
        "localization_act_s2a2",
        "localization_vqbet_baseline",
        "localization_vqbet_s2a2",
    }
    rec = json.loads((tmp_path / "cells" / "localization_act_s2a2.json").read_text())
    assert rec["success_rate_mean"] == pytest.approx(0.8)
    assert rec["success_rate_std"] == pytest.approx(0.1)
    assert rec["successes"] == 16 and rec["trials"] == 20
    lo, hi = rec["ci95_pooled"]
    assert lo < 0.8 < hi
    assert rec["paper_percent"] == [73.0, 5.6]
    assert rec["budget"]["steps"] == 4 and rec["budget"]["n_seeds"] == 2
    assert rec["execution"] == {"temporal_ensemble_coeff": 0.1, "n_action_steps": 1}
    assert rec["outcomes"] is None  # an eval.json without outcomes (older runs)
    assert '"temporal_ensemble_coeff": 0.1' in (tmp_path / "table.md").read_text()
    # A second call (a killed campaign continued) runs only the missing cell.
    (tmp_path / "cells" / "localization_vqbet_s2a2.json").unlink()
    calls.clear()
    table.run_grid(_Cfg(), grid, tmp_path, run_cell=_fake_run(calls), log=lambda s: None)
    assert [c[3] for c in calls] == ["localization_vqbet_s2a2"]


def test_table_files_follow_the_paper_layout(tmp_path):
    grid = table.Grid(tasks=("localization", "li"), policies=("act",))
    table.run_grid(_Cfg(), grid, tmp_path, run_cell=_fake_run([]), log=lambda s: None)
    md = (tmp_path / "table.md").read_text()
    lines = md.splitlines()
    assert lines[0].startswith("| Model | Policy | localization (ours) | localization (paper)")
    # Rows: the condition names the first row of its group; ours then the paper's figure.
    base = next(line for line in lines if line.startswith("| Baseline | ACT"))
    assert "20.0 ± 10.0" in base and "20.3 ± 7.2" in base and "11.0 ± 3.5" in base
    s2a2 = next(line for line in lines if line.startswith("| S2A2 | ACT"))
    assert "80.0 ± 10.0" in s2a2 and "73.0 ± 5.6" in s2a2 and "78.7 ± 2.1" in s2a2
    csv_rows = (tmp_path / "table.csv").read_text().splitlines()
    assert len(csv_rows) == 1 + 4 and csv_rows[0].startswith("task,policy,condition")
    png = (tmp_path / "table.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5_000


def test_bad_grid_and_damaged_cell(tmp_path):
    with pytest.raises(ValueError, match="did you mean 'localization'"):
        table.Grid(tasks=("localisation",))
    with pytest.raises(ValueError, match="at least one policy"):
        table.Grid(policies=())
    (tmp_path / "cells").mkdir()
    (tmp_path / "cells" / "x.json").write_text("{not json")
    with pytest.raises(ValueError, match="x.json"):
        table.load_cells(tmp_path)


def test_paper_table_is_complete():
    assert len(table.PAPER_TABLE) == 4 * 4 * 4
    assert table.PAPER_TABLE[("s2a2", "diffusion", "li")] == (89.7, 2.1)
    assert table.PAPER_TABLE[("wo_spat", "pi0", "identification")] == (78.7, 6.0)


@pytest.mark.slow
def test_table_stage_on_the_ci_preset(tmp_path, ci_data_dir):
    """``train.py --stage table`` at the ci preset: 2 conditions x 2 vmapped seeds, real stages
    (training and evaluation; the ci dataset is the shared one, ``conftest.ci_data_dir``)."""
    import train

    res = tmp_path / "results"
    args = [
        "--stage",
        "table",
        "--preset",
        "ci",
        "--n-seeds",
        "2",
        "--eval-episodes",
        "1",
        "--model.temporal-ensemble-coeff",
        "0.1",
        "--data-dir",
        str(ci_data_dir),
        "--out-dir",
        str(tmp_path / "runs"),
        "--table.results-dir",
        str(res),
    ]
    assert train.main(args) == 0
    cells = table.load_cells(res)
    assert sorted(c["condition"] for c in cells) == ["baseline", "s2a2"]
    for c in cells:
        assert len(c["success_rate_per_seed"]) == 2 and c["trials"] == 2
        assert c["budget"]["steps"] == 4 and c["budget"]["episodes"] == 2
        assert c["budget"]["image_size"] == 32 and 0.0 <= c["success_rate_mean"] <= 1.0
        # The execution rule the cell was evaluated with (the flag, not the preset's 0.01).
        assert c["execution"]["temporal_ensemble_coeff"] == 0.1
        # How every trial ended, summed over the seeds: the successes among them.
        assert sum(c["outcomes"].values()) == c["trials"]
        assert c["outcomes"]["success"] == c["successes"]
        assert (tmp_path / "runs" / table.cell_name(c["task"], "act", c["condition"])).is_dir()
    assert "| S2A2 | ACT |" in (res / "table.md").read_text()
    assert (res / "table.png").is_file() and (res / "table.csv").is_file()
    # A second call finds every cell finished and runs nothing.
    stamps = {p.name: p.stat().st_mtime_ns for p in (res / "cells").iterdir()}
    assert train.main(args) == 0
    assert {p.name: p.stat().st_mtime_ns for p in (res / "cells").iterdir()} == stamps
