"""Data parallelism: training on 4 (forced host) CPU devices matches 1 device.

The subprocess sets ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` before importing JAX,
trains the tiny policy of train/tiny_policy.py with the same seeds and batches on 1 device and
on the 4-device mesh (batch sharded along "data", parameters replicated) and on the same mesh with
parameters and optimizer state sharded (FSDP-style), and writes the final states; the replicated
checkpoint also restores into the sharded layout, and this process reloads it on its single
device.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

SCRIPT = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {here!r})
    import jax
    import numpy as np
    from tiny_policy import make_batches, tiny_config, leaves
    from s2a2_jax import train as T

    devices = jax.devices()
    assert len(devices) == 4, devices
    cfg = tiny_config()
    data = make_batches(cfg, 3, batch_size=8)
    kw = dict(seeds=(0, 1), progress=False, log_every=1)
    one = T.Trainer(cfg, devices=devices[:1], **kw).fit(list(data), 3)
    tr4 = T.Trainer(cfg, devices=devices, run_dir={run!r}, checkpoint_every=0, **kw)
    four = tr4.fit(list(data), 3)
    for x in jax.tree.leaves(four.state):
        assert x.sharding.is_fully_replicated and len(x.sharding.device_set) == 4
    b = tr4.device_batch(data[0])
    shard = b["actions"].addressable_shards[0].data.shape
    assert shard[0] == 2 and len(b["actions"].sharding.device_set) == 4, shard
    # FSDP-style: the same run with parameters and optimizer state split over the 4 devices
    # (threshold lowered so the tiny policy's weight matrices qualify)
    T.mesh.FSDP_MIN_ELEMENTS = 64
    fsdp = T.Trainer(cfg, devices=devices, shard_params=True, **kw).fit(list(data), 3)
    split = [
        x for x in jax.tree.leaves((fsdp.state.params, fsdp.opt_state))
        if not x.sharding.is_fully_replicated
    ]
    assert split, "no array was sharded"
    for x in split:
        s = x.addressable_shards[0].data.shape
        assert np.prod(s) * 4 == np.prod(x.shape), (x.shape, s)
    state_bytes = lambda r: sum(
        x.addressable_shards[0].data.nbytes for x in jax.tree.leaves((r.state.params, r.opt_state))
    )
    print("bytes_per_device", state_bytes(four), state_bytes(fsdp))
    # the layout computed from shapes alone predicts what the devices hold
    lay = T.Trainer(cfg, devices=devices, shard_params=True, **kw).layout(3)
    predicted = T.mesh.bytes_per_device(
        (lay["state"].params, lay["opt_state"]), (lay["state_sharding"].params, lay["opt_sharding"])
    )
    assert predicted == state_bytes(fsdp), (predicted, state_bytes(fsdp))
    # the replicated 4-device checkpoint restores sharded (resume at its last step)
    back = T.Trainer(
        cfg, devices=devices, run_dir={run!r}, shard_params=True, checkpoint_every=0, **kw
    ).fit(list(data), 3, resume=True)
    assert any(not x.sharding.is_fully_replicated for x in jax.tree.leaves(back.state.params))
    for a, b in zip(leaves(back.state.params), leaves(four.state.params), strict=True):
        np.testing.assert_array_equal(a, b)
    np.savez(
        {out!r}, *leaves(one.state.params), *leaves(four.state.params),
        *leaves(fsdp.state.params),
    )
    np.save({out_loss!r}, np.stack([one.metrics["loss"], four.metrics["loss"]]))
    print("n_params_leaves", len(leaves(one.state.params)))
    """
)


@pytest.mark.slow
def test_four_devices_match_one(tmp_path):
    out, out_loss, run = tmp_path / "params.npz", tmp_path / "loss.npy", tmp_path / "run"
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    code = SCRIPT.format(
        here=str(HERE / "train"), run=str(run), out=str(out), out_loss=str(out_loss)
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    n = int(proc.stdout.split("n_params_leaves")[1].split()[0])
    arrays = np.load(out)
    one = [arrays[f"arr_{i}"] for i in range(n)]
    four = [arrays[f"arr_{i + n}"] for i in range(n)]
    fsdp = [arrays[f"arr_{i + 2 * n}"] for i in range(n)]
    for a, b, c in zip(one, four, fsdp, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a, c, rtol=1e-5, atol=1e-6)
    # sharded state: each device holds less than the replicated copy
    full, sharded = (int(v) for v in proc.stdout.split("bytes_per_device")[1].split()[:2])
    assert sharded < 0.5 * full, (full, sharded)
    # the two seeds trained differently (the comparison is not trivially equal)
    assert not np.allclose(one[0][0], one[0][1])
    losses = np.load(out_loss)
    np.testing.assert_allclose(losses[0], losses[1], rtol=1e-5)

    # the 4-device checkpoint loads on this process's single device
    from s2a2_jax import train as T

    ck = T.load_checkpoint(run)
    assert ck.step == 3 and ck.seeds == [0, 1]
    import jax

    got = [np.asarray(x) for x in jax.tree.leaves(ck.model_state["params"])]
    for a, b in zip(got, four, strict=True):
        np.testing.assert_array_equal(a, b)
