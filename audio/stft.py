"""Short-time Fourier transform and its inverse, batched over leading axes.

Framing convention (the one of ``pyroomacoustics.transform.stft.analysis`` in its default
streaming mode): the signal is preceded by ``nfft - hop`` zeros and followed by enough zeros to fill
the last frame; frame ``k`` holds samples ``[k * hop - (nfft - hop), (k + 1) * hop)``; there are
``ceil(n_samples / hop)`` frames. With ``window=None`` (rectangular) or any explicit window array,
:func:`stft` equals ``pra.transform.stft.analysis(x.T, nfft, hop, win=window)`` transposed to
``(..., n_freq, n_frames)``.

The windowed mode (``window="hann"``, a periodic Hann window) pairs with :func:`istft`, a
least-squares overlap-add whose synthesis weights divide by the summed squared analysis window, so
``istft(stft(x)) == x`` exactly (to float rounding) for every sample of ``x``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

#: Paper, audio parameter table: FFT length 512 and 50 % overlap at 16 kHz.
DEFAULT_NFFT = 512
DEFAULT_HOP = 256


def hann(nfft: int) -> np.ndarray:
    """(nfft,) periodic Hann window (sums to a constant at 50 % overlap)."""
    n = np.arange(nfft)
    return (0.5 - 0.5 * np.cos(2 * np.pi * n / nfft)).astype(np.float32)


def n_frames(n_samples: int, hop: int = DEFAULT_HOP) -> int:
    """Number of STFT frames for ``n_samples`` samples: ``ceil(n_samples / hop)``."""
    return math.ceil(int(n_samples) / int(hop))


def _check(nfft: int, hop: int) -> None:
    if nfft < 2 or nfft % 2:
        raise ValueError(f"nfft must be an even integer >= 2, got {nfft}")
    if hop < 1 or nfft % hop:
        raise ValueError(f"hop must divide nfft={nfft}, got hop={hop}")


def _window(window, nfft: int):
    if window is None:
        return None
    if isinstance(window, str):
        if window != "hann":
            raise ValueError(f"unknown window {window!r}; allowed: 'hann', None or an array")
        return hann(nfft)
    w = np.asarray(window, dtype=np.float32)
    if w.shape != (nfft,):
        raise ValueError(f"window has shape {w.shape}; expected ({nfft},)")
    return w


def frames(x, nfft: int = DEFAULT_NFFT, hop: int = DEFAULT_HOP):
    """Cuts ``x`` (..., n_samples) into (..., n_frames, nfft) overlapping frames (no window)."""
    _check(nfft, hop)
    x = jnp.asarray(x)
    n = x.shape[-1]
    t = n_frames(n, hop)
    front = nfft - hop
    total = (t - 1) * hop + nfft
    pad = [(0, 0)] * (x.ndim - 1) + [(front, total - front - n)]
    # One gather with a constant index table (faster on CPU than concatenating shifted slices).
    idx = np.arange(t)[:, None] * hop + np.arange(nfft)[None, :]
    return jnp.pad(x, pad)[..., idx]


def stft(x, nfft: int = DEFAULT_NFFT, hop: int = DEFAULT_HOP, window="hann"):
    """STFT of real signals.

    Args:
        x: (..., n_samples) real signal.
        nfft: frame and FFT length (even).
        hop: frame shift; must divide ``nfft`` (256 = 50 % overlap for nfft 512).
        window: ``"hann"`` (periodic Hann, pairs with :func:`istft`), ``None`` (rectangular, the
            pyroomacoustics default) or an (nfft,) array.

    Returns:
        (..., nfft // 2 + 1, n_frames) complex64, ``n_frames = ceil(n_samples / hop)``.
    """
    w = _window(window, nfft)
    fr = frames(jnp.asarray(x, jnp.float32), nfft, hop)
    if w is not None:
        fr = fr * w
    return jnp.swapaxes(jnp.fft.rfft(fr, axis=-1), -1, -2).astype(jnp.complex64)


def _ola_envelope(t: int, nfft: int, hop: int, w: np.ndarray) -> np.ndarray:
    """(t * hop + nfft - hop,) sum over frames of the squared window (numpy, static)."""
    env = np.zeros((t - 1) * hop + nfft, np.float64)
    for k in range(t):
        env[k * hop : k * hop + nfft] += w.astype(np.float64) ** 2
    return env


def istft(X, n_samples: int, nfft: int = DEFAULT_NFFT, hop: int = DEFAULT_HOP, window="hann"):
    """Least-squares inverse of :func:`stft` (same framing and window).

    Args:
        X: (..., nfft // 2 + 1, n_frames) complex spectrum.
        n_samples: length of the signal to return (``n_frames == ceil(n_samples / hop)``).
        nfft, hop, window: as given to :func:`stft`.

    Returns:
        (..., n_samples) float32 signal. For a spectrum that came from :func:`stft`, the input.
    """
    _check(nfft, hop)
    w = _window(window, nfft)
    if w is None:
        w = np.ones(nfft, np.float32)
    X = jnp.asarray(X)
    if X.shape[-2] != nfft // 2 + 1:
        raise ValueError(f"X has {X.shape[-2]} frequency bins; expected {nfft // 2 + 1}")
    t = X.shape[-1]
    if n_frames(n_samples, hop) != t:
        raise ValueError(
            f"X has {t} frames but n_samples={n_samples} needs {n_frames(n_samples, hop)}"
        )
    fr = jnp.fft.irfft(jnp.swapaxes(X, -1, -2), n=nfft, axis=-1).astype(jnp.float32) * w
    r = nfft // hop
    parts = fr.reshape(*fr.shape[:-1], r, hop)  # (..., t, r, hop)
    out = jnp.zeros((*fr.shape[:-2], t + r - 1, hop), jnp.float32)
    for j in range(r):
        out = out.at[..., j : j + t, :].add(parts[..., j, :])
    out = out.reshape(*out.shape[:-2], (t + r - 1) * hop)
    env = _ola_envelope(t, nfft, hop, w)
    inv = np.where(env > 1e-8, 1.0 / np.maximum(env, 1e-8), 0.0).astype(np.float32)
    front = nfft - hop
    return (out * inv)[..., front : front + n_samples]
