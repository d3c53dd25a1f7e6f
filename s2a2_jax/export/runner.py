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

CPU latency (``benchmarks/export_latency.py`` measures it): torch's OpenMP threads busy-wait at
every operator's barrier by default; when a core is busy (the robot's other processes, the JAX
front-end's threads) the waiting thread burns its time slice and the policy runs several times
slower. Importing this module therefore sets
``OMP_WAIT_POLICY=PASSIVE`` unless already set, which only takes effect when torch is imported
*after* it (import the runner first, or export the variable in the robot's shell). On the CPU,
``from_exported`` also freezes the program and applies ``torch.jit.optimize_for_inference``
(oneDNN convolutions with pre-packed weights; checked against the plain program at load), and
warms it up so that the first ``select_action`` does not pay TorchScript's profiling runs.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from policies import compat  # noqa: E402 - stdlib only (no jax)
from s2a2_jax.export import twins as tw  # noqa: E402

ACOUSTIC_KEYS = ("spatial_map", "spectrogram")


class S2A2Policy:
    """A loaded export folder; see the module docstring."""

    def __init__(
        self, meta: dict, program, device: str = "cpu", seed: int = 0, frontend_device="cpu"
    ):
        self.meta = meta
        self.cfg = meta["config"]
        self.keys = [k for k in tw.OBS_KEY_ORDER if k in tw.obs_keys(self.cfg)]
        self.noise_shapes = {k: tuple(v) for k, v in meta["noise"].items()}
        self.device = torch.device(device)
        self.program = program.to(self.device) if hasattr(program, "to") else program
        self.generator = torch.Generator(device="cpu").manual_seed(seed)
        self.history = tw.ObsHistory(int(self.cfg["n_obs_steps"]))
        coeff = self.cfg.get("temporal_ensemble_coeff")
        self.ensembler = None
        if self.cfg["policy"] == "act" and coeff is not None:
            self.ensembler = tw.TemporalEnsembler(int(self.cfg["horizon"]), float(coeff))
        self.queue = tw.ActionQueue(int(self.cfg["n_action_steps"]), int(self.cfg["exec_start"]))
        self._frontend = None
        self._fe_state = None
        self._features: dict[str, np.ndarray] = {}
        if any(k in self.keys for k in ACOUSTIC_KEYS):
            self._frontend = _JaxFrontEnd(meta["audio"], meta["geometry"], frontend_device)
        self.reset()

    @classmethod
    def from_exported(
        cls,
        directory: str | Path,
        device: str = "cpu",
        seed: int = 0,
        *,
        threads: int | None = None,
        optimize: bool = True,
        warmup: bool = True,
        frontend_device: str = "cpu",
    ):
        """Loads ``policy.pt`` and ``config.json`` from an export folder.

        Args:
            directory: the folder ``export_run`` wrote.
            device: torch device for the policy (``"cpu"`` or ``"cuda"``).
            seed: seed of the sampler noise.
            threads: torch intra-op threads (process-wide ``torch.set_num_threads``); None
                keeps torch's setting (one per core).
            optimize: on the CPU, freeze + ``optimize_for_inference`` the program (kept only if
                it reproduces the plain program within 1e-4 on a test input).
            warmup: run the program (and the audio front-end) a few times at load.
            frontend_device: JAX platform of the audio front-end (``"cpu"``, ``"gpu"``).
        """
        d = Path(directory)
        for f in ("config.json", "policy.pt"):
            if not (d / f).is_file():
                raise ValueError(f"{d} is not an export folder: missing {f}")
        if threads is not None:
            if int(threads) < 1:
                raise ValueError(f"threads must be >= 1 or None, got {threads}")
            torch.set_num_threads(int(threads))
        meta = read_meta(d)
        dev = torch.device(device)
        example = _example_inputs(meta, dev)
        if dev.type == "cpu":
            program = torch.jit.load(str(d / "policy.pt"), map_location=device).eval()
            if optimize:
                program = _optimized(program, example)
        else:  # the CPU trace bakes in CPU tensor constants: re-trace the twin on the device
            program = _trace_on_device(d, meta, dev, example)
        pol = cls(meta, program, device=device, seed=seed, frontend_device=frontend_device)
        if warmup:
            pol.warmup(example)
        return pol

    def warmup(self, example=None, n: int = 2) -> None:
        """Runs the program ``n`` times (TorchScript profiles and specializes the graph over
        its first calls) and the audio front-end once, then :meth:`reset`."""
        example = _example_inputs(self.meta, self.device) if example is None else example
        with torch.no_grad():
            for _ in range(n):
                self.program(*example)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        if self._frontend is not None:
            self._frontend.update(self._fe_state, self._frontend.zero_window())
        self.reset()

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


def _example_inputs(meta: dict, device: torch.device) -> tuple[torch.Tensor, ...]:
    """Fixed pseudo-random inputs of the program's shapes (obs in [0, 1], noise N(0, 1))."""
    g = torch.Generator().manual_seed(0)
    obs = [torch.rand(s, generator=g) for s in meta["inputs"].values()]
    noise = [torch.randn(s, generator=g) for s in meta["noise"].values()]
    return tuple(x.to(device) for x in obs + noise)


def _optimized(program, example, tol: float = 1e-4):
    """``optimize_for_inference(freeze(program))`` if it reproduces ``program`` on ``example``
    within ``tol`` (max abs), else ``program`` (with a warning)."""
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            opt = torch.jit.optimize_for_inference(torch.jit.freeze(program))
            ref, out = program(*example), opt(*example)
        diff = float((ref - out).abs().max())
    except Exception as e:  # noqa: BLE001 - an optimization pass failing means "keep the plain"
        msg = f"optimize_for_inference failed ({type(e).__name__}: {e}); plain program"
        warnings.warn(msg, stacklevel=3)
        return program
    if not diff <= tol:  # also NaN
        msg = f"optimized program differs by {diff} > {tol}; using the plain program"
        warnings.warn(msg, stacklevel=3)
        return program
    return opt


def read_meta(directory: str | Path) -> dict:
    """An export folder's ``config.json``, its policy config in the current layout.

    Folders of an earlier readable format load: their config field names are upgraded
    (``policies.compat``), and :func:`load_twin` upgrades their weight names.

    Raises:
        ValueError: the folder's format is not readable (names the one found and the one
            expected).
    """
    meta = json.loads((Path(directory) / "config.json").read_text())
    layout = tw.format_layout(meta.get("format"))
    meta["config"] = compat.upgrade_config(meta["config"], layout)
    return meta


def load_twin(directory: str | Path, meta: dict | None = None) -> tw.ExportedPolicy:
    """The :class:`twins.ExportedPolicy` of an export folder rebuilt from ``model.safetensors``
    (weights of an earlier readable format renamed to the current layout), in eval mode.

    Args:
        directory: the export folder.
        meta: its :func:`read_meta` (read when None).
    """
    from safetensors.torch import load_file

    d = Path(directory)
    raw = json.loads((d / "config.json").read_text())
    meta = read_meta(d) if meta is None else meta
    layout = tw.format_layout(raw.get("format"))
    policy = str(meta["config"]["policy"])
    sd = {}
    for name, value in load_file(str(d / "model.safetensors")).items():
        head, _, path = name.partition(".")
        if head == "model":
            name = ".".join((head, *compat.upgrade_path(policy, path.split("."), layout)))
        sd[name] = value
    stats = json.loads((d / "norm_stats.json").read_text()) or None
    prog = tw.ExportedPolicy(meta["config"], stats)
    prog.load_state_dict(sd, strict=True)
    return prog.eval()


def _trace_on_device(d: Path, meta: dict, device: torch.device, example=None):
    """The twin rebuilt from ``model.safetensors`` and traced on ``device`` (e.g. cuda)."""
    prog = load_twin(d, meta).to(device)
    example = _example_inputs(meta, device) if example is None else example
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.jit.freeze(torch.jit.trace(prog, example, check_trace=False))


class _JaxFrontEnd:
    """The JAX audio front-end, jitted once on ``platform``'s first device (default the CPU);
    imported only when a condition needs it."""

    def __init__(self, audio: dict, geometry: dict, platform: str = "cpu"):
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
        try:
            self._dev = jax.devices(platform)[0]
        except RuntimeError as e:
            raise ValueError(f"frontend_device {platform!r} has no JAX device: {e}") from e
        self.device = f"{self._dev.platform}:{self._dev.device_kind}"
        self._update = jax.jit(self.fe.update)
        self._n_mics = geo.n_mics

    def init(self):
        import jax

        return jax.device_put(self.fe.init(None), self._dev)

    def zero_window(self) -> np.ndarray:
        """A silent (32, n_samples) window (for warm-up)."""
        return np.zeros((self._n_mics, self.config.n_samples), np.float32)

    def update(self, state, window):
        import jax

        self.fe.check_window(window)
        w = jax.device_put(np.asarray(window, np.float32), self._dev)
        state, feats = self._update(state, w)
        return state, {k: np.asarray(feats[k]) for k in ACOUSTIC_KEYS}
