"""`python train.py --preset ci` end to end: collect, train, evaluate, plots, video, resume."""

import json

import pytest

import train


@pytest.mark.slow
def test_ci_preset_end_to_end(tmp_path):
    args = [
        "--preset",
        "ci",
        "--data-dir",
        str(tmp_path / "data"),
        "--out-dir",
        str(tmp_path / "runs"),
    ]
    assert train.main(args) == 0
    run = tmp_path / "runs" / "localization_act_s2a2_s0"
    ev = json.loads((run / "eval.json").read_text())
    assert ev["episodes_per_seed"] == 2 and len(ev["episodes"][0]) == 2
    assert 0.0 <= ev["success_rate_mean"] <= 1.0
    for f in ("loss.png", "eval.gif", "metrics.jsonl", "summary.json", "run_config.json"):
        assert (run / f).is_file(), f
    ds = json.loads((tmp_path / "data" / "localization_32px" / "dataset.json").read_text())
    assert len(ds["episodes"]) == 2 and ds["complete"]
    # A second run finds the dataset complete and resumes training from its last checkpoint.
    assert train.main(args + ["--stage", "train", "--resume", "--steps", "6"]) == 0
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert max(steps) == 6


def test_bad_flags_fail_with_choices(capsys):
    with pytest.raises(SystemExit):
        train.parse(["--task", "localisation"])
    err = capsys.readouterr().err
    assert "Did you mean 'localization'" in err and "identification" in err
    with pytest.raises(SystemExit):
        train.parse(["--preset", "papr"])
    assert "Did you mean 'paper'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.parse(["--polcy", "act"])
    assert "Did you mean --policy" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.parse(["--audio-rate-hz", "7"])
    assert "must divide" in capsys.readouterr().err


def test_presets_and_overrides():
    cfg = train.parse(["--preset", "paper", "--task", "li", "--policy", "diffusion"])
    assert (cfg.steps, cfg.episodes, cfg.batch_size, cfg.image_size) == (200_000, 200, 32, 224)
    cfg = train.parse(["--preset", "paper", "--steps", "10"])
    assert cfg.steps == 10 and cfg.episodes == 100
    assert train.parse([]).preset == "quick"


def test_help_documents_every_flag():
    import dataclasses
    import os
    import subprocess
    import sys

    from s2a2_jax.config import RunConfig

    env = dict(os.environ, COLUMNS="200")
    out = subprocess.run(
        [sys.executable, "train.py", "--help"], capture_output=True, text=True, env=env, check=True
    ).stdout
    for f in dataclasses.fields(RunConfig):
        flag = "--" + f.name.replace("_", "-")
        assert flag in out, flag
    # Every field has a docstring, which tyro shows as its help text.
    assert out.count("(default:") >= len(dataclasses.fields(RunConfig)) - 1
