"""The robot path: an export carries its training front-end, the runner refuses another one unless
asked (in Python and on the runner's and the server's command lines), takes a calibration's
geometry (given, or the one the export carries), and reads audio from a replayed 32-channel WAV
whose features match the simulator's own."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

import policies
from policies import base

torch = pytest.importorskip("torch")
sf = pytest.importorskip("soundfile")
torch.set_num_threads(1)

from audio import arrays, calibration, frontend, room, sources  # noqa: E402
from audio.replay import FileSource  # noqa: E402
from s2a2_jax import frontend_record  # noqa: E402
from s2a2_jax.export import convert, runner  # noqa: E402
from s2a2_jax.export.runner import S2A2Policy  # noqa: E402

FS = 16000
HOP = 1600
WINDOW_S = 0.5
N_HOPS = 6
#: Replay through the runner vs. the simulator's features (achieved: 0, bit-identical).
FEATURE_ATOL = 1e-6


def small_sim(size=16):
    """The sim preset shrunk for a CPU test (0.5 s windows, 5-degree grid, small NMF)."""
    return dataclasses.replace(
        frontend.AudioConfig.preset("sim"),
        window_s=WINDOW_S,
        n_azimuths=72,
        map_height=size,
        map_width=size,
        spec_height=size,
        spec_width=size,
        nmf_components=8,
        nmf_iter_initial=10,
        nmf_iter_warm=5,
    )


@pytest.fixture(scope="module")
def sim_export(tmp_path_factory):
    """An ACT (ci preset, s2a2) exported with a simulator front-end record, for the rig
    ``sim_circle`` (the training geometry itself: its ``setup.json`` changes no feature)."""
    cfg = policies.config("act", "ci", "s2a2")
    rng = np.random.default_rng(0)
    data = {k: np.asarray(v) * 1.5 + 0.2 for k, v in convert.example_inputs(cfg, 8, 7).items()}
    data["actions"] = rng.normal(0.3, 2.0, (64, cfg.d_action))
    cfg = cfg.with_norm_stats(base.compute_norm_stats(data))
    model = cfg.create(jax.random.key(0))
    rec = frontend_record.make(small_sim(), arrays.sim_layout(), "sim_circle", "test")
    dest = tmp_path_factory.mktemp("exp") / "sim"
    convert.export_model(
        cfg, model, dest, onnx=False, check=False, frontend=rec, setup="sim_circle"
    )
    return cfg, dest, rec


def test_export_carries_the_training_frontend(sim_export):
    cfg, dest, rec = sim_export
    meta = json.loads((dest / "config.json").read_text())
    assert meta["audio"] == rec["audio"] and meta["geometry"] == rec["geometry"]
    assert meta["frontend"]["setup"] == "sim_circle"
    # The rig's calibration travels as a setup file beside the training record.
    assert meta["frontend"]["rig_setup"] == {"name": "sim_circle", "file": "setup.json"}
    assert calibration.load_setup(dest / "setup.json") == calibration.load_setup("sim_circle")
    # No record given: the simulator's defaults, noted as assumed (never the real preset).
    plain = convert.export_meta(cfg)
    assert plain["audio"]["doa_normalization"] == "log_sum"
    assert "assumed" in plain["frontend"]["note"]
    # A record of another map size than the policy's input is refused.
    big = frontend_record.make(small_sim(32), arrays.sim_layout(), None, "test")
    with pytest.raises(ValueError, match=r"\(32, 32\) px spatial maps.*\(16, 16\)"):
        convert.export_meta(cfg, frontend=big)


def test_sim_export_refuses_real_frontend_unless_asked(sim_export):
    cfg, dest, _ = sim_export
    with pytest.raises(ValueError) as e:
        S2A2Policy.from_exported(dest, frontend="real", warmup=False)
    msg = str(e.value)
    assert "'real' preset" in msg and "training (custom)" in msg
    for field in ("doa_normalization", "map_size_m", "spec_normalization", "peak_mode"):
        assert field in msg
    with pytest.warns(UserWarning, match="as asked"):
        forced = S2A2Policy.from_exported(
            dest, frontend="real", allow_frontend_mismatch=True, warmup=False
        )
    assert forced.frontend_config.doa_normalization == "relative_db"
    own = S2A2Policy.from_exported(dest, warmup=False)
    assert own.frontend_config == small_sim()
    # Its own front-end named explicitly is no mismatch.
    S2A2Policy.from_exported(dest, frontend=small_sim(), warmup=False)
    rng = np.random.default_rng(1)
    obs = {
        "rgb": rng.integers(0, 256, (cfg.n_cams, *cfg.image_hw, 3), dtype=np.uint8),
        "audio": rng.normal(size=(32, own.frontend_config.n_samples)).astype(np.float32),
        "state": rng.normal(size=(cfg.d_state,)).astype(np.float32),
    }
    a = own.select_action(obs)
    assert a.shape == (cfg.d_action,) and np.all(np.isfinite(a))


def _two_arrays():
    """The real rig with two of its four arrays (a valid setup that does not fit the policy)."""
    return dataclasses.replace(
        calibration.real_setup(), name="two", arrays=calibration.real_setup().arrays[:2]
    )


def test_calibration_replaces_geometry_not_normalization(sim_export, tmp_path):
    cfg, dest, _ = sim_export
    pol = S2A2Policy.from_exported(dest, setup="real_rectangle", warmup=False)
    assert pol._frontend.fe.geometry == arrays.real_layout()
    assert pol.frontend_config == small_sim()
    with pytest.raises(ValueError, match="n_arrays=2; the policy was trained with 4"):
        S2A2Policy.from_exported(dest, setup=_two_arrays(), warmup=False)
    # Without setup=, the calibration the export carries (setup.json) is used ...
    assert S2A2Policy.from_exported(dest, warmup=False).setup.name == "sim_circle"
    copy = tmp_path / "export"
    shutil.copytree(dest, copy)
    base = calibration.load_setup("sim_circle")
    turned = (dataclasses.replace(base.arrays[0], rotation_rad=0.1), *base.arrays[1:])
    rig = dataclasses.replace(base, name="turned", arrays=turned)
    calibration.save_setup(rig, copy / "setup.json")
    pol = S2A2Policy.from_exported(copy, warmup=False)
    assert pol.setup.name == "turned" and pol.frontend_config == small_sim()
    want = frontend_record.geometry_dict(calibration.load_setup(copy / "setup.json").geometry)
    assert pol.geometry == want and pol.geometry != frontend_record.geometry_dict(base.geometry)
    # ... and without one, the training geometry.
    (copy / "setup.json").unlink()
    pol = S2A2Policy.from_exported(copy, warmup=False)
    trained = json.loads((dest / "config.json").read_text())["geometry"]
    assert pol.setup is None and pol.geometry == trained
    # An export for a rig that does not fit the policy is refused before any work.
    model = cfg.create(jax.random.key(0))
    with pytest.raises(ValueError, match="n_arrays=2; the policy was trained with 4"):
        convert.export_model(cfg, model, tmp_path / "no", frontend=None, setup=_two_arrays())
    assert not (tmp_path / "no").exists()


def _cli_error(capsys, main, argv) -> str:
    """The message a command line exits with (status 2), one line."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    return " ".join(capsys.readouterr().err.split())


def test_runner_command_line_refuses_real_frontend_unless_asked(sim_export, capsys):
    _, dest, _ = sim_export
    base = [str(dest), "--no-warmup"]
    err = _cli_error(capsys, runner.main, [*base, "--frontend", "real"])
    assert "'real' preset" in err and "training (custom)" in err
    assert "doa_normalization" in err and "--allow-frontend-mismatch" in err
    with pytest.warns(UserWarning, match="as asked"):
        assert runner.main([*base, "--frontend", "real", "--allow-frontend-mismatch"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frontend"]["preset"] == "real" and out["frontend"]["training_preset"] == "custom"
    assert "doa_normalization" in out["frontend"]["differs_from_training"]
    # The training front-end itself needs no flag; --setup names the rig's geometry.
    assert runner.main([*base, "--setup", "real_rectangle", "--chunk-steps", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frontend"]["differs_from_training"] == []
    assert out["geometry"] == "setup 'real_rectangle'" and out["chunk_steps"] == 2


def test_runner_command_line_bad_setup_names_it(sim_export, tmp_path, capsys):
    _, dest, _ = sim_export
    base = [str(dest), "--no-warmup"]
    missing = tmp_path / "nowhere" / "my_rig.json"
    err = _cli_error(capsys, runner.main, [*base, "--setup", str(missing)])
    assert f"--setup {str(missing)!r}" in err and "not found" in err
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    err = _cli_error(capsys, runner.main, [*base, "--setup", str(broken)])
    assert str(broken) in err and "cannot parse" in err
    two = calibration.save_setup(_two_arrays(), tmp_path / "two.json")
    err = _cli_error(capsys, runner.main, [*base, "--setup", str(two)])
    assert "setup 'two' has n_arrays=2; the policy was trained with 4" in err
    err = _cli_error(capsys, runner.main, [*base, "--setup", "real_rectangel"])
    assert "real_rectangel" in err and "real_rectangle" in err
    err = _cli_error(capsys, runner.main, [str(tmp_path), "--no-warmup"])
    assert f"{tmp_path} is not an export folder" in err


def test_server_command_line(sim_export, capsys, monkeypatch):
    pytest.importorskip("msgpack")
    from s2a2_jax.export import server

    _, dest, _ = sim_export
    base = [str(dest), "--no-warmup"]
    err = _cli_error(capsys, server.main, [*base, "--frontend", "real"])
    assert "'real' preset" in err and "--allow-frontend-mismatch" in err
    err = _cli_error(capsys, server.main, [*base, "--setup", "/no/such/rig.json"])
    assert "--setup '/no/such/rig.json'" in err
    started = []

    def start(self):  # no socket: the command line up to serving
        started.append(self)
        self._thread = __import__("threading").Thread(target=lambda: None)
        self._thread.start()
        return self

    monkeypatch.setattr(server.PolicyServer, "start", start)
    argv = [*base, "--frontend", "real", "--allow-frontend-mismatch", "--port", "0"]
    with pytest.warns(UserWarning, match="as asked"):
        assert server.main([*argv, "--setup", "real_rectangle", "--chunk-steps", "3"]) == 0
    (srv,) = started
    assert srv.policy.audio["doa_normalization"] == "relative_db"
    assert srv.policy.setup.name == "real_rectangle" and srv.policy.chunk_steps == 3
    assert srv.policy.frontend_config.map_height == small_sim().map_height  # policy's size
    assert "serving act (s2a2)" in capsys.readouterr().out


def test_wav_replay_through_runner_matches_simulator(sim_export, tmp_path):
    """32 channels rendered by the simulator's room -> WAV (channels shuffled on the card) ->
    FileSource -> runner: the runner's features equal the simulator's front-end on its own
    windows, and so does the action."""
    cfg, dest, rec = sim_export
    setup = calibration.load_setup("sim_circle")
    shoebox = room.ShoeBox(size_m=(10.0, 10.0, 3.0), absorption=0.3, max_order=1, fs=FS)
    stream = room.init_stream(shoebox, setup.geometry.mic_pos, hop=HOP, window_s=WINDOW_S)
    sig = sources.sound_b(seed=2, fs=FS, duration_s=0.6)
    blocks, sim_windows = [], []
    for k in range(N_HOPS):
        pos = np.array([5.1 - 0.02 * k, 4.95, 0.8])  # a moving source
        stream, block = room.render_block(shoebox, stream, pos, True, sig[k * HOP : (k + 1) * HOP])
        blocks.append(np.asarray(block))
        sim_windows.append(np.asarray(room.read_window(stream)))
    mics = np.concatenate(blocks, axis=1)
    perm = np.random.default_rng(3).permutation(32)
    card = dataclasses.replace(
        setup,
        name="shuffled",
        arrays=tuple(
            dataclasses.replace(s, channels=tuple(int(c) for c in perm[8 * a : 8 * a + 8]))
            for a, s in enumerate(setup.arrays)
        ),
    )
    frame = np.zeros((mics.shape[1], 32), np.float32)
    frame[:, perm] = mics.T
    sf.write(str(tmp_path / "session.wav"), frame, FS, subtype="FLOAT")

    pol = S2A2Policy.from_exported(dest, warmup=False)
    ref = S2A2Policy.from_exported(dest, warmup=False)
    pol.attach_source(FileSource(tmp_path / "session.wav", card, window_s=WINDOW_S))
    fe = frontend.FrontEnd(small_sim(), setup.geometry)
    update = jax.jit(fe.update)
    state = fe.init(None)
    rng = np.random.default_rng(4)
    worst = worst_action = 0.0
    for k in range(N_HOPS):
        t_s = pol.read_audio()
        assert t_s == pytest.approx((k + 1) * HOP / FS)
        state, feats = update(state, sim_windows[k])
        for key in ("spatial_map", "spectrogram"):
            worst = max(worst, float(np.max(np.abs(pol._features[key] - np.asarray(feats[key])))))
        obs = {
            "rgb": rng.integers(0, 256, (cfg.n_cams, *cfg.image_hw, 3), dtype=np.uint8),
            "state": rng.normal(size=(cfg.d_state,)).astype(np.float32),
        }
        a = pol.select_action(obs)
        b = ref.select_action({**obs, **{k: np.asarray(feats[k]) for k in pol._features}})
        worst_action = max(worst_action, float(np.max(np.abs(a - b))))
    with pytest.raises(EOFError):
        pol.read_audio()
    print(
        f"WAV replay through the runner vs simulator: max |feature diff| = {worst:g}, "
        f"max |action diff| = {worst_action:g}"
    )
    assert worst <= FEATURE_ATOL and worst_action <= 1e-5
    assert pol.source.stats.windows == N_HOPS


def test_source_of_other_rate_or_length_is_refused(sim_export, tmp_path):
    _, dest, _ = sim_export
    pol = S2A2Policy.from_exported(dest, warmup=False)
    setup = calibration.load_setup("sim_circle")
    sf.write(str(tmp_path / "a.wav"), np.zeros((16000, 32), np.float32), FS, subtype="FLOAT")
    with pytest.raises(ValueError, match="wants 8000 samples"):
        pol.attach_source(FileSource(tmp_path / "a.wav", setup, window_s=1.0))
