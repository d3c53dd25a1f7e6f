"""Dataset format: chunked arrays, atomic episodes, corruption detection, windowed sampling."""

import json
import threading
import time

import numpy as np
import pytest

from s2a2_jax import data


def _episode(rng, t, size=8):
    return {
        "state": rng.normal(size=(t, 9)).astype(np.float32),
        "action": rng.normal(size=(t, 9)).astype(np.float32),
        "source_pos": rng.normal(size=(t, 3)).astype(np.float32),
        "source_active": rng.random(t) > 0.5,
        "rgb": rng.integers(0, 256, size=(t, 2, size, size, 3), dtype=np.uint8),
        # Float features in the pipeline's units (the simulation map peaks near 0.003).
        "spatial_map": (3e-3 * rng.random((t, size, size, 4))).astype(np.float32),
        "spectrogram": rng.random((t, size, size)).astype(np.float32),
    }


def _make(tmp_path, lengths=(5, 7), task="li", size=8):
    rng = np.random.default_rng(0)
    root = tmp_path / "ds"
    eps, records = [], []
    for i, t in enumerate(lengths):
        ep = _episode(rng, t, size)
        data.write_episode(root, i, ep)
        eps.append(ep)
        records.append({"index": i, "length": t, "seed": i, "success": True})
    meta = {
        "format": data.FORMAT,
        "version": data.VERSION,
        "task": task,
        "image_size": size,
        "episodes": records,
        "n_failed": 0,
    }
    data._atomic_json(root / "dataset.json", meta)
    data.save_stats(root, data.compute_stats(root, records))
    return root, eps


def test_chunked_roundtrip_and_random_rows(tmp_path):
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, size=(11, 3, 4, 2), dtype=np.uint8)
    p = tmp_path / "a.chk"
    data.write_chunked(p, a, rows_per_chunk=3)
    c = data.ChunkedArray(p)
    assert c.shape == a.shape and len(c) == 11
    np.testing.assert_array_equal(c.read_all(), a)
    idx = np.array([[10, 0], [4, 4]])
    np.testing.assert_array_equal(c.rows(idx), a[idx])
    with pytest.raises(IndexError):
        c.rows(np.array([11]))


def test_dataset_roundtrip(tmp_path):
    root, eps = _make(tmp_path)
    ds = data.Dataset(root, task="li", image_size=8)
    assert len(ds) == 2
    got = ds.episode(1)
    np.testing.assert_array_equal(got["rgb"], eps[1]["rgb"])
    # Features come back in their own units, to half a quantization step of each frame's range.
    for name, axes in (("spatial_map", (1, 2)), ("spectrogram", (1, 2))):
        want = eps[1][name]
        span = want.max(axis=axes, keepdims=True) - want.min(axis=axes, keepdims=True)
        assert got[name].dtype == np.float32 and got[name].shape == want.shape
        assert np.all(np.abs(got[name] - want) <= span / 510 * 1.001 + 1e-9), name
    np.testing.assert_array_equal(got["action"], eps[1]["action"])
    allstate = np.concatenate([e["state"] for e in eps])
    np.testing.assert_allclose(ds.stats["state"]["mean"], allstate.mean(0), rtol=1e-5)
    np.testing.assert_allclose(
        ds.stats["actions"]["max"], np.concatenate([e["action"] for e in eps]).max(0)
    )


def test_quantize_frames_roundtrip_and_uint8_without_range_fails(tmp_path):
    rng = np.random.default_rng(2)
    x = (2e-3 * rng.random((3, 5, 6, 4)) + 1e-4).astype(np.float32)
    x[1, ..., 2] = 7e-4  # a constant channel
    q, r = data.quantize_frames(x, channels_last=True)
    assert q.dtype == np.uint8 and r.shape == (3, 4, 2)
    np.testing.assert_array_equal(r[..., 0], x.min(axis=(1, 2)))
    np.testing.assert_array_equal(r[..., 1], x.max(axis=(1, 2)))
    back = data.dequantize_frames(q, r, channels_last=True)
    span = r[..., 1] - r[..., 0]
    assert np.all(np.abs(back - x) <= span[:, None, None, :] / 510 * 1.001 + 1e-12)
    np.testing.assert_array_equal(back[1, ..., 2], np.float32(7e-4))
    # Every frame's maximum stays where it was (what the peak picking needs).
    flat = lambda a: a.sum(-1).reshape(3, -1).argmax(-1)  # noqa: E731
    np.testing.assert_array_equal(flat(back), flat(x))
    ep = _episode(rng, 2)
    ep["spatial_map"] = np.zeros((2, 8, 8, 4), np.uint8)
    with pytest.raises(ValueError, match="spatial_map_range is missing"):
        data.write_episode(tmp_path / "ds", 0, ep)


def test_truncated_chunk_fails_naming_file(tmp_path):
    root, _ = _make(tmp_path)
    f = root / "episodes" / "000001" / "rgb.chk"
    raw = f.read_bytes()
    f.write_bytes(raw[: len(raw) - 10])
    with pytest.raises(data.DatasetError, match=r"000001/rgb\.chk.*truncated"):
        data.Dataset(root)


def test_corrupted_chunk_fails_on_read(tmp_path):
    root, _ = _make(tmp_path)
    f = root / "episodes" / "000000" / "spectrogram.chk"
    raw = bytearray(f.read_bytes())
    raw[-3] ^= 0xFF
    f.write_bytes(bytes(raw))
    ds = data.Dataset(root)
    with pytest.raises(data.DatasetError, match="spectrogram.chk: chunk .* corrupted"):
        ds.episode(0)


def test_wrong_task_and_resolution_fail(tmp_path):
    root, _ = _make(tmp_path, task="localization")
    with pytest.raises(data.DatasetError, match="task 'localization'.*'li'"):
        data.Dataset(root, task="li")
    with pytest.raises(data.DatasetError, match="8 px.*96 px"):
        data.Dataset(root, image_size=96)
    meta = json.loads((root / "dataset.json").read_text())
    meta["episodes"][0]["length"] = 99
    (root / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(data.DatasetError, match="record says 99"):
        data.Dataset(root)


def test_missing_dataset_names_the_file(tmp_path):
    with pytest.raises(data.DatasetError, match="dataset.json: no dataset here"):
        data.Dataset(tmp_path / "nothing")


def test_window_indices_clamp_and_pad():
    obs, act, pad = data.window_indices(np.array([0, 4]), np.array([5, 5]), 2, 3)
    np.testing.assert_array_equal(obs, [[0, 0], [3, 4]])
    np.testing.assert_array_equal(act, [[0, 1, 2], [4, 4, 4]])
    np.testing.assert_array_equal(pad, [[False] * 3, [False, True, True]])
    # Diffusion-style chunk starting n_obs - 1 steps before the last observation.
    _, act, pad = data.window_indices(np.array([0]), np.array([5]), 2, 3, exec_start=1)
    np.testing.assert_array_equal(act, [[0, 0, 1]])
    assert not pad.any()


def test_sampler_batches_match_episodes_and_are_deterministic(tmp_path):
    root, eps = _make(tmp_path)
    ds = data.Dataset(root)
    s = data.Sampler(ds, ("rgb", "state", "spectrogram"), batch_size=4, n_obs=2, horizon=3, seed=3)
    b = s.batch(0)
    assert b["obs"]["rgb"].shape == (4, 2, 2, 8, 8, 3)
    assert b["obs"]["rgb"].dtype == np.float32 and b["obs"]["rgb"].max() <= 1.0
    assert b["obs"]["state"].shape == (4, 2, 9)
    assert b["actions"].shape == (4, 3, 9) and b["action_is_pad"].shape == (4, 3)
    # Every sampled last observation is a stored state, and its action chunk follows it.
    for i in range(4):
        st = b["obs"]["state"][i, -1]
        where = [
            (e, int(t))
            for e, ep in enumerate(eps)
            for t in np.where(np.all(ep["state"] == st, 1))[0]
        ]
        assert len(where) == 1
        e, t = where[0]
        n = len(eps[e]["action"])
        want = eps[e]["action"][np.minimum(np.arange(t, t + 3), n - 1)]
        np.testing.assert_array_equal(b["actions"][i], want)
        np.testing.assert_array_equal(b["action_is_pad"][i], np.arange(t, t + 3) >= n)
        np.testing.assert_array_equal(b["obs"]["state"][i, 0], eps[e]["state"][max(t - 1, 0)])
    np.testing.assert_array_equal(s.batch(0)["actions"], b["actions"])
    it = list(s.iterate(0, 5))
    assert len(it) == 5
    np.testing.assert_array_equal(it[0]["actions"], b["actions"])
    np.testing.assert_array_equal(it[4]["actions"], s.batch(4)["actions"])
    with pytest.raises(ValueError, match="unknown observation keys"):
        data.Sampler(ds, ("depth",), 1, 1, 1)


def test_prefetch_does_not_stall_behind_a_slow_batch(tmp_path):
    """A slow batch while the other worker races ahead must not block the iterator (it once
    did: the finished later batches filled the prefetch buffer and the slow one could not be
    stored)."""
    root, _ = _make(tmp_path)

    class Slow(data.Sampler):
        def batch(self, i):
            if i % 7 == 0:
                time.sleep(0.3)
            return {"i": i}

    s = Slow(data.Dataset(root), ("state",), 2, 1, 2, prefetch=1, workers=2)
    got = []
    th = threading.Thread(target=lambda: got.extend(b["i"] for b in s.iterate(0, 16)), daemon=True)
    th.start()
    th.join(timeout=30)
    assert not th.is_alive(), f"iterator stalled after {len(got)} batches"
    assert got == list(range(16))
