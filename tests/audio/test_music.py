"""MUSIC tests: pyroomacoustics.doa.MUSIC's grid.values as the oracle."""

import numpy as np
import pytest

from audio import music


def _pra_values(mic_xy, X, num_src, bins, az, fn):
    import pyroomacoustics as pra

    d = pra.doa.MUSIC(mic_xy.T, 16000, 512, num_src=num_src, azimuth=az, frequency_normalization=fn)
    d.locate_sources(X, freq_bins=bins)
    return d.grid.values


@pytest.mark.parametrize("frequency_normalization", [False, True])
def test_music_matches_pyroomacoustics(rng, frequency_normalization):
    import pyroomacoustics as pra

    for trial in range(3):
        m = [8, 6, 4][trial]
        num_src = [3, 1, 2][trial]
        mic_xy = rng.uniform(-0.05, 0.05, (m, 2)) + rng.uniform(-5, 5, 2)
        x = rng.standard_normal((m, 3000))
        X = np.transpose(pra.transform.stft.analysis(x.T, 512, 256), (2, 1, 0))
        az = np.sort(rng.uniform(0, 2 * np.pi, 90))
        bins = np.sort(rng.choice(np.arange(5, 250), 40, replace=False))
        ref = _pra_values(mic_xy, X, num_src, bins, az, frequency_normalization)
        got = np.asarray(
            music.music_spectrum(
                X.astype(np.complex64),
                mic_xy,
                16000,
                512,
                num_src,
                bins,
                az,
                frequency_normalization=frequency_normalization,
            )
        )
        np.testing.assert_allclose(got, ref, rtol=1e-4)


def test_music_batched_over_arrays_and_environments(rng):
    import pyroomacoustics as pra

    n_env, n_arr, m = 2, 3, 8
    mic_xy = rng.uniform(-0.04, 0.04, (n_arr, m, 2)) + rng.uniform(0, 5, (n_arr, 1, 2))
    x = rng.standard_normal((n_env, n_arr, m, 2000))
    X = np.stack(
        [
            np.stack(
                [
                    np.transpose(pra.transform.stft.analysis(x[e, a].T, 512, 256), (2, 1, 0))
                    for a in range(n_arr)
                ]
            )
            for e in range(n_env)
        ]
    )
    az = music.default_azimuths(72)
    bins = music.freq_bins_from_range((500.0, 4000.0), 16000, 512)
    got = np.asarray(music.music_spectrum(X.astype(np.complex64), mic_xy, 16000, 512, 3, bins, az))
    assert got.shape == (n_env, n_arr, 72)
    for e in range(n_env):
        for a in range(n_arr):
            ref = _pra_values(mic_xy[a], X[e, a], 3, bins, az, False)
            np.testing.assert_allclose(got[e, a], ref, rtol=1e-4)


def test_music_bad_input():
    X = np.zeros((8, 257, 10), np.complex64)
    xy = np.zeros((8, 2))
    az = music.default_azimuths(36)
    with pytest.raises(ValueError, match="num_src"):
        music.music_spectrum(X, xy, 16000, 512, 8, [10, 11], az)
    with pytest.raises(ValueError, match="expected"):
        music.music_spectrum(X[:7], xy, 16000, 512, 3, [10, 11], az)
    with pytest.raises(ValueError, match="frequency bins"):
        music.music_spectrum(X[:, :200], xy, 16000, 512, 3, [10, 11], az)


def _plane_waves(rng, mic_xy, azimuths_rad, n_frames=63):
    """Noise-free STFT of incoherent far-field plane waves: X_m = sum_s a_m(phi_s) S_s (exact)."""
    rel = mic_xy - mic_xy.mean(axis=0)
    w = 2 * np.pi * 16000 * np.arange(257) / 512
    X = np.zeros((len(mic_xy), 257, n_frames), complex)
    for phi in azimuths_rad:
        a = np.exp(1j * w[None, :] * (rel @ [np.cos(phi), np.sin(phi)])[:, None] / 343.0)
        S = rng.standard_normal((257, n_frames)) + 1j * rng.standard_normal((257, n_frames))
        X += a[:, :, None] * S[None]
    return X


@pytest.mark.parametrize("frequency_normalization", [False, True])
def test_music_matches_pyroomacoustics_on_noise_free_plane_waves(rng, frequency_normalization):
    """Coherent noise-free sources (sharp peaks up to ~1e5) keep 1e-4 parity in float32."""
    ang = np.arange(8) * 2 * np.pi / 8
    mic_xy = 0.035 * np.stack([np.cos(ang), np.sin(ang)], -1) + np.array([5.3, 5.0])
    az = music.default_azimuths(360)
    bins = music.freq_bins_from_range((1000.0, 6000.0), 16000, 512)
    # At least 0.3 degrees off the 1-degree grid: peaks 1e3-1e5 times the median. On the grid the
    # peak is 1 / rounding in any precision; within 0.1 degree float32 eigenvectors limit parity.
    cases = [[37.3], [120.4], [40.3, 166.3], [40.3, 166.3, 252.6]]
    peaks = []
    for deg in cases:
        X = _plane_waves(rng, mic_xy, np.deg2rad(deg))
        k = len(deg)
        ref = _pra_values(mic_xy, X, k, bins, az, frequency_normalization)
        got = np.asarray(
            music.music_spectrum(
                X.astype(np.complex64),
                mic_xy,
                16000,
                512,
                k,
                bins,
                az,
                frequency_normalization=frequency_normalization,
            )
        )
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, ref, rtol=1e-4)
        peaks.append(ref.max() / np.median(ref))
    assert max(peaks) > 1e3  # the sharp-peak regime the pair form fails in


def test_music_pair_form_matches_on_noisy_input(rng):
    """The cheaper pair form keeps parity where the covariance is well conditioned."""
    import pyroomacoustics as pra

    mic_xy = rng.uniform(-0.05, 0.05, (8, 2))
    x = rng.standard_normal((8, 3000))
    X = np.transpose(pra.transform.stft.analysis(x.T, 512, 256), (2, 1, 0))
    az = music.default_azimuths(90)
    bins = np.arange(20, 120)
    ref = _pra_values(mic_xy, X, 3, bins, az, False)
    got = music.music_spectrum(X.astype(np.complex64), mic_xy, 16000, 512, 3, bins, az, form="pair")
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-4)
    with pytest.raises(ValueError, match="form"):
        music.music_spectrum(X, mic_xy, 16000, 512, 3, bins, az, form="quad")


@pytest.mark.parametrize("eig", ["jacobi", "subspace_iter"])
def test_music_eig_options_keep_parity_when_num_src_matches(rng, eig):
    """The faster noise-subspace solvers keep 1e-4 parity when num_src is the number of sources
    (also at the sharp noise-free peaks); Jacobi also on pure noise, where its eigenvectors are
    those of eigh."""
    import pyroomacoustics as pra

    ang = np.arange(8) * 2 * np.pi / 8
    mic_xy = 0.035 * np.stack([np.cos(ang), np.sin(ang)], -1) + np.array([5.3, 5.0])
    az = music.default_azimuths(360)
    bins = music.freq_bins_from_range((1000.0, 6000.0), 16000, 512)
    for deg in ([120.4], [40.3, 166.3]):
        X = _plane_waves(rng, mic_xy, np.deg2rad(deg))
        ref = _pra_values(mic_xy, X, len(deg), bins, az, False)
        got = music.music_spectrum(
            X.astype(np.complex64), mic_xy, 16000, 512, len(deg), bins, az, eig=eig
        )
        np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-4)
    if eig == "jacobi":
        x = rng.standard_normal((8, 3000))
        X = np.transpose(pra.transform.stft.analysis(x.T, 512, 256), (2, 1, 0))
        ref = _pra_values(mic_xy, X, 3, bins, az, False)
        got = music.music_spectrum(X.astype(np.complex64), mic_xy, 16000, 512, 3, bins, az, eig=eig)
        np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-4)


def test_noise_basis_options_are_orthonormal_and_finite(rng):
    """Every solver returns orthonormal columns, also for a zero and a rank-one covariance and for
    an odd number of microphones (Jacobi pads)."""
    a = np.exp(1j * np.arange(7) * 0.7)[:, None]
    x = rng.standard_normal((4, 7, 30)) + 1j * rng.standard_normal((4, 7, 30))
    R = np.concatenate([np.zeros((1, 7, 7)), (a @ a.conj().T)[None], x @ x.conj().swapaxes(1, 2)])
    R = R.astype(np.complex64)
    ref = np.linalg.eigh(R.astype(np.complex128)[3:])[1][..., :5]
    for eig in music.EIG_METHODS:
        E = np.asarray(music.noise_basis(R, 2, eig))
        assert E.shape == (6, 7, 5) and np.all(np.isfinite(E)), eig
        gram = E.conj().swapaxes(-1, -2) @ E
        np.testing.assert_allclose(gram, np.broadcast_to(np.eye(5), gram.shape), atol=1e-5)
        # Same subspace as float64 eigh where the eigenvalues are separated (random R).
        if eig != "subspace_iter":  # (its start vectors converge slowly for noise-only R)
            proj = E[3:] @ E[3:].conj().swapaxes(-1, -2)
            np.testing.assert_allclose(proj, ref @ ref.conj().swapaxes(-1, -2), atol=1e-4)
    with pytest.raises(ValueError, match="allowed.*eigh.*subspace_iter.*jacobi"):
        music.noise_basis(R, 2, "qr")
    with pytest.raises(ValueError, match="eigensolver"):
        music.music_spectrum(
            np.zeros((8, 257, 4), np.complex64),
            np.zeros((8, 2)),
            16000,
            512,
            3,
            [10],
            music.default_azimuths(36),
            eig="lapack",
        )
