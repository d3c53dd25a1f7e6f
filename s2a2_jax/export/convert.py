"""Checkpoint -> files the robot loads with PyTorch alone.

``export_run(run_dir, dest)`` (what ``python train.py --stage export`` calls) loads the latest
checkpoint under ``run_dir/checkpoints`` and exports seed 0 with :func:`export_model`, which
writes into ``dest``:

* ``model.safetensors``: the weights of :class:`twins.ExportedPolicy` under the twins' names
  (``model.*``) plus the normalization buffers (``normalizer.*``);
* ``config.json``: ``{"format" (:data:`twins.FORMAT`), "policy", "config" (the policy config
  dict), "inputs" (name -> shape at batch 1), "noise" (name -> shape), "output", "audio" (the
  front-end config the policy was trained with), "geometry" (the microphone layout it was
  trained with; the robot may replace it by its calibration), "frontend" (where that record
  came from: setup name, source, a note when it was assumed), "checks" (parity figures
  measured at export)}``;
* ``norm_stats.json``: the normalization statistics (``{key: {mean, std, min, max}}``);
* ``policy.pt``: a TorchScript program (``torch.jit.trace`` at batch 1) mapping raw observations
  (+ noise) to the unnormalized action chunk; ``torch.jit.load`` needs no project code;
* ``policy.onnx``: the same program in ONNX (opset 17), checked with onnxruntime when installed;
* ``setup.json`` (only with ``setup=``): the rig's calibration the policy is exported for,
  checked against its training geometry and rate; the runner computes the features with its
  geometry (never another front-end config) unless told otherwise.

:func:`jax_reference` is the JAX side of the parity checks: it draws the sampler's noise exactly
as the JAX sampler does from a key, so the torch program given that noise must reproduce it.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from s2a2_jax.export import guard

EXPORTABLE = ("act", "diffusion", "vqbet", "pi0")
"""Policies with a torch twin."""


def _twins():
    """The torch twins (imported on first use: importing this module does not import torch)."""
    from s2a2_jax.export import twins

    return twins


# --------------------------------------------------------------------------------------------
# Weights: NNX model -> twin state dict
# --------------------------------------------------------------------------------------------


def _resolve(jmod, path: str):
    """The JAX submodule at a torch module path (``encoders.rgb.blocks.0.c1``)."""
    cur = jmod
    for part in path.split(".") if path else ():
        if part.isdigit():
            cur = cur[int(part)]
        else:
            try:
                cur = getattr(cur, part)
            except AttributeError:
                cur = cur[part]
    return cur


def _np(v) -> np.ndarray:
    return np.asarray(v[...], np.float32)


def _conv_norm(jcn) -> dict[str, np.ndarray]:
    """A Flax ConvNorm -> {conv.weight, conv.bias} (BN folded) or + {bn.weight, bn.bias}."""
    from policies.encoders import BatchNorm, FrozenBatchNorm, GroupNorm

    k = _np(jcn.conv.kernel)  # HWIO
    bn = jcn.bn
    if isinstance(bn, GroupNorm):
        return {
            "conv.weight": k.transpose(3, 2, 0, 1),
            "bn.weight": _np(bn.scale),
            "bn.bias": _np(bn.bias),
        }
    if isinstance(bn, FrozenBatchNorm | BatchNorm):
        s = _np(bn.scale) / np.sqrt(_np(bn.var) + 1e-5)
        b = _np(bn.bias) - _np(bn.mean) * s
        return {"conv.weight": (k * s).transpose(3, 2, 0, 1), "conv.bias": b}
    raise ValueError(f"unsupported norm layer {type(bn).__name__}")


def twin_state_dict(twin, jmodel, resize_mats: dict | None = None) -> dict[str, np.ndarray]:
    """Maps the weights of an NNX policy onto its torch twin's names.

    Args:
        twin: the torch twin (``twins.ACT``, ``twins.DiffusionPolicy``, ...).
        jmodel: the NNX model it mirrors.
        resize_mats: ``{module path: (resize_y, resize_x)}`` for resizing encoders.

    Returns:
        ``{name: array}`` covering every entry of ``twin.state_dict()``.
    """
    import torch.nn as tnn

    tw = _twins()
    out: dict[str, np.ndarray] = {}
    handled: list[str] = []
    for name, mod in twin.named_modules():
        if any(name.startswith(h + ".") for h in handled):
            continue
        pre = f"{name}." if name else ""
        if isinstance(mod, tw.ConvNorm):
            out.update({pre + k: v for k, v in _conv_norm(_resolve(jmodel, name)).items()})
            handled.append(name)
        elif isinstance(mod, tw.Conv1d):
            j = _resolve(jmodel, name)
            k = _np(j.kernel)  # (k, in, out)
            w = k[::-1].transpose(1, 2, 0) if j.transpose else k.transpose(2, 1, 0)
            out[pre + "conv.weight"] = np.ascontiguousarray(w)
            out[pre + "conv.bias"] = _np(j.bias)
            handled.append(name)
        elif isinstance(mod, tnn.Conv2d):
            j = _resolve(jmodel, name)
            out[pre + "weight"] = _np(j.kernel).transpose(3, 2, 0, 1)
            if mod.bias is not None:
                out[pre + "bias"] = _np(j.bias)
        elif isinstance(mod, tnn.Linear):
            j = _resolve(jmodel, name)
            out[pre + "weight"] = _np(j.kernel).T
            if mod.bias is not None:
                out[pre + "bias"] = _np(j.bias)
        elif isinstance(mod, tnn.LayerNorm | tnn.GroupNorm):
            j = _resolve(jmodel, name)
            out[pre + "weight"] = _np(j.scale)
            out[pre + "bias"] = _np(j.bias)
        else:
            for pname, _ in mod.named_parameters(recurse=False):
                out[pre + pname] = _np(getattr(_resolve(jmodel, name), pname))
            if isinstance(mod, tw.KeypointEncoder) and mod.resize:
                ry, rx = (resize_mats or {})[name]
                out[pre + "resize_y"], out[pre + "resize_x"] = ry, rx
    if isinstance(twin, tw.Pi0):
        out["time_emb"] = pi0_time_table(jmodel.cfg)
    want = twin.state_dict()
    extra = [k for k in want if k not in out and k != "coeffs"]
    if extra:
        raise ValueError(f"no JAX weights mapped to twin entries {extra[:5]}")
    out["coeffs"] = want["coeffs"].numpy() if "coeffs" in want else None
    out = {k: v for k, v in out.items() if v is not None}
    for k, v in out.items():
        if tuple(v.shape) != tuple(want[k].shape):
            raise ValueError(
                f"{k}: JAX weight shape {v.shape} != twin shape {tuple(want[k].shape)}"
            )
    return {k: np.ascontiguousarray(v, np.float32) for k, v in out.items()}


def pi0_time_table(cfg) -> np.ndarray:
    """The flow-time embeddings (n_inference_steps, expert_width) the JAX Euler loop computes.

    Taken from ``policies.pi0.time_embedding`` inside a ``lax.scan`` of the same form as
    ``euler_integrate`` (t = 1 + i dt in float32), so the twin sees JAX's own float32 values.
    """
    from policies import pi0

    n = int(cfg.n_inference_steps)
    dt = -1.0 / n

    @jax.jit
    def table():
        def step(c, i):
            t = jnp.full((1,), 1.0 + i * dt, jnp.float32)
            return c, pi0.time_embedding(t, cfg.expert_width)[0]

        return jax.lax.scan(step, 0, jnp.arange(n, dtype=jnp.float32))[1]

    return np.asarray(table(), np.float32)


def resize_matrices(cfg) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``jax.image.resize`` (bilinear) as separable matrices for each resizing encoder."""
    # Diffusion Policy and VQ-BeT resize the camera images only.
    rhw, keys = getattr(cfg, "resize_hw", None), ("rgb",)
    if cfg.name == "vqbet":
        rhw = cfg.encoder_hw
    out = {}
    if rhw is None:
        return out
    hw = {"rgb": cfg.image_hw, "spatial_map": cfg.map_hw, "spectrogram": cfg.spec_hw}
    for k in keys:
        if k == "state" or tuple(hw[k]) == tuple(rhw):
            continue
        h, w = hw[k]
        ry = jax.image.resize(jnp.eye(h), (rhw[0], h), "bilinear")
        rx = jax.image.resize(jnp.eye(w), (rhw[1], w), "bilinear")
        out[f"encoders.{k}"] = (np.asarray(ry, np.float32), np.asarray(rx, np.float32))
    return out


# --------------------------------------------------------------------------------------------
# JAX reference with explicit noise
# --------------------------------------------------------------------------------------------


def jax_noise(cfg, batch_size: int, key: jax.Array) -> dict[str, np.ndarray]:
    """The noise the JAX sampler draws from ``key`` (names/shapes of ``noise_shapes``)."""
    shape = (batch_size, cfg.horizon, cfg.d_action)
    if cfg.name == "diffusion":
        if cfg.sampler == "ddpm":
            keys = jax.random.split(key, cfg.num_train_timesteps + 1)
            x_t = jax.random.normal(keys[0], shape, jnp.float32)
            steps = jax.vmap(lambda k: jax.random.normal(k, shape, jnp.float32))(keys[1:])
            return {"x_t": np.asarray(x_t), "step_noise": np.asarray(steps)}
        return {"x_t": np.asarray(jax.random.normal(key, shape, jnp.float32))}
    if cfg.name == "vqbet":  # jax.random.categorical = argmax(logits + gumbel(key, shape))
        g_shape = (batch_size, cfg.n_query_tokens, cfg.vq_levels, cfg.vq_codes)
        return {"gumbel": np.asarray(jax.random.gumbel(key, g_shape, jnp.float32))}
    if cfg.name == "pi0":  # Pi0.sample_actions: x at t = 1, padded to max_action_dim
        p_shape = (batch_size, cfg.horizon, cfg.max_action_dim)
        return {"noise": np.asarray(jax.random.normal(key, p_shape, jnp.float32))}
    return {}


def jax_reference(cfg, model, obs: dict, key: jax.Array) -> tuple[np.ndarray, dict]:
    """JAX actions (unnormalized, (B, horizon, d_action)) for raw ``obs`` and the noise used.

    Returns:
        ``(actions, noise)`` with ``noise`` the explicit noise arrays of ``key``.
    """
    from flax import nnx

    from policies import base

    obs = {k: jnp.asarray(obs[k]) for k in cfg.obs_keys}
    b = obs["state"].shape[0]
    graphdef, state = nnx.split(model)

    @jax.jit  # weights as arguments, not constants folded into the program
    def run(state, obs, key):
        chunk = nnx.merge(graphdef, state).sample_actions(base.normalize_obs(cfg, obs), key)
        return base.unnormalize_actions(cfg, chunk)

    return np.asarray(run(state, obs, key)), jax_noise(cfg, b, key)


# --------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------


def _config_dict(cfg) -> dict[str, Any]:
    from s2a2_jax import train

    return train.config_to_dict(cfg)


def policy_frontend(cfg, frontend: dict | None = None) -> dict[str, Any]:
    """The front-end record an export carries: the one the policy was trained with.

    Args:
        cfg: the policy config.
        frontend: its training record (``s2a2_jax.frontend_record``: from the dataset, via
            the checkpoint meta); None: the simulator's defaults at the policy's map size,
            with a note saying the record was assumed.

    Returns:
        The record (``audio``, ``geometry``, ``setup``, ``source``, maybe ``note``).

    Raises:
        ValueError: the record's map or spectrogram size is not the policy's input size, or
            its map channels are not the policy's (both named).
    """
    from s2a2_jax import frontend_record

    if frontend is None:
        return frontend_record.sim_default(cfg.map_hw[0], source="export (no record)")
    frontend_record.check(frontend)
    rec = dict(frontend)
    audio = rec["audio"]
    got = {
        "spatial map": (audio["map_height"], audio["map_width"]),
        "spectrogram": (audio["spec_height"], audio["spec_width"]),
    }
    want = {"spatial map": tuple(cfg.map_hw), "spectrogram": tuple(cfg.spec_hw)}
    for k in got:
        if tuple(got[k]) != tuple(want[k]):
            raise ValueError(
                f"the training front-end makes {got[k]} px {k}s but the policy takes {want[k]}"
            )
    n_arrays = int(rec["geometry"]["n_arrays"])
    channels = 3 if audio.get("map_variant") == "E" else n_arrays
    if "spatial_map" in cfg.obs_keys and channels != int(cfg.n_map_channels):
        raise ValueError(
            f"the training front-end makes {channels}-channel maps ({n_arrays} arrays, variant "
            f"{audio.get('map_variant')}) but the policy takes {cfg.n_map_channels}"
        )
    return rec


def build_program(cfg, model):
    """The torch :class:`ExportedPolicy` of an NNX policy, weights loaded, in eval mode."""
    import torch

    tw = _twins()
    cdict = _config_dict(cfg)
    stats = cfg.norm_stats.to_dict() if cfg.norm_stats is not None else None
    prog = tw.ExportedPolicy(cdict, stats)
    sd = twin_state_dict(prog.model, model, resize_matrices(cfg))
    with warnings.catch_warnings():  # read-only views of JAX arrays; load_state_dict copies
        warnings.simplefilter("ignore", UserWarning)
        prog.model.load_state_dict({k: torch.from_numpy(v) for k, v in sd.items()}, strict=True)
    return prog.eval()


def example_inputs(cfg, batch_size: int = 1, seed: int = 0):
    """Random raw observations (numpy, ``{key: (B, T_obs, ...)}``) for tracing and checks."""
    obs = cfg.fake_obs(batch_size, jax.random.key(seed))
    return {k: np.asarray(v, np.float32) for k, v in obs.items()}


def _torch_inputs(cfg, obs: dict, noise: dict):
    import torch

    tw = _twins()
    keys = [k for k in tw.OBS_KEY_ORDER if k in cfg.obs_keys]
    names = list(tw.noise_shapes(_config_dict(cfg), 1))
    return tuple(torch.from_numpy(np.asarray(obs[k], np.float32)) for k in keys) + tuple(
        torch.from_numpy(np.asarray(noise[n], np.float32)) for n in names
    )


def torch_actions(program, cfg, obs: dict, noise: dict) -> np.ndarray:
    """Runs a torch program (twin or loaded ``policy.pt``) on numpy obs and noise."""
    import torch

    with torch.no_grad():
        return program(*_torch_inputs(cfg, obs, noise)).numpy()


def export_model(
    cfg,
    model,
    dest: str | os.PathLike,
    *,
    onnx: bool = True,
    check: bool = True,
    frontend: dict | None = None,
    setup=None,
) -> Path:
    """Writes the export files (see the module docstring) for one NNX policy into ``dest``.

    Args:
        cfg: the policy config (with its normalization statistics).
        model: the NNX model.
        dest: output folder (created; files are written to a temporary folder first and moved).
        onnx: also write ``policy.onnx`` (skipped with a note in config.json if it fails).
        check: measure torch-vs-JAX parity on random inputs and store it in config.json.
        frontend: the front-end record the policy was trained with (see
            :func:`policy_frontend`; None: the simulator's defaults, noted as assumed).
        setup: the rig's calibration (``audio.calibration.Setup``, a setup file or a shipped
            setup's name), written as ``setup.json`` (None: none).

    Returns:
        ``dest`` as a Path.

    Raises:
        ValueError: ``dest`` exists and is not an export (``guard.check_replaceable``), the
            setup is invalid or its array counts or rate are not the policy's
            (``frontend_record.rig_setup``), or the parity check failed
            (``guard.check_parity``: non-finite actions or a difference above
            ``guard.PARITY_TOL``); nothing is written then.
        FileNotFoundError: no such setup file.
    """
    import torch
    from safetensors.numpy import save_file

    from s2a2_jax import frontend_record

    if cfg.name not in EXPORTABLE:
        raise ValueError(f"cannot export policy {cfg.name!r}: exportable {list(EXPORTABLE)}")
    tw = _twins()
    dest = Path(dest)
    guard.check_replaceable(dest)  # before the work; nothing the export did not write goes
    rig = None
    if setup is not None:  # checked before the work too
        rec = policy_frontend(cfg, frontend)
        rig = frontend_record.rig_setup(setup, rec["geometry"], rec["audio"]["fs_hz"])
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=dest.parent))
    prog = build_program(cfg, model)
    cdict = _config_dict(cfg)
    obs = example_inputs(cfg, 1)
    noise = jax_noise(cfg, 1, jax.random.key(1))
    inputs = _torch_inputs(cfg, obs, noise)
    keys = [k for k in tw.OBS_KEY_ORDER if k in cfg.obs_keys]
    noise_names = list(tw.noise_shapes(cdict, 1))
    checks: dict[str, Any] = {}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(prog, inputs, check_trace=False)
        ref_t = prog(*inputs).numpy()
    extra = {"config.json": json.dumps(cdict)}
    torch.jit.save(traced, str(tmp / "policy.pt"), _extra_files=extra)
    save_file(
        {k: v.contiguous().numpy() for k, v in prog.state_dict().items()}, tmp / "model.safetensors"
    )
    if check:
        ref_j, _ = jax_reference(cfg, model, obs, jax.random.key(1))
        checks["torch_vs_jax_max_abs"] = float(np.max(np.abs(ref_t - ref_j)))
        try:
            guard.check_parity(ref_t, ref_j)
        except ValueError:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    onnx_note: dict[str, Any] = {"written": False}
    if onnx:
        onnx_note = _export_onnx(prog, inputs, keys + noise_names, ref_t, tmp / "policy.onnx")
    meta = export_meta(cfg, onnx=onnx_note, checks=checks, frontend=frontend)
    if rig is not None:
        from audio import calibration

        calibration.save_setup(rig, tmp / frontend_record.RIG_SETUP_FILE)
        meta["frontend"]["rig_setup"] = {"name": rig.name, "file": frontend_record.RIG_SETUP_FILE}
    (tmp / "config.json").write_text(json.dumps(meta, indent=1))
    stats = cfg.norm_stats.to_dict() if cfg.norm_stats is not None else {}
    (tmp / "norm_stats.json").write_text(json.dumps(stats, indent=1))
    guard.write_marker(tmp, {"format": tw.FORMAT, "policy": cfg.name})
    try:  # again: the folder may have changed while the export ran
        guard.check_replaceable(dest)
    except ValueError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if dest.exists():
        shutil.rmtree(dest)
    os.replace(tmp, dest)
    return dest


def export_meta(
    cfg, *, onnx: dict | None = None, checks: dict | None = None, frontend: dict | None = None
) -> dict[str, Any]:
    """The ``config.json`` content of a policy config (see the module docstring), batch 1;
    ``frontend`` as in :func:`export_model`."""
    tw = _twins()
    cdict = _config_dict(cfg)
    shapes = cfg.obs_shapes(1)
    rec = policy_frontend(cfg, frontend)
    return {
        "format": tw.FORMAT,
        "policy": cfg.name,
        "config": cdict,
        "inputs": {k: list(shapes[k]) for k in tw.OBS_KEY_ORDER if k in cfg.obs_keys},
        "noise": {n: list(s) for n, s in tw.noise_shapes(cdict, 1).items()},
        "output": [1, cfg.horizon, cfg.d_action],
        "batch_size": 1,
        "audio": rec["audio"],
        "geometry": rec["geometry"],
        "frontend": {k: v for k, v in rec.items() if k not in ("audio", "geometry")},
        "onnx": onnx if onnx is not None else {"written": False},
        "checks": checks or {},
    }


def _export_onnx(prog, inputs, names, ref: np.ndarray, path: Path) -> dict[str, Any]:
    """Writes ``policy.onnx`` and checks it with onnxruntime; returns a note for config.json."""
    import torch

    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                prog,
                inputs,
                str(path),
                input_names=names,
                output_names=["actions"],
                opset_version=17,
                dynamo=False,
            )
    except Exception as e:  # noqa: BLE001 - any exporter failure means "not expressible"
        if path.exists():
            path.unlink()
        return {"written": False, "reason": f"{type(e).__name__}: {e}"[:500]}
    note: dict[str, Any] = {"written": True, "opset": 17}
    try:
        import onnxruntime as ort
    except ImportError:
        note["checked"] = "onnxruntime not installed"
        return note
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {n: x.numpy() for n, x in zip(names, inputs, strict=True)}
    feed = {k: v for k, v in feed.items() if k in {i.name for i in sess.get_inputs()}}
    out = sess.run(None, feed)[0]
    diff = float(np.max(np.abs(out - ref)))
    note["onnxruntime_vs_torch_max_abs"] = diff
    if not diff <= 1e-3:  # also catches NaN
        path.unlink()
        note.update(written=False, reason=f"onnxruntime output differs from torch by {diff}")
    return note


def export_run(
    run_dir: str | os.PathLike,
    dest: str | os.PathLike,
    *,
    onnx: bool = True,
    check: bool = True,
    setup=None,
) -> Path:
    """Exports seed 0 of the latest checkpoint under ``run_dir/checkpoints`` into ``dest``.

    A checkpoint whose stored config lacks fields added later gets their defaults (as
    ``train.config_from_dict`` does); ``onnx``, ``check`` and ``setup`` (the rig's
    calibration, read before the checkpoint) are passed to :func:`export_model`.

    Raises:
        FileNotFoundError: no checkpoint there, or no such setup file.
        ValueError: the checkpoint's policy has no torch twin (names the exportable ones); an
            invalid setup, or one that does not fit the policy.
    """
    from s2a2_jax import train

    if setup is not None:
        from audio import calibration

        if not isinstance(setup, calibration.Setup):
            setup = calibration.load_setup(setup)
    run_dir = Path(run_dir)
    ckpt = train.load_checkpoint(
        run_dir / "checkpoints" if (run_dir / "checkpoints").is_dir() else run_dir
    )
    name = ckpt.config.get("policy")
    if name not in EXPORTABLE:
        raise ValueError(
            f"cannot export the checkpoint in {run_dir}: its policy is {name!r}, exportable "
            f"policies are {list(EXPORTABLE)}"
        )
    try:
        cfg = train.config_from_dict(ckpt.config)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"the checkpoint's stored config does not match a {name!r} config of this version "
            f"(another policy type?): {e}"
        ) from e
    if cfg.norm_stats is None and ckpt.norm_stats is not None:
        cfg = cfg.with_norm_stats(ckpt.norm_stats)
    _check_weights(cfg, ckpt.model_state["params"], name)
    model = train.restore_model(ckpt, seed_index=0, cfg=cfg)
    frontend = (ckpt.meta or {}).get("frontend")
    return export_model(cfg, model, dest, onnx=onnx, check=check, frontend=frontend, setup=setup)


def _flat_shapes(tree, prefix=()) -> dict[str, tuple[int, ...]]:
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flat_shapes(v, (*prefix, str(k))))
        return out
    return {".".join(prefix): tuple(np.shape(tree))}


def _check_weights(cfg, params: dict, name: str) -> None:
    """Raises ValueError unless the checkpoint's parameters are those of ``cfg``'s model."""
    from flax import nnx

    abstract = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    _, want_params, _ = nnx.split(abstract, nnx.Param, ...)
    want = _flat_shapes(nnx.to_pure_dict(want_params))
    got = _flat_shapes(params)
    missing = sorted(set(want) - set(got))
    unexpected = sorted(set(got) - set(want))
    bad = [k for k in set(want) & set(got) if got[k][-len(want[k]) :] != want[k] or not want[k]]
    bad = [k for k in bad if want[k]]
    if missing or unexpected or bad:
        raise ValueError(
            f"the checkpoint's weights do not match a {name!r} model of its stored config "
            f"(another policy type or architecture?): missing {missing[:4]}, unexpected "
            f"{unexpected[:4]}, wrong shapes {sorted(bad)[:4]}"
        )
