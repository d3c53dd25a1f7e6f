"""Policy layout versions: configs and parameter trees of layout 1 load in the current layout,
unreadable versions fail naming the version found and the one expected."""

import jax
import numpy as np
import pytest
from flax import nnx

import policies
from policies import compat
from s2a2_jax.train import config_from_dict, config_to_dict


def _v1_tree(tree):
    """The layout-1 names of Diffusion Policy's encoder submodules."""
    old = {"trunk": "backbone", "keypoints": "kp"}
    enc = {k: {old.get(n, n): v for n, v in e.items()} for k, e in tree["encoders"].items()}
    return {**tree, "encoders": enc}


def test_diffusion_v1_checkpoint_upgrades_to_the_current_layout():
    cfg = policies.config("diffusion", "ci", "s2a2", resnet_norm="bn")  # BN: "rest" too
    model = cfg.create(jax.random.key(0))
    _, params, rest = nnx.split(model, nnx.Param, ...)
    state = {"params": nnx.to_pure_dict(params), "rest": nnx.to_pure_dict(rest)}
    d = config_to_dict(cfg)
    v1 = {k: v for k, v in d.items() if k not in ("resnet_width", "resnet_norm")}
    v1.update(backbone_width=d["resnet_width"], backbone_norm=d["resnet_norm"])
    v1_state = {k: _v1_tree(v) for k, v in state.items()}
    assert "backbone" in v1_state["params"]["encoders"]["rgb"]
    assert "backbone" in v1_state["rest"]["encoders"]["rgb"]
    new_cfg, new_state = compat.upgrade_checkpoint(v1, v1_state, 1)
    assert config_from_dict(new_cfg) == cfg
    want = jax.tree.map(np.shape, state)
    assert jax.tree.map(np.shape, new_state) == want
    # The current layout passes through unchanged.
    same_cfg, same_state = compat.upgrade_checkpoint(d, state, compat.LAYOUT_VERSION)
    assert same_cfg == d and jax.tree.map(np.shape, same_state) == want


def test_act_v1_config_upgrades():
    cfg = policies.config("act", "ci", "baseline")
    d = config_to_dict(cfg)
    v1 = {k: v for k, v in d.items() if k not in ("resnet_width", "resnet_norm")}
    v1.update(backbone_width=d["resnet_width"], backbone_norm=d["resnet_norm"])
    assert config_from_dict(compat.upgrade_config(v1, 1)) == cfg


@pytest.mark.parametrize("version", [0, compat.LAYOUT_VERSION + 1, "2", None])
def test_unreadable_version_names_found_and_expected(version):
    with pytest.raises(ValueError, match=rf"version {version!r} found.*expected"):
        compat.upgrade_config({"policy": "act"}, version)
