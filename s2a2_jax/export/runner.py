"""Robot-side runner: raw sensors -> audio front-end -> exported torch policy -> next action.

Usage on the robot::

    policy = S2A2Policy.from_exported("export/")
    policy.reset()
    while True:
        action = policy.select_action({
            "rgb": frames,        # (n_cams, H, W, 3) uint8/int 0..255 (or float in [0, 1])
            "audio": window,      # (32, 16000) float: the latest 1.0 s, 32 microphones
            "state": state,       # (9,) float
        })                        # -> (d_action,) float32 numpy, robot units

The acoustic features (spatial map, spectrogram) are computed by the JAX front-end
(``audio.frontend.FrontEnd`` on the CPU) with exactly the front-end config the policy was trained
with (``config.json``'s ``"audio"``; asking for another one is an error unless overridden) and
the training geometry or the rig's calibration (``setup=``) when the condition uses them;
``"audio"`` may be left out of a call to reuse the last features (the paper updates audio at
10 Hz while acting at 30 Hz). Precomputed ``"spatial_map"`` /
``"spectrogram"`` may be passed instead of ``"audio"``. Only the front-end needs jax: a
``baseline`` policy runs with torch alone.

Execution follows the policy: ACT with temporal ensembling predicts a chunk at every call, the
others plan a chunk and execute ``n_action_steps`` of it (starting at ``exec_start``);
``chunk_steps=ROBOT_CHUNK_STEPS`` is the paper's robot setting (30 actions per chunk, no
ensembling). Audio windows may come from an ``audio.capture`` source (:meth:`S2A2Policy.
attach_source`, :meth:`S2A2Policy.read_audio`); ``s2a2_jax.export.planner`` runs the 30 Hz loop
with the next chunk planned on a worker thread.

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

import argparse
import json
import os
import sys
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from policies import compat  # noqa: E402 - stdlib only (no jax)
from s2a2_jax import frontend_record  # noqa: E402 - numpy only (no jax)
from s2a2_jax.export import inputs  # noqa: E402 - numpy only
from s2a2_jax.export import twins as tw  # noqa: E402
from s2a2_jax.export.robot_frontend import (  # noqa: E402 - numpy only (jax when built)
    ACOUSTIC_KEYS,
    _JaxFrontEnd,
    _load_setup,
    resolve_frontend,
)

#: The paper's robot setting for ACT: no temporal ensembling, 30 actions executed per chunk
#: (``chunk_steps=ROBOT_CHUNK_STEPS``).
ROBOT_CHUNK_STEPS = 30
#: The front-end presets ``--frontend`` names (``audio.frontend.AudioConfig.preset``).
FRONTEND_PRESETS = ("sim", "real")


def resolve_device(device: str) -> str:
    """``"auto"``: ``"cuda"`` when torch sees a GPU, else ``"cpu"``; other names unchanged."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


class S2A2Policy:
    """A loaded export folder; see the module docstring.

    Args:
        meta: the folder's :func:`read_meta`.
        program: the torch program (raw observations + noise -> action chunk).
        device: torch device of the program (``"auto"``: CUDA when present).
        seed: seed of the sampler noise.
        frontend_device: JAX platform of the audio front-end (``"auto"``: JAX's default).
        frontend: the front-end asked for: None (the policy's training front-end, from
            ``meta["audio"]``), a preset name (``"sim"``, ``"real"``; at the policy's map and
            spectrogram sizes), an ``audio.frontend.AudioConfig`` or its dict. Anything but the
            training front-end is a ValueError naming both configs and the differing fields,
            unless ``allow_frontend_mismatch``.
        setup: the rig's calibration (an ``audio.calibration.Setup``, a setup file or a
            shipped setup's name): replaces the training geometry (array positions, rotations,
            microphone order), never the front-end config. Its array counts and rate must be
            the policy's. None: the training geometry (:meth:`from_exported` takes the
            folder's ``setup.json`` then, when the export carries one).
        allow_frontend_mismatch: run a front-end other than the training one (warns).
        chunk_steps: execute this many actions of each planned chunk (from ``exec_start``)
            instead of the policy's own execution (ACT: no temporal ensembling then);
            :data:`ROBOT_CHUNK_STEPS` is the paper's robot setting.
    """

    def __init__(
        self,
        meta: dict,
        program,
        device: str = "cpu",
        seed: int = 0,
        frontend_device="cpu",
        *,
        frontend=None,
        setup=None,
        allow_frontend_mismatch: bool = False,
        chunk_steps: int | None = None,
    ):
        self.meta = meta
        self.cfg = meta["config"]
        self.keys = [k for k in tw.OBS_KEY_ORDER if k in tw.obs_keys(self.cfg)]
        self.noise_shapes = {k: tuple(v) for k, v in meta["noise"].items()}
        self.device = torch.device(resolve_device(device))
        self.program = program.to(self.device) if hasattr(program, "to") else program
        self.generator = torch.Generator(device="cpu").manual_seed(seed)
        self.history = tw.ObsHistory(int(self.cfg["n_obs_steps"]))
        coeff = self.cfg.get("temporal_ensemble_coeff")
        self.ensembler = None
        horizon, start = int(self.cfg["horizon"]), int(self.cfg["exec_start"])
        if chunk_steps is None:
            if self.cfg["policy"] == "act" and coeff is not None:
                self.ensembler = tw.TemporalEnsembler(horizon, float(coeff))
            chunk_steps = int(self.cfg["n_action_steps"])
        elif not 1 <= int(chunk_steps) <= horizon - start:
            raise ValueError(
                f"chunk_steps={chunk_steps} must be in 1..{horizon - start} (horizon {horizon} "
                f"minus exec_start {start} of this {self.cfg['policy']} policy)"
            )
        self.chunk_steps = int(chunk_steps)
        self.queue = tw.ActionQueue(self.chunk_steps, start)
        #: The rig's ``audio.calibration.Setup`` the features use (None: training geometry).
        self.setup = _load_setup(setup)
        self.audio, self.geometry = resolve_frontend(
            meta, frontend, self.setup, allow_mismatch=allow_frontend_mismatch
        )
        self.source = None
        self._frontend = None
        self._fe_state = None
        self._features: dict[str, np.ndarray] = {}
        if any(k in self.keys for k in ACOUSTIC_KEYS):
            self._frontend = _JaxFrontEnd(self.audio, self.geometry, frontend_device)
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
        frontend=None,
        setup=None,
        allow_frontend_mismatch: bool = False,
        chunk_steps: int | None = None,
    ):
        """Loads ``policy.pt`` and ``config.json`` from an export folder.

        ``frontend``, ``setup``, ``allow_frontend_mismatch`` and ``chunk_steps`` are those of
        :class:`S2A2Policy` (the front-end is checked before the program is loaded). With
        ``setup=None``, the rig's calibration the folder was exported for
        (``frontend_record.RIG_SETUP_FILE``, written by ``train.py --stage export --setup``)
        replaces the training geometry when the folder holds one.

        Args:
            directory: the folder ``export_run`` wrote.
            device: torch device for the policy (``"cpu"``, ``"cuda"``, ``"auto"``: CUDA when
                present).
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
        if setup is None and (d / frontend_record.RIG_SETUP_FILE).is_file():
            setup = d / frontend_record.RIG_SETUP_FILE
        setup = _load_setup(setup)
        resolve_frontend(meta, frontend, setup, allow_mismatch=allow_frontend_mismatch)
        device = resolve_device(device)
        dev = torch.device(device)
        example = _example_inputs(meta, dev)
        if dev.type == "cpu":
            program = torch.jit.load(str(d / "policy.pt"), map_location=device).eval()
            if optimize:
                program = _optimized(program, example)
        else:  # the CPU trace bakes in CPU tensor constants: re-trace the twin on the device
            program = _trace_on_device(d, meta, dev, example)
        pol = cls(
            meta,
            program,
            device=device,
            seed=seed,
            frontend_device=frontend_device,
            frontend=frontend,
            setup=setup,
            allow_frontend_mismatch=allow_frontend_mismatch,
            chunk_steps=chunk_steps,
        )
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
    @property
    def frontend_config(self):
        """The ``audio.frontend.AudioConfig`` the runner computes features with (None when the
        condition uses no acoustic feature)."""
        return None if self._frontend is None else self._frontend.config

    def update_audio(self, window) -> dict[str, np.ndarray]:
        """Computes the acoustic features of one window and holds them for the next actions.

        Args:
            window: (n_mics, n_samples) float, the front-end's microphone order (a source's
                window; see ``audio.capture``).

        Returns:
            ``{"spatial_map": (H, W, C), "spectrogram": (H, W)}`` float32 (``{}`` for a
            condition without acoustic features).
        """
        if self._frontend is None:
            return {}
        window = inputs.check_input("audio", window)
        self._fe_state, feats = self._frontend.update(self._fe_state, window)
        self._features = {k: feats[k] for k in ACOUSTIC_KEYS}
        return self._features

    def attach_source(self, source) -> None:
        """Takes audio windows from ``source`` (``audio.capture.LiveSource`` or
        ``audio.replay.FileSource``) in :meth:`read_audio`.

        Raises:
            ValueError: the source's windows are not the front-end's (rate, length or number
                of microphones; names both).
        """
        if self._frontend is not None:
            source.check_config(self._frontend.config)
            if source.n_mics != self._frontend.n_mics:
                raise ValueError(
                    f"source gives {source.n_mics} microphones; the policy's front-end takes "
                    f"{self._frontend.n_mics}"
                )
        self.source = source

    def read_audio(self, timeout_s: float | None = None) -> float:
        """Reads the next window of the attached source (``source.read_window``: waits for
        the next hop) and updates the features; returns the window's timestamp (s).

        Raises:
            ValueError: no source attached. EOFError: a replay has ended.
        """
        if self.source is None:
            raise ValueError("no audio source attached (call attach_source first)")
        window, t_s = self.source.read_window(timeout_s)
        self.update_audio(window)
        return t_s

    def _single_obs(self, obs: dict) -> dict[str, torch.Tensor]:
        out = {}
        if self._frontend is not None and "audio" in obs:
            self.update_audio(obs["audio"])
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
            x = inputs.check_input(k, x)  # dtype, finiteness, camera range; float32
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

    def observe(self, obs: dict) -> dict[str, torch.Tensor]:
        """Pushes one time step of raw observations into the history (features from
        ``obs["audio"]`` when given, else the held ones); returns the history
        ``{key: (1, T_obs, ...)}`` a chunk is planned from (see :meth:`predict_chunk`)."""
        return self.history.push(self._single_obs(obs))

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


# ------------------------------------------------------------------------------ command line


def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the arguments that load an export folder as the robot runs it (the command lines
    of this module and of ``s2a2_jax.export.server``); :func:`policy_from_args` reads them."""
    parser.add_argument(
        "export_dir", metavar="EXPORT_DIR", help="an export folder (train.py --stage export)"
    )
    parser.add_argument(
        "--frontend",
        choices=FRONTEND_PRESETS,
        default=None,
        help="run this front-end preset (at the policy's map and spectrogram sizes) instead of "
        "the one the policy was trained with; refused when the two differ, unless "
        "--allow-frontend-mismatch (default: the training front-end)",
    )
    parser.add_argument(
        "--allow-frontend-mismatch",
        action="store_true",
        help="run a --frontend that differs from the training front-end anyway (the policy "
        "then sees features normalized differently from those it was trained on; warns)",
    )
    parser.add_argument(
        "--setup",
        metavar="PATH",
        default=None,
        help="the rig's calibration: a setup JSON (the format of audio/setups/*.json) or a "
        "shipped setup's name (real_rectangle, sim_circle); replaces the array geometry, never "
        "the front-end config, and must have the policy's array counts and rate (default: "
        "the export's setup.json when it holds one, else the training geometry)",
    )
    parser.add_argument("--device", default="cpu", help="torch device: cpu, cuda, auto")
    parser.add_argument(
        "--frontend-device", default="cpu", help="JAX platform of the audio front-end"
    )
    parser.add_argument(
        "--chunk-steps",
        type=int,
        default=None,
        help=f"actions executed per planned chunk ({ROBOT_CHUNK_STEPS}: the paper's robot, "
        "ACT without temporal ensembling; default: the policy's own execution)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampler noise")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument(
        "--no-warmup",
        action="store_true",
        help="skip the warm-up runs of the program and the front-end at load (the first "
        "actions then pay for them)",
    )


def policy_from_args(args: argparse.Namespace, **kw) -> S2A2Policy:
    """The :class:`S2A2Policy` an :func:`add_policy_arguments` command line names
    (``kw``: further arguments of :meth:`S2A2Policy.from_exported`).

    Raises:
        ValueError: a bad value: a ``--setup`` that is missing, unreadable or invalid (its
            value named), a ``--frontend`` that differs from the training front-end without
            ``--allow-frontend-mismatch`` (both configs and the flag named), a setup that
            does not fit the policy, a folder that is not an export.
    """
    setup = None
    if args.setup is not None:
        try:
            setup = _load_setup(args.setup)
        except (OSError, ValueError) as e:
            raise ValueError(f"--setup {args.setup!r}: {e}") from None
    return S2A2Policy.from_exported(
        args.export_dir,
        device=args.device,
        seed=args.seed,
        threads=args.threads,
        frontend_device=args.frontend_device,
        frontend=args.frontend,
        setup=setup,
        allow_frontend_mismatch=args.allow_frontend_mismatch,
        chunk_steps=args.chunk_steps,
        warmup=not args.no_warmup,
        **kw,
    )


def describe(policy: S2A2Policy) -> dict:
    """What a loaded policy runs: policy, condition, front-end (its preset name, the training
    one's, the fields where they differ), geometry (the rig's setup or the training one),
    execution and devices."""
    trained = policy.meta["audio"]
    fe = None
    if policy.frontend_config is not None:
        fe = {
            "preset": frontend_record.preset_name(policy.audio),
            "training_preset": frontend_record.preset_name(trained),
            "differs_from_training": sorted(
                frontend_record.differing_fields(policy.audio, trained)
            ),
            "device": policy._frontend.device,
        }
    return {
        "policy": policy.cfg["policy"],
        "condition": policy.cfg["condition"],
        "inputs": {k: policy.meta["inputs"][k][2:] for k in policy.keys},
        "frontend": fe,
        "geometry": "training" if policy.setup is None else f"setup {policy.setup.name!r}",
        "chunk_steps": policy.chunk_steps,
        "device": str(policy.device),
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m s2a2_jax.export.runner EXPORT_DIR [...]``: loads an export folder as the
    robot runs it (front-end, calibration, execution) and prints what it runs as JSON.

    Bad input (not an export folder, a missing or invalid ``--setup``, a ``--frontend`` other
    than the training one without ``--allow-frontend-mismatch``) exits with 2 and a message
    naming it.
    """
    p = argparse.ArgumentParser(
        prog="python -m s2a2_jax.export.runner",
        description="Load an exported policy as the robot runs it and print what it runs.",
    )
    add_policy_arguments(p)
    args = p.parse_args(argv)
    try:
        pol = policy_from_args(args)
    except (OSError, ValueError) as e:
        p.error(str(e))
    print(json.dumps({"export": str(args.export_dir), **describe(pol)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
