"""Acoustic spatial map: DOA-score normalization and projection onto the workspace plane.

Paper, Appendix "Detailed Implementation ...", eq. for S_c(u):

    S_c(u) = Pbar_c(psi(p(u), m_c)) / (||p(u) - m_c||_2 + d_floor) ** gamma

with ``Pbar_c`` the normalized DOA score of array ``c``, ``psi`` the azimuth from the array centre
``m_c`` towards the pixel's workspace point ``p(u)``. Simulation: ``d_floor = 10 m, gamma = 1``;
robot: ``d_floor = 0, gamma = 0`` (attenuation off).

Map geometry (our choice; the paper only says "a local grid corresponding to the workspace" in
simulation and a 1.4 m square on the robot): a square of side ``size_m`` centred on ``center_xy``,
``height x width`` pixels, pixel centres at ``x_j = cx - size/2 + (j + 1/2) size / width``
(column j, increasing x) and ``y_i = cy + size/2 - (i + 1/2) size / height`` (row i, row 0 at
+y, a top-down image). The DOA score is linearly interpolated between the two nearest azimuths
of the uniform azimuth grid (precomputed indices and weights: two gathers per array and pixel).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

DOA_NORMALIZATIONS = ("log_sum", "relative_db")
MAP_VARIANTS = ("A", "B", "C", "D", "E")


@dataclasses.dataclass(frozen=True)
class MapGrid:
    """The workspace grid of the map.

    Attributes:
        center_xy: (2,) map centre in world metres.
        size_m: side of the square map in metres.
        height: rows (pixels).
        width: columns (pixels).
    """

    center_xy: tuple[float, float]
    size_m: float
    height: int = 224
    width: int = 224

    def __post_init__(self):
        if not self.size_m > 0:
            raise ValueError(f"size_m must be > 0, got {self.size_m}")
        if self.height < 3 or self.width < 3:
            raise ValueError(f"map must be at least 3 x 3 pixels, got {self.height} x {self.width}")

    def pixel_xy(self) -> np.ndarray:
        """(height, width, 2) world x, y of every pixel centre (metres)."""
        cx, cy = self.center_xy
        s = self.size_m
        x = cx - s / 2 + (np.arange(self.width) + 0.5) * s / self.width
        y = cy + s / 2 - (np.arange(self.height) + 0.5) * s / self.height
        xx, yy = np.meshgrid(x, y)
        return np.stack([xx, yy], axis=-1)

    def rowcol_to_xy(self, row, col):
        """World x, y (metres) of fractional pixel coordinates (row, col), jnp-compatible."""
        cx, cy = self.center_xy
        s = self.size_m
        x = cx - s / 2 + (col + 0.5) * s / self.width
        y = cy + s / 2 - (row + 0.5) * s / self.height
        return jnp.stack([x, y], axis=-1)


def normalize_doa(
    P, method: str = "log_sum", noise_percentile: float = 60.0, dynamic_range_db: float = 15.0
):
    """Normalized DOA score ``Pbar`` from a MUSIC pseudo-spectrum.

    ``"log_sum"`` (simulation; the paper: "log-transformed and then normalized by the sum over
    azimuth"): ``L = log P``; since ``log P`` can be negative, it is first shifted so that its
    minimum over azimuth is 0 (our choice), then divided by its sum over azimuth.

    ``"relative_db"`` (robot): ``dB = 10 log10(P / max P)``; the ``noise_percentile``-th percentile
    over azimuth is the noise floor; ``Pbar = clip((dB - floor) / dynamic_range_db, 0, 1)``.

    Args:
        P: (..., n_az) positive pseudo-spectrum.
        method: ``"log_sum"`` or ``"relative_db"``.

    Returns:
        (..., n_az) float32, finite for any finite non-negative input.
    """
    P = jnp.maximum(jnp.asarray(P, jnp.float32), 1e-30)
    if method == "log_sum":
        L = jnp.log(P)
        L = L - jnp.min(L, axis=-1, keepdims=True)
        return L / jnp.maximum(jnp.sum(L, axis=-1, keepdims=True), 1e-30)
    if method == "relative_db":
        db = 10.0 * jnp.log10(P / jnp.max(P, axis=-1, keepdims=True))
        floor = jnp.percentile(db, noise_percentile, axis=-1, keepdims=True)
        return jnp.clip((db - floor) / dynamic_range_db, 0.0, 1.0)
    raise ValueError(f"unknown DOA normalization {method!r}; allowed: {DOA_NORMALIZATIONS}")


def projection_tables(
    grid: MapGrid, centers_xy, n_azimuths: int, d_floor_m: float, gamma: float
) -> dict:
    """Precomputed gather tables for :func:`project` (numpy, static).

    Args:
        grid: the map grid.
        centers_xy: (n_arrays, 2) array centres in metres.
        n_azimuths: size of the uniform azimuth grid ``linspace(0, 2 pi, n, endpoint=False)``.
        d_floor_m, gamma: distance attenuation parameters.

    Returns:
        ``{"idx0", "idx1"}`` (n_arrays, H * W) int32 azimuth indices, ``"frac"`` (n_arrays, H * W)
        interpolation weight of ``idx1``, ``"att"`` (n_arrays, H * W) attenuation factor.
    """
    centers_xy = np.asarray(centers_xy, np.float64)
    xy = grid.pixel_xy().reshape(-1, 2)
    d = xy[None, :, :] - centers_xy[:, None, :]
    phi = np.mod(np.arctan2(d[..., 1], d[..., 0]), 2 * np.pi)
    pos = phi / (2 * np.pi / n_azimuths)
    i0 = np.floor(pos)
    frac = pos - i0
    i0 = i0.astype(np.int64) % n_azimuths
    dist = np.linalg.norm(d, axis=-1)
    att = 1.0 / np.power(dist + d_floor_m, gamma) if gamma != 0 else np.ones_like(dist)
    return {
        "idx0": i0.astype(np.int32),
        "idx1": ((i0 + 1) % n_azimuths).astype(np.int32),
        "frac": frac.astype(np.float32),
        "att": att.astype(np.float32),
    }


def project(Pbar, tables: dict, height: int, width: int):
    """Projects per-array DOA scores onto the map (eq. for S_c(u)).

    Args:
        Pbar: (..., n_arrays, n_az) normalized DOA scores.
        tables: from :func:`projection_tables`.
        height, width: map size in pixels.

    Returns:
        (..., height, width, n_arrays) float32 map.
    """
    Pbar = jnp.asarray(Pbar, jnp.float32)
    n = Pbar.shape[-2]
    rows = np.arange(n)[:, None]
    p0 = Pbar[..., rows, tables["idx0"]]
    p1 = Pbar[..., rows, tables["idx1"]]
    frac = tables["frac"]
    S = (p0 * (1.0 - frac) + p1 * frac) * tables["att"]
    S = S.reshape(*S.shape[:-1], height, width)
    return jnp.moveaxis(S, -3, -1)


def gaussian_matrix(n: int, sigma: float) -> np.ndarray:
    """(n, n) row-normalized Gaussian smoothing matrix (truncated at 4 sigma; identity if 0)."""
    if sigma <= 0:
        return np.eye(n, dtype=np.float32)
    i = np.arange(n)
    d = i[:, None] - i[None, :]
    k = np.exp(-0.5 * (d / sigma) ** 2) * (np.abs(d) <= max(1, int(4 * sigma + 0.5)))
    return (k / k.sum(axis=1, keepdims=True)).astype(np.float32)


def blur(img, sigma_px: float):
    """Separable Gaussian filter of (..., H, W) images as two matmuls (edges renormalized)."""
    if sigma_px <= 0:
        return img
    h, w = img.shape[-2:]
    gh = gaussian_matrix(h, sigma_px)
    gw = gaussian_matrix(w, sigma_px)
    return jnp.einsum("ih,...hw,jw->...ij", gh, img, gw, precision="highest")


def blur_channels(S, sigma_px: float):
    """Gaussian filter of a (..., H, W, C) map per channel."""
    return jnp.moveaxis(blur(jnp.moveaxis(S, -1, -3), sigma_px), -3, -1)


def n_map_channels(variant: str, n_arrays: int) -> int:
    """Channels of the map variant: ``n_arrays`` for A-D, 3 for E."""
    return 3 if variant == "E" else n_arrays


def apply_variant(
    S,
    variant: str,
    prev=None,
    has_prev=None,
    smooth_sigma_px: float = 2.0,
    temporal_alpha: float = 0.5,
    mask_level: float = 0.5,
    marker_sigma_px: float = 2.0,
):
    """The sensitivity-analysis map variants (paper Appendix "Sensitivity Analysis").

    A: the plain projection. B: Gaussian smoothing (``smooth_sigma_px``). C: temporal averaging,
    ``alpha * S_t + (1 - alpha) * C_{t-1}`` (an exponential moving average; the first map is used as
    is). D: B then C. E: three channels: the mean over arrays of A, a Gaussian marker
    (``marker_sigma_px``) at its maximum, and a binary mask where the mean exceeds
    ``min + mask_level * (max - min)``. The weights and levels are our choices (the paper gives
    none).

    Args:
        S: (..., H, W, n_arrays) map A.
        variant: one of ``"A"`` .. ``"E"``.
        prev: (..., H, W, C) previous output (C and D only).
        has_prev: (...,) bool, whether ``prev`` is valid.

    Returns:
        ``(map, new_prev)``: (..., H, W, C) and the value to carry (``map`` itself for C and D).
    """
    if variant == "A":
        return S, None
    if variant in ("B", "D"):
        S = blur_channels(S, smooth_sigma_px)
    if variant == "B":
        return S, None
    if variant in ("C", "D"):
        if prev is None:
            return S, S
        keep = jnp.asarray(has_prev)[..., None, None, None]
        out = jnp.where(keep, temporal_alpha * S + (1.0 - temporal_alpha) * prev, S)
        return out, out
    if variant == "E":
        m = jnp.mean(S, axis=-1)
        h, w = m.shape[-2:]
        flat = m.reshape(*m.shape[:-2], h * w)
        k = jnp.argmax(flat, axis=-1)
        r, c = k // w, k % w
        ii = jnp.arange(h)[:, None]
        jj = jnp.arange(w)[None, :]
        d2 = (ii - r[..., None, None]) ** 2 + (jj - c[..., None, None]) ** 2
        marker = jnp.exp(-0.5 * d2 / marker_sigma_px**2)
        lo = jnp.min(flat, axis=-1)[..., None, None]
        hi = jnp.max(flat, axis=-1)[..., None, None]
        mask = (m > lo + mask_level * (hi - lo)) & (hi > lo)
        return jnp.stack([m, marker, mask.astype(jnp.float32)], axis=-1), None
    raise ValueError(f"unknown map variant {variant!r}; allowed: {MAP_VARIANTS}")
