"""Export safety checks (numpy and the standard library only): an export never replaces a
folder it did not write, and never ships a program whose actions disagree with the JAX policy.

Every export folder holds :data:`EXPORT_MARKER`; :func:`check_replaceable` lets an export go
only into a new folder, an empty one, or a previous export (recognized by that marker), so
pointing ``--export-dir`` at a run folder or a dataset fails instead of deleting it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

#: The file every export folder holds; only a folder holding it is ever replaced by an export.
EXPORT_MARKER = ".s2a2-export"
#: The largest torch-vs-JAX action difference an export accepts, relative to
#: ``max(1, max |action|)`` (the float32 twins agree to about 1e-5 in tests).
PARITY_TOL = 1e-3


def check_replaceable(dest: str | os.PathLike) -> None:
    """Checks that an export may be written to ``dest``: it does not exist, is an empty folder,
    or is an export folder (it holds :data:`EXPORT_MARKER`).

    Raises:
        ValueError: ``dest`` is a file or a link, or a non-empty folder that is not an export
            (a run folder, a dataset...), naming it; nothing is deleted.
    """
    dest = Path(dest)
    if not dest.exists() and not dest.is_symlink():
        return
    if dest.is_symlink() or not dest.is_dir():
        raise ValueError(f"export destination {dest} exists and is not a folder; not replacing it")
    if (dest / EXPORT_MARKER).is_file() or not any(dest.iterdir()):
        return
    raise ValueError(
        f"export destination {dest} is a non-empty folder that is not an export (no "
        f"{EXPORT_MARKER} marker); refusing to replace it: pick a new or empty --export-dir"
    )


def write_marker(folder: str | os.PathLike, info: dict) -> None:
    """Writes :data:`EXPORT_MARKER` (``info`` as JSON) into an export folder being built."""
    (Path(folder) / EXPORT_MARKER).write_text(json.dumps(info))


def check_parity(torch_out, jax_out, tol: float = PARITY_TOL) -> float:
    """The max abs difference of the torch and JAX actions, checked finite and within
    ``tol * max(1, max |jax_out|)`` (actions are in robot units).

    Args:
        torch_out: (B, horizon, d_action) actions of the torch program.
        jax_out: the same of the JAX policy, same inputs and noise.
        tol: relative tolerance.

    Returns:
        The max abs difference.

    Raises:
        ValueError: an output is not finite (NaN/Inf parameters or statistics), or the two
            differ by more than the tolerance.
    """
    torch_out, jax_out = np.asarray(torch_out), np.asarray(jax_out)
    if not np.all(np.isfinite(jax_out)):
        raise ValueError(
            "export check failed: the JAX policy returns non-finite actions (NaN/Inf parameters "
            "or normalization statistics in the checkpoint?); nothing was written"
        )
    if not np.all(np.isfinite(torch_out)):
        raise ValueError(
            "export check failed: the torch program returns non-finite actions; nothing was written"
        )
    diff = float(np.max(np.abs(torch_out - jax_out)))
    limit = tol * max(1.0, float(np.max(np.abs(jax_out))))
    if not diff <= limit:
        raise ValueError(
            f"export check failed: torch_vs_jax_max_abs {diff:.3g} > tolerance {limit:.3g}; "
            "nothing was written"
        )
    return diff
