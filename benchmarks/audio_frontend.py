"""Audio front-end benchmark: environment-updates per second vs a numpy/pyroomacoustics/sklearn
reference, the robot preset on one CPU core, and (``--accuracy``) localization / identification
accuracy under noise and an interfering source.

Usage::

    python -m benchmarks.audio_frontend                      # CPU quick defaults
    python -m benchmarks.audio_frontend --batches 1,64,512,1024,4096 --chunk 1024   # GPU
    python -m benchmarks.audio_frontend --accuracy --n-positions 50
    python -m benchmarks.audio_frontend --music-form pair --nmf-precision bf16x6   # fast options
    python -m benchmarks.audio_frontend --music-eig subspace_iter                 # fast MUSIC

The reference is the same pipeline built from ``pyroomacoustics.doa.MUSIC``,
``sklearn.decomposition.NMF`` (warm start, 15 iterations), pyroomacoustics' STFT and numpy/scipy,
run one window at a time on one core (``threadpoolctl``). Windows are pyroomacoustics renders of
the paper's room (order 3) with sound stand-ins synthesized here (chirps; harmonic buzz).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

FS = 16000


# ----------------------------------------------------------------------------- scenes
def chirp_call(rng, n):
    """Sound A stand-in: repeated 2 -> 4.5 kHz sweeps (a bird call)."""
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


def render(geom, positions, signals, gains=None, order=3, absorption=0.3):
    """(n_mics, FS) float32 window rendered with pyroomacoustics (10 x 10 x 3 m room)."""
    import pyroomacoustics as pra

    pra.constants.set("rir_hpf_enable", False)
    room = pra.ShoeBox(
        [10.0, 10.0, 3.0], fs=FS, materials=pra.Material(absorption), max_order=order
    )
    gains = [1.0] * len(positions) if gains is None else gains
    for p, s, g in zip(positions, signals, gains, strict=True):
        room.add_source(list(p), signal=g * s)
    room.add_microphone_array(geom.mic_pos.T)
    room.simulate()
    return room.mic_array.signals[:, 4000 : 4000 + FS].astype(np.float32)


def random_table_position(rng, center=(5.0, 5.0), radius=0.22, z=0.75):
    r = radius * np.sqrt(rng.uniform())
    a = rng.uniform(0, 2 * np.pi)
    return np.array([center[0] + r * np.cos(a), center[1] + r * np.sin(a), z])


# ----------------------------------------------------------------------------- reference
class ReferenceFrontEnd:
    """The front-end from pyroomacoustics MUSIC, scikit-learn NMF and numpy/scipy (one window)."""

    def __init__(self, cfg, geom):
        import pyroomacoustics as pra

        from audio import spatial_map, spotforming

        self.cfg, self.geom = cfg, geom
        self.pra = pra
        n, m = geom.n_arrays, geom.mics_per_array
        self.mic_xy = geom.mic_xy_per_array()
        self.centers = geom.centers[:, :2]
        self.bins = cfg.music_bins()
        az = np.linspace(0, 2 * np.pi, cfg.n_azimuths, endpoint=False)
        self.doas = [
            pra.doa.MUSIC(
                self.mic_xy[a].T,
                cfg.fs_hz,
                cfg.nfft,
                c=cfg.c_mps,
                num_src=cfg.num_src,
                azimuth=az,
                frequency_normalization=cfg.frequency_normalization,
            )
            for a in range(n)
        ]
        center = cfg.map_center_xy or tuple(self.centers.mean(0))
        self.grid = spatial_map.MapGrid(
            tuple(center), cfg.map_size_m, cfg.map_height, cfg.map_width
        )
        self.tables = spatial_map.projection_tables(
            self.grid, self.centers, cfg.n_azimuths, cfg.d_floor_m, cfg.gamma
        )
        self.win = np.hanning(cfg.nfft + 1)[:-1]
        self.rf = spotforming.resize_matrix(cfg.spec_height, cfg.spec_bins)
        self.rt = spotforming.resize_matrix(cfg.spec_width, cfg.n_frames)
        self.rel = self.mic_xy - self.centers[:, None, :]
        self.W = self.H = None
        self.n, self.m = n, m
        rng = np.random.default_rng(cfg.nmf_seed)
        nt = n * cfg.n_frames
        self.wp = np.abs(rng.standard_normal((cfg.n_bins, cfg.nmf_components)))
        self.hp = np.abs(rng.standard_normal((cfg.nmf_components, nt)))

    def _stft(self, x):  # x (ch, n) -> (ch, F, T)
        if x.shape[0] == 1:
            X = self.pra.transform.stft.analysis(x[0], self.cfg.nfft, self.cfg.hop, win=self.win)
            return X.T[None]
        X = self.pra.transform.stft.analysis(x.T, self.cfg.nfft, self.cfg.hop, win=self.win)
        return np.transpose(X.reshape(X.shape[0], X.shape[1], -1), (2, 1, 0))

    def _istft(self, Y):  # (F, T) -> (n_samples,), least-squares overlap-add
        cfg = self.cfg
        fr = np.fft.irfft(Y.T, n=cfg.nfft, axis=-1) * self.win
        t = fr.shape[0]
        out = np.zeros((t - 1) * cfg.hop + cfg.nfft)
        env = np.zeros_like(out)
        for k in range(t):
            out[k * cfg.hop : k * cfg.hop + cfg.nfft] += fr[k]
            env[k * cfg.hop : k * cfg.hop + cfg.nfft] += self.win**2
        out = np.where(env > 1e-8, out / np.maximum(env, 1e-8), 0.0)
        front = cfg.nfft - cfg.hop
        return out[front : front + cfg.n_samples]

    def update(self, window):
        import warnings

        from scipy import ndimage
        from sklearn.decomposition import NMF

        cfg = self.cfg
        X = self._stft(window.astype(np.float64))
        P = []
        for a in range(self.n):
            self.doas[a].locate_sources(X[a * self.m : (a + 1) * self.m], freq_bins=self.bins)
            P.append(self.doas[a].grid.values)
        P = np.maximum(np.array(P), 1e-30)
        if cfg.doa_normalization == "log_sum":
            L = np.log(P)
            L -= L.min(-1, keepdims=True)
            Pbar = L / np.maximum(L.sum(-1, keepdims=True), 1e-30)
        else:
            db = 10 * np.log10(P / P.max(-1, keepdims=True))
            fl = np.percentile(db, cfg.noise_floor_percentile, axis=-1, keepdims=True)
            Pbar = np.clip((db - fl) / cfg.dynamic_range_db, 0, 1)
        t = self.tables
        rows = np.arange(self.n)[:, None]
        S = (Pbar[rows, t["idx0"]] * (1 - t["frac"]) + Pbar[rows, t["idx1"]] * t["frac"]) * t["att"]
        S = S.reshape(self.n, cfg.map_height, cfg.map_width)
        L = S.sum(0) ** cfg.peak_exponent
        L = ndimage.gaussian_filter(L, cfg.peak_sigma_px, mode="nearest")
        if cfg.peak_mode == "local":
            mx = ndimage.maximum_filter(L, size=3, mode="constant", cval=-np.inf)
            ok = L >= mx
            ok[[0, -1], :] = False
            ok[:, [0, -1]] = False
            k = np.argmax(np.where(ok, L, -np.inf)) if ok.any() else np.argmax(L)
        else:
            k = np.argmax(L)
        r, c = divmod(int(k), cfg.map_width)
        xy = self.grid.pixel_xy()[r, c]
        d = xy[None] - self.centers
        az = np.arctan2(d[:, 1], d[:, 0])
        u = np.stack([np.cos(az), np.sin(az)], -1)
        omega = 2 * np.pi * cfg.fs_hz * np.arange(cfg.n_bins) / cfg.nfft / cfg.c_mps
        ph = np.einsum("nd,nmd->nm", u, self.rel)[:, :, None] * omega
        Xa = X.reshape(self.n, self.m, cfg.n_bins, -1)
        Y = np.mean(np.exp(-1j * ph)[..., None] * Xa, axis=1)
        V = np.concatenate(list(np.abs(Y)), axis=-1)
        if self.W is None:
            s = np.sqrt(V.mean() / cfg.nmf_components)
            W0, H0, it = s * self.wp, s * self.hp, cfg.nmf_iter_initial
        else:
            W0, H0, it = self.W, self.H, cfg.nmf_iter_warm
        model = NMF(
            cfg.nmf_components,
            init="custom",
            solver="mu",
            beta_loss="frobenius",
            max_iter=it,
            tol=cfg.nmf_tol,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            W = model.fit_transform(V, W=W0, H=H0)
        H = model.components_
        self.W, self.H = W, H
        T = cfg.n_frames
        Z = H.reshape(cfg.nmf_components, self.n, T).min(1)
        Zt = Z / max(Z.max(), 1e-30)
        B = Zt > cfg.nmf_threshold
        if B.mean() > cfg.nmf_max_mask_ratio:
            k = max(1, int(np.floor(cfg.nmf_max_mask_ratio * Z.size)))
            B &= Zt >= np.sort(Zt.ravel())[-k]
        Hc = H.reshape(cfg.nmf_components, self.n, T)
        A = np.einsum("fr,rnt->nft", W, Hc * B[:, None, :])
        mag = np.abs(Y)
        Ym = np.mean(A * np.where(mag > 0, Y / np.where(mag > 0, mag, 1), 1), axis=0)
        y = self._istft(Ym)
        Yh = self._stft(y[None])[0]
        G = 10 * np.log10(np.abs(Yh[: cfg.spec_bins]) ** 2 + cfg.spec_log_eps)
        G = (G - G.min()) / max(G.max() - G.min(), 1e-12)
        spec = self.rf @ G @ self.rt.T
        return {"spatial_map": np.moveaxis(S, 0, -1), "spectrogram": spec, "peak_xy": xy}


# ----------------------------------------------------------------------------- speed
def bench_speed(args, cfg, geom, windows):
    import jax
    import jax.numpy as jnp
    from threadpoolctl import threadpool_limits

    from audio import frontend
    from benchmarks._harness import time_fn

    rows, results = [], []
    fe = frontend.FrontEnd(cfg, geom)
    update = jax.jit(fe.update)
    for b in args.batches:
        w = jnp.asarray(windows)[jnp.arange(b) % len(windows)]  # tiled on the device
        state = fe.init(b)
        state, _ = update(state, w)  # first update (40 iterations) -> warm state
        jax.block_until_ready(state)
        t = time_fn(lambda s, x: update(s, x)[1], state, w, n_repeat=args.n_repeat)
        ups = b / t["median_s"]
        c0 = time.process_time()  # CPU seconds of all threads (meaningful on the CPU backend)
        jax.block_until_ready(update(state, w))
        cpu_ms = (time.process_time() - c0) / b * 1e3
        results.append({"batch": b, **t, "updates_per_s": ups, "cpu_ms_per_update": cpu_ms})
        print(f"batch {b}: {ups:,.1f} env-updates/s (median {t['median_s']:.4f} s)", flush=True)
    ref = ReferenceFrontEnd(cfg, geom)
    with threadpool_limits(1):
        ref.update(windows[0])  # first update (initial NMF)
        times, cpu = [], []
        for i in range(args.ref_updates):
            t0, c0 = time.perf_counter(), time.process_time()
            ref.update(windows[(i + 1) % len(windows)])
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    ref_s = float(np.median(times))
    ref_cpu_ms = float(np.median(cpu)) * 1e3
    print(f"reference: {ref_s * 1e3:.1f} ms/update wall, {np.median(cpu) * 1e3:.1f} ms CPU")
    for r in results:
        r["ratio_vs_reference"] = r["updates_per_s"] * ref_s
        rows.append(
            [
                r["batch"],
                r["updates_per_s"],
                1000 / r["updates_per_s"],
                r["ratio_vs_reference"],
                r["cpu_ms_per_update"],
                ref_cpu_ms / r["cpu_ms_per_update"],
                r["compile_s"],
            ]
        )
    return results, (ref_s, ref_cpu_ms), rows


def real_one_core(args) -> dict:
    """Runs the robot preset for one stream in a subprocess pinned to one CPU core."""
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false "
        "intra_op_parallelism_threads=1"
    ).strip()
    cmd = [sys.executable, "-m", "benchmarks.audio_frontend", "--_real-child"]
    cmd += ["--music-eig", args.music_eig]
    if hasattr(os, "sched_setaffinity"):
        cmd = ["taskset", "-c", "0", *cmd] if _has_taskset() else cmd
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, check=False)
    for line in out.stdout.splitlines():
        if line.startswith("REAL_RESULT "):
            return json.loads(line[len("REAL_RESULT ") :])
    return {"error": out.stderr[-2000:]}


def _has_taskset() -> bool:
    from shutil import which

    return which("taskset") is not None


def _real_child(args):
    import dataclasses

    import jax

    from audio import arrays, frontend
    from benchmarks._harness import time_fn

    cfg = dataclasses.replace(frontend.AudioConfig.preset("real"), music_eig=args.music_eig)
    geom = arrays.real_layout(center_xy=(5.0, 5.0), z=0.75)
    rng = np.random.default_rng(0)
    win = render(geom, [random_table_position(rng, radius=0.4)], [chirp_call(rng, FS + 6000)])
    fe = frontend.FrontEnd(cfg, geom)
    update = jax.jit(fe.update)
    state, _ = update(fe.init(None), win)
    t = time_fn(lambda s, x: update(s, x)[1], state, win, n_repeat=10)
    # CPU seconds per update (robust to other processes sharing the core).
    c0 = time.process_time()
    for _ in range(5):
        jax.block_until_ready(update(state, win))
    cpu_s = (time.process_time() - c0) / 5
    out = {**t, "updates_per_s": 1.0 / t["median_s"], "cpu_s_per_update": cpu_s}
    out["updates_per_cpu_s"] = 1.0 / cpu_s
    print("REAL_RESULT " + json.dumps(out))


# ----------------------------------------------------------------------------- accuracy
def bench_accuracy(args, cfg, geom):
    import jax
    import jax.numpy as jnp

    from audio import frontend, spotforming
    from audio import stft as stft_lib

    rng = np.random.default_rng(args.seed)
    n = args.n_positions
    fe = frontend.FrontEnd(cfg, geom)
    run = jax.jit(lambda w: fe.update(fe.init(w.shape[0]), w)[1])

    @jax.jit
    def spot_at(w, xy):
        """Spotforming steered at given positions (the true source: isolates the separation)."""
        b, n_arr, m = w.shape[0], geom.n_arrays, geom.mics_per_array
        X = stft_lib.stft(w, cfg.nfft, cfg.hop, cfg.stft_window)
        X = X.reshape(b, n_arr, m, cfg.n_bins, cfg.n_frames)
        d = xy[:, None, :] - geom.centers[None, :, :2]
        st = fe.init(b)
        return spotforming.spotforming(
            X,
            fe.mic_xy_rel,
            jnp.arctan2(d[..., 1], d[..., 0]),
            st["W"],
            st["H"],
            st["started"],
            w_pattern=fe.w_pattern,
            h_pattern=fe.h_pattern,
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
        )[0]

    conds = {"clean": [], "snr20": [], "snr10": [], "interferer": []}
    pos, labels = [], []
    for i in range(n):
        p = random_table_position(rng)
        q = random_table_position(rng)
        while np.linalg.norm(q[:2] - p[:2]) < 0.1:
            q = random_table_position(rng)
        label = i % 2
        s = (chirp_call if label == 0 else buzz)(rng, FS + 6000)
        o = (buzz if label == 0 else chirp_call)(rng, FS + 6000)
        clean = render(geom, [p], [s])
        conds["clean"].append(clean)
        pw = np.mean(clean**2)
        for snr in (20, 10):
            noise = rng.standard_normal(clean.shape).astype(np.float32) * np.sqrt(
                pw / 10 ** (snr / 10)
            )
            conds[f"snr{snr}"].append(clean + noise)
        conds["interferer"].append(render(geom, [p, q], [s, o], gains=[1.0, 10 ** (-6 / 20)]))
        pos.append(p[:2])
        labels.append(label)
    pos, labels = np.array(pos), np.array(labels)
    rows, res = [], {}
    n_train = max(2, n // 4)
    train = np.arange(n) < n_train
    for name, wins in conds.items():
        f = jax.tree.map(np.asarray, run(np.stack(wins)))
        err = np.linalg.norm(f["peak_xy"] - pos, axis=-1)
        mic = np.asarray(stft_lib.stft(np.stack(wins)[:, 0]))
        feats = {
            "spot": f["spectrogram"].reshape(n, -1),
            "spot_true": np.asarray(spot_at(np.stack(wins), pos)).reshape(n, -1),
            "mic": np.asarray(
                spotforming.resize(
                    spotforming.log_spectrogram(mic, cfg.spec_bins, cfg.spec_normalization),
                    cfg.spec_height,
                    cfg.spec_width,
                )
            ).reshape(n, -1),
        }
        # Centroids from this condition's first positions; accuracy on the held-out ones.
        cents = {
            k: np.stack([v[train & (labels == c)].mean(0) for c in (0, 1)])
            for k, v in feats.items()
        }
        acc = {k: _nearest_centroid(v[~train], labels[~train], cents[k]) for k, v in feats.items()}
        res[name] = {
            "median_err_m": float(np.median(err)),
            "p95_err_m": float(np.percentile(err, 95)),
            "frac_within_2cm": float(np.mean(err < 0.02)),
            "id_acc_spotforming": acc["spot"],
            "id_acc_single_mic": acc["mic"],
            "id_acc_spotforming_at_true_position": acc["spot_true"],
        }
        rows.append(
            [
                name,
                100 * np.median(err),
                100 * np.percentile(err, 95),
                float(np.mean(err < 0.02)),
                acc["spot"],
                acc["spot_true"],
                acc["mic"],
            ]
        )
    return res, rows


def _nearest_centroid(x, y, cents):
    """Accuracy of assigning each row of ``x`` to the closest of the class ``cents``."""
    d = ((x[:, None, :] - cents[None]) ** 2).sum(-1)
    return float(np.mean(np.argmin(d, 1) == y))


# ----------------------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes")
    ap.add_argument("--n-repeat", type=int, default=3, help="timed runs per batch")
    ap.add_argument("--ref-updates", type=int, default=3, help="timed reference updates")
    ap.add_argument(
        "--chunk", type=int, default=0, help="AudioConfig.batch_chunk (0: 8 on CPU, 1024 on GPU)"
    )
    ap.add_argument("--accuracy", action="store_true", help="also run the accuracy table")
    ap.add_argument("--n-positions", type=int, default=50, help="positions for --accuracy")
    ap.add_argument("--no-real", action="store_true", help="skip the one-core robot preset run")
    ap.add_argument("--no-speed", action="store_true", help="skip the speed table")
    ap.add_argument("--music-bin-step", type=int, default=1, help="AudioConfig.music_bin_step")
    ap.add_argument("--music-form", default="subspace", help="AudioConfig.music_form")
    ap.add_argument("--nmf-precision", default="highest", help="AudioConfig.nmf_precision")
    ap.add_argument(
        "--music-eig",
        default="eigh",
        help="AudioConfig.music_eig (also for the one-core robot preset run)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="audio_frontend", help="results JSON name")
    ap.add_argument("--_real-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._real_child:
        return _real_child(args)

    import dataclasses

    import jax

    from audio import arrays, frontend
    from benchmarks._harness import parse_batches, print_table, write_json

    on_gpu = jax.default_backend() != "cpu"
    default = "1,64,256,1024,4096" if on_gpu else "1,8,64"
    args.batches = parse_batches(args.batches or default)
    if args.chunk == 0:
        # Chunks bound the STFT/MUSIC intermediates: on the CPU, 8 windows keep them in cache
        # (measured 117 vs 155 ms/update at batch 64); on the GPU, 1024 bounds the memory.
        args.chunk = 1024 if on_gpu else 8
    cfg = dataclasses.replace(
        frontend.AudioConfig.preset("sim"),
        batch_chunk=args.chunk,
        music_bin_step=args.music_bin_step,
        music_form=args.music_form,
        music_eig=args.music_eig,
        nmf_precision=args.nmf_precision,
    )
    geom = arrays.sim_layout()
    rng = np.random.default_rng(args.seed)
    windows = np.stack(
        [
            render(
                geom,
                [random_table_position(rng)],
                [(chirp_call if i % 2 else buzz)(rng, FS + 6000)],
            )
            for i in range(8)
        ]
    )
    payload = {"config": dataclasses.asdict(cfg)}
    if not args.no_speed:
        speed, (ref_s, ref_cpu_ms), rows = bench_speed(args, cfg, geom, windows)
        payload.update(
            speed=speed, reference_s_per_update=ref_s, reference_cpu_ms_per_update=ref_cpu_ms
        )
        print_table(
            f"audio front-end (sim, 224x224); reference {ref_s * 1000:.1f} ms/update on 1 core",
            [
                "batch",
                "env-updates/s",
                "ms/update",
                "x reference",
                "CPU ms/update",
                "x ref (CPU time)",
                "compile s",
            ],
            rows,
        )
    if not args.no_real:
        real = real_one_core(args)
        payload["real_preset_one_core"] = real
        print(
            f"real preset, one stream, one CPU core: {real.get('updates_per_s', real)} updates/s "
            f"wall; {real.get('updates_per_cpu_s')} per CPU-second"
        )
    if args.accuracy:
        acc, rows = bench_accuracy(args, dataclasses.replace(cfg, batch_chunk=0), geom)
        payload["accuracy"] = acc
        print_table(
            f"localization / identification over {args.n_positions} positions",
            [
                "condition",
                "median err cm",
                "p95 err cm",
                "< 2 cm",
                "id spot",
                "id spot@true pos",
                "id 1 mic",
            ],
            rows,
        )
    write_json(args.out, payload)


if __name__ == "__main__":
    main()
