"""Robot-side runner: raw sensors -> audio front-end -> exported torch policy -> next action.

Usage on the robot::

    policy = S2A2Policy.from_exported("export/")
    policy.reset()
    while True:
        action = policy.select_action({
            "rgb": frames,        # (n_cams, H, W, 3) uint8 (or float in [0, 1])
            "audio": window,      # (32, 16000) float: the latest 1.0 s, 32 microphones
            "state": state,       # (9,) float
        })                        # -> (d_action,) float32 numpy, robot units

The acoustic features (spatial map, spectrogram) are computed by the JAX front-end
(``audio.frontend.FrontEnd`` with the ``real`` preset stored in ``config.json``, on the CPU) when
the condition uses them; ``"audio"`` may be left out of a call to reuse the last features (the
paper updates audio at 10 Hz while acting at 30 Hz). Precomputed ``"spatial_map"`` /
``"spectrogram"`` may be passed instead of ``"audio"``. Only the front-end needs jax: a
``baseline`` policy runs with torch alone.

Execution follows the policy: ACT with temporal ensembling predicts a chunk at every call, the
others plan a chunk and execute ``n_action_steps`` of it (starting at ``exec_start``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from s2a2_jax.export import torch_modules as tm

ACOUSTIC_KEYS = ("spatial_map", "spectrogram")


class S2A2Policy:
    """A loaded export folder; see the module docstring."""

    def __init__(self, meta: dict, program, device: str = "cpu", seed: int = 0):
        self.meta = meta
        self.cfg = meta["config"]
        self.keys = [k for k in tm.OBS_KEY_ORDER if k in tm.obs_keys(self.cfg)]
        self.noise_shapes = {k: tuple(v) for k, v in meta["noise"].items()}
        self.device = torch.device(device)
        self.program = program.to(self.device) if hasattr(program, "to") else program
        self.generator = torch.Generator(device="cpu").manual_seed(seed)
        self.history = tm.ObsHistory(int(self.cfg["n_obs_steps"]))
        coeff = self.cfg.get("temporal_ensemble_coeff")
        self.ensembler = None
        if self.cfg["policy"] == "act" and coeff is not None:
            self.ensembler = tm.TemporalEnsembler(int(self.cfg["horizon"]), float(coeff))
        self.queue = tm.ActionQueue(int(self.cfg["n_action_steps"]), int(self.cfg["exec_start"]))
        self._frontend = None
        self._fe_state = None
        self._features: dict[str, np.ndarray] = {}
        if any(k in self.keys for k in ACOUSTIC_KEYS):
            self._frontend = _JaxFrontEnd(meta["audio"], meta["geometry"])
        self.reset()

    @classmethod
    def from_exported(cls, directory: str | Path, device: str = "cpu", seed: int = 0):
        """Loads ``policy.pt`` and ``config.json`` from an export folder.

        Args:
            directory: the folder ``export_run`` wrote.
            device: torch device for the policy (``"cpu"`` or ``"cuda"``).
            seed: seed of the sampler noise.
        """
        d = Path(directory)
        for f in ("config.json", "policy.pt"):
            if not (d / f).is_file():
                raise ValueError(f"{d} is not an export folder: missing {f}")
        meta = json.loads((d / "config.json").read_text())
        if torch.device(device).type == "cpu":
            program = torch.jit.load(str(d / "policy.pt"), map_location=device).eval()
        else:  # the CPU trace bakes in CPU tensor constants: re-trace the twin on the device
            program = _trace_on_device(d, meta, torch.device(device))
        return cls(meta, program, device=device, seed=seed)

    def reset(self) -> None:
        """Starts a new episode (clears history, queue, ensembler and the NMF warm start)."""
        self.history.reset()
        self.queue.reset()
        if self.ensembler is not None:
            self.ensembler.reset()
        self._features = {}
        if self._frontend is not None:
            self._fe_state = self._frontend.init()

    # ------------------------------------------------------------------------------------
    def _single_obs(self, obs: dict) -> dict[str, torch.Tensor]:
        out = {}
        if self._frontend is not None and "audio" in obs:
            self._fe_state, feats = self._frontend.update(self._fe_state, obs["audio"])
            self._features = {k: feats[k] for k in ACOUSTIC_KEYS}
        for k in self.keys:
            if k in obs:
                x = np.asarray(obs[k])
            elif k in self._features:
                x = self._features[k]
            else:
                need = "'audio' (or the feature itself)" if k in ACOUSTIC_KEYS else repr(k)
                raise ValueError(
                    f"observation lacks {need}, which condition {self.cfg['condition']!r} needs; "
                    f"got keys {sorted(obs)}"
                )
            if k == "rgb" and x.dtype == np.uint8:
                x = x.astype(np.float32) / 255.0
            want = tuple(self.meta["inputs"][k][2:])
            if tuple(x.shape) != want:
                raise ValueError(f"obs[{k!r}] has shape {tuple(x.shape)}, expected {want}")
            out[k] = torch.from_numpy(np.asarray(x, np.float32)).unsqueeze(0)
        return out

    def _noise(self) -> list[torch.Tensor]:
        return [
            torch.randn(s, generator=self.generator, dtype=torch.float32).to(self.device)
            for s in self.noise_shapes.values()
        ]

    def predict_chunk(self, hist: dict[str, torch.Tensor], noise=None) -> torch.Tensor:
        """(1, horizon, d_action) actions (robot units) from ``{key: (1, T_obs, ...)}``."""
        noise = self._noise() if noise is None else noise
        inputs = [hist[k].to(self.device) for k in self.keys] + list(noise)
        with torch.no_grad():
            return self.program(*inputs).float().cpu()

    def select_action(self, obs: dict) -> np.ndarray:
        """The next action (d_action,) float32 for one time step of raw observations."""
        hist = self.history.push(self._single_obs(obs))
        if self.ensembler is not None:
            return self.ensembler.update(self.predict_chunk(hist))[0].numpy()
        if self.queue.empty:
            self.queue.push(self.predict_chunk(hist))
        return self.queue.pop()[0].numpy()


def _trace_on_device(d: Path, meta: dict, device: torch.device):
    """The twin rebuilt from ``model.safetensors`` and traced on ``device`` (e.g. cuda)."""
    from safetensors.torch import load_file

    stats = json.loads((d / "norm_stats.json").read_text()) or None
    prog = tm.ExportedPolicy(meta["config"], stats)
    prog.load_state_dict(load_file(str(d / "model.safetensors")), strict=True)
    prog = prog.to(device).eval()
    shapes = [*meta["inputs"].values(), *meta["noise"].values()]
    example = tuple(torch.zeros(s, device=device) for s in shapes)
    with torch.no_grad():
        return torch.jit.trace(prog, example, check_trace=False)


class _JaxFrontEnd:
    """The JAX audio front-end (CPU), jitted once; imported only when a condition needs it."""

    def __init__(self, audio: dict, geometry: dict):
        import jax

        from audio import arrays, frontend

        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in audio.items()}
        self.config = frontend.AudioConfig(**kw)
        geo = arrays.ArrayGeometry(
            mic_pos=np.asarray(geometry["mic_pos"]),
            centers=np.asarray(geometry["centers"]),
            n_arrays=int(geometry["n_arrays"]),
            mics_per_array=int(geometry["mics_per_array"]),
        )
        self.fe = frontend.FrontEnd(self.config, geo)
        self._cpu = jax.devices("cpu")[0]
        self._update = jax.jit(self.fe.update)

    def init(self):
        import jax

        return jax.device_put(self.fe.init(None), self._cpu)

    def update(self, state, window):
        import jax

        self.fe.check_window(window)
        w = jax.device_put(np.asarray(window, np.float32), self._cpu)
        state, feats = self._update(state, w)
        return state, {k: np.asarray(feats[k]) for k in ACOUSTIC_KEYS}
