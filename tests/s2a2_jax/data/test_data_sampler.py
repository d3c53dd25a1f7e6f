"""Windowed sampling: index clamping and padding, batches that match the stored episodes,
deterministic and prefetched without stalls."""

import threading
import time

import numpy as np
import pytest

from s2a2_jax import data


def test_window_indices_clamp_and_pad():
    obs, act, pad = data.window_indices(np.array([0, 4]), np.array([5, 5]), 2, 3)
    np.testing.assert_array_equal(obs, [[0, 0], [3, 4]])
    np.testing.assert_array_equal(act, [[0, 1, 2], [4, 4, 4]])
    np.testing.assert_array_equal(pad, [[False] * 3, [False, True, True]])
    # Diffusion-style chunk starting n_obs - 1 steps before the last observation.
    _, act, pad = data.window_indices(np.array([0]), np.array([5]), 2, 3, exec_start=1)
    np.testing.assert_array_equal(act, [[0, 0, 1]])
    assert not pad.any()


def test_sampler_batches_match_episodes_and_are_deterministic(make_dataset):
    root, eps = make_dataset()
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


def test_prefetch_does_not_stall_behind_a_slow_batch(make_dataset):
    """A slow batch while the other worker races ahead must not block the iterator (it once
    did: the finished later batches filled the prefetch buffer and the slow one could not be
    stored)."""
    root, _ = make_dataset()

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


def test_one_independent_stream_per_seed(make_dataset):
    root, _ = make_dataset()
    ds = data.Dataset(root)
    keys = ("rgb", "state", "spatial_map")
    multi = data.Sampler(ds, keys, batch_size=4, n_obs=1, horizon=3, seeds=(5, 6))
    one = {s: data.Sampler(ds, keys, batch_size=4, n_obs=1, horizon=3, seed=s) for s in (5, 6)}
    b = multi.batch(2)
    assert b["obs"]["spatial_map"].shape == (2, 4, 1, 8, 8, 4)
    assert b["actions"].shape == (2, 4, 3, 9) and b["action_is_pad"].shape == (2, 4, 3)
    for j, s in enumerate((5, 6)):
        ref = one[s].batch(2)
        np.testing.assert_array_equal(b["actions"][j], ref["actions"])
        np.testing.assert_array_equal(b["obs"]["rgb"][j], ref["obs"]["rgb"])
    # The seeds see different data (a shared stream would make these equal).
    assert not np.array_equal(b["actions"][0], b["actions"][1])
    # Resuming at batch 3 gives what an uninterrupted stream gives there.
    it = multi.iterate(start=3)
    np.testing.assert_array_equal(next(it)["actions"], multi.batch(3)["actions"])
    it.close()
    with pytest.raises(ValueError, match="distinct"):
        data.Sampler(ds, keys, batch_size=4, n_obs=1, horizon=3, seeds=(1, 1))


def test_device_sampler_gives_the_host_samplers_batches(make_dataset):
    """The device-resident dataset gathers the stored steps the host sampler reads (the same
    indices), dequantized to the same values, for one seed and a seed axis; its iterator
    resumes at a batch index; a dataset over its byte limit is refused naming the sizes."""
    from s2a2_jax.data.device_sampler import DeviceSampler, choose_sampler, dataset_bytes

    root, _ = make_dataset(lengths=(5, 7, 4))
    ds = data.Dataset(root)
    keys = ("rgb", "spatial_map", "spectrogram", "state")
    for kw in ({"seed": 3}, {"seeds": (5, 6, 7)}):
        host = data.Sampler(ds, keys, batch_size=6, n_obs=2, horizon=4, exec_start=1, **kw)
        dev = DeviceSampler(ds, keys, batch_size=6, n_obs=2, horizon=4, exec_start=1, **kw)
        for i in (0, 3):
            want, got = host.batch(i), dev.batch(i)
            for k in keys:
                assert got["obs"][k].shape == want["obs"][k].shape
                assert got["obs"][k].dtype == np.float32
                np.testing.assert_allclose(
                    got["obs"][k], want["obs"][k], rtol=1e-6, atol=0, err_msg=k
                )
            np.testing.assert_array_equal(got["actions"], want["actions"])
            np.testing.assert_array_equal(got["action_is_pad"], want["action_is_pad"])
        it = dev.iterate(start=3)
        np.testing.assert_array_equal(next(it)["actions"], host.batch(3)["actions"])
    # Stored uint8 frames and maps, float32 ranges, states and actions: 16 steps in all.
    per_step = 2 * 8 * 8 * 3 + 8 * 8 * 4 + 4 * 2 * 4 + 8 * 8 + 2 * 4 + 9 * 4 + 9 * 4
    assert dataset_bytes(ds, keys) == 16 * per_step == dev.nbytes
    with pytest.raises(data.DatasetError, match="do not fit.*--sampler host"):
        DeviceSampler(ds, keys, 2, 1, 2, max_bytes=1000)
    assert choose_sampler("auto", ds, keys) == "host"  # on a CPU backend
    assert choose_sampler("device", ds, keys) == "device"

    class Gpu:  # an accelerator of a given memory
        platform = "gpu"

        def __init__(self, limit):
            self.limit = limit

        def memory_stats(self):
            return {"bytes_limit": self.limit}

    need = dataset_bytes(ds, keys)
    assert choose_sampler("auto", ds, keys, Gpu(2 * need)) == "device"
    assert choose_sampler("auto", ds, keys, Gpu(2 * need - 2)) == "host"
    assert choose_sampler("host", ds, keys) == "host"
    with pytest.raises(ValueError, match="auto, host, device.*'gpu'"):
        choose_sampler("gpu", ds, keys)
