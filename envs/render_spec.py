"""Static description of what the renderer draws, taken from a MuJoCo model at trace time.

:func:`build_spec` collects, as numpy constants, the drawn geoms (types, sizes, colours), the
cameras (ids, vertical field of view) and, for a ``mujoco.MjModel`` whose cameras are fixed to
the world, the poses of the geoms welded to the world (so their hits can be precomputed per
pixel). :func:`pixel_rays` gives the camera-frame ray of every pixel.

Camera convention (MuJoCo's): the camera looks along its local -z axis, +y is up in the image,
+x to the right; ``cam_fovy`` is the vertical field of view in degrees and the horizontal one
follows from the image aspect ratio (``W / H``). Image row 0 is the top of the picture.

Which geoms are drawn: those whose ``geom_group`` is enabled in ``geomgroup`` (default: groups 0,
1, 2, MuJoCo's default visual option) and whose colour alpha is not zero (material alpha when the
geom has a material, as ``mj_ray`` does).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from envs.primitives import SUPPORTED, TYPE_NAMES
from s2a2_jax.vocab import check_choice

CAMERAS = ("front", "side")
"""Default cameras, in output order."""

DEFAULT_GEOMGROUP = (1, 1, 1, 0, 0, 0)
"""Geom groups drawn by default (MuJoCo's default ``mjvOption.geomgroup``)."""

_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)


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
        check_choice("camera", c, cam_names)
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
        if gtype[g] not in SUPPORTED:
            names = getattr(model, "name_geomadr", None)
            label = _name(model.names, int(np.asarray(names)[g])) if names is not None else ""
            raise ValueError(
                f"geom {g} ({label!r}) has type {TYPE_NAMES.get(gtype[g], gtype[g])}, which the "
                f"renderer cannot draw; supported: {sorted(SUPPORTED.values())}. Put it in a "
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


def check_size(size: Any) -> tuple[int, int]:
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
