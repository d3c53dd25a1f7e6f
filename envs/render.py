"""Batched camera rendering in JAX: one ray per pixel against the scene's primitive geoms.

No OpenGL, no Warp: every pixel of every camera casts one ray from the camera centre through the
pixel centre, the nearest intersection over all visible geoms is found analytically (plane, sphere,
capsule, ellipsoid, cylinder, box), and the hit is shaded as ``rgb * (ambient + headlight Lambert +
overhead Lambert)``; rays that hit nothing get a background colour. The same code runs on CPU and
GPU and is vmappable over a batch of states (the model is static, the data is traced)::

    frames = jax.vmap(lambda s: envs.render(env, s, (96, 96)))(states)  # (B, 2, 96, 96, 3) uint8

Camera convention (MuJoCo's): the camera looks along its local -z axis, +y is up in the image,
+x to the right; ``cam_fovy`` is the vertical field of view in degrees and the horizontal one
follows from the image aspect ratio (``W / H``). Image row 0 is the top of the picture.

Which geoms are drawn: those whose ``geom_group`` is enabled in ``geomgroup`` (default: groups 0, 1,
2, MuJoCo's default visual option) and whose colour alpha is not zero (material alpha when the geom
has a material, as ``mj_ray`` does). Static data (types, sizes, colours) is taken from the model as
numpy constants at trace time; poses come from the data (``geom_xpos``, ``geom_xmat``,
``cam_xpos``, ``cam_xmat``, i.e. after forward kinematics). Planes follow ``mj_ray``: one-sided (hit
only from the +z side) and bounded by ``size[:2]`` when those are positive.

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

Deliberate simplifications (this is a policy-input renderer, not MuJoCo's OpenGL one): one ray per
pixel (no anti-aliasing), no textures, specular, shadows or MuJoCo ``<light>``s (a fixed headlight
plus one overhead directional light), no near-plane clipping, meshes/heightfields unsupported.
Checked against ``mujoco.mj_multiRay`` and MuJoCo's OpenGL segmentation in
``tests/envs/test_render.py``.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

CAMERAS = ("front", "side")
"""Default cameras, in output order."""

DEFAULT_GEOMGROUP = (1, 1, 1, 0, 0, 0)
"""Geom groups drawn by default (MuJoCo's default ``mjvOption.geomgroup``)."""

BACKGROUND_RGB = (0.62, 0.70, 0.78)
"""Colour of rays that hit nothing (linear RGB in [0, 1])."""

AMBIENT = 0.25
"""Ambient light level (AMBIENT + HEADLIGHT + OVERHEAD = 1, so colours never clip)."""
HEADLIGHT = 0.45
"""Diffuse weight of the light at the camera (Lambert term ``|n . ray|``)."""
OVERHEAD = 0.3
"""Diffuse weight of a directional light shining down onto the scene."""
OVERHEAD_DIR = (0.3, 0.2, 1.0)
"""Direction towards the overhead light in world coordinates (normalized at use)."""

# MuJoCo geom type codes (mjtGeom).
_PLANE, _HFIELD, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH, _SDF = range(9)
_SUPPORTED = {
    _PLANE: "plane",
    _SPHERE: "sphere",
    _CAPSULE: "capsule",
    _ELLIPSOID: "ellipsoid",
    _CYLINDER: "cylinder",
    _BOX: "box",
}
_TYPE_NAMES = {**_SUPPORTED, _HFIELD: "hfield", _MESH: "mesh", _SDF: "sdf"}
_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)
_TINY = 1e-30

DEFAULT_METHOD = "scan"
"""Default nearest-hit search of :func:`cast_rays` (see its ``method`` argument)."""


# ---------------------------------------------------------------------------------------------
# Static scene description (numpy, built once per trace from the model)
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RenderSpec:
    """Static (model-derived) data for rendering.

    Attributes:
        geom_ids: (G,) int MuJoCo ids of the geoms that are drawn.
        geom_types: MuJoCo type code of each drawn geom (length G).
        geom_size: (G, 3) float32 geom sizes (MuJoCo's ``geom_size``, metres).
        geom_rgb: (G, 3) float32 colours in [0, 1].
        cam_ids: MuJoCo ids of the cameras, in output order.
        cam_fovy_deg: (n_cam,) vertical field of view in degrees.
        static_index: (Gs,) indices into ``geom_ids`` of geoms welded to the world, whose nearest
            hit is precomputed per pixel; empty unless every camera is fixed to the world and the
            model was a ``mujoco.MjModel`` (poses from its ``mj_forward``).
        static_geom_pos: (Gs, 3) float64 world positions of those geoms.
        static_geom_mat: (Gs, 3, 3) float64 their rotations.
        static_cam_pos: (n_cam, 3) float64 camera positions (zeros when ``static_index`` is
            empty).
        static_cam_mat: (n_cam, 3, 3) float64 camera rotations.
    """

    geom_ids: np.ndarray
    geom_types: tuple[int, ...]
    geom_size: np.ndarray
    geom_rgb: np.ndarray
    cam_ids: tuple[int, ...]
    cam_fovy_deg: np.ndarray
    static_index: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    static_geom_pos: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    static_geom_mat: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3, 3)))
    static_cam_pos: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    static_cam_mat: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3, 3)))


def _static(x: Any, field: str) -> np.ndarray:
    try:
        return np.asarray(x)
    except jax.errors.TracerArrayConversionError as e:
        raise ValueError(
            f"model field {field!r} is a traced value; pass the model as a static constant "
            "(close over it instead of passing it through jit/vmap arguments)"
        ) from e


def _name(names: Any, adr: int) -> str:
    raw = bytes(names)
    end = raw.find(b"\0", adr)
    return raw[adr : end if end >= 0 else len(raw)].decode()


def _camera_names(model: Any) -> list[str]:
    adr = _static(model.name_camadr, "name_camadr")
    return [_name(model.names, int(a)) for a in adr]


def build_spec(
    model: Any,
    cameras: Sequence[str] = CAMERAS,
    geomgroup: Sequence[int] = DEFAULT_GEOMGROUP,
) -> RenderSpec:
    """Collects the static rendering data of a model.

    Args:
        model: ``mujoco.MjModel`` or ``mujoco.mjx.Model`` (its arrays must be concrete).
        cameras: camera names in output order.
        geomgroup: six flags; geoms in a group whose flag is 0 are not drawn.

    Returns:
        A :class:`RenderSpec`.

    Raises:
        ValueError: unknown camera name, orthographic camera, camera given by sensor intrinsics,
            bad ``geomgroup``, or a visible geom of an unsupported type (mesh, hfield, sdf).
    """
    if isinstance(cameras, str):
        raise ValueError(f"cameras must be a sequence of camera names, got the string {cameras!r}")
    if len(cameras) == 0:
        raise ValueError("cameras must name at least one camera, got an empty sequence")
    groups = tuple(int(g) for g in geomgroup)
    if len(groups) != 6:
        raise ValueError(f"geomgroup must have 6 flags (one per geom group), got {geomgroup!r}")

    cam_names = _camera_names(model)
    cam_ids = []
    for c in cameras:
        if c not in cam_names:
            close = difflib.get_close_matches(str(c), cam_names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown camera {c!r}; the model has {cam_names}{hint}")
        cam_ids.append(cam_names.index(c))
    proj = getattr(model, "cam_projection", None)
    sensor = _static(model.cam_sensorsize, "cam_sensorsize").reshape(-1, 2)
    for c, i in zip(cameras, cam_ids, strict=True):
        if proj is not None and int(_static(proj, "cam_projection").reshape(-1)[i]) != 0:
            raise ValueError(
                f"camera {c!r} is orthographic; only perspective cameras are supported"
            )
        if np.any(sensor[i] > 0):
            raise ValueError(
                f"camera {c!r} is defined by sensorsize/focal intrinsics; only fovy is supported"
            )
    fovy = _static(model.cam_fovy, "cam_fovy").reshape(-1)[cam_ids].astype(np.float32)

    gtype = _static(model.geom_type, "geom_type").astype(int)
    ggroup = _static(model.geom_group, "geom_group").astype(int)
    gsize = _static(model.geom_size, "geom_size").reshape(-1, 3).astype(np.float32)
    grgba = _static(model.geom_rgba, "geom_rgba").reshape(-1, 4).astype(np.float32)
    gmat = _static(model.geom_matid, "geom_matid").astype(int)
    mrgba = _static(model.mat_rgba, "mat_rgba").reshape(-1, 4).astype(np.float32)

    ids, types, sizes, rgbs = [], [], [], []
    for g in range(gtype.shape[0]):
        if not (0 <= ggroup[g] < 6 and groups[ggroup[g]]):
            continue
        # Visibility follows mj_ray: the material's alpha when the geom has a material.
        alpha = mrgba[gmat[g], 3] if gmat[g] >= 0 else grgba[g, 3]
        if alpha == 0:
            continue
        if gtype[g] not in _SUPPORTED:
            names = getattr(model, "name_geomadr", None)
            label = _name(model.names, int(np.asarray(names)[g])) if names is not None else ""
            raise ValueError(
                f"geom {g} ({label!r}) has type {_TYPE_NAMES.get(gtype[g], gtype[g])}, which the "
                f"renderer cannot draw; supported: {sorted(_SUPPORTED.values())}. Put it in a "
                "hidden geom group or give it alpha 0."
            )
        # MuJoCo's colour rule: a geom rgba that differs from the default overrides the material.
        use_mat = gmat[g] >= 0 and tuple(float(v) for v in grgba[g]) == _DEFAULT_RGBA
        rgb = mrgba[gmat[g], :3] if use_mat else grgba[g, :3]
        ids.append(g)
        types.append(int(gtype[g]))
        sizes.append(gsize[g])
        rgbs.append(rgb)
    return RenderSpec(
        geom_ids=np.asarray(ids, np.int32),
        geom_types=tuple(types),
        geom_size=np.asarray(sizes, np.float32).reshape(-1, 3),
        geom_rgb=np.clip(np.asarray(rgbs, np.float32).reshape(-1, 3), 0.0, 1.0),
        cam_ids=tuple(cam_ids),
        cam_fovy_deg=fovy,
        **_static_part(model, ids, cam_ids),
    )


def _static_part(model: Any, geom_ids: list[int], cam_ids: list[int]) -> dict[str, np.ndarray]:
    """Which drawn geoms never move relative to fixed cameras, and their poses (MjModel only)."""
    import mujoco

    if not isinstance(model, mujoco.MjModel) or not geom_ids:
        return {}
    weld, parent, mocap = model.body_weldid, model.body_parentid, model.body_mocapid

    def fixed(body: int) -> bool:
        if weld[body] != 0:
            return False
        while body != 0:  # a mocap body (or a child of one) moves without joints
            if mocap[body] >= 0:
                return False
            body = parent[body]
        return True

    fixed_mode = int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED)
    if not all(model.cam_mode[c] == fixed_mode and fixed(model.cam_bodyid[c]) for c in cam_ids):
        return {}
    static = [j for j, g in enumerate(geom_ids) if fixed(model.geom_bodyid[g])]
    if not static:
        return {}
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    g = np.asarray(geom_ids)[static]
    return dict(
        static_index=np.asarray(static, np.int64),
        static_geom_pos=np.array(data.geom_xpos[g], np.float64),
        static_geom_mat=np.array(data.geom_xmat[g], np.float64).reshape(-1, 3, 3),
        static_cam_pos=np.array(data.cam_xpos[cam_ids], np.float64),
        static_cam_mat=np.array(data.cam_xmat[cam_ids], np.float64).reshape(-1, 3, 3),
    )


def _check_size(size: Any) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError) as e:
        raise ValueError(f"size must be (H, W) with two positive integers, got {size!r}") from e
    if h < 1 or w < 1 or (h, w) != tuple(size):
        raise ValueError(f"size must be (H, W) with two positive integers, got {size!r}")
    return h, w


def pixel_rays(
    fovy_deg: np.ndarray, size: tuple[int, int], dtype=np.float32
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ray directions through the pixel centres.

    The direction of pixel (row i, column j) of camera c is ``(u[c, j], v[c, i], -1)`` in the camera
    frame (unnormalized, so a hit distance ``t`` along it is a depth along -z).

    Args:
        fovy_deg: (n_cam,) vertical field of view in degrees.
        size: (H, W).
        dtype: of the result.

    Returns:
        ``u`` (n_cam, W) and ``v`` (n_cam, H).
    """
    h, w = size
    half = np.tan(np.deg2rad(np.asarray(fovy_deg, np.float64)) / 2)[:, None]
    cols = (2 * (np.arange(w) + 0.5) / w - 1)[None, :]
    rows = (1 - 2 * (np.arange(h) + 0.5) / h)[None, :]
    return (cols * half * (w / h)).astype(dtype), (rows * half).astype(dtype)


# ---------------------------------------------------------------------------------------------
# Ray-primitive intersections in the geom's local frame.
# o: tuple of 3 arrays broadcastable to the ray shape (the ray origin); d: tuple of 3 arrays (the
# direction, unnormalized); s: tuple of 3 sizes (floats or arrays broadcastable to the ray shape,
# MuJoCo's geom_size); xp: the array module (jax.numpy, or numpy for the static precomputation).
# Return t >= 0 of the first hit along o + t d, inf where none. Like
# mj_ray, an origin inside a solid hits the exit surface.
# ---------------------------------------------------------------------------------------------


def _first_root(a, b, c, xp):
    """Smallest t >= 0 with a t^2 + 2 b t + c = 0 (a > 0), inf when none."""
    disc = b * b - a * c
    sq = xp.sqrt(xp.maximum(disc, 0.0))
    inv_a = 1.0 / a
    t1 = (-b - sq) * inv_a
    t2 = (-b + sq) * inv_a
    t = xp.where(t1 >= 0, t1, t2)
    return xp.where((disc >= 0) & (t >= 0), t, xp.inf)


def _hit_sphere(o, d, s, xp=jnp):
    r = s[0]
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2]
    c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - r * r
    return _first_root(a, b, c, xp)


def _hit_ellipsoid(o, d, s, xp=jnp):
    inv = tuple(1.0 / s[i] for i in range(3))
    return _hit_sphere(
        tuple(o[i] * inv[i] for i in range(3)), tuple(d[i] * inv[i] for i in range(3)), (1.0,), xp
    )


def _hit_plane(o, d, s, xp=jnp):
    # One-sided like mj_ray: only rays travelling towards -z from above; bounded by size[:2] > 0.
    dz = xp.where(d[2] < 0, d[2], -1.0)
    t = -o[2] / dz
    ok = (d[2] < 0) & (t >= 0)
    for k in range(2):
        ok = ok & ((s[k] <= 0) | (xp.abs(o[k] + t * d[k]) <= s[k]))
    return xp.where(ok, t, xp.inf)


def _hit_box(o, d, s, xp=jnp):
    t_near, t_far = -xp.inf, xp.inf
    for k in range(3):
        dk = xp.where(xp.abs(d[k]) < _TINY, _TINY, d[k])
        inv = 1.0 / dk
        t1 = (-s[k] - o[k]) * inv
        t2 = (s[k] - o[k]) * inv
        t_near = xp.maximum(t_near, xp.minimum(t1, t2))
        t_far = xp.minimum(t_far, xp.maximum(t1, t2))
    t = xp.where(t_near >= 0, t_near, t_far)
    return xp.where((t_near <= t_far) & (t_far >= 0), t, xp.inf)


def _side_roots(o, d, r, h, xp):
    """Hits of the lateral surface of the z-axis cylinder of radius r, |z| <= h (inf when none)."""
    a = d[0] * d[0] + d[1] * d[1]
    ok_a = a > _TINY
    inv_a = 1.0 / xp.where(ok_a, a, 1.0)
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] * o[0] + o[1] * o[1] - r * r
    disc = b * b - a * c
    sq = xp.sqrt(xp.maximum(disc, 0.0))
    ok = (disc >= 0) & ok_a
    out = []
    for t in ((-b - sq) * inv_a, (-b + sq) * inv_a):
        z = o[2] + t * d[2]
        out.append(xp.where(ok & (t >= 0) & (xp.abs(z) <= h), t, xp.inf))
    return xp.minimum(out[0], out[1])


def _hit_capsule(o, d, s, xp=jnp):
    r, h = s[0], s[1]
    t = _side_roots(o, d, r, h, xp)
    for zc in (h, -h):
        t = xp.minimum(t, _hit_sphere((o[0], o[1], o[2] - zc), d, (r,), xp))
    return t


def _hit_cylinder(o, d, s, xp=jnp):
    r, h = s[0], s[1]
    t = _side_roots(o, d, r, h, xp)
    inv_dz = 1.0 / xp.where(xp.abs(d[2]) < _TINY, _TINY, d[2])
    for zc in (h, -h):
        tc = (zc - o[2]) * inv_dz
        x = o[0] + tc * d[0]
        y = o[1] + tc * d[1]
        ok = (tc >= 0) & (x * x + y * y <= r * r)
        t = xp.minimum(t, xp.where(ok, tc, xp.inf))
    return t


_HIT = {
    _PLANE: _hit_plane,
    _SPHERE: _hit_sphere,
    _CAPSULE: _hit_capsule,
    _ELLIPSOID: _hit_ellipsoid,
    _CYLINDER: _hit_cylinder,
    _BOX: _hit_box,
}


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
        t = _HIT[gtype](o, d, sz)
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
            t = _HIT[gtype](o, d, (s_g[0], s_g[1], s_g[2]))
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
            t = _HIT[spec.geom_types[g]](o, d, tuple(float(x) for x in spec.geom_size[g]), np)
            closer = t < best_t
            best_t = np.where(closer, t, best_t)
            best_i = np.where(closer, g, best_i).astype(np.int32)
    out = (best_t.astype(np.float32), best_i)
    if len(_STATIC_CACHE) >= 16:
        _STATIC_CACHE.pop(next(iter(_STATIC_CACHE)))
    _STATIC_CACHE[key] = out
    return out


_PASS1 = {"scan": _pass1_scan, "grouped": _pass1_grouped}


def _local_normal(gtype, size, p, present):
    """Outward normal (unnormalized) in the geom frame.

    Args:
        gtype: per-ray geom type codes.
        size: 3 per-ray arrays, the geom sizes.
        p: 3 per-ray arrays, the hit point in the geom frame.
        present: the type codes that occur (static; other types are not evaluated).

    Returns:
        3 per-ray arrays.
    """
    x, y, z = p
    sx, sy, sz = size
    cand = {}
    if _PLANE in present:
        cand[_PLANE] = (jnp.zeros_like(x), jnp.zeros_like(x), jnp.ones_like(x))
    if _SPHERE in present:
        cand[_SPHERE] = (x, y, z)
    if _ELLIPSOID in present:
        cand[_ELLIPSOID] = (x / (sx * sx), y / (sy * sy), z / (sz * sz))
    if _CAPSULE in present:  # from the nearest point of the segment
        cand[_CAPSULE] = (x, y, z - jnp.clip(z, -sy, sy))
    if _CYLINDER in present:  # side or cap, whichever surface is nearer
        on_cap = jnp.abs(jnp.abs(z) - sy) < jnp.abs(jnp.sqrt(x * x + y * y) - sx)
        cand[_CYLINDER] = (
            jnp.where(on_cap, 0.0, x),
            jnp.where(on_cap, 0.0, y),
            jnp.where(on_cap, jnp.sign(z), 0.0),
        )
    if _BOX in present:  # the face whose normalized coordinate is largest
        ax, ay, az = jnp.abs(x / sx), jnp.abs(y / sy), jnp.abs(z / sz)
        fx = (ax >= ay) & (ax >= az)
        fy = (~fx) & (ay >= az)
        fz = (~fx) & (~fy)
        cand[_BOX] = (
            jnp.where(fx, jnp.sign(x), 0.0),
            jnp.where(fy, jnp.sign(y), 0.0),
            jnp.where(fz, jnp.sign(z), 0.0),
        )
    types = sorted(cand)
    out = list(cand[types[0]])
    for t in types[1:]:
        out = [jnp.where(gtype == t, cand[t][k], out[k]) for k in range(3)]
    return out


# ---------------------------------------------------------------------------------------------
# Ray casting
# ---------------------------------------------------------------------------------------------


def _poses(data: Any, spec: RenderSpec):
    """Camera and geom poses of one state as float32 arrays."""
    cam_ids = np.asarray(spec.cam_ids)
    cam_pos = jnp.asarray(data.cam_xpos, jnp.float32).reshape(-1, 3)[cam_ids]
    cam_mat = jnp.asarray(data.cam_xmat, jnp.float32).reshape(-1, 3, 3)[cam_ids]
    geom_pos = jnp.asarray(data.geom_xpos, jnp.float32).reshape(-1, 3)[spec.geom_ids]
    geom_mat = jnp.asarray(data.geom_xmat, jnp.float32).reshape(-1, 3, 3)[spec.geom_ids]
    return cam_pos, cam_mat, geom_pos, geom_mat


def _cast(spec: RenderSpec, data: Any, size: tuple[int, int], method: str) -> dict[str, Any]:
    """Nearest hits and surface normals, with per-ray 3-vectors kept as 3 separate arrays (so XLA
    fuses the whole per-ray computation instead of materializing stacked vectors)."""
    h, w = _check_size(size)
    if method not in _PASS1:
        close = difflib.get_close_matches(str(method), list(_PASS1), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown method {method!r}; valid: {list(_PASS1)}{hint}")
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
    n_loc = _local_normal(types, sizes, p_loc, set(spec.geom_types))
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
    c = _cast(spec, data, size, method)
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


def _shade(spec: RenderSpec, index, normal, ray) -> jax.Array:
    """uint8 RGB from per-ray index and 3-tuples of unit normal and ray components."""
    hit = index >= 0
    light = np.asarray(OVERHEAD_DIR, np.float64)
    light = light / np.linalg.norm(light)
    head = jnp.abs(sum(normal[k] * ray[k] for k in range(3)))
    over = jnp.maximum(sum(normal[k] * float(light[k]) for k in range(3)), 0.0)
    level = AMBIENT + HEADLIGHT * head + OVERHEAD * over
    idx = jnp.maximum(index, 0)
    out = []
    for k in range(3):
        col = jnp.asarray(spec.geom_rgb[:, k])[idx] if spec.geom_ids.size else 0.0
        val = jnp.where(hit, col * level, BACKGROUND_RGB[k])
        out.append(jnp.round(jnp.clip(val, 0.0, 1.0) * 255.0).astype(jnp.uint8))
    return jnp.stack(out, axis=-1)


def shade(spec: RenderSpec, rays: dict[str, jax.Array]) -> jax.Array:
    """Shades cast rays into an image.

    Colour = geom rgb x (AMBIENT + HEADLIGHT |n . ray| + OVERHEAD max(0, n . light)); the
    background colour where a ray hits nothing.

    Args:
        spec: from :func:`build_spec`.
        rays: from :func:`cast_rays`.

    Returns:
        (n_cam, H, W, 3) uint8 RGB.
    """
    n, r = rays["normal"], rays["ray"]
    return _shade(spec, rays["index"], [n[..., k] for k in range(3)], [r[..., k] for k in range(3)])


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------


def _over_batch(fn, data):
    """``fn(data)`` for one state; vmapped over any leading batch axes of ``data``."""
    nd = jnp.ndim(data.geom_xpos)
    if nd == 2:
        return fn(data)
    if nd < 2:
        raise ValueError(f"data.geom_xpos must be (..., ngeom, 3), got a {nd}-d array")
    return jax.vmap(lambda d: _over_batch(fn, d))(data)


def render_data(
    model: Any,
    data: Any,
    size: tuple[int, int] = (96, 96),
    cameras: Sequence[str] = CAMERAS,
    geomgroup: Sequence[int] = DEFAULT_GEOMGROUP,
    method: str = DEFAULT_METHOD,
) -> jax.Array:
    """Renders RGB images of one state from the named cameras.

    Args:
        model: ``mujoco.MjModel`` or ``mujoco.mjx.Model``, static (closed over, not traced).
        data: ``mjx.Data`` of one state after forward kinematics; leading batch axes, if any,
            are vmapped over (the output gains the same leading axes).
        size: (H, W) image size in pixels, static.
        cameras: camera names, in output order.
        geomgroup: six flags; geom groups with flag 0 are not drawn.
        method: nearest-hit search, see :func:`cast_rays` (same image, different speed).

    Returns:
        (..., n_cam, H, W, 3) uint8 RGB.
    """
    spec = build_spec(model, cameras, geomgroup)

    def one(d):
        c = _cast(spec, d, size, method)
        return _shade(spec, c["index"], c["normal"], c["ray"])

    return _over_batch(one, data)


def render_segmentation_data(
    model: Any,
    data: Any,
    size: tuple[int, int] = (96, 96),
    cameras: Sequence[str] = CAMERAS,
    geomgroup: Sequence[int] = DEFAULT_GEOMGROUP,
    method: str = DEFAULT_METHOD,
) -> jax.Array:
    """Per-pixel MuJoCo geom ids of the first hit, -1 where a ray hits nothing.

    Args: as :func:`render_data`.

    Returns:
        (..., n_cam, H, W) int32.
    """
    spec = build_spec(model, cameras, geomgroup)
    return _over_batch(lambda d: cast_rays(spec, d, _check_size(size), method)["geom_id"], data)


def env_model(env: Any) -> Any:
    """The MuJoCo model an environment renders from (``mujoco.MjModel`` preferred).

    Raises:
        ValueError: when ``env`` exposes no model under a known attribute name.
    """
    for attr in ("mj_model", "mjx_model", "model", "sys"):
        m = getattr(env, attr, None)
        if m is not None and hasattr(m, "geom_type"):
            return m
    raise ValueError(
        f"cannot find a MuJoCo model on {type(env).__name__}: expected one of the attributes "
        "mj_model, mjx_model, model, sys"
    )


def render(
    env: Any,
    state: Any,
    size: tuple[int, int] = (96, 96),
    cameras: Sequence[str] = CAMERAS,
) -> jax.Array:
    """Renders the ``front`` and ``side`` cameras of one environment state.

    Args:
        env: an environment from ``envs.make``.
        state: its ``State``, one or a batch (leading axes are vmapped over).
        size: (H, W) static image size in pixels.
        cameras: camera names, in output order (default ``("front", "side")``).

    Returns:
        (..., n_cam, H, W, 3) uint8 RGB, i.e. (2, H, W, 3) for one state and the default cameras.
    """
    return render_data(env_model(env), state.data, size, cameras)


def render_segmentation(
    env: Any,
    state: Any,
    size: tuple[int, int] = (96, 96),
    cameras: Sequence[str] = CAMERAS,
) -> jax.Array:
    """Per-pixel geom ids of environment state(s): (..., n_cam, H, W) int32, -1 for no geom."""
    return render_segmentation_data(env_model(env), state.data, size, cameras)
