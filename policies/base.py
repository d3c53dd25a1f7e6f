"""The policy contract: input conditions, the config base class and the functional use of NNX
models.

Normalization lives in :mod:`policies.normalize`, the optimizer presets in
:mod:`policies.optimizer` and the executed-step wrappers in :mod:`policies.wrapper`; their
public names are re-exported here, so ``policies.base`` is the one import of the contract.

Contract every policy follows (stable; ACT, Diffusion, VQ-BeT and pi0 all implement it):

Config (a frozen ``dataclasses.dataclass(frozen=True, kw_only=True)`` subclass of
:class:`PolicyConfig`):

* Fields every policy config has (defaults are the paper's simulation setup):

  - ``condition``: one of :data:`CONDITIONS` (``baseline``, ``s2a2``, ``wo_spec``, ``wo_spat``;
    the vector-only diagnostics ``oracle``, ``oracle_blind``, ``oracle_heard``, not in the paper).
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
:class:`Buffer` (never trained); running BatchNorm statistics are ``nnx.BatchStat``. Config
field names and parameter paths are versioned (:data:`policies.compat.LAYOUT_VERSION`); a
rename bumps the version and teaches :mod:`policies.compat` to read the previous one.

Executed-step wrappers (:mod:`policies.wrapper`; pure, state in / state out, jittable, usable
inside ``lax.scan``): :func:`queue_init` / :func:`queue_step` (predict a chunk every
``n_action_steps`` steps, keep the last ``n_obs_steps`` observations) and
:func:`ensemble_init` / :func:`ensemble_step` (ACT's temporal ensembling, weights ``exp(-k i)``
with i = 0 the oldest prediction).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from policies.layers import host_rng
from policies.normalize import (
    NORM_MODES,
    FeatureStats,
    NormStats,
    compute_norm_stats,
    normalize,
    normalize_batch,
    normalize_obs,
    unnormalize,
    unnormalize_actions,
)
from policies.optimizer import OPTIMIZER_PRESETS, OptimizerPreset
from policies.wrapper import (
    EnsembleState,
    QueueState,
    ensemble_init,
    ensemble_step,
    ensemble_update,
    queue_init,
    queue_step,
)
from s2a2_jax import vocab
from s2a2_jax.vocab import check_choice, unknown

# --------------------------------------------------------------------------------------------
# Conditions
# --------------------------------------------------------------------------------------------

OBS_KEY_ORDER = ("rgb", "spatial_map", "spectrogram", "state", "objects", "truth", "heard")

#: Which observation keys each input condition feeds the policy, in
#: :data:`s2a2_jax.vocab.ALL_CONDITIONS` order: the paper's four (Sec. 4.1), then the
#: vector-only diagnostics of this stack (NOT in the paper; :data:`DIAGNOSTIC_CONDITIONS`):
#: ``oracle`` sees the state, the object centres and the simulator's acoustic facts;
#: ``oracle_blind`` the same without the acoustic facts; ``oracle_heard`` the front-end's live
#: estimate in their place.
CONDITIONS: dict[str, tuple[str, ...]] = {
    "baseline": ("rgb", "state"),
    "s2a2": ("rgb", "spatial_map", "spectrogram", "state"),
    "wo_spec": ("rgb", "spatial_map", "state"),
    "wo_spat": ("rgb", "spectrogram", "state"),
    "oracle": ("state", "objects", "truth"),
    "oracle_blind": ("state", "objects"),
    "oracle_heard": ("state", "objects", "heard"),
}
if tuple(CONDITIONS) != vocab.ALL_CONDITIONS:  # one list of conditions: the vocabulary's
    raise ImportError(f"policies.base.CONDITIONS {list(CONDITIONS)} != {vocab.ALL_CONDITIONS}")
#: The diagnostic conditions (not in the paper).
DIAGNOSTIC_CONDITIONS = vocab.DIAGNOSTIC_CONDITIONS
#: Widths of the vector observation keys besides ``state`` (:data:`s2a2_jax.vocab.VECTOR_DIMS`).
VECTOR_DIMS = vocab.VECTOR_DIMS

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def check_condition(condition: str) -> tuple[str, ...]:
    """Returns the obs keys of ``condition``; raises ValueError for an unknown one."""
    return CONDITIONS[check_choice("condition", condition, CONDITIONS)]


class Buffer(nnx.Variable):
    """Non-trainable model state that never changes (frozen BatchNorm scale/shift/statistics)."""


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
    obs_noise: float = 0.0
    """Training only: std of Gaussian noise added to the state and the condition's other vector
    inputs, in the units the policy sees (normalized when the config has statistics); 0 is off.
    The targets stay the demonstrations' absolute joint targets, so a perturbed state is
    labelled with the command that leads back to the demonstrated path. Evaluation, the
    held-out check and export never add it."""

    def __post_init__(self):
        check_condition(self.condition)
        for f in ("image_norm", "state_norm", "action_norm"):
            check_choice(f, getattr(self, f), NORM_MODES)
        check_choice("dtype", self.dtype, DTYPES)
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
        if not (np.isfinite(self.obs_noise) and self.obs_noise >= 0):
            raise ValueError(f"obs_noise must be a finite std >= 0, got {self.obs_noise}")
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
        check_choice(f"preset for {cls.name}", preset, presets)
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
    def vector_keys(self) -> tuple[str, ...]:
        """The condition's vector keys (``state`` first), concatenated by :func:`state_vector`."""
        return tuple(k for k in self.obs_keys if k == "state" or k in VECTOR_DIMS)

    @property
    def state_dim(self) -> int:
        """Width of :func:`state_vector`: ``d_state`` plus the condition's other vectors."""
        return self.d_state + sum(VECTOR_DIMS[k] for k in self.vector_keys if k != "state")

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
            **{k: (b, t, d) for k, d in VECTOR_DIMS.items()},
        }
        return {k: all_shapes[k] for k in self.obs_keys}

    # ---- fake inputs and validation -------------------------------------------------------

    def fake_obs(self, batch_size: int, key: jax.Array) -> dict[str, jax.Array]:
        """Random observations of the right structure (visual in [0, 1], state ~ N(0, 1)).

        Drawn on the host from the key's bits when the key is concrete (fast on CPU), with
        jax.random while tracing.
        """
        shapes = self.obs_shapes(batch_size)
        rng = host_rng(key)
        keys = jax.random.split(key, len(shapes)) if rng is None else [None] * len(shapes)
        obs = {}
        for k, (name, shape) in zip(keys, shapes.items(), strict=True):
            vec = name == "state" or name in VECTOR_DIMS
            if rng is not None:
                x = rng.standard_normal(shape) if vec else rng.uniform(size=shape)
                obs[name] = jnp.asarray(x, jnp.float32)
            elif vec:
                obs[name] = jax.random.normal(k, shape, jnp.float32)
            else:
                obs[name] = jax.random.uniform(k, shape, jnp.float32)
        return obs

    def fake_batch(self, batch_size: int, key: jax.Array) -> dict[str, Any]:
        """A random training batch: obs, actions (B, horizon, d_action) in [-1, 1] and
        action_is_pad (B, horizon) with up to horizon/4 padded final steps."""
        k_obs, k_act, k_pad = jax.random.split(key, 3)
        rng = host_rng(k_act)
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


def state_vector(cfg: PolicyConfig, obs: Mapping[str, jax.Array]) -> jax.Array:
    """The policy's low-dimensional input (..., ``cfg.state_dim``): ``obs["state"]`` followed by
    the condition's other vector keys (the diagnostic conditions' facts), each normalized."""
    keys = cfg.vector_keys
    if len(keys) == 1:
        return obs["state"]
    return jnp.concatenate([obs[k].astype(obs["state"].dtype) for k in keys], axis=-1)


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


__all__ = [
    # the contract
    "OBS_KEY_ORDER",
    "CONDITIONS",
    "DIAGNOSTIC_CONDITIONS",
    "VECTOR_DIMS",
    "state_vector",
    "DTYPES",
    "check_condition",
    "Buffer",
    "PolicyConfig",
    "split",
    "loss_fn",
    "sample_fn",
    "latents_fn",
    "mean_tokens",
    "count_params",
    # policies.normalize
    "NORM_MODES",
    "FeatureStats",
    "NormStats",
    "compute_norm_stats",
    "normalize",
    "unnormalize",
    "normalize_obs",
    "normalize_batch",
    "unnormalize_actions",
    # policies.optimizer
    "OptimizerPreset",
    "OPTIMIZER_PRESETS",
    # policies.wrapper
    "QueueState",
    "queue_init",
    "queue_step",
    "EnsembleState",
    "ensemble_init",
    "ensemble_update",
    "ensemble_step",
]
