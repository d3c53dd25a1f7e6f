"""Microphone-array geometry: the simulated circle layout and the real robot's rectangle layout.

All positions are world (room) coordinates in metres. Microphones are ordered array by array:
``mic_pos[a * mics_per_array + m]`` is microphone ``m`` of array ``a``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: Paper, audio parameter table: circular 8-microphone arrays of radius 3.5 cm.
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


def circular_array(center, radius_m: float = ARRAY_RADIUS_M, n_mics: int = MICS_PER_ARRAY):
    """(n_mics, 3) positions of a horizontal circular array, microphone 0 on the +x axis."""
    center = np.asarray(center, dtype=np.float64)
    if center.shape != (3,):
        raise ValueError(f"center must have shape (3,), got {center.shape}")
    if not radius_m > 0:
        raise ValueError(f"radius_m must be > 0, got {radius_m}")
    if n_mics < 2:
        raise ValueError(f"n_mics must be >= 2, got {n_mics}")
    phi = 2 * np.pi * np.arange(n_mics) / n_mics
    return center + radius_m * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=-1)


def _from_centers(centers, radius_m, mics_per_array) -> ArrayGeometry:
    centers = np.asarray(centers, dtype=np.float64)
    mic_pos = np.concatenate([circular_array(c, radius_m, mics_per_array) for c in centers])
    return ArrayGeometry(mic_pos, centers, len(centers), mics_per_array)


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
    if not 1 <= int(n_arrays) <= 8:
        raise ValueError(f"n_arrays must be in 1..8, got {n_arrays}")
    center_xy = np.asarray(center_xy, dtype=np.float64)
    if center_xy.shape != (2,):
        raise ValueError(f"center_xy must have 2 entries, got shape {center_xy.shape}")
    ang = start_angle_rad + 2 * np.pi * np.arange(n_arrays) / n_arrays
    centers = np.stack(
        [
            center_xy[0] + placement_radius_m * np.cos(ang),
            center_xy[1] + placement_radius_m * np.sin(ang),
            np.full(n_arrays, float(z)),
        ],
        axis=-1,
    )
    return _from_centers(centers, array_radius_m, mics_per_array)


def real_layout(
    center_xy=(0.0, 0.0),
    z: float = 0.0,
    width_m: float = 1.2,
    depth_m: float = 0.6,
    array_radius_m: float = ARRAY_RADIUS_M,
    mics_per_array: int = MICS_PER_ARRAY,
) -> ArrayGeometry:
    """The real robot's layout: four arrays at the corners of a ``width_m`` x ``depth_m`` rectangle.

    Corners are ordered (-x, -y), (+x, -y), (+x, +y), (-x, +y) about ``center_xy``.
    """
    if not (width_m > 0 and depth_m > 0):
        raise ValueError(f"width_m and depth_m must be > 0, got {width_m}, {depth_m}")
    cx, cy = (float(v) for v in center_xy)
    hx, hy = width_m / 2, depth_m / 2
    centers = np.array(
        [[cx - hx, cy - hy, z], [cx + hx, cy - hy, z], [cx + hx, cy + hy, z], [cx - hx, cy + hy, z]]
    )
    return _from_centers(centers, array_radius_m, mics_per_array)
