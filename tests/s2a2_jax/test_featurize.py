"""Re-featurization: the stored source track rendered again reproduces the stored features, and
another front-end config gives a new dataset beside the original, which stays untouched."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from audio import arrays
from envs import scene
from s2a2_jax import data, featurize
from s2a2_jax.data.schema import META_FILE, episode_record, new_meta
from s2a2_jax.pipeline import ObsConfig, Pipeline

SIZE = 16
LENGTHS = (10, 7)  # steps of the two episodes (10 Hz: updates at steps 0, 3, 6, 9)


def _pipeline(env, n_arrays=4, rate=10):
    geo = arrays.sim_layout(
        center_xy=scene.WORKSPACE_CENTER_XY_M, z=scene.TABLE_Z_M, n_arrays=n_arrays
    )
    obs = ObsConfig(image_size=SIZE, audio_rate_hz=rate, render=False)
    return Pipeline(env, geometry=None if n_arrays == 4 else geo, obs_config=obs)


@struct.dataclass
class _State:
    info: dict
    obs: dict
    t: jax.Array


class _MovingSource:
    """A stand-in environment (no physics): the source glides across the table and falls
    silent every fourth step; the pipeline reads only ``info`` and ``obs["state"]``."""

    def reset(self, key):
        x0, y0 = scene.WORKSPACE_CENTER_XY_M
        start = jnp.array([x0 - 0.1, y0 - 0.05, scene.TABLE_Z_M + 0.03])
        info = {
            "source_pos": start + 0.05 * jax.random.uniform(key, (3,)),
            "source_active": jnp.array(True),
            "sound_id": jax.random.randint(key, (), 0, 2),
            "object_pos": jnp.zeros((1, 3)),
            "object_quat": jnp.array([[1.0, 0.0, 0.0, 0.0]]),
            "target_object": jnp.zeros((), jnp.int32),
        }
        return _State(info, {"state": jnp.zeros(9)}, jnp.zeros((), jnp.int32))

    def step(self, state, action, unroll=False):
        t = state.t + 1
        info = dict(state.info)
        info["source_pos"] = state.info["source_pos"] + jnp.array([0.02, 0.01, 0.0])
        info["source_active"] = t % 4 != 3
        return _State(info, {"state": state.obs["state"] + action}, t)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A two-episode dataset written from live pipeline rollouts (the features the pipeline fed
    the policy, quantized as collection stores them)."""
    env = _MovingSource()
    pipe = _pipeline(env)
    root = tmp_path_factory.mktemp("featurize") / "localization_16px"
    meta = new_meta("localization", SIZE, 10, 3)
    reset, step = jax.jit(pipe.reset), jax.jit(pipe.step)
    for index, length in enumerate(LENGTHS):
        key = jax.random.fold_in(jax.random.key(3), index)
        ps = reset(key)
        recs = []
        for _ in range(length):
            o = ps.obs
            recs.append(
                {
                    "state": o["state"],
                    "action": jnp.full(9, 0.01),
                    "source_pos": ps.env.info["source_pos"],
                    "source_active": ps.env.info["source_active"],
                    "rgb": o["rgb"],
                    "spatial_map": o["spatial_map"],
                    "spectrogram": o["spectrogram"],
                }
            )
            ps, _ = step(ps, jnp.full(9, 0.01))
        steps = {k: np.stack([np.asarray(r[k]) for r in recs]) for k in recs[0]}
        path = data.write_episode(root, index, steps)
        sid = int(ps.env.info["sound_id"])
        r = episode_record(index, length, 3, sid, steps["source_pos"][0].tolist(), 0)
        if index == 0:  # the other record lacks it, as a dataset collected before it did
            r["sound_offset"] = int(ps.sound_offset)
        r["bytes"] = sum(f.stat().st_size for f in path.iterdir())
        meta["episodes"].append(r)
    meta["n_attempts"] = len(LENGTHS)
    meta["complete"] = True
    data.save_stats(root, data.compute_stats(root, meta["episodes"]))
    data.atomic_json(root / META_FILE, meta)
    return env, root


def _files(root):
    return {
        str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.mark.slow
def test_same_config_reproduces_the_stored_features(source, tmp_path):
    env, root = source
    before = _files(root)
    dst = featurize.featurize(root, tmp_path / "same", _pipeline(env), config={"n_arrays": 4})
    assert _files(root) == before  # the original is only read
    a, b = data.Dataset(root), data.Dataset(dst)
    assert len(b) == len(a) == 2
    for i in range(2):
        ea, eb = a.episode(i), b.episode(i)
        for k in ("state", "action", "source_pos", "source_active", "rgb"):
            np.testing.assert_array_equal(ea[k], eb[k])
        for k in ("spatial_map", "spectrogram"):
            x, y = ea[k], eb[k]
            assert x.shape == y.shape
            # To quantization: one level of each frame's range (a value on a rounding boundary
            # lands either side), plus float rounding, which the NMF's warm-started iterations
            # (from the pre-roll on) carry to about 1e-4 of the spectrogram's scale. A schedule
            # off by one update, or a missing pre-roll, differs by whole frames.
            axes = (1, 2)
            span = x.max(axis=axes, keepdims=True) - x.min(axis=axes, keepdims=True)
            assert np.all(np.abs(x - y) <= span / 255.0 + 1e-3 * np.abs(x).max()), k
    meta = json.loads((dst / META_FILE).read_text())
    assert meta["featurized"]["source"] == root.name
    assert meta["featurized"]["config"] == {"n_arrays": 4}
    assert meta["episodes"][1]["sound_offset"] == featurize.sound_offset_of(
        _pipeline(env), {"index": 1}, 3
    )
    # A second call finds every episode done and writes nothing new.
    stamps = _files(dst)
    featurize.featurize(root, dst, _pipeline(env), config={"n_arrays": 4})
    assert _files(dst) == stamps
    # A variant killed mid-way (one record lost, a half-written folder) is completed.
    meta["episodes"] = meta["episodes"][:1]
    meta["complete"] = False
    data.atomic_json(dst / META_FILE, meta)
    (dst / "episodes" / ".tmp-000001").mkdir()
    featurize.featurize(root, dst, _pipeline(env), config={"n_arrays": 4})
    again = data.Dataset(dst)
    assert [e["index"] for e in again.episodes] == [0, 1] and again.meta["complete"]
    np.testing.assert_array_equal(again.episode(1)["spatial_map"], b.episode(1)["spatial_map"])
    assert not list((dst / "episodes").glob(".tmp-*"))


@pytest.mark.slow
def test_other_config_gives_its_channels_and_names_it(source, tmp_path):
    env, root = source
    pipe = _pipeline(env, n_arrays=2, rate=5)
    dst = featurize.featurize(root, tmp_path / "two", pipe, config={"n_arrays": 2}, batch=1)
    ds = data.Dataset(dst)
    ep = ds.episode(0)
    assert ep["spatial_map"].shape == (LENGTHS[0], SIZE, SIZE, 2)
    # 5 Hz: updates at steps 0 and 6; the features are held in between.
    np.testing.assert_array_equal(ep["spatial_map"][0], ep["spatial_map"][5])
    assert not np.array_equal(ep["spatial_map"][5], ep["spatial_map"][6])
    meta = ds.meta
    assert meta["audio_rate_hz"] == 5 and meta["frontend"]["geometry"]["n_arrays"] == 2
    assert ds.stats["spatial_map"]["mean"].shape[-1] == 2
    with pytest.raises(data.DatasetError, match="re-featurization asks"):
        featurize.featurize(root, dst, _pipeline(env), config={"n_arrays": 4})
    with pytest.raises(data.DatasetError, match="new folder"):
        featurize.featurize(root, root, pipe)
