"""Reading policy configs and parameter trees written by earlier versions of the policies.

:data:`LAYOUT_VERSION` numbers the layout of policy config fields and parameter paths; a
checkpoint records the version it was written with, and :func:`upgrade_checkpoint` brings an
older one to the current layout. History:

1. The first layout.
2. ACT's and Diffusion Policy's ``backbone_width`` / ``backbone_norm`` config fields are
   ``resnet_width`` / ``resnet_norm`` (the names VQ-BeT and pi0 use); Diffusion Policy's
   keypoint encoders (``encoders.<key>``) are the shared
   :class:`policies.encoders.KeypointEncoder`, whose submodules ``backbone`` / ``kp`` are
   ``trunk`` / ``keypoints``.
3. The pi0-style policy's backbone layers and ViT blocks are one stacked module each
   (:class:`policies.pi0_blocks.LayerStack`): the parameters of ``backbone.layers.<i>.<sub>``
   are ``backbone.layers.stack.<sub>`` with a leading layer axis, likewise ``vit.blocks``.
   Configs and exported torch weights are unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

LAYOUT_VERSION = 3

#: Version 1 -> 2: config field renames, per policy.
_CONFIG_RENAMES_V2 = {
    "act": {"backbone_width": "resnet_width", "backbone_norm": "resnet_norm"},
    "diffusion": {"backbone_width": "resnet_width", "backbone_norm": "resnet_norm"},
}
#: Version 1 -> 2: submodule renames inside ``encoders.<key>``, per policy.
_ENCODER_RENAMES_V2 = {"diffusion": {"backbone": "trunk", "kp": "keypoints"}}
#: Version 2 -> 3: per-layer subtrees stacked into ``<path>.stack``, per policy.
_STACKS_V3 = {"pi0": (("backbone", "layers"), ("vit", "blocks"))}


def changes_tree(policy: str, version: int) -> bool:
    """Whether upgrading a checkpoint of layout ``version`` changes ``policy``'s config field
    names or parameter paths (False: its trees are already in the current layout)."""
    v = check_version(version)
    if v < 2 and (policy in _CONFIG_RENAMES_V2 or policy in _ENCODER_RENAMES_V2):
        return True
    return v < 3 and policy in _STACKS_V3


def check_version(version: Any) -> int:
    """Returns ``version`` as an int if this code can read it.

    Raises:
        ValueError: naming the version found and the versions readable (1 to
            :data:`LAYOUT_VERSION`).
    """
    if isinstance(version, int) and not isinstance(version, bool):
        if 1 <= version <= LAYOUT_VERSION:
            return version
    raise ValueError(
        f"policy layout version {version!r} found; this code reads versions 1 to "
        f"{LAYOUT_VERSION} (expected {LAYOUT_VERSION})"
    )


def upgrade_config(config: Mapping[str, Any], version: int) -> dict[str, Any]:
    """A stored policy config dict (``{"policy": name, <field>: value}``) of layout
    ``version`` in the current layout's field names (a new dict; the input is not changed)."""
    out = dict(config)
    if check_version(version) < 2:
        for old, new in _CONFIG_RENAMES_V2.get(out.get("policy"), {}).items():
            if old in out and new not in out:
                out[new] = out.pop(old)
    return out


def upgrade_path(policy: str, path: Sequence[str], version: int) -> tuple[str, ...]:
    """A submodule or parameter path of layout ``version`` in the current layout, e.g.
    ``("encoders", "rgb", "kp", "proj", "kernel")`` -> ``(..., "keypoints", ...)`` for a
    layout-1 Diffusion Policy."""
    path = tuple(path)
    renames = _ENCODER_RENAMES_V2.get(policy) if check_version(version) < 2 else None
    if renames and len(path) >= 3 and path[0] == "encoders":
        path = (*path[:2], renames.get(path[2], path[2]), *path[3:])
    return path


def upgrade_tree(
    policy: str, tree: Mapping[Any, Any], version: int, *, seed_axis: bool = False
) -> dict[Any, Any]:
    """A nested dict of model state (as ``nnx.to_pure_dict`` gives for ``params`` or ``rest``;
    keys are submodule names) of layout ``version`` with the current layout's paths (a new
    dict; renamed leaves are not copied, stacked ones are).

    Args:
        seed_axis: the leaves carry a leading seed axis (layers are then stacked on axis 1).
    """
    check_version(version)

    def walk(node, path):
        if not isinstance(node, Mapping):
            return node
        out = {}
        for k, v in node.items():
            sub = (*path, str(k))
            new = upgrade_path(policy, sub, version)[-1]
            out[k if new == str(k) else new] = walk(v, sub)
        return out

    out = walk(tree, ())
    if version < 3:
        for path in _STACKS_V3.get(policy, ()):
            _stack_layers(out, path, axis=1 if seed_axis else 0)
    return out


def _stack_layers(tree: dict[Any, Any], path: Sequence[str], axis: int) -> None:
    """Replaces the per-layer subtrees ``{0: t0, 1: t1, ...}`` at ``path`` of ``tree`` (in
    place) by ``{"stack": t}``, every leaf of ``t`` the layers' leaves stacked on ``axis``.
    Absent paths (a condition without cameras has no ViT) are left alone."""
    parent = tree
    for k in path[:-1]:
        parent = parent.get(k) if isinstance(parent, Mapping) else None
    node = parent.get(path[-1]) if isinstance(parent, Mapping) else None
    if not isinstance(node, Mapping) or not node or "stack" in node:
        return
    keys = sorted(node, key=lambda k: int(k))
    if [int(k) for k in keys] != list(range(len(keys))):
        raise ValueError(f"layers at {'.'.join(path)} are numbered {keys}, expected 0..n-1")
    parent[path[-1]] = {"stack": _stack_trees([node[k] for k in keys], axis)}


def _stack_trees(trees: list, axis: int):
    """The nested dicts ``trees`` (one structure) as one, each leaf the leaves stacked on
    ``axis`` (plain dict recursion: this module is read by the torch-only export runner, which
    does not import JAX)."""
    if isinstance(trees[0], Mapping):
        return {k: _stack_trees([t[k] for t in trees], axis) for k in trees[0]}
    return np.stack([np.asarray(t) for t in trees], axis=axis)


def upgrade_checkpoint(
    config: Mapping[str, Any],
    model_state: Mapping[str, Any],
    version: int,
    *,
    seed_axis: bool = False,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(config, model_state)`` of a checkpoint of layout ``version`` in the current layout.

    Args:
        config: the stored policy config dict (``config["policy"]`` names the policy).
        model_state: ``{"params": tree, "rest": tree}``.
        version: the layout version the checkpoint was written with.
        seed_axis: the leaves carry a leading seed axis (kept).

    Raises:
        ValueError: ``version`` is not readable (see :func:`check_version`).
    """
    policy = str(config.get("policy"))
    state = {
        k: upgrade_tree(policy, v, version, seed_axis=seed_axis) for k, v in model_state.items()
    }
    return upgrade_config(config, version), state
