"""Shared policy machinery: input conditions, the config base class, normalization, optimizer
presets and the executed-step wrappers (action queue, temporal ensembling).

Contract every policy follows (stable; ACT, Diffusion, VQ-BeT and pi0 all implement it):

Config (a frozen ``dataclasses.dataclass(frozen=True, kw_only=True)`` subclass of
:class:`PolicyConfig`):

* Fields every policy config has (defaults are the paper's simulation setup):

  - ``condition``: one of :data:`CONDITIONS` (``baseline``, ``s2a2``, ``wo_spec``, ``wo_spat``).
  - ``preset``: the preset name the config was built from (informational).
  - ``optimizer``: an :class:`OptimizerPreset` (the paper's table: optimizer, learning rate,
    weight decay, schedule, warm-up/decay steps, final LR, batch size, train steps, grad clip,
    precision). The trainer reads it; the policy itself never does.
  - ``image_hw``, ``map_hw``, ``spec_hw``: (H, W) of the RGB images, the acoustic spatial map and
    the spectrogram *as the policy receives them* (the policy may resize internally).
  - ``n_obs_steps`` (T_obs), ``horizon`` (predicted chunk length), ``n_action_steps`` (actions
    executed per inference).
  - ``d_state = 9``, ``d_action = 9``, ``n_cams = 2``, ``n_map_channels = 4``.
  - ``image_norm``, ``state_norm``, ``action_norm``: ``"mean_std"``, ``"min_max"`` or
    ``"identity"`` (visual modes apply to rgb, spatial_map and spectrogram alike).
  - ``norm_stats``: :class:`NormStats` or None, computed from data with
    :func:`compute_norm_stats` and attached with ``cfg.with_norm_stats(stats)``.
  - ``dtype``: compute dtype, ``"float32"`` or ``"bfloat16"`` (parameters stay float32).
  - ``exec_start``: index in the predicted chunk of the first executed action (Diffusion:
    ``n_obs_steps - 1``; the others 0).

* Derived: ``cfg.obs_keys`` (the observation keys the condition uses, in
  :data:`OBS_KEY_ORDER` order), ``cfg.uses(key)``.
* Methods: ``cfg.create(key) -> model`` (an ``nnx.Module``), ``cfg.fake_batch(batch_size, key)``,
  ``cfg.fake_obs(batch_size, key)``, ``cfg.validate_batch(batch)``, ``cfg.with_norm_stats(s)``,
  and the executed-step pair ``cfg.exec_init(obs) -> state`` /
  ``cfg.exec_step(model, state, obs, key) -> (state, action (B, d_action))`` (single-step obs
  ``{key: (B, ...)}``, normalized units; the base class uses the action queue, ACT overrides
  it with temporal ensembling).
* Presets: a class method ``presets() -> {name: {field: value}}`` with at least ``paper``,
  ``tiny``, ``quick`` and ``ci``; build with ``Cls.from_preset(preset, condition, **overrides)``
  (what ``policies.config`` calls).

Batch layout (float32; only the keys ``cfg.obs_keys`` names are required)::

    {"obs": {"rgb": (B, T_obs, n_cams, H, W, 3),        # [0, 1] before normalization
             "spatial_map": (B, T_obs, H, W, n_map_channels),
             "spectrogram": (B, T_obs, H, W),
             "state": (B, T_obs, d_state)},
     "actions": (B, horizon, d_action),                  # actions[:, h] is the action at time
     "action_is_pad": (B, horizon) bool}                 #   t_last_obs - exec_start + h

Model (an ``nnx.Module`` holding ``cfg``), used functionally
(``graphdef, params, rest = nnx.split(model, nnx.Param, ...)``; see :func:`split` and
:func:`loss_fn`):

* ``model.loss(batch, key) -> (scalar loss, metrics dict of scalars)``: training behaviour
  (dropout on, trainable BatchNorm uses batch statistics and updates its ``nnx.BatchStat``).
  ``batch`` is already normalized (:func:`normalize_batch`).
* ``model.sample_actions(obs, key) -> (B, horizon, d_action)``: inference behaviour, no state
  mutation (so it can be called inside ``jax.lax.scan``); obs normalized, actions normalized
  (undo with :func:`unnormalize_actions`).

* ``model.latents(obs, key) -> {"intermediate": (B, D1), "final": (B, D2)}`` float32: the
  features of one inference for the paper's latent analysis (Sec. 4.1.2, Appendix B), each
  averaged over its sequence axis; same ``obs`` and ``key`` as ``sample_actions`` (with the same
  key the stochastic policies follow the same sampling trajectory). No state mutation, jittable
  and vmappable; each model's docstring says which layers it takes.

Trainable parameters are ``nnx.Param``; frozen BatchNorm statistics/affines are
:class:`Buffer` (never trained); running BatchNorm statistics are ``nnx.BatchStat``.

Executed-step wrappers (pure, state in / state out, jittable, usable inside ``lax.scan``):
:func:`queue_init` / :func:`queue_step` (predict a chunk every ``n_action_steps`` steps, keep
the last ``n_obs_steps`` observations) and :func:`ensemble_init` / :func:`ensemble_step` (ACT's
temporal ensembling, weights ``exp(-k i)`` with i = 0 the oldest prediction).
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

# --------------------------------------------------------------------------------------------
# Conditions
# --------------------------------------------------------------------------------------------

OBS_KEY_ORDER = ("rgb", "spatial_map", "spectrogram", "state")

#: Paper Sec. 4.1: which observation keys each input condition feeds the policy.
CONDITIONS: dict[str, tuple[str, ...]] = {
    "baseline": ("rgb", "state"),
    "s2a2": ("rgb", "spatial_map", "spectrogram", "state"),
    "wo_spec": ("rgb", "spatial_map", "state"),
    "wo_spat": ("rgb", "spectrogram", "state"),
}

NORM_MODES = ("mean_std", "min_max", "identity")
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
_EPS = 1e-8


def _host_rng(key):
    """A numpy Generator seeded from a concrete key's bits, or None while tracing."""
    try:
        return np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    except jax.errors.TracerArrayConversionError:
        return None


def unknown(kind: str, value: Any, valid) -> ValueError:
    """A ValueError naming the bad value, the valid choices and the closest match."""
    valid = list(valid)
    close = difflib.get_close_matches(str(value), [str(v) for v in valid], n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return ValueError(f"unknown {kind} {value!r}; valid: {valid}{hint}")


def check_condition(condition: str) -> tuple[str, ...]:
    """Returns the obs keys of ``condition``; raises ValueError for an unknown one."""
    if condition not in CONDITIONS:
        raise unknown("condition", condition, CONDITIONS)
    return CONDITIONS[condition]


class Buffer(nnx.Variable):
    """Non-trainable model state that never changes (frozen BatchNorm scale/shift/statistics)."""


# --------------------------------------------------------------------------------------------
# Optimizer presets (paper Table "Training hyperparameters")
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class OptimizerPreset:
    """Optimizer settings as data; the trainer turns them into an optax transformation."""

    name: str = "adamw"
    """``"adam"`` or ``"adamw"``."""
    lr: float = 1e-4
    """Peak learning rate."""
    weight_decay: float = 0.0
    """Weight decay (decoupled for AdamW, L2-free decoupled too for Adam as in torch.optim.Adam
    with weight_decay: the trainer decides; the paper's values are tiny for Adam)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas."""
    eps: float = 1e-8
    """Adam epsilon."""
    schedule: str = "constant"
    """``"constant"``, ``"cosine"`` (warm-up then cosine to 0 over train_steps), ``"warmup"``
    (linear warm-up then constant) or ``"cosine_decay"`` (warm-up, cosine to final_lr over
    decay_steps, then constant)."""
    warmup_steps: int = 0
    """Linear warm-up steps."""
    decay_steps: int = 0
    """Cosine decay steps (``cosine_decay`` only)."""
    final_lr: float = 0.0
    """Learning rate at the end of the decay (``cosine_decay`` only)."""
    batch_size: int = 8
    """Training batch size."""
    train_steps: int = 100_000
    """Number of optimizer steps (200k for the exploratory and L&I tasks)."""
    grad_clip_norm: float = 10.0
    """Global gradient-norm clip (LeRobot default 10; pi0 uses 1)."""
    precision: str = "fp32"
    """``"fp32"`` or ``"bf16_mixed"``."""

    def __post_init__(self):
        if self.name not in ("adam", "adamw"):
            raise unknown("optimizer", self.name, ("adam", "adamw"))
        schedules = ("constant", "cosine", "warmup", "cosine_decay")
        if self.schedule not in schedules:
            raise unknown("lr schedule", self.schedule, schedules)
        if self.precision not in ("fp32", "bf16_mixed"):
            raise unknown("precision", self.precision, ("fp32", "bf16_mixed"))


#: The paper's table, one entry per policy (LeRobot values where the table is silent: betas,
#: eps and gradient clipping).
OPTIMIZER_PRESETS: dict[str, OptimizerPreset] = {
    "act": OptimizerPreset(
        name="adamw", lr=1e-5, weight_decay=1e-4, schedule="constant", batch_size=8
    ),
    "diffusion": OptimizerPreset(
        name="adam",
        lr=1e-4,
        weight_decay=1e-6,
        betas=(0.95, 0.999),
        schedule="cosine",
        warmup_steps=500,
        batch_size=32,
    ),
    "vqbet": OptimizerPreset(
        name="adam",
        lr=1e-4,
        weight_decay=1e-6,
        betas=(0.95, 0.999),
        schedule="warmup",
        warmup_steps=500,
        batch_size=32,
    ),
    "pi0": OptimizerPreset(
        name="adamw",
        lr=2.5e-5,
        weight_decay=1e-2,
        betas=(0.9, 0.95),
        schedule="cosine_decay",
        warmup_steps=1_000,
        decay_steps=30_000,
        final_lr=2.5e-6,
        batch_size=4,
        grad_clip_norm=1.0,
        precision="bf16_mixed",
    ),
}


# --------------------------------------------------------------------------------------------
# Normalization
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FeatureStats:
    """Statistics of one feature over its channel axis (shape () for the spectrogram).

    Stored as tuples of floats so configs stay hashable and JSON-serializable.
    """

    mean: tuple[float, ...]
    std: tuple[float, ...]
    min: tuple[float, ...]
    max: tuple[float, ...]

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k), np.float32) for k in ("mean", "std", "min", "max")}


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Per-key statistics: ``(("state", FeatureStats), ...)``; keys are obs keys and "actions"."""

    features: tuple[tuple[str, FeatureStats], ...]

    def __getitem__(self, key: str) -> FeatureStats:
        for k, v in self.features:
            if k == key:
                return v
        raise KeyError(f"no normalization stats for {key!r}; have {[k for k, _ in self.features]}")

    def __contains__(self, key: str) -> bool:
        return any(k == key for k, _ in self.features)

    def to_dict(self) -> dict[str, dict[str, list[float]]]:
        return {
            k: {f: list(getattr(v, f)) for f in ("mean", "std", "min", "max")}
            for k, v in self.features
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Mapping[str, Any]]) -> NormStats:
        feats = []
        for k, v in d.items():
            fs = {f: tuple(float(x) for x in np.ravel(v[f])) for f in ("mean", "std", "min", "max")}
            feats.append((k, FeatureStats(**fs)))
        return cls(tuple(feats))


# Axis layout of each key: number of trailing channel axes kept in the stats.
_CHANNEL_AXES = {"rgb": 1, "spatial_map": 1, "spectrogram": 0, "state": 1, "actions": 1}


def compute_norm_stats(data: Mapping[str, Any], mask: Any = None) -> NormStats:
    """Computes mean/std/min/max per channel from a dataset.

    Args:
        data: ``{key: array}`` for any of ``rgb (..., 3)``, ``spatial_map (..., N)``,
            ``spectrogram (...)`` (one scalar stat), ``state (..., d_state)``,
            ``actions (..., d_action)``; all leading axes are reduced.
        mask: unused placeholder for padded data (reserved); pass None.

    Returns:
        NormStats for the given keys.
    """
    del mask
    feats = []
    for key, x in data.items():
        if key not in _CHANNEL_AXES:
            raise unknown("normalization key", key, _CHANNEL_AXES)
        x = np.asarray(x, np.float64)
        n_ch = _CHANNEL_AXES[key]
        axes = tuple(range(x.ndim - n_ch))
        fs = {
            "mean": x.mean(axis=axes),
            "std": x.std(axis=axes),
            "min": x.min(axis=axes),
            "max": x.max(axis=axes),
        }
        feats.append(
            (key, FeatureStats(**{k: tuple(float(v) for v in np.ravel(a)) for k, a in fs.items()}))
        )
    return NormStats(tuple(feats))


def _mode_for(cfg: PolicyConfig, key: str) -> str:
    if key == "state":
        return cfg.state_norm
    if key == "actions":
        return cfg.action_norm
    return cfg.image_norm


def _stats_arrays(cfg: PolicyConfig, key: str) -> dict[str, np.ndarray]:
    if cfg.norm_stats is None or key not in cfg.norm_stats:
        raise ValueError(
            f"normalization of {key!r} is {_mode_for(cfg, key)!r} but the config has no stats "
            f"for it: attach them with cfg.with_norm_stats(compute_norm_stats(data))"
        )
    return cfg.norm_stats[key].arrays()


def normalize(cfg: PolicyConfig, key: str, x: jax.Array) -> jax.Array:
    """Normalizes one feature: mean/std -> (x - mean) / std, min/max -> [-1, 1], identity."""
    mode = _mode_for(cfg, key)
    if mode == "identity":
        return x
    s = _stats_arrays(cfg, key)
    if mode == "mean_std":
        return (x - s["mean"]) / (s["std"] + _EPS)
    return 2.0 * (x - s["min"]) / (s["max"] - s["min"] + _EPS) - 1.0


def unnormalize(cfg: PolicyConfig, key: str, x: jax.Array) -> jax.Array:
    """Inverse of :func:`normalize`."""
    mode = _mode_for(cfg, key)
    if mode == "identity":
        return x
    s = _stats_arrays(cfg, key)
    if mode == "mean_std":
        return x * (s["std"] + _EPS) + s["mean"]
    return (x + 1.0) / 2.0 * (s["max"] - s["min"] + _EPS) + s["min"]


def normalize_obs(cfg: PolicyConfig, obs: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """Normalizes the condition's observation keys (other keys are dropped)."""
    return {k: normalize(cfg, k, obs[k]) for k in cfg.obs_keys}


def normalize_batch(cfg: PolicyConfig, batch: Mapping[str, Any]) -> dict[str, Any]:
    """Normalizes ``batch["obs"]`` and ``batch["actions"]``; ``action_is_pad`` passes through."""
    cfg.validate_batch(batch)
    out = dict(batch)
    out["obs"] = normalize_obs(cfg, batch["obs"])
    out["actions"] = normalize(cfg, "actions", batch["actions"])
    return out


def unnormalize_actions(cfg: PolicyConfig, actions: jax.Array) -> jax.Array:
    """Maps normalized actions (..., d_action) back to robot units."""
    return unnormalize(cfg, "actions", actions)


# --------------------------------------------------------------------------------------------
# Config base class
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class PolicyConfig:
    """Fields and behaviour shared by every policy config (see the module docstring)."""

    name: ClassVar[str] = "base"

    condition: str = "s2a2"
    """Input condition: baseline, s2a2, wo_spec or wo_spat (paper Sec. 4.1)."""
    preset: str = "paper"
    """Preset this config was built from (informational)."""
    optimizer: OptimizerPreset = OptimizerPreset()
    """Optimizer settings for the trainer."""
    image_hw: tuple[int, int] = (224, 224)
    """RGB image (H, W) as fed to the policy, pixels."""
    map_hw: tuple[int, int] = (224, 224)
    """Acoustic spatial map (H, W), pixels."""
    spec_hw: tuple[int, int] = (224, 224)
    """Spectrogram (H, W) = (time or frequency rows, columns) after resizing."""
    n_obs_steps: int = 1
    """Observation history length T_obs."""
    horizon: int = 1
    """Predicted action chunk length."""
    n_action_steps: int = 1
    """Actions executed per inference."""
    d_state: int = 9
    """Proprioception size (EE position, quaternion, 2 gripper openings)."""
    d_action: int = 9
    """Action size (7 joint targets + 2 finger targets)."""
    n_cams: int = 2
    """Number of RGB cameras (front, side)."""
    n_map_channels: int = 4
    """Spatial-map channels N (one per microphone array)."""
    image_norm: str = "mean_std"
    """Normalization of visual inputs (rgb, spatial_map, spectrogram)."""
    state_norm: str = "mean_std"
    """Normalization of the state."""
    action_norm: str = "mean_std"
    """Normalization of the actions."""
    norm_stats: NormStats | None = None
    """Statistics from data (see compute_norm_stats)."""
    dtype: str = "float32"
    """Compute dtype (float32 or bfloat16); parameters stay float32."""
    exec_start: int = 0
    """Index in the predicted chunk of the first executed action."""

    def __post_init__(self):
        check_condition(self.condition)
        for f in ("image_norm", "state_norm", "action_norm"):
            if getattr(self, f) not in NORM_MODES:
                raise unknown(f, getattr(self, f), NORM_MODES)
        if self.dtype not in DTYPES:
            raise unknown("dtype", self.dtype, DTYPES)
        for f in ("image_hw", "map_hw", "spec_hw"):
            hw = getattr(self, f)
            if len(hw) != 2 or min(hw) < 1:
                raise ValueError(f"{f} must be (H, W) with positive sizes, got {hw}")
        for f in (
            "n_obs_steps",
            "horizon",
            "n_action_steps",
            "d_state",
            "d_action",
            "n_cams",
            "n_map_channels",
        ):
            if getattr(self, f) < 1:
                raise ValueError(f"{f} must be >= 1, got {getattr(self, f)}")
        if self.exec_start < 0 or self.exec_start + self.n_action_steps > self.horizon:
            raise ValueError(
                f"exec_start + n_action_steps = {self.exec_start} + {self.n_action_steps} must be "
                f"<= horizon = {self.horizon}"
            )

    # ---- presets ---------------------------------------------------------------------------

    @classmethod
    def presets(cls) -> dict[str, dict[str, Any]]:
        """``{preset name: field overrides}``; subclasses define paper, tiny, quick and ci."""
        return {"paper": {}}

    @classmethod
    def from_preset(cls, preset: str = "paper", condition: str = "s2a2", **overrides):
        """Builds the config of a named preset with a condition and field overrides."""
        presets = cls.presets()
        if preset not in presets:
            raise unknown(f"preset for {cls.name}", preset, presets)
        check_condition(condition)
        fields = {f.name for f in dataclasses.fields(cls)}
        for k in overrides:
            if k not in fields:
                raise unknown(f"field of {cls.__name__}", k, sorted(fields))
        kw = dict(presets[preset])
        kw.update(overrides)
        kw["preset"] = preset
        kw["condition"] = condition
        return cls(**kw)

    def replace(self, **changes):
        """dataclasses.replace with validation."""
        return dataclasses.replace(self, **changes)

    def with_norm_stats(self, stats: NormStats | Mapping[str, Any]):
        """Returns a copy carrying normalization statistics."""
        if not isinstance(stats, NormStats):
            stats = NormStats.from_dict(stats)
        return dataclasses.replace(self, norm_stats=stats)

    # ---- derived ---------------------------------------------------------------------------

    @property
    def obs_keys(self) -> tuple[str, ...]:
        """Observation keys the condition uses."""
        return CONDITIONS[self.condition]

    def uses(self, key: str) -> bool:
        return key in self.obs_keys

    @property
    def compute_dtype(self):
        return DTYPES[self.dtype]

    def obs_shapes(self, batch_size: int) -> dict[str, tuple[int, ...]]:
        """Shapes of the observation arrays for this config."""
        b, t = batch_size, self.n_obs_steps
        all_shapes = {
            "rgb": (b, t, self.n_cams, *self.image_hw, 3),
            "spatial_map": (b, t, *self.map_hw, self.n_map_channels),
            "spectrogram": (b, t, *self.spec_hw),
            "state": (b, t, self.d_state),
        }
        return {k: all_shapes[k] for k in self.obs_keys}

    # ---- fake inputs and validation -------------------------------------------------------

    def fake_obs(self, batch_size: int, key: jax.Array) -> dict[str, jax.Array]:
        """Random observations of the right structure (visual in [0, 1], state ~ N(0, 1)).

        Drawn on the host from the key's bits when the key is concrete (fast on CPU), with
        jax.random while tracing.
        """
        shapes = self.obs_shapes(batch_size)
        rng = _host_rng(key)
        keys = jax.random.split(key, len(shapes)) if rng is None else [None] * len(shapes)
        obs = {}
        for k, (name, shape) in zip(keys, shapes.items(), strict=True):
            if rng is not None:
                x = rng.standard_normal(shape) if name == "state" else rng.uniform(size=shape)
                obs[name] = jnp.asarray(x, jnp.float32)
            elif name == "state":
                obs[name] = jax.random.normal(k, shape, jnp.float32)
            else:
                obs[name] = jax.random.uniform(k, shape, jnp.float32)
        return obs

    def fake_batch(self, batch_size: int, key: jax.Array) -> dict[str, Any]:
        """A random training batch: obs, actions (B, horizon, d_action) in [-1, 1] and
        action_is_pad (B, horizon) with up to horizon/4 padded final steps."""
        k_obs, k_act, k_pad = jax.random.split(key, 3)
        rng = _host_rng(k_act)
        shape = (batch_size, self.horizon, self.d_action)
        if rng is None:
            actions = jnp.clip(jax.random.normal(k_act, shape), -1, 1)
            n_pad = jax.random.randint(k_pad, (batch_size, 1), 0, max(1, self.horizon // 4))
        else:
            actions = jnp.asarray(np.clip(rng.standard_normal(shape), -1, 1), jnp.float32)
            n_pad = rng.integers(0, max(1, self.horizon // 4), (batch_size, 1))
        is_pad = jnp.arange(self.horizon)[None, :] >= (self.horizon - n_pad)
        return {
            "obs": self.fake_obs(batch_size, k_obs),
            "actions": actions,
            "action_is_pad": is_pad,
        }

    def validate_obs(self, obs: Mapping[str, Any]) -> None:
        """Raises ValueError naming any obs key the condition needs but ``obs`` lacks, or a key
        whose trailing shape is wrong."""
        if not isinstance(obs, Mapping):
            raise ValueError(f"obs must be a dict with keys {self.obs_keys}, got {type(obs)}")
        shapes = self.obs_shapes(1)
        for k in self.obs_keys:
            if k not in obs:
                raise ValueError(
                    f"observation is missing key {k!r}, which condition {self.condition!r} needs "
                    f"(needs {list(self.obs_keys)}, got {sorted(obs)})"
                )
            want = shapes[k][1:]
            got = tuple(np.shape(obs[k]))[1:]
            if got != want:
                raise ValueError(
                    f"obs[{k!r}] has shape (B, {', '.join(map(str, got))}), expected "
                    f"(B, {', '.join(map(str, want))})"
                )

    def validate_batch(self, batch: Mapping[str, Any], need_actions: bool = True) -> None:
        """Raises ValueError naming a missing or misshapen key of a training batch."""
        if "obs" not in batch:
            raise ValueError(f"batch is missing key 'obs'; got {sorted(batch)}")
        self.validate_obs(batch["obs"])
        if need_actions:
            for k, want in (
                ("actions", (self.horizon, self.d_action)),
                ("action_is_pad", (self.horizon,)),
            ):
                if k not in batch:
                    raise ValueError(f"batch is missing key {k!r}; got {sorted(batch)}")
                got = tuple(np.shape(batch[k]))[1:]
                if got != want:
                    raise ValueError(f"batch[{k!r}] has shape (B, {got}), expected (B, {want})")

    def create(self, key: jax.Array) -> nnx.Module:
        """Builds the model with parameters drawn from ``key``."""
        raise NotImplementedError

    # ---- executed-step wrapper (pure; see queue_step / ensemble_step) ----------------------

    def exec_init(self, obs: Mapping[str, jax.Array]):
        """Wrapper state for an episode starting with single-step ``obs`` ``{key: (B, ...)}``."""
        return queue_init(self, obs)

    def exec_step(self, model, state, obs: Mapping[str, jax.Array], key: jax.Array):
        """``(state, action (B, d_action))`` for one executed step (normalized units)."""
        return queue_step(self, model, state, obs, key)


# --------------------------------------------------------------------------------------------
# Functional use of NNX models
# --------------------------------------------------------------------------------------------


def split(model: nnx.Module):
    """``(graphdef, params, rest)``: trainable nnx.Param state and everything else."""
    return nnx.split(model, nnx.Param, ...)


def loss_fn(graphdef, params, rest, batch, key):
    """Pure loss for ``jax.value_and_grad(loss_fn, argnums=1, has_aux=True)``.

    Returns:
        ``(loss, (metrics, new_rest))``; ``new_rest`` carries updated BatchNorm running stats.
    """
    model = nnx.merge(graphdef, params, rest)
    loss, metrics = model.loss(batch, key)
    _, _, new_rest = nnx.split(model, nnx.Param, ...)
    return loss, (metrics, new_rest)


def sample_fn(graphdef, params, rest, obs, key):
    """Pure ``sample_actions`` for jit: (B, horizon, d_action) normalized actions."""
    return nnx.merge(graphdef, params, rest).sample_actions(obs, key)


def latents_fn(graphdef, params, rest, obs, key):
    """Pure ``latents`` for jit: ``{"intermediate": (B, D1), "final": (B, D2)}`` float32."""
    return nnx.merge(graphdef, params, rest).latents(obs, key)


def mean_tokens(tokens: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """Averages per-token features ``{name: (B, L, D)}`` over L: ``{name: (B, D)}`` float32."""
    return {k: jnp.mean(v.astype(jnp.float32), axis=1) for k, v in tokens.items()}


def count_params(tree) -> int:
    """Number of scalars in a pytree (e.g. an nnx.State)."""
    return int(sum(np.prod(np.shape(x)) for x in jax.tree.leaves(tree)))


# --------------------------------------------------------------------------------------------
# Executed-step wrappers
# --------------------------------------------------------------------------------------------


@struct.dataclass
class QueueState:
    """State of the action-queue wrapper.

    Attributes:
        obs_hist: ``{key: (B, T_obs, ...)}`` the last T_obs observations (oldest first).
        actions: (B, n_action_steps, d_action) the queued chunk.
        idx: int32 scalar, index of the next queued action; ``n_action_steps`` = empty.
    """

    obs_hist: dict
    actions: jax.Array
    idx: jax.Array


def queue_init(cfg: PolicyConfig, obs: Mapping[str, jax.Array]) -> QueueState:
    """Starts an episode from the first single-step observation ``{key: (B, ...)}``; the history
    is filled with copies of it (as LeRobot does)."""
    hist = {k: jnp.repeat(obs[k][:, None], cfg.n_obs_steps, axis=1) for k in cfg.obs_keys}
    b = jax.tree.leaves(hist)[0].shape[0]
    return QueueState(
        obs_hist=hist,
        actions=jnp.zeros((b, cfg.n_action_steps, cfg.d_action), jnp.float32),
        idx=jnp.asarray(cfg.n_action_steps, jnp.int32),
    )


def _push_obs(cfg: PolicyConfig, hist: dict, obs: Mapping[str, jax.Array]) -> dict:
    return {k: jnp.concatenate([hist[k][:, 1:], obs[k][:, None]], axis=1) for k in cfg.obs_keys}


def queue_step(cfg, model, state: QueueState, obs, key):
    """One executed step: push ``obs`` (single step, ``{key: (B, ...)}``), re-plan when the
    queue is empty, pop one action.

    Returns:
        ``(new_state, action (B, d_action))`` (normalized units). The whole batch re-plans in
        lockstep (``idx`` is shared), so call :func:`queue_init` for all envs at episode start.
    """
    hist = _push_obs(cfg, state.obs_hist, obs)

    def replan(_):
        chunk = model.sample_actions(hist, key)
        return jax.lax.dynamic_slice_in_dim(chunk, cfg.exec_start, cfg.n_action_steps, axis=1)

    empty = state.idx >= cfg.n_action_steps
    actions = jax.lax.cond(empty, replan, lambda _: state.actions, None)
    idx = jnp.where(empty, 0, state.idx)
    action = jax.lax.dynamic_index_in_dim(actions, idx, axis=1, keepdims=False)
    return QueueState(obs_hist=hist, actions=actions, idx=idx + 1), action


@struct.dataclass
class EnsembleState:
    """State of ACT's temporal ensembler (online form of LeRobot's ACTTemporalEnsembler).

    Attributes:
        obs_hist: ``{key: (B, T_obs, ...)}`` last observations.
        sum_wa: (B, horizon, d_action) sum over earlier chunks of w * a for each future offset.
        sum_w: (horizon,) sum of weights for each future offset.
        count: (horizon,) int32 number of predictions so far for each future offset.
    """

    obs_hist: dict
    sum_wa: jax.Array
    sum_w: jax.Array
    count: jax.Array


def ensemble_init(cfg: PolicyConfig, obs: Mapping[str, jax.Array]) -> EnsembleState:
    """Starts an episode from the first single-step observation ``{key: (B, ...)}``."""
    hist = {k: jnp.repeat(obs[k][:, None], cfg.n_obs_steps, axis=1) for k in cfg.obs_keys}
    b = jax.tree.leaves(hist)[0].shape[0]
    return EnsembleState(
        obs_hist=hist,
        sum_wa=jnp.zeros((b, cfg.horizon, cfg.d_action), jnp.float32),
        sum_w=jnp.zeros((cfg.horizon,), jnp.float32),
        count=jnp.zeros((cfg.horizon,), jnp.int32),
    )


def ensemble_update(state: EnsembleState, chunk: jax.Array, coeff: float):
    """Adds a new chunk (B, horizon, d) predicted now and pops the action for now.

    The action executed at time t is ``sum_i w_i a_i / sum_i w_i`` over every chunk that
    predicted time t, with ``w_i = exp(-coeff * i)`` and i = 0 the oldest such chunk.

    Returns:
        ``(state shifted by one step, action (B, d))``.
    """
    w = jnp.exp(-coeff * state.count.astype(jnp.float32))  # (H,)
    sum_wa = state.sum_wa + w[None, :, None] * chunk.astype(jnp.float32)
    sum_w = state.sum_w + w
    action = sum_wa[:, 0] / sum_w[0]
    count = state.count + 1
    shift = lambda x: jnp.concatenate([x[:, 1:], jnp.zeros_like(x[:, :1])], axis=1)
    new = state.replace(
        sum_wa=shift(sum_wa),
        sum_w=jnp.concatenate([sum_w[1:], jnp.zeros((1,), sum_w.dtype)]),
        count=jnp.concatenate([count[1:], jnp.zeros((1,), count.dtype)]),
    )
    return new, action


def ensemble_step(cfg, model, state: EnsembleState, obs, key, coeff: float = 0.01):
    """One executed step with temporal ensembling: predict a chunk every step and average.

    Returns:
        ``(new_state, action (B, d_action))`` (normalized units).
    """
    hist = _push_obs(cfg, state.obs_hist, obs)
    chunk = model.sample_actions(hist, key)
    state = state.replace(obs_hist=hist)
    return ensemble_update(state, chunk, coeff)
