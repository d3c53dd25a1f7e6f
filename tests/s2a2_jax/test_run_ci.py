"""`python train.py --preset ci` end to end: collect, train, evaluate, plots, video, resume."""

import json

import pytest

import train


@pytest.mark.slow
def test_ci_preset_end_to_end(tmp_path, ci_data_dir, capsys):
    """The dataset is the shared ci one (``conftest.ci_data_dir``: collected once per test
    process by ``train.py --stage collect --preset ci``); the default stage finds it complete."""
    args = [
        "--preset",
        "ci",
        "--data-dir",
        str(ci_data_dir),
        "--out-dir",
        str(tmp_path / "runs"),
    ]
    # Evaluated during training at steps 2 and 4, then by the eval stage: one rollout program
    # (no video here; the video is the later evaluation's).
    assert train.main(args + ["--eval-every", "2", "--video-episodes", "0"]) == 0
    # The default stage ran the collection stage first: it found the copied dataset complete
    # (whitespace dropped: the console wraps long lines).
    said = "".join(capsys.readouterr().out.split())
    want = f"{ci_data_dir / 'localization_32px'}: 2 episodes already collected"
    assert "".join(want.split()) in said, said[-3000:]
    run = tmp_path / "runs" / "localization_act_s2a2_s0"
    ev = json.loads((run / "eval.json").read_text())
    assert ev["episodes_per_seed"] == 2 and len(ev["episodes"][0]) == 2
    # The ci preset evaluates 60-step episodes of its 360-step demonstrations' task.
    assert ev["steps_per_episode"] == 60
    assert all(1 <= r["steps"] <= 60 for r in ev["episodes"][0]), ev["episodes"][0]
    assert 0.0 <= ev["success_rate_mean"] <= 1.0
    for f in ("loss.png", "metrics.jsonl", "summary.json", "run_config.json"):
        assert (run / f).is_file(), f
    # The periodic evaluation compiles its rollout for the first evaluation only.
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in rows if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [2, 4], evals
    assert evals[0]["xla_compiles"] >= 1 and evals[1]["xla_compiles"] == 0, evals
    # Each stage's own compilation, inside the run's totals.
    summary = json.loads((run / "summary.json").read_text())
    per_stage = summary["compilation_per_stage"]
    assert set(per_stage) == {"collect", "train", "eval"}, per_stage
    assert per_stage["train"]["compiles"] > 0 and per_stage["eval"]["compiles"] > 0
    for k in ("compiles", "cache_hits"):
        assert sum(v[k] for v in per_stage.values()) == summary["compilation"][k], summary
    ds = json.loads((ci_data_dir / "localization_32px" / "dataset.json").read_text())
    assert len(ds["episodes"]) == 2 and ds["complete"]
    # A second run finds the dataset complete and resumes training from its last checkpoint.
    assert train.main(args + ["--stage", "train", "--resume", "--steps", "6"]) == 0
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert max(steps) == 6
    # Evaluating by run name alone (the quick preset's defaults: 64 px, the quick policy) runs
    # the run's own saved config: 32 px, the ci policy, with the episodes and video given
    # (other --eval-steps are read by the config test).
    out = tmp_path / "runs"
    args = ["--stage", "eval", "--run-name", run.name, "--out-dir", str(out)]
    given = ["--eval-episodes", "1", "--video-episodes", "1"]
    assert train.main(args + given) == 0
    # The video has both the frames of the episode and its microphone mix as sound.
    from s2a2_jax import video

    probe = video.probe(run / "eval.mp4")
    assert probe["video"]["codec"] == "h264" and probe["video"]["frames"] > 2
    assert probe["audio"]["channels"] == 1
    assert abs(probe["audio"]["duration_s"] - probe["video"]["frames"] / 30) < 0.2
    ev = json.loads((run / "eval.json").read_text())
    assert ev["steps_per_episode"] == 60 and ev["episodes"][0][0]["steps"] <= 60
    assert (ev["task"], ev["policy"], ev["condition"]) == ("localization", "act", "s2a2")
    assert ev["image_size"] == 32 and ev["episodes_per_seed"] == 1 and ev["checkpoint_step"] == 6
    with pytest.raises(SystemExit):
        train.main(args + ["--image-size", "64"])
    # An execution rule asked at evaluation replaces the checkpoint's, without retraining.
    import dataclasses

    from s2a2_jax import workspace

    saved = workspace.load_run_config(run)
    trained_k = saved.policy_config().temporal_ensemble_coeff
    assert ev["execution"] == {"temporal_ensemble_coeff": trained_k, "n_action_steps": 1}
    assert workspace.load_trained(saved).policy_config.temporal_ensemble_coeff == trained_k
    other = dataclasses.replace(
        saved, model=dataclasses.replace(saved.model, temporal_ensemble_coeff=trained_k * 10)
    )
    pcfg = workspace.load_trained(other).policy_config
    assert pcfg.temporal_ensemble_coeff == trained_k * 10 and pcfg.norm_stats is not None


def _err(capsys) -> str:
    """stderr with tyro's box drawing and line wrapping removed."""
    err = capsys.readouterr().err
    return " ".join(err.replace("│", " ").split())


def test_bad_flags_fail_with_choices(capsys):
    with pytest.raises(SystemExit):
        train.parse(["--task", "localisation"])
    err = _err(capsys)
    assert "did you mean 'localization'" in err and "identification" in err
    with pytest.raises(SystemExit):
        train.parse(["--preset", "papr"])
    assert "did you mean 'paper'" in _err(capsys)
    with pytest.raises(SystemExit):
        train.parse(["--polcy", "act"])
    err = _err(capsys)
    assert "Perhaps you meant: --policy" in err
    with pytest.raises(SystemExit):
        train.parse(["--audio-rate-hz", "7"])
    assert "must divide" in _err(capsys)
    with pytest.raises(SystemExit):
        train.parse(["--policy", "diffusion", "--model.dim-model", "8"])
    assert "'dim_model'" in _err(capsys)


def test_presets_and_overrides():
    cfg = train.parse(["--preset", "paper", "--task", "li", "--policy", "diffusion"])
    assert (cfg.steps, cfg.episodes, cfg.batch_size, cfg.image_size) == (200_000, 200, 32, 224)
    cfg = train.parse(["--preset", "paper", "--steps", "10"])
    assert cfg.steps == 10 and cfg.episodes == 100
    assert train.parse([]).preset == "quick"
    cfg = train.parse(["--preset", "paper", "--policy", "diffusion", "--batch-size", "4"])
    assert (cfg.batch_size, cfg.steps) == (4, 100_000)
    # Nested groups reach the policy's config and the audio front-end.
    cfg = train.parse(
        ["--model.horizon", "16", "--audio.map-variant", "E", "--audio.n-arrays", "2"]
    )
    pcfg = cfg.policy_config()
    assert pcfg.horizon == 16 and pcfg.n_map_channels == 3 and cfg.audio.n_arrays == 2
    assert train.parse(["--audio.n-arrays", "2"]).policy_config().n_map_channels == 2


def _saved_run(tmp_path, **given):
    from s2a2_jax import workspace
    from s2a2_jax.config import RunConfig

    cfg = RunConfig(preset="ci", out_dir=str(tmp_path), run_name="X", **given).resolve()
    workspace.save_run_config(cfg)
    return cfg


def test_stages_after_training_read_the_saved_config(tmp_path, capsys):
    saved = _saved_run(tmp_path, task="li", policy="diffusion", condition="wo_spec", seed=3)
    base = ["--run-name", "X", "--out-dir", str(tmp_path)]
    for stage in ("eval", "analyze", "export"):
        cfg = train.parse(["--stage", stage, *base])
        assert cfg.stage == stage
        assert cfg.task == "li" and cfg.policy == "diffusion" and cfg.condition == "wo_spec"
        assert (cfg.image_size, cfg.policy_preset, cfg.seed) == (32, "ci", 3)
        assert cfg.model == saved.model and cfg.audio == saved.audio
    # Safe flags override; the same values as the run's are accepted.
    cfg = train.parse(["--stage", "eval", *base, "--eval-episodes", "7", "--task", "li"])
    assert cfg.eval_episodes == 7 and cfg.video_episodes == saved.video_episodes
    assert cfg.eval_episode_steps == saved.eval_steps == 60
    cfg = train.parse(["--stage", "eval", *base, "--eval-steps", "0"])
    assert cfg.eval_episode_steps == saved.episode_steps == 360
    # A flag that contradicts the run names both values.
    with pytest.raises(SystemExit):
        train.parse(["--stage", "eval", *base, "--task", "localization", "--model.horizon", "3"])
    err = _err(capsys)
    assert "--task 'localization' (the run has 'li')" in err
    assert f"--model.horizon 3 (the run has {saved.model.horizon})" in err
    with pytest.raises(SystemExit):
        train.parse(["--stage", "eval", "--run-name", "nope", "--out-dir", str(tmp_path)])
    assert "run_config.json not found" in _err(capsys)


def test_saved_config_round_trips_and_reads_old_runs(tmp_path):
    import dataclasses

    from s2a2_jax import workspace
    from s2a2_jax.config import RunConfig

    saved = _saved_run(tmp_path, policy="vqbet", audio_rate_hz=5)
    back = workspace.load_run_config(tmp_path / "X")
    assert back == saved
    # A run saved before the nested groups (flat fields only) still loads.
    old = {k: v for k, v in dataclasses.asdict(saved).items() if k not in ("audio", "model")}
    again = RunConfig.from_dict(old).resolve()
    assert again.audio == saved.audio and again.model == saved.model
    with pytest.raises(ValueError, match="did you mean 'steps'"):
        RunConfig.from_dict(dict(old, stesp=3))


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


def test_export_stage_takes_the_rig_setup(tmp_path, capsys, monkeypatch):
    from pathlib import Path

    from s2a2_jax import workspace
    from s2a2_jax.config import RunConfig
    from s2a2_jax.export import convert

    saved = _saved_run(tmp_path)
    base = ["--stage", "export", "--run-name", "X", "--out-dir", str(tmp_path)]
    assert train.parse([*base, "--setup", "real_rectangle"]).setup == "real_rectangle"
    assert train.parse(base).setup == ""
    # A run saved before the field existed still loads and exports with a setup.
    old = {k: v for k, v in saved.to_dict().items() if k != "setup"}
    assert RunConfig.from_dict(old).resolve() == saved
    workspace.write_json(tmp_path / "X" / workspace.RUN_CONFIG, old)
    assert train.parse([*base, "--setup", "sim_circle"]).setup == "sim_circle"
    seen = {}

    def export_run(run_dir, dest, **kw):  # the export itself is tested in test_robot_frontend
        seen.update(kw, run_dir=Path(run_dir))
        return Path(dest)

    monkeypatch.setattr(convert, "export_run", export_run)
    # A missing or invalid setup file fails in one line naming it, before any export.
    missing = tmp_path / "nowhere" / "my_rig.json"
    assert train.main([*base, "--setup", str(missing)]) == 1
    assert f"--setup {str(missing)!r}" in _err(capsys) and not seen
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "s2a2-array-setup", "version": 1}')
    assert train.main([*base, "--setup", str(bad)]) == 1
    err = _err(capsys)
    assert f"--setup {str(bad)!r}" in err and "misses required keys" in err and not seen
    # A good one reaches the export, read and validated.
    assert train.main([*base, "--setup", "real_rectangle"]) == 0
    assert seen["setup"].name == "real_rectangle" and seen["run_dir"] == tmp_path / "X"
    # Only the export reads it.
    with pytest.raises(SystemExit):
        train.parse(["--stage", "train", "--setup", "real_rectangle"])
    assert "read by --stage export only" in _err(capsys)
