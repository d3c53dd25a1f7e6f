"""Checks of the raw observations the robot runner receives (numpy only).

Every input is checked for dtype and finiteness, and the cameras for range, before anything is
computed, so a NaN from a sensor driver or a frame in the wrong scale fails with the key named
instead of producing NaN actions (the ensembler would carry them for a whole horizon) or finite
but wrong ones.

Camera frames (``rgb``): ``uint8`` and other integer frames are in 0..255 and divided by 255;
float frames must already be in [0, 1]. A float frame with values above 1 is refused rather
than guessed (a dark 0..255 frame and a bright [0, 1] one overlap).
"""

from __future__ import annotations

import numpy as np

#: Slack on the [0, 1] range of float camera frames (rounding of a float32 conversion).
RGB_FLOAT_SLACK = 1e-6


def check_numeric(key: str, x) -> np.ndarray:
    """``x`` as a float32 array, checked to be real, numeric and finite.

    Raises:
        ValueError: naming ``key``: a bool, complex, object or string dtype, or NaN/Inf
            values (their count and first position).
    """
    x = np.asarray(x)
    if x.dtype == bool or not (
        np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating)
    ):
        raise ValueError(f"obs[{key!r}] has dtype {x.dtype}; expected a real integer or float")
    x = x.astype(np.float32)
    bad = ~np.isfinite(x)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"obs[{key!r}] holds {int(bad.sum())} NaN/Inf values (first at index {first}; "
            "float32 overflow counts); refusing to act on them"
        )
    return x


def camera_frames(x) -> np.ndarray:
    """Camera frames as float32 in [0, 1]: integer frames (0..255) divided by 255, float
    frames checked to lie in [0, 1].

    Raises:
        ValueError: naming ``rgb``: a bad dtype, NaN/Inf, integers outside 0..255, or float
            values outside [0, 1] (says how to pass 0..255 frames).
    """
    raw = np.asarray(x)
    f = check_numeric("rgb", raw)
    lo, hi = (float(f.min()), float(f.max())) if f.size else (0.0, 0.0)
    if np.issubdtype(raw.dtype, np.integer):
        if lo < 0 or hi > 255:
            raise ValueError(
                f"obs['rgb'] is {raw.dtype} with values in [{lo:g}, {hi:g}]; integer frames "
                "must be in 0..255"
            )
        return f / np.float32(255.0)
    if lo < -RGB_FLOAT_SLACK or hi > 1 + RGB_FLOAT_SLACK:
        raise ValueError(
            f"obs['rgb'] is {raw.dtype} with values in [{lo:g}, {hi:g}]; float frames must be "
            "in [0, 1] (pass 0..255 frames as uint8, or divide them by 255)"
        )
    return np.clip(f, 0.0, 1.0)


def check_input(key: str, x) -> np.ndarray:
    """One runner observation (``rgb``, ``state``, ``spatial_map``, ``spectrogram`` or
    ``audio``) checked and as float32 (:func:`camera_frames` for ``rgb``, else
    :func:`check_numeric`)."""
    return camera_frames(x) if key == "rgb" else check_numeric(key, x)
