"""Export a trained run to PyTorch, run it as the robot does, and serve it over a websocket.

1. ``s2a2_jax.run.run`` with ``stage="export"`` (``python train.py --stage export --run-name R``)
   writes ``policy.pt``, ``model.safetensors``, ``config.json`` and ``norm_stats.json`` (and
   ``policy.onnx``) under ``<run>/export/``; a missing run is first collected and trained at the
   ``ci`` preset.
2. ``S2A2Policy.from_exported`` loads it with torch alone (plus the JAX audio front-end for the
   acoustic conditions) and ``select_action`` maps one step of raw sensors to the next action.
3. ``PolicyServer`` / ``PolicyClient`` answer the same observations over a websocket (needs
   ``pip install -e ".[server]"``; skipped when websockets or msgpack are missing).

    JAX_PLATFORMS=cpu python examples/export_and_run.py [--workdir DIR] [--steps 5]

The observations here are random camera frames, a random state and a silent microphone window:
the example shows the shapes and calls, not a useful behaviour.
"""

from __future__ import annotations

import argparse
import importlib.util
import tempfile
from pathlib import Path

import numpy as np

from s2a2_jax import run, workspace
from s2a2_jax.config import RunConfig, preset


def ensure_trained(work: Path) -> str:
    """Collects and trains the ``ci`` run under ``work`` unless it holds one; returns its name."""
    dirs = dict(data_dir=str(work / "data"), out_dir=str(work / "runs"))
    cfg = preset("ci", **dirs)
    if workspace.latest_step(workspace.checkpoint_dir(cfg)) is None:
        run.run(preset("ci", stage="collect", **dirs))
        run.run(preset("ci", stage="train", **dirs))
    return cfg.name


def observation(policy, rng: np.random.Generator, with_audio: bool) -> dict[str, np.ndarray]:
    """One step of raw sensors in the shapes the export folder's ``config.json`` lists."""
    rgb_shape = tuple(policy.meta["inputs"]["rgb"][2:])  # (n_cams, H, W, 3)
    obs = {
        "rgb": rng.integers(0, 256, rgb_shape, dtype=np.uint8),
        "state": rng.normal(size=tuple(policy.meta["inputs"]["state"][2:])).astype(np.float32),
    }
    if with_audio and policy.frontend_config is not None:
        g = policy.geometry
        n_mics = int(g["n_arrays"]) * int(g["mics_per_array"])
        obs["audio"] = np.zeros((n_mics, policy.frontend_config.n_samples), np.float32)
    return obs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", default=None, help="folder of the run (default: a temporary one)")
    p.add_argument("--steps", type=int, default=5, help="control steps to run")
    args = p.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="s2a2_example_"))
    run.enable_compilation_cache()

    name = ensure_trained(work)
    # A stage after training takes the run's saved config: name the run, give no other setting.
    out = run.run(RunConfig(stage="export", run_name=name, out_dir=str(work / "runs")))
    export_dir = Path(out["export"])
    print(f"exported {name} to {export_dir}: {sorted(f.name for f in export_dir.iterdir())}")

    # Imported after the export: the runner sets OMP_WAIT_POLICY before torch starts.
    from s2a2_jax.export.runner import S2A2Policy

    policy = S2A2Policy.from_exported(export_dir, device="cpu")
    rng = np.random.default_rng(0)
    policy.reset()
    for t in range(args.steps):
        # New audio features at 10 Hz while acting at 30 Hz: pass "audio" every third step.
        action = policy.select_action(observation(policy, rng, with_audio=t % 3 == 0))
        print(f"step {t}: action {np.array2string(action, precision=3)}")

    if not all(importlib.util.find_spec(m) for m in ("websockets", "msgpack")):
        print("websockets or msgpack missing: skipping the server (pip install -e '.[server]')")
        return
    from s2a2_jax.export.client import PolicyClient
    from s2a2_jax.export.server import PolicyServer

    with PolicyServer(policy, port=0) as server:
        with PolicyClient(f"ws://127.0.0.1:{server.port}") as client:
            print("server metadata keys:", sorted(client.metadata))
            client.reset()
            chunk = client.infer(observation(policy, rng, with_audio=True))
            print(f"chunk from the server: {chunk.shape} (server {client.last_server_ms:.1f} ms)")


if __name__ == "__main__":
    main()
