"""Recorded audio: multichannel WAV/FLAC files read whole, and their replay as an audio source.

:func:`load_multichannel` reads every channel of a file (``audio.sources.load_wav`` mixes a
sound clip down to mono); :class:`FileSource` replays a recording of a rig through the same
interface as a live capture (``audio.capture.AudioSource``): the setup's channel map, the 10 Hz
hop schedule, the counters. Both need ``soundfile`` (libsndfile).
"""

from __future__ import annotations

import os
import time
from math import gcd

import numpy as np

from audio.calibration import Setup
from audio.capture import AUDIO_RATE_HZ, AudioSource
from s2a2_jax.vocab import check_choice

#: What to do with NaN or infinite samples in a file: replace them by 0 (and count), or raise.
NAN_POLICIES = ("zero", "raise")


def _soundfile():
    try:
        import soundfile
    except ImportError as e:  # pragma: no cover - soundfile is in the test and robot extras
        raise ImportError(
            "reading multichannel recordings needs soundfile: pip install soundfile"
        ) from e
    return soundfile


def read_multichannel(path) -> tuple[np.ndarray, int]:
    """Every channel of a WAV/FLAC (any format libsndfile reads), as stored.

    Args:
        path: the file.

    Returns:
        ``(x, rate_hz)``: x (n_samples, n_channels) float32 (integer PCM scaled to [-1, 1)),
        rate_hz the file's sampling rate.

    Raises:
        FileNotFoundError: no such file. ValueError: unreadable or empty (the file named).
    """
    sf = _soundfile()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"recording not found: {path!r}")
    try:
        x, rate = sf.read(path, dtype="float32", always_2d=True)
    except Exception as e:  # noqa: BLE001 - libsndfile errors become a named ValueError
        raise ValueError(f"cannot read recording {path!r}: {type(e).__name__}: {e}") from e
    if x.size == 0:
        raise ValueError(f"recording {path!r} holds no samples")
    return x, int(rate)


def _clean(x: np.ndarray, nan_policy: str, path: str) -> int:
    """Zeroes non-finite samples of ``x`` in place (or raises); returns how many there were."""
    check_choice("nan_policy", nan_policy, NAN_POLICIES)
    bad = ~np.isfinite(x)
    n_bad = int(bad.sum())
    if n_bad and nan_policy == "raise":
        first = np.argwhere(bad)[0]
        raise ValueError(
            f"recording {path!r} holds {n_bad} non-finite samples (first: sample {first[0]}, "
            f"channel {first[1]}); pass nan_policy='zero' to replace them by 0"
        )
    x[bad] = 0.0
    return n_bad


def _resample(x: np.ndarray, rate_hz: int, fs_hz: int) -> np.ndarray:
    import scipy.signal

    g = gcd(int(rate_hz), int(fs_hz))
    y = scipy.signal.resample_poly(x.astype(np.float64), fs_hz // g, rate_hz // g, axis=0)
    return np.ascontiguousarray(y, np.float32)


def load_multichannel(
    path, fs: int = 16000, *, resample: bool = True, nan_policy: str = "raise"
) -> np.ndarray:
    """A multichannel recording at ``fs``, every channel kept.

    Args:
        path: a WAV/FLAC file.
        fs: the rate wanted (Hz); a file at another rate is resampled
            (``scipy.signal.resample_poly``) unless ``resample`` is False.
        resample: allow resampling; False makes a rate mismatch an error.
        nan_policy: ``"raise"`` (default) on NaN or infinite samples, or ``"zero"`` them.

    Returns:
        (n_samples, n_channels) float32, sound-card order (see ``Setup.to_mic_order``).

    Raises:
        FileNotFoundError: no such file. ValueError: unreadable, empty, non-finite samples
            (with ``"raise"``), or the wrong rate with ``resample=False``.
    """
    if isinstance(fs, bool) or not isinstance(fs, (int, np.integer)) or fs <= 0:
        raise ValueError(f"fs must be a positive integer sampling rate in Hz, got {fs!r}")
    x, rate = read_multichannel(path)
    _clean(x, nan_policy, os.fspath(path))
    if rate != fs:
        if not resample:
            raise ValueError(
                f"recording {os.fspath(path)!r} is at {rate} Hz, {fs} Hz wanted; pass "
                f"resample=True to resample it"
            )
        x = _resample(x, rate, int(fs))
    return x


class FileSource(AudioSource):
    """A recording of the rig replayed as an audio source (same windows as a live capture).

    The file is read whole at construction (32 channels at 16 kHz: 2 MB per second of audio),
    its non-finite samples are replaced by 0 and counted in ``stats.nonfinite_samples``
    (``nan_policy="zero"``, the default, so a replay never stops on a bad sample) or raise
    (``"raise"``), it is resampled to the setup's rate if needed, then mapped to the front-end's
    microphone order. The trailing partial hop is not replayed; after the last complete hop
    ``read_window`` raises EOFError (iterating the source stops there).

    Args:
        path: a WAV (float or integer PCM; RF64/W64 for files over 4 GB) with the channels of
            every device of ``setup`` side by side in the order of ``setup.devices`` (extra
            trailing channels are ignored); FLAC works for rigs of at most 8 channels (FLAC's
            limit).
        setup: the rig the file was recorded with.
        window_s, rate_hz, clip_level: see ``AudioSource``.
        realtime: pace the replay in real time (a late reader skips hops, like a live one);
            False: as fast as the reader goes, no hop ever skipped.
        resample: resample a file at another rate than ``setup.fs_hz``; False: a ValueError.
        nan_policy: ``"zero"`` or ``"raise"`` (see above).

    Raises:
        ValueError: the file has fewer channels than the setup maps (the microphone and channel
            named), the wrong rate with ``resample=False``, non-finite samples with ``"raise"``.
    """

    def __init__(
        self,
        path,
        setup: Setup,
        window_s: float = 1.0,
        rate_hz: float = AUDIO_RATE_HZ,
        clip_level: float = 0.999,
        *,
        realtime: bool = False,
        resample: bool = True,
        nan_policy: str = "zero",
    ):
        super().__init__(setup, window_s, rate_hz, clip_level)
        self.path = os.fspath(path)
        x, rate = read_multichannel(self.path)
        need = int(setup.channel_index.max()) + 1
        if x.shape[1] < need:
            mic = int(np.argmax(setup.channel_index))
            a, m = divmod(mic, setup.geometry.mics_per_array)
            raise ValueError(
                f"recording {self.path!r} has {x.shape[1]} channels; setup {setup.name!r} needs "
                f"{need} (array {a} mic {m} is on column {need - 1} of the devices "
                f"{[d.name for d in setup.devices]} side by side)"
            )
        if rate != self.fs_hz and not resample:
            raise ValueError(
                f"recording {self.path!r} is at {rate} Hz but setup {setup.name!r} is at "
                f"{self.fs_hz} Hz; pass resample=True to resample it"
            )
        self._counts["nonfinite_samples"] += _clean(x, nan_policy, self.path)
        self.file_rate_hz = rate
        if rate != self.fs_hz:
            x = _resample(x, rate, self.fs_hz)
        self._data = np.ascontiguousarray(setup.to_mic_order(x).T)  # (n_mics, n)
        self.n_samples = self._data.shape[1]
        self.realtime = bool(realtime)
        self.drop_late = self.realtime
        self._t0: float | None = None

    @property
    def duration_s(self) -> float:
        """Length of the (resampled) recording in seconds."""
        return self.n_samples / self.fs_hz

    def _start(self) -> None:
        self._t0 = time.monotonic()

    def _available(self) -> int:
        if not self.realtime:
            return self.n_samples
        played = int((time.monotonic() - self._t0) * self.fs_hz) if self._t0 else 0
        return min(self.n_samples, played)

    def _wait(self, end: int, deadline: float) -> bool:
        if end > self.n_samples:
            raise EOFError(
                f"end of recording {self.path!r} ({self.duration_s:.3f} s; next window would "
                f"end at {end / self.fs_hz:.3f} s)"
            )
        if self.realtime:
            due = self._t0 + end / self.fs_hz
            if due > deadline:
                time.sleep(max(0.0, deadline - time.monotonic()))
                return False
            time.sleep(max(0.0, due - time.monotonic()))
        return True

    def _fill(self, end: int, out: np.ndarray) -> bool:
        if end > self.n_samples:
            return False
        n = out.shape[1]
        lo = max(end - n, 0)
        out[:, : n - (end - lo)] = 0.0
        out[:, n - (end - lo) :] = self._data[:, lo:end]
        return True
