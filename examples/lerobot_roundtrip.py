"""A collected dataset to a LeRobotDataset v3.0 folder and back, checked step for step.

``s2a2_jax.lerobot_export.export_dataset`` writes the LeRobot folder (parquet tables, H.264
camera videos, one 32-microphone WAV per episode), ``s2a2_jax.lerobot_import.read_lerobot``
reads it as per-episode arrays, and ``s2a2_jax.lerobot_import.import_dataset`` converts it back
into the dataset format that ``train.py`` trains on. The command-line forms are
``python -m s2a2_jax.lerobot export|import|view``.

    JAX_PLATFORMS=cpu python examples/lerobot_roundtrip.py [--workdir DIR] [--no-audio]

A missing dataset is first collected at the ``ci`` preset (2 demonstrations at 32 px). Needs
pyarrow, PyAV and soundfile (``pip install -e ".[lerobot]"``).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from s2a2_jax import run
from s2a2_jax.config import preset
from s2a2_jax.data import Dataset
from s2a2_jax.lerobot_export import export_dataset
from s2a2_jax.lerobot_import import import_dataset, read_lerobot


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", default=None, help="output folder (default: a temporary one)")
    p.add_argument("--no-audio", action="store_true", help="skip the microphone WAVs")
    args = p.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="s2a2_example_"))
    run.enable_compilation_cache()

    cfg = preset("ci", stage="collect", data_dir=str(work / "data"))
    src = Path(run.run(cfg)["dataset"])  # keeps a complete dataset that is already there
    lerobot = export_dataset(
        src, work / "lerobot", overwrite=True, audio=not args.no_audio, progress=False
    )
    print(f"exported {src} -> {lerobot}")

    for ep in read_lerobot(lerobot):
        cams = {k: v.shape for k, v in ep.frames.items()}
        print(
            f"episode {ep.episode_index} ({ep.task!r}): {len(ep)} frames, state "
            f"{ep.state.shape}, action {ep.action.shape}, cameras {cams}, wav {ep.wav_path}"
        )

    back = import_dataset(lerobot, work / "data_back", overwrite=True)
    a, b = Dataset(src), Dataset(back, task=cfg.task, image_size=cfg.image_size)
    assert len(a) == len(b), (len(a), len(b))
    for i in range(len(a)):
        ea, eb = a.episode(i), b.episode(i)
        np.testing.assert_allclose(eb["state"], ea["state"], atol=1e-6)
        np.testing.assert_allclose(eb["action"], ea["action"], atol=1e-6)
        # The cameras went through H.264: close, not equal.
        err = np.abs(eb["rgb"].astype(np.int16) - ea["rgb"].astype(np.int16)).mean()
        print(f"episode {i}: state and action equal, camera mean abs error {err:.2f} / 255")
    print(f"imported back -> {back}")


if __name__ == "__main__":
    main()
