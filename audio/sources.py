"""Source signals: the paper's sound A (a bird call) and sound B (a buzzer), and user recordings.

The paper plays recordings we do not have, so both sounds are synthesized deterministically from a
seed (same seed, same samples, on every platform: numpy's PCG64 drives all randomness):

* sound A: calls of 3 to 6 short frequency sweeps (60-140 ms, between 2 and 6 kHz, up or down,
  with a weaker second harmonic where it stays below 0.45 fs) under smooth envelopes, separated
  by short gaps, then a pause;
* sound B: a band-limited square-like tone (odd and some even harmonics of a 300-500 Hz
  fundamental, up to 7 kHz) switched on and off with short ramps.

Each is one loop period long, starts and ends in silence so the loop has no click, and has a peak
of 0.5. `loop_block` reads a looped signal at any (traced) sample offset, so a stream never runs
out. ``SOUNDS`` maps names to the synthesizers.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from s2a2_jax.vocab import check_choice

PEAK = 0.5


def _normalize(x: np.ndarray) -> np.ndarray:
    peak = np.max(np.abs(x))
    return (x * (PEAK / peak) if peak > 0 else x).astype(np.float32)


def _check_common(fs, duration_s):
    if isinstance(fs, bool) or not isinstance(fs, (int, np.integer)) or fs < 8000:
        raise ValueError(f"fs must be an integer sampling rate >= 8000 Hz, got {fs!r}")
    if not (np.isfinite(duration_s) and 0.5 <= float(duration_s) <= 60.0):
        raise ValueError(f"duration_s must be in [0.5, 60] s, got {duration_s!r}")


def sound_a(seed: int = 0, fs: int = 16000, duration_s: float = 2.0) -> np.ndarray:
    """Sound A, bird-call-like chirps, one loop period.

    Args:
        seed: integer seed; the result depends only on (seed, fs, duration_s).
        fs: sampling rate in Hz (>= 8000; sweeps are capped below 0.45 fs).
        duration_s: loop period in seconds.

    Returns:
        (round(duration_s * fs),) float32 samples with peak 0.5.
    """
    _check_common(fs, duration_s)
    rng = np.random.default_rng([int(seed), 0xA])
    n = int(round(duration_s * fs))
    out = np.zeros(n, np.float64)
    f_cap = 0.45 * fs
    t_s = 0.05  # leading silence (s)
    while t_s + 0.25 < duration_s:
        for _ in range(int(rng.integers(3, 7))):
            dur = rng.uniform(0.06, 0.14)
            if t_s + dur + 0.05 > duration_s:
                break
            f0, f1 = np.minimum(rng.uniform(2000.0, 6000.0, 2), f_cap / 2)
            m = int(dur * fs)
            tt = np.arange(m) / fs
            # linear sweep from f0 to f1: phase = 2 pi (f0 t + (f1 - f0) t^2 / (2 dur))
            phase = 2 * np.pi * (f0 * tt + (f1 - f0) * tt**2 / (2 * dur))
            env = np.sin(np.pi * np.arange(m) / m) ** 2 * np.exp(-tt / (0.6 * dur))
            # a weaker second harmonic where it stays below the band edge (no aliasing)
            h2 = 0.3 if 2 * max(f0, f1) < f_cap else 0.0
            chirp = np.sin(phase) + h2 * np.sin(2 * phase + rng.uniform(0, 2 * np.pi))
            a = int(t_s * fs)
            out[a : a + m] += rng.uniform(0.6, 1.0) * env * chirp
            t_s += dur + rng.uniform(0.03, 0.08)
        t_s += rng.uniform(0.2, 0.4)  # pause between calls
    return _normalize(out)


def sound_b(seed: int = 0, fs: int = 16000, duration_s: float = 2.0) -> np.ndarray:
    """Sound B, a gated buzzer tone rich in harmonics, one loop period.

    Args:
        seed: integer seed; picks the fundamental (300-500 Hz), harmonic weights and gating.
        fs: sampling rate in Hz (>= 8000).
        duration_s: loop period in seconds.

    Returns:
        (round(duration_s * fs),) float32 samples with peak 0.5.
    """
    _check_common(fs, duration_s)
    rng = np.random.default_rng([int(seed), 0xB])
    n = int(round(duration_s * fs))
    f0 = rng.uniform(300.0, 500.0)
    t = np.arange(n) / fs
    tone = np.zeros(n)
    f_max = min(7000.0, 0.45 * fs)
    for h in range(1, int(f_max // f0) + 1):
        w = 1.0 / h if h % 2 == 1 else rng.uniform(0.0, 0.3) / h
        tone += w * np.sin(2 * np.pi * h * f0 * t + rng.uniform(0, 2 * np.pi))
    on_s, off_s = rng.uniform(0.15, 0.3), rng.uniform(0.08, 0.15)
    ramp = int(0.005 * fs)
    gate = np.zeros(n)
    start = int(0.02 * fs)
    while start + int(on_s * fs) + int(0.02 * fs) < n:
        m = int(on_s * fs)
        g = np.ones(m)
        g[:ramp] = np.linspace(0, 1, ramp)
        g[-ramp:] = np.linspace(1, 0, ramp)
        gate[start : start + m] = g
        start += m + int(off_s * fs)
    return _normalize(tone * gate)


#: Sound registry: name -> synthesizer ``(seed, fs, duration_s) -> (n,) float32``.
SOUNDS = {"A": sound_a, "B": sound_b, "bird": sound_a, "buzzer": sound_b}


def make_sound(name: str, seed: int = 0, fs: int = 16000, duration_s: float = 2.0) -> np.ndarray:
    """Synthesize a registered sound by name (see ``SOUNDS``)."""
    return SOUNDS[check_choice("sound", name, SOUNDS)](seed=seed, fs=fs, duration_s=duration_s)


def loop_block(signal, start, length: int):
    """``length`` samples of ``signal`` looped forever, from sample ``start`` on.

    Args:
        signal: (n,) one loop period.
        start: () int sample offset (may be traced, any non-negative value; wraps around).
        length: static number of samples (e.g. the hop, 1600).

    Returns:
        (length,) float32. Jittable and vmappable over ``start``.
    """
    if np.ndim(signal) != 1 or np.shape(signal)[0] < 1:
        raise ValueError(f"signal must be a non-empty 1-D array, got shape {np.shape(signal)}")
    if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 1:
        raise ValueError(f"length must be a positive integer, got {length!r}")
    n = np.shape(signal)[0]
    idx = (jnp.asarray(start, jnp.int32) % n + jnp.arange(length, dtype=jnp.int32)) % n
    return jnp.asarray(signal, jnp.float32)[idx]


def load_wav(path, fs: int = 16000) -> np.ndarray:
    """A user's recording as a mono float32 signal at ``fs``.

    Integer PCM is scaled to [-1, 1); several channels are averaged; the signal is resampled
    with ``scipy.signal.resample_poly`` when the file's rate differs.

    Args:
        path: a .wav file.
        fs: target sampling rate in Hz.

    Returns:
        (n,) float32.

    Raises:
        FileNotFoundError: the file does not exist (the message names it).
        ValueError: the file is unreadable, not a WAV, empty or not finite (the message names it),
            or ``fs`` is not a positive integer.
    """
    from math import gcd

    import scipy.io.wavfile
    import scipy.signal

    if isinstance(fs, bool) or not isinstance(fs, (int, np.integer)) or fs <= 0:
        raise ValueError(f"fs must be a positive integer sampling rate in Hz, got {fs!r}")
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"WAV file not found: {path!r}")
    try:
        rate, data = scipy.io.wavfile.read(path)
    except Exception as e:  # scipy raises ValueError, EOFError, ... on bad files
        raise ValueError(f"cannot read WAV file {path!r}: {type(e).__name__}: {e}") from e
    data = np.asarray(data)
    if data.size == 0:
        raise ValueError(f"WAV file {path!r} holds no samples")
    if np.issubdtype(data.dtype, np.integer):
        if data.dtype == np.uint8:
            x = (data.astype(np.float64) - 128.0) / 128.0
        else:
            x = data.astype(np.float64) / float(-np.iinfo(data.dtype).min)
    else:
        x = data.astype(np.float64)
    if x.ndim == 2:
        x = x.mean(axis=1)
    if not np.all(np.isfinite(x)):
        raise ValueError(f"WAV file {path!r} holds non-finite samples")
    if int(rate) != int(fs):
        g = gcd(int(rate), int(fs))
        x = scipy.signal.resample_poly(x, int(fs) // g, int(rate) // g)
    return x.astype(np.float32)
