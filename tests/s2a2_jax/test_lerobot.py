"""LeRobotDataset v3.0 export and import: the written layout against the v3.0 schema, the round
trip, bad folders failing by file and field, atomic replacement, and the viewer."""

import json
import shutil

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")
pytest.importorskip("soundfile")

from s2a2_jax import data, lerobot, lerobot_export, lerobot_import  # noqa: E402
from s2a2_jax import lerobot_layout as L  # noqa: E402
from s2a2_jax.data import schema  # noqa: E402

SIZE = 16
LENGTHS = (5, 7)


def _dataset(root):
    """A small dataset with a smooth camera image (H.264 keeps it) and a source in the room."""
    rng = np.random.default_rng(0)
    recs = []
    ramp = np.linspace(0, 255, SIZE).astype(np.uint8)[None, None, :, None, None]
    for i, t in enumerate(LENGTHS):
        ep = {
            "state": rng.normal(size=(t, 9)).astype(np.float32),
            "action": rng.normal(size=(t, 9)).astype(np.float32),
            "source_pos": (np.array([5.0, 5.0, 0.8]) + 0.01 * rng.normal(size=(t, 3))).astype(
                np.float32
            ),
            "source_active": rng.random(t) > 0.3,
            "rgb": np.broadcast_to(ramp, (t, 2, SIZE, SIZE, 3)).copy(),
            "spatial_map": (3e-3 * rng.random((t, SIZE, SIZE, 4))).astype(np.float32),
            "spectrogram": rng.random((t, SIZE, SIZE)).astype(np.float32),
        }
        index = 3 * i + 1  # attempt indices are sparse (failed attempts are dropped)
        data.write_episode(root, index, ep)
        recs.append(schema.episode_record(index, t, 0, i % 2, [5.0, 5.0, 0.8], 0))
    meta = schema.new_meta("li", SIZE, 10, 0)
    meta.update(episodes=recs, complete=True, n_attempts=6)
    data.atomic_json(root / "dataset.json", meta)
    data.save_stats(root, data.compute_stats(root, recs))
    return root


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    base = tmp_path_factory.mktemp("lerobot")
    src = _dataset(base / "ds")
    dest = lerobot_export.export_dataset(src, base / "lr", progress=False)
    return src, dest


def test_layout_follows_the_v3_schema(exported):
    _, root = exported
    info = json.loads((root / L.INFO_PATH).read_text())
    L.check_info(info)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30
    assert info["robot_type"] == "franka" and info["chunks_size"] == 1000
    assert info["total_episodes"] == 2 and info["total_frames"] == sum(LENGTHS)
    assert info["splits"] == {"train": "0:2"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == (
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    )
    feats = info["features"]
    for key in ("observation.images.front", "observation.images.side"):
        f = feats[key]
        assert f["dtype"] == "video" and f["shape"] == [SIZE, SIZE, 3]
        assert f["names"] == ["height", "width", "channels"]
        assert f["info"]["video.codec"] == "h264" and f["info"]["video.pix_fmt"] == "yuv420p"
        assert (root / f"videos/{key}/chunk-000/file-000.mp4").is_file()
    assert feats["observation.state"] == {
        "dtype": "float32",
        "shape": [9],
        "names": L.STATE_NAMES,
        "fps": 30,
    }
    assert feats["action"]["shape"] == [9] and len(feats["action"]["names"]) == 9
    assert feats[L.SPATIAL_MAP]["dtype"] == "image" and feats[L.SPATIAL_MAP]["shape"][-1] == 4
    assert feats[L.SPATIAL_MAP_RANGE]["shape"] == [8]
    assert feats[L.SPECTROGRAM]["shape"] == [SIZE, SIZE, 1]
    assert feats[L.SPECTROGRAM_RANGE]["names"] == ["min", "max"]
    for k, f in L.DEFAULT_FEATURES.items():
        assert feats[k]["dtype"] == f["dtype"] and feats[k]["shape"] == [1]
    # Frames: one column per non-video feature; vectors fixed-size lists of their shape,
    # shape-(1,) features plain columns, images {bytes, path}.
    table = pq.read_table(root / "data/chunk-000/file-000.parquet")
    non_video = {k for k, f in feats.items() if f["dtype"] != "video"}
    assert set(table.column_names) == non_video
    for k in non_video:
        typ, f = table.schema.field(k).type, feats[k]
        if f["dtype"] == "image":
            assert typ == pa.struct([("bytes", pa.binary()), ("path", pa.string())]), k
        elif f["shape"] == [1]:
            assert not pa.types.is_list(typ) and not pa.types.is_fixed_size_list(typ), k
        else:
            assert pa.types.is_fixed_size_list(typ) and typ.list_size == f["shape"][0], k
    assert table.column("index").to_pylist() == list(range(sum(LENGTHS)))
    assert table.column("frame_index").to_pylist() == [*range(5), *range(7)]
    np.testing.assert_allclose(
        table.column("timestamp").to_numpy(), table.column("frame_index").to_numpy() / 30, 1e-6
    )
    # Episodes: the v3.0 columns, contiguous row ranges and video spans.
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for col in L.EPISODE_COLUMNS:
        assert col in eps[0], col
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [(0, 5), (5, 12)]
    key = "videos/observation.images.front"
    assert [e[f"{key}/from_timestamp"] for e in eps] == [0.0, 5 / 30]
    assert eps[1][f"{key}/to_timestamp"] == pytest.approx(12 / 30)
    assert [e["s2a2/source_index"] for e in eps] == [1, 4]
    # Tasks: indexed by the task string (pandas metadata), as LeRobot reads them.
    tasks = pq.read_table(root / L.TASKS_PATH)
    assert tasks.column("task").to_pylist() == [L.TASK_STRINGS["li"]]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = json.loads((root / L.STATS_PATH).read_text())
    assert np.shape(stats["observation.images.front"]["mean"]) == (3, 1, 1)
    assert np.shape(stats[L.SPATIAL_MAP]["std"]) == (4, 1, 1)
    assert np.shape(stats["action"]["q99"]) == (9,) and stats["action"]["count"] == [12]
    # Audio: one 32-channel float WAV per episode, the length of its control steps.
    import soundfile as sf

    assert info["audio"]["channels"] == 32 and info["audio"]["sample_rate_hz"] == 16000
    sig, fs = sf.read(str(root / eps[1]["audio/path"]), always_2d=True)
    assert sig.shape == (round(7 * fs / 30), 32) and np.abs(sig).max() > 0


def test_round_trip_gives_the_same_episodes(exported, tmp_path):
    src, root = exported
    back = lerobot_import.import_dataset(root, tmp_path / "back")
    a, b = data.Dataset(src), data.Dataset(back, task="li", image_size=SIZE)
    assert [e["index"] for e in b.episodes] == [1, 4]
    assert [e["sound_id"] for e in b.episodes] == [0, 1]
    for i in range(2):
        ea, eb = a.episode(i), b.episode(i)
        for k in ("state", "action", "source_pos", "source_active"):
            np.testing.assert_array_equal(ea[k], eb[k], err_msg=k)
        # The acoustic features are lossless PNGs of the stored quantization.
        np.testing.assert_array_equal(ea["spatial_map"], eb["spatial_map"])
        np.testing.assert_array_equal(ea["spectrogram"], eb["spectrogram"])
        err = np.abs(ea["rgb"].astype(int) - eb["rgb"].astype(int))
        assert err.mean() < 3 and err.max() < 40  # H.264 at crf 18
    eps = lerobot_import.read_lerobot(root)
    assert [len(e) for e in eps] == list(LENGTHS)
    assert eps[1].wav_path.is_file() and eps[0].task == L.TASK_STRINGS["li"]


def _copy(root, tmp_path):
    dst = tmp_path / "bad"
    shutil.copytree(root, dst)
    return dst


def _edit_info(root, **kw):
    p = root / L.INFO_PATH
    info = json.loads(p.read_text())
    info.update(kw)
    p.write_text(json.dumps(info))


def test_bad_folders_fail_naming_the_file_and_field(exported, tmp_path):
    _, root = exported
    bad = _copy(root, tmp_path)
    _edit_info(bad, fps=15)
    with pytest.raises(L.LeRobotFormatError, match=r"info\.json: field 'fps' is 15"):
        lerobot_import.read_lerobot(bad)
    _edit_info(bad, fps=30, codebase_version="v2.1")
    with pytest.raises(L.LeRobotFormatError, match="codebase_version"):
        lerobot_import.read_lerobot(bad)
    shutil.rmtree(bad)

    bad = _copy(root, tmp_path)
    (bad / "videos/observation.images.side/chunk-000/file-000.mp4").unlink()
    with pytest.raises(L.LeRobotFormatError, match=r"file-000\.mp4: missing.*images\.side"):
        lerobot_import.read_lerobot(bad)
    shutil.rmtree(bad)

    bad = _copy(root, tmp_path)
    info = json.loads((bad / L.INFO_PATH).read_text())
    del info["features"]["observation.images.front"]
    (bad / L.INFO_PATH).write_text(json.dumps(info))
    with pytest.raises(L.LeRobotFormatError, match=r"features\.observation\.images\.front"):
        lerobot_import.read_lerobot(bad)
    shutil.rmtree(bad)

    bad = _copy(root, tmp_path)
    ep_file = bad / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(ep_file)
    pq.write_table(t.set_column(2, "length", pa.array([5, 8])), ep_file)
    with pytest.raises(L.LeRobotFormatError, match=r"file-000\.parquet.*episode 1 has 7.*'length'"):
        lerobot_import.read_lerobot(bad)
    shutil.rmtree(bad)

    bad = _copy(root, tmp_path)
    data_file = bad / "data/chunk-000/file-000.parquet"
    t = pq.read_table(data_file)
    ts = t.column("timestamp").to_numpy().copy()
    ts[3] += 0.01
    i = t.column_names.index("timestamp")
    pq.write_table(t.set_column(i, "timestamp", pa.array(ts)), data_file)
    with pytest.raises(L.LeRobotFormatError, match=r"field 'timestamp' of episode 0 frame 3"):
        lerobot_import.read_lerobot(bad)


def test_a_failed_export_never_replaces_a_good_one(exported, tmp_path, monkeypatch):
    src, root = exported
    dest = _copy(root, tmp_path)
    with pytest.raises(FileExistsError):
        lerobot_export.export_dataset(src, dest, progress=False, audio=False)

    def boom(*a, **k):
        raise RuntimeError("killed")

    monkeypatch.setattr(lerobot_export, "_write_meta", boom)
    with pytest.raises(RuntimeError, match="killed"):
        lerobot_export.export_dataset(src, dest, overwrite=True, progress=False, audio=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad"]  # no temporary left
    assert len(lerobot_import.read_lerobot(dest)) == 2  # the good export is intact


def test_view_renders_an_episode_with_sound(exported, tmp_path):
    from s2a2_jax import video

    src, root = exported
    for folder, name in ((src, "ds.mp4"), (root, "lr.mp4")):
        path = lerobot.view(folder, 1, tmp_path / name, scale=1)
        info = video.probe(path)
        assert info["video"]["frames"] == 7 and info["video"]["width"] == 4 * SIZE
        assert info["audio"]["channels"] == 1
        assert abs(info["audio"]["duration_s"] - 7 / 30) < 0.05
    with pytest.raises(ValueError, match="episode 2 out of range"):
        lerobot.view(src, 2, tmp_path / "x.mp4")
