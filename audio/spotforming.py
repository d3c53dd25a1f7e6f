"""Spotforming spectrogram (paper Appendix "Spectrogram Pipeline"), batched over leading axes.

Steps: channel-summed map ``S_sum`` -> ``S_sum ** exponent`` -> Gaussian filter -> one peak
(simulation: the highest interior local maximum; robot: the global maximum) -> azimuth of the peak
from each array -> delay-and-sum beamforming normalized by the microphone count -> the beamformer
magnitude spectrograms of all arrays concatenated along time, ``V (F, N T)`` -> NMF with 50
components -> ``Z = min_c H^(c)`` -> binary mask ``Z / max Z > delta`` (if more than 20 % of the
entries pass, only the top 20 % are kept) -> ``W (H^(c) * B)`` with the beamformer phase of each
array -> inverse STFT -> average over arrays -> ``G = 10 log10(|Y|^2 + 1e-10)`` over the band ->
normalization -> resize.

Choices where the paper is silent (documented here): the delay-and-sum is applied in the STFT
domain (a phase shift per bin, the frequency-domain form of the fractional delays); the array
average of the inverse STFTs is computed as one inverse STFT of the averaged spectra (equal by
linearity); the peak is refined to sub-pixel precision by a parabola through the smoothed map; the
spectrogram image has frequency increasing with the row index and time with the column index and
is resized by linear interpolation (half-pixel centres).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from audio import nmf as nmf_lib
from audio import spatial_map
from audio import stft as stft_lib

PEAK_MODES = ("local", "global")
SPEC_NORMALIZATIONS = ("minmax", "percentile")


def find_peak(S_sum, exponent: float, sigma_px: float, mode: str):
    """Peak of the source-presence likelihood.

    Args:
        S_sum: (..., H, W) channel-summed map (non-negative).
        exponent: likelihood exponent (1 in simulation, 4 on the robot).
        sigma_px: Gaussian filter width in pixels (0: none).
        mode: ``"local"``: the highest local maximum (>= its 8 neighbours) away from the border,
            falling back to the global maximum if there is none; ``"global"``: the global maximum.

    Returns:
        ``(row, col)`` (...,) float32 fractional pixel coordinates (parabolic sub-pixel refinement,
        at most half a pixel from the integer peak).
    """
    L = jnp.maximum(jnp.asarray(S_sum, jnp.float32), 0.0)
    if exponent != 1:
        L = L**exponent
    L = spatial_map.blur(L, sigma_px)
    h, w = L.shape[-2:]
    flat = L.reshape(*L.shape[:-2], h * w)
    if mode == "global":
        k = jnp.argmax(flat, axis=-1)
    elif mode == "local":
        pad = jnp.pad(L, [(0, 0)] * (L.ndim - 2) + [(1, 1), (1, 1)], constant_values=-jnp.inf)
        is_max = jnp.ones(L.shape, bool)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if di or dj:
                    nb = pad[..., 1 + di : 1 + di + h, 1 + dj : 1 + dj + w]
                    is_max = is_max & (L >= nb)
        interior = np.zeros((h, w), bool)
        interior[1:-1, 1:-1] = True
        is_max = is_max & interior
        cand = jnp.where(is_max, L, -jnp.inf).reshape(flat.shape)
        k_loc = jnp.argmax(cand, axis=-1)
        any_loc = jnp.any(is_max.reshape(flat.shape), axis=-1)
        k = jnp.where(any_loc, k_loc, jnp.argmax(flat, axis=-1))
    else:
        raise ValueError(f"unknown peak mode {mode!r}; allowed: {PEAK_MODES}")
    r = k // w
    c = k % w

    def val(dr, dc):
        rr = jnp.clip(r + dr, 0, h - 1)
        cc = jnp.clip(c + dc, 0, w - 1)
        return jnp.take_along_axis(flat, (rr * w + cc)[..., None], axis=-1)[..., 0]

    def offset(m, z, p, ok):
        den = m - 2 * z + p
        off = jnp.where(den < 0, 0.5 * (m - p) / jnp.where(den < 0, den, -1.0), 0.0)
        return jnp.where(ok, jnp.clip(off, -0.5, 0.5), 0.0)

    z = val(0, 0)
    dr = offset(val(-1, 0), z, val(1, 0), (r > 0) & (r < h - 1))
    dc = offset(val(0, -1), z, val(0, 1), (c > 0) & (c < w - 1))
    return r.astype(jnp.float32) + dr, c.astype(jnp.float32) + dc


def das_beamform(X, mic_xy_rel, azimuth, fs: float, nfft: int, c: float = 343.0):
    """Delay-and-sum towards far-field azimuths, normalized by the microphone count.

    ``Y = (1/M) sum_m conj(a_m) X_m``, ``a_m = exp(+j w (u . r_m) / c)`` (the MUSIC steering), which
    undoes the arrival-time offsets ``-(u . r_m) / c`` of a plane wave from ``u``.

    Args:
        X: (..., n_arrays, M, F, T) complex STFT, F = nfft // 2 + 1.
        mic_xy_rel: (n_arrays, M, 2) microphone positions relative to each array centre (metres).
        azimuth: (..., n_arrays) steering azimuths in radians.
        fs: sampling rate (Hz); nfft: FFT length; c: speed of sound (m/s).

    Returns:
        (..., n_arrays, F, T) complex64 beamformer outputs.
    """
    omega = (2 * np.pi * fs * np.arange(nfft // 2 + 1) / nfft / c).astype(np.float32)
    u = jnp.stack([jnp.cos(azimuth), jnp.sin(azimuth)], axis=-1)  # (..., N, 2)
    proj = jnp.einsum("...nd,nmd->...nm", u, jnp.asarray(mic_xy_rel, jnp.float32))
    ph = proj[..., :, None] * omega  # (..., N, M, F)
    w = jnp.exp(-1j * ph.astype(jnp.float32)).astype(jnp.complex64)
    return jnp.mean(w[..., None] * X, axis=-3)


def kth_largest(x, k: int):
    """Exact k-th largest value along the last axis of non-negative float32 ``x``.

    A bisection over the float bit patterns (ordered like the values for non-negative floats): 31
    counting passes instead of a sort, the same value as ``lax.top_k(x, k)[0][..., -1]``.

    Args:
        x: (..., n) float32, >= 0 (negative entries and NaN count as 0).
        k: 1 <= k <= n.

    Returns:
        (...,) float32.
    """
    x = jnp.asarray(x, jnp.float32)
    if not 1 <= k <= x.shape[-1]:
        raise ValueError(f"k must be in [1, {x.shape[-1]}], got {k}")
    bits = jax.lax.bitcast_convert_type(jnp.where(x > 0, x, 0.0), jnp.int32)
    lo = jnp.zeros(x.shape[:-1], jnp.int32)  # count(bits >= lo) >= k always holds
    hi = jnp.full(x.shape[:-1], 0x7F800001, jnp.int32)  # one past +inf: never

    def step(_, lh):
        lo, hi = lh
        mid = lo + (hi - lo) // 2
        ok = jnp.sum((bits >= mid[..., None]).astype(jnp.int32), axis=-1) >= k
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, _ = jax.lax.fori_loop(0, 31, step, (lo, hi))
    return jax.lax.bitcast_convert_type(lo, jnp.float32)


def nmf_mask(H, n_arrays: int, threshold: float, max_ratio: float):
    """Binary mask of the components common to all arrays (eqs. for Z and B).

    Args:
        H: (..., R, n_arrays * T) NMF activations (array-major along time).
        n_arrays: number of arrays N.
        threshold: delta on ``Z / max Z`` (1.6e-3).
        max_ratio: largest fraction of retained entries (0.2); above it, only the top
            ``floor(max_ratio * R * T)`` entries of ``Z`` are kept.

    Returns:
        (..., R, T) float32 mask.
    """
    r, nt = H.shape[-2:]
    t = nt // n_arrays
    Hc = H.reshape(*H.shape[:-1], n_arrays, t)
    Z = jnp.min(Hc, axis=-2)
    zmax = jnp.max(Z, axis=(-2, -1), keepdims=True)
    Zt = Z / jnp.maximum(zmax, 1e-30)
    B = Zt > threshold
    ratio = jnp.mean(B.astype(jnp.float32), axis=(-2, -1))
    k = max(1, int(np.floor(max_ratio * r * t)))
    kth = kth_largest(Zt.reshape(*Zt.shape[:-2], r * t), k)
    B_cap = Zt >= kth[..., None, None]
    B = jnp.where((ratio > max_ratio)[..., None, None], B_cap & B, B)
    return B.astype(jnp.float32)


def log_spectrogram(Y, n_bins: int, method: str, percentiles=(2.0, 98.0), eps: float = 1e-10):
    """``G = 10 log10(|Y|^2 + eps)`` on the first ``n_bins`` bins, normalized to [0, 1].

    Args:
        Y: (..., F, T) complex STFT.
        n_bins: bins kept (0 .. f_max).
        method: ``"minmax"`` or ``"percentile"`` (``percentiles`` low/high, clipped to [0, 1]).

    Returns:
        (..., n_bins, T) float32 in [0, 1] (all zeros for a constant input).
    """
    G = 10.0 * jnp.log10(jnp.abs(Y[..., :n_bins, :]) ** 2 + eps)
    flat = G.reshape(*G.shape[:-2], -1)
    if method == "minmax":
        lo, hi = jnp.min(flat, axis=-1), jnp.max(flat, axis=-1)
    elif method == "percentile":
        lo = jnp.percentile(flat, percentiles[0], axis=-1)
        hi = jnp.percentile(flat, percentiles[1], axis=-1)
    else:
        raise ValueError(
            f"unknown spectrogram normalization {method!r}; allowed: {SPEC_NORMALIZATIONS}"
        )
    lo, hi = lo[..., None, None], hi[..., None, None]
    out = (G - lo) / jnp.where(hi > lo, hi - lo, 1.0)
    return jnp.where(hi > lo, jnp.clip(out, 0.0, 1.0), 0.0)


def resize_matrix(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) linear interpolation matrix with half-pixel centres (edges clamped)."""
    pos = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
    pos = np.clip(pos, 0, n_in - 1)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, n_in - 1)
    f = pos - i0
    m = np.zeros((n_out, n_in), np.float32)
    m[np.arange(n_out), i0] += 1 - f
    m[np.arange(n_out), i1] += f
    return m


def resize(img, height: int, width: int):
    """Resizes (..., h, w) images to (..., height, width) by two matmuls."""
    h, w = img.shape[-2:]
    return jnp.einsum(
        "ih,...hw,jw->...ij",
        resize_matrix(height, h),
        img,
        resize_matrix(width, w),
        precision="highest",
    )


def spotforming(
    X,
    mic_xy_rel,
    azimuth,
    W_prev,
    H_prev,
    warm,
    *,
    w_pattern,
    h_pattern,
    iter_initial: int,
    iter_warm: int,
    fs: float,
    nfft: int,
    hop: int,
    n_samples: int,
    window,
    c: float,
    nmf_tol: float,
    threshold: float,
    max_ratio: float,
    spec_bins: int,
    spec_norm: str,
    spec_percentiles,
    log_eps: float,
    out_hw: tuple[int, int],
    precision="highest",
):
    """From the STFT of all arrays and the steering azimuths to the normalized spectrogram.

    Args:
        X: (..., N, M, F, T) complex STFT (the same STFT as MUSIC).
        mic_xy_rel: (N, M, 2) microphone offsets from the array centres (metres).
        azimuth: (..., N) azimuth of the chosen peak from each array (radians).
        W_prev, H_prev: (..., F, R), (..., R, N T) factors of the previous update.
        warm: (...,) bool, use them (``iter_warm`` iterations); otherwise start from
            ``sqrt(mean(V) / R) * pattern`` (scikit-learn's random-init scale) with
            ``iter_initial`` iterations.
        w_pattern, h_pattern: (F, R), (R, N T) non-negative start patterns.
        Other keywords: the AudioConfig fields of the same meaning; ``precision``: the matmul
            precision (:func:`audio.nmf.matmul_precision`).

    Returns:
        ``(spectrogram, W, H, n_iter)``: (..., out_h, out_w) in [0, 1] and the NMF result.
    """
    Y, mag, V = beamformed_magnitudes(X, mic_xy_rel, azimuth, fs, nfft, c)
    W0, H0, max_iter = nmf_start(
        V, W_prev, H_prev, warm, w_pattern, h_pattern, iter_initial, iter_warm
    )
    W, H, n_iter = nmf_lib.nmf(V, W0, H0, max_iter, nmf_tol, precision=precision)
    spec = masked_spectrogram(
        Y,
        mag,
        W,
        H,
        n_samples=n_samples,
        nfft=nfft,
        hop=hop,
        window=window,
        threshold=threshold,
        max_ratio=max_ratio,
        spec_bins=spec_bins,
        spec_norm=spec_norm,
        spec_percentiles=spec_percentiles,
        log_eps=log_eps,
        out_hw=out_hw,
        precision=precision,
    )
    return spec, W, H, n_iter


def beamformed_magnitudes(X, mic_xy_rel, azimuth, fs: float, nfft: int, c: float = 343.0):
    """Delay-and-sum outputs and the NMF input built from them.

    Args:
        X, mic_xy_rel, azimuth, fs, nfft, c: as :func:`das_beamform`.

    Returns:
        ``(Y, mag, V)``: (..., N, F, T) complex beamformer outputs, their magnitudes, and
        (..., F, N T) the magnitudes of all arrays concatenated along time.
    """
    Y = das_beamform(X, mic_xy_rel, azimuth, fs, nfft, c)
    mag = jnp.abs(Y)
    V = jnp.concatenate([mag[..., a, :, :] for a in range(Y.shape[-3])], axis=-1)
    return Y, mag, V


def nmf_start(V, W_prev, H_prev, warm, w_pattern, h_pattern, iter_initial: int, iter_warm: int):
    """NMF start factors and iteration caps: the previous factors, or a scaled fixed pattern.

    Returns:
        ``(W0, H0, max_iter)``: (..., F, R), (..., R, N T) and (...,) int32.
    """
    scale = jnp.sqrt(jnp.mean(V, axis=(-2, -1)) / W_prev.shape[-1])[..., None, None]
    u = jnp.asarray(warm)[..., None, None]
    W0 = jnp.where(u, W_prev, scale * jnp.asarray(w_pattern))
    H0 = jnp.where(u, H_prev, scale * jnp.asarray(h_pattern))
    max_iter = jnp.where(warm, iter_warm, iter_initial).astype(jnp.int32)
    return W0, H0, max_iter


def masked_spectrogram(
    Y,
    mag,
    W,
    H,
    *,
    n_samples: int,
    nfft: int,
    hop: int,
    window,
    threshold: float,
    max_ratio: float,
    spec_bins: int,
    spec_norm: str,
    spec_percentiles,
    log_eps: float,
    out_hw: tuple[int, int],
    precision="highest",
):
    """Mask of the common components, masked resynthesis, log spectrogram and resize.

    Args:
        Y, mag: (..., N, F, T) beamformer outputs and magnitudes (:func:`beamformed_magnitudes`).
        W, H: (..., F, R), (..., R, N T) NMF factors.
        Other keywords: as :func:`spotforming`.

    Returns:
        (..., out_h, out_w) float32 in [0, 1].
    """
    n = Y.shape[-3]
    B = nmf_mask(H, n, threshold, max_ratio)  # (..., R, T)
    t = B.shape[-1]
    Hc = H.reshape(*H.shape[:-1], n, t)  # (..., R, N, T)
    A = jnp.einsum("...fr,...rnt->...nft", W, Hc * B[..., :, None, :], precision=precision)
    phase = jnp.where(mag > 0, Y / jnp.where(mag > 0, mag, 1.0), 1.0 + 0j)
    Ymean = jnp.mean(A * phase, axis=-3)  # (..., F, T)
    y = stft_lib.istft(Ymean, n_samples, nfft, hop, window)
    Yhat = stft_lib.stft(y, nfft, hop, window)
    G = log_spectrogram(Yhat, spec_bins, spec_norm, spec_percentiles, log_eps)
    return resize(G, *out_hw)
