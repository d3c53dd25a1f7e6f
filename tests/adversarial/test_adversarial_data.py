"""Adversarial dataset cases: damaged and hand-edited files of every kind the dataset holds, and
collection's destructive paths (a missing record, a killed extension), played by a scripted
stand-in for the simulator so no physics compiles."""

from __future__ import annotations

import json
import zlib

import numpy as np
import pytest
from conftest import data_fixtures

from s2a2_jax import collect, data
from s2a2_jax.data import schema


def _meta(root):
    return json.loads((root / "dataset.json").read_text())


def _put(root, meta):
    (root / "dataset.json").write_text(json.dumps(meta))


# ---------------------------------------------------------------------- dataset.json structure


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda m: m.pop("episodes"), "missing key 'episodes'"),
        (lambda m: m.update(image_size="8"), "image_size is '8'"),
        (lambda m: m.update(episodes={"0": 1}), "episodes is"),
        (lambda m: m["episodes"][1].pop("length"), r"episodes\[1\] lacks 'length'"),
        (lambda m: m["episodes"][0].update(length=-2), r"episodes\[0\].length is -2"),
        (lambda m: m["episodes"][0].update(length=0), r"episodes\[0\].length is 0"),
        (lambda m: m["episodes"][0].update(index=1.5), r"episodes\[0\].index is 1.5"),
        (lambda m: m["episodes"].append(dict(m["episodes"][0])), "repeats episode index 0"),
        (lambda m: m["episodes"].__setitem__(0, "x"), r"episodes\[0\] is 'x'"),
        (lambda m: m.update(n_failed=-1), "n_failed is -1"),
    ],
)
def test_bad_dataset_json_structure_names_file_and_field(make_dataset, edit, match):
    root, _ = make_dataset()
    meta = _meta(root)
    edit(meta)
    _put(root, meta)
    with pytest.raises(data.DatasetError, match=match) as e:
        data.Dataset(root)
    assert "dataset.json" in str(e.value)


def test_dataset_json_not_an_object(make_dataset):
    root, _ = make_dataset()
    (root / "dataset.json").write_text("[1, 2]")
    with pytest.raises(data.DatasetError, match="dataset.json: not a JSON object"):
        data.Dataset(root)


# ---------------------------------------------------------------------- field files


def _with_checksums(root):
    """Adds the ``files`` digests (as collection records them) to a synthetic dataset."""
    meta = _meta(root)
    for ep in meta["episodes"]:
        ep["files"] = data.format.file_digests(schema.episode_dir(root, ep["index"]))
    _put(root, meta)
    return meta


@pytest.mark.parametrize(
    "name",
    [
        "state.npy",
        "action.npy",
        "source_pos.npy",
        "source_active.npy",
        "spatial_map_range.npy",
        "spectrogram_range.npy",
    ],
)
def test_flipped_byte_in_any_npy_field_fails_naming_the_file(make_dataset, name):
    root, _ = make_dataset()
    _with_checksums(root)
    p = root / "episodes" / "000001" / name
    raw = bytearray(p.read_bytes())
    raw[-1] ^= 0x40  # a payload byte: np.load alone would not notice
    p.write_bytes(bytes(raw))
    with pytest.raises(data.DatasetError, match=f"000001/{name}: CRC-32"):
        data.Dataset(root)


@pytest.mark.parametrize("name", ["rgb.chk", "spatial_map.chk", "spectrogram.chk", "state.npy"])
def test_truncated_or_missing_file_of_every_kind_fails_naming_it(make_dataset, name):
    root, _ = make_dataset()
    _with_checksums(root)
    p = root / "episodes" / "000000" / name
    p.write_bytes(p.read_bytes()[:-7])
    with pytest.raises(data.DatasetError, match=f"000000/{name}"):
        data.Dataset(root)
    p.unlink()
    with pytest.raises(data.DatasetError, match=f"000000/{name}: missing"):
        data.Dataset(root)


def test_corrupted_chunk_fails_when_read_naming_the_file(make_dataset):
    root, _ = make_dataset()
    p = root / "episodes" / "000000" / "rgb.chk"
    raw = bytearray(p.read_bytes())
    raw[-3] ^= 0xFF
    p.write_bytes(bytes(raw))
    ds = data.Dataset(root)  # chunk CRCs are checked as chunks are read
    with pytest.raises(data.DatasetError, match="rgb.chk: chunk .* corrupted"):
        ds.episode(0)


def test_version_2_fails_naming_its_state_layout(make_dataset):
    root, _ = make_dataset()
    meta = _meta(root)
    meta["version"] = 2
    _put(root, meta)
    with pytest.raises(data.DatasetError, match="version 2.*end-effector pose.*collect it again"):
        data.Dataset(root)


def test_bad_field_shapes_fail_naming_field(make_dataset, tmp_path):
    root, _ = make_dataset()
    d = root / "episodes" / "000001"
    state = np.load(d / "state.npy")
    np.save(d / "state.npy", state[:, :5])  # another state width than episode 0
    with pytest.raises(data.DatasetError, match="000001/state: per-step shape"):
        data.Dataset(root)
    np.save(d / "state.npy", state[:, :, None])
    with pytest.raises(data.DatasetError, match="state has shape"):
        data.Dataset(root)
    ep = data_fixtures.episode(np.random.default_rng(0), 3)
    ep["action"] = ep["action"][:2]
    with pytest.raises(ValueError, match="action has 2 steps"):
        data.write_episode(tmp_path / "w", 0, ep)
    ep = data_fixtures.episode(np.random.default_rng(0), 0)
    with pytest.raises(ValueError, match="zero-length episode"):
        data.write_episode(tmp_path / "w", 0, ep)


def test_corrupted_or_mismatched_stats_fail(make_dataset):
    root, _ = make_dataset()
    meta = _meta(root)
    meta["stats_digest"] = data.format.stats_digest(root, meta["episodes"])
    meta["complete"] = True
    _put(root, meta)
    data.Dataset(root)
    p = root / "stats.npz"
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    p.write_bytes(bytes(raw))
    with pytest.raises(data.DatasetError, match="stats.npz: size or CRC-32"):
        data.Dataset(root)


# ---------------------------------------------------------------------- collection


class _Scripted:
    """A stand-in for the simulator collector: episode ``i`` is a synthetic one seeded by its
    key (the same key replays the same episode); ``fail_at`` raises KeyboardInterrupt at that
    attempt (a SIGKILL between records)."""

    batched = False
    fail_at: int | None = None

    def __init__(self, *a, **k):
        import types

        from audio import arrays, frontend

        # what collection records of the features' front-end
        self.pipeline = types.SimpleNamespace(
            audio_config=frontend.AudioConfig.preset("sim"), geometry=arrays.sim_layout()
        )

    def play(self, keys, episode_steps, noise_rad=0.0):
        import jax

        for j in range(keys.shape[0]):
            seed = int(zlib.crc32(np.asarray(jax.random.key_data(keys[j])).tobytes()))
            if _Scripted.fail_at is not None and seed % 1000 == _Scripted.fail_at:
                raise KeyboardInterrupt
            rng = np.random.default_rng(seed)
            t = int(rng.integers(3, 6))
            yield (
                j,
                {
                    "success": True,
                    "length": t,
                    "steps": data_fixtures.episode(rng, t, size=8),
                    "sound_id": 0,
                    "source_pos_start": [0.0, 0.0, 0.0],
                    "sound_offset": 0,
                },
            )


@pytest.fixture
def scripted(monkeypatch):
    monkeypatch.setattr(collect, "_Collector", _Scripted)
    monkeypatch.setattr(collect, "_COLLECT_CACHE", {})
    _Scripted.fail_at = None
    return lambda root, n, **kw: collect.collect(
        "li", n, 0, root, image_size=8, episode_steps=8, batch=1, progress=False, **kw
    )


def test_missing_dataset_json_never_deletes_episode_folders(scripted, tmp_path):
    root = scripted(tmp_path / "ds", 2)
    (root / "dataset.json").unlink()
    (root / "episodes" / "notes.txt").write_text("mine")
    before = sorted(p.name for p in (root / "episodes").iterdir())
    with pytest.raises(data.DatasetError, match="dataset.json: missing.*refusing to delete"):
        scripted(root, 2)
    assert sorted(p.name for p in (root / "episodes").iterdir()) == before


def test_killed_extension_is_incomplete_and_finishes_with_fresh_stats(scripted, tmp_path):
    root = scripted(tmp_path / "ds", 2)
    assert _meta(root)["complete"] is True
    # the extension is killed at its 2nd new attempt
    keys = __import__("jax").random.key(0)
    import jax

    seeds = [
        int(zlib.crc32(np.asarray(jax.random.key_data(jax.random.fold_in(keys, i))).tobytes()))
        for i in range(4)
    ]
    _Scripted.fail_at = seeds[3] % 1000
    with pytest.raises(KeyboardInterrupt):
        scripted(root, 4)
    meta = _meta(root)
    assert meta["complete"] is False and len(meta["episodes"]) == 3
    with pytest.raises(data.DatasetError, match="did not finish"):
        data.Dataset(root)
    _Scripted.fail_at = None
    scripted(root, 4)
    ds = data.Dataset(root)
    fresh = data.compute_stats(root, ds.episodes)
    np.testing.assert_allclose(ds.stats["state"]["mean"], fresh["state"]["mean"])
    # the same four episodes collected in one go give the same records and statistics
    other = scripted(tmp_path / "once", 4)
    assert [e["index"] for e in _meta(other)["episodes"]] == [e["index"] for e in ds.episodes]
    np.testing.assert_allclose(data.Dataset(other).stats["state"]["std"], ds.stats["state"]["std"])


def test_unrecorded_episode_of_a_killed_run_is_replayed_other_entries_kept(scripted, tmp_path):
    root = scripted(tmp_path / "ds", 2)
    meta = _meta(root)
    # a folder renamed into place whose record never reached dataset.json, a temporary one
    data.write_episode(root, 7, data_fixtures.episode(np.random.default_rng(1), 3))
    (root / "episodes" / ".tmp-000008").mkdir()
    (root / "episodes" / "keep.txt").write_text("x")
    scripted(root, 2)
    names = sorted(p.name for p in (root / "episodes").iterdir())
    assert names == ["000000", "000001", "keep.txt"] and _meta(root) == meta


def test_negative_or_huge_seeds_are_refused(tmp_path):
    for bad in (-1, 2**32):
        with pytest.raises(ValueError, match=r"in \[0, 2\*\*32\)"):
            collect.collect("li", 1, bad, tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match=r"in \[0, 2\*\*32\)"):
        schema.check_seed(2**40)
