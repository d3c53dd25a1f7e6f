"""audio.sources: deterministic synthetic sounds, looping, WAV loading (scipy as the oracle)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.io.wavfile
import scipy.signal

from audio import sources as S

FS = 16000


def band_fraction(x, lo_hz, hi_hz, fs=FS):
    f, p = scipy.signal.welch(x, fs=fs, nperseg=1024)
    return p[(f >= lo_hz) & (f <= hi_hz)].sum() / p.sum()


def active_fraction(x, fs=FS, frame_s=0.01):
    n = int(frame_s * fs)
    frames = x[: len(x) // n * n].reshape(-1, n)
    rms = np.sqrt(np.mean(frames**2, axis=1))
    return np.mean(rms > 0.01 * rms.max())


@pytest.mark.parametrize("name", ["A", "B"])
def test_deterministic_from_seed(name):
    a, b, c = S.make_sound(name, 0), S.make_sound(name, 0), S.make_sound(name, 1)
    assert a.dtype == np.float32 and a.shape == (2 * FS,)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    np.testing.assert_allclose(np.max(np.abs(a)), S.PEAK, rtol=1e-6)
    # Silence at both ends, so the loop has no click.
    assert np.max(np.abs(a[:100])) < 1e-3 and np.max(np.abs(a[-100:])) < 1e-3


def test_sound_a_is_chirpy_in_a_few_khz():
    for seed in range(3):
        x = S.sound_a(seed)
        assert band_fraction(x, 1800, 6500) > 0.9
        assert 0.1 < active_fraction(x) < 0.8  # separate calls with gaps
        # A sweep: the dominant frequency changes within a call.
        f, t, z = scipy.signal.stft(x, fs=FS, nperseg=256)
        mag = np.abs(z)
        loud = mag.max(0) > 0.3 * mag.max()
        peaks = f[np.argmax(mag, 0)][loud]
        assert np.ptp(peaks) > 500


def test_sound_b_is_gated_and_harmonic():
    for seed in range(3):
        x = S.sound_b(seed)
        f, p = scipy.signal.welch(x, fs=FS, nperseg=4096)
        f0 = f[np.argmax(p)]
        assert 290 <= f0 <= 510
        assert band_fraction(x, 3 * f0 - 50, 7000) > 0.05  # rich in harmonics
        assert 0.4 < active_fraction(x) < 0.9  # switched on and off


def test_loop_block_wraps_and_vmaps():
    x = jnp.arange(10, dtype=jnp.float32)
    np.testing.assert_array_equal(S.loop_block(x, 8, 5), [8, 9, 0, 1, 2])
    np.testing.assert_array_equal(S.loop_block(x, 23, 3), [3, 4, 5])
    out = jax.jit(jax.vmap(lambda s: S.loop_block(x, s, 4)))(jnp.array([0, 9]))
    np.testing.assert_array_equal(out, [[0, 1, 2, 3], [9, 0, 1, 2]])
    with pytest.raises(ValueError, match="1-D"):
        S.loop_block(jnp.zeros((2, 3)), 0, 4)


def test_unknown_sound_suggests_name():
    with pytest.raises(ValueError, match="did you mean 'bird'"):
        S.make_sound("brid")


def test_load_wav_resamples_and_mixes_down(tmp_path):
    rng = np.random.default_rng(0)
    stereo = (rng.uniform(-0.5, 0.5, (800, 2)) * 32768).astype(np.int16)
    path = tmp_path / "rec.wav"
    scipy.io.wavfile.write(path, 8000, stereo)
    x = S.load_wav(path, FS)
    mono = stereo.astype(np.float64).mean(1) / 32768.0
    np.testing.assert_allclose(x, scipy.signal.resample_poly(mono, 2, 1), atol=1e-6)
    assert x.dtype == np.float32 and x.shape == (1600,)
    # Same rate: no resampling, float data kept.
    scipy.io.wavfile.write(tmp_path / "f.wav", FS, mono.astype(np.float32))
    np.testing.assert_allclose(S.load_wav(tmp_path / "f.wav", FS), mono, atol=1e-7)


def test_load_wav_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.wav"):
        S.load_wav(tmp_path / "nope.wav", FS)
    empty = tmp_path / "empty.wav"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.wav"):
        S.load_wav(empty, FS)
    junk = tmp_path / "junk.wav"
    junk.write_bytes(b"this is not a wav file at all" * 10)
    with pytest.raises(ValueError, match="junk.wav"):
        S.load_wav(junk, FS)
    silent = tmp_path / "nosamples.wav"
    scipy.io.wavfile.write(silent, FS, np.zeros(0, np.int16))
    with pytest.raises(ValueError, match="nosamples.wav.*no samples"):
        S.load_wav(silent, FS)
