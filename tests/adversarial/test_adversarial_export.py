"""Adversarial export and robot-runner cases: destinations that are not exports, parity
failures, non-finite and wrongly scaled observations (ACT ci preset, baseline: torch only at run
time, one JAX reference compile per export)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import policies

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")
torch.set_num_threads(1)

from s2a2_jax.export import convert, guard, runner  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """An ACT baseline export (parity checked) and its config and model."""
    from policies import base

    cfg = policies.config("act", "ci", "baseline")
    rng = np.random.default_rng(0)
    data = {k: np.asarray(v) * 1.5 + 0.2 for k, v in convert.example_inputs(cfg, 8, 7).items()}
    data["actions"] = rng.normal(0.3, 2.0, (64, cfg.d_action))
    cfg = cfg.with_norm_stats(base.compute_norm_stats(data))
    model = cfg.create(jax.random.key(0))
    dest = convert.export_model(cfg, model, tmp_path_factory.mktemp("e") / "export", onnx=False)
    return cfg, model, dest


def test_export_refuses_to_replace_a_folder_it_did_not_write(exported, tmp_path):
    cfg, model, _ = exported
    run = tmp_path / "run"
    (run / "checkpoints" / "4").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    with pytest.raises(ValueError, match=f"{run} is a non-empty folder that is not an export"):
        convert.export_model(cfg, model, run, onnx=False, check=False)
    assert (run / "checkpoints" / "4").is_dir() and (run / "config.json").read_text() == "{}"
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        convert.export_model(cfg, model, tmp_path / "file", onnx=False, check=False)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".export-")]


def test_export_replaces_its_own_previous_export_and_fills_an_empty_folder(exported, tmp_path):
    cfg, model, first = exported
    assert (first / guard.EXPORT_MARKER).is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    convert.export_model(cfg, model, empty, onnx=False, check=False)
    (empty / "stale.txt").write_text("old")  # a previous export with an extra file
    convert.export_model(cfg, model, empty, onnx=False, check=False)
    assert (empty / "policy.pt").is_file() and not (empty / "stale.txt").exists()


def test_export_of_non_finite_weights_fails_and_writes_nothing(exported, tmp_path):
    from flax import nnx

    cfg, model, _ = exported
    gd, params, rest = nnx.split(model, nnx.Param, ...)
    bad = nnx.merge(gd, jax.tree.map(lambda x: x * jnp.nan, params), rest)
    with pytest.raises(ValueError, match="export check failed: the JAX policy returns non-finite"):
        convert.export_model(cfg, bad, tmp_path / "nan", onnx=False)
    assert not (tmp_path / "nan").exists() and list(tmp_path.iterdir()) == []


def test_parity_check_limits():
    ref = np.ones((1, 4, 9), np.float32)
    assert guard.check_parity(ref + 1e-5, ref) < 1e-4
    with pytest.raises(ValueError, match="torch_vs_jax_max_abs 0.1 > tolerance"):
        guard.check_parity(ref + 0.1, ref)
    with pytest.raises(ValueError, match="torch program returns non-finite"):
        guard.check_parity(ref * np.nan, ref)


@pytest.fixture(scope="module")
def robot(exported):
    return runner.S2A2Policy.from_exported(exported[2], optimize=False, warmup=False)


def _obs(robot, rng):
    h, w = robot.meta["inputs"]["rgb"][-3:-1]
    n_cams = robot.meta["inputs"]["rgb"][2]
    d = robot.meta["inputs"]["state"][-1]
    return {
        "rgb": rng.integers(0, 256, (n_cams, h, w, 3), dtype=np.uint8),
        "state": rng.normal(size=d).astype(np.float32),
    }


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("state", np.nan, r"obs\['state'\] holds 1 NaN/Inf"),
        ("state", np.inf, r"obs\['state'\] holds 1 NaN/Inf"),
        ("rgb", np.nan, r"obs\['rgb'\] holds 1 NaN/Inf"),
    ],
)
def test_runner_rejects_non_finite_inputs_naming_the_key(robot, key, value, match):
    obs = _obs(robot, np.random.default_rng(0))
    obs[key] = obs[key].astype(np.float32) / (255.0 if key == "rgb" else 1.0)
    obs[key].flat[0] = value
    robot.reset()
    with pytest.raises(ValueError, match=match):
        robot.select_action(obs)
    robot.reset()
    clean = _obs(robot, np.random.default_rng(0))
    assert np.isfinite(robot.select_action(clean)).all()  # nothing carried over


def test_runner_scales_integer_frames_like_uint8_and_refuses_ambiguous_floats(robot):
    obs = _obs(robot, np.random.default_rng(1))
    robot.reset()
    ref = robot.select_action(obs)
    for dtype in (np.int32, np.uint16, np.int64):
        robot.reset()
        got = robot.select_action({**obs, "rgb": obs["rgb"].astype(dtype)})
        np.testing.assert_array_equal(got, ref)
    robot.reset()
    got = robot.select_action({**obs, "rgb": obs["rgb"].astype(np.float32) / 255.0})
    np.testing.assert_allclose(got, ref, atol=1e-6)
    with pytest.raises(ValueError, match=r"float frames must be in \[0, 1\]"):
        robot.select_action({**obs, "rgb": obs["rgb"].astype(np.float32)})
    with pytest.raises(ValueError, match="integer frames must be in 0..255"):
        robot.select_action({**obs, "rgb": obs["rgb"].astype(np.int32) * 4})
    with pytest.raises(ValueError, match="dtype bool"):
        robot.select_action({**obs, "rgb": obs["rgb"] > 100})
    with pytest.raises(ValueError, match=r"obs\['state'\] has dtype <U"):
        robot.select_action({**obs, "state": np.array(["1"] * obs["state"].size)})
