"""Stage-by-stage profile of the audio front-end (sim preset): where an update's time goes.

Each stage runs as its own jitted function on the previous stage's (precomputed, device-resident)
output, for the whole batch: STFT, covariances, eigendecomposition (the noise subspace, by the
solver of ``--music-eig``), pseudo-spectrum, DOA normalization + projection to the map, peak
finding, delay-and-sum, the warm-started NMF, mask + resynthesis + log spectrogram + resize, and
the whole warm update.
Every timing is the median of ``--n-repeat`` runs synchronised with ``jax.block_until_ready``;
XLA's cost analysis (FLOPs and bytes accessed per environment) is recorded next to it. The
results JSON is rewritten after every measured stage, so a run cut short keeps what it measured;
a stage that fails (e.g. out of memory at a large batch) records its error there, the stages that
need its output record that they were skipped, and the run goes on.

Usage::

    python3 benchmarks/audio_profile.py --batches 4                       # CPU smoke run
    python3 benchmarks/audio_profile.py --batches 256,1024,4096           # GPU
    python3 benchmarks/audio_profile.py --batches 1024 --music-form pair --trace-dir /tmp/trace
    python3 benchmarks/audio_profile.py --batches 1024 --music-eig subspace_iter

Windows are synthesized here (a chirp or a buzz from a random table position, delayed and
attenuated per microphone in the frequency domain, plus -30 dB noise), so no room renderer is
needed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

FS = 16000
STAGES = (
    "stft",
    "covariances",
    "eigh",
    "spectrum",
    "doa_map",
    "peak",
    "das",
    "nmf_warm",
    "spectrogram",
)


def synth_windows(geom, n: int, seed: int = 0) -> np.ndarray:
    """(n, n_mics, FS) float32 windows: one point source on the table, free field, light noise."""
    from benchmarks.audio_frontend import buzz, chirp_call, random_table_position

    rng = np.random.default_rng(seed)
    out = np.empty((n, geom.n_mics, FS), np.float32)
    f = np.fft.rfftfreq(FS, 1 / FS)
    for i in range(n):
        p = random_table_position(rng)
        s = (chirp_call if i % 2 else buzz)(rng, FS)
        d = np.linalg.norm(geom.mic_pos - p, axis=-1)  # (n_mics,)
        S = np.fft.rfft(s)[None] * np.exp(-2j * np.pi * f[None] * d[:, None] / 343.0)
        x = np.fft.irfft(S / d[:, None], n=FS)
        x += rng.standard_normal(x.shape) * np.std(x) * 10 ** (-30 / 20)
        out[i] = x.astype(np.float32)
    return out


def cost(fn, *args) -> dict:
    """XLA's cost analysis of ``jax.jit(fn)`` at these arguments (FLOPs, bytes accessed)."""
    import jax

    try:
        ca = jax.jit(fn).lower(*args).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return {"flops": float(ca.get("flops", -1)), "bytes": float(ca.get("bytes accessed", -1))}
    except Exception as e:  # pragma: no cover - reported, not fatal
        return {"cost_error": repr(e)[:200]}


def build_stages(fe):
    """The stage functions of ``fe`` (a FrontEnd) and how each one's input is made.

    Returns:
        ``{name: (fn, input_names, output_names)}``; values flow through a dict of arrays.
    """
    import jax.numpy as jnp

    from audio import music, spatial_map, spotforming
    from audio import nmf as nmf_lib
    from audio import stft as stft_lib

    cfg, geo = fe.config, fe.geometry
    n, m = geo.n_arrays, geo.mics_per_array

    def stft(window):
        lead = window.shape[:-2]
        window = jnp.where(jnp.isfinite(window), window, 0.0)
        X = stft_lib.stft(window, cfg.nfft, cfg.hop, cfg.stft_window)
        return X.reshape(*lead, n, m, cfg.n_bins, cfg.n_frames)

    def covariances(X):
        return music.covariances(X, fe.bins)

    def eigh(R):
        return music.noise_basis(R, cfg.num_src, cfg.music_eig)

    def spectrum(En):
        if cfg.music_form == "subspace":
            return music.spectrum_subspace(En, fe.steering_table(), cfg.frequency_normalization)
        Q = jnp.einsum("...mk,...nk->...mn", En, jnp.conj(En), precision="highest")
        m_i, n_i = np.triu_indices(m, k=1)
        q = Q[..., m_i, n_i]
        trace = jnp.real(jnp.trace(Q, axis1=-2, axis2=-1))
        feats = jnp.concatenate([jnp.real(q), jnp.imag(q)], axis=-1)
        return music.spectrum_from_features(
            trace, feats, fe.steering_table(), cfg.frequency_normalization
        )

    def doa_map(P):
        Pbar = spatial_map.normalize_doa(
            P, cfg.doa_normalization, cfg.noise_floor_percentile, cfg.dynamic_range_db
        )
        return spatial_map.project(Pbar, fe.tables, cfg.map_height, cfg.map_width)

    def peak(S):
        row, col = spotforming.find_peak(
            jnp.sum(S, axis=-1), cfg.peak_exponent, cfg.peak_sigma_px, cfg.peak_mode
        )
        xy = fe.grid.rowcol_to_xy(row, col)
        d = xy[..., None, :] - jnp.asarray(fe.centers_xy, jnp.float32)
        return jnp.arctan2(d[..., 1], d[..., 0])

    def das(X, azimuth):
        return spotforming.beamformed_magnitudes(
            X, fe.mic_xy_rel, azimuth, cfg.fs_hz, cfg.nfft, cfg.c_mps
        )

    def nmf_warm(V, W_prev, H_prev):
        return nmf_lib.nmf(V, W_prev, H_prev, cfg.nmf_iter_warm, cfg.nmf_tol, fe.precision)[:2]

    def spectrogram(Y, mag, W, H):
        return spotforming.masked_spectrogram(
            Y,
            mag,
            W,
            H,
            n_samples=cfg.n_samples,
            nfft=cfg.nfft,
            hop=cfg.hop,
            window=cfg.stft_window,
            threshold=cfg.nmf_threshold,
            max_ratio=cfg.nmf_max_mask_ratio,
            spec_bins=cfg.spec_bins,
            spec_norm=cfg.spec_normalization,
            spec_percentiles=cfg.spec_percentiles,
            log_eps=cfg.spec_log_eps,
            out_hw=(cfg.spec_height, cfg.spec_width),
            precision=fe.precision,
        )

    return {
        "stft": (stft, ["window"], ["X"]),
        "covariances": (covariances, ["X"], ["R"]),
        "eigh": (eigh, ["R"], ["En"]),
        "spectrum": (spectrum, ["En"], ["P"]),
        "doa_map": (doa_map, ["P"], ["S"]),
        "peak": (peak, ["S"], ["azimuth"]),
        "das": (das, ["X", "azimuth"], ["Y", "mag", "V"]),
        "nmf_warm": (nmf_warm, ["V", "W_prev", "H_prev"], ["W", "H"]),
        "spectrogram": (spectrogram, ["Y", "mag", "W", "H"], ["spec"]),
    }


def _failure(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"[:400]


def profile_batch(args, fe, windows, b: int, record) -> None:
    """Times every stage and the whole update at batch ``b``; ``record(key, value)`` saves.

    A stage that fails (out of memory, a compile or cuFFT-plan failure at a large batch) records
    ``{"error": ...}``; the stages that need its outputs record ``{"skipped": ...}`` instead of
    running, and the others go on.
    """
    import jax
    import jax.numpy as jnp

    from benchmarks._harness import time_fn

    def report(name, entry):
        record(f"{b}/{name}", entry)
        if "median_s" in entry:
            msg = f"{entry['median_s'] * 1e3:9.3f} ms"
        else:
            msg = f"{'failed' if 'error' in entry else 'skipped'}: " + (
                entry.get("error") or entry.get("skipped", "")
            )
        print(f"batch {b} {name:12s} {msg}", flush=True)

    w = jnp.asarray(windows)[jnp.arange(b) % len(windows)]
    update = jax.jit(fe.update)
    vals = {"window": w}
    missing: dict[str, str] = {}  # value name -> the stage that failed to make it
    try:  # first update (initial NMF) -> the warm state
        state, _ = update(fe.init(b), w)
        jax.block_until_ready(state)
        vals.update(W_prev=state["W"], H_prev=state["H"])
    except Exception as e:  # e.g. out of memory at a large batch
        state = None
        report("init", {"error": _failure(e)})
        missing.update(W_prev="init", H_prev="init")
    stages = build_stages(fe)
    for name in args.stages:
        fn, ins, outs = stages[name]
        lacking = [k for k in ins if k not in vals]
        if lacking:
            why = ", ".join(f"{k} (stage {missing.get(k, '?')} failed)" for k in lacking)
            missing.update({k: missing.get(lacking[0], "?") for k in outs})
            report(name, {"skipped": f"needs {why}"})
            continue
        jfn = jax.jit(fn)
        xs = [vals[k] for k in ins]
        try:
            t = time_fn(jfn, *xs, n_repeat=args.n_repeat)
            res = jfn(*xs)
            res = res if isinstance(res, tuple) else (res,)
            vals.update(zip(outs, res, strict=True))
            c = cost(fn, *xs)
            entry = {**t, **{k: v / b for k, v in c.items() if k in ("flops", "bytes")}}
            entry.update({k: v for k, v in c.items() if k == "cost_error"})
        except Exception as e:  # e.g. out of memory at a large batch: record, go on
            entry = {"error": _failure(e)}
            missing.update({k: name for k in outs})
        report(name, entry)
    del vals
    if state is None:
        report("update", {"skipped": "needs the warm state (stage init failed)"})
        return
    try:
        t = time_fn(lambda s, x: update(s, x)[1], state, w, n_repeat=args.n_repeat)
        entry = {**t, "updates_per_s": b / t["median_s"]}
    except Exception as e:
        entry = {"error": _failure(e)}
    report("update", entry)
    if args.trace_dir and "error" not in entry:
        trace_batch(args, fe, state, w, b)


def trace_batch(args, fe, state, w, b: int) -> None:
    """Dumps a ``jax.profiler`` trace of three warm updates (view with TensorBoard/Perfetto)."""
    import jax

    update = jax.jit(fe.update)
    jax.block_until_ready(update(state, w))
    path = os.path.join(args.trace_dir, f"batch{b}")
    with jax.profiler.trace(path):
        for i in range(3):
            with jax.profiler.TraceAnnotation(f"update_{i}"):
                jax.block_until_ready(update(state, w))
    print(f"trace written to {path}", flush=True)


def summary_rows(results: dict, batches) -> list[list]:
    rows = []
    for b in batches:
        total = results.get(f"{b}/update", {}).get("median_s")
        stage_sum = sum(results.get(f"{b}/{s}", {}).get("median_s", 0.0) for s in STAGES)
        for s in (*STAGES, "update"):
            e = results.get(f"{b}/{s}")
            if not e or "median_s" not in e:
                continue
            share = e["median_s"] / stage_sum if s != "update" and stage_sum else float("nan")
            rows.append(
                [
                    b,
                    s,
                    e["median_s"] * 1e3,
                    100 * share,
                    e.get("flops", float("nan")) / 1e6,
                    e.get("bytes", float("nan")) / 1e6,
                    b / e["median_s"],
                ]
            )
        if total and stage_sum:
            every = all("median_s" in results.get(f"{b}/{s}", {}) for s in STAGES)
            label = "sum of stages" if every else "sum of measured stages"
            rows.append([b, label, stage_sum * 1e3, 100.0, 0.0, 0.0, b / stage_sum])
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes")
    ap.add_argument("--n-repeat", type=int, default=5, help="timed runs per stage")
    ap.add_argument("--stages", default=",".join(STAGES), help="comma-separated stage subset")
    ap.add_argument("--music-form", default="subspace", help="AudioConfig.music_form")
    ap.add_argument("--nmf-precision", default="highest", help="AudioConfig.nmf_precision")
    ap.add_argument("--music-eig", default="eigh", help="AudioConfig.music_eig")
    ap.add_argument(
        "--chunk",
        type=int,
        default=-1,
        help="AudioConfig.batch_chunk for the whole update "
        "(-1: 8 on CPU, 1024 on GPU, as benchmarks/audio_frontend.py)",
    )
    ap.add_argument("--trace-dir", default=None, help="also dump a jax.profiler trace here")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="audio_profile", help="results JSON name")
    args = ap.parse_args(argv)

    import jax

    from audio import arrays, frontend
    from benchmarks._harness import parse_batches, print_table, write_json

    on_gpu = jax.default_backend() != "cpu"
    batches = parse_batches(args.batches or ("256,1024,4096" if on_gpu else "4"))
    args.stages = [s for s in args.stages.split(",") if s]
    bad = [s for s in args.stages if s not in STAGES]
    if bad:
        raise ValueError(f"unknown stages {bad}; allowed: {list(STAGES)}")
    chunk = args.chunk if args.chunk >= 0 else (1024 if on_gpu else 8)
    cfg = dataclasses.replace(
        frontend.AudioConfig.preset("sim"),
        music_form=args.music_form,
        nmf_precision=args.nmf_precision,
        music_eig=args.music_eig,
        batch_chunk=chunk,
    )
    geom = arrays.sim_layout()
    fe = frontend.FrontEnd(cfg, geom)
    windows = synth_windows(geom, 8, args.seed)
    results: dict = {}
    payload = {"config": dataclasses.asdict(cfg), "stages": list(STAGES), "results": results}

    def record(key, value):
        results[key] = value
        write_json(args.out, payload)

    t0 = time.perf_counter()
    for b in batches:
        profile_batch(args, fe, windows, b, record)
    payload["wall_s"] = time.perf_counter() - t0
    write_json(args.out, payload)
    print_table(
        f"audio front-end stages (music_form={cfg.music_form}, music_eig={cfg.music_eig}, "
        f"nmf_precision={cfg.nmf_precision})",
        ["batch", "stage", "ms", "% of stages", "MFLOP/env", "MB/env", "env/s"],
        summary_rows(results, batches),
    )


if __name__ == "__main__":
    main()
