"""The record of the acoustic features a policy is trained on: front-end config and array geometry.

A record is a JSON-ready dict that travels dataset -> checkpoint -> export folder -> runner::

    {"audio": {<every field of audio.frontend.AudioConfig>},
     "geometry": {"mic_pos": [[x, y, z], ...], "centers": [[x, y, z], ...],
                  "n_arrays": 4, "mics_per_array": 8},
     "setup": "sim_circle",          # the setup file the geometry came from, or None
     "source": "dataset"}            # where the record was taken from (a note for readers)

``dataset.json`` holds one under ``"frontend"`` (collection writes the pipeline's, the demo import
the ``real`` preset's with the rig's calibration); a dataset written before records existed is
read as the simulator's defaults (:func:`of_dataset`, with a note saying so). The checkpoint
meta carries it as ``"frontend"``, an export folder's ``config.json`` as ``"audio"`` and
``"geometry"``.

Standard library and numpy at import (the robot runner reads records without jax);
:func:`audio_config` and :func:`geometry` import ``audio`` on use.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

#: The setup the simulator's collection uses (``audio.arrays.sim_layout()``).
SIM_SETUP = "sim_circle"
#: Note attached to a record assumed for a dataset or checkpoint that holds none.
ASSUMED_NOTE = (
    "no front-end record stored (written before records existed): assumed the simulator's "
    "defaults (the 'sim' preset, the sim_circle layout)"
)


def _jsonable(v: Any) -> Any:
    if isinstance(v, tuple | list):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def make(config, geometry, setup: str | None = None, source: str = "") -> dict[str, Any]:
    """A record of an ``audio.frontend.AudioConfig`` and an ``audio.arrays.ArrayGeometry``.

    Args:
        config: the front-end config the features are (to be) computed with.
        geometry: the microphone arrays, in the front-end's microphone order.
        setup: the name of the setup file the geometry came from, if any.
        source: where the record comes from (free text for readers).
    """
    return {
        "audio": audio_dict(config),
        "geometry": geometry_dict(geometry),
        "setup": setup,
        "source": source,
    }


def geometry_dict(geometry) -> dict[str, Any]:
    """An ``audio.arrays.ArrayGeometry`` as a record's JSON-ready ``"geometry"`` dict."""
    return {
        "mic_pos": np.asarray(geometry.mic_pos, np.float64).tolist(),
        "centers": np.asarray(geometry.centers, np.float64).tolist(),
        "n_arrays": int(geometry.n_arrays),
        "mics_per_array": int(geometry.mics_per_array),
    }


def audio_dict(config) -> dict[str, Any]:
    """An ``audio.frontend.AudioConfig`` as a record's JSON-ready ``"audio"`` dict."""
    return {k: _jsonable(v) for k, v in dataclasses.asdict(config).items()}


def sim_default(image_size: int, source: str = "assumed") -> dict[str, Any]:
    """The simulator's record at ``image_size`` px (what collection uses by default), with
    :data:`ASSUMED_NOTE` as its note."""
    from audio import arrays, frontend

    cfg = dataclasses.replace(
        frontend.AudioConfig.preset("sim"),
        map_height=int(image_size),
        map_width=int(image_size),
        spec_height=int(image_size),
        spec_width=int(image_size),
    )
    rec = make(cfg, arrays.sim_layout(), SIM_SETUP, source)
    rec["note"] = ASSUMED_NOTE
    return rec


def of_dataset(meta: dict[str, Any]) -> dict[str, Any]:
    """The record of a ``dataset.json`` (``meta["frontend"]``), or, for a dataset written
    before records existed, :func:`sim_default` at its ``image_size`` (with the note)."""
    rec = meta.get("frontend")
    if rec is None:
        return sim_default(int(meta["image_size"]), source="dataset (no record)")
    check(rec, "dataset.json frontend record")
    return dict(rec)


def check(rec: Any, what: str = "front-end record") -> None:
    """Raises ValueError unless ``rec`` has the keys of a record (``audio``, ``geometry``)."""
    if not isinstance(rec, dict) or not isinstance(rec.get("audio"), dict):
        raise ValueError(f"{what} must be a dict with 'audio' and 'geometry', got {rec!r:.200}")
    geo = rec.get("geometry")
    need = ("mic_pos", "centers", "n_arrays", "mics_per_array")
    if not isinstance(geo, dict) or any(k not in geo for k in need):
        raise ValueError(f"{what}: 'geometry' must hold {list(need)}, got {geo!r:.200}")


def audio_config(audio: dict[str, Any]):
    """The ``audio.frontend.AudioConfig`` of a record's ``"audio"`` dict.

    Raises:
        ValueError: a field this version's AudioConfig does not have (named).
    """
    from audio import frontend

    names = {f.name for f in dataclasses.fields(frontend.AudioConfig)}
    extra = sorted(set(audio) - names)
    if extra:
        raise ValueError(f"front-end record has fields {extra} that AudioConfig lacks")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in audio.items()}
    return frontend.AudioConfig(**kw)


def geometry(geo: dict[str, Any]):
    """The ``audio.arrays.ArrayGeometry`` of a record's ``"geometry"`` dict."""
    from audio import arrays

    return arrays.ArrayGeometry(
        mic_pos=np.asarray(geo["mic_pos"], np.float64),
        centers=np.asarray(geo["centers"], np.float64),
        n_arrays=int(geo["n_arrays"]),
        mics_per_array=int(geo["mics_per_array"]),
    )


def differing_fields(a: dict[str, Any], b: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{field: (a's value, b's value)}`` for every front-end field where two ``"audio"``
    dicts differ (a field missing on one side shows as None there)."""
    out = {}
    for k in sorted(set(a) | set(b)):
        va, vb = _jsonable(a.get(k)), _jsonable(b.get(k))
        if va != vb:
            out[k] = (va, vb)
    return out


def check_same_frontend(
    requested: dict[str, Any],
    trained: dict[str, Any],
    *,
    allow_mismatch: bool = False,
    requested_name: str = "requested",
    trained_name: str = "training",
) -> dict[str, tuple[Any, Any]]:
    """Checks that a runner's requested front-end is the policy's training front-end.

    Args:
        requested: the ``"audio"`` dict asked for.
        trained: the policy's ``"audio"`` dict (from its export).
        allow_mismatch: return the differences instead of raising.
        requested_name, trained_name: names of the two configs in the message.

    Returns:
        The differing fields (``{}`` when equal).

    Raises:
        ValueError: they differ and ``allow_mismatch`` is False; names both configs and every
            differing field with its two values.
    """
    diff = differing_fields(requested, trained)
    if diff and not allow_mismatch:
        rows = "; ".join(
            f"{k}: {requested_name} {va!r} vs {trained_name} {vb!r}" for k, (va, vb) in diff.items()
        )
        raise ValueError(
            f"the {requested_name} front-end differs from the policy's {trained_name} front-end "
            f"in {len(diff)} fields ({rows}); the policy would see features normalized "
            "differently from those it was trained on. Pass the override "
            "(allow_frontend_mismatch=True / --allow-frontend-mismatch) to run it anyway"
        )
    return diff


#: The file of an export folder holding the rig's calibration it was exported for
#: (``train.py --stage export --setup PATH``); the runner takes its geometry by default.
RIG_SETUP_FILE = "setup.json"


def rig_setup(setup, geometry: dict[str, Any], fs_hz: int):
    """A rig's calibration, checked against the policy's training geometry and rate.

    The calibration replaces the geometry (array positions, rotations, microphone order) the
    features are computed with, never the front-end config (the normalization).

    Args:
        setup: an ``audio.calibration.Setup``, a setup file or a shipped setup's name.
        geometry: the policy's training ``"geometry"`` dict.
        fs_hz: the rate of the policy's front-end.

    Returns:
        The ``audio.calibration.Setup``.

    Raises:
        FileNotFoundError: no such setup file (its path named).
        ValueError: an unreadable or invalid setup (the cause named), or one whose array
            counts or rate are not the policy's.
    """
    from audio import calibration

    if not isinstance(setup, calibration.Setup):
        setup = calibration.load_setup(setup)
    g = setup.geometry
    for what, got, want in (
        ("n_arrays", g.n_arrays, int(geometry["n_arrays"])),
        ("mics_per_array", g.mics_per_array, int(geometry["mics_per_array"])),
        ("fs_hz", setup.fs_hz, int(fs_hz)),
    ):
        if got != want:
            raise ValueError(
                f"setup {setup.name!r} has {what}={got}; the policy was trained with {want}"
            )
    return setup


def preset_name(audio: dict[str, Any]) -> str:
    """``"sim"`` or ``"real"`` when ``audio`` equals that preset up to the map and
    spectrogram sizes, else ``"custom"`` (for messages and logs)."""
    from audio import frontend

    sizes = ("map_height", "map_width", "spec_height", "spec_width")
    for name in ("sim", "real"):
        ref = audio_dict(frontend.AudioConfig.preset(name))
        if not {k for k in differing_fields(audio, ref) if k not in sizes}:
            return name
    return "custom"
