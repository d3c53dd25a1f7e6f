"""``--pretrained-backbone``: a torchvision-format ResNet-18 file written with torch reaches ACT's
RGB encoder; a missing file, wrong keys or another policy are clear errors."""

import dataclasses

import jax
import numpy as np
import pytest
import torch
from flax import nnx

from policies import encoders as E
from s2a2_jax.config import RunConfig


def _save_torch(sd: dict, path) -> None:
    full = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in sd.items()}
    full["fc.weight"] = torch.zeros(1000, 8)  # torchvision files carry the classifier: ignored
    torch.save(full, path)


def test_flag_loads_the_file_into_the_rgb_encoder(tmp_path):
    base = RunConfig(preset="ci", policy="act").resolve().policy_config()
    donor = dataclasses.replace(base, pretrained_backbone=None).create(jax.random.key(1))
    sd = E.torchvision_state_dict(donor.encoders["rgb"])
    assert "layer4.1.bn2.running_var" in sd and sd["conv1.weight"].shape[1] == 3  # OIHW
    path = tmp_path / "resnet18.pth"
    _save_torch(sd, path)
    cfg = RunConfig(preset="ci", policy="act", pretrained_backbone=str(path)).resolve()
    pcfg = cfg.policy_config()
    assert pcfg.pretrained_backbone == str(path)
    model = pcfg.create(jax.random.key(0))
    fresh = base.create(jax.random.key(0))
    got = nnx.state(model.encoders["rgb"])
    want = nnx.state(donor.encoders["rgb"])
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Only the RGB encoder is loaded: the acoustic encoders keep the seed's init.
    np.testing.assert_array_equal(
        np.asarray(model.encoders["spatial_map"].stem.conv.kernel[...]),
        np.asarray(fresh.encoders["spatial_map"].stem.conv.kernel[...]),
    )


def test_missing_file_wrong_keys_and_other_policy(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        RunConfig(preset="ci", policy="act", pretrained_backbone=str(tmp_path / "x.pth")).resolve()
    with pytest.raises(E.WeightsNotFoundError, match="does not exist"):
        E.load_state_dict(tmp_path / "x.pth")
    bad = tmp_path / "bad.pth"
    torch.save({"backbone.conv1.weight": torch.zeros(64, 3, 7, 7)}, bad)
    cfg = RunConfig(preset="ci", policy="act", pretrained_backbone=str(bad)).resolve()
    with pytest.raises(ValueError, match="not a torchvision ResNet-18 state dict.*conv1.weight"):
        cfg.policy_config().create(jax.random.key(0))
    with pytest.raises(ValueError, match="from scratch"):
        RunConfig(preset="ci", policy="diffusion", pretrained_backbone=str(bad)).resolve()
