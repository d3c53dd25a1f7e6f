"""The chunk codec and frame quantization: round trips, truncation and corruption detection."""

import numpy as np
import pytest

from s2a2_jax import data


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


def test_quantize_frames_roundtrip_and_uint8_without_range_fails(tmp_path, make_episode):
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
    ep = make_episode(rng, 2)
    ep["spatial_map"] = np.zeros((2, 8, 8, 4), np.uint8)
    with pytest.raises(ValueError, match="spatial_map_range is missing"):
        data.write_episode(tmp_path / "ds", 0, ep)


def test_truncated_chunk_fails_naming_file(make_dataset):
    root, _ = make_dataset()
    f = root / "episodes" / "000001" / "rgb.chk"
    raw = f.read_bytes()
    f.write_bytes(raw[: len(raw) - 10])
    with pytest.raises(data.DatasetError, match=r"000001/rgb\.chk.*truncated"):
        data.Dataset(root)


def test_corrupted_chunk_fails_on_read(make_dataset):
    root, _ = make_dataset()
    f = root / "episodes" / "000000" / "spectrogram.chk"
    raw = bytearray(f.read_bytes())
    raw[-3] ^= 0xFF
    f.write_bytes(bytes(raw))
    ds = data.Dataset(root)
    with pytest.raises(data.DatasetError, match="spectrogram.chk: chunk .* corrupted"):
        ds.episode(0)
