"""audio.capture without hardware: the ring buffer, and LiveSource driven by a fake stream."""

import types

import numpy as np
import pytest

from audio import calibration as C
from audio.capture import LiveSource, RingBuffer, SourceStats, hop_samples

FS = 16000
HOP = 1600
BLOCK = 400  # frames per callback (a quarter hop)
WINDOW_S = 0.5
N_WIN = 8000


class FakeStream:
    """Stands in for sounddevice.InputStream; the test calls its callback."""

    def __init__(self, device, samplerate, blocksize, callback, finished_callback):
        self.device, self.samplerate, self.blocksize = device, samplerate, blocksize
        self.callback, self.finished_callback = callback, finished_callback
        self.active = False
        self.closed = False

    def start(self):
        self.active = True

    def stop(self):
        self.active = False

    def close(self):
        self.closed = True


class Factory:
    def __init__(self):
        self.streams = []
        self.fail = False

    def __call__(self, device, samplerate, blocksize, callback, finished_callback):
        if self.fail:
            raise RuntimeError("PortAudio: device unavailable")
        s = FakeStream(device, samplerate, blocksize, callback, finished_callback)
        self.streams.append(s)
        return s


class Flags:
    """sounddevice.CallbackFlags stand-in: truthy when any flag is set."""

    def __init__(self, input_overflow=False):
        self.input_overflow = input_overflow

    def __bool__(self):
        return self.input_overflow


def two_card_setup():
    """Arrays 0-1 on card A (16 ch, reversed order), arrays 2-3 on card B (channels interleaved
    with 2 unused ones)."""
    base = C.sim_setup()
    specs = []
    for a, s in enumerate(base.arrays):
        dev = "A" if a < 2 else "B"
        chans = (
            tuple(15 - (8 * a + m) for m in range(8))
            if a < 2
            else tuple(2 * m + (a - 2) for m in range(8))
        )
        specs.append(C.ArraySpec(s.center_m, dev, chans))
    return C.Setup("cards", FS, (C.Device("A", 16), C.Device("B", 18)), tuple(specs))


def device_frames(setup, mics):
    """(n, 32) front-end-order samples -> per-device sound-card frames."""
    out = []
    for d in setup.devices:
        frame = np.zeros((len(mics), d.n_channels), np.float32)
        m, ch = setup.device_channel_index(d.name)
        frame[:, ch] = mics[:, m]
        out.append(frame)
    return out


def test_ring_buffer_keeps_the_last_frames_and_detects_overwrites():
    rb = RingBuffer(capacity=1000, n_channels=2, max_block=100)
    x = np.arange(2600, dtype=np.float32).reshape(1300, 2)
    out = np.empty((300, 2), np.float32)
    assert not rb.read(300, out)  # nothing written yet
    rb.write(x[:250])
    assert rb.read(250, out)  # zeros before frame 0
    np.testing.assert_array_equal(out[:50], 0.0)
    np.testing.assert_array_equal(out[50:], x[:250])
    for a in range(250, 1300, 150):  # wraps around the 1000-frame buffer several times
        rb.write(x[a : a + 150])
    assert rb.written == 1300
    assert rb.read(1300, out)
    np.testing.assert_array_equal(out, x[1000:1300])
    assert rb.read(1100, out)
    np.testing.assert_array_equal(out, x[800:1100])
    assert not rb.read(600, out)  # frames 300..600 are overwritten
    assert not rb.read(1301, out)  # not written yet
    rb.write_zeros(50)
    assert rb.read(1350, out)
    np.testing.assert_array_equal(out[-50:], 0.0)
    np.testing.assert_array_equal(out[:-50], x[1050:1300])


def test_hop_schedule():
    assert hop_samples(16000, 10.0) == 1600
    assert hop_samples(48000) == 4800
    with pytest.raises(ValueError, match="whole samples"):
        hop_samples(16000, 7.0)


def drive(source, blocks_per_dev, t0=1000.0, skip=(), flags=None):
    """Calls every device's callback with its next blocks; ``skip`` = {(dev, block)} never
    arrive (the next block's ADC time shows the gap); ``flags`` = {(dev, block): Flags}."""
    flags = flags or {}
    for i, blocks in enumerate(blocks_per_dev):
        for b, block in enumerate(blocks):
            if (i, b) in skip:
                continue
            info = types.SimpleNamespace(inputBufferAdcTime=t0 + b * BLOCK / FS)
            source.callbacks[i](block, len(block), info, flags.get((i, b), Flags()))


def test_live_source_returns_the_last_window_exactly_and_counts_trouble():
    setup = two_card_setup()
    factory = Factory()
    src = LiveSource(setup, window_s=WINDOW_S, blocksize=BLOCK, stream_factory=factory)
    src.start()
    assert [s.device.name for s in factory.streams] == ["A", "B"]
    assert all(s.active and s.samplerate == FS and s.blocksize == BLOCK for s in factory.streams)

    rng = np.random.default_rng(0)
    n = 12 * HOP  # 1.2 s: longer than the window, so the window is the tail
    mics = (0.1 * rng.standard_normal((n, 32))).astype(np.float32)
    frames = device_frames(setup, mics)
    blocks = [[f[a : a + BLOCK] for a in range(0, n, BLOCK)] for f in frames]
    dropped_block = 30  # card A loses block 30 (frames 12000..12400)
    drive(
        src,
        blocks,
        skip={(0, dropped_block)},
        flags={(1, 5): Flags(input_overflow=True)},
    )
    expect = mics.copy()
    a_mics, _ = setup.device_channel_index("A")
    expect[dropped_block * BLOCK : (dropped_block + 1) * BLOCK, a_mics] = 0.0  # zero-filled

    window, t_s = src.read_window(timeout_s=0.0)
    assert window.shape == (32, N_WIN) and window.dtype == np.float32
    np.testing.assert_array_equal(window, expect[n - N_WIN :].T)
    assert t_s == pytest.approx(n / FS)
    st = src.stats
    assert isinstance(st, SourceStats)
    assert (st.xruns, st.input_overflows, st.dropped_frames) == (1, 1, BLOCK)
    assert st.windows == 1 and st.skipped_hops == 11  # a late first read jumps to the newest hop
    assert st.timeouts == 0 and st.device_errors == 0
    assert st.dead_mics == () and st.clipped_mics == ()

    # latest_window: the newest samples whatever the schedule (here the same)
    latest, t_latest = src.latest_window()
    np.testing.assert_array_equal(latest, window)
    assert t_latest == t_s

    # one more hop, in two partial deliveries: the window appears once the hop is complete
    more = (0.1 * rng.standard_normal((HOP, 32))).astype(np.float32)
    more[:, 3] = 0.0  # a dead microphone
    more[100, 20] = 1.0  # a clipped one
    fr = device_frames(setup, more)
    t1 = 1000.0 + n / FS
    for i in range(2):
        info = types.SimpleNamespace(inputBufferAdcTime=t1)
        src.callbacks[i](fr[i][:800], 800, info, Flags())
    old = src.read_window(timeout_s=0.01)  # only half a hop: times out, previous window again
    np.testing.assert_array_equal(old[0], window)
    assert old[1] == t_s and src.stats.timeouts == 1
    for i in range(2):
        info = types.SimpleNamespace(inputBufferAdcTime=t1 + 800 / FS)
        src.callbacks[i](fr[i][800:], 800, info, Flags())
    window2, t2 = src.read_window(timeout_s=0.0)
    full = np.concatenate([expect, more])
    np.testing.assert_array_equal(window2, full[-N_WIN:].T)
    assert t2 == pytest.approx((n + HOP) / FS)
    st = src.stats
    assert st.windows == 2 and st.skipped_hops == 11
    assert 3 not in st.dead_mics  # mic 3 still has older samples in the window
    assert st.clipped_mics == (20,)

    src.stop()
    assert all(s.closed and not s.active for s in factory.streams)


def test_live_source_survives_a_device_that_stops():
    setup = C.sim_setup()  # one 32-channel device
    factory = Factory()
    src = LiveSource(setup, window_s=WINDOW_S, blocksize=BLOCK, stream_factory=factory).start()
    # nothing arrives: a timeout, a silent window, timestamp 0; never an exception
    w, t = src.read_window(timeout_s=0.005)
    assert t == 0.0 and not w.any() and src.stats.timeouts == 1
    # the first hop arrives: window 1 (zeros before the first sample, like the simulator)
    x = (0.1 * np.random.default_rng(1).standard_normal((HOP, 32))).astype(np.float32)
    for b in range(4):
        src.callbacks[0](x[b * BLOCK : (b + 1) * BLOCK], BLOCK, None, Flags())
    w, t = src.read_window(timeout_s=0.0)
    np.testing.assert_array_equal(w[:, -HOP:], x.T)
    np.testing.assert_array_equal(w[:, :-HOP], 0.0)
    assert t == pytest.approx(0.1)
    # the device disappears (PortAudio calls the finished callback); the next timeout reopens it
    factory.streams[0].finished_callback()
    factory.streams[0].active = False
    src.read_window(timeout_s=0.005)
    assert src.stats.restarts == 1 and len(factory.streams) == 2 and factory.streams[1].active
    # reopening fails: counted, not raised
    factory.streams[1].active = False
    factory.fail = True
    w3, t3 = src.read_window(timeout_s=0.005)
    assert t3 == t and src.stats.device_errors == 1 and src.stats.timeouts == 3
    np.testing.assert_array_equal(w3, w)
    # a callback that breaks (wrong block shape) is counted, never raised into PortAudio
    src.callbacks[0](np.zeros((BLOCK, 5), np.float32), BLOCK, None, Flags())
    assert src.stats.device_errors == 2
    src.stop()


def test_live_source_open_errors_name_the_device():
    factory = Factory()
    factory.fail = True
    src = LiveSource(C.real_setup(), window_s=WINDOW_S, stream_factory=factory)
    with pytest.raises(ValueError, match="cannot open input device 'default'.*32 channels"):
        src.start()
    with pytest.raises(ValueError, match="must be an audio.calibration.Setup"):
        LiveSource("real_rectangle", stream_factory=factory)


def test_check_config_names_both_sides():
    src = LiveSource(C.sim_setup(), window_s=WINDOW_S, stream_factory=Factory())
    src.check_config(types.SimpleNamespace(fs_hz=FS, n_samples=N_WIN))
    with pytest.raises(ValueError, match="wants 16000 samples at 16000 Hz; this source gives 8000"):
        src.check_config(types.SimpleNamespace(fs_hz=FS, n_samples=16000))
