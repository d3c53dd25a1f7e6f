"""Ray-primitive intersections and surface normals in a geom's local frame.

Shared by the traced renderer (``jax.numpy``) and its trace-time precomputation (``numpy``):
every function takes the array module ``xp``. Conventions of the intersection functions
(``HIT[type](o, d, s, xp)``):

* ``o``: 3 arrays broadcastable to the ray shape, the ray origin in the geom frame;
* ``d``: 3 arrays, the ray direction in the geom frame (unnormalized);
* ``s``: 3 sizes (floats or arrays broadcastable to the ray shape), MuJoCo's ``geom_size``;
* result: ``t >= 0`` of the first hit along ``o + t d``, inf where none. Like ``mj_ray``, an
  origin inside a solid hits the exit surface, and planes are one-sided (hit only from +z) and
  bounded by ``size[:2]`` when those are positive.
"""

from __future__ import annotations

import jax.numpy as jnp

# MuJoCo geom type codes (mjtGeom).
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH, SDF = range(9)
#: Geom types the renderer can draw, by type code.
SUPPORTED = {
    PLANE: "plane",
    SPHERE: "sphere",
    CAPSULE: "capsule",
    ELLIPSOID: "ellipsoid",
    CYLINDER: "cylinder",
    BOX: "box",
}
#: Names of all geom type codes.
TYPE_NAMES = {**SUPPORTED, HFIELD: "hfield", MESH: "mesh", SDF: "sdf"}
_TINY = 1e-30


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


HIT = {
    PLANE: _hit_plane,
    SPHERE: _hit_sphere,
    CAPSULE: _hit_capsule,
    ELLIPSOID: _hit_ellipsoid,
    CYLINDER: _hit_cylinder,
    BOX: _hit_box,
}


def local_normal(gtype, size, p, present):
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
    if PLANE in present:
        cand[PLANE] = (jnp.zeros_like(x), jnp.zeros_like(x), jnp.ones_like(x))
    if SPHERE in present:
        cand[SPHERE] = (x, y, z)
    if ELLIPSOID in present:
        cand[ELLIPSOID] = (x / (sx * sx), y / (sy * sy), z / (sz * sz))
    if CAPSULE in present:  # from the nearest point of the segment
        cand[CAPSULE] = (x, y, z - jnp.clip(z, -sy, sy))
    if CYLINDER in present:  # side or cap, whichever surface is nearer
        on_cap = jnp.abs(jnp.abs(z) - sy) < jnp.abs(jnp.sqrt(x * x + y * y) - sx)
        cand[CYLINDER] = (
            jnp.where(on_cap, 0.0, x),
            jnp.where(on_cap, 0.0, y),
            jnp.where(on_cap, jnp.sign(z), 0.0),
        )
    if BOX in present:  # the face whose normalized coordinate is largest
        ax, ay, az = jnp.abs(x / sx), jnp.abs(y / sy), jnp.abs(z / sz)
        fx = (ax >= ay) & (ax >= az)
        fy = (~fx) & (ay >= az)
        fz = (~fx) & (~fy)
        cand[BOX] = (
            jnp.where(fx, jnp.sign(x), 0.0),
            jnp.where(fy, jnp.sign(y), 0.0),
            jnp.where(fz, jnp.sign(z), 0.0),
        )
    types = sorted(cand)
    out = list(cand[types[0]])
    for t in types[1:]:
        out = [jnp.where(gtype == t, cand[t][k], out[k]) for k in range(3)]
    return out
