"""MUSIC direction-of-arrival pseudo-spectrum (paper eqs. for R_{c,f} and P_c(phi)), batched.

Conventions follow ``pyroomacoustics.doa.MUSIC`` (far field, azimuth in the x-y plane):

- covariance ``R_f = mean_t x_{f,t} x_{f,t}^H`` per frequency bin;
- ``eigh`` (ascending); the signal subspace is the last ``num_src`` eigenvectors, the noise subspace
  ``E_n`` the others;
- steering ``a_m(phi) = exp(+j 2 pi f (u(phi) . r_m) / c)``, ``u = (cos phi, sin phi)``;
- pseudo-spectrum ``1 / |a^H E_n E_n^H a|`` per bin, optionally divided by its maximum over azimuth
  per bin (``frequency_normalization``), then averaged over the bins.

Two evaluations of the denominator (``form``):

- ``"subspace"`` (default): ``||E_n^H a||^2 = sum_k |e_k^H a|^2``. Near a source ``a`` lies almost
  in the signal subspace and every ``e_k^H a`` is small; computing them first keeps the float32
  rounding relative to the small result, so the spectrum keeps 1e-4 relative parity with the
  float64 reference even for noise-free plane waves whose peaks reach 1e5.
- ``"pair"``: the quadratic form over microphone pairs,
  ``a^H Q a = tr(Q) + 2 sum_{m<n} Re(Q_mn exp(j w (tau_n - tau_m)))`` with ``Q = E_n E_n^H``: one
  batched real matmul against a precomputed table, cheaper, but it sums O(1) terms to a small
  result, so its relative error grows as ``eps / (a^H Q a)`` (about 1e-2 at sharp noise-free
  peaks; fine for noisy rooms).

The eigenvectors come from ``jnp.linalg.eigh`` (LAPACK on the CPU, cuSOLVER on a GPU); they are
accurate to float32 rounding. Inside a degenerate eigenspace (``num_src`` above the number of
sources of a noise-free scene) MUSIC is ill-posed and no two solvers agree.

Microphone positions are taken relative to their centroid: this changes every ``a`` by a common
phase, which cancels, and keeps the float32 phases small. Complex128 input (``jax_enable_x64``) is
computed in float64 throughout.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

SPEED_OF_SOUND = 343.0
FORMS = ("subspace", "pair")


def default_azimuths(n: int = 360) -> np.ndarray:
    """(n,) the pyroomacoustics default grid: ``linspace(0, 2 pi, n, endpoint=False)``."""
    return np.linspace(0.0, 2 * np.pi, int(n), endpoint=False)


def freq_bins_from_range(freq_range_hz, fs: float, nfft: int) -> np.ndarray:
    """The bins pyroomacoustics' ``locate_sources(freq_range=...)`` uses (rounded, half-open)."""
    f0, f1 = (int(np.round(f / fs * nfft)) for f in freq_range_hz)
    bins = np.arange(f0, f1, dtype=np.int64)
    return bins[(bins >= 0) & (bins < nfft // 2 + 1)]


def _phases(mic_xy, fs, nfft, freq_bins, azimuths, c):
    """(..., F, n_az, M) float64 phases ``w (u . r_m) / c`` about the centroid."""
    mic_xy = np.asarray(mic_xy, np.float64)
    rel = mic_xy - mic_xy.mean(axis=-2, keepdims=True)
    az = np.asarray(azimuths, np.float64)
    u = np.stack([np.cos(az), np.sin(az)], axis=0)  # (2, n_az)
    tau = np.swapaxes(rel @ u, -1, -2) / c  # (..., n_az, M)
    omega = 2 * np.pi * fs * np.asarray(freq_bins, np.float64) / nfft  # (F,)
    return omega[:, None, None] * tau[..., None, :, :]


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
    ph = _phases(mic_xy, fs, nfft, freq_bins, azimuths, c)  # (..., F, n_az, M)
    m_i, n_i = np.triu_indices(ph.shape[-1], k=1)
    dph = ph[..., n_i] - ph[..., m_i]
    return np.ascontiguousarray(
        np.concatenate([np.cos(dph), -np.sin(dph)], axis=-1).astype(np.float32)
    )


def subspace_steering(
    mic_xy, fs: float, nfft: int, freq_bins, azimuths, c: float = SPEED_OF_SOUND, dtype=np.float32
):
    """Steering vectors for the subspace form, real and imaginary parts stacked over microphones.

    Args:
        mic_xy, fs, nfft, freq_bins, azimuths, c: as :func:`pair_steering`.
        dtype: float32, or float64 for complex128 input.

    Returns:
        (..., n_freq, 2 * n_mics, n_az): ``[cos; sin]`` of ``w (u . r_m) / c``, ``a = cos + j sin``.
    """
    ph = np.swapaxes(_phases(mic_xy, fs, nfft, freq_bins, azimuths, c), -1, -2)
    return np.ascontiguousarray(np.concatenate([np.cos(ph), np.sin(ph)], axis=-2).astype(dtype))


def covariances(X, freq_bins):
    """Spatial covariances ``R_f = mean_t x_{f,t} x_{f,t}^H``.

    Args:
        X: (..., n_mics, n_bins_total, n_frames) complex STFT.
        freq_bins: (n_freq,) bins to use (static).

    Returns:
        (..., n_freq, n_mics, n_mics) complex64 (complex128 for complex128 input).
    """
    X = jnp.asarray(X)
    cdt = jnp.complex128 if X.dtype == jnp.complex128 else jnp.complex64
    bins = np.asarray(freq_bins, np.int64).reshape(-1)
    if bins.size > 1 and np.all(np.diff(bins) == 1):  # a band: a slice, not a gather
        Xf = X[..., int(bins[0]) : int(bins[-1]) + 1, :]
    else:
        Xf = jnp.take(X, jnp.asarray(bins), axis=-2)
    Xf = Xf.astype(cdt)  # (..., M, F, T)
    return jnp.einsum("...mft,...nft->...fmn", Xf, jnp.conj(Xf), precision="highest") / X.shape[-1]


def noise_subspace(X, freq_bins, num_src: int):
    """Noise-subspace eigenvectors of the spatial covariances.

    Args:
        X: (..., n_mics, n_bins_total, n_frames) complex STFT.
        freq_bins: (n_freq,) bins to use (static).
        num_src: signal-subspace dimension (1 <= num_src < n_mics).

    Returns:
        (..., n_freq, n_mics, n_mics - num_src) complex: the eigenvectors of the smallest
        eigenvalues, ascending.
    """
    R = covariances(X, freq_bins)
    _, v = jnp.linalg.eigh(R)  # ascending
    return v[..., : R.shape[-1] - num_src]


def spectrum_subspace(En, steer, frequency_normalization: bool = False):
    """Pseudo-spectrum ``mean_f 1 / ||E_n^H a||^2`` from noise vectors and a steering table.

    ``E_n^H a`` is one real batched matmul, ``[[Er^T, Ei^T], [-Ei^T, Er^T]] [a_r; a_i]``.

    Args:
        En: (..., F, M, K) noise-subspace vectors (:func:`noise_subspace`).
        steer: (F, 2M, n_az) from :func:`subspace_steering`, broadcast against the leading axes
            of ``En`` minus two (e.g. (n_arrays, F, 2M, n_az) for En (..., n_arrays, F, M, K)).
        frequency_normalization: divide each bin by its maximum over azimuth before averaging.

    Returns:
        (..., n_az) MUSIC pseudo-spectrum (mean over bins).
    """
    steer = jnp.asarray(steer)
    er = jnp.swapaxes(jnp.real(En), -1, -2).astype(steer.dtype)  # (..., F, K, M)
    ei = jnp.swapaxes(jnp.imag(En), -1, -2).astype(steer.dtype)
    lhs = jnp.concatenate(
        [jnp.concatenate([er, ei], axis=-1), jnp.concatenate([-ei, er], axis=-1)], axis=-2
    )  # (..., F, 2K, 2M)
    y = jnp.einsum("...fkm,...fma->...fka", lhs, steer, precision="highest")
    p = 1.0 / jnp.maximum(jnp.sum(y * y, axis=-2), 1e-20)
    if frequency_normalization:
        p = p / jnp.max(p, axis=-1, keepdims=True)
    return jnp.mean(p, axis=-2)


def noise_projector_features(X, freq_bins, num_src: int):
    """Pair features of the noise-subspace projector per bin (the ``"pair"`` form).

    Args:
        X: (..., n_mics, n_bins_total, n_frames) complex STFT.
        freq_bins: (n_freq,) bins to use (static).
        num_src: signal-subspace dimension (1 <= num_src < n_mics).

    Returns:
        ``(trace, feats)``: (..., n_freq) and (..., n_freq, 2 * n_pairs) float32 with
        ``feats = [Re Q_mn, Im Q_mn]`` for m < n, ``Q = E_n E_n^H``.
    """
    en = noise_subspace(X, freq_bins, num_src)
    m = en.shape[-2]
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
    form: str = "subspace",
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
        form: ``"subspace"`` or ``"pair"`` (see the module docstring).

    Returns:
        (..., n_az) (or (..., n_arrays, n_az)) ``grid.values``: float32, float64 for complex128
        input.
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
    if form not in FORMS:
        raise ValueError(f"unknown MUSIC form {form!r}; allowed: {FORMS}")
    bins = np.asarray(freq_bins, np.int64).reshape(-1)
    bins = bins[(bins >= 0) & (bins < nfft // 2 + 1)]
    if bins.size == 0:
        raise ValueError("freq_bins selects no valid bin")
    az = np.sort(np.asarray(azimuths).reshape(-1))
    if form == "pair":
        steer = pair_steering(mic_xy, fs, nfft, bins, az, c)
        trace, feats = noise_projector_features(X, bins, int(num_src))
        return spectrum_from_features(trace, feats, steer, frequency_normalization)
    dtype = np.float64 if X.dtype == jnp.complex128 else np.float32
    steer = subspace_steering(mic_xy, fs, nfft, bins, az, c, dtype)
    en = noise_subspace(X, bins, int(num_src))
    return spectrum_subspace(en, steer, frequency_normalization)
