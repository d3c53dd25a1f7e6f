"""The dataset folder: episodes and statistics round trip; a wrong or missing dataset fails
naming the file."""

import json

import numpy as np
import pytest

from s2a2_jax import data
from s2a2_jax.data import schema


def test_dataset_roundtrip(make_dataset):
    root, eps = make_dataset()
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


def test_wrong_task_and_resolution_fail(make_dataset):
    root, _ = make_dataset(task="localization")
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


def test_other_version_and_other_settings_fail_naming_both(make_dataset):
    root, _ = make_dataset()
    meta_path = root / "dataset.json"
    meta = json.loads(meta_path.read_text())
    with pytest.raises(data.DatasetError, match="seed=None.*asks 3"):
        schema.check_settings(meta, meta_path, task="li", seed=3)
    meta["version"] = 1
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(data.DatasetError, match=f"version 1, expected {data.VERSION}"):
        data.Dataset(root)
    meta_path.write_text("{")
    with pytest.raises(data.DatasetError, match="dataset.json: corrupted"):
        data.Dataset(root)
