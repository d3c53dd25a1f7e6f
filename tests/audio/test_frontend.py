"""Front-end tests: localization and identification on pyroomacoustics-rendered scenes, bad input.

All windows (the >= 50 localization positions, the identification set, a silent window and one with
a dead microphone) go through ONE jitted batched update (twice: first and warm-started), inside
one test, so the front-end is compiled once and the scene is rendered once even under xdist.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from audio import arrays, frontend

FS = 16000
N_POS = 56  # >= 50 localization positions; alternately sound A and sound B


def chirp_call(rng, n):
    """Sound A stand-in: repeated 2 -> 4.5 kHz sweeps with raised-sine envelopes (a bird call)."""
    t = np.arange(n) / FS
    y = np.zeros(n)
    for k in range(int(n / FS / 0.25) + 1):
        t0 = k * 0.25 + rng.uniform(0, 0.03)
        m = (t >= t0) & (t < t0 + 0.12)
        tt = t[m] - t0
        f0, f1 = 2000 + rng.uniform(-200, 200), 4500 + rng.uniform(-300, 300)
        y[m] += np.sin(2 * np.pi * (f0 * tt + (f1 - f0) * tt**2 / 0.24)) * np.sin(np.pi * tt / 0.12)
    return y


def buzz(rng, n):
    """Sound B stand-in: a gated 220 Hz tone rich in harmonics (a buzzer)."""
    t = np.arange(n) / FS
    f0 = 220 + rng.uniform(-5, 5)
    y = sum(np.sin(2 * np.pi * f0 * k * t + rng.uniform(0, 6.3)) / k for k in range(1, 35))
    return y * (np.mod(t + rng.uniform(0, 0.2), 0.2) < 0.12)


def render(geom, positions, signals, order=3, absorption=0.3):
    import pyroomacoustics as pra

    pra.constants.set("rir_hpf_enable", False)
    room = pra.ShoeBox(
        [10.0, 10.0, 3.0], fs=FS, materials=pra.Material(absorption), max_order=order
    )
    for p, s in zip(positions, signals, strict=True):
        room.add_source(list(p), signal=s)
    room.add_microphone_array(geom.mic_pos.T)
    room.simulate()
    return room.mic_array.signals[:, 4000 : 4000 + FS].astype(np.float32)


def _scene():
    """Rendered windows, true positions, labels, and the features of one batched update."""
    geom = arrays.sim_layout()
    cfg = frontend.AudioConfig.preset("sim")
    rng = np.random.default_rng(1234)
    wins, pos, labels = [], [], []
    for i in range(N_POS):
        r = 0.22 * np.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * np.pi)
        p = np.array([5.0 + r * np.cos(a), 5.0 + r * np.sin(a), 0.75])
        label = i % 2
        sig = (chirp_call if label == 0 else buzz)(rng, FS + 6000)
        wins.append(render(geom, [p], [sig]))
        pos.append(p[:2])
        labels.append(label)
    silent = np.zeros_like(wins[0])
    dead = wins[0].copy()
    dead[3] = 0.0
    batch = np.stack([*wins, silent, dead])
    fe = frontend.FrontEnd(cfg, geom)
    update = jax.jit(fe.update)
    state0 = fe.init(batch.shape[0])
    state1, f1 = update(state0, jnp.asarray(batch))
    state2, f2 = update(state1, jnp.asarray(batch))
    return {
        "geom": geom,
        "cfg": cfg,
        "fe": fe,
        "pos": np.array(pos),
        "labels": np.array(labels),
        "f1": jax.tree.map(np.asarray, f1),
        "f2": jax.tree.map(np.asarray, f2),
        "state1": state1,
        "batch": batch,
    }


def _check_localization_peak_xy(scene):
    err = np.linalg.norm(scene["f1"]["peak_xy"][:N_POS] - scene["pos"], axis=-1)
    assert np.median(err) <= 0.01, np.sort(err)
    assert np.percentile(err, 95) <= 0.02, np.sort(err)
    # The warm-started second update localizes as well.
    err2 = np.linalg.norm(scene["f2"]["peak_xy"][:N_POS] - scene["pos"], axis=-1)
    assert np.median(err2) <= 0.01


def _check_identification_nearest_centroid(scene):
    spec = scene["f1"]["spectrogram"][:N_POS].reshape(N_POS, -1)
    y = scene["labels"]
    train = np.arange(N_POS) < 16  # centroids from 16 positions, tested on 40 held-out ones
    cents = np.stack([spec[train & (y == k)].mean(0) for k in (0, 1)])
    d = ((spec[~train, None, :] - cents[None]) ** 2).sum(-1)
    acc = np.mean(np.argmin(d, axis=1) == y[~train])
    assert acc >= 0.99, acc


def _check_output_shapes_ranges_and_warm_start(scene):
    f1, f2, cfg, geom = scene["f1"], scene["f2"], scene["cfg"], scene["geom"]
    b = scene["batch"].shape[0]
    assert f1["spatial_map"].shape == (b, 224, 224, geom.n_arrays)
    assert f1["spectrogram"].shape == (b, 224, 224)
    assert f1["peak_xy"].shape == (b, 2)
    assert f1["doa"].shape == (b, geom.n_arrays, cfg.n_azimuths)
    spec = f1["spectrogram"][:N_POS]
    assert spec.min() >= 0 and spec.max() <= 1
    np.testing.assert_allclose(f1["doa"][:N_POS].sum(-1), 1.0, rtol=1e-4)  # sum-normalized
    # First update: 40 iterations at most; warm-started update: 15 at most (tol may stop early).
    assert f1["nmf_iter"].max() <= cfg.nmf_iter_initial and f1["nmf_iter"].max() > 15
    assert f2["nmf_iter"][:N_POS].max() <= cfg.nmf_iter_warm
    # The silent window's factors collapse to zero, so its next update starts afresh.
    assert f2["nmf_iter"][N_POS] > cfg.nmf_iter_warm
    assert bool(np.all(np.asarray(scene["state1"]["started"])))


def _check_silent_and_dead_microphone_windows_are_finite(scene):
    for f in (scene["f1"], scene["f2"]):
        for k, v in f.items():
            assert np.all(np.isfinite(v[N_POS:])), k
    # The window with a dead microphone still localizes its source.
    err = np.linalg.norm(scene["f1"]["peak_xy"][N_POS + 1] - scene["pos"][0])
    assert err < 0.03, err


@pytest.mark.slow
def test_rendered_scenes_localization_identification_robustness():
    """One test (one fixture build, even under pytest-xdist) for all the rendered-scene checks."""
    scene = _scene()
    _check_localization_peak_xy(scene)
    _check_identification_nearest_centroid(scene)
    _check_output_shapes_ranges_and_warm_start(scene)
    _check_silent_and_dead_microphone_windows_are_finite(scene)


def test_bad_window_shapes_raise():
    geom = arrays.sim_layout()
    cfg = frontend.AudioConfig.preset("sim")
    fe = frontend.FrontEnd(cfg, geom)
    with pytest.raises(ValueError, match=r"\(31, 16000\).*32, 16000"):
        frontend.process(np.zeros((31, 16000), np.float32), geom, cfg)
    with pytest.raises(ValueError, match="15999"):
        fe.update(fe.init(None), np.zeros((32, 15999), np.float32))
    with pytest.raises(ValueError, match="leading shape"):
        fe.update(fe.init(2), np.zeros((3, 32, 16000), np.float32))


def test_config_presets_and_errors():
    sim = frontend.AudioConfig.preset("sim")
    real = frontend.AudioConfig.preset("real")
    assert (sim.num_src, real.num_src) == (3, 1)
    assert (sim.d_floor_m, sim.gamma, real.d_floor_m, real.gamma) == (10.0, 1.0, 0.0, 0.0)
    assert (sim.peak_exponent, real.peak_exponent) == (1.0, 4.0)
    assert (sim.spec_fmax_hz, real.spec_fmax_hz, real.map_size_m) == (8000.0, 4000.0, 1.4)
    assert sim.n_frames == 63 and sim.spec_bins == 257 and real.spec_bins == 129
    with pytest.raises(ValueError, match="did you mean 'sim'"):
        frontend.AudioConfig.preset("simm")
    with pytest.raises(ValueError, match="map_variant"):
        dataclasses.replace(sim, map_variant="F")
    with pytest.raises(ValueError, match="music_freq_hz"):
        dataclasses.replace(sim, music_freq_hz=(5000.0, 100.0))


@pytest.mark.slow
def test_variant_d_carries_the_map_history(rng):
    geom = arrays.sim_layout(n_arrays=2)
    cfg = dataclasses.replace(
        frontend.AudioConfig.preset("sim"),
        map_variant="D",
        map_height=32,
        map_width=32,
        spec_height=16,
        spec_width=16,
        window_s=0.25,
        n_azimuths=90,
        nmf_components=6,
        temporal_alpha=0.3,
    )
    fe = frontend.FrontEnd(cfg, geom)
    w = rng.standard_normal((2, geom.n_mics, cfg.n_samples)).astype(np.float32)
    update = jax.jit(fe.update)
    s1, f1 = update(fe.init(2), w)
    s2, f2 = update(s1, np.stack([w[1], w[1]]))
    m1, m2 = np.asarray(f1["spatial_map"]), np.asarray(f2["spatial_map"])
    assert m1.shape == (2, 32, 32, 2) and f1["spectrogram"].shape == (2, 16, 16)
    np.testing.assert_allclose(m2[0], 0.3 * m1[1] + 0.7 * m1[0], rtol=1e-4, atol=1e-8)
    np.testing.assert_allclose(m2[1], m1[1], rtol=1e-4, atol=1e-8)
    np.testing.assert_allclose(np.asarray(s2["prev_map"]), m2)


@pytest.mark.slow
def test_real_preset_localizes():
    geom = arrays.real_layout(center_xy=(5.0, 5.0), z=0.75)
    cfg = frontend.AudioConfig.preset("real")
    rng = np.random.default_rng(7)
    pos = np.array(
        [[5.0 + rng.uniform(-0.5, 0.5), 5.0 + rng.uniform(-0.25, 0.25), 0.75] for _ in range(3)]
    )
    sigs = [chirp_call(rng, FS + 6000), buzz(rng, FS + 6000), chirp_call(rng, FS + 6000)]
    wins = np.stack([render(geom, [p], [s]) for p, s in zip(pos, sigs, strict=True)])
    out = jax.jit(lambda w: frontend.process(w, geom, cfg))(wins)
    err = np.linalg.norm(np.asarray(out["peak_xy"]) - pos[:, :2], axis=-1)
    assert np.all(err < 0.02), err
    doa = np.asarray(out["doa"])
    assert doa.min() >= 0 and doa.max() <= 1
    assert np.all(np.isfinite(np.asarray(out["spectrogram"])))


def test_any_number_of_arrays_builds():
    cfg = dataclasses.replace(frontend.AudioConfig.preset("sim"), n_azimuths=36, map_height=8)
    for n in range(1, 9):
        fe = frontend.FrontEnd(cfg, arrays.sim_layout(n_arrays=n))
        assert fe.n_map_channels == n
        assert fe.init(3)["H"].shape == (3, 50, n * cfg.n_frames)
    with pytest.raises(ValueError, match="num_src"):
        frontend.FrontEnd(dataclasses.replace(cfg, num_src=8), arrays.sim_layout())


def _free_field_windows(geom, positions, rng):
    """(n, n_mics, FS) windows: a chirp or a buzz from each position, free field, -30 dB noise."""
    f = np.fft.rfftfreq(FS, 1 / FS)
    out = []
    for i, p in enumerate(positions):
        s = (chirp_call if i % 2 else buzz)(rng, FS)
        d = np.linalg.norm(geom.mic_pos - p, axis=-1)[:, None]
        x = np.fft.irfft(np.fft.rfft(s)[None] * np.exp(-2j * np.pi * f * d / 343.0) / d, n=FS)
        out.append(x + rng.standard_normal(x.shape) * np.std(x) * 10 ** (-30 / 20))
    return np.stack(out).astype(np.float32)


def test_music_eig_options_agree_with_eigh_on_a_synthesized_scene():
    """The optional noise-subspace solvers against the default eigh, through the front-end's MUSIC
    and DOA map (sim preset: num_src = 3 for one sounding source). Jacobi: the same to 2e-3 of
    the peak; subspace iteration (its unconverged noise directions): 10 % of the peak. Both: the
    DOA peak at the same azimuth on every array, the map peak at the same pixel."""
    from audio import spatial_map
    from audio import stft as stft_lib

    geom = arrays.sim_layout()
    rng = np.random.default_rng(3)
    pos = np.array([[5.12, 4.93, 0.75], [4.85, 5.1, 0.75]])
    win = _free_field_windows(geom, pos, rng)
    base = frontend.AudioConfig.preset("sim")
    out = {}
    for eig in ("eigh", "jacobi", "subspace_iter"):
        cfg = dataclasses.replace(base, music_eig=eig)
        fe = frontend.FrontEnd(cfg, geom)

        @jax.jit
        def doa(w, fe=fe, cfg=cfg):
            X = stft_lib.stft(frontend.condition_window(w), cfg.nfft, cfg.hop, cfg.stft_window)
            X = X.reshape(w.shape[0], geom.n_arrays, -1, cfg.n_bins, cfg.n_frames)
            P = fe.doa_spectrum(X)
            Pbar = spatial_map.normalize_doa(
                P, cfg.doa_normalization, cfg.noise_floor_percentile, cfg.dynamic_range_db
            )
            return P, Pbar, spatial_map.project(Pbar, fe.tables, cfg.map_height, cfg.map_width)

        out[eig] = [np.asarray(v) for v in doa(win)]
    P0, Pbar0, S0 = out["eigh"]
    true_az = np.arctan2(*(pos[:, None, :2] - geom.centers[None, :, :2]).transpose(2, 0, 1)[::-1])
    err = np.angle(np.exp(1j * (np.deg2rad(P0.argmax(-1)) - true_az)))
    assert np.abs(np.rad2deg(err)).max() < 3  # the scene localizes
    for eig, tol in (("jacobi", 2e-3), ("subspace_iter", 0.1)):
        P, Pbar, S = out[eig]
        assert np.abs(P - P0).max() <= tol * P0.max(), eig
        assert np.abs(Pbar - Pbar0).max() <= tol * Pbar0.max(), eig
        assert np.abs(S - S0).max() <= tol * S0.max(), eig
        np.testing.assert_array_equal(P.argmax(-1), P0.argmax(-1))
        peak = lambda s: np.unravel_index(s.sum(-1).reshape(len(s), -1).argmax(-1), s.shape[1:3])
        np.testing.assert_array_equal(peak(S), peak(S0))


def test_music_eig_config_errors():
    sim = frontend.AudioConfig.preset("sim")
    assert sim.music_eig == "eigh"  # the default keeps reference parity
    with pytest.raises(ValueError, match=r"music_eig 'qr'; valid: eigh, subspace_iter, jacobi"):
        dataclasses.replace(sim, music_eig="qr")
    with pytest.raises(ValueError, match="did you mean 'jacobi'"):
        frontend.AudioConfig(music_eig="jacoby")
