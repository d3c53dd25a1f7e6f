"""Real demonstrations in: a LeRobotDataset v3.0 folder + per-episode 32-channel WAVs written by
the test (as a recorder other than ours would: non-square cameras, no acoustic features), read
with the repository's one LeRobot reader, imported with the ``real`` preset and the rig's
calibration, trained by ``train.py``."""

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
from s2a2_jax import lerobot_layout as L  # noqa: E402
from s2a2_jax.import_demos import import_demos, read_lerobot_v3  # noqa: E402

T = 20
CAMS = ("observation.images.front", "observation.images.side")
SIZE = 32


def write_lerobot(root: Path, n_episodes=1, seed=0):
    """A LeRobotDataset v3.0 folder (one data file, one video per camera holding every episode
    one after the other, the episodes table) and one WAV per episode under ``root/wavs``."""
    rng = np.random.default_rng(seed)
    n = T * n_episodes
    feats = {c: L.image_feature("video", 48, 64, 3) for c in CAMS}
    feats[L.STATE] = L.vector_feature("float32", L.STATE_NAMES)
    feats[L.ACTION] = L.vector_feature("float32", L.ACTION_NAMES)
    feats.update(L.DEFAULT_FEATURES)
    info = {
        "codebase_version": L.CODEBASE_VERSION,
        "fps": 30,
        "total_episodes": n_episodes,
        "total_frames": n,
        "total_tasks": 1,
        "chunks_size": L.CHUNKS_SIZE,
        "data_path": L.DATA_PATH,
        "video_path": L.VIDEO_PATH,
        "features": feats,
    }
    (root / "meta").mkdir(parents=True)
    (root / L.INFO_PATH).write_text(json.dumps(info))
    table = {
        "episode_index": np.repeat(np.arange(n_episodes), T),
        "frame_index": np.tile(np.arange(T), n_episodes),
        "timestamp": np.tile(np.arange(T) / 30.0, n_episodes).astype(np.float32),
        "index": np.arange(n),
        "task_index": np.zeros(n, np.int64),
        L.STATE: [rng.normal(size=9).astype(np.float32) for _ in range(n)],
        L.ACTION: [rng.normal(size=9).astype(np.float32) for _ in range(n)],
    }
    data_file = root / L.DATA_PATH.format(chunk_index=0, file_index=0)
    data_file.parent.mkdir(parents=True)
    pq.write_table(pa.table(table), data_file)
    episodes = {
        "episode_index": list(range(n_episodes)),
        "tasks": [["put the object that makes a sound into the box"]] * n_episodes,
        "length": [T] * n_episodes,
        "dataset_from_index": [e * T for e in range(n_episodes)],
        "dataset_to_index": [(e + 1) * T for e in range(n_episodes)],
    }
    for c in CAMS:
        frames = rng.integers(0, 256, (n, 48, 64, 3), dtype=np.uint8)
        path = root / L.VIDEO_PATH.format(video_key=c, chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True)
        video.write_mp4(path, frames, fps=30)
        episodes[f"videos/{c}/chunk_index"] = [0] * n_episodes
        episodes[f"videos/{c}/file_index"] = [0] * n_episodes
        episodes[f"videos/{c}/from_timestamp"] = [e * T / 30 for e in range(n_episodes)]
        episodes[f"videos/{c}/to_timestamp"] = [(e + 1) * T / 30 for e in range(n_episodes)]
    ep_file = root / L.EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_file.parent.mkdir(parents=True)
    pq.write_table(pa.table(episodes), ep_file)
    wavs = root / "wavs"
    wavs.mkdir()
    for e in range(n_episodes):
        x = 0.05 * rng.normal(size=(int(16000 * T / 30) + 800, 32)).astype(np.float32)
        x[:, 7] = 0.0  # a dead microphone
        sf.write(str(wavs / f"episode_{e:06d}.wav"), x, 16000, subtype="PCM_24")
    return table


def test_read_lerobot_v3_episodes_through_the_shared_reader(tmp_path):
    root = tmp_path / "lerobot"
    table = write_lerobot(root, n_episodes=2)
    eps = list(read_lerobot_v3(root, root / "wavs", ["front", "side"]))
    assert len(eps) == 2
    for e, ep in enumerate(eps):
        rows = slice(e * T, (e + 1) * T)
        assert ep.frames.shape == (T, 2, 48, 64, 3) and ep.frames.dtype == np.uint8
        np.testing.assert_array_equal(ep.state, np.stack(table[L.STATE][rows]))
        np.testing.assert_array_equal(ep.action, np.stack(table[L.ACTION][rows]))
        np.testing.assert_allclose(ep.timestamps_s, np.arange(T) / 30.0, atol=1e-6)
        assert ep.wav == root / "wavs" / f"episode_{e:06d}.wav"
    # The cameras by their video keys read the same frames, in the order given.
    swapped = next(read_lerobot_v3(root, root / "wavs", [CAMS[1], CAMS[0]]))
    np.testing.assert_array_equal(swapped.frames[:, ::-1], eps[0].frames)
    # A missing WAV or a damaged folder fails naming the path, or the file and the field.
    (root / "wavs" / "episode_000001.wav").unlink()
    with pytest.raises(ValueError, match="episode 1 has no WAV: .*episode_000001.wav missing"):
        list(read_lerobot_v3(root, root / "wavs", ["front", "side"]))
    with pytest.raises(ValueError, match="episode 0 has no WAV: the folder records none"):
        list(read_lerobot_v3(root, None, ["front", "side"]))
    with pytest.raises(L.LeRobotFormatError, match="features.observation.images.top"):
        list(read_lerobot_v3(root, root / "wavs", ["front", "top"]))
    ep_file = root / L.EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_file.unlink()
    with pytest.raises(L.LeRobotFormatError, match="meta/episodes: no chunk"):
        list(read_lerobot_v3(root, root / "wavs", ["front", "side"]))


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
