"""Shoebox room acoustics with the image-source method, batched in JAX.

This follows pyroomacoustics 0.10.1 (``pra.ShoeBox`` with ``rir_hpf_enable`` off) sample for
sample:

* images: every integer triple ``(i, j, k)`` with ``|i| + |j| + |k| <= max_order`` (63 images at
  order 3); along an axis of length ``L`` image ``i`` lies at ``i L + s`` (``i`` even) or
  ``(i + 1) L - s`` (``i`` odd) and has hit ``|i|`` walls;
* amplitude ``sqrt(1 - absorption) ** (|i| + |j| + |k|) / distance`` (no ``1 / (4 pi)``);
* each image is written into the RIR as an 81-tap Hann-windowed sinc centred on its fractional
  arrival sample ``fs * distance / c + 40`` (a global delay of 40 samples), with the sinc read
  from pyroomacoustics' float32 look-up table (granularity 20) with linear interpolation;
* ``simulate`` convolves each RIR with the signal (full convolution).

pyroomacoustics gives each microphone an RIR of its own length
``ceil(fs * d_max / c + 81) + 1`` (``d_max`` its farthest image). Under ``jit`` every shape is
static, so here every RIR has ``room.n_taps`` taps: that formula at the largest image distance
any source/microphone pair inside the room can have. pyroomacoustics' RIR is a prefix of ours; the
samples past it are exactly zero.

Streaming (`init_stream`, `render_block`, `read_window`) renders a hop at a time for a source that
may move or switch off between hops, carrying the reverberant tail (overlap-add) and keeping a
ring buffer of the last window of microphone samples.

Validation: the public functions check shapes and ranks always (they are static) and check values
(finite, inside the room) eagerly whenever the inputs are concrete. Inside ``jit``/``vmap`` values
are tracers and are not checked; pass ``checkify_checks=True`` and wrap the caller in
``jax.experimental.checkify.checkify`` for a checked path inside ``jit``, e.g.::

    f = checkify.checkify(jax.jit(lambda s, m: rir(room, s, m, checkify_checks=True)))
    err, h = f(source_pos, mic_pos)
    err.throw()   # raises if a position was outside the room or not finite
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

#: pyroomacoustics' fractional-delay filter length and its half (the global delay in samples).
FRAC_DELAY_LENGTH = 81
GLOBAL_DELAY = FRAC_DELAY_LENGTH // 2
#: pyroomacoustics' sinc look-up-table granularity (table entries per sample).
SINC_LUT_GRANULARITY = 20


# ----------------------------------------------------------------------------------------------
# Room description
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ShoeBox:
    """A rectangular room with the same energy absorption on every wall.

    Frozen and hashable, and registered as a pytree with no leaves, so it can be passed straight
    through ``jax.jit`` / ``jax.vmap`` (it acts as a static argument).

    Attributes:
        size_m: (3,) room dimensions in metres; the room spans ``[0, size_m[d]]`` on axis ``d``.
        absorption: energy absorption coefficient of the walls, in [0, 1).
        max_order: maximum reflection order (>= 0).
        fs: sampling rate in Hz.
        c: speed of sound in m/s.
    """

    size_m: tuple = (10.0, 10.0, 3.0)
    absorption: float = 0.3
    max_order: int = 3
    fs: int = 16000
    c: float = 343.0

    def __post_init__(self):
        try:
            size = tuple(float(v) for v in self.size_m)
        except (TypeError, ValueError):
            raise ValueError(f"size_m must be 3 positive numbers, got {self.size_m!r}") from None
        if len(size) != 3 or not all(math.isfinite(v) and v > 0 for v in size):
            raise ValueError(f"size_m must be 3 finite positive lengths in m, got {self.size_m!r}")
        a = self.absorption
        if isinstance(a, bool) or not isinstance(a, (int, float, np.floating, np.integer)):
            raise ValueError(f"absorption must be a float in [0, 1), got {a!r}")
        if not (math.isfinite(float(a)) and 0.0 <= float(a) < 1.0):
            raise ValueError(f"absorption must be in [0, 1), got {a!r}")
        order = self.max_order
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
            raise ValueError(f"max_order must be an integer >= 0, got {order!r}")
        if isinstance(self.fs, bool) or not isinstance(self.fs, (int, np.integer)) or self.fs <= 0:
            raise ValueError(f"fs must be a positive integer (Hz), got {self.fs!r}")
        if not (math.isfinite(float(self.c)) and float(self.c) > 0):
            raise ValueError(f"c must be a positive speed in m/s, got {self.c!r}")
        object.__setattr__(self, "size_m", size)
        object.__setattr__(self, "absorption", float(a))
        object.__setattr__(self, "max_order", int(order))
        object.__setattr__(self, "fs", int(self.fs))
        object.__setattr__(self, "c", float(self.c))

    @property
    def n_images(self) -> int:
        """Number of image sources (including the direct path)."""
        return len(_image_indices(self.max_order))

    @property
    def max_distance_m(self) -> float:
        """Largest image-to-microphone distance possible for positions inside the room (m)."""
        ijk = _image_indices(self.max_order)
        # Along an axis, |image - mic| <= (|i| + 1) L, reached at the room's corners.
        span = (np.abs(ijk) + 1) * np.asarray(self.size_m)
        return float(np.sqrt((span**2).sum(-1)).max())

    @property
    def n_taps(self) -> int:
        """Static RIR length: pyroomacoustics' per-microphone length at `max_distance_m`."""
        return int(math.ceil(self.max_distance_m * self.fs / self.c + 2 * GLOBAL_DELAY + 1)) + 1


jax.tree_util.register_dataclass(
    ShoeBox, data_fields=[], meta_fields=["size_m", "absorption", "max_order", "fs", "c"]
)


@functools.lru_cache(maxsize=16)
def _image_indices(max_order: int) -> np.ndarray:
    """(n_images, 3) int32 reflection indices with |i|+|j|+|k| <= max_order, direct path first."""
    r = np.arange(-max_order, max_order + 1)
    ijk = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    ijk = ijk[np.abs(ijk).sum(-1) <= max_order]
    order = np.argsort(np.abs(ijk).sum(-1), kind="stable")
    out = ijk[order].astype(np.int32)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=1)
def _sinc_table() -> np.ndarray:
    """(granularity + 2, 81) float32 Hann-windowed sinc rows: row ``j`` holds tap ``k`` at LUT
    entry ``j + k * granularity``, as pyroomacoustics' builder reads it.

    The LUT abscissae are accumulated in float32 (``n += 1 / granularity`` from ``-41``) like the
    C++ loop, so the table matches pyroomacoustics' bit for bit up to ``sin`` rounding.
    """
    fdl, gran = FRAC_DELAY_LENGTH, SINC_LUT_GRANULARITY
    half = (fdl - 1) // 2
    lut_size = (fdl + 2) * gran
    steps = np.full(lut_size, np.float32(1.0) / np.float32(gran), dtype=np.float32)
    steps[0] = np.float32(-half - 1)
    n = np.cumsum(steps, dtype=np.float32)  # sequential float32 accumulation
    pi = np.float32(np.pi)
    with np.errstate(invalid="ignore", divide="ignore"):
        lut = np.where(n == 0, np.float32(1), np.sin(pi * n) / (pi * n)).astype(np.float32)
    k = np.arange(fdl, dtype=np.float32)
    hann = np.float32(0.5) - np.float32(0.5) * np.cos(pi * np.float32(2) * k / np.float32(fdl - 1))
    rows = np.arange(gran + 2)[:, None] + gran * np.arange(fdl)[None, :]
    table = (hann[None, :] * lut[rows]).astype(np.float32)
    table.setflags(write=False)
    return table


# ----------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------


def _concrete(x):
    """``np.asarray(x)`` for a concrete value, ``None`` for a tracer (inside jit/vmap)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError, TypeError):
        return None


def _check_room(room):
    if not isinstance(room, ShoeBox):
        raise ValueError(f"room must be an audio.room.ShoeBox, got {type(room).__name__}")


def _check_positions(room: ShoeBox, source_pos, mic_pos):
    """Shape checks always; value checks when the inputs are concrete."""
    if source_pos is not None and np.shape(source_pos) != (3,):
        raise ValueError(f"source_pos must have shape (3,), got {np.shape(source_pos)}")
    if np.ndim(mic_pos) != 2 or np.shape(mic_pos)[1] != 3 or np.shape(mic_pos)[0] < 1:
        raise ValueError(f"mic_pos must have shape (n_mics, 3), got {np.shape(mic_pos)}")
    size = np.asarray(room.size_m)
    for name, x in (("source_pos", source_pos), ("mic_pos", mic_pos)):
        v = None if x is None else _concrete(x)
        if v is None:
            continue
        v = v.astype(np.float64)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite, got {v.tolist()}")
        inside = np.all((v > 0) & (v < size), axis=-1)
        if not np.all(inside):
            bad = v.reshape(-1, 3)[~inside.reshape(-1)][0]
            raise ValueError(
                f"{name} {bad.tolist()} is outside the room; positions must lie strictly inside "
                f"(0, {size.tolist()}) m"
            )
    src, mic = _concrete(source_pos), _concrete(mic_pos)
    if source_pos is not None and src is not None and mic is not None:
        d = np.linalg.norm(mic.astype(np.float64) - src.astype(np.float64), axis=-1)
        if np.any(d == 0):
            raise ValueError(
                f"source_pos {src.tolist()} coincides with microphone {int(np.argmin(d))}; the "
                "image-source gain 1/distance is infinite there"
            )


def _checkify_positions(room: ShoeBox, source_pos, mic_pos):
    """The checked path inside jit: `checkify.check` the positions (needs `checkify.checkify`)."""
    from jax.experimental import checkify

    size = jnp.asarray(room.size_m, jnp.float32)
    for name, x in (("source_pos", source_pos), ("mic_pos", mic_pos)):
        x = jnp.reshape(x, (-1, 3))
        ok = jnp.all(jnp.isfinite(x)) & jnp.all((x > 0) & (x < size))
        checkify.check(
            ok,
            f"{name} {{v}} must be finite and strictly inside the room (0, {room.size_m}) m",
            v=x,
        )


def _check_signal(signal, name="signal", length=None):
    if np.ndim(signal) != 1:
        raise ValueError(
            f"{name} must be a 1-D array (n_samples,), got rank {np.ndim(signal)} with shape "
            f"{np.shape(signal)}"
        )
    if length is not None and np.shape(signal)[0] != length:
        raise ValueError(f"{name} must have {length} samples (the hop), got {np.shape(signal)[0]}")
    if np.shape(signal)[0] < 1:
        raise ValueError(f"{name} must have at least one sample, got shape {np.shape(signal)}")
    v = _concrete(signal)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(
            f"{name} must be finite; it has {int(np.sum(~np.isfinite(v)))} bad samples"
        )


# ----------------------------------------------------------------------------------------------
# Core (pure, jittable, vmappable)
# ----------------------------------------------------------------------------------------------


def _paths(room: ShoeBox, source_pos, mic_pos):
    """Arrival sample and gain of every image at every microphone.

    Returns:
        sample: (n_mics, n_images) float32 fractional arrival sample incl. the global delay.
        gain: (n_mics, n_images) float32 amplitude (reflections / distance).
    """
    ijk = jnp.asarray(_image_indices(room.max_order))
    size = jnp.asarray(room.size_m, jnp.float32)
    src = jnp.asarray(source_pos, jnp.float32)
    mic = jnp.asarray(mic_pos, jnp.float32)
    even = (ijk % 2) == 0
    images = jnp.where(even, ijk * size + src, (ijk + 1) * size - src)  # (n_img, 3)
    hits = np.abs(_image_indices(room.max_order)).sum(-1)
    beta = np.float32(np.sqrt(np.float32(1.0) - np.float32(room.absorption)))
    refl = jnp.asarray(beta ** hits.astype(np.float32), jnp.float32)  # (n_img,)
    dist = jnp.sqrt(jnp.sum((images[None, :, :] - mic[:, None, :]) ** 2, axis=-1))
    sample = dist * jnp.float32(room.fs / room.c) + jnp.float32(GLOBAL_DELAY)
    return sample, refl[None, :] / dist


def _rir_core(room: ShoeBox, source_pos, mic_pos):
    """(n_mics, n_taps) RIRs; see `rir`."""
    sample, gain = _paths(room, source_pos, mic_pos)
    n_mics, n_img = sample.shape
    gran = SINC_LUT_GRANULARITY
    table = jnp.asarray(_sinc_table())
    ip = jnp.floor(sample)
    fp = sample - ip
    x = (1.0 - fp) * gran
    j = jnp.clip(jnp.floor(x), 0, gran).astype(jnp.int32)
    xo = (x - j)[..., None]
    lo = table[j]
    hi = table[j + 1]
    filt = gain[..., None] * (lo + xo * (hi - lo))  # (n_mics, n_img, 81)
    start = ip.astype(jnp.int32) - GLOBAL_DELAY
    rows = jnp.broadcast_to(jnp.arange(n_mics, dtype=jnp.int32)[:, None], start.shape)
    idx = jnp.stack([rows, start], axis=-1).reshape(n_mics * n_img, 2)
    # One windowed scatter-add per path (81 contiguous taps each): far cheaper than 81 scalar
    # updates. A window that does not fit (only for positions outside the room) is dropped.
    dims = jax.lax.ScatterDimensionNumbers(
        update_window_dims=(1,), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0, 1)
    )
    out = jnp.zeros((n_mics, room.n_taps), jnp.float32)
    return jax.lax.scatter_add(
        out,
        idx,
        filt.reshape(n_mics * n_img, FRAC_DELAY_LENGTH),
        dims,
        mode=jax.lax.GatherScatterMode.FILL_OR_DROP,
    )


@functools.lru_cache(maxsize=64)
def _fft_size(n: int) -> int:
    """Smallest even 5-smooth length >= n (fast for both pocketfft/ducc and cuFFT)."""
    best = 1 << max(int(n) - 1, 1).bit_length()
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35 * 2
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def _convolve(h, x, n_out: int):
    """Full linear convolution of each row of ``h`` (m, a) with ``x`` (b,), first ``n_out``."""
    nfft = _fft_size(h.shape[-1] + x.shape[-1] - 1)
    spec = jnp.fft.rfft(h, nfft, axis=-1) * jnp.fft.rfft(x, nfft)[None, :]
    return jnp.fft.irfft(spec, nfft, axis=-1)[:, :n_out].astype(jnp.float32)


# ----------------------------------------------------------------------------------------------
# Public API: static simulation
# ----------------------------------------------------------------------------------------------


def rir(room: ShoeBox, source_pos, mic_pos, *, checkify_checks: bool = False):
    """Room impulse responses from one source to every microphone (pyroomacoustics' ISM RIR).

    Args:
        room: the room.
        source_pos: (3,) source position in metres, strictly inside the room.
        mic_pos: (n_mics, 3) microphone positions in metres, strictly inside the room.
        checkify_checks: also emit `checkify.check`s for the positions (for a checked path inside
            jit; the caller must be wrapped in ``jax.experimental.checkify.checkify``).

    Returns:
        (n_mics, room.n_taps) float32 RIRs, sample 0 at time 0 (the direct path arrives at
        ``fs * distance / c + 40`` samples). Jittable, vmappable over ``source_pos``.

    Raises:
        ValueError: wrong shapes; with concrete inputs, a non-finite position or one outside.
    """
    _check_room(room)
    _check_positions(room, source_pos, mic_pos)
    if checkify_checks:
        _checkify_positions(room, source_pos, mic_pos)
    return _rir_jit(room, jnp.asarray(source_pos, jnp.float32), jnp.asarray(mic_pos, jnp.float32))


def simulate(room: ShoeBox, source_pos, mic_pos, signal, *, checkify_checks: bool = False):
    """Microphone signals for one source playing ``signal`` (pyroomacoustics' ``simulate()``).

    Args:
        room: the room.
        source_pos: (3,) source position in metres.
        mic_pos: (n_mics, 3) microphone positions in metres.
        signal: (n_samples,) source signal at ``room.fs``.
        checkify_checks: see `rir`.

    Returns:
        (n_mics, n_samples + room.n_taps - 1) float32: the full convolution of every RIR with the
        signal. pyroomacoustics' output (shorter RIRs, length rounded up to even) is a prefix of
        it; the remaining samples are zero up to float rounding.
    """
    _check_room(room)
    _check_positions(room, source_pos, mic_pos)
    _check_signal(signal)
    if checkify_checks:
        _checkify_positions(room, source_pos, mic_pos)
    return _simulate_jit(
        room,
        jnp.asarray(source_pos, jnp.float32),
        jnp.asarray(mic_pos, jnp.float32),
        jnp.asarray(signal, jnp.float32),
    )


@jax.jit
def _rir_jit(room, source_pos, mic_pos):
    return _rir_core(room, source_pos, mic_pos)


@jax.jit
def _simulate_jit(room, source_pos, mic_pos, signal):
    h = _rir_core(room, source_pos, mic_pos)
    x = jnp.asarray(signal, jnp.float32)
    return _convolve(h, x, h.shape[-1] + x.shape[-1] - 1)


# ----------------------------------------------------------------------------------------------
# Public API: streaming
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StreamState:
    """Carried state of one environment's microphone stream (a pytree; vmap it over envs).

    Size per environment (float32), with ``M`` microphones, ``N = room.n_taps`` and ``W`` the
    window length in samples: ``4 * (M * (N - 1) + M * W + 3 * M) + 24`` bytes. For the paper's
    setup (M = 32, 10 x 10 x 3 m room at order 3 so N = 2011, W = 16000) that is about
    2.31 MB per environment (the 1.0 s window 2.05 MB, the tail 0.26 MB), 9.4 GB for 4096.

    Attributes:
        mic_pos: (M, 3) microphone positions in metres.
        tail: (M, N - 1) reverberant tail of the blocks rendered so far, to be added to the
            coming samples (overlap-add).
        window: (M, W) ring buffer of the last W output samples; `read_window` orders it.
        pos: () int32 index in ``window`` where the next block is written.
        n_blocks: () int32 number of blocks rendered.
        key: (2,) uint32 PRNG key for sensor noise.
        snr_db: () float32 sensor-noise SNR in dB (used only when ``noise`` is on).
        noise_ref_power: () float32 reference signal power for the noise; NaN means "the mean
            power of the current clean block over all microphones".
        hop: static hop in samples.
        noise: static flag: add sensor noise.
    """

    mic_pos: jax.Array
    tail: jax.Array
    window: jax.Array
    pos: jax.Array
    n_blocks: jax.Array
    key: jax.Array
    snr_db: jax.Array
    noise_ref_power: jax.Array
    hop: int = 1600
    noise: bool = False


jax.tree_util.register_dataclass(
    StreamState,
    data_fields=[
        "mic_pos",
        "tail",
        "window",
        "pos",
        "n_blocks",
        "key",
        "snr_db",
        "noise_ref_power",
    ],
    meta_fields=["hop", "noise"],
)


def init_stream(
    room: ShoeBox,
    mic_pos,
    *,
    hop: int = 1600,
    window_s: float = 1.0,
    snr_db: float | None = None,
    noise_ref_power: float | None = None,
    key=None,
) -> StreamState:
    """A silent stream for one environment.

    Args:
        room: the room.
        mic_pos: (n_mics, 3) microphone positions in metres (an ``ArrayGeometry.mic_pos``).
        hop: samples per `render_block` (1600 = 0.1 s at 16 kHz, the paper's 10 Hz update).
        window_s: length of the ring buffer in seconds (1.0 s in the paper); a whole number of
            hops.
        snr_db: sensor-noise SNR in dB; ``None`` (default, as in the paper) for no noise.
        noise_ref_power: signal power the SNR refers to; ``None`` uses each block's clean mean
            power over all microphones (so a silent block stays silent), a number gives a
            constant noise floor of ``noise_ref_power * 10 ** (-snr_db / 10)``.
        key: ``jax.random`` key (or an int seed) for the noise; required when ``snr_db`` is set.

    Returns:
        The state. For a batch, ``jax.vmap`` this over ``mic_pos`` / ``key`` or stack states.
    """
    _check_room(room)
    if np.ndim(mic_pos) != 2 or np.shape(mic_pos)[1] != 3:
        raise ValueError(f"mic_pos must have shape (n_mics, 3), got {np.shape(mic_pos)}")
    _check_positions(room, None, mic_pos)
    if isinstance(hop, bool) or not isinstance(hop, (int, np.integer)) or hop < 1:
        raise ValueError(f"hop must be a positive integer number of samples, got {hop!r}")
    win = round(float(window_s) * room.fs)
    if not (math.isfinite(float(window_s)) and win >= hop and win % hop == 0):
        raise ValueError(
            f"window_s={window_s!r} gives {win} samples; it must be a positive multiple of the hop "
            f"({hop} samples = {hop / room.fs} s)"
        )
    noise = snr_db is not None
    if noise:
        if not math.isfinite(float(snr_db)):
            raise ValueError(f"snr_db must be a finite number of dB or None, got {snr_db!r}")
        if key is None:
            raise ValueError("snr_db is set, so a jax.random key (or int seed) is required")
    if noise_ref_power is not None and not (
        math.isfinite(float(noise_ref_power)) and float(noise_ref_power) > 0
    ):
        raise ValueError(f"noise_ref_power must be > 0 or None, got {noise_ref_power!r}")
    if key is None:
        key = jax.random.PRNGKey(0)
    elif isinstance(key, (int, np.integer)):
        key = jax.random.PRNGKey(int(key))
    elif jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    n_mics = np.shape(mic_pos)[0]
    return StreamState(
        mic_pos=jnp.asarray(mic_pos, jnp.float32),
        tail=jnp.zeros((n_mics, room.n_taps - 1), jnp.float32),
        window=jnp.zeros((n_mics, win), jnp.float32),
        pos=jnp.zeros((), jnp.int32),
        n_blocks=jnp.zeros((), jnp.int32),
        key=jnp.asarray(key, jnp.uint32),
        snr_db=jnp.asarray(0.0 if snr_db is None else snr_db, jnp.float32),
        noise_ref_power=jnp.asarray(
            np.nan if noise_ref_power is None else noise_ref_power, jnp.float32
        ),
        hop=int(hop),
        noise=noise,
    )


def render_block(
    room: ShoeBox,
    state: StreamState,
    source_pos,
    active,
    signal_block,
    *,
    checkify_checks: bool = False,
):
    """Render the next hop of every microphone with the source where it is now.

    The source emits ``signal_block * active`` during this hop through the RIR of
    ``source_pos``; what arrives after the hop is carried in ``state.tail`` and added to the
    coming blocks (overlap-add), so a static source gives exactly `simulate` of the concatenated
    signal, and a source that switches off (``active=False``) stops emitting while its tail
    decays. Sensor noise (if configured) is added to the output only.

    Args:
        room: the room.
        state: the stream (from `init_stream` or a previous call).
        source_pos: (3,) source position in metres for this hop.
        active: () bool (or 0/1) whether the source emits during this hop.
        signal_block: (hop,) source samples for this hop (see `audio.sources.loop_block`).
        checkify_checks: see `rir`.

    Returns:
        ``(state, mic_block)`` with mic_block (n_mics, hop) float32. Jittable; vmap over
        ``state, source_pos, active, signal_block`` for a batch of environments.
    """
    _check_room(room)
    if not isinstance(state, StreamState):
        raise ValueError(f"state must be an audio.room.StreamState, got {type(state).__name__}")
    if np.shape(state.tail)[-1] != room.n_taps - 1:
        raise ValueError(
            f"state was made for a room with {np.shape(state.tail)[-1] + 1} taps, this room has "
            f"{room.n_taps}; make it with init_stream(room, ...)"
        )
    if np.ndim(active) != 0:
        raise ValueError(f"active must be a scalar, got shape {np.shape(active)}")
    _check_positions(room, source_pos, state.mic_pos)
    _check_signal(signal_block, "signal_block", state.hop)
    if checkify_checks:
        _checkify_positions(room, source_pos, state.mic_pos)
    return _render_block_jit(
        room,
        state,
        jnp.asarray(source_pos, jnp.float32),
        jnp.asarray(active),
        jnp.asarray(signal_block, jnp.float32),
    )


@jax.jit
def _render_block_jit(room, state, source_pos, active, signal_block):
    return _render_block_core(room, state, source_pos, active, signal_block)


def _render_block_core(room: ShoeBox, state: StreamState, source_pos, active, signal_block):
    hop = state.hop
    h = _rir_core(room, source_pos, state.mic_pos)  # (M, N)
    x = jnp.asarray(signal_block, jnp.float32) * jnp.asarray(active, jnp.float32)
    n_tail = state.tail.shape[-1]
    acc = _convolve(h, x, hop + n_tail)
    acc = acc.at[:, :n_tail].add(state.tail)
    out = acc[:, :hop]
    new_tail = acc[:, hop:]
    key = state.key
    if state.noise:
        key, sub = jax.random.split(key)
        ref = jnp.where(jnp.isnan(state.noise_ref_power), jnp.mean(out**2), state.noise_ref_power)
        sigma = jnp.sqrt(ref * 10.0 ** (-state.snr_db / 10.0))
        out = out + sigma * jax.random.normal(sub, out.shape, jnp.float32)
    window = jax.lax.dynamic_update_slice(state.window, out, (jnp.int32(0), state.pos))
    new = dataclasses.replace(
        state,
        tail=new_tail,
        window=window,
        pos=(state.pos + hop) % state.window.shape[-1],
        n_blocks=state.n_blocks + 1,
        key=key,
    )
    return new, out


def read_window(state: StreamState):
    """(n_mics, W) the last W samples of the stream, oldest first (zeros before the start)."""
    return jnp.roll(state.window, -state.pos, axis=-1)


def boundary_jump_ratio(stream, hop: int) -> float:
    """Continuity measure of a block-rendered stream: how much larger the sample-to-sample steps
    across block boundaries are than the steps inside blocks.

    ``ratio = rms_b(y[b hop] - y[b hop - 1]) / rms_n(y[n] - y[n - 1])`` over boundaries ``b`` vs.
    all other ``n``, pooled over microphones. A continuous stream gives about 1; a block that
    starts without the previous blocks' tail (or with a wrong offset) gives a jump at every
    boundary and a ratio well above 1 (about 5 for band-limited noise below 1 kHz).

    Args:
        stream: (n_mics, n_blocks * hop) concatenated `render_block` outputs (n_blocks >= 2).
        hop: block length in samples.

    Returns:
        The ratio (a float; NaN for an all-constant stream).
    """
    y = np.asarray(stream, np.float64)
    if y.ndim != 2 or y.shape[-1] < 2 * hop or y.shape[-1] % hop:
        raise ValueError(
            f"stream must have shape (n_mics, n_blocks * {hop}) with n_blocks >= 2, got {y.shape}"
        )
    d = np.diff(y, axis=-1)
    at = np.arange(1, y.shape[-1] // hop) * hop - 1
    inner = np.ones(d.shape[-1], bool)
    inner[at] = False
    with np.errstate(invalid="ignore", divide="ignore"):
        return float(np.sqrt(np.mean(d[:, at] ** 2) / np.mean(d[:, inner] ** 2)))
