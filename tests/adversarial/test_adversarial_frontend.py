"""Adversarial inputs to the audio front-end: huge, DC-offset, non-finite and silent windows
(one compile of a small-map front-end for all of them, batched)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from audio import arrays, frontend


@pytest.fixture(scope="module")
def features():
    cfg = frontend.AudioConfig.preset("sim")
    cfg = dataclasses.replace(cfg, map_height=16, map_width=16, spec_height=16, spec_width=16)
    geom = arrays.sim_layout()
    rng = np.random.default_rng(0)
    n = cfg.n_samples
    t = np.arange(n) / cfg.fs_hz
    base = 0.05 * rng.normal(size=(geom.n_mics, n)) + 0.3 * np.sin(
        2 * np.pi * 1000 * t + rng.uniform(0, 6, (geom.n_mics, 1))
    )
    base = (base - base.mean(-1, keepdims=True)).astype(np.float32)
    nan = base.copy()
    nan[3, 100:200] = np.nan
    nan[5, 7] = np.inf
    windows = {
        "plain": base,
        "huge": base * np.float32(1e20),
        "dc": base + np.linspace(-2.0, 2.0, geom.n_mics, dtype=np.float32)[:, None],
        "nonfinite": nan,
        "silent": np.zeros_like(base),
    }
    fe = frontend.FrontEnd(cfg, geom)
    batch = np.stack(list(windows.values()))
    _, out = jax.jit(fe.update)(fe.init(len(windows)), batch)
    out = {k: np.asarray(out[k]) for k in ("spatial_map", "spectrogram", "peak_xy", "doa")}
    return {name: {k: v[i] for k, v in out.items()} for i, name in enumerate(windows)}


@pytest.mark.parametrize("name", ["plain", "huge", "dc", "nonfinite", "silent"])
def test_features_are_finite_for_any_window(features, name):
    for k, v in features[name].items():
        assert np.isfinite(v).all(), (name, k)


def test_dc_offset_does_not_change_the_features(features):
    # Without DC removal the offset moved the map by half its range and the spectrogram by
    # 90% of its range; with it the map agrees to float32 rounding, the spectrogram to the NMF
    # loop's sensitivity to that rounding: under 1% of its range on one CPU, 1.2% on another
    # (the compiled vector code differs between CPUs), so 3% here.
    plain, dc = features["plain"], features["dc"]
    for k, rel in (("spatial_map", 1e-3), ("doa", 1e-3), ("spectrogram", 3e-2)):
        scale = float(np.ptp(plain[k])) or 1.0
        np.testing.assert_allclose(dc[k], plain[k], atol=rel * scale, err_msg=k)


def test_huge_window_localizes_like_the_plain_one(features):
    # MUSIC and the map are scale-free: the rescaled window gives the same direction scores
    plain, huge = features["plain"], features["huge"]
    np.testing.assert_allclose(huge["doa"], plain["doa"], atol=1e-3 * float(np.ptp(plain["doa"])))
    np.testing.assert_allclose(huge["peak_xy"], plain["peak_xy"], atol=1e-3)


def test_condition_window_contract():
    w = np.ones((2, 8), np.float32) * np.float32(3e30)
    w[1, 0] = np.nan
    out = np.asarray(frontend.condition_window(w))
    assert np.isfinite(out).all() and np.abs(out).max() <= 2 * frontend.MAX_WINDOW_PEAK
    np.testing.assert_allclose(out.mean(-1), 0.0, atol=1e-3)
