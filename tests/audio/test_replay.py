"""audio.replay: a simulated 32-channel recording written as a WAV, replayed through FileSource
with a permuting channel map, gives the simulator's own windows and front-end features."""

import dataclasses

import jax
import numpy as np
import pytest

sf = pytest.importorskip("soundfile")  # in the test extra; never skipped in CI

from audio import calibration as C  # noqa: E402
from audio import frontend, room, sources  # noqa: E402
from audio.replay import FileSource, load_multichannel  # noqa: E402

FS = 16000
HOP = 1600
N_HOPS = 6  # 0.6 s of audio
WINDOW_S = 0.5
N_WIN = 8000
#: Replay vs. the simulator's features: max abs difference allowed (achieved: 0, bit-identical).
FEATURE_ATOL = 1e-6


def small_config():
    """The sim preset, shrunk for a CPU test (0.5 s windows, 32 px maps, 5-degree grid)."""
    return dataclasses.replace(
        frontend.AudioConfig.preset("sim"),
        window_s=WINDOW_S,
        n_azimuths=72,
        map_height=32,
        map_width=32,
        spec_height=32,
        spec_width=32,
        nmf_components=8,
        nmf_iter_initial=10,
        nmf_iter_warm=5,
    )


def permuted_setup(seed=0):
    """The sim circle recorded on one 32-channel card whose channels are shuffled."""
    base = C.sim_setup()
    perm = np.random.default_rng(seed).permutation(32)
    specs = tuple(
        dataclasses.replace(s, channels=tuple(int(c) for c in perm[8 * a : 8 * a + 8]))
        for a, s in enumerate(base.arrays)
    )
    return dataclasses.replace(base, name="shuffled", arrays=specs), perm


@pytest.fixture(scope="module")
def simulated():
    """The simulator's stream as the pipeline runs it: one render_block per 0.1 s hop, the
    window read after each (zeros before the start). Returns (blocks (32, 9600), windows)."""
    setup = C.load_setup("sim_circle")
    shoebox = room.ShoeBox(size_m=(10.0, 10.0, 3.0), absorption=0.3, max_order=1, fs=FS)
    stream = room.init_stream(shoebox, setup.geometry.mic_pos, hop=HOP, window_s=WINDOW_S)
    sig = sources.sound_a(seed=3, fs=FS, duration_s=0.6)
    src_pos = np.array([5.12, 4.93, 0.81])
    blocks, windows = [], []
    for k in range(N_HOPS):
        stream, block = room.render_block(
            shoebox, stream, src_pos, True, sig[k * HOP : (k + 1) * HOP]
        )
        blocks.append(np.asarray(block))
        windows.append(np.asarray(room.read_window(stream)))
    return np.concatenate(blocks, axis=1), windows


def write_recording(path, mics, perm, subtype="FLOAT"):
    """(32, n) front-end-order signals -> a sound-card file whose column perm[m] is mic m."""
    frame = np.zeros((mics.shape[1], 32), np.float32)
    frame[:, perm] = mics.T
    sf.write(str(path), frame, FS, subtype=subtype)
    return frame


def test_wav_replay_matches_the_simulators_windows_and_features(tmp_path, simulated):
    mics, sim_windows = simulated
    setup, perm = permuted_setup()
    assert not np.array_equal(perm, np.arange(32))
    write_recording(tmp_path / "rec.wav", mics, perm)

    replayed = list(FileSource(tmp_path / "rec.wav", setup, window_s=WINDOW_S))
    assert len(replayed) == N_HOPS
    for k, ((w, t), ref) in enumerate(zip(replayed, sim_windows, strict=True)):
        assert w.shape == (32, N_WIN) and w.dtype == np.float32
        assert t == pytest.approx((k + 1) * HOP / FS)
        np.testing.assert_array_equal(w, ref)  # sample for sample, through the channel map

    cfg = small_config()
    fe = frontend.FrontEnd(cfg, setup.geometry)
    update = jax.jit(fe.update)
    s_sim = s_rep = fe.init(None)
    worst = 0.0
    for (w, _), ref in zip(replayed, sim_windows, strict=True):
        s_sim, f_sim = update(s_sim, ref)
        s_rep, f_rep = update(s_rep, w)
        for key in ("spatial_map", "spectrogram", "peak_xy", "doa"):
            a, b = np.asarray(f_sim[key]), np.asarray(f_rep[key])
            assert np.all(np.isfinite(b))
            worst = max(worst, float(np.max(np.abs(a - b))))
    assert worst <= FEATURE_ATOL, worst
    print(f"replay vs simulator: max |feature difference| = {worst:g}")

    # a dead and a clipped microphone are flagged and still give finite features
    # (the simulator's units peak near 3.5 here: scaled to a sound card's full scale first)
    w = 0.2 * replayed[-1][0]
    w[5] = 0.0
    w[9] = np.clip(w[9] * 1e3, -1.0, 1.0)
    path = tmp_path / "bad.wav"
    write_recording(path, np.concatenate([0.2 * mics[:, : N_HOPS * HOP - N_WIN], w], axis=1), perm)
    src = FileSource(path, setup, window_s=WINDOW_S)
    last = list(src)[-1][0]
    assert src.stats.dead_mics == (5,) and src.stats.clipped_mics == (9,)
    _, feats = update(s_rep, last)
    assert all(np.all(np.isfinite(np.asarray(feats[k]))) for k in ("spatial_map", "spectrogram"))


def test_pcm24_replay_within_quantization(tmp_path, simulated):
    """A 24-bit PCM WAV (what sound cards record) of the recording scaled to full scale."""
    mics, sim_windows = simulated
    setup, perm = permuted_setup(1)
    write_recording(tmp_path / "rec.wav", 0.2 * mics, perm, subtype="PCM_24")
    src = FileSource(tmp_path / "rec.wav", setup, window_s=WINDOW_S)
    for (w, _), ref in zip(src, sim_windows, strict=True):
        np.testing.assert_allclose(w, 0.2 * ref, rtol=0, atol=2.0**-23)
    assert src.stats.windows == N_HOPS


def test_flac_is_read_too(tmp_path):
    """FLAC holds at most 8 channels (one array per file); read like a WAV."""
    x = (0.5 * np.random.default_rng(2).uniform(-1, 1, (4000, 8))).astype(np.float32)
    sf.write(str(tmp_path / "a.flac"), x, FS, subtype="PCM_24")
    y = load_multichannel(tmp_path / "a.flac", FS)
    np.testing.assert_allclose(y, x, rtol=0, atol=2.0**-23)


def test_realtime_pacing_and_late_reader(tmp_path, simulated):
    mics, _ = simulated
    setup, perm = permuted_setup()
    write_recording(tmp_path / "rec.wav", mics, perm)
    import time

    src = FileSource(tmp_path / "rec.wav", setup, window_s=WINDOW_S, realtime=True).start()
    t0 = time.monotonic()
    _, t = src.read_window()
    assert t == pytest.approx(0.1) and time.monotonic() - t0 >= 0.09
    time.sleep(0.25)  # the reader is late by two hops
    _, t = src.read_window()
    assert t == pytest.approx(0.3) and src.stats.skipped_hops == 1


def test_resampling_and_rate_errors(tmp_path):
    rate = 32000
    t = np.arange(int(0.6 * rate)) / rate
    tone = np.stack([0.5 * np.sin(2 * np.pi * 440 * t), 0.25 * np.cos(2 * np.pi * 1000 * t)], 1)
    sf.write(str(tmp_path / "two.wav"), tone.astype(np.float32), rate, subtype="FLOAT")
    x = load_multichannel(tmp_path / "two.wav", FS)
    t16 = np.arange(x.shape[0]) / FS
    ref = np.stack([0.5 * np.sin(2 * np.pi * 440 * t16), 0.25 * np.cos(2 * np.pi * 1000 * t16)], 1)
    assert x.shape == (int(0.6 * FS), 2) and x.dtype == np.float32
    np.testing.assert_allclose(x[200:-200], ref[200:-200], atol=2e-3)  # away from the edges
    with pytest.raises(ValueError, match="is at 32000 Hz, 16000 Hz wanted"):
        load_multichannel(tmp_path / "two.wav", FS, resample=False)

    # FileSource at another rate: resampled to the setup's, or refused
    rec = np.zeros((int(0.6 * rate), 32), np.float32)
    rec[:, 4] = tone[:, 0]
    sf.write(str(tmp_path / "rec32k.wav"), rec, rate, subtype="FLOAT")
    setup = C.sim_setup()
    src = FileSource(tmp_path / "rec32k.wav", setup, window_s=WINDOW_S)
    assert src.n_samples == int(0.6 * FS) and src.file_rate_hz == rate
    w, _ = src.read_window()
    np.testing.assert_allclose(w[4, -HOP + 200 : -200], ref[200 : HOP - 200, 0], atol=2e-3)
    with pytest.raises(ValueError, match="at 32000 Hz but setup 'sim_circle' is at 16000 Hz"):
        FileSource(tmp_path / "rec32k.wav", setup, resample=False)


def test_bad_recordings_give_named_errors_or_counted_zeros(tmp_path):
    setup = C.sim_setup()
    rec = (0.1 * np.random.default_rng(0).standard_normal((3 * HOP, 32))).astype(np.float32)
    rec[100, 7] = np.nan
    rec[2000, 30] = np.inf
    sf.write(str(tmp_path / "nan.wav"), rec, FS, subtype="FLOAT")
    src = FileSource(tmp_path / "nan.wav", setup, window_s=WINDOW_S)  # default: zero and count
    assert src.stats.nonfinite_samples == 2
    windows = [w for w, _ in src]
    assert len(windows) == 3 and all(np.all(np.isfinite(w)) for w in windows)
    assert windows[-1][7, N_WIN - 3 * HOP + 100] == 0.0
    with pytest.raises(ValueError, match=r"2 non-finite samples \(first: sample 100, channel 7\)"):
        FileSource(tmp_path / "nan.wav", setup, nan_policy="raise")
    with pytest.raises(ValueError, match="non-finite"):
        load_multichannel(tmp_path / "nan.wav", FS)
    with pytest.raises(ValueError, match="unknown nan_policy 'zeros'.*did you mean 'zero'"):
        FileSource(tmp_path / "nan.wav", setup, nan_policy="zeros")
    with pytest.raises(EOFError, match="end of recording"):
        src.read_window()

    sf.write(str(tmp_path / "16ch.wav"), rec[:, :16], FS, subtype="FLOAT")
    with pytest.raises(
        ValueError,
        match="has 16 channels; setup 'sim_circle' needs 32 "
        r"\(array 3 mic 7 is on column 31",
    ):
        FileSource(tmp_path / "16ch.wav", setup)
    with pytest.raises(FileNotFoundError, match="nope.wav"):
        FileSource(tmp_path / "nope.wav", setup)
    (tmp_path / "junk.wav").write_bytes(b"RIFF0000WAVEjunk")
    with pytest.raises(ValueError, match="cannot read recording"):
        FileSource(tmp_path / "junk.wav", setup)
