"""MUSIC direction-of-arrival pseudo-spectrum (paper eqs. for R_{c,f} and P_c(phi)), batched.

Conventions follow ``pyroomacoustics.doa.MUSIC`` (far field, azimuth in the x-y plane):

- covariance ``R_f = mean_t x_{f,t} x_{f,t}^H`` per frequency bin;
- ``eigh`` (ascending); the signal subspace is the last ``num_src`` eigenvectors, the noise subspace
  the others;
- steering ``a_m(phi) = exp(+j 2 pi f (u(phi) . r_m) / c)``, ``u = (cos phi, sin phi)``;
- pseudo-spectrum ``1 / |a^H E_n E_n^H a|`` per bin, optionally divided by its maximum over azimuth
  per bin (``frequency_normalization``), then averaged over the bins.

Implementation: the quadratic form is written over microphone pairs,
``a^H Q a = tr(Q) + 2 sum_{m<n} Re(Q_mn exp(j w (tau_n - tau_m)))`` with ``Q = E_n E_n^H``, so the
steering enters as one precomputed real table ``(n_freq, 2 * n_pairs, n_azimuths)`` and the
per-environment work is one batched real matmul (no complex steering per environment). Microphone
positions are taken relative to their centroid: this changes every ``a`` by a common phase, which
cancels in the quadratic form, and keeps the float32 phases small.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

SPEED_OF_SOUND = 343.0


def default_azimuths(n: int = 360) -> np.ndarray:
    """(n,) the pyroomacoustics default grid: ``linspace(0, 2 pi, n, endpoint=False)``."""
    return np.linspace(0.0, 2 * np.pi, int(n), endpoint=False)


def freq_bins_from_range(freq_range_hz, fs: float, nfft: int) -> np.ndarray:
    """The bins pyroomacoustics' ``locate_sources(freq_range=...)`` uses (rounded, half-open)."""
    f0, f1 = (int(np.round(f / fs * nfft)) for f in freq_range_hz)
    bins = np.arange(f0, f1, dtype=np.int64)
    return bins[(bins >= 0) & (bins < nfft // 2 + 1)]


def pair_steering(mic_xy, fs: float, nfft: int, freq_bins, azimuths, c: float = SPEED_OF_SOUND):
    """Real steering table for the pair form of the MUSIC quadratic form.

    Args:
        mic_xy: (..., n_mics, 2) microphone positions in metres (numpy).
        fs: sampling rate in Hz.
        nfft: FFT length.
        freq_bins: (n_freq,) integer bins.
        azimuths: (n_az,) azimuths in radians.
        c: speed of sound in m/s.

    Returns:
        (..., n_freq, n_az, 2 * n_pairs) float32: ``[cos(w dtau), -sin(w dtau)]`` for pairs m < n
        (azimuth before pairs: the layout the batched matmul wants, so no transpose of this
        constant is left for XLA to fold).
    """
    mic_xy = np.asarray(mic_xy, np.float64)
    rel = mic_xy - mic_xy.mean(axis=-2, keepdims=True)
    az = np.asarray(azimuths, np.float64)
    u = np.stack([np.cos(az), np.sin(az)], axis=0)  # (2, n_az)
    tau = (rel @ u) / c  # (..., M, n_az)
    m_i, n_i = np.triu_indices(mic_xy.shape[-2], k=1)
    dtau = tau[..., n_i, :] - tau[..., m_i, :]  # (..., P, n_az)
    omega = 2 * np.pi * fs * np.asarray(freq_bins, np.float64) / nfft  # (F,)
    ph = omega[:, None, None] * np.swapaxes(dtau, -1, -2)[..., None, :, :]  # (..., F, n_az, P)
    return np.ascontiguousarray(
        np.concatenate([np.cos(ph), -np.sin(ph)], axis=-1).astype(np.float32)
    )


def noise_projector_features(X, freq_bins, num_src: int):
    """Pair features of the noise-subspace projector per bin.

    Args:
        X: (..., n_mics, n_bins_total, n_frames) complex STFT.
        freq_bins: (n_freq,) bins to use (static).
        num_src: signal-subspace dimension (1 <= num_src < n_mics).

    Returns:
        ``(trace, feats)``: (..., n_freq) and (..., n_freq, 2 * n_pairs) float32 with
        ``feats = [Re Q_mn, Im Q_mn]`` for m < n, ``Q = E_n E_n^H``.
    """
    X = jnp.asarray(X)
    m = X.shape[-3]
    bins = np.asarray(freq_bins, np.int64).reshape(-1)
    if bins.size > 1 and np.all(np.diff(bins) == 1):  # a band: a slice, not a gather
        Xf = X[..., int(bins[0]) : int(bins[-1]) + 1, :]
    else:
        Xf = jnp.take(X, jnp.asarray(bins), axis=-2)
    Xf = Xf.astype(jnp.complex64)  # (..., M, F, T)
    R = jnp.einsum("...mft,...nft->...fmn", Xf, jnp.conj(Xf), precision="highest") / X.shape[-1]
    _, v = jnp.linalg.eigh(R)  # ascending
    en = v[..., : m - num_src]
    Q = jnp.einsum("...mk,...nk->...mn", en, jnp.conj(en), precision="highest")
    m_i, n_i = np.triu_indices(m, k=1)
    q = Q[..., m_i, n_i]
    trace = jnp.real(jnp.trace(Q, axis1=-2, axis2=-1))
    return trace, jnp.concatenate([jnp.real(q), jnp.imag(q)], axis=-1)


def spectrum_from_features(trace, feats, steer, frequency_normalization: bool = False):
    """Pseudo-spectrum from projector features and a :func:`pair_steering` table.

    Args:
        trace: (..., F) traces of the noise projectors.
        feats: (..., F, 2P) pair features.
        steer: (F, n_az, 2P) steering table (broadcast against the leading axes of ``feats`` minus
            one, e.g. (n_arrays, F, n_az, 2P) for feats (..., n_arrays, F, 2P)).
        frequency_normalization: divide each bin by its maximum over azimuth before averaging.

    Returns:
        (..., n_az) float32 MUSIC pseudo-spectrum (mean over bins).
    """
    denom = trace[..., None] + 2.0 * jnp.einsum(
        "...fk,...fpk->...fp", feats, jnp.asarray(steer), precision="highest"
    )
    p = 1.0 / jnp.maximum(jnp.abs(denom), 1e-20)
    if frequency_normalization:
        p = p / jnp.max(p, axis=-1, keepdims=True)
    return jnp.mean(p, axis=-2)


def music_spectrum(
    X,
    mic_xy,
    fs: float,
    nfft: int,
    num_src: int,
    freq_bins,
    azimuths,
    c: float = SPEED_OF_SOUND,
    frequency_normalization: bool = False,
):
    """MUSIC pseudo-spectrum, equal to ``pra.doa.MUSIC(...).locate_sources(X, freq_bins=...)``.

    Args:
        X: (..., n_mics, nfft // 2 + 1, n_frames) complex STFT of one array (leading axes batch
            environments), or (..., n_arrays, n_mics, nfft // 2 + 1, n_frames) when ``mic_xy`` is
            (n_arrays, n_mics, 2).
        mic_xy: (n_mics, 2) or (n_arrays, n_mics, 2) microphone x, y positions in metres (numpy,
            static; the steering table is precomputed from it).
        fs: sampling rate in Hz.
        nfft: FFT length.
        num_src: number of sources (signal-subspace dimension), 1 <= num_src < n_mics.
        freq_bins: (n_freq,) integer frequency bins (out-of-range bins are dropped, as in
            pyroomacoustics).
        azimuths: (n_az,) azimuths in radians; sorted here, as pyroomacoustics' grid does, so the
            output is ordered by ascending azimuth.
        c: speed of sound in m/s.
        frequency_normalization: as ``pra.doa.MUSIC(frequency_normalization=...)``.

    Returns:
        (..., n_az) float32 (or (..., n_arrays, n_az)) ``grid.values``.
    """
    mic_xy = np.asarray(mic_xy)
    if mic_xy.ndim not in (2, 3) or mic_xy.shape[-1] != 2:
        raise ValueError(
            f"mic_xy must be (n_mics, 2) or (n_arrays, n_mics, 2), got shape {mic_xy.shape}"
        )
    X = jnp.asarray(X)
    m = mic_xy.shape[-2]
    lead = mic_xy.shape[:-2]
    if X.ndim < 3 + len(lead) or X.shape[-3 - len(lead) : -2] != (*lead, m):
        raise ValueError(
            f"X has shape {X.shape}; expected (..., {', '.join(map(str, (*lead, m)))}, "
            f"{nfft // 2 + 1}, n_frames) to match mic_xy {mic_xy.shape}"
        )
    if X.shape[-2] != nfft // 2 + 1:
        raise ValueError(f"X has {X.shape[-2]} frequency bins; nfft={nfft} needs {nfft // 2 + 1}")
    if not 1 <= int(num_src) < m:
        raise ValueError(f"num_src must be in [1, {m - 1}] for {m} microphones, got {num_src}")
    bins = np.asarray(freq_bins, np.int64).reshape(-1)
    bins = bins[(bins >= 0) & (bins < nfft // 2 + 1)]
    if bins.size == 0:
        raise ValueError("freq_bins selects no valid bin")
    steer = pair_steering(mic_xy, fs, nfft, bins, np.sort(np.asarray(azimuths).reshape(-1)), c)
    trace, feats = noise_projector_features(X, bins, int(num_src))
    return spectrum_from_features(trace, feats, steer, frequency_normalization)
