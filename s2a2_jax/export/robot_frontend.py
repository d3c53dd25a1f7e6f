"""The robot runner's audio front-end: which front-end config and array geometry an exported
policy computes its acoustic features with (the training one, or a requested one checked
against it; the rig's calibration), and the JAX front-end itself, jitted on one device.
Imported by ``s2a2_jax.export.runner``; jax is imported only when a front-end is built."""

from __future__ import annotations

import warnings

import numpy as np

from s2a2_jax import frontend_record  # numpy only (no jax)

#: The policy inputs the front-end computes.
ACOUSTIC_KEYS = ("spatial_map", "spectrogram")


def resolve_frontend(
    meta: dict, frontend=None, setup=None, *, allow_mismatch: bool = False
) -> tuple[dict, dict]:
    """The front-end config and geometry (record dicts) a runner of ``meta`` computes with.

    Args:
        meta: an export folder's ``config.json``.
        frontend, setup: as in :class:`S2A2Policy`.
        allow_mismatch: accept a requested front-end other than the training one (warns).

    Returns:
        ``(audio, geometry)``: the record dicts (``s2a2_jax.frontend_record``).

    Raises:
        ValueError: the requested front-end differs from the training one (both named, with the
            differing fields) and ``allow_mismatch`` is False; a setup whose array counts or
            rate differ from the training geometry's.
    """
    trained = meta["audio"]
    audio = trained
    if frontend is not None:
        name, requested = _requested_audio(frontend, trained)
        trained_name = f"training ({frontend_record.preset_name(trained)})"
        diff = frontend_record.check_same_frontend(
            requested,
            trained,
            allow_mismatch=allow_mismatch,
            requested_name=f"requested ({name})",
            trained_name=trained_name,
        )
        if diff:
            warnings.warn(
                f"running the {name} front-end on a policy trained with the {trained_name} "
                f"front-end (differing fields {sorted(diff)}), as asked",
                stacklevel=3,
            )
        audio = requested
    geometry = meta["geometry"]
    if setup is not None:
        rig = frontend_record.rig_setup(setup, geometry, int(audio["fs_hz"]))
        geometry = frontend_record.geometry_dict(rig.geometry)
    return audio, geometry


def _load_setup(setup):
    """``setup`` as an ``audio.calibration.Setup`` (None stays None; a file or a shipped
    setup's name is read and validated)."""
    if setup is None:
        return None
    from audio import calibration

    return setup if isinstance(setup, calibration.Setup) else calibration.load_setup(setup)


def _requested_audio(frontend, trained: dict) -> tuple[str, dict]:
    """``(name, audio dict)`` of a requested front-end (preset name, AudioConfig or dict);
    a preset takes the training map and spectrogram sizes."""
    if isinstance(frontend, str):
        from audio import frontend as fe_lib

        sizes = {k: trained[k] for k in ("map_height", "map_width", "spec_height", "spec_width")}
        cfg = fe_lib.AudioConfig.preset(frontend)
        return f"'{frontend}' preset", {**frontend_record.audio_dict(cfg), **sizes}
    if isinstance(frontend, dict):
        return "given", dict(frontend)
    return "given", frontend_record.audio_dict(frontend)


class _JaxFrontEnd:
    """The JAX audio front-end, jitted once on ``platform``'s first device (default the CPU);
    imported only when a condition needs it."""

    def __init__(self, audio: dict, geometry: dict, platform: str = "cpu"):
        import jax

        from audio import frontend

        self.config = frontend_record.audio_config(audio)
        geo = frontend_record.geometry(geometry)
        self.fe = frontend.FrontEnd(self.config, geo)
        if platform == "auto":
            platform = jax.default_backend()
        try:
            self._dev = jax.devices(platform)[0]
        except RuntimeError as e:
            raise ValueError(f"frontend_device {platform!r} has no JAX device: {e}") from e
        self.device = f"{self._dev.platform}:{self._dev.device_kind}"
        self._update = jax.jit(self.fe.update)
        self.n_mics = geo.n_mics

    def init(self):
        import jax

        return jax.device_put(self.fe.init(None), self._dev)

    def zero_window(self) -> np.ndarray:
        """A silent (32, n_samples) window (for warm-up)."""
        return np.zeros((self.n_mics, self.config.n_samples), np.float32)

    def update(self, state, window):
        import jax

        self.fe.check_window(window)
        w = jax.device_put(np.asarray(window, np.float32), self._dev)
        state, feats = self._update(state, w)
        return state, {k: np.asarray(feats[k]) for k in ACOUSTIC_KEYS}
