"""The sensitivity sweep: its points, the settings that reach each run, resume and the figure."""

import csv
import io

import pytest

from s2a2_jax import sweep, workspace
from s2a2_jax.config import RunConfig
from s2a2_jax.config_groups import SweepSettings


def _fake_eval(rate: float) -> dict:
    return {
        "success_rate_per_seed": [rate, rate],
        "episodes_per_seed": 10,
        "ci95_per_seed": [[0.0, 1.0]] * 2,
        "checkpoint_step": 4,
    }


def _base(tmp_path, **grid):
    return RunConfig(
        preset="ci",
        data_dir=str(tmp_path / "data"),
        out_dir=str(tmp_path / "runs"),
        sweep=SweepSettings(**grid),
    )


def test_points_share_the_default_and_check_values():
    s = SweepSettings(axes=("n_arrays", "audio_rate_hz"), n_arrays=(1, 4), audio_rate_hz=(10, 5))
    assert sweep.points(s) == [
        ("default", "default", None),
        ("n_arrays_1", "n_arrays", 1),
        ("audio_rate_hz_5", "audio_rate_hz", 5),
    ]
    full = sweep.points(SweepSettings())
    assert len(full) == 1 + 7 + 7 + 4  # the appendix grid, the default point once
    with pytest.raises(ValueError, match="n-arrays"):
        sweep.points(SweepSettings(n_arrays=(9,)))
    with pytest.raises(ValueError, match="divide 30"):
        sweep.points(SweepSettings(audio_rate_hz=(4,)))
    with pytest.raises(ValueError, match="map variant"):
        sweep.points(SweepSettings(map_variant=("F",)))


def test_each_point_reaches_its_run_and_the_sweep_resumes(tmp_path):
    base = _base(
        tmp_path,
        axes=("n_arrays", "audio_rate_hz", "map_variant"),
        n_arrays=(2, 4),
        audio_rate_hz=(5,),
        map_variant=("E",),
    )
    seen = {}

    def run_cell(cfg):
        r = cfg.resolve()
        seen[r.run_name] = (
            r.audio.n_arrays,
            r.audio_rate_hz,
            r.audio.map_variant,
            r.policy_config().n_map_channels,
            workspace.dataset_root(r).name,
            r.condition,
        )
        return _fake_eval(0.1 * len(seen))

    res = tmp_path / "results"
    cells = sweep.run_sweep(base, res, run_cell, log=lambda m: None)
    assert len(cells) == 4
    assert seen["sweep_default"][:5] == (4, 10, "A", 4, "localization_32px")
    assert seen["sweep_n_arrays_2"][:4] == (2, 10, "A", 2)
    assert seen["sweep_audio_rate_hz_5"][:4] == (4, 5, "A", 4)
    assert seen["sweep_map_variant_E"][:4] == (4, 10, "E", 3)  # E: 3 fused channels
    # Every non-default point has a dataset of its own beside the default one.
    names = [v[4] for v in seen.values()]
    assert len(set(names)) == 4 and all(n.startswith("localization_32px") for n in names)
    assert seen["sweep_audio_rate_hz_5"][4] == "localization_32px_5hz"
    assert {v[5] for v in seen.values()} == {"s2a2"}
    rows = list(csv.DictReader(io.StringIO((res / "sweep.csv").read_text())))
    # The default point appears in each of the three panels.
    assert sorted((r["axis"], r["value"]) for r in rows) == sorted(
        [("n_arrays", "2"), ("n_arrays", "4"), ("audio_rate_hz", "5"), ("audio_rate_hz", "10"),
         ("map_variant", "A"), ("map_variant", "E")]
    )  # fmt: skip
    assert (res / "sweep.png").stat().st_size > 0
    # A second call runs nothing.
    seen.clear()
    assert len(sweep.run_sweep(base, res, run_cell, log=lambda m: None)) == 4
    assert not seen


def test_sweep_stage_is_a_flag_of_train_py():
    import train

    cfg = train.parse(["--stage", "sweep", "--preset", "ci", "--sweep.n-arrays", "1", "2"])
    assert cfg.stage == "sweep" and cfg.sweep.n_arrays == (1, 2)
    assert cfg.sweep.map_variant == ("A", "B", "C", "D", "E")


@pytest.mark.slow
def test_sweep_on_the_ci_preset(tmp_path, ci_data_dir):
    """``python -m s2a2_jax.sweep`` at the ci size: the default point and 2 arrays, real
    stages (the 2-array dataset re-featurized from the default one, not simulated again; the
    default one is the shared ci dataset, ``conftest.ci_data_dir``)."""
    import json

    res = tmp_path / "results"
    args = [
        "--preset", "ci", "--eval-episodes", "1",
        "--data-dir", str(ci_data_dir), "--out-dir", str(tmp_path / "runs"),
        "--sweep.axes", "n_arrays", "--sweep.n-arrays", "2",
        "--sweep.results-dir", str(res),
    ]  # fmt: skip
    assert sweep.main(args) == 0
    cells = {c["axis"]: c for c in sweep.table.load_cells(res)}
    assert set(cells) == {"default", "n_arrays"}
    assert cells["n_arrays"]["settings"]["n_arrays"] == 2
    assert 0.0 <= cells["n_arrays"]["success_rate_mean"] <= 1.0
    variant = [p for p in ci_data_dir.iterdir() if "_audio" in p.name]
    assert len(variant) == 1
    meta = json.loads((variant[0] / "dataset.json").read_text())
    assert meta["featurized"]["source"] == "localization_32px"
    assert meta["frontend"]["geometry"]["n_arrays"] == 2
    assert (res / "sweep.png").is_file() and (res / "sweep.csv").is_file()
