"""Batched camera rendering in JAX: one ray per pixel against the scene's primitive geoms.

No OpenGL, no Warp: every pixel of every camera casts one ray from the camera centre through the
pixel centre, the nearest intersection over all visible geoms is found analytically (plane, sphere,
capsule, ellipsoid, cylinder, box), and the hit is shaded as ``rgb * (ambient + headlight Lambert +
overhead Lambert)``; rays that hit nothing get a background colour. The same code runs on CPU and
GPU and is vmappable over a batch of states (the model is static, the data is traced)::

    frames = jax.vmap(lambda s: envs.render(env, s, (96, 96)))(states)  # (B, 2, 96, 96, 3) uint8

This module is the renderer's public face: the shading and the ``render*`` entry points here,
the static scene description (:func:`build_spec`, :func:`pixel_rays`, camera convention, which
geoms are drawn) from ``envs.render_spec``, the ray casting (:func:`cast_rays`) from
``envs.raycast`` and the ray-primitive intersections in ``envs.primitives``.

Deliberate simplifications (this is a policy-input renderer, not MuJoCo's OpenGL one): one ray per
pixel (no anti-aliasing), no textures, specular, shadows or MuJoCo ``<light>``s (a fixed headlight
plus one overhead directional light), no near-plane clipping, meshes/heightfields unsupported.
Checked against ``mujoco.mj_multiRay`` and MuJoCo's OpenGL segmentation in
``tests/envs/test_render.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.raycast import DEFAULT_METHOD, cast_rays, cast_split
from envs.render_spec import (
    CAMERAS,
    DEFAULT_GEOMGROUP,
    RenderSpec,
    build_spec,
    check_size,
    pixel_rays,
)

__all__ = [
    "AMBIENT",
    "BACKGROUND_RGB",
    "CAMERAS",
    "DEFAULT_GEOMGROUP",
    "DEFAULT_METHOD",
    "HEADLIGHT",
    "OVERHEAD",
    "OVERHEAD_DIR",
    "RenderSpec",
    "build_spec",
    "cast_rays",
    "env_model",
    "pixel_rays",
    "render",
    "render_data",
    "render_segmentation",
    "render_segmentation_data",
    "shade",
]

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
        c = cast_split(spec, d, size, method)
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
    return _over_batch(lambda d: cast_rays(spec, d, check_size(size), method)["geom_id"], data)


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
