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


@pytest.mark.parametrize("version", [0, compat.LAYOUT_VERSION + 1, "3", None])
def test_unreadable_version_names_found_and_expected(version):
    with pytest.raises(ValueError, match=rf"version {version!r} found.*expected"):
        compat.upgrade_config({"policy": "act"}, version)


def _unstack(tree, path, seed_axis):
    """The layout-2 form of a pi0 tree: the stacked layers at ``path`` as ``{i: layer_i}``."""
    parent = tree
    for k in path[:-1]:
        parent = parent[k]
    stack = parent[path[-1]]["stack"]
    n = jax.tree.leaves(stack)[0].shape[1 if seed_axis else 0]
    take = (lambda i: lambda x: np.asarray(x)[:, i]) if seed_axis else (lambda i: lambda x: x[i])
    parent[path[-1]] = {i: jax.tree.map(take(i), stack) for i in range(n)}


@pytest.mark.parametrize("seed_axis", [False, True])
def test_pi0_v2_unstacked_layers_upgrade_to_the_stack(seed_axis):
    cfg = policies.config("pi0", "ci", "s2a2", depth=3, vit_depth=2)
    model = cfg.create(jax.random.key(0))
    params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    if seed_axis:
        params = jax.tree.map(lambda x: np.stack([x, x + 1.0]), params)
    v2 = jax.tree.map(np.asarray, params)
    _unstack(v2, ("backbone", "layers"), seed_axis)
    _unstack(v2, ("vit", "blocks"), seed_axis)
    assert sorted(v2["backbone"]["layers"]) == [0, 1, 2] and sorted(v2["vit"]["blocks"]) == [0, 1]
    d = config_to_dict(cfg)
    assert compat.changes_tree("pi0", 2) and not compat.changes_tree("act", 2)
    _, up = compat.upgrade_checkpoint(d, {"params": v2, "rest": {}}, 2, seed_axis=seed_axis)
    jax.tree.map(np.testing.assert_array_equal, up["params"], jax.tree.map(np.asarray, params))
    # The view of one layer is that layer's slice of the stack.
    layer = model.backbone.layers[1]
    np.testing.assert_array_equal(
        layer.prefix.q_proj.kernel[...], model.backbone.layers.stack.prefix.q_proj.kernel[1]
    )
    with pytest.raises(IndexError, match="layer 3 of a stack of 3"):
        model.backbone.layers[3]
    # Layers numbered with a gap are refused, naming the numbers found.
    bad = jax.tree.map(np.asarray, params)
    _unstack(bad, ("backbone", "layers"), seed_axis)
    bad["backbone"]["layers"][5] = bad["backbone"]["layers"].pop(2)
    with pytest.raises(ValueError, match=r"numbered \[0, 1, 5\]"):
        compat.upgrade_tree("pi0", bad, 2, seed_axis=seed_axis)
