"""Spatial-map tests: the eq. for S_c(u) evaluated directly in numpy, normalizations, variants."""

import numpy as np
import pytest

from audio import spatial_map as sm


def test_project_matches_equation(rng):
    grid = sm.MapGrid((5.0, 5.0), 0.6, 40, 50)
    centers = np.array([[5.2, 5.2], [4.8, 5.1], [5.0, 4.7]])
    n_az = 90
    pbar = rng.random((2, 3, n_az)).astype(np.float32)
    tables = sm.projection_tables(grid, centers, n_az, d_floor_m=10.0, gamma=1.0)
    got = np.asarray(sm.project(pbar, tables, 40, 50))
    assert got.shape == (2, 40, 50, 3)
    xy = grid.pixel_xy()
    az = np.arange(n_az) * 2 * np.pi / n_az
    for c in range(3):
        d = xy - centers[c]
        psi = np.mod(np.arctan2(d[..., 1], d[..., 0]), 2 * np.pi)
        dist = np.linalg.norm(d, axis=-1)
        for b in range(2):
            p = np.interp(psi, az, pbar[b, c], period=2 * np.pi)
            np.testing.assert_allclose(got[b, ..., c], p / (dist + 10.0), rtol=1e-4, atol=1e-7)
    # Attenuation off (robot): the plain azimuth lookup.
    t0 = sm.projection_tables(grid, centers, n_az, d_floor_m=0.0, gamma=0.0)
    assert np.all(t0["att"] == 1.0)


def test_pixel_geometry_is_top_down():
    grid = sm.MapGrid((1.0, 2.0), 0.4, 4, 8)
    xy = grid.pixel_xy()
    assert np.allclose(xy[0, 0], [0.8 + 0.025, 2.2 - 0.05])
    assert np.allclose(xy[-1, -1], [1.2 - 0.025, 1.8 + 0.05])
    np.testing.assert_allclose(np.asarray(grid.rowcol_to_xy(3.0, 7.0)), xy[3, 7], atol=1e-6)


def test_normalize_doa(rng):
    P = rng.uniform(0.1, 50.0, (3, 4, 360)).astype(np.float32)
    s = np.asarray(sm.normalize_doa(P, "log_sum"))
    ref = np.log(P) - np.log(P).min(-1, keepdims=True)
    np.testing.assert_allclose(s, ref / ref.sum(-1, keepdims=True), rtol=1e-4, atol=1e-8)
    r = np.asarray(sm.normalize_doa(P, "relative_db", 60.0, 15.0))
    db = 10 * np.log10(P / P.max(-1, keepdims=True))
    ref = np.clip((db - np.percentile(db, 60, axis=-1, keepdims=True)) / 15.0, 0, 1)
    np.testing.assert_allclose(r, ref, atol=1e-5)
    flat = np.asarray(sm.normalize_doa(np.ones((5,)), "log_sum"))
    assert np.all(np.isfinite(flat)) and np.all(flat == 0)
    with pytest.raises(ValueError, match="allowed"):
        sm.normalize_doa(P, "log")


def test_blur_matches_scipy_interior(rng):
    from scipy import ndimage

    img = rng.random((2, 30, 40)).astype(np.float32)
    got = np.asarray(sm.blur(img, 2.0))
    ref = ndimage.gaussian_filter(img, (0, 2.0, 2.0), truncate=4.0)
    np.testing.assert_allclose(got[:, 9:-9, 9:-9], ref[:, 9:-9, 9:-9], atol=1e-5)
    # Edges are renormalized: a constant image stays constant.
    np.testing.assert_allclose(np.asarray(sm.blur(np.ones((10, 12)), 3.0)), 1.0, rtol=1e-5)


def test_map_variants(rng):
    S = rng.random((2, 16, 20, 4)).astype(np.float32)
    prev = rng.random((2, 16, 20, 4)).astype(np.float32)
    a, _ = sm.apply_variant(S, "A")
    np.testing.assert_array_equal(np.asarray(a), S)
    b, _ = sm.apply_variant(S, "B", smooth_sigma_px=1.5)
    np.testing.assert_allclose(np.asarray(b), np.asarray(sm.blur_channels(S, 1.5)), rtol=1e-6)
    has = np.array([True, False])
    c, carry = sm.apply_variant(S, "C", prev, has, temporal_alpha=0.3)
    np.testing.assert_allclose(np.asarray(c[0]), 0.3 * S[0] + 0.7 * prev[0], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(c[1]), S[1], rtol=1e-6)
    assert carry is c
    d, _ = sm.apply_variant(S, "D", prev, has, smooth_sigma_px=1.5, temporal_alpha=0.3)
    np.testing.assert_allclose(
        np.asarray(d[0]), 0.3 * np.asarray(b[0]) + 0.7 * prev[0], rtol=1e-5, atol=1e-7
    )
    e, _ = sm.apply_variant(S, "E", mask_level=0.5)
    e = np.asarray(e)
    assert e.shape == (2, 16, 20, 3)
    mean = S.mean(-1)
    np.testing.assert_allclose(e[..., 0], mean, rtol=1e-6)
    for i in range(2):
        r, c_ = np.unravel_index(np.argmax(mean[i]), mean[i].shape)
        assert e[i, r, c_, 1] == pytest.approx(1.0)
        thr = mean[i].min() + 0.5 * (mean[i].max() - mean[i].min())
        np.testing.assert_array_equal(e[i, ..., 2], (mean[i] > thr).astype(np.float32))
    assert sm.n_map_channels("E", 4) == 3 and sm.n_map_channels("C", 6) == 6
    with pytest.raises(ValueError, match="allowed"):
        sm.apply_variant(S, "Z")
