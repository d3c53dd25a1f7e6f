"""Normalization of observations and actions: statistics computed from data, and the three
modes (``mean_std``, ``min_max`` to [-1, 1], ``identity``) a policy config selects per feature.

A config ``cfg`` here is any :class:`policies.base.PolicyConfig`: the functions read its
``image_norm`` (rgb, spatial_map and spectrogram alike), ``state_norm``, ``action_norm``,
``obs_keys`` and ``norm_stats``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from s2a2_jax.vocab import VECTOR_DIMS, unknown

NORM_MODES = ("mean_std", "min_max", "identity")
#: Added to std (and to max - min) so constant features do not divide by zero.
EPS = 1e-8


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
_CHANNEL_AXES = {
    "rgb": 1,
    "spatial_map": 1,
    "spectrogram": 0,
    "state": 1,
    "actions": 1,
    **dict.fromkeys(VECTOR_DIMS, 1),
}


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


def _mode_for(cfg, key: str) -> str:
    if key == "state" or key in VECTOR_DIMS:
        return cfg.state_norm
    if key == "actions":
        return cfg.action_norm
    if key == "spatial_map" and getattr(cfg, "map_norm", None):
        return cfg.map_norm  # a policy that normalizes the map apart from the images
    return cfg.image_norm


def _stats_arrays(cfg, key: str) -> dict[str, np.ndarray]:
    if cfg.norm_stats is None or key not in cfg.norm_stats:
        raise ValueError(
            f"normalization of {key!r} is {_mode_for(cfg, key)!r} but the config has no stats "
            f"for it: attach them with cfg.with_norm_stats(compute_norm_stats(data))"
        )
    return cfg.norm_stats[key].arrays()


def normalize(cfg, key: str, x: jax.Array) -> jax.Array:
    """Normalizes one feature: mean/std -> (x - mean) / std, min/max -> [-1, 1], identity."""
    mode = _mode_for(cfg, key)
    if mode == "identity":
        return x
    s = _stats_arrays(cfg, key)
    if mode == "mean_std":
        return (x - s["mean"]) / (s["std"] + EPS)
    return 2.0 * (x - s["min"]) / (s["max"] - s["min"] + EPS) - 1.0


def unnormalize(cfg, key: str, x: jax.Array) -> jax.Array:
    """Inverse of :func:`normalize`."""
    mode = _mode_for(cfg, key)
    if mode == "identity":
        return x
    s = _stats_arrays(cfg, key)
    if mode == "mean_std":
        return x * (s["std"] + EPS) + s["mean"]
    return (x + 1.0) / 2.0 * (s["max"] - s["min"] + EPS) + s["min"]


def normalize_obs(cfg, obs: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """Normalizes the condition's observation keys (other keys are dropped)."""
    return {k: normalize(cfg, k, obs[k]) for k in cfg.obs_keys}


def normalize_batch(cfg, batch: Mapping[str, Any]) -> dict[str, Any]:
    """Normalizes ``batch["obs"]`` and ``batch["actions"]``; ``action_is_pad`` passes through."""
    cfg.validate_batch(batch)
    out = dict(batch)
    out["obs"] = normalize_obs(cfg, batch["obs"])
    out["actions"] = normalize(cfg, "actions", batch["actions"])
    return out


def unnormalize_actions(cfg, actions: jax.Array) -> jax.Array:
    """Maps normalized actions (..., d_action) back to robot units."""
    return unnormalize(cfg, "actions", actions)
