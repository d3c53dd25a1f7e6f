"""Microphone-array geometry: the simulated circle layout and the real robot's rectangle layout.

All positions are world (room) coordinates in metres. Microphones are ordered array by array:
``mic_pos[a * mics_per_array + m]`` is microphone ``m`` of array ``a`` (the front-end's order).

Both layouts are data: with default arguments, :func:`sim_layout` and :func:`real_layout` read the
setup files ``audio/setups/sim_circle.json`` and ``audio/setups/real_rectangle.json`` shipped with
the package (``audio.calibration`` reads, validates and writes such files, with the sound-card
channel of every microphone and the sampling rate).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np

MICS_PER_ARRAY = 8
ARRAY_RADIUS_M = 0.035
#: Paper: array centres on a circle of radius 0.3 m around the workspace centre (simulation).
PLACEMENT_RADIUS_M = 0.3


@dataclasses.dataclass(frozen=True)
class ArrayGeometry:
    """A set of identical circular microphone arrays.

    Attributes:
        mic_pos: (n_arrays * mics_per_array, 3) microphone positions in metres, array by array.
        centers: (n_arrays, 3) array centres in metres.
        n_arrays: number of arrays.
        mics_per_array: microphones per array.
    """

    mic_pos: np.ndarray
    centers: np.ndarray
    n_arrays: int
    mics_per_array: int

    def __post_init__(self):
        mic_pos = np.asarray(self.mic_pos, dtype=np.float64)
        centers = np.asarray(self.centers, dtype=np.float64)
        if mic_pos.shape != (self.n_arrays * self.mics_per_array, 3):
            raise ValueError(
                f"mic_pos has shape {mic_pos.shape}; expected "
                f"({self.n_arrays * self.mics_per_array}, 3) for {self.n_arrays} arrays of "
                f"{self.mics_per_array} microphones"
            )
        if centers.shape != (self.n_arrays, 3):
            raise ValueError(f"centers has shape {centers.shape}; expected ({self.n_arrays}, 3)")
        if not (np.all(np.isfinite(mic_pos)) and np.all(np.isfinite(centers))):
            raise ValueError("microphone and centre positions must be finite")
        mic_pos.setflags(write=False)
        centers.setflags(write=False)
        object.__setattr__(self, "mic_pos", mic_pos)
        object.__setattr__(self, "centers", centers)

    @property
    def n_mics(self) -> int:
        """Total number of microphones."""
        return self.n_arrays * self.mics_per_array

    def array_mic_pos(self, a: int) -> np.ndarray:
        """(mics_per_array, 3) positions of the microphones of array ``a``."""
        if not 0 <= a < self.n_arrays:
            raise ValueError(f"array index {a} out of range [0, {self.n_arrays})")
        k = self.mics_per_array
        return self.mic_pos[a * k : (a + 1) * k]

    def mic_xy_per_array(self) -> np.ndarray:
        """(n_arrays, mics_per_array, 2) microphone x, y positions."""
        return self.mic_pos[:, :2].reshape(self.n_arrays, self.mics_per_array, 2)

    # Hashable by value, so a geometry can be a jit static argument.
    def __hash__(self) -> int:
        return hash((self.n_arrays, self.mics_per_array, self.mic_pos.tobytes()))

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, ArrayGeometry)
            and self.n_arrays == other.n_arrays
            and self.mics_per_array == other.mics_per_array
            and np.array_equal(self.mic_pos, other.mic_pos)
        )


def circular_array(
    center,
    radius_m: float = ARRAY_RADIUS_M,
    n_mics: int = MICS_PER_ARRAY,
    rotation_rad: float = 0.0,
    mic_order=None,
):
    """(n_mics, 3) positions of a horizontal circular array.

    Microphone ``m`` sits at azimuth ``rotation_rad + 2 pi mic_order[m] / n_mics``; by default
    (``rotation_rad=0``, identity order) microphone 0 is on the +x axis, counter-clockwise on.
    """
    center = np.asarray(center, dtype=np.float64)
    if center.shape != (3,):
        raise ValueError(f"center must have shape (3,), got {center.shape}")
    if not radius_m > 0:
        raise ValueError(f"radius_m must be > 0, got {radius_m}")
    if n_mics < 2:
        raise ValueError(f"n_mics must be >= 2, got {n_mics}")
    phi = 2 * np.pi * np.arange(n_mics) / n_mics
    if rotation_rad != 0.0:
        phi = phi + float(rotation_rad)
    if mic_order is not None:
        phi = phi[np.asarray(mic_order, dtype=np.int64)]
    return center + radius_m * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=-1)


# ----------------------------------------------------------------------------------------------


#: Directory of the setup files shipped with the package.
SETUPS_DIR = Path(__file__).resolve().parent / "setups"


def geometry_from_arrays(
    centers,
    radius_m=ARRAY_RADIUS_M,
    mics_per_array: int = MICS_PER_ARRAY,
    rotations_rad=None,
    mic_orders=None,
) -> ArrayGeometry:
    """Identical circular arrays (see :func:`circular_array`) at ``centers``.

    Args:
        centers: (n_arrays, 3) array centres in metres.
        radius_m: array radius, one for all or (n_arrays,).
        mics_per_array: microphones per array.
        rotations_rad: (n_arrays,) azimuth of each array's circle position 0 (default 0).
        mic_orders: (n_arrays, mics_per_array) circle position of each microphone (default
            identity).
    """
    centers = np.asarray(centers, dtype=np.float64)
    n = len(centers)
    radii = np.broadcast_to(np.asarray(radius_m, np.float64), (n,))
    rot = np.zeros(n) if rotations_rad is None else np.asarray(rotations_rad, np.float64)
    orders = [None] * n if mic_orders is None else list(mic_orders)
    if rot.shape != (n,) or len(orders) != n:
        raise ValueError(f"need one rotation and one mic order per array ({n} arrays)")
    mic_pos = np.concatenate(
        [
            circular_array(c, float(r), mics_per_array, float(a), o)
            for c, r, a, o in zip(centers, radii, rot, orders, strict=True)
        ]
    )
    return ArrayGeometry(mic_pos, centers, n, mics_per_array)


def sim_centers(
    center_xy=(5.0, 5.0),
    z: float = 0.75,
    n_arrays: int = 4,
    placement_radius_m: float = PLACEMENT_RADIUS_M,
    start_angle_rad: float = np.pi / 4,
) -> np.ndarray:
    """(n_arrays, 3) array centres of the simulation layout (see :func:`sim_layout`)."""
    if not 1 <= int(n_arrays) <= 8:
        raise ValueError(f"n_arrays must be in 1..8, got {n_arrays}")
    center_xy = np.asarray(center_xy, dtype=np.float64)
    if center_xy.shape != (2,):
        raise ValueError(f"center_xy must have 2 entries, got shape {center_xy.shape}")
    ang = start_angle_rad + 2 * np.pi * np.arange(n_arrays) / n_arrays
    return np.stack(
        [
            center_xy[0] + placement_radius_m * np.cos(ang),
            center_xy[1] + placement_radius_m * np.sin(ang),
            np.full(n_arrays, float(z)),
        ],
        axis=-1,
    )


def real_centers(center_xy=(0.0, 0.0), z: float = 0.0, width_m: float = 1.2, depth_m: float = 0.6):
    """(4, 3) array centres of the robot's layout (see :func:`real_layout`)."""
    if not (width_m > 0 and depth_m > 0):
        raise ValueError(f"width_m and depth_m must be > 0, got {width_m}, {depth_m}")
    cx, cy = (float(v) for v in center_xy)
    hx, hy = width_m / 2, depth_m / 2
    return np.array(
        [[cx - hx, cy - hy, z], [cx + hx, cy - hy, z], [cx + hx, cy + hy, z], [cx - hx, cy + hy, z]]
    )


@functools.lru_cache(maxsize=8)
def _shipped_geometry(name: str) -> ArrayGeometry:
    # Only the geometry fields; audio.calibration.load_setup validates the whole file (tested on
    # both shipped files).
    arrays_ = json.loads((SETUPS_DIR / f"{name}.json").read_text())["arrays"]
    return geometry_from_arrays(
        [a["center_m"] for a in arrays_],
        [a.get("radius_m", ARRAY_RADIUS_M) for a in arrays_],
        len(arrays_[0]["channels"]),
        [a.get("rotation_rad", 0.0) for a in arrays_],
        [a.get("mic_order") for a in arrays_],
    )


def _is_default(kw: dict, defaults: dict) -> bool:
    try:
        return all(
            np.array_equal(np.asarray(kw[k], np.float64), np.asarray(v, np.float64))
            for k, v in defaults.items()
        )
    except (TypeError, ValueError):
        return False


_SIM_DEFAULTS = dict(
    center_xy=(5.0, 5.0),
    z=0.75,
    n_arrays=4,
    placement_radius_m=PLACEMENT_RADIUS_M,
    array_radius_m=ARRAY_RADIUS_M,
    mics_per_array=MICS_PER_ARRAY,
    start_angle_rad=np.pi / 4,
)
_REAL_DEFAULTS = dict(
    center_xy=(0.0, 0.0),
    z=0.0,
    width_m=1.2,
    depth_m=0.6,
    array_radius_m=ARRAY_RADIUS_M,
    mics_per_array=MICS_PER_ARRAY,
)


def sim_layout(
    center_xy=(5.0, 5.0),
    z: float = 0.75,
    n_arrays: int = 4,
    placement_radius_m: float = PLACEMENT_RADIUS_M,
    array_radius_m: float = ARRAY_RADIUS_M,
    mics_per_array: int = MICS_PER_ARRAY,
    start_angle_rad: float = np.pi / 4,
) -> ArrayGeometry:
    """The simulation layout: ``n_arrays`` arrays at equal intervals on a circle.

    With every argument at its default this is the shipped setup ``sim_circle``; other arguments
    build the layout from them.

    Args:
        center_xy: workspace centre in room coordinates (m).
        z: height of the workspace (table) plane (m).
        n_arrays: 1 to 8 (the paper's sensitivity analysis sweeps this; 4 by default).
        placement_radius_m: radius of the circle of array centres (0.3 m in the paper).
        array_radius_m: radius of each array (3.5 cm).
        mics_per_array: microphones per array (8).
        start_angle_rad: azimuth of the first array centre about the workspace centre. The default
            (45 deg) keeps the arrays off the robot's x axis (the paper's figure does not give it).
    """
    kw = dict(
        center_xy=center_xy,
        z=z,
        n_arrays=n_arrays,
        placement_radius_m=placement_radius_m,
        array_radius_m=array_radius_m,
        mics_per_array=mics_per_array,
        start_angle_rad=start_angle_rad,
    )
    if _is_default(kw, _SIM_DEFAULTS):
        return _shipped_geometry("sim_circle")
    centers = sim_centers(center_xy, z, n_arrays, placement_radius_m, start_angle_rad)
    return geometry_from_arrays(centers, array_radius_m, mics_per_array)


def real_layout(
    center_xy=(0.0, 0.0),
    z: float = 0.0,
    width_m: float = 1.2,
    depth_m: float = 0.6,
    array_radius_m: float = ARRAY_RADIUS_M,
    mics_per_array: int = MICS_PER_ARRAY,
) -> ArrayGeometry:
    """The real robot's layout: four arrays at the corners of a ``width_m`` x ``depth_m`` rectangle.

    Corners are ordered (-x, -y), (+x, -y), (+x, +y), (-x, +y) about ``center_xy``. With every
    argument at its default this is the shipped setup ``real_rectangle``; other arguments build
    the layout from them. A rig's own calibration is a setup file of its own
    (``audio.calibration.load_setup(path).geometry``).
    """
    kw = dict(
        center_xy=center_xy,
        z=z,
        width_m=width_m,
        depth_m=depth_m,
        array_radius_m=array_radius_m,
        mics_per_array=mics_per_array,
    )
    if _is_default(kw, _REAL_DEFAULTS):
        return _shipped_geometry("real_rectangle")
    centers = real_centers(center_xy, z, width_m, depth_m)
    return geometry_from_arrays(centers, array_radius_m, mics_per_array)
