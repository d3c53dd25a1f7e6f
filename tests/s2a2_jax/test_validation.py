"""Held-out validation: the episode split, the jitted validation loss and open-loop action error
(world units, every seed), their rows in metrics.jsonl and TensorBoard, and loss.png's panels."""

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from s2a2_jax import data, report
from s2a2_jax.data import split as split_lib
from s2a2_jax.train import Trainer
from s2a2_jax.train.step import preprocess_batch
from s2a2_jax.train.validation import Validator

sys.path.insert(0, str(Path(__file__).parent / "train"))
from tiny_policy import tiny_config  # noqa: E402

#: A fixed map from state to action the policies can learn (and generalize to held-out data).
_W = np.random.default_rng(7).normal(size=(9, 9)).astype(np.float32) / 3.0


def _write_dataset(root, lengths, *, size=4, cams=1, noise=0.3, marker=True, task="li", seed=0):
    """A dataset with actions ``tanh(state @ W) * scale + noise`` (learnable up to the noise);
    with ``marker``, the episode at position p has ``state[:, 0] == 100 + p``."""
    rng = np.random.default_rng(seed)
    records = []
    for p, t in enumerate(lengths):
        # Smooth in time, so a whole action chunk follows from the observed state.
        phase = (
            rng.uniform(0, 2 * np.pi, size=9)
            + rng.uniform(0.05, 0.2, size=9) * np.arange(t)[:, None]
        )
        state = (rng.normal(size=9) + np.sin(phase)).astype(np.float32)
        feat = state.copy()
        if marker:
            state[:, 0] = 100 + p
            feat[:, 0] = 0.0
        action = np.tanh(feat @ _W) + noise * rng.normal(size=(t, 9))
        # Joints in radians, fingers in metres: the fingers' scale is 100 times smaller.
        action = (action * np.r_[np.ones(7), 0.01 * np.ones(2)]).astype(np.float32)
        data.write_episode(
            root,
            p,
            {
                "state": state,
                "action": action,
                "source_pos": rng.normal(size=(t, 3)).astype(np.float32),
                "source_active": rng.random(t) > 0.5,
                "rgb": rng.integers(0, 256, size=(t, cams, size, size, 3), dtype=np.uint8),
                "spatial_map": (3e-3 * rng.random((t, size, size, 4))).astype(np.float32),
                "spectrogram": rng.random((t, size, size)).astype(np.float32),
            },
        )
        records.append({"index": p, "length": t, "seed": p, "success": True})
    meta = {
        "format": data.FORMAT,
        "version": data.VERSION,
        "task": task,
        "image_size": size,
        "episodes": records,
        "n_failed": 0,
        "complete": True,
    }
    data.atomic_json(root / "dataset.json", meta)
    data.save_stats(root, data.compute_stats(root, records))
    return data.Dataset(root)


def _markers(batch) -> set:
    return set(np.unique(batch["obs"]["state"][..., 0]).astype(int) - 100)


def test_split_deterministic_and_held_out_never_trained_on(tmp_path):
    ds = _write_dataset(tmp_path / "ds", [6, 7, 8, 9, 6, 7])
    split = split_lib.holdout(ds, 2, seed=3)
    again = split_lib.holdout(ds, 2, seed=3)
    assert split.val_positions.tolist() == again.val_positions.tolist()
    assert len(split.val) == 2 and len(split.train) == 4
    assert sorted(split.train_positions.tolist() + split.val_positions.tolist()) == list(range(6))
    assert len({tuple(split_lib.holdout(ds, 2, s).val_positions) for s in range(8)}) > 1
    rec = split.record()
    assert rec["val_episode_indices"] == split.val_positions.tolist()
    # Every training batch comes from training episodes only (and covers all of them).
    sampler = data.Sampler(split.train, ("rgb", "state"), 8, 2, 3, seed=0)
    seen = set()
    for i in range(60):
        seen |= _markers(sampler.batch(i))
    assert seen == set(split.train_positions.tolist())
    # The validation set is the held-out episodes, in the training windows' layout.
    val = split_lib.validation_batches(split.val, ("rgb", "state"), 8, 2, 3)
    assert _markers(val) <= set(split.val_positions.tolist())
    v = -(-split_lib.VAL_WINDOWS // 8)
    assert val["obs"]["state"].shape == (v, 8, 2, 9) and val["actions"].shape == (v, 8, 3, 9)
    assert val["obs"]["rgb"].shape == (v, 8, 2, 1, 4, 4, 3)
    # Too few demonstrations: none held out; too many asked: an error naming the range.
    small = _write_dataset(tmp_path / "small", [5, 5, 5])
    assert split_lib.holdout(small, 1, 0).val is None
    with pytest.raises(ValueError, match="0 to 5"):
        split_lib.holdout(ds, 6, 0)


def _tiny(ds, **kw):
    return tiny_config(dropout=0.0, **kw).with_norm_stats(ds.stats)


def test_action_error_is_per_dimension_in_world_units(tmp_path):
    ds = _write_dataset(tmp_path / "ds", [6, 7, 8, 9])
    split = split_lib.holdout(ds, 1, seed=0)
    cfg = _tiny(ds)
    val = split_lib.validation_batches(split.val, cfg.obs_keys, 4, 1, cfg.horizon, n_windows=8)
    names = [f"j{i}" for i in range(9)]
    validator = Validator(cfg, val, dim_names=names)
    tr = Trainer(cfg, seeds=(0,), progress=False, tensorboard=False)
    state = tr.init()
    validator(state, 0, "train")
    ((step, res),) = validator.flush()
    assert step == 0 and res["action_mae"].shape == (1, cfg.d_action) and res["loss"].shape == (1,)
    # Manually: unnormalized prediction against the stored actions, padding excluded.
    from policies.base import unnormalize_actions

    model = tr.model(state, 0)
    abs_sum, count = np.zeros(9), 0.0
    for i in range(val["actions"].shape[0]):
        batch = jax.tree.map(lambda x, i=i: x[i], val)
        nb = preprocess_batch(cfg, batch, True)
        pred = np.asarray(unnormalize_actions(cfg, model.sample_actions(nb["obs"], None)))
        keep = ~batch["action_is_pad"]
        abs_sum += (np.abs(pred - batch["actions"]) * keep[..., None]).sum((0, 1))
        count += keep.sum()
    np.testing.assert_allclose(res["action_mae"][0], abs_sum / count, rtol=1e-4, atol=1e-7)
    # World units: the fingers' errors carry their 100x smaller scale.
    assert res["action_mae"][0, 7:].max() < 0.1 * res["action_mae"][0, :7].min()
    with pytest.raises(ValueError, match="2 names for 9"):
        Validator(cfg, val, dim_names=["a", "b"])


def test_val_loss_falls_and_stays_above_train_loss_for_every_seed(tmp_path):
    ds = _write_dataset(tmp_path / "ds", [40] * 8, noise=0.2, marker=False)
    split = split_lib.holdout(ds, 2, seed=0)
    cfg = _tiny(ds, hidden=64)
    sampler = data.Sampler(split.train, cfg.obs_keys, 8, 1, cfg.horizon, seed=0, workers=1)
    val = split_lib.validation_batches(split.val, cfg.obs_keys, 32, 1, cfg.horizon)
    out = tmp_path / "run"
    tr = Trainer(
        cfg,
        seeds=(0, 1),
        run_dir=out,
        log_every=50,
        progress=False,
        validator=Validator(cfg, val, every=50),
    )
    tr.fit(sampler.iterate, 300)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    val_rows = [r for r in rows if r["kind"] == "val"]
    # Validated before the first step (the untrained policy) and every 50 steps.
    assert sorted({r["step"] for r in val_rows}) == list(range(0, 301, 50))
    assert {r["seed"] for r in val_rows} == {0, 1}
    assert all(len([k for k in r if k.startswith("action_mae_dim")]) == 9 for r in val_rows)
    for seed in (0, 1):
        vl = [r["loss"] for r in val_rows if r["seed"] == seed]
        tl = [r["loss"] for r in rows if r["kind"] == "train" and r["seed"] == seed]
        assert vl[-1] < 0.8 * vl[0], vl
        assert vl[-1] > tl[-1], (vl, tl)
        mae = [r["action_mae_normalized"] for r in val_rows if r["seed"] == seed]
        assert mae[-1] < 0.8 * mae[0], mae
    # The TensorBoard runs hold the val scalars and the per-dimension histogram.
    assert list((out / "tb" / "seed_1").glob("events.out.tfevents*"))
    fig = report.loss_figure(report.read_metrics(out))
    assert len(fig.axes) == 2
    assert report.plot_run(out) == [out / "loss.png"]


def test_device_sampler_trains_the_host_samplers_run(tmp_path):
    """Two seeds trained from batches gathered on the device end where the host sampler's run
    ends (the same batches through the Trainer, device arrays passed through as they are)."""
    from s2a2_jax.data.device_sampler import DeviceSampler

    ds = _write_dataset(tmp_path / "ds", [12] * 4, noise=0.2, marker=False)
    cfg = _tiny(ds)
    kw = dict(seeds=(0, 1))
    host = data.Sampler(ds, cfg.obs_keys, 4, 1, cfg.horizon, workers=1, **kw)
    dev = DeviceSampler(ds, cfg.obs_keys, 4, 1, cfg.horizon, **kw)
    ends = []
    for sampler in (host, dev):
        tr = Trainer(cfg, seeds=(0, 1), progress=False, tensorboard=False, batch_per_seed=True)
        ends.append(tr.fit(sampler.iterate, 12).state.params)
    init = Trainer(cfg, seeds=(0, 1), progress=False, tensorboard=False).init().params

    def gap(a, b):
        return max(
            float(np.abs(np.asarray(x) - np.asarray(y)).max())
            for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
        )

    assert gap(*ends) < 1e-5
    assert gap(init, ends[1]) > 1e-3  # it trained


def test_stage_train_holds_out_and_logs_val(tmp_path, monkeypatch):
    """The run path (``--val-episodes``, ``--val-every``, split.json, named action dimensions,
    loss.png) on the ci preset, with the tiny policy in place of ACT to keep it cheap."""
    from s2a2_jax import config, holdout, run

    tiny = tiny_config(image_hw=(16, 16))
    with_stats = lambda self, stats=None: tiny if stats is None else tiny.with_norm_stats(stats)
    monkeypatch.setattr(config.RunConfig, "policy_config", with_stats)
    cfg = config.preset(
        "ci",
        task="li",
        steps=10,
        image_size=16,
        val_every=5,
        sampler="device",  # the run path of the device-resident dataset (auto: host on a CPU)
        data_dir=str(tmp_path / "data"),
        out_dir=str(tmp_path / "runs"),
    )
    assert cfg.val_episodes == 1
    _write_dataset(data.dataset_dir(cfg.data_dir, "li", 16), [20] * 4, size=16)
    result = run.stage_train(cfg)
    assert result.step == 10
    out = tmp_path / "runs" / cfg.name
    split = json.loads((out / "split.json").read_text())
    assert len(split["val_positions"]) == 1 and len(split["train_positions"]) == 3
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    val_rows = [r for r in rows if r["kind"] == "val"]
    assert [r["step"] for r in val_rows] == [0, 5, 10]
    keys = [k for k in val_rows[0] if k.startswith("action_mae_") and k != "action_mae_normalized"]
    assert keys == [f"action_mae_{n}" for n in holdout.action_dim_names()]
    assert keys[0] == "action_mae_joint1_rad" and keys[-1] == "action_mae_finger_right_m"
    assert np.isfinite(val_rows[-1]["loss"]) and (out / "loss.png").is_file()
    assert len(report.loss_figure(report.read_metrics(out)).axes) == 2
    # --val-episodes 0 turns it off; the paper preset holds out 10% of the demonstrations.
    assert config.preset("paper").val_episodes == 10
    assert config.preset("paper", episodes=40).val_episodes == 4
    with pytest.raises(ValueError, match="--val-episodes must be >= 0"):
        config.RunConfig(val_episodes=-1)
