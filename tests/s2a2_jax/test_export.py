"""Export to PyTorch: the torch twins and the exported ``policy.pt`` reproduce the JAX policies.

Oracle: the JAX model itself (``model.sample_actions`` on normalized obs, unnormalized), with the
sampler noise drawn from the same key (``convert.jax_noise``); tolerance 1e-4 in float32.
``policy.pt`` is loaded in a subprocess in which ``import jax`` fails. Cases (CI presets, kept
small for time): ACT and the pi0-style policy (``tiny`` preset) under all four conditions;
Diffusion under ``s2a2`` (DDPM), ``baseline`` (DDIM, resize path) and ``wo_spat`` (2 DDIM
steps), ``wo_spec`` (2 DDIM steps); VQ-BeT under ``s2a2``, ``baseline`` (camera resize),
``wo_spec`` and ``wo_spat``. ONNX (onnxruntime) parity runs for ACT in CI, the others locally.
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
# One torch thread per pytest worker: CI runs 2 workers on 2 cores, and oversubscribed OpenMP
# threads spin at every barrier (see s2a2_jax/export/runner.py).
torch.set_num_threads(1)

from s2a2_jax.export import convert  # noqa: E402
from s2a2_jax.export import twins as tw  # noqa: E402

TOL = 1e-4
CASES = {  # name: (policy, condition, overrides) on the ci preset ("preset" overrides it)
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
    "diffusion-wo_spat": ("diffusion", "wo_spat", dict(sampler="ddim", num_inference_steps=2)),
    "vqbet-wo_spec": ("vqbet", "wo_spec", {}),
    "diffusion-wo_spec": ("diffusion", "wo_spec", dict(sampler="ddim", num_inference_steps=2)),
    "vqbet-wo_spat": ("vqbet", "wo_spat", {}),
    "pi0-baseline": ("pi0", "baseline", dict(preset="tiny")),
    "pi0-s2a2": ("pi0", "s2a2", dict(preset="tiny")),
    "pi0-wo_spec": ("pi0", "wo_spec", dict(preset="tiny")),
    "pi0-wo_spat": ("pi0", "wo_spat", dict(preset="tiny")),
}


def _stats(cfg, rng):
    """Normalization statistics from random data (mean/std and min/max both exercised)."""
    data = {k: np.asarray(v) * 1.5 + 0.2 for k, v in convert.example_inputs(cfg, 8, 7).items()}
    data["actions"] = rng.normal(0.3, 2.0, (64, cfg.d_action))
    return base.compute_norm_stats(data)


def _make(case, rng):
    name, cond, kw = CASES[case]
    kw = dict(kw)
    cfg = policies.config(name, kw.pop("preset", "ci"), cond, **kw)
    cfg = cfg.with_norm_stats(_stats(cfg, rng))
    return cfg, cfg.create(jax.random.key(0))


def _real_record(cfg):
    """The front-end record of the ``real`` preset and layout at the policy's sizes."""
    from audio import arrays, frontend
    from s2a2_jax import frontend_record

    ac = dataclasses.replace(
        frontend.AudioConfig.preset("real"),
        map_height=cfg.map_hw[0],
        map_width=cfg.map_hw[1],
        spec_height=cfg.spec_hw[0],
        spec_width=cfg.spec_hw[1],
    )
    return frontend_record.make(ac, arrays.real_layout(), "real_rectangle", "test")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Every case exported, its JAX reference, and the outputs of policy.pt without jax."""
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("export")
    out = {}
    for case in CASES:
        cfg, model = _make(case, rng)
        # act-wo_spat carries the robot's front-end (as if trained on imported demonstrations).
        fe = _real_record(cfg) if case == "act-wo_spat" else None
        dest = convert.export_model(cfg, model, root / case, onnx=False, check=False, frontend=fe)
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
        torch.set_num_threads(1)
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
    assert meta["format"] == tw.FORMAT
    assert meta["noise"]["step_noise"][0] == e["cfg"].num_train_timesteps
    stats = json.loads((e["dest"] / "norm_stats.json").read_text())
    assert set(stats) == {"rgb", "spatial_map", "spectrogram", "state", "actions"}
    # Rebuild the twin from the files alone and compare with the JAX reference.
    prog = tw.ExportedPolicy(meta["config"], stats)
    prog.load_state_dict(load_file(e["dest"] / "model.safetensors"), strict=True)
    out = convert.torch_actions(prog.eval(), e["cfg"], e["obs"], e["noise"])
    np.testing.assert_allclose(out, e["ref"], atol=TOL, rtol=0)


def test_runner_reads_format_1_and_rejects_unknown_formats(exported, tmp_path):
    """An export folder of format 1 (policy layout 1: Diffusion Policy's ``backbone_*`` config
    fields and ``backbone`` / ``kp`` weight names) loads and its rebuilt twin reproduces JAX; an
    unknown format fails naming the format found and the one expected."""
    import shutil

    from safetensors.torch import load_file, save_file

    from s2a2_jax.export import runner

    e = exported["diffusion-s2a2"]
    old = tmp_path / "v1"
    shutil.copytree(e["dest"], old)
    meta = json.loads((old / "config.json").read_text())
    c = meta["config"]
    c["backbone_width"], c["backbone_norm"] = c.pop("resnet_width"), c.pop("resnet_norm")
    meta["format"] = "s2a2-export-1"
    (old / "config.json").write_text(json.dumps(meta))
    v1_name = lambda k: k.replace(".trunk.", ".backbone.").replace(".keypoints.", ".kp.")
    sd = {v1_name(k): v for k, v in load_file(old / "model.safetensors").items()}
    assert any(".backbone." in k for k in sd) and any(".kp." in k for k in sd)
    save_file(sd, old / "model.safetensors")
    out = convert.torch_actions(runner.load_twin(old), e["cfg"], e["obs"], e["noise"])
    np.testing.assert_allclose(out, e["ref"], atol=TOL, rtol=0)
    pol = runner.S2A2Policy.from_exported(old, optimize=False, warmup=False)
    assert pol.cfg["resnet_width"] == e["cfg"].resnet_width and "backbone_width" not in pol.cfg
    meta["format"] = "s2a2-export-9"
    (old / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=f"'s2a2-export-9' found.*expected '{tw.FORMAT}'"):
        runner.S2A2Policy.from_exported(old)


# ACT only in CI: the TorchScript-to-ONNX exporter takes 2-7 minutes per model on a 2-core runner
# for the unrolled samplers of Diffusion (100 DDPM steps), pi0 (10 Euler steps) and VQ-BeT; add
# their cases here (diffusion-baseline, vqbet-s2a2, pi0-wo_spat) to check them locally.
@pytest.mark.slow
@pytest.mark.parametrize("case", ["act-s2a2"])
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
    ens = tw.TemporalEnsembler(cfg.horizon, 0.3)
    for c in chunks:
        state, a_jax = base.ensemble_update(state, jax.numpy.asarray(c), 0.3)
        a_t = ens.update(torch.from_numpy(c)).numpy()
        np.testing.assert_allclose(a_t, np.asarray(a_jax), atol=1e-6)
    q = tw.ActionQueue(3, 1)
    out = []
    for i in range(2):
        q.push(torch.from_numpy(chunks[i]))
        out += [q.pop() for _ in range(3)]
        assert q.empty
    np.testing.assert_array_equal(torch.stack(out, 1).numpy()[:, :3], chunks[0][:, 1:4])


def _write_checkpoint(run_dir, cfg, model, drop=(), policy=None):
    """A checkpoint in the trainer's on-disk layout (seed axis of 1), config fields dropped."""
    import orbax.checkpoint as ocp
    from flax import nnx

    from s2a2_jax.train import checkpoint, configio

    _, params, rest = nnx.split(model, nnx.Param, ...)
    add_seed = lambda t: jax.tree.map(lambda x: np.asarray(x)[None], t)
    cdict = configio.config_to_dict(cfg)
    for f in drop:
        cdict.pop(f)
    if policy is not None:
        cdict["policy"] = policy
    meta = {
        "format": checkpoint.FORMAT,
        "config": cdict,
        "step": 1,
        "phase": 0,
        "seeds": [0],
        "rng_keys": [[0, 0]],
        "has_norm_stats": False,
    }
    model_tree = {
        "params": add_seed(nnx.to_pure_dict(params)),
        "rest": add_seed(checkpoint.key_data_tree(nnx.to_pure_dict(rest))),
    }
    mgr = checkpoint.checkpoint_manager(run_dir / "checkpoints")
    items = {
        "model": ocp.args.PyTreeSave(model_tree),
        "opt": ocp.args.PyTreeSave({"x": np.zeros(1)}),
        "meta": ocp.args.JsonSave(meta),
    }
    mgr.save(1, args=ocp.args.Composite(**items), force=True)
    mgr.wait_until_finished()
    mgr.close()


#: Per policy: the case whose model is checkpointed, and optional config fields an earlier config
#: version did not have (their defaults equal the case's values, so the weights still fit).
OLD_CONFIG = {
    "act": ("act-baseline", ("pretrained_backbone", "temporal_ensemble_coeff")),
    "diffusion": ("diffusion-s2a2", ("prediction_type", "mask_loss")),
    "vqbet": ("vqbet-s2a2", ("gpt_dropout", "vq_revive")),
    "pi0": ("pi0-s2a2", ("time_beta",)),
}


@pytest.mark.parametrize("name", list(OLD_CONFIG))
def test_export_run_old_config_and_wrong_policy(exported, tmp_path, name):
    case, drop = OLD_CONFIG[name]
    e = exported[case]
    names = list(OLD_CONFIG)
    other = exported[OLD_CONFIG[names[(names.index(name) + 1) % len(names)]][0]]
    # An earlier config version: optional fields missing from the stored config.
    _write_checkpoint(tmp_path / "run", e["cfg"], e["model"], drop=drop)
    dest = convert.export_run(tmp_path / "run", tmp_path / "out", onnx=False, check=False)
    meta = json.loads((dest / "config.json").read_text())
    assert meta["policy"] == name and all(f in meta["config"] for f in drop)
    prog = torch.jit.load(str(dest / "policy.pt"))
    out = convert.torch_actions(prog, e["cfg"], e["obs"], e["noise"])
    np.testing.assert_allclose(out, e["ref"], atol=TOL, rtol=0)
    # Weights of another policy type under this policy's config.
    _write_checkpoint(tmp_path / "run3", e["cfg"], other["model"])
    with pytest.raises(ValueError, match=f"do not match a {name!r} model"):
        convert.export_run(tmp_path / "run3", tmp_path / "out3")
    # Another policy type's config stored under this policy's name.
    _write_checkpoint(tmp_path / "run4", other["cfg"], other["model"], policy=name)
    with pytest.raises(ValueError, match=f"does not match a {name!r} config"):
        convert.export_run(tmp_path / "run4", tmp_path / "out4")
    if name == "act":  # a policy without a torch twin
        _write_checkpoint(tmp_path / "run2", e["cfg"], e["model"], policy="bet_transformer")
        with pytest.raises(ValueError, match="bet_transformer.*exportable"):
            convert.export_run(tmp_path / "run2", tmp_path / "out2")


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
        S2A2Policy.from_exported(e["dest"], warmup=False).select_action(
            {"rgb": rgb, "state": state}
        )


def test_runner_pi0_action_queue(exported):
    """pi0 through the runner: one planned chunk per ``n_action_steps`` calls, popped in order,
    equal to the JAX model on the same history and noise."""
    from s2a2_jax.export.runner import S2A2Policy

    e = exported["pi0-baseline"]
    cfg, model = e["cfg"], e["model"]
    pol = S2A2Policy.from_exported(e["dest"], seed=4)
    assert pol._frontend is None and pol.ensembler is None
    rng = np.random.default_rng(6)
    obs = {
        "rgb": rng.uniform(size=(cfg.n_cams, *cfg.image_hw, 3)).astype(np.float32),
        "state": rng.normal(size=(cfg.d_state,)).astype(np.float32),
    }
    gen = torch.Generator().manual_seed(4)
    noise = torch.randn(tw.noise_shapes(pol.cfg, 1)["noise"], generator=gen).numpy()
    acts = [pol.select_action(obs) for _ in range(cfg.n_action_steps + 1)]
    batch = {k: v[None, None] for k, v in obs.items()}
    from flax import nnx

    graphdef, state = nnx.split(model)
    from policies import pi0 as jpi0

    @jax.jit
    def run(state, obs, x1):
        m = nnx.merge(graphdef, state)
        o = base.normalize_obs(cfg, obs)
        kv = m.prefix_kv(o)
        s = o["state"][:, -1]
        v = lambda x, t: m.velocity_cached(kv, s, x, t)
        chunk = jpi0.euler_integrate(v, x1, cfg.n_inference_steps)[..., : cfg.d_action]
        return base.unnormalize_actions(cfg, chunk)

    ref = np.asarray(run(state, batch, jax.numpy.asarray(noise)))[0]
    want = ref[cfg.exec_start : cfg.exec_start + cfg.n_action_steps]
    np.testing.assert_allclose(np.stack(acts[:-1]), want, atol=TOL, rtol=0)
    assert np.max(np.abs(acts[-1] - acts[0])) > 1e-3  # a new chunk with new noise


@pytest.mark.parametrize(
    "mod, forbidden",
    [
        ("s2a2_jax.export", ("torch", "jax")),
        ("s2a2_jax.export.twins", ("jax", "flax")),
        ("s2a2_jax.export.runner", ("jax", "flax")),  # jax only once the audio front-end runs
        ("s2a2_jax.export.convert", ("torch",)),  # torch on first export
    ],
)
def test_export_import_layering(mod, forbidden):
    code = f"import sys, {mod}; bad = [m for m in {forbidden!r} if m in sys.modules]; print(bad)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "[]", f"import {mod} imported {r.stdout}"
