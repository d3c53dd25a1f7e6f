"""STFT tests: pyroomacoustics' analysis as the oracle, exact inverse of the windowed mode."""

import numpy as np
import pytest

from audio import stft


@pytest.mark.parametrize("n_samples", [16000, 3000, 1000])
@pytest.mark.parametrize("window", [None, "array"])
def test_stft_matches_pyroomacoustics(rng, n_samples, window):
    import pyroomacoustics as pra

    x = rng.standard_normal((3, n_samples))
    win = None if window is None else rng.uniform(0.2, 1.0, 512)
    ref = pra.transform.stft.analysis(x.T, 512, 256, win=win)  # (frames, freq, ch)
    got = np.asarray(stft.stft(x.astype(np.float32), 512, 256, window=win))
    assert got.shape == (3, 257, stft.n_frames(n_samples, 256))
    ref = np.transpose(ref, (2, 1, 0))
    np.testing.assert_allclose(got, ref, atol=2e-5 * np.abs(ref).max())


@pytest.mark.parametrize(
    ("nfft", "hop", "n"), [(512, 256, 16000), (512, 256, 777), (256, 64, 2000)]
)
def test_istft_inverts_windowed_stft(rng, nfft, hop, n):
    x = rng.standard_normal((2, 3, n)).astype(np.float32)
    X = stft.stft(x, nfft, hop, "hann")
    y = np.asarray(stft.istft(X, n, nfft, hop, "hann"))
    np.testing.assert_allclose(y, x, atol=1e-4)


def test_stft_bad_input():
    with pytest.raises(ValueError, match="hop must divide"):
        stft.stft(np.zeros(1000, np.float32), 512, 200)
    with pytest.raises(ValueError, match="unknown window"):
        stft.stft(np.zeros(1000, np.float32), 512, 256, window="hamming")
    X = stft.stft(np.zeros(1000, np.float32))
    with pytest.raises(ValueError, match="frames"):
        stft.istft(X, 5000)
