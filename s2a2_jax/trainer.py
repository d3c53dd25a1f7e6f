"""Training: optimizer presets, a jitted functional NNX train step, multi-seed vmap, data
parallelism, orbax checkpoints with exact resume, and a logging training loop.

The pieces, bottom up:

* :func:`make_optimizer` turns a policy's :class:`policies.base.OptimizerPreset` (the paper's
  table: AdamW/Adam, learning rate, weight decay, schedule, gradient clipping) into an optax
  transformation; :func:`lr_schedule` is its schedule alone.
* :class:`TrainState` holds one model functionally: ``params`` (every ``nnx.Param``, the only
  thing the optimizer touches), ``rest`` (everything else: frozen BatchNorm ``Buffer``\\ s,
  running ``nnx.BatchStat``\\ s, RNG state), the step counter and a NaN/Inf marker.
  :func:`make_train_step` builds ``(state, opt_state, batch, key) -> (state, opt_state,
  metrics)`` from the graphdef of ``nnx.split(model, nnx.Param, ...)`` (jitted with the state
  and optimizer state donated, or plain for composing with ``vmap``).
* :class:`Trainer` (and the one-call :func:`train`) runs several seeds at once by vmapping the
  step over a leading seed axis of the state, optimizer state and keys, shards the batch over a
  ``("data",)`` mesh of all devices (parameters replicated; XLA inserts the gradient
  all-reduce), writes orbax checkpoints, metrics as JSON lines and TensorBoard event files, and
  shows a progress bar with rate and ETA.
* :func:`load_checkpoint` reads a checkpoint back with nothing but the files (config JSON, model
  state as nested dicts of numpy arrays, normalization statistics, step, RNG keys, phase,
  data-loader position); :func:`restore_model` rebuilds the NNX model from it.

Conventions:

* Step numbers count completed optimizer steps: checkpoint ``N`` holds the state after ``N``
  steps, and "step N" in an error message is the N-th step (1-based).
* The key of step ``n`` (0-based) of seed ``s`` is ``fold_in(train_key_s, n)`` with
  ``train_key_s = fold_in(key(s), 1)``; the model is created from ``fold_in(key(s), 0)``. So a
  seed trains identically alone or inside a multi-seed run, and a resumed run draws the same
  keys as an uninterrupted one. (Alone, one seed runs without ``vmap``; the vmapped multi-seed
  step agrees with it to float32 rounding, not bit for bit.)
* Batches: host numpy dicts in the policy layout of ``policies.base``; ``rgb`` may come as
  uint8 (converted to [0, 1] on the device, a quarter of the transfer) and other float arrays
  in any float dtype (cast to float32). When the config carries ``norm_stats``, the step
  normalizes the batch on the device (``policies.base.normalize_batch``).
* Phases (VQ-BeT): ``cfg.phases = ((name, steps), ...)`` run in order, each with a fresh
  optimizer state (``cfg.optimizer_for(name)``), only ``model.trainable(name)`` updated, and
  ``model.loss(batch, key, phase=name)``. The phase is stored with each checkpoint; a resume
  inside or at the end of a phase continues exactly.
* Checkpoints (``run_dir/checkpoints/<step>/``, orbax, written to a temporary folder and
  renamed): ``model`` (``{"params", "rest"}`` as plain nested dicts, seed axis first), ``opt``
  (the optax state), ``norm`` (normalization statistics) and ``meta`` (JSON: format tag, policy
  config, step, phase, seeds, raw RNG key data, data-loader position, run length). Starting a
  fresh run in a folder that holds checkpoints is refused unless ``resume`` or ``overwrite``.
* Compiled functions are cached per (config, mesh, schedule, seed-count) setup, so a second
  Trainer of the same setup in one process (a resume, a sweep) does not compile again.
* Multi-seed batches: by default all seeds see the *same* batch each step (one data stream, one
  host-to-device copy; the seeds differ in initialization and in every random draw of the loss).
  With ``batch_per_seed=True`` the iterator yields arrays with a leading seed axis
  ``(S, B, ...)`` and each seed trains on its own data order.
* No host round trip inside the loop except the metrics fetch every ``log_every`` steps (which
  also checks the NaN/Inf marker), checkpoint saves and evaluation.
* Multi-host: set ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` (or
  run under a cluster manager that ``jax.distributed`` detects and set only the address) and
  call :func:`init_distributed` before any other JAX call; each process then feeds its own
  ``B / n_processes`` slice of the global batch, and only process 0 writes logs. Checkpoints
  need a folder all processes share.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import socket
import struct as _struct
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

FORMAT = "s2a2-trainer-1"
"""Checkpoint format tag stored in every checkpoint's meta JSON."""

SCHEDULES = ("constant", "cosine", "warmup", "cosine_decay")
OPTIMIZERS = ("adam", "adamw")

# ------------------------------------------------------------------------------------------
# Distributed setup
# ------------------------------------------------------------------------------------------


def init_distributed() -> bool:
    """Calls ``jax.distributed.initialize`` when ``JAX_COORDINATOR_ADDRESS`` is set.

    ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` (integers) are passed on when set; otherwise
    ``jax.distributed`` detects them from the cluster environment (SLURM, Open MPI, ...). Must
    run before any other JAX computation. Returns True when this process is (now) part of a
    multi-process run. Idempotent.
    """
    if jax.distributed.is_initialized():
        return True
    address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    if not address:
        return False
    kw: dict[str, Any] = {"coordinator_address": address}
    for env, name in (("JAX_NUM_PROCESSES", "num_processes"), ("JAX_PROCESS_ID", "process_id")):
        v = os.environ.get(env)
        if v is not None:
            try:
                kw[name] = int(v)
            except ValueError:
                raise ValueError(f"{env} must be an integer, got {v!r}") from None
    try:
        jax.distributed.initialize(**kw)
    except RuntimeError as e:
        raise RuntimeError(
            f"jax.distributed.initialize({kw}) failed: {e}. Call "
            "s2a2_jax.trainer.init_distributed() at program start, before any JAX computation."
        ) from e
    return True


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis ``"data"`` over ``devices`` (default: all devices of all hosts)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("make_mesh needs at least one device")
    return Mesh(np.asarray(devices), ("data",))


# ------------------------------------------------------------------------------------------
# Optimizer
# ------------------------------------------------------------------------------------------


def _optimizer_preset(cfg: Any):
    """The OptimizerPreset of a policy config (``cfg.optimizer``) or a preset itself."""
    opt = getattr(cfg, "optimizer", cfg)
    for f in ("name", "lr", "weight_decay", "schedule"):
        if not hasattr(opt, f):
            raise ValueError(
                f"expected a policy config with an `optimizer` preset or an OptimizerPreset, got "
                f"{type(cfg).__name__} (missing field {f!r})"
            )
    return opt


def lr_schedule(cfg: Any, total_steps: int | None = None, lr_scale: float = 1.0) -> optax.Schedule:
    """The learning-rate schedule of a policy's optimizer preset.

    Schedules (``opt.schedule``):

    * ``constant``: ``lr`` throughout (ACT).
    * ``cosine``: linear warm-up from 0 to ``lr`` over ``warmup_steps``, then cosine decay to 0
      at ``total_steps`` (diffusers' ``get_cosine_schedule_with_warmup``, Diffusion Policy).
    * ``warmup``: linear warm-up from 0 to ``lr`` over ``warmup_steps``, then constant (the
      paper's "warmup only", VQ-BeT).
    * ``cosine_decay``: linear warm-up from ``lr / (warmup_steps + 1)`` to ``lr``, cosine decay
      to ``final_lr`` at step ``decay_steps`` (warm-up included), then constant (openpi's
      ``CosineDecaySchedule``, pi0).

    Args:
        cfg: a policy config (uses ``cfg.optimizer``) or an OptimizerPreset.
        total_steps: length of the run for ``cosine`` (default ``opt.train_steps``).
        lr_scale: multiplies every learning rate of the schedule.

    Returns:
        ``step (int array) -> learning rate (float32)``.
    """
    opt = _optimizer_preset(cfg)
    if opt.schedule not in SCHEDULES:
        raise ValueError(f"unknown lr schedule {opt.schedule!r}; valid: {list(SCHEDULES)}")
    if not lr_scale > 0:
        raise ValueError(f"lr_scale must be > 0, got {lr_scale}")
    lr = float(opt.lr) * lr_scale
    warmup = int(getattr(opt, "warmup_steps", 0) or 0)
    if opt.schedule == "constant":
        return optax.constant_schedule(lr)
    if opt.schedule == "warmup":
        if warmup <= 0:
            return optax.constant_schedule(lr)
        return optax.linear_schedule(0.0, lr, warmup)
    if opt.schedule == "cosine":
        total = int(total_steps if total_steps is not None else getattr(opt, "train_steps", 0))
        if total <= 0:
            raise ValueError(f"the cosine schedule needs total_steps > 0, got {total}")
        decay = max(total - warmup, 1)

        def cosine(step):
            step = jnp.asarray(step, jnp.float32)
            warm = lr * step / max(warmup, 1)
            progress = jnp.clip((step - warmup) / decay, 0.0, 1.0)
            cos = lr * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
            return jnp.where(step < warmup, warm, cos)

        return cosine
    decay_steps = int(getattr(opt, "decay_steps", 0) or 0)
    final = float(getattr(opt, "final_lr", 0.0)) * lr_scale
    if decay_steps <= warmup:
        raise ValueError(
            f"cosine_decay needs decay_steps > warmup_steps, got {decay_steps} <= {warmup}"
        )
    return optax.warmup_cosine_decay_schedule(
        init_value=lr / (warmup + 1),
        peak_value=lr,
        warmup_steps=warmup,
        decay_steps=decay_steps,
        end_value=final,
    )


def make_optimizer(
    cfg: Any,
    total_steps: int | None = None,
    *,
    lr_scale: float = 1.0,
    grad_clip_norm: float | None = -1.0,
) -> optax.GradientTransformation:
    """The optax optimizer of a policy's preset (paper's hyperparameter table).

    Order of operations, matching PyTorch's ``clip_grad_norm_`` followed by ``torch.optim``:
    clip the global gradient norm, then

    * ``adamw``: Adam moments, plus decoupled weight decay ``lr * wd * p`` (torch ``AdamW``);
    * ``adam``: L2 term ``wd * p`` added to the gradient *before* the Adam moments (torch
      ``Adam(weight_decay=wd)``, which LeRobot's Diffusion Policy and VQ-BeT use).

    Weight decay applies to every parameter (LeRobot does not exclude norms or biases).

    Args:
        cfg: a policy config (its ``optimizer`` field) or an OptimizerPreset.
        total_steps: run length for the ``cosine`` schedule (default the preset's train_steps).
        lr_scale: multiplier on every learning rate.
        grad_clip_norm: global-norm clip; ``-1`` (default) takes the preset's
            ``grad_clip_norm``; ``None`` or ``0`` disables clipping.

    Returns:
        An ``optax.GradientTransformation``.
    """
    opt = _optimizer_preset(cfg)
    if opt.name not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {opt.name!r}; valid: {list(OPTIMIZERS)}")
    if grad_clip_norm is not None and grad_clip_norm < 0:
        grad_clip_norm = getattr(opt, "grad_clip_norm", None)
    b1, b2 = (float(b) for b in getattr(opt, "betas", (0.9, 0.999)))
    eps = float(getattr(opt, "eps", 1e-8))
    wd = float(opt.weight_decay)
    schedule = lr_schedule(opt, total_steps, lr_scale)
    parts = []
    if grad_clip_norm:
        parts.append(optax.clip_by_global_norm(float(grad_clip_norm)))
    if opt.name == "adam" and wd:
        parts.append(optax.add_decayed_weights(wd))
    parts.append(optax.scale_by_adam(b1=b1, b2=b2, eps=eps))
    if opt.name == "adamw" and wd:
        parts.append(optax.add_decayed_weights(wd))
    parts.append(optax.scale_by_learning_rate(schedule))
    return optax.chain(*parts)


# ------------------------------------------------------------------------------------------
# Train state and step
# ------------------------------------------------------------------------------------------


@struct.dataclass
class TrainState:
    """One model, functionally (add a leading seed axis ``(S, ...)`` for a multi-seed run).

    Attributes:
        params: ``nnx.State`` of every ``nnx.Param`` (trained).
        rest: ``nnx.State`` of every other variable (frozen BatchNorm buffers, running
            BatchNorm statistics, RNG state): carried through the loss, never optimized.
        step: int32 (), optimizer steps completed.
        nonfinite_step: int32 (), the first 1-based step whose loss or gradient norm was NaN or
            Inf, or -1 if none so far.
    """

    params: Any
    rest: Any
    step: jax.Array
    nonfinite_step: jax.Array


class Phase(NamedTuple):
    """One training phase (VQ-BeT trains its VQ-VAE first, then the policy).

    Attributes:
        name: passed to ``model.loss(batch, key, phase=name)`` when the run has several phases.
        steps: optimizer steps in this phase; the last phase always runs to the end of the run.
        trainable: an NNX filter selecting the ``nnx.Param``\\ s trained in this phase (None =
            all); the others get no update at all (not even weight decay).
        optimizer: the phase's OptimizerPreset (None = the config's ``optimizer``).
    """

    name: str
    steps: int | None = None
    trainable: Any = None
    optimizer: Any = None


def phases_of(cfg: Any, model: Any = None, phases: Sequence[Any] | None = None) -> tuple:
    """The training phases of a policy config, as :class:`Phase` tuples.

    The policy contract (VQ-BeT): ``cfg.phases = ((name, steps), ...)``, the phase's optimizer
    from ``cfg.optimizer_for(name)`` and its trainable parameters from ``model.trainable(name)``
    (an NNX filter). A config without ``phases`` trains in one phase ``"train"`` with
    ``cfg.optimizer``.

    Args:
        cfg: the policy config.
        model: the model (an abstract one from ``nnx.eval_shape`` is enough) for ``trainable``.
        phases: explicit phases overriding the config's (Phase, (name, steps) or dicts).
    """
    if phases is None:
        phases = getattr(cfg, "phases", None)
    if not phases:
        return (Phase("train", None, None, None),)
    out = []
    for p in phases:
        if isinstance(p, Phase):
            out.append(p)
            continue
        if isinstance(p, Mapping):
            name, steps = p["name"], p.get("steps")
        else:
            name, steps = p[0], p[1]
        trainable = model.trainable(name) if hasattr(model, "trainable") else None
        opt_for = getattr(cfg, "optimizer_for", None)
        optimizer = opt_for(name) if callable(opt_for) else None
        out.append(Phase(str(name), None if steps is None else int(steps), trainable, optimizer))
    for p in out[:-1]:
        if p.steps is None or p.steps < 0:
            raise ValueError(
                f"every phase but the last needs steps >= 0; phase {p.name!r} has steps={p.steps}"
            )
    return tuple(out)


def _preprocess(cfg: Any, batch: Mapping[str, Any], normalize: bool) -> dict[str, Any]:
    """Device-side batch preparation: uint8 RGB -> float32 [0, 1], other low-precision arrays
    -> float32, then the config's normalization (when ``normalize``)."""

    def cast(path, x):
        name = getattr(path[-1], "key", None) if path else None
        if x.dtype == jnp.uint8 and name == "rgb":
            return x.astype(jnp.float32) / 255.0
        if jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != jnp.float32:
            return x.astype(jnp.float32)
        return x

    batch = jax.tree_util.tree_map_with_path(cast, dict(batch))
    if normalize:
        from policies.base import normalize_batch

        batch = normalize_batch(cfg, batch)
    return batch


def _param_mask(params: Any, trainable: Any) -> Any:
    """A pytree of bools like ``params``: True where the NNX filter ``trainable`` matches."""
    pred = nnx.filterlib.to_predicate(trainable)
    flat = nnx.to_flat_state(params)
    mask = {path: bool(pred(path, var)) for path, var in flat}
    return jax.tree_util.tree_map_with_path(
        lambda kp, _: mask[tuple(getattr(k, "key", getattr(k, "idx", k)) for k in kp)],
        nnx.to_pure_dict(params),
    )


def _masked(tx: optax.GradientTransformation, params: Any, trainable: Any):
    """``tx`` on the parameters ``trainable`` selects; zero updates (and no state) elsewhere."""
    if trainable is None:
        return tx
    pure_mask = _param_mask(params, trainable)
    labels = jax.tree.map(lambda m: "train" if m else "frozen", pure_mask)
    template = jax.tree.map(lambda x: x, params)
    nnx.replace_by_pure_dict(template, labels)
    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, template)


def make_train_step(
    graphdef: Any,
    tx: optax.GradientTransformation,
    *,
    cfg: Any = None,
    schedule: optax.Schedule | None = None,
    phase: str | None = None,
    phase_start: int = 0,
    normalize: bool = False,
    jit: bool = True,
) -> Callable:
    """The train step ``(state, opt_state, batch, key) -> (state, opt_state, metrics)``.

    The model is ``nnx.merge(graphdef, state.params, state.rest)``; ``model.loss(batch, key)``
    (``phase=phase`` added when given) returns ``(loss, metrics)``; gradients are taken with
    respect to ``state.params`` only; variables in ``state.rest`` that the loss mutates (running
    BatchNorm statistics) come back updated. A NaN/Inf loss or gradient norm sets
    ``nonfinite_step`` (the step still runs; the caller stops the run).

    Args:
        graphdef: from ``nnx.split(model, nnx.Param, ...)``.
        tx: the optimizer (:func:`make_optimizer`), initialized on ``state.params``.
        cfg: the policy config; needed when ``normalize`` is True.
        schedule: learning-rate schedule, evaluated at ``state.step - phase_start`` for the
            ``lr`` metric (omit to skip the metric).
        phase: phase name passed to ``model.loss`` (None: not passed).
        phase_start: global step at which this phase's optimizer started.
        normalize: normalize the batch with ``cfg.norm_stats`` inside the step.
        jit: return the function jitted with ``donate_argnums=(0, 1)``; False returns the plain
            function (to compose with ``vmap`` and ``jit`` yourself).

    Returns:
        The step function. ``batch``: ``{"obs": {...}, "actions": (B, horizon, d_action),
        "action_is_pad": (B, horizon)}`` (host or device arrays); ``key``: a PRNG key used as is;
        ``metrics``: dict of float32 scalars (the model's, plus ``loss``, ``grad_norm``, ``lr``).
    """
    loss_kw = {} if phase is None else {"phase": phase}

    def step(state: TrainState, opt_state, batch, key):
        batch = _preprocess(cfg, batch, normalize)

        def loss_of(params):
            # copy=True: fresh Variables in this trace, so BatchNorm may update its stats.
            model = nnx.merge(graphdef, params, state.rest, copy=True)
            loss, metrics = model.loss(batch, key, **loss_kw)
            _, _, new_rest = nnx.split(model, nnx.Param, ...)
            return loss, (metrics, new_rest)

        (loss, (metrics, new_rest)), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = tx.update(grads, opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        first_bad = jnp.where(
            (state.nonfinite_step < 0) & ~finite, state.step + 1, state.nonfinite_step
        )
        out = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        out["loss"] = jnp.asarray(loss, jnp.float32)
        out["grad_norm"] = grad_norm.astype(jnp.float32)
        if schedule is not None:
            out["lr"] = jnp.asarray(schedule(state.step - phase_start), jnp.float32)
        new_state = TrainState(
            params=params,
            rest=new_rest,
            step=state.step + 1,
            nonfinite_step=first_bad.astype(jnp.int32),
        )
        return new_state, opt_state, out

    return jax.jit(step, donate_argnums=(0, 1)) if jit else step


def init_state(cfg: Any, key: jax.Array) -> tuple[Any, TrainState]:
    """Builds the model from ``key`` and returns ``(graphdef, TrainState at step 0)``."""
    graphdef, params, rest = nnx.split(cfg.create(key), nnx.Param, ...)
    return graphdef, TrainState(params, rest, jnp.int32(0), jnp.int32(-1))


def seed_keys(seeds: Sequence[int]) -> tuple[jax.Array, jax.Array]:
    """``(init_keys (S,), train_keys (S,))`` typed PRNG keys of the given integer seeds."""
    base = jnp.stack([jax.random.key(int(s)) for s in seeds])
    fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))
    return fold(base, 0), fold(base, 1)


def unstack_seed(tree: Any, index: int) -> Any:
    """Selects seed ``index`` of a pytree with a leading seed axis."""
    return jax.tree.map(lambda x: x[index], tree)


# ------------------------------------------------------------------------------------------
# Config <-> JSON
# ------------------------------------------------------------------------------------------


def _jsonable(x: Any) -> Any:
    if hasattr(x, "to_dict") and callable(x.to_dict):
        return _jsonable(x.to_dict())
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, np.generic):
        return x.item()
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    raise ValueError(f"cannot store {type(x).__name__} value {x!r} in the config JSON")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a policy config: ``{"policy": cfg.name, <field>: value, ...}``."""
    if not dataclasses.is_dataclass(cfg):
        raise ValueError(f"expected a policy config dataclass, got {type(cfg).__name__}")
    out = {"policy": getattr(type(cfg), "name", type(cfg).__name__)}
    for f in dataclasses.fields(cfg):
        out[f.name] = _jsonable(getattr(cfg, f.name))
    return out


def _from_jsonable(value: Any, template: Any, name: str) -> Any:
    if value is None:
        return None
    if name == "norm_stats":
        from policies.base import NormStats

        return NormStats.from_dict(value)
    if dataclasses.is_dataclass(template) and isinstance(value, Mapping):
        kw = {}
        for f in dataclasses.fields(template):
            if f.name in value:
                kw[f.name] = _from_jsonable(value[f.name], getattr(template, f.name), f.name)
        return type(template)(**kw)
    if isinstance(template, tuple) and isinstance(value, list):
        if template and all(isinstance(t, tuple) for t in template):
            return tuple(_from_jsonable(v, template[0], name) for v in value)
        return tuple(_from_jsonable(v, None, name) if isinstance(v, list) else v for v in value)
    if isinstance(value, list):
        return tuple(_from_jsonable(v, None, name) if isinstance(v, list) else v for v in value)
    return value


def config_from_dict(d: Mapping[str, Any], cls: type | None = None) -> Any:
    """Rebuilds a policy config from :func:`config_to_dict` output.

    Args:
        d: the dict (``d["policy"]`` names the registered policy).
        cls: the config class (default ``policies.config_class(d["policy"])``).
    """
    d = dict(d)
    name = d.pop("policy", None)
    if cls is None:
        import policies

        if name is None:
            raise ValueError("config dict has no 'policy' entry; pass cls explicitly")
        cls = policies.config_class(name)
    template = cls(**{k: d[k] for k in ("condition",) if k in d})
    kw = {}
    fields = {f.name for f in dataclasses.fields(cls)}
    for k, v in d.items():
        if k not in fields:
            raise ValueError(f"field {k!r} of the stored config is not a field of {cls.__name__}")
        kw[k] = _from_jsonable(v, getattr(template, k), k)
    return cls(**kw)


# ------------------------------------------------------------------------------------------
# Metrics output: JSON lines and TensorBoard event files
# ------------------------------------------------------------------------------------------

_CRC_TABLE: list[int] = []


def _crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli), as TFRecord framing needs."""
    if not _CRC_TABLE:
        for i in range(256):
            c = i
            for _ in range(8):
                c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
            _CRC_TABLE.append(c)
    crc = 0xFFFFFFFF
    for b in data:
        crc = _CRC_TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    c = _crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _pb_bytes(field: int, payload: bytes) -> bytes:
    return _varint((field << 3) | 2) + _varint(len(payload)) + payload


def _event_bytes(wall_time: float, step: int, *, version: str = "", scalars=None) -> bytes:
    """A serialized ``tensorboard.Event`` (wall_time=1 double, step=2 int64, file_version=3,
    summary=5 with repeated Value{tag=1, simple_value=2 float})."""
    msg = b"\x09" + _struct.pack("<d", wall_time) + b"\x10" + _varint(int(step))
    if version:
        msg += _pb_bytes(3, version.encode())
    if scalars:
        values = b"".join(
            _pb_bytes(1, _pb_bytes(1, tag.encode()) + b"\x15" + _struct.pack("<f", float(v)))
            for tag, v in scalars.items()
        )
        msg += _pb_bytes(5, values)
    return msg


class EventWriter:
    """A minimal TensorBoard event-file writer for scalars (TFRecord framing, no TF needed).

    Args:
        logdir: folder for the ``events.out.tfevents.*`` file (created).
    """

    def __init__(self, logdir: str | os.PathLike):
        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        name = f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}"
        self.path = self.logdir / name
        n = 0
        while self.path.exists():
            n += 1
            self.path = self.logdir / f"{name}.{n}"
        self._f = open(self.path, "ab")  # noqa: SIM115 (kept open for the run)
        self._write(_event_bytes(time.time(), 0, version="brain.Event:2"))

    def _write(self, data: bytes) -> None:
        header = _struct.pack("<Q", len(data))
        self._f.write(header + _struct.pack("<I", _masked_crc(header)))
        self._f.write(data + _struct.pack("<I", _masked_crc(data)))

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        """Writes one event holding ``{tag: value}`` at ``step`` (non-finite values included)."""
        if values:
            self._write(_event_bytes(time.time(), step, scalars=values))
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def read_events(path: str | os.PathLike) -> list[tuple[int, dict[str, float]]]:
    """Reads back the scalar events of one event file written by :class:`EventWriter`:
    ``[(step, {tag: value}), ...]`` (checks both CRCs; raises ValueError on corruption)."""
    data = Path(path).read_bytes()
    out, pos = [], 0
    while pos < len(data):
        header = data[pos : pos + 8]
        if len(header) < 8 or _struct.unpack("<I", data[pos + 8 : pos + 12])[0] != _masked_crc(
            header
        ):
            raise ValueError(f"{path}: corrupted record header at byte {pos}")
        (n,) = _struct.unpack("<Q", header)
        body = data[pos + 12 : pos + 12 + n]
        crc = data[pos + 12 + n : pos + 16 + n]
        if len(body) < n or _struct.unpack("<I", crc)[0] != _masked_crc(body):
            raise ValueError(f"{path}: corrupted record body at byte {pos}")
        out.append(_parse_event(body))
        pos += 16 + n
    return [e for e in out if e[1]]


def _read_varint(b: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        c = b[i]
        i += 1
        result |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return result, i


def _fields(b: bytes):
    i = 0
    while i < len(b):
        key, i = _read_varint(b, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _read_varint(b, i)
        elif wire == 1:
            v, i = b[i : i + 8], i + 8
        elif wire == 5:
            v, i = b[i : i + 4], i + 4
        elif wire == 2:
            n, i = _read_varint(b, i)
            v, i = b[i : i + n], i + n
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield field, v


def _parse_event(b: bytes) -> tuple[int, dict[str, float]]:
    step, scalars = 0, {}
    for field, v in _fields(b):
        if field == 2:
            step = v
        elif field == 5:
            for f2, value in _fields(v):
                if f2 != 1:
                    continue
                tag, x = "", math.nan
                for f3, w in _fields(value):
                    if f3 == 1:
                        tag = w.decode()
                    elif f3 == 2:
                        x = _struct.unpack("<f", w)[0]
                scalars[tag] = x
    return step, scalars


class MetricsLogger:
    """JSON lines (``metrics.jsonl``) plus one TensorBoard run per seed (``tb/seed_<s>``).

    Each JSON line: ``{"kind": "train" | "eval", "step": int, "seed": int, "phase": str,
    <metric>: float, ...}``. Only process 0 writes. On resume, lines past the resumed step are
    dropped so the file has one history.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        seeds: Sequence[int],
        tensorboard: bool = True,
        resume_step: int | None = None,
    ):
        self.enabled = jax.process_index() == 0
        self.run_dir = Path(run_dir)
        self.seeds = list(seeds)
        self.path = self.run_dir / "metrics.jsonl"
        self._tb: dict[int, EventWriter] = {}
        if not self.enabled:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if resume_step is not None and self.path.exists():
            kept = [
                line
                for line in self.path.read_text().splitlines()
                if line.strip() and json.loads(line).get("step", 0) <= resume_step
            ]
            tmp = self.path.with_suffix(".jsonl.tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            os.replace(tmp, self.path)
        elif resume_step is None and self.path.exists():
            self.path.unlink()
        self._f = open(self.path, "a")  # noqa: SIM115 (kept open for the run)
        if tensorboard:
            self._tb = {s: EventWriter(self.run_dir / "tb" / f"seed_{s}") for s in self.seeds}

    def log(
        self,
        kind: str,
        step: int,
        phase: str,
        per_seed: Mapping[str, Any],
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        """Writes one line per seed. ``per_seed``: ``{name: (S,) values}`` or scalars shared by
        all seeds; ``extra``: JSON values written as is (not to TensorBoard)."""
        if not self.enabled:
            return
        for i, s in enumerate(self.seeds):
            rec: dict[str, Any] = {"kind": kind, "step": int(step), "seed": s, "phase": phase}
            tb = {}
            for k, v in per_seed.items():
                a = np.asarray(v)
                x = a.reshape(-1)[i] if a.ndim and a.size == len(self.seeds) else a
                if np.ndim(x) == 0 and np.issubdtype(np.asarray(x).dtype, np.number):
                    rec[k] = float(x)
                    tb[f"{kind}/{k}"] = float(x)
                else:
                    rec[k] = _jsonable(x)
            rec.update(extra or {})
            self._f.write(json.dumps(rec, allow_nan=True) + "\n")
            if s in self._tb:
                self._tb[s].scalars(step, tb)
        self._f.flush()

    def close(self) -> None:
        if self.enabled:
            self._f.close()
            for w in self._tb.values():
                w.close()


# ------------------------------------------------------------------------------------------
# Checkpoints
# ------------------------------------------------------------------------------------------


class NonFiniteLossError(RuntimeError):
    """Raised when a loss or gradient norm became NaN/Inf; ``step`` is the 1-based step."""

    def __init__(self, message: str, step: int, seed: int, last_checkpoint: int | None):
        super().__init__(message)
        self.step = step
        self.seed = seed
        self.last_checkpoint = last_checkpoint


class Checkpoint(NamedTuple):
    """What :func:`load_checkpoint` returns.

    Attributes:
        config: the policy config as a dict (:func:`config_from_dict` rebuilds it).
        model_state: ``{"params": nested dict, "rest": nested dict}`` of numpy arrays, leading
            seed axis ``(S, ...)`` unless ``seed_index`` was given; keys as in
            ``nnx.to_pure_dict`` of ``nnx.split(model, nnx.Param, ...)`` (list indices as
            strings).
        norm_stats: the stored normalization statistics (nested dict of numpy arrays) or None.
        step: optimizer steps completed.
        phase: index of the training phase the run was in.
        seeds: the run's integer seeds (one per entry of the seed axis).
        rng_keys: (S, key_size) uint32 raw key data of the per-seed training keys.
        data_position: what the batch iterator's ``state_dict()`` returned (or
            ``{"batches_consumed": n}``), or None.
        meta: the whole meta JSON (everything above that is JSON, plus ``num_steps`` etc.).
    """

    config: dict
    model_state: dict
    norm_stats: Any
    step: int
    phase: int
    seeds: list
    rng_keys: np.ndarray
    data_position: Any
    meta: dict


def _ocp():
    import orbax.checkpoint as ocp

    return ocp


def checkpoint_manager(directory: str | os.PathLike, keep: int = 3, create: bool = True):
    """An orbax CheckpointManager over ``directory`` keeping the last ``keep`` steps.

    Items per step: ``model`` and ``opt`` and ``norm`` (pytrees), ``meta`` (JSON). Orbax writes
    each step to a temporary folder and renames it when complete (atomic).
    """
    ocp = _ocp()
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create)
    tree = ocp.PyTreeCheckpointHandler
    handlers = {"model": tree(), "opt": tree(), "norm": tree(), "meta": ocp.JsonCheckpointHandler()}
    return ocp.CheckpointManager(
        Path(directory).absolute(), options=options, item_handlers=handlers
    )


def _resolve_checkpoint_dir(path: str | os.PathLike) -> tuple[Path, int | None]:
    """Accepts a run dir, its ``checkpoints`` folder or one step folder."""
    path = Path(path).absolute()
    if (path / "meta").is_dir() and path.name.isdigit():
        return path.parent, int(path.name)
    if (path / "checkpoints").is_dir():
        return path / "checkpoints", None
    return path, None


def _savable(tree: Any) -> Any:
    """Typed PRNG key leaves -> raw uint32 key data (orbax stores plain arrays)."""

    def conv(x):
        if hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            if isinstance(x, jax.ShapeDtypeStruct):
                return jax.eval_shape(jax.random.key_data, x)
            return jax.random.key_data(x)
        return x

    return jax.tree.map(conv, tree)


def _array_tree(x: Any) -> Any:
    """Nested dicts with numpy leaves: lists/tuples of numbers become arrays (so statistics
    given as ``NormStats.to_dict()`` lists are stored as arrays, not one scalar per entry)."""
    if isinstance(x, Mapping):
        return {str(k): _array_tree(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)) and not all(isinstance(v, (int, float, bool)) for v in x):
        return {str(i): _array_tree(v) for i, v in enumerate(x)}
    return np.asarray(x)


def _numpy_restore_args(metadata: Any) -> Any:
    ocp = _ocp()
    tree = getattr(metadata, "tree", metadata)
    return jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)


def load_checkpoint(
    path: str | os.PathLike, step: int | None = None, seed_index: int | None = None
) -> Checkpoint:
    """Reads a checkpoint with nothing but its files (no Python objects of the run needed).

    Args:
        path: a run directory, its ``checkpoints`` folder, or one step folder.
        step: which step (default: the latest, or the step folder's).
        seed_index: keep only this seed (drops the seed axis of ``model_state``).

    Returns:
        A :class:`Checkpoint` (``config, model_state, norm_stats, step, phase, seeds,
        rng_keys, data_position, meta``).

    Raises:
        FileNotFoundError: no checkpoint there.
        ValueError: not a checkpoint of this format, or a bad seed_index.
    """
    ocp = _ocp()
    directory, dir_step = _resolve_checkpoint_dir(path)
    if not directory.is_dir():
        raise FileNotFoundError(f"no checkpoint directory at {directory}")
    mgr = checkpoint_manager(directory, create=False)
    try:
        steps = mgr.all_steps()
        if step is None:
            step = dir_step if dir_step is not None else mgr.latest_step()
        if step is None or step not in steps:
            raise FileNotFoundError(
                f"no checkpoint for step {step} in {directory}; available steps: {sorted(steps)}"
            )
        meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        if not isinstance(meta, Mapping) or meta.get("format") != FORMAT:
            raise ValueError(f"{directory}/{step} is not an s2a2 trainer checkpoint ({FORMAT})")
        item_meta = mgr.item_metadata(step)
        items = {"model": item_meta["model"]}
        if meta.get("has_norm_stats"):
            items["norm"] = item_meta["norm"]
        args = {
            k: ocp.args.PyTreeRestore(restore_args=_numpy_restore_args(v)) for k, v in items.items()
        }
        restored = mgr.restore(step, args=ocp.args.Composite(**args))
    finally:
        mgr.close()
    model_state = jax.tree.map(np.asarray, dict(restored["model"]))
    for k in ("params", "rest"):
        model_state.setdefault(k, {})
    if seed_index is not None:
        n = len(meta["seeds"])
        if not 0 <= seed_index < n:
            raise ValueError(f"seed_index {seed_index} out of range for {n} seeds")
        model_state = unstack_seed(model_state, seed_index)
    norm = restored["norm"] if meta.get("has_norm_stats") else None
    if norm is not None:
        norm = jax.tree.map(np.asarray, norm)
    return Checkpoint(
        config=meta["config"],
        model_state=model_state,
        norm_stats=norm,
        step=int(meta["step"]),
        phase=int(meta.get("phase", 0)),
        seeds=list(meta["seeds"]),
        rng_keys=np.asarray(meta["rng_keys"], np.uint32),
        data_position=meta.get("data_position"),
        meta=dict(meta),
    )


def _fill(template: Any, pure: Any) -> Any:
    """Copies ``pure`` (nested dict of arrays, string or int keys) into a copy of the nnx.State
    ``template``; raw uint32 key data becomes typed PRNG keys where the template has keys."""

    def replace(var, value):
        t = var.get_value()
        if jax.dtypes.issubdtype(t.dtype, jax.dtypes.prng_key):
            value = jax.random.wrap_key_data(value)
        return var.replace(value)

    out = jax.tree.map(lambda x: x, template)
    nnx.replace_by_pure_dict(out, pure, replace)
    return out


def restore_model(ckpt: Checkpoint, seed_index: int = 0, cfg: Any = None) -> nnx.Module:
    """Builds the NNX model of one seed of a :class:`Checkpoint`.

    Args:
        ckpt: from :func:`load_checkpoint` (with or without ``seed_index``).
        seed_index: which seed when ``ckpt.model_state`` still has the seed axis.
        cfg: the policy config (default: rebuilt from ``ckpt.config``).
    """
    cfg = config_from_dict(ckpt.config) if cfg is None else cfg
    abstract = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    graphdef, params, rest = nnx.split(abstract, nnx.Param, ...)
    state = ckpt.model_state
    leaf = next(iter(jax.tree.leaves(state["params"])), None)
    ref = next(iter(jax.tree.leaves(params)), None)
    if leaf is not None and ref is not None and np.ndim(leaf) == len(ref.shape) + 1:
        state = unstack_seed(state, seed_index)
    state = jax.tree.map(jnp.asarray, state)
    return nnx.merge(graphdef, _fill(params, state["params"]), _fill(rest, state.get("rest", {})))


# ------------------------------------------------------------------------------------------
# Training loop
# ------------------------------------------------------------------------------------------


class TrainResult(NamedTuple):
    """What :meth:`Trainer.fit` returns.

    Attributes:
        state: final :class:`TrainState` with a leading seed axis.
        opt_state: final optimizer state (seed axis).
        step: optimizer steps completed.
        metrics: the last fetched training metrics ``{name: (S,) numpy}``.
        evals: ``[(step, eval_fn result), ...]``.
        checkpoints: steps saved by this call.
    """

    state: TrainState
    opt_state: Any
    step: int
    metrics: dict
    evals: list
    checkpoints: list


def _progress(enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class RateColumn(ProgressColumn):
        def render(self, task):
            speed = task.finished_speed or task.speed
            return Text("-- step/s" if speed is None else f"{speed:.2f} step/s")

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        disable=not enabled,
    )


def _host_batch(batch: Mapping[str, Any]) -> dict[str, Any]:
    """Host numpy view of a batch (float64 -> float32; everything else kept)."""

    def conv(x):
        a = np.asarray(x)
        return a.astype(np.float32) if a.dtype == np.float64 else a

    return jax.tree.map(conv, dict(batch))


#: Compiled init / optimizer-init / step functions of recent Trainer setups (so a second
#: Trainer of the same config, seeds count, mesh and schedule does not compile again).
_JIT_CACHE: dict = {}
_JIT_CACHE_SIZE = 16


class Trainer:
    """Trains one policy config for several seeds at once, data-parallel over devices.

    Args:
        cfg: a policy config (``create``, ``optimizer``; ``norm_stats`` used when present).
        seeds: integer seeds trained together (vmapped); the paper runs 3.
        run_dir: output folder: ``checkpoints/``, ``metrics.jsonl``, ``tb/seed_<s>/``. None
            writes nothing (no checkpoints, no logs).
        checkpoint_every: save every this many steps (0: only at the end); the end of the run
            is always saved.
        keep_checkpoints: how many of the latest checkpoints to keep.
        log_every: fetch metrics (and check for NaN/Inf) every this many steps.
        eval_every: call ``eval_fn`` every this many steps (0: only at the end, if given).
        eval_fn: ``eval_fn(state, step) -> dict``; ``state`` is the :class:`TrainState` with
            the seed axis (use :meth:`model` or :func:`unstack_seed`); values may be scalars or
            length-S sequences (one per seed). Logged with kind ``"eval"``.
        norm_stats: normalization statistics to store with the checkpoints (any pytree of
            arrays); default ``cfg.norm_stats.to_dict()`` when the config has them.
        normalize: normalize batches inside the step with ``cfg.norm_stats``; default: when
            the config carries stats.
        batch_per_seed: batches carry a leading seed axis ``(S, B, ...)`` (see module doc).
        devices: devices of the data mesh (default all); the global batch must divide evenly.
        lr_scale: multiplier on the preset's learning rates.
        grad_clip_norm: override of the preset's clip (``-1``: the preset's; None: off).
        phases: override of the config's phases (see :func:`phases_of`).
        progress: show a rich progress bar (process 0 only).
        tensorboard: write TensorBoard event files.
        overwrite: a fresh (not resumed) run deletes checkpoints already in ``run_dir``
            instead of refusing to start.
    """

    def __init__(
        self,
        cfg: Any,
        *,
        seeds: Sequence[int] = (0,),
        run_dir: str | os.PathLike | None = None,
        checkpoint_every: int = 1000,
        keep_checkpoints: int = 3,
        log_every: int = 50,
        eval_every: int = 0,
        eval_fn: Callable[[TrainState, int], Mapping[str, Any]] | None = None,
        norm_stats: Any = None,
        normalize: bool | None = None,
        batch_per_seed: bool = False,
        devices: Sequence[jax.Device] | None = None,
        lr_scale: float = 1.0,
        grad_clip_norm: float | None = -1.0,
        phases: Sequence[Any] | None = None,
        progress: bool = True,
        tensorboard: bool = True,
        overwrite: bool = False,
    ):
        seeds = [int(s) for s in seeds]
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds}")
        for name, v in (("checkpoint_every", checkpoint_every), ("eval_every", eval_every)):
            if v < 0:
                raise ValueError(f"{name} must be >= 0, got {v}")
        if log_every < 1 or keep_checkpoints < 1:
            raise ValueError(
                f"log_every and keep_checkpoints must be >= 1, got {log_every}, {keep_checkpoints}"
            )
        init_distributed()
        self.cfg = cfg
        self.seeds = seeds
        self.run_dir = None if run_dir is None else Path(run_dir)
        self.checkpoint_every = checkpoint_every
        self.keep_checkpoints = keep_checkpoints
        self.log_every = log_every
        self.eval_every = eval_every
        self.eval_fn = eval_fn
        if norm_stats is None and getattr(cfg, "norm_stats", None) is not None:
            norm_stats = cfg.norm_stats.to_dict()
        self.norm_stats = norm_stats
        self.normalize = (
            (getattr(cfg, "norm_stats", None) is not None)
            if normalize is None
            else (bool(normalize))
        )
        self.batch_per_seed = batch_per_seed
        self.mesh = make_mesh(devices)
        self.lr_scale = lr_scale
        self.grad_clip_norm = grad_clip_norm
        self.progress = progress
        self.tensorboard = tensorboard
        self.overwrite = overwrite
        self._repl = NamedSharding(self.mesh, P())
        spec = P(None, "data") if batch_per_seed else P("data")
        self._batch_sharding = NamedSharding(self.mesh, spec)
        abstract = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
        self.graphdef, abs_params, abs_rest = nnx.split(abstract, nnx.Param, ...)
        self.phases = phases_of(cfg, abstract, phases)
        self._abs_params, self._abs_rest = abs_params, abs_rest
        self.init_keys, self.train_keys = seed_keys(seeds)

    # ---- helpers ---------------------------------------------------------------------------

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    def model(self, state: TrainState, seed_index: int = 0) -> nnx.Module:
        """The NNX model of one seed of ``state`` (for evaluation)."""
        one = unstack_seed(state, seed_index) if np.ndim(state.step) else state
        return nnx.merge(self.graphdef, one.params, one.rest)

    def _phase_bounds(self, num_steps: int) -> list[tuple[int, int]]:
        """``[(start, end), ...]`` global step ranges of the phases within ``num_steps``."""
        bounds, start = [], 0
        for i, p in enumerate(self.phases):
            end = num_steps if (p.steps is None or i == len(self.phases) - 1) else start + p.steps
            end = min(end, num_steps)
            bounds.append((start, max(end, start)))
            start = max(end, start)
        return bounds

    def _tx(self, phase_index: int, num_steps: int):
        start, end = self._phase_bounds(num_steps)[phase_index]
        phase = self.phases[phase_index]
        opt = phase.optimizer if phase.optimizer is not None else self.cfg
        tx = make_optimizer(
            opt,
            max(end - start, 1),
            lr_scale=self.lr_scale,
            grad_clip_norm=self.grad_clip_norm,
        )
        tx = _masked(tx, self._abs_params, phase.trainable)
        sched = lr_schedule(opt, max(end - start, 1), self.lr_scale)
        return tx, sched, start

    def _schedule_key(self, phase_index: int, num_steps: int) -> tuple:
        """What a phase's compiled step depends on besides the setup: its start step, and its
        length only where the schedule uses it (``cosine``)."""
        start, end = self._phase_bounds(num_steps)[phase_index]
        phase = self.phases[phase_index]
        opt = _optimizer_preset(phase.optimizer if phase.optimizer is not None else self.cfg)
        return (phase_index, start, end - start if opt.schedule == "cosine" else None)

    def _cache_key(self, *parts) -> Any:
        """Key of the compiled-function cache shared by Trainers of the same setup (None when
        something is unhashable: no caching)."""
        key = (
            type(self.cfg),
            self.cfg,
            self.graphdef,
            tuple(self.mesh.devices.flat),
            self.normalize,
            self.batch_per_seed,
            self.lr_scale,
            self.grad_clip_norm,
            self.phases,
            *parts,
        )
        try:
            hash(key)
        except TypeError:
            return None
        return key

    def _cached(self, key: Any, build: Callable[[], Callable]) -> Callable:
        if key is None:
            return build()
        fn = _JIT_CACHE.get(key)
        if fn is None:
            fn = _JIT_CACHE[key] = build()
            while len(_JIT_CACHE) > _JIT_CACHE_SIZE:
                _JIT_CACHE.pop(next(iter(_JIT_CACHE)))
        return fn

    def _abstract_state(self) -> TrainState:
        """Shapes and dtypes of :meth:`init`'s result (no computation)."""
        n = self.n_seeds
        add = lambda x: jax.ShapeDtypeStruct((n, *x.shape), x.dtype)
        scalar = jax.ShapeDtypeStruct((n,), jnp.int32)
        return TrainState(
            jax.tree.map(add, self._abs_params), jax.tree.map(add, self._abs_rest), scalar, scalar
        )

    def init(self) -> TrainState:
        """The step-0 state of every seed (seed axis, replicated over the mesh).

        Single process: each seed's model is created eagerly and the states are stacked (on
        CPU this costs less than compiling the initializer; the values match ``cfg.create``).
        Multi-process: one jitted, vmapped initializer with replicated outputs.
        """
        cfg = self.cfg

        def one(key):
            _, params, rest = nnx.split(cfg.create(key), nnx.Param, ...)
            return TrainState(params, rest, jnp.int32(0), jnp.int32(-1))

        if jax.process_count() == 1:
            states = [one(k) for k in self.init_keys]
            stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
            return jax.device_put(stacked, self._repl)

        def build():
            return jax.jit(jax.vmap(one), out_shardings=self._repl)

        return self._cached(self._cache_key("init"), build)(self.init_keys)

    def init_opt(self, state: TrainState, phase_index: int = 0, num_steps: int = 1):
        """Fresh optimizer state (seed axis) for phase ``phase_index``."""

        def build():
            tx, _, _ = self._tx(phase_index, num_steps)
            return jax.jit(jax.vmap(tx.init), out_shardings=self._repl)

        key = self._cache_key("opt", self._schedule_key(phase_index, num_steps))
        return self._cached(key, build)(state.params)

    def _step_fn(self, phase_index: int, num_steps: int):
        key = self._cache_key("step", self._schedule_key(phase_index, num_steps), self.n_seeds == 1)
        return self._cached(key, lambda: self._build_step(phase_index, num_steps))

    def _build_step(self, phase_index: int, num_steps: int):
        tx, sched, start = self._tx(phase_index, num_steps)
        multi_phase = len(self.phases) > 1
        one = make_train_step(
            self.graphdef,
            tx,
            cfg=self.cfg,
            schedule=sched,
            phase=self.phases[phase_index].name if multi_phase else None,
            phase_start=start,
            normalize=self.normalize,
            jit=False,
        )
        per_seed = self.batch_per_seed
        batch_axis = 0 if per_seed else None
        single = self.n_seeds == 1

        def multi(state, opt_state, batch, train_keys):
            keys = jax.vmap(jax.random.fold_in)(train_keys, state.step)
            if single:  # no vmap: plain (not batched) convolutions and matmuls
                squeeze = lambda t: jax.tree.map(lambda x: x[0], t)
                b = squeeze(batch) if per_seed else batch
                out = one(squeeze(state), squeeze(opt_state), b, keys[0])
                return jax.tree.map(lambda x: x[None], out)
            return jax.vmap(one, in_axes=(0, 0, batch_axis, 0))(state, opt_state, batch, keys)

        return jax.jit(
            multi,
            donate_argnums=(0, 1),
            in_shardings=(self._repl, self._repl, self._batch_sharding, self._repl),
            out_shardings=(self._repl, self._repl, self._repl),
        )

    def _device_batch(self, batch: Mapping[str, Any]) -> Any:
        host = _host_batch(batch)
        n_dev = self.mesh.devices.size
        axis = 1 if self.batch_per_seed else 0
        for path, x in jax.tree_util.tree_leaves_with_path(host):
            if self.batch_per_seed and (x.ndim < 2 or x.shape[0] != self.n_seeds):
                raise ValueError(
                    f"batch_per_seed: batch{jax.tree_util.keystr(path)} must have a leading "
                    f"seed axis of {self.n_seeds}, got shape {x.shape}"
                )
            global_b = x.shape[axis] * jax.process_count()
            if global_b % n_dev:
                raise ValueError(
                    f"global batch size {global_b} (batch{jax.tree_util.keystr(path)}) must be "
                    f"divisible by the {n_dev} devices of the data mesh"
                )
        if jax.process_count() == 1:  # one batched transfer of the whole tree
            return jax.device_put(host, self._batch_sharding)
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(self._batch_sharding, x), host
        )

    # ---- checkpoints -----------------------------------------------------------------------

    def _save(
        self,
        mgr,
        state: TrainState,
        opt_state,
        step: int,
        phase: int,
        num_steps: int,
        data_position: Any,
    ) -> None:
        ocp = _ocp()
        meta = {
            "format": FORMAT,
            "config": config_to_dict(self.cfg),
            "step": int(step),
            "phase": int(phase),
            "phase_names": [p.name for p in self.phases],
            "num_steps": int(num_steps),
            "seeds": self.seeds,
            "rng_keys": np.asarray(jax.random.key_data(self.train_keys)).tolist(),
            "data_position": _jsonable(data_position),
            "has_norm_stats": self.norm_stats is not None
            and bool(jax.tree.leaves(_array_tree(self.norm_stats))),
            "batch_per_seed": self.batch_per_seed,
            "lr_scale": self.lr_scale,
            "saved_at_unix_s": time.time(),
        }
        model = {
            "params": nnx.to_pure_dict(state.params),
            "rest": _savable(nnx.to_pure_dict(state.rest)),
        }
        items = {
            "model": ocp.args.PyTreeSave(model),
            "opt": ocp.args.PyTreeSave(opt_state),
            "meta": ocp.args.JsonSave(meta),
        }
        if meta["has_norm_stats"]:
            items["norm"] = ocp.args.PyTreeSave(_array_tree(self.norm_stats))
        mgr.save(step, args=ocp.args.Composite(**items), force=True)

    def _restore(self, mgr, step: int, num_steps: int):
        ocp = _ocp()
        meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        if meta.get("format") != FORMAT:
            raise ValueError(f"{mgr.directory}/{step} is not an s2a2 trainer checkpoint")
        if list(meta["seeds"]) != self.seeds:
            raise ValueError(
                f"checkpoint at {mgr.directory}/{step} was trained with seeds {meta['seeds']}, "
                f"this run has seeds {self.seeds}"
            )
        stored = meta["config"]
        mine = config_to_dict(self.cfg)
        diff = sorted(k for k in set(stored) | set(mine) if stored.get(k) != mine.get(k))
        if diff:
            raise ValueError(
                f"checkpoint at {mgr.directory}/{step} has a different policy config (fields "
                f"{diff}); resume with the same config or start a new run"
            )
        if meta.get("num_steps") != num_steps:
            warnings.warn(
                f"resuming a run planned for {meta.get('num_steps')} steps with num_steps="
                f"{num_steps}: the cosine schedule (if any) changes",
                stacklevel=3,
            )
        phase = int(meta.get("phase", 0))
        abs_state = self._abstract_state()
        abs_opt = jax.eval_shape(lambda s: self.init_opt(s, phase, num_steps), abs_state)

        def target(tree):
            tree = jax.tree.map(
                lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=self._repl), tree
            )
            restore_args = ocp.checkpoint_utils.construct_restore_args(tree)
            return ocp.args.PyTreeRestore(item=tree, restore_args=restore_args)

        abs_model = {
            "params": nnx.to_pure_dict(abs_state.params),
            "rest": _savable(nnx.to_pure_dict(abs_state.rest)),
        }
        restored = mgr.restore(
            step, args=ocp.args.Composite(model=target(abs_model), opt=target(abs_opt))
        )
        params = _fill(abs_state.params, restored["model"]["params"])
        rest = _fill(abs_state.rest, restored["model"].get("rest", {}))
        steps = jax.device_put(np.full((self.n_seeds,), step, np.int32), self._repl)
        state = TrainState(
            params=params,
            rest=rest,
            step=steps,
            nonfinite_step=jax.device_put(np.full((self.n_seeds,), -1, np.int32), self._repl),
        )
        opt_state = restored["opt"]
        return state, opt_state, phase, meta

    # ---- the loop --------------------------------------------------------------------------

    def fit(
        self, batches: Iterable[Mapping[str, Any]], num_steps: int, resume: bool = False
    ) -> TrainResult:
        """Trains until ``num_steps`` optimizer steps are done.

        Args:
            batches: batch dicts of host arrays (``{"obs": {...}, "actions",
                "action_is_pad"}``, leading axis B, or ``(S, B, ...)`` with batch_per_seed),
                given as either

                * a callable ``start_step -> iterator`` (e.g. ``data.Sampler.iterate``): called
                  once with the step the run starts (or resumes) at; exact resume if batch
                  ``i`` depends only on ``i``;
                * an iterable with ``state_dict()`` / ``load_state_dict(d)``: its state after
                  the last trained batch is stored in each checkpoint and restored on resume;
                * any other iterable: on resume the batches already consumed are skipped
                  (exact for a deterministic stream). A re-iterable that runs out (a list, an
                  epoch loader) is started again; an iterator that runs out is an error.
            num_steps: total optimizer steps of the run (all phases).
            resume: continue from the latest checkpoint in ``run_dir`` if there is one.

        Returns:
            A :class:`TrainResult`.

        Raises:
            NonFiniteLossError: a loss or gradient norm became NaN/Inf (names the step; the
                checkpoints written before it are intact and loadable).
        """
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        mgr = None
        if self.run_dir is not None:
            ckpt_dir = self.run_dir / "checkpoints"
            if self.overwrite and not resume and ckpt_dir.exists() and jax.process_index() == 0:
                shutil.rmtree(ckpt_dir)
            mgr = checkpoint_manager(self.run_dir / "checkpoints", keep=self.keep_checkpoints)
        start_step, phase, data_position = 0, 0, None
        state = opt_state = None
        try:
            if mgr is not None and mgr.latest_step() is not None and not resume:
                raise ValueError(
                    f"{mgr.directory} already holds checkpoints (steps {list(mgr.all_steps())}); "
                    "pass resume=True to continue that run, overwrite=True to replace it, or "
                    "use a new run directory"
                )
            if resume and mgr is not None and mgr.latest_step() is not None:
                start_step = mgr.latest_step()
                state, opt_state, phase, meta = self._restore(mgr, start_step, num_steps)
                data_position = meta.get("data_position")
            else:
                state = self.init()
                opt_state = self.init_opt(state, 0, num_steps)
            logger = None
            if self.run_dir is not None:
                logger = MetricsLogger(
                    self.run_dir,
                    self.seeds,
                    self.tensorboard,
                    resume_step=start_step if resume else None,
                )
            try:
                return self._loop(
                    batches,
                    num_steps,
                    mgr,
                    logger,
                    state,
                    opt_state,
                    start_step,
                    phase,
                    data_position,
                )
            finally:
                if logger is not None:
                    logger.close()
        finally:
            if mgr is not None:
                mgr.wait_until_finished()
                mgr.close()

    def _iterate(self, batches: Iterable, start_step: int, data_position: Any) -> Iterator:
        """Endless stream of batches positioned after ``start_step`` consumed batches."""
        if callable(batches) and not isinstance(batches, Iterable):
            yield from self._iterate(batches(start_step), 0, None)
            return
        reiterable = not isinstance(batches, Iterator)
        restorable = hasattr(batches, "load_state_dict") and hasattr(batches, "state_dict")
        if start_step and restorable and data_position is not None:
            batches.load_state_dict(data_position)
            to_skip = 0
        else:
            to_skip = start_step
        it, n, fresh = iter(batches), 0, True
        while True:
            try:
                batch = next(it)
                fresh = False
            except StopIteration:
                if not reiterable or fresh:
                    raise ValueError(
                        f"the batch iterator ran out after {n} batches (needed more to reach "
                        f"step {start_step + max(n - to_skip, 0) + 1}); give an endless iterator "
                        f"or a re-iterable (a list, an epoch loader)"
                    ) from None
                it, fresh = iter(batches), True
                continue
            n += 1
            if n > to_skip:
                yield batch

    def _position(self, batches: Any, consumed: int) -> Any:
        if hasattr(batches, "state_dict"):
            return batches.state_dict()
        return {"batches_consumed": consumed}

    def _check_finite(self, state: TrainState, mgr, last_ckpt: int | None) -> None:
        bad = np.asarray(jax.device_get(state.nonfinite_step))
        if (bad >= 0).any():
            i = int(np.argmin(np.where(bad >= 0, bad, np.iinfo(np.int32).max)))
            where = (
                f"the last good checkpoint is step {last_ckpt} in {mgr.directory}"
                if mgr is not None and last_ckpt is not None
                else "no checkpoint was written before it"
            )
            raise NonFiniteLossError(
                f"loss or gradient became NaN/Inf at training step {int(bad[i])} (seed "
                f"{self.seeds[i]}); stopping; {where}",
                step=int(bad[i]),
                seed=self.seeds[i],
                last_checkpoint=last_ckpt,
            )

    def _loop(
        self, batches, num_steps, mgr, logger, state, opt_state, start_step, phase, data_position
    ) -> TrainResult:
        bounds = self._phase_bounds(num_steps)
        stream = self._iterate(batches, start_step, data_position)
        progress = _progress(self.progress and jax.process_index() == 0)
        try:
            return self._run(
                stream,
                batches,
                num_steps,
                mgr,
                logger,
                state,
                opt_state,
                start_step,
                phase,
                bounds,
                progress,
            )
        finally:
            stream.close()

    def _run(
        self,
        stream,
        batches,
        num_steps,
        mgr,
        logger,
        state,
        opt_state,
        start_step,
        phase,
        bounds,
        progress,
    ) -> TrainResult:
        step_fn = self._step_fn(phase, num_steps)
        last_ckpt = mgr.latest_step() if mgr is not None else None
        saved: list[int] = []
        evals: list = []
        pending: list = []
        last_metrics: dict = {}
        consumed = start_step
        t_log, n_log = time.perf_counter(), 0
        t_start = t_log

        def log_now(step):
            nonlocal pending, t_log, n_log, last_metrics
            if not pending:
                return
            host = jax.device_get(pending)
            self._check_finite(state, mgr, last_ckpt)
            dt = time.perf_counter() - t_log
            # Mean over the steps since the last fetch; the learning rate of the last step.
            last_metrics = {k: np.mean([m[k] for m in host], axis=0) for k in host[-1]}
            if "lr" in host[-1]:
                last_metrics["lr"] = np.asarray(host[-1]["lr"])
            if logger is not None:
                logger.log(
                    "train",
                    step,
                    self.phases[phase].name,
                    last_metrics,
                    {
                        "steps_per_s": n_log / max(dt, 1e-9),
                        "elapsed_s": time.perf_counter() - t_start,
                    },
                )
            pending, t_log, n_log = [], time.perf_counter(), 0
            return last_metrics

        def run_eval(step):
            if self.eval_fn is None:
                return
            res = dict(self.eval_fn(state, step))
            evals.append((step, res))
            if logger is not None:
                logger.log("eval", step, self.phases[phase].name, res)
            shown = {
                k: np.round(np.asarray(v, np.float64), 4).tolist()
                for k, v in res.items()
                if np.size(v) <= 8 and np.issubdtype(np.asarray(v).dtype, np.number)
            }
            progress.console.log(f"eval @ step {step}: {shown}")

        with progress:
            task = progress.add_task(
                self.phases[phase].name, total=num_steps, completed=start_step, info=""
            )
            next_batch = self._device_batch(next(stream)) if start_step < num_steps else None
            step = start_step
            while step < num_steps:
                if step >= bounds[phase][1]:
                    log_now(step)
                    while step >= bounds[phase][1]:
                        phase += 1
                    opt_state = self.init_opt(state, phase, num_steps)
                    step_fn = self._step_fn(phase, num_steps)
                    progress.update(task, description=self.phases[phase].name)
                batch = next_batch
                state, opt_state, metrics = step_fn(state, opt_state, batch, self.train_keys)
                step += 1
                consumed += 1
                pending.append(metrics)
                n_log += 1
                is_ckpt = self.checkpoint_every and step % self.checkpoint_every == 0
                save_now = mgr is not None and (is_ckpt or step == num_steps)
                # The loader position is taken before the prefetch below draws the next batch.
                pos = self._position(batches, consumed) if save_now else None
                # Prefetch: the host loads and transfers the next batch while the step runs.
                next_batch = self._device_batch(next(stream)) if step < num_steps else None
                if step % self.log_every == 0 or step == num_steps:
                    m = log_now(step)
                    if m is not None:
                        progress.update(task, info=f"loss {np.mean(m['loss']):.4g}")
                progress.update(task, advance=1)
                if self.eval_every and step % self.eval_every == 0 and step < num_steps:
                    log_now(step)
                    run_eval(step)
                if save_now:
                    log_now(step)
                    self._check_finite(state, mgr, last_ckpt)
                    self._save(mgr, state, opt_state, step, phase, num_steps, pos)
                    saved.append(step)
                    last_ckpt = step
            log_now(step)
            self._check_finite(state, mgr, last_ckpt)
            if self.eval_fn is not None and (not evals or evals[-1][0] != step):
                run_eval(step)
        return TrainResult(state, opt_state, step, last_metrics, evals, saved)


def train(
    cfg: Any,
    batches: Iterable[Mapping[str, Any]],
    num_steps: int,
    *,
    resume: bool = False,
    **trainer_kwargs,
) -> TrainResult:
    """``Trainer(cfg, **trainer_kwargs).fit(batches, num_steps, resume)`` (see :class:`Trainer`)."""
    return Trainer(cfg, **trainer_kwargs).fit(batches, num_steps, resume=resume)
