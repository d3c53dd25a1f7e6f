"""Casting one ray per pixel against the drawn geoms: nearest hit, distance and surface normal.

Every pixel of every camera casts one ray from the camera centre through the pixel centre; the
nearest intersection over all drawn geoms is found analytically (``envs.primitives``). Poses come
from the data (``geom_xpos``, ``geom_xmat``, ``cam_xpos``, ``cam_xmat``, i.e. after forward
kinematics); everything else is static (``envs.render_spec``).

Cost: ``n_cam * H * W * n_geoms`` ray-primitive tests per state, all elementwise: by default a
``lax.scan`` over the geoms of each type keeps a running nearest hit, so each step is one fused
kernel over all rays and memory stays ``O(n_cam * H * W)`` per state (``method="grouped"``
vectorizes the geoms of a type instead). Ray directions are formed elementwise from the per-pixel
camera-frame direction and a per-(camera, geom) rotation, never as a matmul over pixels. The
normal of the winning geom is computed once per ray afterwards. When the model is a
``mujoco.MjModel`` and every camera is fixed to the world, the nearest hit over the geoms welded
to the world (floor, table, boxes, microphone arrays: 18 of the S2A2 scene's 38) is precomputed per
pixel in numpy at trace time, so only the moving geoms (arm, hand, objects) are traced; this
assumes those static geoms are not moved through the model at run time (pass an ``mjx.Model`` to
trace every geom).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.primitives import HIT, local_normal
from envs.render_spec import RenderSpec, check_size, pixel_rays
from s2a2_jax.vocab import check_choice

DEFAULT_METHOD = "scan"
"""Default nearest-hit search of :func:`cast_rays` (see its ``method`` argument)."""


def _to_local(cam_pos, cam_mat, gpos, gmat, xp=jnp):
    """Ray origin and camera-to-geom rotation in the frames of G geoms.

    Args:
        cam_pos: (n_cam, 3); cam_mat: (n_cam, 3, 3); gpos: (G, 3); gmat: (G, 3, 3).

    Returns:
        o (n_cam, G, 3): camera centres in geom frames; m (n_cam, G, 3, 3): camera frame to geom
        frame rotations.
    """
    o = xp.einsum("gji,cgj->cgi", gmat, cam_pos[:, None, :] - gpos[None])
    m = xp.einsum("gji,cjk->cgik", gmat, cam_mat)
    return o, m


def _local_rays(o, m, u, v):
    """Origin and direction components in a geom frame; o (..., 3), m (..., 3, 3) broadcast
    against u, v (camera-frame ray (u, v, -1)); the direction is formed elementwise (no matmul),
    so XLA fuses it into the intersection test."""
    oo = tuple(o[..., k] for k in range(3))
    dd = tuple(m[..., k, 0] * u + m[..., k, 1] * v - m[..., k, 2] for k in range(3))
    return oo, dd


def _type_groups(spec, subset):
    """[(type code, spec indices of that type)] over the geoms in ``subset``."""
    subset = np.asarray(subset, np.int64)
    types = np.asarray(spec.geom_types, np.int64)[subset]
    return [(int(t), subset[types == t]) for t in sorted(set(types.tolist()))]


def _pass1_grouped(spec, subset, u, v, cam_pos, cam_mat, geom_pos, geom_mat, best_t, best_i):
    for gtype, idx in _type_groups(spec, subset):
        o_all, m_all = _to_local(cam_pos, cam_mat, geom_pos[idx], geom_mat[idx])
        # rays (n_cam, H, W, G_t): the geom axis last
        o, d = _local_rays(o_all[:, None, None], m_all[:, None, None], u[..., None], v[..., None])
        sz = tuple(jnp.asarray(spec.geom_size[idx, k]) for k in range(3))
        t = HIT[gtype](o, d, sz)
        t_min = jnp.min(t, axis=-1)
        i_min = jnp.asarray(idx, jnp.int32)[jnp.argmin(t, axis=-1)]
        closer = t_min < best_t
        best_t = jnp.where(closer, t_min, best_t)
        best_i = jnp.where(closer, i_min, best_i)
    return best_t, best_i


def _pass1_scan(spec, subset, u, v, cam_pos, cam_mat, geom_pos, geom_mat, best_t, best_i):
    for gtype, idx in _type_groups(spec, subset):
        o_all, m_all = _to_local(cam_pos, cam_mat, geom_pos[idx], geom_mat[idx])
        xs = (
            jnp.moveaxis(o_all, 1, 0),
            jnp.moveaxis(m_all, 1, 0),
            jnp.asarray(spec.geom_size[idx]),
            jnp.asarray(idx, jnp.int32),
        )

        def body(carry, x, gtype=gtype):
            bt, bi = carry
            o_g, m_g, s_g, i_g = x
            o, d = _local_rays(o_g[:, None, None], m_g[:, None, None], u, v)
            t = HIT[gtype](o, d, (s_g[0], s_g[1], s_g[2]))
            closer = t < bt
            return (jnp.where(closer, t, bt), jnp.where(closer, i_g, bi)), None

        (best_t, best_i), _ = jax.lax.scan(body, (best_t, best_i), xs)
    return best_t, best_i


_STATIC_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _static_hits(spec: RenderSpec, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit over the static geoms seen by fixed cameras: a per-pixel constant.

    Computed in numpy (float64) at trace time with the same intersection code, and cached.

    Returns:
        t (n_cam, H, W) float32 (inf where none) and index (n_cam, H, W) int32 (-1 where none).
    """
    key = (
        size,
        spec.static_index.tobytes(),
        spec.geom_size.tobytes(),
        np.asarray(spec.geom_types).tobytes(),
        spec.static_geom_pos.tobytes(),
        spec.static_geom_mat.tobytes(),
        spec.static_cam_pos.tobytes(),
        spec.static_cam_mat.tobytes(),
        spec.cam_fovy_deg.tobytes(),
    )
    if key in _STATIC_CACHE:
        return _STATIC_CACHE[key]
    h, w = size
    n_cam = len(spec.cam_ids)
    u, v = pixel_rays(spec.cam_fovy_deg, size, dtype=np.float64)
    u, v = u[:, None, :], v[:, :, None]
    best_t = np.full((n_cam, h, w), np.inf)
    best_i = np.full((n_cam, h, w), -1, np.int32)
    o_all, m_all = _to_local(
        spec.static_cam_pos, spec.static_cam_mat, spec.static_geom_pos, spec.static_geom_mat, np
    )
    with np.errstate(all="ignore"):
        for j, g in enumerate(spec.static_index):
            o, d = _local_rays(o_all[:, j, None, None], m_all[:, j, None, None], u, v)
            t = HIT[spec.geom_types[g]](o, d, tuple(float(x) for x in spec.geom_size[g]), np)
            closer = t < best_t
            best_t = np.where(closer, t, best_t)
            best_i = np.where(closer, g, best_i).astype(np.int32)
    out = (best_t.astype(np.float32), best_i)
    if len(_STATIC_CACHE) >= 16:
        _STATIC_CACHE.pop(next(iter(_STATIC_CACHE)))
    _STATIC_CACHE[key] = out
    return out


_PASS1 = {"scan": _pass1_scan, "grouped": _pass1_grouped}


def _poses(data: Any, spec: RenderSpec):
    """Camera and geom poses of one state as float32 arrays."""
    cam_ids = np.asarray(spec.cam_ids)
    cam_pos = jnp.asarray(data.cam_xpos, jnp.float32).reshape(-1, 3)[cam_ids]
    cam_mat = jnp.asarray(data.cam_xmat, jnp.float32).reshape(-1, 3, 3)[cam_ids]
    geom_pos = jnp.asarray(data.geom_xpos, jnp.float32).reshape(-1, 3)[spec.geom_ids]
    geom_mat = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)[spec.geom_ids]
    return cam_pos, cam_mat, geom_pos, geom_mat


def cast_split(spec: RenderSpec, data: Any, size: tuple[int, int], method: str) -> dict[str, Any]:
    """:func:`cast_rays` with per-ray 3-vectors kept as 3 separate arrays (so XLA fuses the whole
    per-ray computation instead of materializing stacked vectors).

    Returns:
        ``"t"`` (n_cam, H, W) float32 hit parameter along the unnormalized pixel ray (inf where
        none); ``"index"`` (n_cam, H, W) int32 index into ``spec.geom_ids`` (-1 where none);
        ``"ray_len"`` (n_cam, H, W) length of the unnormalized ray (distance = t * ray_len);
        ``"ray"`` and ``"normal"``: 3 arrays (n_cam, H, W) each, the unit world ray direction and
        the unit world normal facing the camera (zero where none).
    """
    h, w = check_size(size)
    check_choice("method", method, _PASS1)
    n_cam = len(spec.cam_ids)
    u_np, v_np = pixel_rays(spec.cam_fovy_deg, (h, w))
    u = jnp.asarray(u_np)[:, None, :]  # (n_cam, 1, W)
    v = jnp.asarray(v_np)[:, :, None]  # (n_cam, H, 1)
    cam_pos, cam_mat, geom_pos, geom_mat = _poses(data, spec)
    shape = (n_cam, h, w)
    # world ray direction cam_mat @ (u, v, -1), unnormalized, and its unit version
    c = cam_mat[:, None, None]
    d = [c[..., k, 0] * u + c[..., k, 1] * v - c[..., k, 2] for k in range(3)]
    ray_len = jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    ray = [jnp.broadcast_to(d[k] / ray_len, shape) for k in range(3)]
    if not spec.geom_types:
        zero = jnp.zeros(shape, jnp.float32)
        return dict(
            t=jnp.full(shape, jnp.inf, jnp.float32),
            index=jnp.full(shape, -1, jnp.int32),
            ray_len=ray_len,
            ray=ray,
            normal=[zero, zero, zero],
        )

    n_geom = len(spec.geom_types)
    if spec.static_index.size:
        t0, i0 = _static_hits(spec, (h, w))
        best_t, best_i = jnp.asarray(t0), jnp.asarray(i0)
        dynamic = np.setdiff1d(np.arange(n_geom), spec.static_index)
    else:
        best_t = jnp.full(shape, jnp.inf, jnp.float32)
        best_i = jnp.full(shape, -1, jnp.int32)
        dynamic = np.arange(n_geom)
    best_t, best_i = _PASS1[method](
        spec, dynamic, u, v, cam_pos, cam_mat, geom_pos, geom_mat, best_t, best_i
    )

    # Normal of the winning geom: hit point into its frame, local normal, back to world.
    hit = best_i >= 0
    idx = jnp.maximum(best_i, 0)
    t_safe = jnp.where(hit, best_t, 0.0)
    q = [cam_pos[:, k, None, None] + t_safe * d[k] - geom_pos[:, k][idx] for k in range(3)]
    rot = [[geom_mat[:, i, j][idx] for j in range(3)] for i in range(3)]
    p_loc = [sum(rot[j][i] * q[j] for j in range(3)) for i in range(3)]
    types = jnp.asarray(np.asarray(spec.geom_types, np.int32))[idx]
    sizes = [jnp.asarray(spec.geom_size[:, k])[idx] for k in range(3)]
    n_loc = local_normal(types, sizes, p_loc, set(spec.geom_types))
    n = [sum(rot[i][j] * n_loc[j] for j in range(3)) for i in range(3)]
    inv_len = 1.0 / jnp.maximum(jnp.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), 1e-12)
    facing = n[0] * ray[0] + n[1] * ray[1] + n[2] * ray[2]
    sign = jnp.where(hit, jnp.where(facing > 0, -inv_len, inv_len), 0.0)
    return dict(t=best_t, index=best_i, ray_len=ray_len, ray=ray, normal=[nk * sign for nk in n])


def cast_rays(
    spec: RenderSpec, data: Any, size: tuple[int, int], method: str = DEFAULT_METHOD
) -> dict[str, jax.Array]:
    """Casts one ray per pixel of every camera in ``spec`` against its geoms (one state).

    Args:
        spec: from :func:`build_spec`.
        data: ``mjx.Data`` (or anything with ``cam_xpos``, ``cam_xmat``, ``geom_xpos``,
            ``geom_xmat``) after forward kinematics; unbatched (vmap for batches).
        size: (H, W) static.
        method: how the nearest hit over the geoms is searched (same result, different speed):
            ``"scan"`` (a ``lax.scan`` over the geoms of each type, keeping a running nearest
            hit: memory O(rays), small program; fastest on CPU) or ``"grouped"`` (the geoms of
            one type vectorized along an extra axis, then reduced). A Python loop over all geoms,
            unrolled, compiled 15x slower and ran 50x slower on CPU (XLA duplicates the chained
            running-minimum updates), so it is not offered.

    Returns:
        ``"dist"`` (n_cam, H, W) float32 distance along the unit ray from the camera centre to the
        first hit in metres (inf where none); ``"index"`` (n_cam, H, W) int32 index into
        ``spec.geom_ids`` (-1 where none); ``"geom_id"`` (n_cam, H, W) int32 MuJoCo geom id (-1
        where none); ``"normal"`` (n_cam, H, W, 3) float32 unit world normal facing the camera
        (zero where none); ``"ray"`` (n_cam, H, W, 3) float32 unit world ray direction.
    """
    c = cast_split(spec, data, size, method)
    index = c["index"]
    hit = index >= 0
    if spec.geom_ids.size:
        ids = jnp.where(hit, jnp.asarray(spec.geom_ids)[jnp.maximum(index, 0)], -1)
    else:
        ids = index
    return {
        "dist": jnp.where(hit, c["t"] * c["ray_len"], jnp.inf),
        "index": index,
        "geom_id": ids.astype(jnp.int32),
        "normal": jnp.stack(c["normal"], axis=-1),
        "ray": jnp.stack(c["ray"], axis=-1),
    }
