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

The noise subspace comes from one of three solvers (``eig``, :data:`EIG_METHODS`):

- ``"eigh"`` (default): ``jnp.linalg.eigh`` (LAPACK on the CPU, cuSOLVER on a GPU), eigenvectors
  accurate to float32 rounding; the reference-parity path.
- ``"jacobi"``: parallel cyclic Jacobi sweeps in a ``lax.fori_loop``, elementwise over the batch:
  the same eigenvectors to float32 rounding.
- ``"subspace_iter"``: ``Q <- orth(R Q)`` for the ``num_src`` signal vectors, then the orthogonal
  complement of ``Q`` by Householder reflections: the cheapest. It converges at the rate
  ``lambda_{num_src+1} / lambda_{num_src}`` per iteration, so where fewer sources sound than
  ``num_src`` assumes (the simulation preset: 3 for one) the unconverged part changes the spectrum
  by a few per cent (the peaks stay; see ``tests/audio/test_music.py``).

Inside a degenerate eigenspace (``num_src`` above the number of sources of a noise-free scene)
MUSIC is ill-posed and no two solvers agree.

Microphone positions are taken relative to their centroid: this changes every ``a`` by a common
phase, which cancels, and keeps the float32 phases small. Complex128 input (``jax_enable_x64``) is
computed in float64 throughout.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

SPEED_OF_SOUND = 343.0
FORMS = ("subspace", "pair")
#: Solvers of the noise subspace (``eig=`` of :func:`noise_basis`); "eigh" is the default.
EIG_METHODS = ("eigh", "subspace_iter", "jacobi")
#: Iterations of ``"subspace_iter"`` and sweeps of ``"jacobi"`` (fixed counts: the loops are
#: batched, without a convergence test).
SUBSPACE_ITERS = 12
JACOBI_SWEEPS = 5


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


def _check_eig(eig: str) -> None:
    if eig not in EIG_METHODS:
        raise ValueError(f"unknown MUSIC eigensolver {eig!r}; allowed: {EIG_METHODS}")


# The iterative solvers work on a batch-minor layout, (M, M, batch): every step is elementwise
# over the long batch axis (vectorized on a CPU, one fused kernel per step on a GPU) with small
# sums over the leading matrix axes, instead of many tiny batched matmuls.
def _batch_minor(R):
    lead, m = R.shape[:-2], R.shape[-1]
    return jnp.moveaxis(R.reshape(-1, m, m), 0, -1), lead


def _batch_major(Y, lead):
    return jnp.moveaxis(Y, -1, 0).reshape(*lead, *Y.shape[:-1])


def _sq(x):
    return jnp.real(x) ** 2 + jnp.imag(x) ** 2


def _start_block(m: int, k: int, dtype) -> np.ndarray:
    """(m, k, 1) fixed orthonormal start of the subspace iteration (seeded, complex)."""
    rng = np.random.default_rng(12345)
    g = rng.standard_normal((m, k)) + 1j * rng.standard_normal((m, k))
    return np.linalg.qr(g)[0].astype(dtype)[:, :, None]


def _orthonormalize(Y):
    """Orthonormal columns spanning those of ``Y`` (M, K, N): Gram-Schmidt, twice."""
    tiny = np.finfo(jnp.finfo(Y.dtype).dtype).tiny
    cols = []
    for k in range(Y.shape[1]):
        v = Y[:, k]
        for _ in range(2):  # "twice is enough": the second pass restores orthogonality
            for q in cols:
                v = v - q * jnp.sum(jnp.conj(q) * v, axis=0)
        cols.append(v * jax.lax.rsqrt(jnp.maximum(jnp.sum(_sq(v), axis=0), tiny)))
    return jnp.stack(cols, axis=1)


def _complement(Q):
    """Orthonormal basis (M, M - K, N) of the orthogonal complement of ``Q`` (M, K, N).

    Householder reflections ``H_0 ... H_{K-1}`` triangularize ``Q``; the last ``M - K`` columns of
    their product span the complement, orthogonal to ``Q`` to rounding.
    """
    m, k = Q.shape[:2]
    tiny = np.finfo(jnp.finfo(Q.dtype).dtype).tiny
    rows = np.arange(m)[:, None]
    A, vs = Q, []
    for j in range(k):
        x = A[:, j] * (rows >= j)  # (M, N): column j from the diagonal down
        xj = x[j]
        ax = jnp.abs(xj)
        phase = jnp.where(ax > tiny, xj / jnp.maximum(ax, tiny), 1.0)
        v = x + (rows == j) * (phase * jnp.sqrt(jnp.sum(_sq(x), axis=0)))  # no cancellation
        v = v * jnp.sqrt(2.0 / jnp.maximum(jnp.sum(_sq(v), axis=0), tiny))  # H = I - v v^H
        A = A - v[:, None] * jnp.sum(jnp.conj(v)[:, None] * A, axis=0)
        vs.append(v)
    E = jnp.broadcast_to(np.eye(m, dtype=Q.dtype)[:, k:, None], (m, m - k, Q.shape[-1]))
    for v in reversed(vs):  # H_0 (H_1 (... H_{K-1} [0; I]))
        E = E - v[:, None] * jnp.sum(jnp.conj(v)[:, None] * E, axis=0)
    return E


def noise_basis_subspace_iter(R, num_src: int, n_iter: int = SUBSPACE_ITERS):
    """Noise subspace by orthogonal (subspace) iteration of the signal subspace.

    ``Q <- orth(R Q)`` from a fixed start converges to the ``num_src`` largest eigenvectors at the
    rate ``(lambda_{num_src+1} / lambda_{num_src})^n_iter``; the result is the orthogonal
    complement of ``Q``. Where the signal eigenvalues stand well above the rest (a source per
    assumed source) it spans the subspace ``"eigh"`` gives; where they do not (fewer sources than
    ``num_src``: the simulation preset assumes 3 for one sounding source), the part of ``Q`` beyond
    the real sources is not converged. MUSIC is ill-posed there anyway: the spectrum changes by a
    few per cent, the peaks of the real sources stay.

    Args:
        R: (..., M, M) Hermitian covariances.
        num_src: signal-subspace dimension.
        n_iter: iterations (a ``lax.fori_loop``).

    Returns:
        (..., M, M - num_src) orthonormal columns (the basis within the subspace is arbitrary).
    """
    m = R.shape[-1]
    Rb, lead = _batch_minor(R)
    tiny = np.finfo(jnp.finfo(R.dtype).dtype).tiny
    tr = jnp.real(sum(Rb[i, i] for i in range(m)))
    # Unit trace, plus a tiny multiple of I (the same eigenvectors): a rank-deficient or zero R
    # still gives num_src independent columns.
    Rb = Rb * (1.0 / jnp.maximum(tr, tiny)) + np.eye(m, dtype=R.dtype)[:, :, None] * 1e-6
    Q0 = jnp.broadcast_to(_start_block(m, num_src, R.dtype), (m, num_src, Rb.shape[-1]))

    def body(_, Q):
        return _orthonormalize(jnp.sum(Rb[:, :, None] * Q[None], axis=1))

    Q = jax.lax.fori_loop(0, int(n_iter), body, Q0)
    return _batch_major(_complement(Q), lead)


def _round_robin(n: int):
    """Parallel cyclic ordering for even ``n``: the start layout and the per-round permutation.

    In layout order the pairs of a round are the adjacent slots (0, 1), (2, 3), ...; permuting the
    layout by ``perm`` after each round visits every pair once in ``n - 1`` rounds (the circle
    method: slot 0 fixed, the others rotate).
    """
    c = np.empty(n, np.int64)  # layout slot -> circle slot
    c[0::2] = np.arange(n // 2)
    c[1::2] = n - 1 - np.arange(n // 2)
    rho = np.concatenate([[0, n - 1], np.arange(1, n - 1)])  # circle rotation
    return c, np.argsort(c)[rho[c]]


def eigh_jacobi(R, n_sweeps: int = JACOBI_SWEEPS):
    """Eigendecomposition of Hermitian matrices by parallel cyclic Jacobi sweeps.

    Each round rotates ``M / 2`` disjoint index pairs at once (elementwise over the batch); a
    sweep of ``M - 1`` rounds visits every pair once; the rounds run in a ``lax.fori_loop``.

    Args:
        R: (..., M, M) Hermitian, M even.
        n_sweeps: sweeps (the convergence is quadratic).

    Returns:
        ``(w, v)``: (..., M) eigenvalues (unsorted) and (..., M, M) eigenvectors in columns.
    """
    m = R.shape[-1]
    if m % 2:
        raise ValueError(f"eigh_jacobi needs an even matrix size, got {m}")
    h, ev, od = m // 2, np.arange(0, m, 2), np.arange(1, m, 2)
    start, perm = _round_robin(m)
    Rb, lead = _batch_minor(R)
    n = Rb.shape[-1]
    B = Rb[start][:, start]
    V = jnp.broadcast_to(np.eye(m, dtype=R.dtype)[:, start, None], (m, m, n))
    tiny = np.finfo(jnp.finfo(R.dtype).dtype).tiny

    def body(_, carry):
        B, V = carry
        a, b = jnp.real(B[ev, ev]), jnp.real(B[od, od])  # (h, N)
        c = B[ev, od]
        ac = jnp.abs(c)
        w = jnp.where(ac > tiny, jnp.conj(c) / jnp.maximum(ac, tiny), 1.0)
        d = b - a
        t = jnp.where(d >= 0, 2.0, -2.0) * ac / jnp.maximum(jnp.abs(d) + jnp.hypot(d, 2 * ac), tiny)
        cs = jax.lax.rsqrt(1.0 + t * t)
        sn = cs * t
        # U = [[cs, sn], [-sn w, cs w]] per pair: B <- U^H B U, V <- V U.
        r = B.reshape(h, 2, m, n)
        k0, k1, kw = cs[:, None], sn[:, None], jnp.conj(w)[:, None]
        r0, r1 = r[:, 0], r[:, 1]
        B = jnp.stack([k0 * r0 - k1 * kw * r1, k1 * r0 + k0 * kw * r1], axis=1).reshape(m, m, n)

        def cols(X):
            x = X.reshape(m, h, 2, n)
            c0, c1 = x[:, :, 0], x[:, :, 1]
            return jnp.stack([cs * c0 - sn * w * c1, sn * c0 + cs * w * c1], axis=2).reshape(
                m, m, n
            )

        B, V = cols(B), cols(V)
        return B[perm][:, perm], V[:, perm]

    B, V = jax.lax.fori_loop(0, int(n_sweeps) * (m - 1), body, (B, V))
    w = jnp.real(B[np.arange(m), np.arange(m)])  # (M, N)
    return _batch_major(w, lead), _batch_major(V, lead)


def noise_basis(R, num_src: int, eig: str = "eigh"):
    """Noise-subspace basis of covariances: the eigenvectors of the ``M - num_src`` smallest
    eigenvalues, or another orthonormal basis of their span.

    Args:
        R: (..., M, M) Hermitian covariances (:func:`covariances`).
        num_src: signal-subspace dimension (1 <= num_src < M).
        eig: the solver, one of :data:`EIG_METHODS`: ``"eigh"`` (default: ``jnp.linalg.eigh``,
            LAPACK on a CPU, cuSOLVER on a GPU; eigenvectors ascending), ``"jacobi"``
            (:func:`eigh_jacobi`: the same eigenvectors to float32 rounding, sorted ascending) or
            ``"subspace_iter"`` (:func:`noise_basis_subspace_iter`: the complement of an iterated
            signal subspace, fastest; approximate where the signal eigenvalues are not separated).

    Returns:
        (..., M, M - num_src) orthonormal columns. Only their span enters the MUSIC spectrum.
    """
    _check_eig(eig)
    m = R.shape[-1]
    if not 1 <= int(num_src) < m:
        raise ValueError(f"num_src must be in [1, {m - 1}] for {m} microphones, got {num_src}")
    if eig == "subspace_iter":
        return noise_basis_subspace_iter(R, int(num_src))
    if eig == "jacobi":
        k = m - int(num_src)
        if m % 2:  # pad to even size with a decoupled eigenvalue below all of R's, then drop it
            low = -1.0 - 2.0 * jnp.abs(jnp.trace(R, axis1=-2, axis2=-1))
            R = jnp.pad(R, [(0, 0)] * (R.ndim - 2) + [(0, 1), (0, 1)])
            R = R.at[..., m, m].set(low.astype(R.dtype))
        w, v = eigh_jacobi(R)
        idx = jnp.argsort(w, axis=-1)[..., m % 2 : m % 2 + k]
        return jnp.take_along_axis(v, idx[..., None, :], axis=-1)[..., :m, :]
    return jnp.linalg.eigh(R)[1][..., : m - num_src]  # ascending


def noise_subspace(X, freq_bins, num_src: int, eig: str = "eigh"):
    """Noise-subspace eigenvectors of the spatial covariances.

    Args:
        X: (..., n_mics, n_bins_total, n_frames) complex STFT.
        freq_bins: (n_freq,) bins to use (static).
        num_src: signal-subspace dimension (1 <= num_src < n_mics).
        eig: the eigensolver (:func:`noise_basis`).

    Returns:
        (..., n_freq, n_mics, n_mics - num_src) complex: the eigenvectors of the smallest
        eigenvalues, ascending (``"subspace_iter"``: another orthonormal basis of their span).
    """
    return noise_basis(covariances(X, freq_bins), num_src, eig)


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


def noise_projector_features(X, freq_bins, num_src: int, eig: str = "eigh"):
    """Pair features of the noise-subspace projector per bin (the ``"pair"`` form).

    Args:
        X: (..., n_mics, n_bins_total, n_frames) complex STFT.
        freq_bins: (n_freq,) bins to use (static).
        num_src: signal-subspace dimension (1 <= num_src < n_mics).
        eig: the eigensolver (:func:`noise_basis`).

    Returns:
        ``(trace, feats)``: (..., n_freq) and (..., n_freq, 2 * n_pairs) float32 with
        ``feats = [Re Q_mn, Im Q_mn]`` for m < n, ``Q = E_n E_n^H``.
    """
    en = noise_subspace(X, freq_bins, num_src, eig)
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
    eig: str = "eigh",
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
        eig: the noise-subspace solver, one of :data:`EIG_METHODS` (:func:`noise_basis`).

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
    _check_eig(eig)
    bins = np.asarray(freq_bins, np.int64).reshape(-1)
    bins = bins[(bins >= 0) & (bins < nfft // 2 + 1)]
    if bins.size == 0:
        raise ValueError("freq_bins selects no valid bin")
    az = np.sort(np.asarray(azimuths).reshape(-1))
    if form == "pair":
        steer = pair_steering(mic_xy, fs, nfft, bins, az, c)
        trace, feats = noise_projector_features(X, bins, int(num_src), eig)
        return spectrum_from_features(trace, feats, steer, frequency_normalization)
    dtype = np.float64 if X.dtype == jnp.complex128 else np.float32
    steer = subspace_steering(mic_xy, fs, nfft, bins, az, c, dtype)
    en = noise_subspace(X, bins, int(num_src), eig)
    return spectrum_subspace(en, steer, frequency_normalization)
