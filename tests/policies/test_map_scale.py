"""The spatial map reaches VQ-BeT's and pi0's encoders in a usable range: at its raw scale
(peak near 0.003, contrast near 5e-4) the first GroupNorm's epsilon drowns it; the
policies normalize it with the dataset's mean / std (``map_norm``)."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import policies
from policies import base, encoders, pi0
from policies.normalize import normalize

H = 64


def _map(px, py):
    yy, xx = np.mgrid[0:H, 0:H] / H
    g = np.exp(-((xx - px) ** 2 + (yy - py) ** 2) / (2 * 0.05**2))
    return (0.0025 + 0.0005 * g)[None, :, :, None].repeat(4, -1).astype(np.float32)


def _encoder(policy, cfg):
    """The spatial map's encoder as the policy builds it, at the paper's ResNet width."""
    rngs = nnx.Rngs(0)
    if policy == "vqbet":
        return encoders.KeypointEncoder(
            4, norm=cfg.resnet_norm, width=64, n_keypoints=cfg.n_keypoints, rngs=rngs
        )
    return pi0.AcousticTokens(4, dataclasses.replace(cfg, resnet_width=64), rngs=rngs)


@pytest.mark.parametrize("policy", ["vqbet", "pi0"])
def test_map_signal_reaches_the_encoder_output(policy):
    rng = np.random.default_rng(0)
    maps = np.concatenate([_map(*rng.random(2)) for _ in range(32)])
    stats = base.compute_norm_stats({"spatial_map": maps})
    cfg = policies.config(policy, preset="paper", condition="s2a2").with_norm_stats(stats)
    assert cfg.map_norm == "mean_std" and cfg.image_norm == "identity"
    if policy == "pi0":
        cfg = dataclasses.replace(cfg, dtype="float32", width=64)
    enc = _encoder(policy, cfg)
    f = nnx.jit(lambda m, x: m(x, False).astype(jnp.float32))

    def moved(x, y):
        fa, fb = np.asarray(f(enc, jnp.asarray(x))), np.asarray(f(enc, jnp.asarray(y)))
        return np.linalg.norm(fa - fb) / np.linalg.norm(fa)

    a, b = _map(0.3, 0.3), _map(0.7, 0.6)
    raw = moved(a, b)
    norm = lambda x: np.asarray(normalize(cfg, "spatial_map", jnp.asarray(x)))
    used = moved(norm(a), norm(b))
    unit = moved((a - a.min()) / np.ptp(a), (b - b.min()) / np.ptp(b))
    # The normalized map moves the features as much as a unit-range map does; the raw one
    # several times less.
    assert used > 0.5 * unit and used > 2.5 * raw, (raw, used, unit)
