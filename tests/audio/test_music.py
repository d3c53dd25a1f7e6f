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
