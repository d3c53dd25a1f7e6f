"""Audio sources for the robot: windows of every microphone on the paper's 10 Hz hop schedule.

One interface, :class:`AudioSource`, two kinds: :class:`LiveSource` here (sound cards through
PortAudio / ``sounddevice``) and ``audio.replay.FileSource`` (a multichannel WAV/FLAC replay).
Both give what the front-end takes::

    setup = audio.calibration.load_setup("real_rectangle", fs_hz=cfg.fs_hz)
    with LiveSource(setup, window_s=cfg.window_s) as src:      # or FileSource(path, setup, ...)
        while True:
            window, t_s = src.read_window()    # (32, cfg.n_samples) float32, front-end order
            state, feats = fe.update(state, window)

The hop schedule: window ``k`` (k = 1, 2, ...) holds the ``n_window`` samples ending at sample
``k * hop`` (``hop = fs / rate_hz``, 1600 at 16 kHz and 10 Hz), with zeros before the first
sample, exactly as the simulator's stream (``audio.room.read_window`` after ``k`` blocks). The
timestamp is the source's sample clock, ``k * hop / fs`` seconds since the first sample. A reader
that falls behind gets the newest complete hop and the passed ones are counted as skipped.

Trouble is counted in :attr:`AudioSource.stats`, never raised by :meth:`AudioSource.read_window`:
PortAudio status flags (xruns, input overflows), lost frames (zero-filled, so the sample clock
keeps pace), waits that timed out (the previous window is returned again, timestamp unchanged),
device restarts, non-finite samples (replaced by 0), and per window the microphones that are dead
(all zero while others are not) or clipped (reaching ``clip_level``); the front-end gives finite
features for all of them.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator

import numpy as np

from audio.calibration import Device, Setup

#: The paper's audio update rate (a new window every 0.1 s).
AUDIO_RATE_HZ = 10.0


@dataclasses.dataclass(frozen=True)
class SourceStats:
    """Counters of an :class:`AudioSource` (a snapshot).

    Attributes:
        windows: windows returned by ``read_window``.
        skipped_hops: hop boundaries passed over because the reader was late.
        timeouts: ``read_window`` calls that waited past their timeout (stale window returned).
        xruns: device callbacks with any PortAudio status flag set.
        input_overflows: callbacks flagged ``input_overflow`` (the device dropped input).
        dropped_frames: frames missing from the device clock, zero-filled.
        device_errors: errors opening, restarting or inside a device callback.
        restarts: streams reopened after a device stopped.
        nonfinite_samples: NaN or infinite samples replaced by 0.
        silent_windows: windows in which every microphone was all zero.
        dead_mic_windows: windows with at least one dead microphone.
        clipped_mic_windows: windows with at least one clipped microphone.
        dead_mics: microphones (front-end order) dead in the last window.
        clipped_mics: microphones clipped in the last window.
    """

    windows: int = 0
    skipped_hops: int = 0
    timeouts: int = 0
    xruns: int = 0
    input_overflows: int = 0
    dropped_frames: int = 0
    device_errors: int = 0
    restarts: int = 0
    nonfinite_samples: int = 0
    silent_windows: int = 0
    dead_mic_windows: int = 0
    clipped_mic_windows: int = 0
    dead_mics: tuple[int, ...] = ()
    clipped_mics: tuple[int, ...] = ()

    def as_dict(self) -> dict:
        """The counters as a plain dict (for logs)."""
        return dataclasses.asdict(self)


class RingBuffer:
    """The last ``capacity`` frames of one producer (a device callback), lock-free.

    The producer calls :meth:`write` (slice copies into the preallocated buffer, no sample
    buffer allocated, never blocks), in chunks of at most ``max_block`` frames, and publishes
    ``written`` (frames written since the start) after each copy. The consumer's :meth:`read`
    copies a frame range, then checks that the producer did not overwrite it meanwhile: a chunk
    being copied may clobber the ``max_block`` oldest frames, so those count as gone.

    Args:
        capacity: frames kept.
        n_channels: channels per frame.
        max_block: largest chunk the producer copies at once.
    """

    def __init__(self, capacity: int, n_channels: int, max_block: int):
        if not 1 <= max_block < capacity or n_channels < 1:
            raise ValueError(
                f"need 1 <= max_block < capacity and n_channels >= 1, got max_block={max_block}, "
                f"capacity={capacity}, n_channels={n_channels}"
            )
        self.capacity = int(capacity)
        self.n_channels = int(n_channels)
        self.max_block = int(max_block)
        self._buf = np.zeros((self.capacity, self.n_channels), np.float32)
        self.written = 0

    def _copy(self, block, n: int) -> None:
        # block None: n silent frames.
        cap = self.capacity
        for a in range(0, n, self.max_block):
            m = min(self.max_block, n - a)
            i = self.written % cap
            first = min(m, cap - i)
            if block is None:
                self._buf[i : i + first] = 0.0
                self._buf[: m - first] = 0.0
            else:
                self._buf[i : i + first] = block[a : a + first]
                self._buf[: m - first] = block[a + first : a + m]
            self.written += m

    def write(self, block) -> None:
        """Appends ``block`` (n, n_channels)."""
        self._copy(block, len(block))

    def write_zeros(self, n: int) -> None:
        """Appends ``min(n, capacity)`` silent frames (lost input)."""
        self._copy(None, min(int(n), self.capacity))

    def oldest_valid(self) -> int:
        """The oldest frame index a read can still return."""
        return self.written - self.capacity + self.max_block

    def read(self, end: int, out: np.ndarray) -> bool:
        """Copies frames ``[end - len(out), end)`` into ``out`` (len(out), n_channels); frames
        before 0 are zeros. False (``out`` unspecified) when they are not all available: not
        written yet, or already overwritten."""
        n, cap = len(out), self.capacity
        start = end - n
        lo = max(start, 0)
        if end > self.written or lo < self.oldest_valid() or n > cap - self.max_block:
            return False
        out[: lo - start] = 0.0
        i, m = lo % cap, end - lo
        first = min(m, cap - i)
        out[lo - start : lo - start + first] = self._buf[i : i + first]
        out[lo - start + first :] = self._buf[: m - first]
        return lo >= self.oldest_valid()


def hop_samples(fs_hz: int, rate_hz: float = AUDIO_RATE_HZ) -> int:
    """Samples per hop: ``fs_hz / rate_hz``, which must be a whole number."""
    hop = fs_hz / float(rate_hz)
    if not (math.isfinite(hop) and hop >= 1 and abs(hop - round(hop)) < 1e-9):
        raise ValueError(
            f"rate_hz={rate_hz!r} must divide fs_hz={fs_hz} into whole samples (e.g. 10 Hz)"
        )
    return int(round(hop))


class AudioSource:
    """Base of the audio sources: the hop schedule, the window checks, the counters.

    Args:
        setup: the rig (microphone order, channels, rate); windows are in its microphone order.
        window_s: window length (``AudioConfig.window_s``; ``n_window = round(window_s * fs)``).
        rate_hz: windows per second of audio (the paper: 10).
        clip_level: a microphone reaching ``|x| >= clip_level`` in a window is flagged clipped
            (sound-card units: 1.0 is full scale).

    Subclasses provide ``_available()`` (frames every channel has), ``_fill(end, out)`` (copy
    the window ending at ``end`` into ``out``; False if not possible), ``_wait(end, deadline)``
    and optionally ``_start()``, ``_stop()``, ``_on_timeout()``, and set ``drop_late``.
    """

    drop_late = True

    def __init__(
        self,
        setup: Setup,
        window_s: float = 1.0,
        rate_hz: float = AUDIO_RATE_HZ,
        clip_level: float = 0.999,
    ):
        if not isinstance(setup, Setup):
            raise ValueError(f"setup must be an audio.calibration.Setup, got {type(setup)}")
        self.setup = setup
        self.fs_hz = int(setup.fs_hz)
        self.hop = hop_samples(self.fs_hz, rate_hz)
        if not (math.isfinite(float(window_s)) and float(window_s) > 0):
            raise ValueError(f"window_s must be > 0 s, got {window_s!r}")
        self.n_window = int(round(float(window_s) * self.fs_hz))
        if not clip_level > 0:
            raise ValueError(f"clip_level must be > 0, got {clip_level!r}")
        self.clip_level = float(clip_level)
        self.n_mics = setup.n_mics
        self._next_end = self.hop
        self._last: tuple[np.ndarray, float] | None = None
        self._out = np.zeros((self.n_mics, self.n_window), np.float32)
        # Every integer counter of SourceStats (all fields but the two tuples at the end).
        self._counts = {f.name: 0 for f in dataclasses.fields(SourceStats)[:-2]}
        self._flags: tuple[tuple[int, ...], tuple[int, ...]] = ((), ())
        self.running = False

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> AudioSource:
        """Starts capturing (or the replay clock). Returns self."""
        if not self.running:
            self._start()
            self.running = True
        return self

    def stop(self) -> None:
        """Stops capturing; the counters and the last window stay readable."""
        if self.running:
            self.running = False
            self._stop()

    def __enter__(self) -> AudioSource:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def __iter__(self) -> Iterator[tuple[np.ndarray, float]]:
        """``read_window()`` until the source ends (a replay's end; live sources do not end)."""
        while True:
            try:
                yield self.read_window()
            except EOFError:
                return

    # -- reading ---------------------------------------------------------------------------
    def read_window(self, timeout_s: float | None = None) -> tuple[np.ndarray, float]:
        """The next window of the hop schedule.

        Waits until the next hop boundary has been captured (at most ``timeout_s``; default
        five hops). A late reader gets the newest boundary (passed ones counted in
        ``skipped_hops``); a wait that times out returns the previous window (a silent one
        before any) with its timestamp and counts a timeout.

        Returns:
            ``(window, t_s)``: window (n_mics, n_window) float32 in the setup's microphone order
            (a fresh array), t_s the sample-clock time of its last sample plus one (seconds).

        Raises:
            EOFError: a replay has no further complete hop (live sources never raise here).
        """
        if not self.running:
            self.start()
        timeout_s = 5 * self.hop / self.fs_hz if timeout_s is None else float(timeout_s)
        end = self._next_end
        if self.drop_late:
            newest = (self._available() // self.hop) * self.hop
            if newest > end:
                self._counts["skipped_hops"] += (newest - end) // self.hop
                end = newest
        deadline = time.monotonic() + timeout_s
        if not (self._wait(end, deadline) and self._fill(end, self._out)):
            return self._timed_out()
        self._next_end = end + self.hop
        return self._finish(end)

    def latest_window(self) -> tuple[np.ndarray, float] | None:
        """The newest ``n_window`` samples whatever the hop schedule, or None when nothing has
        been captured; does not advance the schedule or the counters."""
        end = self._available()
        out = np.zeros_like(self._out)
        if end <= 0 or not self._fill(end, out):
            return None
        return out, end / self.fs_hz

    def check_config(self, config) -> None:
        """Raises ValueError unless the front-end ``config`` (an ``audio.frontend.AudioConfig``)
        takes these windows: the same rate and ``config.n_samples == n_window``."""
        if int(config.fs_hz) != self.fs_hz or int(config.n_samples) != self.n_window:
            raise ValueError(
                f"front-end config wants {config.n_samples} samples at {config.fs_hz} Hz; this "
                f"source gives {self.n_window} at {self.fs_hz} Hz (setup {self.setup.name!r})"
            )

    @property
    def stats(self) -> SourceStats:
        """A snapshot of the counters."""
        counts = dict(self._counts)
        for k, v in self._device_counts().items():
            counts[k] += v
        return SourceStats(**counts, dead_mics=self._flags[0], clipped_mics=self._flags[1])

    # -- internals ---------------------------------------------------------------------------
    def _finish(self, end: int) -> tuple[np.ndarray, float]:
        w = self._out.copy()
        bad = ~np.isfinite(w)
        if bad.any():
            self._counts["nonfinite_samples"] += int(bad.sum())
            w[bad] = 0.0
        peak = np.max(np.abs(w), axis=-1)
        heard = peak > 0
        dead = tuple(int(i) for i in np.flatnonzero(~heard)) if heard.any() else ()
        clipped = tuple(int(i) for i in np.flatnonzero(peak >= self.clip_level))
        self._counts["silent_windows"] += int(not heard.any())
        self._counts["dead_mic_windows"] += int(bool(dead))
        self._counts["clipped_mic_windows"] += int(bool(clipped))
        self._counts["windows"] += 1
        self._flags = (dead, clipped)
        self._last = (w, end / self.fs_hz)
        return w.copy(), end / self.fs_hz

    def _timed_out(self) -> tuple[np.ndarray, float]:
        self._counts["timeouts"] += 1
        self._on_timeout()
        if self._last is None:
            return np.zeros_like(self._out), 0.0
        return self._last[0].copy(), self._last[1]

    def _device_counts(self) -> dict:
        return {}

    def _start(self) -> None:
        pass

    def _stop(self) -> None:
        pass

    def _on_timeout(self) -> None:
        pass

    def _available(self) -> int:
        raise NotImplementedError

    def _fill(self, end: int, out: np.ndarray) -> bool:
        raise NotImplementedError

    def _wait(self, end: int, deadline: float) -> bool:
        raise NotImplementedError


class _DeviceCounters:
    """Counters one device callback writes (single writer; the reader sums snapshots)."""

    __slots__ = ("xruns", "input_overflows", "dropped_frames", "device_errors", "expected_adc")

    def __init__(self):
        self.xruns = self.input_overflows = self.dropped_frames = self.device_errors = 0
        self.expected_adc: float | None = None


#: ``stream_factory(device, samplerate, blocksize, callback, finished_callback) -> stream`` with
#: ``start()``, ``stop()``, ``close()`` and ``active``; ``callback(indata, frames, time, status)``
#: is ``sounddevice``'s input callback.
StreamFactory = Callable[..., object]


def sounddevice_stream(device: Device, samplerate, blocksize, callback, finished_callback):
    """The default stream factory: a float32 ``sounddevice.InputStream`` of ``device``."""
    import sounddevice  # optional dependency (the ``robot`` extra); needs PortAudio

    dev = device.index if device.index is not None else device.name
    if device.index is None and device.name == "default":
        dev = None
    return sounddevice.InputStream(
        device=dev,
        channels=device.n_channels,
        samplerate=samplerate,
        blocksize=blocksize,
        dtype="float32",
        callback=callback,
        finished_callback=finished_callback,
    )


class LiveSource(AudioSource):
    """Capture from the setup's sound cards, one PortAudio input stream (and callback) per device.

    Each callback writes its device's channels into that device's :class:`RingBuffer`; a window
    ends at the same sample index on every device (the devices' clocks are taken as equal; drift
    between separate cards is not corrected). Lost input (a jump of the callback's
    ``inputBufferAdcTime`` beyond half a block) is zero-filled and counted; a device that stops is
    reopened by the next ``read_window`` that times out.

    Args:
        setup: the rig; ``setup.devices`` are opened with their ``n_channels`` at ``fs_hz``.
        window_s, rate_hz, clip_level: see :class:`AudioSource`.
        blocksize: frames per callback (default a quarter hop, 25 ms at 16 kHz and 10 Hz).
        buffer_s: audio kept per device beyond one window (seconds).
        stream_factory: builds a stream (see ``StreamFactory``; default
            :func:`sounddevice_stream`); tests inject a fake one.
        poll_s: sleep between checks while ``read_window`` waits.
    """

    def __init__(
        self,
        setup: Setup,
        window_s: float = 1.0,
        rate_hz: float = AUDIO_RATE_HZ,
        clip_level: float = 0.999,
        *,
        blocksize: int | None = None,
        buffer_s: float = 2.0,
        stream_factory: StreamFactory | None = None,
        poll_s: float = 0.002,
    ):
        super().__init__(setup, window_s, rate_hz, clip_level)
        self.blocksize = max(1, self.hop // 4) if blocksize is None else int(blocksize)
        if self.blocksize < 1:
            raise ValueError(f"blocksize must be >= 1, got {blocksize!r}")
        if not buffer_s > 0:
            raise ValueError(f"buffer_s must be > 0, got {buffer_s!r}")
        cap = self.n_window + int(math.ceil(buffer_s * self.fs_hz)) + self.blocksize
        self.stream_factory = sounddevice_stream if stream_factory is None else stream_factory
        self.poll_s = float(poll_s)
        self._rings = [RingBuffer(cap, d.n_channels, self.blocksize) for d in setup.devices]
        self._maps = [setup.device_channel_index(d.name) for d in setup.devices]
        self._tmp = [np.zeros((self.n_window, d.n_channels), np.float32) for d in setup.devices]
        self._dev = [_DeviceCounters() for _ in setup.devices]
        self._streams: list = [None] * len(setup.devices)
        self._finished = [False] * len(setup.devices)
        self.callbacks = [self._make_callback(i) for i in range(len(setup.devices))]

    def _make_callback(self, i: int):
        ring, counters, fs = self._rings[i], self._dev[i], float(self.fs_hz)

        def callback(indata, frames, time_info, status):
            try:
                if status:
                    counters.xruns += 1
                    if getattr(status, "input_overflow", False):
                        counters.input_overflows += 1
                adc = float(getattr(time_info, "inputBufferAdcTime", 0.0) or 0.0)
                if adc > 0:
                    if counters.expected_adc is not None:
                        gap = int(round((adc - counters.expected_adc) * fs))
                        if gap > frames // 2:
                            # Zero-fill (at most one buffer) so the sample clock keeps pace.
                            counters.dropped_frames += gap
                            ring.write_zeros(gap)
                    counters.expected_adc = adc + frames / fs
                ring.write(indata)
            except Exception:  # noqa: BLE001 - nothing may escape into PortAudio's thread
                counters.device_errors += 1

        return callback

    def _open(self, i: int) -> None:
        d = self.setup.devices[i]

        def finished():
            self._finished[i] = True

        try:
            s = self.stream_factory(d, self.fs_hz, self.blocksize, self.callbacks[i], finished)
            s.start()
        except Exception as e:
            raise ValueError(
                f"cannot open input device {d.name!r} (index {d.index}) with {d.n_channels} "
                f"channels at {self.fs_hz} Hz: {type(e).__name__}: {e}"
            ) from e
        self._streams[i] = s
        self._finished[i] = False
        self._dev[i].expected_adc = None

    def _start(self) -> None:
        for i in range(len(self._streams)):
            self._open(i)

    def _stop(self) -> None:
        for i, s in enumerate(self._streams):
            if s is not None:
                for f in (s.stop, s.close):
                    try:
                        f()
                    except Exception:  # noqa: BLE001 - a dead device may fail to stop
                        self._dev[i].device_errors += 1
            self._streams[i] = None

    def _on_timeout(self) -> None:
        for i, s in enumerate(self._streams):
            if s is None or self._finished[i] or not getattr(s, "active", True):
                try:
                    if s is not None:
                        s.close()
                except Exception:  # noqa: BLE001
                    self._dev[i].device_errors += 1
                try:
                    self._open(i)
                    self._counts["restarts"] += 1
                except ValueError:
                    self._dev[i].device_errors += 1

    def _device_counts(self) -> dict:
        keys = ("xruns", "input_overflows", "dropped_frames", "device_errors")
        return {k: sum(getattr(c, k) for c in self._dev) for k in keys}

    def _available(self) -> int:
        return min(r.written for r in self._rings)

    def _wait(self, end: int, deadline: float) -> bool:
        while self._available() < end:
            if time.monotonic() >= deadline:
                return False
            time.sleep(self.poll_s)
        return True

    def _fill(self, end: int, out: np.ndarray) -> bool:
        for ring, tmp, (mics, chans) in zip(self._rings, self._tmp, self._maps, strict=True):
            if not ring.read(end, tmp):
                return False
            out[mics] = tmp[:, chans].T
        return True
