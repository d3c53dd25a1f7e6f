"""Spotforming tests: plane-wave delay-and-sum, the NMF mask rule, peak picking, normalization."""

import numpy as np
import pytest

from audio import spotforming as sp
from audio import stft


def test_das_aligns_a_plane_wave(rng):
    fs, c, m = 16000, 343.0, 8
    phi = 2 * np.pi * np.arange(m) / m
    rel = 0.035 * np.stack([np.cos(phi), np.sin(phi)], -1)[None]  # (1, M, 2)
    theta = 0.7
    u = np.array([np.cos(theta), np.sin(theta)])
    t = np.arange(4000) / fs
    freqs = rng.uniform(1500, 6000, 6)
    lead = rel[0] @ u / c  # microphone m hears the wave lead[m] seconds early
    x = np.stack([sum(np.sin(2 * np.pi * f * (t + lead[k])) for f in freqs) for k in range(m)])
    s = sum(np.sin(2 * np.pi * f * t) for f in freqs)
    X = stft.stft(x.astype(np.float32))[None]  # (1, M, F, T)
    ref = np.abs(np.asarray(stft.stft(s.astype(np.float32))))[:, 2:-2]
    on = np.abs(np.asarray(sp.das_beamform(X, rel, np.array([theta]), fs, 512, c)))[0][:, 2:-2]
    off = np.abs(np.asarray(sp.das_beamform(X, rel, np.array([theta + 2.0]), fs, 512, c)))[0]
    assert np.abs(on - ref).max() <= 0.02 * ref.max()
    assert (off[:, 2:-2] ** 2).sum() < 0.6 * (ref**2).sum()


@pytest.mark.parametrize("scale", [1.0, 1e-3])
def test_nmf_mask_rule(rng, scale):
    r, n, t = 10, 3, 12
    H = (rng.random((2, r, n * t)) ** 6 * scale).astype(np.float32)
    H[1] = rng.random((r, n * t)) + 0.5  # nearly everything passes -> top-20 % cap
    got = np.asarray(sp.nmf_mask(H, n, 1.6e-3, 0.2))
    for b in range(2):
        Z = H[b].reshape(r, n, t).min(1)
        Zt = Z / Z.max()
        B = Zt > 1.6e-3
        if B.mean() > 0.2:
            k = int(np.floor(0.2 * r * t))
            B = Zt >= np.sort(Zt.ravel())[-k]
        np.testing.assert_array_equal(got[b], B.astype(np.float32))
    assert got[1].mean() == pytest.approx(0.2, abs=1e-6)


def test_find_peak_subpixel_and_modes():
    h, w = 40, 50
    ii, jj = np.mgrid[0:h, 0:w]
    img = np.exp(-((ii - 17.3) ** 2 + (jj - 30.6) ** 2) / (2 * 3.0**2))
    r, c = sp.find_peak(img[None], 1.0, 0.0, "local")
    assert abs(float(r[0]) - 17.3) < 0.15 and abs(float(c[0]) - 30.6) < 0.15
    edge = img + 2.0 * (jj == w - 1) * (ii == 5)  # the global maximum sits on the border
    rl, cl = sp.find_peak(edge, 1.0, 0.0, "local")
    rg, cg = sp.find_peak(edge, 4.0, 0.0, "global")
    assert round(float(rl)) == 17 and round(float(cl)) == 31
    assert round(float(rg)) == 5 and round(float(cg)) == w - 1
    with pytest.raises(ValueError, match="allowed"):
        sp.find_peak(img, 1.0, 0.0, "highest")


def test_log_spectrogram_normalizations(rng):
    Y = (rng.standard_normal((2, 30, 9)) + 1j * rng.standard_normal((2, 30, 9))).astype(
        np.complex64
    )
    G = 10 * np.log10(np.abs(Y[:, :20]) ** 2 + 1e-10)
    mm = np.asarray(sp.log_spectrogram(Y, 20, "minmax"))
    lo, hi = G.min((1, 2), keepdims=True), G.max((1, 2), keepdims=True)
    np.testing.assert_allclose(mm, (G - lo) / (hi - lo), atol=1e-5)
    pc = np.asarray(sp.log_spectrogram(Y, 20, "percentile", (2.0, 98.0)))
    flat = G.reshape(2, -1)
    lo = np.percentile(flat, 2, axis=1)[:, None, None]
    hi = np.percentile(flat, 98, axis=1)[:, None, None]
    np.testing.assert_allclose(pc, np.clip((G - lo) / (hi - lo), 0, 1), atol=1e-4)
    zero = np.asarray(sp.log_spectrogram(np.zeros((5, 4), np.complex64), 5, "minmax"))
    assert np.all(zero == 0)


def test_resize_preserves_constants_and_ramps():
    m = sp.resize_matrix(224, 63)
    np.testing.assert_allclose(m.sum(1), 1.0, rtol=1e-6)
    ramp = np.arange(63, dtype=np.float32)
    out = m @ ramp
    pos = (np.arange(224) + 0.5) * 63 / 224 - 0.5
    inner = (pos >= 0) & (pos <= 62)
    np.testing.assert_allclose(out[inner], pos[inner], atol=1e-4)


def test_kth_largest_matches_top_k(rng):
    import jax

    x = np.abs(rng.standard_normal((4, 3150))).astype(np.float32)
    x[0, :2000] = 0.0  # ties at zero
    x[1] = np.round(x[1], 1)  # many ties
    for k in (1, 630, 3150):
        want = np.asarray(jax.lax.top_k(x, k)[0][..., -1])
        np.testing.assert_array_equal(np.asarray(sp.kth_largest(x, k)), want)
