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
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

LAYOUT_VERSION = 2

#: Version 1 -> 2: config field renames, per policy.
_CONFIG_RENAMES_V2 = {
    "act": {"backbone_width": "resnet_width", "backbone_norm": "resnet_norm"},
    "diffusion": {"backbone_width": "resnet_width", "backbone_norm": "resnet_norm"},
}
#: Version 1 -> 2: submodule renames inside ``encoders.<key>``, per policy.
_ENCODER_RENAMES_V2 = {"diffusion": {"backbone": "trunk", "kp": "keypoints"}}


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


def upgrade_tree(policy: str, tree: Mapping[Any, Any], version: int) -> dict[Any, Any]:
    """A nested dict of model state (as ``nnx.to_pure_dict`` gives for ``params`` or ``rest``;
    keys are submodule names) of layout ``version`` with the current layout's paths (a new
    dict; leaves are not copied)."""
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

    return walk(tree, ())


def upgrade_checkpoint(
    config: Mapping[str, Any], model_state: Mapping[str, Any], version: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(config, model_state)`` of a checkpoint of layout ``version`` in the current layout.

    Args:
        config: the stored policy config dict (``config["policy"]`` names the policy).
        model_state: ``{"params": tree, "rest": tree}`` (any leading seed axis is kept).
        version: the layout version the checkpoint was written with.

    Raises:
        ValueError: ``version`` is not readable (see :func:`check_version`).
    """
    policy = str(config.get("policy"))
    state = {k: upgrade_tree(policy, v, version) for k, v in model_state.items()}
    return upgrade_config(config, version), state
