"""MP4 with sound (PyAV), the episode panel and its caption, TensorBoard media."""

import numpy as np
import pytest

pytest.importorskip("av")

from s2a2_jax import video  # noqa: E402
from s2a2_jax.train import metrics  # noqa: E402


def test_mp4_round_trip_with_an_audio_track(tmp_path):
    t, fs = 45, 16000
    ramp = np.linspace(0, 255, 24).astype(np.uint8)
    frames = np.broadcast_to(ramp[None, :, None, None], (t, 24, 24, 3)).copy()
    frames[t // 2 :, :, :, 0] = 255 - frames[t // 2 :, :, :, 0]  # the content changes midway
    audio = 0.5 * np.sin(2 * np.pi * 440 * np.arange(fs * t // 30) / fs)
    audio = np.repeat(audio[:, None], 32, 1).astype(np.float32)  # 32 channels -> a mono mix
    path = video.write_mp4(tmp_path / "a.mp4", frames, 30, audio=audio, audio_rate_hz=fs)
    back = video.read_mp4(path)
    assert back.shape == frames.shape
    err = np.abs(back.astype(int) - frames)
    assert err.mean() < 6  # yuv420p, crf 18 (saturated colours lose the most)
    assert np.abs(back[40].astype(int) - back[0]).mean() > 10 * err.mean()
    info = video.probe(path)
    assert info["video"] == {"frames": t, "width": 24, "height": 24, "fps": 30.0, "codec": "h264"}
    assert info["audio"]["channels"] == 1 and info["audio"]["codec"] == "aac"
    assert abs(info["audio"]["duration_s"] - t / 30) < 0.05
    span = video.read_span(path, 30 / 30, 10)
    np.testing.assert_allclose(span.astype(int), back[30:40], atol=0)
    with pytest.raises(ValueError, match="10 expected"):
        video.read_span(path, 40 / 30, 10)
    assert not list(tmp_path.glob(".tmp-*"))


def test_odd_sizes_are_padded_and_bad_frames_refused(tmp_path):
    frames = np.zeros((3, 15, 17, 3), np.uint8)
    assert video.read_mp4(video.write_mp4(tmp_path / "o.mp4", frames)).shape == (3, 16, 18, 3)
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\) uint8"):
        video.write_mp4(tmp_path / "b.mp4", np.zeros((3, 8, 8), np.uint8))
    with pytest.raises(ValueError, match="missing video"):
        video.read_mp4(tmp_path / "none.mp4")


def test_episode_frames_tile_and_caption_the_outcome():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (3, 2, 32, 32, 3), dtype=np.uint8)
    smap, spec = rng.random((3, 16, 16, 4)), rng.random((3, 16, 16))
    out = video.episode_frames(
        rgb, smap, spec, title="ep 0", outcome=np.array(["", "", "success"]), scale=1
    )
    assert out.shape == (3, 32, 4 * 32, 3)
    np.testing.assert_array_equal(out[0, 20:, :32], rgb[0, 0, 20:])  # below the caption
    np.testing.assert_array_equal(out[0, 20:, 32:64], rgb[0, 1, 20:])
    # The outcome's caption is drawn in green, the running steps' in white.
    band = lambda img: img[:10, :50].reshape(-1, 3).astype(int)  # inside the caption's band
    green = lambda img: ((band(img)[:, 1] > 150) & (band(img)[:, 0] < 100)).sum()
    white = lambda img: (band(img).min(1) > 150).sum()
    assert green(out[2]) > 5 and white(out[2]) == 0
    assert green(out[1]) == 0 and white(out[1]) > 5


def test_write_media_reaches_tensorboard(tmp_path):
    clip = np.zeros((20, 8, 8, 3), np.uint8)
    assert metrics.frame_grid(clip).shape == (4 * 8, 4 * 8, 3)
    metrics.write_media(
        tmp_path,
        0,
        5,
        images={"eval/map": np.random.default_rng(0).random((8, 8))},
        videos={"eval/episode_0": clip},
        histograms={"eval/steps": [1, 2, 3]},
    )
    files = list((tmp_path / "tb" / "seed_0").glob("events.out.tfevents.*media*"))
    assert len(files) == 1 and files[0].stat().st_size > 200
