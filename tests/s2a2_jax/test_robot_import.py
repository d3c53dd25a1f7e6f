"""Real demonstrations in: a LeRobotDataset v3 folder + per-episode 32-channel WAVs written by
the test, imported with the ``real`` preset and the rig's calibration, trained by ``train.py``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
sf = pytest.importorskip("soundfile")
pytest.importorskip("av")

from audio import calibration  # noqa: E402
from s2a2_jax import data, frontend_record, video  # noqa: E402
from s2a2_jax.import_demos import import_demos, read_lerobot_v3  # noqa: E402

T = 20
CAMS = ("observation.images.front", "observation.images.side")
SIZE = 32


def write_lerobot(root: Path, n_episodes=1, seed=0):
    """A LeRobotDataset v3 folder (one data file, two videos) and its WAVs."""
    rng = np.random.default_rng(seed)
    n = T * n_episodes
    feats = {c: {"dtype": "video", "shape": [48, 64, 3]} for c in CAMS}
    feats.update({"observation.state": {"dtype": "float32", "shape": [9]}})
    feats.update({"action": {"dtype": "float32", "shape": [9]}})
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(
        json.dumps({"codebase_version": "v3.0", "fps": 30, "features": feats})
    )
    table = {
        "episode_index": np.repeat(np.arange(n_episodes), T),
        "frame_index": np.tile(np.arange(T), n_episodes),
        "timestamp": np.tile(np.arange(T) / 30.0, n_episodes),
        "observation.state": [rng.normal(size=9).astype(np.float32) for _ in range(n)],
        "action": [rng.normal(size=9).astype(np.float32) for _ in range(n)],
    }
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(table), root / "data" / "chunk-000" / "file-000.parquet")
    for c in CAMS:
        frames = rng.integers(0, 256, (n, 48, 64, 3), dtype=np.uint8)
        d = root / "videos" / c / "chunk-000"
        d.mkdir(parents=True)
        video.write_mp4(d / "file-000.mp4", frames, fps=30)
    wavs = root / "wavs"
    wavs.mkdir()
    for e in range(n_episodes):
        x = 0.05 * rng.normal(size=(int(16000 * T / 30) + 800, 32)).astype(np.float32)
        x[:, 7] = 0.0  # a dead microphone
        sf.write(str(wavs / f"episode_{e:06d}.wav"), x, 16000, subtype="PCM_24")
    return table


@pytest.mark.slow
def test_import_lerobot_demos_then_train(tmp_path):
    write_lerobot(tmp_path / "lerobot")
    setup = calibration.load_setup("real_rectangle")
    eps = list(read_lerobot_v3(tmp_path / "lerobot", tmp_path / "lerobot" / "wavs", list(CAMS)))
    assert len(eps) == 1 and eps[0].frames.shape == (T, 2, 48, 64, 3)
    root = data.dataset_dir(tmp_path / "data", "localization", SIZE)
    import_demos(eps, root, task="localization", setup=setup, image_size=SIZE)
    ds = data.Dataset(root, task="localization", image_size=SIZE)
    rec = frontend_record.of_dataset(ds.meta)
    assert rec["setup"] == "real_rectangle" and frontend_record.preset_name(rec["audio"]) == "real"
    ep = ds.episode(0)
    assert ep["rgb"].shape == (T, 2, SIZE, SIZE, 3) and ep["spatial_map"].shape == (
        T,
        SIZE,
        SIZE,
        4,
    )
    assert np.all(np.isfinite(ep["spatial_map"])) and np.all(np.isfinite(ep["spectrogram"]))
    # frames 0..5 (t < 0.2 s) take window 1, frames 6..8 window 2 (t in [0.2, 0.3)), ...
    assert ds.meta["episodes"][0]["audio_stats"]["dead_mic_windows"] >= 1
    np.testing.assert_array_equal(ep["spectrogram"][0], ep["spectrogram"][5])
    assert not np.array_equal(ep["spectrogram"][5], ep["spectrogram"][6])
    np.testing.assert_allclose(ep["state"], eps[0].state)

    r = subprocess.run(
        [
            sys.executable,
            "train.py",
            "--preset",
            "ci",
            "--stage",
            "train",
            "--task",
            "localization",
            "--image-size",
            str(SIZE),
            "--data-dir",
            str(tmp_path / "data"),
            "--out-dir",
            str(tmp_path / "runs"),
            "--steps",
            "2",
            "--eval-every",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=Path(__file__).parents[2],
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    metas = list((tmp_path / "runs").glob("*/checkpoints/*/meta/metadata"))
    assert metas, r.stdout[-2000:]
    meta = json.loads(metas[0].read_text())
    assert meta["frontend"]["setup"] == "real_rectangle"
    # ... and the export of that run carries the imported data's front-end to the runner.
    from s2a2_jax.export import convert
    from s2a2_jax.export.runner import S2A2Policy

    run = metas[0].parents[3]
    dest = convert.export_run(run, tmp_path / "export", onnx=False, check=False)
    exported = json.loads((dest / "config.json").read_text())
    assert exported["audio"] == rec["audio"] and exported["geometry"] == rec["geometry"]
    with pytest.raises(ValueError, match="'sim' preset.*training \\(real\\)"):
        S2A2Policy.from_exported(dest, frontend="sim", warmup=False)
    assert S2A2Policy.from_exported(dest, frontend="real", warmup=False).audio == rec["audio"]
