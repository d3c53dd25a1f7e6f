"""Export to PyTorch: the torch twins and the exported ``policy.pt`` reproduce the JAX policies.

Oracle: the JAX model itself (``model.sample_actions`` on normalized obs, unnormalized), with the
sampler noise drawn from the same key (``convert.jax_noise``); tolerance 1e-4 in float32.
``policy.pt`` is loaded in a subprocess in which ``import jax`` fails. Cases (CI presets, kept
small for time): ACT under all four conditions; Diffusion under ``s2a2`` (DDPM) and
``baseline`` (DDIM with the resize path); VQ-BeT under ``s2a2`` and ``baseline`` (with the
camera resize). The pi0-style policy has no torch twin yet.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import policies
from policies import base

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from s2a2_jax.export import convert  # noqa: E402
from s2a2_jax.export import torch_modules as tm  # noqa: E402

TOL = 1e-4
CASES = {
    "act-baseline": ("act", "baseline", {}),
    "act-s2a2": ("act", "s2a2", {}),
    "act-wo_spec": ("act", "wo_spec", {}),
    "act-wo_spat": ("act", "wo_spat", {}),
    "diffusion-s2a2": ("diffusion", "s2a2", {}),
    "diffusion-baseline": (
        "diffusion",
        "baseline",
        dict(sampler="ddim", num_inference_steps=4, resize_hw=(12, 12)),
    ),
    "vqbet-s2a2": ("vqbet", "s2a2", {}),
    "vqbet-baseline": ("vqbet", "baseline", dict(encoder_hw=(12, 12))),
}


def _stats(cfg, rng):
    """Normalization statistics from random data (mean/std and min/max both exercised)."""
    data = {k: np.asarray(v) * 1.5 + 0.2 for k, v in convert.example_inputs(cfg, 8, 7).items()}
    data["actions"] = rng.normal(0.3, 2.0, (64, cfg.d_action))
    return base.compute_norm_stats(data)


def _make(case, rng):
    name, cond, kw = CASES[case]
    cfg = policies.config(name, "ci", cond, **kw)
    cfg = cfg.with_norm_stats(_stats(cfg, rng))
    return cfg, cfg.create(jax.random.key(0))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Every case exported, its JAX reference, and the outputs of policy.pt without jax."""
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("export")
    out = {}
    for case in CASES:
        cfg, model = _make(case, rng)
        dest = convert.export_model(cfg, model, root / case, onnx=False, check=False)
        obs = convert.example_inputs(cfg, 1, seed=11)
        ref, noise = convert.jax_reference(cfg, model, obs, jax.random.key(3))
        inputs = convert._torch_inputs(cfg, obs, noise)
        np.savez(dest / "io.npz", *[x.numpy() for x in inputs])
        out[case] = dict(cfg=cfg, model=model, dest=dest, obs=obs, noise=noise, ref=ref)
    script = textwrap.dedent(
        """
        import sys, json, numpy as np
        sys.modules["jax"] = None  # any import of jax now fails
        import torch
        res = {}
        for d in sys.argv[1:]:
            prog = torch.jit.load(d + "/policy.pt")
            with np.load(d + "/io.npz") as f:
                xs = [torch.from_numpy(f[f"arr_{i}"]) for i in range(len(f.files))]
            with torch.no_grad():
                np.save(d + "/pt_out.npy", prog(*xs).numpy())
            bad = ("jax", "flax", "policies")
            res[d] = [m for m, v in sys.modules.items() if v and m.split(".")[0] in bad]
        print(json.dumps(res))
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script, *[str(v["dest"]) for v in out.values()]],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    for v in out.values():
        v["pt_out"] = np.load(v["dest"] / "pt_out.npy")
        v["pt_modules"] = loaded[str(v["dest"])]
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_twin_and_program_match_jax(exported, case):
    e = exported[case]
    cfg = e["cfg"]
    ref = e["ref"]
    assert ref.shape == (1, cfg.horizon, cfg.d_action)
    assert np.all(np.isfinite(ref)) and np.std(ref) > 1e-3
    prog = convert.build_program(cfg, e["model"])
    twin = convert.torch_actions(prog, cfg, e["obs"], e["noise"])
    np.testing.assert_allclose(twin, ref, atol=TOL, rtol=0)
    np.testing.assert_allclose(e["pt_out"], ref, atol=TOL, rtol=0)
    assert e["pt_modules"] == []  # jax/flax/policies were never imported by the program
    if e["noise"]:  # other noise -> other actions (the noise input is really used)
        other = {k: np.ascontiguousarray(v[..., ::-1]) * 50.0 + 1.0 for k, v in e["noise"].items()}
        assert np.max(np.abs(convert.torch_actions(prog, cfg, e["obs"], other) - ref)) > 1e-3


def test_export_files_and_safetensors_round_trip(exported):
    from safetensors.torch import load_file

    e = exported["diffusion-s2a2"]
    meta = json.loads((e["dest"] / "config.json").read_text())
    assert meta["policy"] == "diffusion" and meta["config"]["condition"] == "s2a2"
    assert meta["noise"]["step_noise"][0] == e["cfg"].num_train_timesteps
    stats = json.loads((e["dest"] / "norm_stats.json").read_text())
    assert set(stats) == {"rgb", "spatial_map", "spectrogram", "state", "actions"}
    # Rebuild the twin from the files alone and compare with the JAX reference.
    prog = tm.ExportedPolicy(meta["config"], stats)
    prog.load_state_dict(load_file(e["dest"] / "model.safetensors"), strict=True)
    out = convert.torch_actions(prog.eval(), e["cfg"], e["obs"], e["noise"])
    np.testing.assert_allclose(out, e["ref"], atol=TOL, rtol=0)


@pytest.mark.parametrize("case", ["act-s2a2", "diffusion-baseline", "vqbet-s2a2"])
def test_onnx_matches_jax(exported, tmp_path, case):
    ort = pytest.importorskip("onnxruntime")
    e = exported[case]
    cfg, model, obs, noise, ref = (e[k] for k in ("cfg", "model", "obs", "noise", "ref"))
    dest = convert.export_model(cfg, model, tmp_path / "e", onnx=True, check=False)
    meta = json.loads((dest / "config.json").read_text())
    assert meta["onnx"]["written"], meta["onnx"]
    sess = ort.InferenceSession(str(dest / "policy.onnx"), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    feed = dict(
        zip(names, [x.numpy() for x in convert._torch_inputs(cfg, obs, noise)], strict=True)
    )
    np.testing.assert_allclose(sess.run(None, feed)[0], ref, atol=TOL, rtol=0)


def test_temporal_ensembler_and_queue_match_jax():
    rng = np.random.default_rng(2)
    cfg = policies.config("act", "ci", "baseline")
    chunks = rng.normal(size=(7, 2, cfg.horizon, cfg.d_action)).astype(np.float32)
    state = base.ensemble_init(
        cfg, {k: np.zeros((2, *s[2:])) for k, s in cfg.obs_shapes(2).items()}
    )
    ens = tm.TemporalEnsembler(cfg.horizon, 0.3)
    for c in chunks:
        state, a_jax = base.ensemble_update(state, jax.numpy.asarray(c), 0.3)
        a_t = ens.update(torch.from_numpy(c)).numpy()
        np.testing.assert_allclose(a_t, np.asarray(a_jax), atol=1e-6)
    q = tm.ActionQueue(3, 1)
    out = []
    for i in range(2):
        q.push(torch.from_numpy(chunks[i]))
        out += [q.pop() for _ in range(3)]
        assert q.empty
    np.testing.assert_array_equal(torch.stack(out, 1).numpy()[:, :3], chunks[0][:, 1:4])


def _write_checkpoint(run_dir, cfg, model, drop=(), policy=None):
    """A checkpoint in the trainer's on-disk layout (seed axis of 1), config fields dropped."""
    from flax import nnx

    from s2a2_jax import trainer

    _, params, rest = nnx.split(model, nnx.Param, ...)
    add_seed = lambda t: jax.tree.map(lambda x: np.asarray(x)[None], t)
    cdict = trainer.config_to_dict(cfg)
    for f in drop:
        cdict.pop(f)
    if policy is not None:
        cdict["policy"] = policy
    meta = {
        "format": trainer.FORMAT,
        "config": cdict,
        "step": 1,
        "phase": 0,
        "seeds": [0],
        "rng_keys": [[0, 0]],
        "has_norm_stats": False,
    }
    ocp = trainer._ocp()
    model_tree = {
        "params": add_seed(nnx.to_pure_dict(params)),
        "rest": add_seed(trainer._savable(nnx.to_pure_dict(rest))),
    }
    mgr = trainer.checkpoint_manager(run_dir / "checkpoints")
    items = {
        "model": ocp.args.PyTreeSave(model_tree),
        "opt": ocp.args.PyTreeSave({"x": np.zeros(1)}),
        "meta": ocp.args.JsonSave(meta),
    }
    mgr.save(1, args=ocp.args.Composite(**items), force=True)
    mgr.wait_until_finished()
    mgr.close()


def test_export_run_old_config_and_wrong_policy(exported, tmp_path):
    e = exported["act-baseline"]
    # An earlier config version: no `pretrained_backbone` / `temporal_ensemble_coeff` fields.
    _write_checkpoint(
        tmp_path / "run",
        e["cfg"],
        e["model"],
        drop=("pretrained_backbone", "temporal_ensemble_coeff"),
    )
    dest = convert.export_run(tmp_path / "run", tmp_path / "out")
    meta = json.loads((dest / "config.json").read_text())
    assert meta["checks"]["torch_vs_jax_max_abs"] <= TOL
    prog = torch.jit.load(str(dest / "policy.pt"))
    out = convert.torch_actions(prog, e["cfg"], e["obs"], e["noise"])
    np.testing.assert_allclose(out, e["ref"], atol=TOL, rtol=0)
    # A policy without a torch twin.
    _write_checkpoint(tmp_path / "run2", e["cfg"], e["model"], policy="bet_transformer")
    with pytest.raises(ValueError, match="bet_transformer.*exportable"):
        convert.export_run(tmp_path / "run2", tmp_path / "out2")
    # Weights of another policy type under an ACT config.
    d = exported["diffusion-s2a2"]
    _write_checkpoint(tmp_path / "run3", e["cfg"], d["model"])
    with pytest.raises(ValueError, match="do not match"):
        convert.export_run(tmp_path / "run3", tmp_path / "out3")


def test_runner_select_action(exported):
    """Runner on raw sensors == JAX front-end + JAX policy + JAX temporal ensembling."""
    from audio import arrays, frontend
    from s2a2_jax.export.runner import S2A2Policy

    e = exported["act-wo_spat"]
    cfg, model = e["cfg"], e["model"]
    pol = S2A2Policy.from_exported(e["dest"])
    meta = pol.meta
    rng = np.random.default_rng(5)
    ac = frontend.AudioConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in meta["audio"].items()}
    )
    assert ac == dataclasses.replace(
        frontend.AudioConfig.preset("real"),
        map_height=16,
        map_width=16,
        spec_height=16,
        spec_width=16,
    )
    geo = arrays.real_layout()
    assert pol._frontend.fe.geometry == geo
    # The front-end itself is tested in tests/audio; reuse its compiled update here.
    fe_update = pol._frontend._update
    fe_state = pol._frontend.fe.init(None)
    pol.reset()
    jstate = None
    for _ in range(2):
        window = rng.normal(size=(geo.n_mics, ac.n_samples)).astype(np.float32)
        rgb = rng.integers(0, 256, (cfg.n_cams, *cfg.image_hw, 3), dtype=np.uint8)
        state = rng.normal(size=(cfg.d_state,)).astype(np.float32)
        a = pol.select_action({"rgb": rgb, "audio": window, "state": state})
        fe_state, feats = fe_update(fe_state, window)
        feats = {k: np.asarray(v) for k, v in feats.items()}
        obs = {
            "rgb": rgb[None] / 255.0,
            "spectrogram": feats["spectrogram"][None],
            "state": state[None],
        }
        obs = base.normalize_obs(
            cfg, {k: jax.numpy.asarray(v, jax.numpy.float32) for k, v in obs.items()}
        )
        if jstate is None:
            jstate = cfg.exec_init(obs)
        jstate, a_j = cfg.exec_step(model, jstate, obs, jax.random.key(0))
        a_j = np.asarray(base.unnormalize_actions(cfg, a_j))[0]
        np.testing.assert_allclose(a, a_j, atol=TOL, rtol=0)
    with pytest.raises(ValueError, match="audio"):
        S2A2Policy.from_exported(e["dest"]).select_action({"rgb": rgb, "state": state})
