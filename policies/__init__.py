"""Policies for S2A2: ACT, Diffusion Policy, VQ-BeT and a pi0-style flow-matching policy.

Usage::

    import policies
    cfg = policies.config("act", preset="tiny", condition="s2a2")
    model = cfg.create(jax.random.key(0))
    loss, metrics = model.loss(cfg.fake_batch(2, jax.random.key(1)), jax.random.key(2))

The registry maps names to lazily imported ``"module:ConfigClass"`` entries, so importing this
package imports no model code (nor jax). The contract every config/model follows is documented in
:mod:`policies.base`.
"""

from __future__ import annotations

import importlib
from typing import Any

from s2a2_jax import vocab

#: name -> "module:ConfigClass" (imported on first use).
REGISTRY: dict[str, str] = {
    "act": "policies.act:ACTConfig",
    "diffusion": "policies.diffusion:DiffusionConfig",
    "vqbet": "policies.vqbet:VQBeTConfig",
    "pi0": "policies.pi0:Pi0Config",
}
if tuple(REGISTRY) != vocab.POLICIES:  # one list of policies: the vocabulary's
    raise ImportError(f"policies.REGISTRY {list(REGISTRY)} != {vocab.POLICIES}")


def names() -> list[str]:
    """Registered policy names."""
    return list(REGISTRY)


def conditions() -> list[str]:
    """Input conditions (paper Sec. 4.1)."""
    return list(vocab.CONDITIONS)


def config_class(name: str):
    """The config class registered as ``name`` (imports its module)."""
    mod, cls = REGISTRY[vocab.check_choice("policy", name, REGISTRY)].split(":")
    return getattr(importlib.import_module(mod), cls)


def presets(name: str) -> list[str]:
    """Preset names of policy ``name``."""
    return list(config_class(name).presets())


def config(name: str, preset: str = "paper", condition: str = "s2a2", **overrides: Any):
    """A frozen policy config.

    Args:
        name: one of :func:`names`.
        preset: ``paper`` (the paper's numbers), ``tiny`` (tests), ``quick`` (CPU laptop
            training) or ``ci`` (smallest possible).
        condition: ``baseline``, ``s2a2``, ``wo_spec`` or ``wo_spat``.
        **overrides: config fields to change.

    Raises:
        ValueError: unknown name, preset, condition or field (lists the valid ones).
    """
    return config_class(name).from_preset(preset, condition, **overrides)


__all__ = ["REGISTRY", "names", "conditions", "config_class", "presets", "config"]
