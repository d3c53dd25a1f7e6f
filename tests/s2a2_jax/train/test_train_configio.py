"""Tests of s2a2_jax.train.configio: every policy's presets survive the JSON round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from policies.base import compute_norm_stats
from s2a2_jax.train import configio


@pytest.mark.parametrize("name", ["act", "diffusion", "vqbet", "pi0"])
def test_policy_configs_round_trip_through_json(name):
    import importlib.util

    import policies

    module = policies.REGISTRY[name].split(":")[0]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not in this checkout")
    stats = compute_norm_stats({"state": np.arange(18.0).reshape(2, 9), "actions": np.ones((3, 9))})
    for preset in policies.presets(name):
        cfg = policies.config(name, preset=preset, condition="wo_spec").with_norm_stats(stats)
        d = json.loads(json.dumps(configio.config_to_dict(cfg)))
        assert d["policy"] == name
        assert configio.config_from_dict(d) == cfg, (name, preset)
