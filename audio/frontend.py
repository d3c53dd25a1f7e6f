"""The robot-audition front-end: one 32-channel window -> spatial map, spectrogram, peak, DOA.

Usage::

    cfg = AudioConfig.preset("sim")
    geom = audio.arrays.sim_layout()
    feats = process(window, geom, cfg)          # stateless: NMF from its initial start
    fe = FrontEnd(cfg, geom)
    state = fe.init(batch=64)
    state, feats = fe.update(state, windows)    # (64, 32, 16000) -> batched features

``features`` is a dict: ``"spatial_map"`` (..., H, W, C) with C = n_arrays (variants A-D) or 3
(variant E), ``"spectrogram"`` (..., H, W), ``"peak_xy"`` (..., 2) world metres, ``"doa"``
(..., n_arrays, n_azimuths) normalized DOA scores, plus ``"nmf_iter"`` (...,) diagnostics. All of
it is jittable and vmappable, and natively batched over any leading axes of ``window`` (prefer
passing the batch directly over ``jax.vmap``: the NMF loop then skips its error check on the 9 of
10 iterations that do not need it). The Spotforming peak is always picked on the plain map
(variant A); the variants B-E only change the ``"spatial_map"`` the policy sees.

Known limitation (measured in ``benchmarks/audio_frontend.py``): MUSIC is not power-weighted, so
with two simultaneous sources the peak goes to the source that dominates more frequency bins (the
broadband buzzer beats the bird call even 6 dB quieter). The paper's tasks have one sounding source
at a time.

Numbers are from the paper (Sec. 3.3, audio parameter table, "Differences between Simulation and
Real-World Experiments"); fields marked "our choice" are where the paper is silent.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from audio import music, spatial_map, spotforming
from audio import nmf as nmf_lib
from audio import stft as stft_lib
from audio.arrays import ArrayGeometry
from s2a2_jax.vocab import check_choice


@dataclasses.dataclass(frozen=True)
class AudioConfig:
    """Every number of the two acoustic pipelines."""

    fs_hz: int = 16000
    """Sampling rate (paper: 16 kHz)."""
    nfft: int = 512
    """STFT FFT length (paper: 512)."""
    hop: int = 256
    """STFT hop (paper: 50 % overlap)."""
    window_s: float = 1.0
    """Audio window length in seconds (paper: 1.0 s)."""
    stft_window: str = "hann"
    """STFT analysis window (our choice: periodic Hann, exact inverse)."""
    c_mps: float = 343.0
    """Speed of sound in m/s (pyroomacoustics' value)."""
    num_src: int = 3
    """Sources assumed by MUSIC (paper: 3 in simulation, 1 on the robot)."""
    n_azimuths: int = 360
    """Uniform azimuth grid of MUSIC (pyroomacoustics' default, 1 degree)."""
    music_freq_hz: tuple[float, float] = (1000.0, 6000.0)
    """MUSIC band [f0, f1) in Hz (our choice: below the 6.4 kHz spatial-aliasing limit of the
    2.7 cm neighbour spacing; localized better than pyroomacoustics' default 500-4000 Hz)."""
    music_bin_step: int = 1
    """Use every k-th bin of the MUSIC band (1: all; larger values trade accuracy for speed)."""
    frequency_normalization: bool = False
    """Divide each bin's pseudo-spectrum by its maximum (robot: the per-frequency normalization)."""
    doa_normalization: str = "log_sum"
    """``"log_sum"`` (simulation) or ``"relative_db"`` (robot)."""
    noise_floor_percentile: float = 60.0
    """Robot DOA normalization: percentile used as the noise floor (paper: 60)."""
    dynamic_range_db: float = 15.0
    """Robot DOA normalization: dynamic range in dB (paper: 15)."""
    map_height: int = 224
    """Spatial map rows (paper: 224)."""
    map_width: int = 224
    """Spatial map columns (paper: 224)."""
    map_size_m: float = 0.6
    """Side of the square map (robot: 1.4 m; simulation, our choice: 0.6 m, the square around the
    0.3 m array circle, i.e. the workspace)."""
    map_center_xy: tuple[float, float] | None = None
    """Map centre in world metres; None: the mean of the array centres."""
    d_floor_m: float = 10.0
    """Distance attenuation d_floor (paper: 10 m in simulation, 0 on the robot)."""
    gamma: float = 1.0
    """Distance attenuation exponent (paper: 1 in simulation, 0 on the robot)."""
    map_variant: str = "A"
    """Sensitivity-analysis representation A (default), B, C, D or E."""
    smooth_sigma_px: float = 2.0
    """Variants B/D: Gaussian smoothing width in pixels (our choice)."""
    temporal_alpha: float = 0.5
    """Variants C/D: weight of the newest map in the moving average (our choice)."""
    mask_level: float = 0.5
    """Variant E: mask level between the map's min (0) and max (1) (our choice)."""
    peak_exponent: float = 1.0
    """Exponent on the channel-summed map before peak picking (paper: 1 sim, 4 robot)."""
    peak_mode: str = "local"
    """``"local"`` maximum (simulation) or ``"global"`` maximum (robot)."""
    peak_sigma_px: float = 2.0
    """Gaussian filter before peak picking, in pixels (our choice)."""
    nmf_components: int = 50
    """NMF components R (paper: 50)."""
    nmf_iter_initial: int = 40
    """NMF iterations at the first update (paper: 40)."""
    nmf_iter_warm: int = 15
    """NMF iterations at warm-started updates (paper: 15)."""
    nmf_tol: float = 2e-2
    """NMF tolerance (paper: 2e-2; scikit-learn's rule, checked every 10 iterations)."""
    nmf_threshold: float = 1.6e-3
    """Mask threshold delta on Z / max Z (paper: 1.6e-3)."""
    nmf_max_mask_ratio: float = 0.2
    """Largest retained fraction of the mask (paper: 0.2)."""
    nmf_seed: int = 0
    """Seed of the NMF start pattern (scikit-learn style random init; our choice)."""
    spec_fmax_hz: float = 8000.0
    """Spectrogram band 0..fmax (paper: 8000 Hz in simulation, 4000 Hz on the robot)."""
    spec_normalization: str = "minmax"
    """``"minmax"`` (simulation) or ``"percentile"`` (robot)."""
    spec_percentiles: tuple[float, float] = (2.0, 98.0)
    """Robot spectrogram normalization percentiles (paper: 2nd-98th)."""
    spec_log_eps: float = 1e-10
    """epsilon of G = 10 log10(|Y|^2 + eps) (paper: 1e-10)."""
    spec_height: int = 224
    """Spectrogram rows (frequency, increasing with the row index)."""
    spec_width: int = 224
    """Spectrogram columns (time)."""
    music_form: str = "subspace"
    """MUSIC denominator: ``"subspace"`` (``||E_n^H a||^2``, float32 parity with the float64
    reference also at sharp noise-free peaks) or ``"pair"`` (the microphone-pair quadratic form:
    one matmul, cheaper, about 1e-2 relative at such peaks). See ``audio.music``."""
    music_eig: str = "eigh"
    """Solver of MUSIC's noise subspace: ``"eigh"`` (``jnp.linalg.eigh``; the reference-parity
    default), ``"jacobi"`` (parallel Jacobi sweeps; the same eigenvectors to float32 rounding) or
    ``"subspace_iter"`` (orthogonal iteration of the signal subspace, the fastest; the spectrum
    changes by a few per cent where fewer sources sound than ``num_src``). See ``audio.music``."""
    nmf_precision: str = "highest"
    """Matmul precision of the NMF and the masked resynthesis: ``"highest"`` (float32) or a
    tensor-core emulation of float32 (``"bf16x6"``, ``"bf16x3"``, ``"tf32x3"`` on GPUs only; see
    ``audio.nmf.PRECISIONS``)."""
    batch_chunk: int = 0
    """Process a batch in sequential chunks of this size (0: all at once). Measured: 8 on the CPU
    (cache-sized intermediates, about 25 % faster at batch 64), about 1024 on a GPU (memory)."""

    def __post_init__(self):
        check_choice("stft_window", self.stft_window, ("hann",))
        check_choice("doa_normalization", self.doa_normalization, spatial_map.DOA_NORMALIZATIONS)
        check_choice("map_variant", self.map_variant, spatial_map.MAP_VARIANTS)
        check_choice("peak_mode", self.peak_mode, spotforming.PEAK_MODES)
        check_choice("spec_normalization", self.spec_normalization, spotforming.SPEC_NORMALIZATIONS)
        check_choice("music_form", self.music_form, music.FORMS)
        check_choice("music_eig", self.music_eig, music.EIG_METHODS)
        check_choice("nmf_precision", self.nmf_precision, nmf_lib.PRECISIONS)
        if self.nfft < 2 or self.nfft % 2 or self.hop < 1 or self.nfft % self.hop:
            raise ValueError(f"need an even nfft divisible by hop, got {self.nfft}, {self.hop}")
        if not 0 < self.window_s <= 10:
            raise ValueError(f"window_s must be in (0, 10], got {self.window_s}")
        f0, f1 = self.music_freq_hz
        if not 0 <= f0 < f1 <= self.fs_hz / 2:
            raise ValueError(f"music_freq_hz must satisfy 0 <= f0 < f1 <= fs/2, got {(f0, f1)}")
        if self.music_bin_step >= 1 and len(self.music_bins()) == 0:
            raise ValueError(f"music_freq_hz={self.music_freq_hz} selects no frequency bin")
        if not 0 < self.spec_fmax_hz <= self.fs_hz / 2:
            raise ValueError(f"spec_fmax_hz must be in (0, fs/2], got {self.spec_fmax_hz}")
        if self.music_bin_step < 1:
            raise ValueError(f"music_bin_step must be >= 1, got {self.music_bin_step}")
        if self.num_src < 1:
            raise ValueError(f"num_src must be >= 1, got {self.num_src}")
        if self.n_azimuths < 8:
            raise ValueError(f"n_azimuths must be >= 8, got {self.n_azimuths}")
        for name in ("nmf_components", "nmf_iter_initial", "map_height", "map_width"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.nmf_iter_warm < 0 or self.batch_chunk < 0:
            raise ValueError("nmf_iter_warm and batch_chunk must be >= 0")
        if not 0 < self.nmf_max_mask_ratio <= 1:
            raise ValueError(f"nmf_max_mask_ratio must be in (0, 1], got {self.nmf_max_mask_ratio}")
        if not 0 <= self.temporal_alpha <= 1:
            raise ValueError(f"temporal_alpha must be in [0, 1], got {self.temporal_alpha}")
        if self.map_size_m <= 0 or self.gamma < 0 or self.d_floor_m < 0:
            raise ValueError("map_size_m must be > 0 and gamma, d_floor_m >= 0")

    @staticmethod
    def preset(name: str) -> AudioConfig:
        """``"sim"`` (paper's audio table) or ``"real"`` (the robot's differences)."""
        presets = {
            "sim": AudioConfig,
            "real": lambda: AudioConfig(
                num_src=1,
                frequency_normalization=True,
                doa_normalization="relative_db",
                map_size_m=1.4,
                d_floor_m=0.0,
                gamma=0.0,
                peak_exponent=4.0,
                peak_mode="global",
                spec_fmax_hz=4000.0,
                spec_normalization="percentile",
            ),
        }
        return presets[check_choice("audio preset", name, presets)]()

    @property
    def n_samples(self) -> int:
        """Samples per window."""
        return int(round(self.window_s * self.fs_hz))

    @property
    def n_frames(self) -> int:
        """STFT frames per window."""
        return stft_lib.n_frames(self.n_samples, self.hop)

    @property
    def n_bins(self) -> int:
        """STFT bins (nfft // 2 + 1)."""
        return self.nfft // 2 + 1

    @property
    def spec_bins(self) -> int:
        """Bins of the spectrogram band 0..spec_fmax_hz (inclusive)."""
        return int(np.floor(self.spec_fmax_hz * self.nfft / self.fs_hz + 1e-9)) + 1

    def music_bins(self) -> np.ndarray:
        """The MUSIC frequency bins."""
        bins = music.freq_bins_from_range(self.music_freq_hz, self.fs_hz, self.nfft)
        return bins[:: self.music_bin_step]


class FrontEnd:
    """Stateful front-end: carries the NMF warm start (and the C/D map history) between updates.

    Args:
        config: the AudioConfig.
        geometry: the microphone arrays; windows are ordered as ``geometry.mic_pos``.
    """

    def __init__(self, config: AudioConfig, geometry: ArrayGeometry):
        if not isinstance(config, AudioConfig):
            raise ValueError(f"config must be an AudioConfig, got {type(config).__name__}")
        if not isinstance(geometry, ArrayGeometry):
            raise ValueError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__}")
        self.config = config
        self.geometry = geometry
        cfg = config
        n, m = geometry.n_arrays, geometry.mics_per_array
        if cfg.num_src >= m:
            raise ValueError(f"num_src={cfg.num_src} must be < mics_per_array={m}")
        mic_xy = geometry.mic_xy_per_array()  # (N, M, 2)
        centers = geometry.centers[:, :2]
        self.mic_xy_rel = (mic_xy - centers[:, None, :]).astype(np.float32)
        """(N, M, 2) microphone offsets from the array centres (metres)."""
        self.centers_xy = centers
        """(N, 2) array centres (metres)."""
        self.bins = cfg.music_bins()
        """(F,) MUSIC frequency bins."""
        self.azimuths = music.default_azimuths(cfg.n_azimuths)
        steering = music.subspace_steering if cfg.music_form == "subspace" else music.pair_steering
        self.steering = steering(mic_xy, cfg.fs_hz, cfg.nfft, self.bins, self.azimuths, cfg.c_mps)
        """MUSIC steering table of ``music_form``: (N, F, 2M, n_az) or (N, F, n_az, 2P)."""
        self.precision = nmf_lib.matmul_precision(cfg.nmf_precision)
        center = cfg.map_center_xy
        if center is None:
            center = tuple(float(v) for v in centers.mean(axis=0))
        self.grid = spatial_map.MapGrid(
            tuple(center), cfg.map_size_m, cfg.map_height, cfg.map_width
        )
        self.tables = spatial_map.projection_tables(
            self.grid, centers, cfg.n_azimuths, cfg.d_floor_m, cfg.gamma
        )
        self.n_map_channels = spatial_map.n_map_channels(cfg.map_variant, n)
        self._nt = n * cfg.n_frames
        # Built with numpy so that a FrontEnd can be created inside a jit trace.
        rng = np.random.default_rng(cfg.nmf_seed)
        r = cfg.nmf_components
        self.w_pattern = np.abs(rng.standard_normal((cfg.n_bins, r))).astype(np.float32)
        self.h_pattern = np.abs(rng.standard_normal((r, self._nt))).astype(np.float32)
        """NMF start patterns (F, R) and (R, N T)."""

    # ------------------------------------------------------------------ state
    def init(self, batch: int | None = None) -> dict[str, Any]:
        """Initial state; ``batch=None`` for one unbatched stream.

        Returns:
            ``{"W": (..., F, R), "H": (..., R, N T), "started": (...,) bool}`` and, for map
            variants C and D, ``"prev_map": (..., H, W, C)``. About 100 KB per stream (plus
            0.8 MB for C/D at 224 x 224 x 4).
        """
        cfg = self.config
        lead = () if batch is None else (int(batch),)
        state = {
            "W": jnp.zeros((*lead, cfg.n_bins, cfg.nmf_components), jnp.float32),
            "H": jnp.zeros((*lead, cfg.nmf_components, self._nt), jnp.float32),
            "started": jnp.zeros(lead, bool),
        }
        if cfg.map_variant in ("C", "D"):
            shape = (*lead, cfg.map_height, cfg.map_width, self.n_map_channels)
            state["prev_map"] = jnp.zeros(shape, jnp.float32)
        return state

    def check_window(self, window):
        """Raises ValueError unless ``window`` is (..., n_mics, n_samples)."""
        shape = tuple(np.shape(window))
        want = (self.geometry.n_mics, self.config.n_samples)
        if len(shape) < 2 or shape[-2:] != want:
            raise ValueError(
                f"window has shape {shape}; expected (..., {want[0]}, {want[1]}) "
                f"= (..., n_mics of the geometry, {self.config.window_s} s at "
                f"{self.config.fs_hz} Hz)"
            )

    # ------------------------------------------------------------------ core
    def update(self, state: dict[str, Any], window) -> tuple[dict[str, Any], dict[str, Any]]:
        """One front-end update.

        Args:
            state: from :meth:`init` or the previous update (same leading shape as ``window``).
            window: (..., n_mics, n_samples) microphone signals (pascal-like units; any scale).

        Returns:
            ``(new_state, features)``; see the module docstring for the feature keys.
        """
        self.check_window(window)
        window = jnp.asarray(window, jnp.float32)
        lead = window.shape[:-2]
        if tuple(state["started"].shape) != tuple(lead):
            raise ValueError(
                f"state is for leading shape {tuple(state['started'].shape)} but window has "
                f"leading shape {tuple(lead)}"
            )
        chunk = self.config.batch_chunk
        if len(lead) == 1 and chunk and lead[0] > chunk and lead[0] % chunk == 0:
            k = lead[0] // chunk
            split = lambda x: x.reshape(k, chunk, *x.shape[1:])
            merge = lambda x: x.reshape(k * chunk, *x.shape[2:])
            out = jax.lax.map(
                lambda sw: self._update(*sw), (jax.tree.map(split, state), split(window))
            )
            return jax.tree.map(merge, out[0]), jax.tree.map(merge, out[1])
        return self._update(state, window)

    def steering_table(self):
        """The MUSIC steering table as a traced constant.

        The table is MBs; the barrier keeps XLA from constant-folding layout changes of it at
        every compile (seconds each) without changing what is computed.
        """
        return jax.lax.optimization_barrier(jnp.asarray(self.steering))

    def doa_spectrum(self, X):
        """MUSIC pseudo-spectra of all arrays.

        Args:
            X: (..., N, M, n_bins, n_frames) complex STFT.

        Returns:
            (..., N, n_azimuths) float32.
        """
        cfg = self.config
        if cfg.music_form == "subspace":
            en = music.noise_subspace(X, self.bins, cfg.num_src, cfg.music_eig)
            return music.spectrum_subspace(en, self.steering_table(), cfg.frequency_normalization)
        trace, feats = music.noise_projector_features(X, self.bins, cfg.num_src, cfg.music_eig)
        return music.spectrum_from_features(
            trace, feats, self.steering_table(), cfg.frequency_normalization
        )

    def _update(self, state, window):
        cfg = self.config
        geo = self.geometry
        n, m = geo.n_arrays, geo.mics_per_array
        lead = window.shape[:-2]
        window = condition_window(window)
        X = stft_lib.stft(window, cfg.nfft, cfg.hop, cfg.stft_window)  # (..., n*m, F, T)
        X = X.reshape(*lead, n, m, cfg.n_bins, cfg.n_frames)

        P = self.doa_spectrum(X)
        Pbar = spatial_map.normalize_doa(
            P, cfg.doa_normalization, cfg.noise_floor_percentile, cfg.dynamic_range_db
        )  # (..., N, n_az)
        S = spatial_map.project(Pbar, self.tables, cfg.map_height, cfg.map_width)

        row, col = spotforming.find_peak(
            jnp.sum(S, axis=-1), cfg.peak_exponent, cfg.peak_sigma_px, cfg.peak_mode
        )
        peak_xy = self.grid.rowcol_to_xy(row, col)  # (..., 2)
        d = peak_xy[..., None, :] - jnp.asarray(self.centers_xy, jnp.float32)
        azimuth = jnp.arctan2(d[..., 1], d[..., 0])  # (..., N)

        # NMF start: a fresh scikit-learn-style random start at the first update (or when the
        # carried factors collapsed to zero, e.g. after silence), else the previous factors.
        W_prev, H_prev = state["W"], state["H"]
        usable = (
            state["started"]
            & (jnp.sum(W_prev, axis=(-2, -1)) > 0)
            & (jnp.sum(H_prev, axis=(-2, -1)) > 0)
            & jnp.all(jnp.isfinite(W_prev), axis=(-2, -1))
            & jnp.all(jnp.isfinite(H_prev), axis=(-2, -1))
        )
        spec, W, H, n_iter = spotforming.spotforming(
            X,
            self.mic_xy_rel,
            azimuth,
            W_prev,
            H_prev,
            usable,
            w_pattern=self.w_pattern,
            h_pattern=self.h_pattern,
            iter_initial=cfg.nmf_iter_initial,
            iter_warm=cfg.nmf_iter_warm,
            fs=cfg.fs_hz,
            nfft=cfg.nfft,
            hop=cfg.hop,
            n_samples=cfg.n_samples,
            window=cfg.stft_window,
            c=cfg.c_mps,
            nmf_tol=cfg.nmf_tol,
            threshold=cfg.nmf_threshold,
            max_ratio=cfg.nmf_max_mask_ratio,
            spec_bins=cfg.spec_bins,
            spec_norm=cfg.spec_normalization,
            spec_percentiles=cfg.spec_percentiles,
            log_eps=cfg.spec_log_eps,
            out_hw=(cfg.spec_height, cfg.spec_width),
            precision=self.precision,
        )

        new_state = {"W": W, "H": H, "started": jnp.ones(lead, bool)}
        smap, carry = spatial_map.apply_variant(
            S,
            cfg.map_variant,
            state.get("prev_map"),
            state["started"],
            cfg.smooth_sigma_px,
            cfg.temporal_alpha,
            cfg.mask_level,
        )
        if "prev_map" in state:
            new_state["prev_map"] = carry
        feats_out = {
            "spatial_map": smap,
            "spectrogram": spec,
            "peak_xy": peak_xy,
            "doa": Pbar,
            "nmf_iter": n_iter,
        }
        return new_state, feats_out


#: Windows whose largest |sample| exceeds this are scaled down to it before the STFT: the
#: second-order statistics (covariances, NMF power spectra) of larger values overflow float32
#: (input near 1e20 gave NaN features). Pascal-like microphone signals stay orders of magnitude
#: below it, so real and simulated windows are never rescaled.
MAX_WINDOW_PEAK = 1e4


def condition_window(window):
    """The front-end's input conditioning, applied to every window before the STFT.

    1. Non-finite samples become 0 (a dead or glitching channel keeps the features finite).
    2. A window whose peak |sample| exceeds :data:`MAX_WINDOW_PEAK` is scaled to that peak
       (per window: one factor for all its channels, so relative levels are kept; MUSIC and
       the map are scale-free, the log spectrogram shifts by a constant).
    3. Each channel's mean over the window is subtracted: the STFT's zero-padded edges would
       turn a DC offset into a broadband step at the window's ends.

    Args:
        window: (..., n_mics, n_samples) float32.

    Returns:
        The conditioned window, same shape, finite.
    """
    window = jnp.where(jnp.isfinite(window), window, 0.0)
    peak = jnp.max(jnp.abs(window), axis=(-2, -1), keepdims=True)
    window = window * jnp.where(peak > MAX_WINDOW_PEAK, MAX_WINDOW_PEAK / peak, 1.0)
    return window - jnp.mean(window, axis=-1, keepdims=True)


@functools.lru_cache(maxsize=16)
def _cached_frontend(config: AudioConfig, geometry: ArrayGeometry) -> FrontEnd:
    return FrontEnd(config, geometry)


def process(window, geometry: ArrayGeometry, config: AudioConfig | None = None) -> dict:
    """Stateless front-end: one window (or a batch) -> features, NMF from its initial start.

    Args:
        window: (..., n_mics, n_samples) ordered as ``geometry.mic_pos``.
        geometry: the ArrayGeometry.
        config: AudioConfig (default: the ``"sim"`` preset).

    Returns:
        ``{"spatial_map": (..., H, W, C), "spectrogram": (..., H, W), "peak_xy": (..., 2),
        "doa": (..., n_arrays, n_azimuths), "nmf_iter": (...,)}``.
    """
    config = AudioConfig.preset("sim") if config is None else config
    fe = _cached_frontend(config, geometry)
    fe.check_window(window)
    lead = tuple(np.shape(window))[:-2]
    state = fe.init(None)
    state = jax.tree.map(lambda x: jnp.broadcast_to(x, (*lead, *x.shape)), state)
    return fe.update(state, window)[1]
