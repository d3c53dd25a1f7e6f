"""Tests of s2a2_jax.trainer: optimizer vs PyTorch, the functional step (only nnx.Param trained),
exact resume, NaN stop with a loadable checkpoint, multi-seed vmap == separate runs, phases,
TensorBoard event files vs tensorboardX's protobuf, checkpoint loading without the run.

A tiny policy (:class:`TinyConfig`, the policy contract of ``policies.base``) keeps every
compile small; test_multidevice.py imports it too.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from policies.base import (
    Buffer,
    OptimizerPreset,
    PolicyConfig,
    compute_norm_stats,
)
from s2a2_jax import trainer as T

# ------------------------------------------------------------------------------------------
# A tiny policy following the contract of policies.base
# ------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class TinyConfig(PolicyConfig):
    """MLP policy on mean RGB + state: Param, BatchNorm (BatchStat), a frozen Buffer, dropout."""

    name: ClassVar[str] = "tiny_mlp"
    hidden: int = 16
    """Hidden width."""
    dropout: float = 0.1
    """Dropout rate (uses the loss key, so seeds and steps matter)."""
    two_phase: bool = False
    """Train in two phases ("head" first: only the head; then "all")."""

    @classmethod
    def presets(cls) -> dict[str, dict[str, Any]]:
        base = dict(
            image_hw=(4, 4),
            map_hw=(4, 4),
            spec_hw=(4, 4),
            n_cams=1,
            horizon=3,
            n_action_steps=1,
            optimizer=OptimizerPreset(
                name="adamw",
                lr=3e-3,
                weight_decay=1e-2,
                schedule="cosine",
                warmup_steps=2,
                train_steps=10,
                grad_clip_norm=1.0,
            ),
        )
        return {"paper": base, "tiny": base, "ci": base}

    @property
    def phases(self):
        return (("head", 2), ("all", 2)) if self.two_phase else ()

    def optimizer_for(self, phase: str):
        return (
            self.optimizer
            if phase == "all"
            else dataclasses.replace(self.optimizer, name="adam", schedule="constant", lr=1e-2)
        )

    def create(self, key: jax.Array) -> TinyPolicy:
        return TinyPolicy(self, key)


class TinyPolicy(nnx.Module):
    def __init__(self, cfg: TinyConfig, key: jax.Array):
        rngs = nnx.Rngs(key)
        self.cfg = cfg
        d_in = 3 * cfg.n_cams + cfg.d_state
        self.body = nnx.Linear(d_in, cfg.hidden, use_bias=False, rngs=rngs)  # BN follows
        self.bn = nnx.BatchNorm(cfg.hidden, momentum=0.9, rngs=rngs)
        self.frozen_scale = Buffer(jnp.linspace(0.5, 1.5, cfg.hidden))
        self.head = nnx.Linear(cfg.hidden, cfg.horizon * cfg.d_action, rngs=rngs)
        # RNG state in the model (typed key + counter in ``rest``): advanced by every loss call.
        self.noise = nnx.Rngs(noise=jax.random.fold_in(key, 7))

    def features(self, obs):
        rgb = obs["rgb"][:, -1].mean(axis=(2, 3)).reshape(obs["rgb"].shape[0], -1)
        return jnp.concatenate([rgb, obs["state"][:, -1]], axis=-1)

    def _forward(self, obs, key, train):
        h = self.body(self.features(obs))
        self.bn.use_running_average = not train
        h = jax.nn.relu(self.bn(h)) * self.frozen_scale[...]
        if train:
            h = h + 1e-3 * jax.random.normal(self.noise.noise(), h.shape)
        if train and self.cfg.dropout > 0:
            keep = jax.random.bernoulli(key, 1.0 - self.cfg.dropout, h.shape)
            h = jnp.where(keep, h / (1.0 - self.cfg.dropout), 0.0)
        return self.head(h).reshape(-1, self.cfg.horizon, self.cfg.d_action)

    def loss(self, batch, key, phase: str = "all"):
        pred = self._forward(batch["obs"], key, train=True)
        err = jnp.abs(pred - batch["actions"]).mean(-1)
        mask = ~batch["action_is_pad"]
        l1 = (err * mask).sum() / jnp.maximum(mask.sum(), 1)
        if phase == "head":
            l1 = l1 + 0.0 * jax.lax.stop_gradient(self.body.kernel[...]).sum()
        return l1, {"l1": l1}

    def trainable(self, phase: str):
        return nnx.All(nnx.Param, nnx.PathContains("head")) if phase == "head" else nnx.Param

    def sample_actions(self, obs, key):
        return self._forward(obs, key, train=False)


def tiny_config(**overrides) -> TinyConfig:
    return TinyConfig.from_preset("tiny", "baseline", **overrides)


def make_batches(cfg, n: int, batch_size: int = 8, seed: int = 0, nan_at: int | None = None):
    """n host numpy batches with a learnable target; batch ``nan_at`` (0-based) holds a NaN."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        b = jax.tree.map(np.asarray, cfg.fake_batch(batch_size, jax.random.key(seed * 1000 + i)))
        b["actions"] = np.tanh(
            b["obs"]["state"][:, -1:, : cfg.d_action] + 0.1 * rng.normal(size=b["actions"].shape)
        ).astype(np.float32)
        if nan_at is not None and i == nan_at:
            b["obs"]["state"] = b["obs"]["state"].copy()
            b["obs"]["state"][0, 0, 0] = np.nan
        out.append(b)
    return out


class Interrupt(Exception):
    pass


class CountingStream:
    """An endless deterministic stream with state_dict / load_state_dict."""

    def __init__(self, batches, stop_at: int | None = None):
        self.batches, self.i, self.stop_at = batches, 0, stop_at

    def __iter__(self):
        return self

    def __next__(self):
        if self.i == self.stop_at:
            raise Interrupt
        b = self.batches[self.i % len(self.batches)]
        self.i += 1
        return b

    def state_dict(self):
        return {"i": self.i}

    def load_state_dict(self, d):
        self.i = int(d["i"])


def to_numpy(x):
    """numpy copy of an array leaf (typed PRNG keys as their raw key data)."""
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.array(x)


def leaves(tree):
    return [to_numpy(x) for x in jax.tree.leaves(tree)]


def assert_trees_close(a, b, atol=1e-6, rtol=1e-6):
    la, lb = leaves(a), leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(x, y, atol=atol, rtol=rtol)


QUIET = dict(progress=False, log_every=2)

# ------------------------------------------------------------------------------------------
# Optimizer and schedules
# ------------------------------------------------------------------------------------------


def _torch_run(name, lr, wd, betas, eps, clip, grads_seq, p0):
    import torch

    p = torch.nn.Parameter(torch.tensor(p0, dtype=torch.float64))
    cls = torch.optim.AdamW if name == "adamw" else torch.optim.Adam
    opt = cls([p], lr=lr, weight_decay=wd, betas=betas, eps=eps)
    for g in grads_seq:
        opt.zero_grad()
        p.grad = torch.tensor(g, dtype=torch.float64)
        torch.nn.utils.clip_grad_norm_([p], clip)
        opt.step()
    return p.detach().numpy()


@pytest.mark.parametrize("name", ["adam", "adamw"])
def test_make_optimizer_matches_torch(name):
    rng = np.random.default_rng(1)
    p0 = rng.normal(size=6)
    grads = [rng.normal(size=6) * s for s in (0.3, 5.0, 0.1, 2.0)]  # some get clipped
    preset = OptimizerPreset(
        name=name,
        lr=0.05,
        weight_decay=0.1,
        betas=(0.9, 0.95),
        eps=1e-8,
        schedule="constant",
        grad_clip_norm=1.0,
    )
    tx = T.make_optimizer(preset)
    p = jnp.asarray(p0, jnp.float32)
    state = tx.init(p)
    for g in grads:
        upd, state = tx.update(jnp.asarray(g, jnp.float32), state, p)
        p = p + upd
    want = _torch_run(name, 0.05, 0.1, (0.9, 0.95), 1e-8, 1.0, grads, p0)
    np.testing.assert_allclose(np.asarray(p), want, rtol=1e-5, atol=1e-6)
    # Adam's L2 and AdamW's decoupled decay really differ on this problem.
    other = _torch_run(
        "adam" if name == "adamw" else "adamw", 0.05, 0.1, (0.9, 0.95), 1e-8, 1.0, grads, p0
    )
    assert np.abs(other - want).max() > 1e-4


def test_schedules_match_reference_formulas():
    lr = 1e-3
    steps = np.arange(0, 120)

    def ref(kind):
        out = []
        for s in steps:
            if kind == "constant":
                out.append(lr)
            elif kind == "warmup":
                out.append(lr * min(s / 10, 1.0))
            elif kind == "cosine":  # diffusers get_cosine_schedule_with_warmup, 100 steps
                if s < 10:
                    out.append(lr * s / 10)
                else:
                    prog = min((s - 10) / 90, 1.0)
                    out.append(lr * 0.5 * (1 + math.cos(math.pi * prog)))
            else:  # openpi CosineDecaySchedule: warmup from lr/(w+1), decay to 1e-4 at 50
                init = lr / 11
                if s < 10:
                    out.append(init + (lr - init) * s / 10)
                else:
                    prog = min((s - 10) / 40, 1.0)
                    out.append(1e-4 + (lr - 1e-4) * 0.5 * (1 + math.cos(math.pi * prog)))
        return np.asarray(out)

    for kind in T.SCHEDULES:
        preset = OptimizerPreset(
            lr=lr, schedule=kind, warmup_steps=10, decay_steps=50, final_lr=1e-4
        )
        got = np.asarray(jax.vmap(T.lr_schedule(preset, total_steps=100))(steps))
        np.testing.assert_allclose(got, ref(kind), rtol=1e-5, atol=1e-9, err_msg=kind)
    # lr_scale multiplies the whole schedule
    scaled = T.lr_schedule(OptimizerPreset(lr=lr), lr_scale=0.5)(3)
    np.testing.assert_allclose(float(scaled), 0.5 * lr, rtol=1e-6)


def test_bad_optimizer_input_raises():
    with pytest.raises(ValueError, match="cosine schedule needs total_steps"):
        T.lr_schedule(OptimizerPreset(schedule="cosine", train_steps=0))
    with pytest.raises(ValueError, match="missing field"):
        T.make_optimizer(object())
    with pytest.raises(ValueError, match="lr_scale"):
        T.lr_schedule(OptimizerPreset(), lr_scale=0.0)


# ------------------------------------------------------------------------------------------
# The functional train step
# ------------------------------------------------------------------------------------------


def test_train_step_trains_params_only_and_updates_batch_stats():
    opt = OptimizerPreset(name="adamw", lr=1e-2, weight_decay=0.1, schedule="constant")
    cfg = tiny_config(optimizer=opt)
    graphdef, state = T.init_state(cfg, jax.random.key(0))
    tx = T.make_optimizer(cfg, total_steps=10)
    opt_state = tx.init(state.params)
    before = jax.tree.map(to_numpy, state)
    step = T.make_train_step(graphdef, tx, cfg=cfg, schedule=T.lr_schedule(cfg, 10))
    batch = make_batches(cfg, 1)[0]
    new, opt_state, metrics = step(state, opt_state, batch, jax.random.key(5))
    flat = dict(nnx.to_flat_state(new.rest))
    old_flat = dict(nnx.to_flat_state(before.rest))
    # frozen Buffer untouched (even with weight decay), running BatchNorm stats moved
    np.testing.assert_array_equal(
        flat[("frozen_scale",)].get_value(), old_flat[("frozen_scale",)].get_value()
    )
    assert not np.allclose(flat[("bn", "mean")].get_value(), old_flat[("bn", "mean")].get_value())
    for a, b in zip(leaves(new.params), leaves(before.params), strict=True):
        assert not np.allclose(a, b)
    assert int(new.step) == 1 and int(new.nonfinite_step) == -1
    assert set(metrics) >= {"loss", "l1", "grad_norm", "lr"}
    assert float(metrics["lr"]) == pytest.approx(1e-2)
    assert np.isfinite(float(metrics["loss"]))


# ------------------------------------------------------------------------------------------
# Resume, NaN stop, checkpoints
# ------------------------------------------------------------------------------------------


def _interrupting(batches, after: int):
    for i, b in enumerate(batches):
        if i == after:
            raise Interrupt
        yield b


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path):
    cfg = tiny_config()
    data = make_batches(cfg, 6)
    kw = dict(seeds=(3,), checkpoint_every=2, **QUIET)
    full = T.Trainer(cfg, run_dir=tmp_path / "full", **kw).fit(list(data), 4)

    # 1) a plain iterator killed while fetching batch 3; resume skips the consumed batches
    run = tmp_path / "killed"
    with pytest.raises(Interrupt):
        T.Trainer(cfg, run_dir=run, **kw).fit(_interrupting(data, 3), 4)
    assert T.load_checkpoint(run).step == 2
    with pytest.raises(ValueError, match="already holds checkpoints"):
        T.Trainer(cfg, run_dir=run, **kw).fit(iter(data), 4)
    resumed = T.Trainer(cfg, run_dir=run, **kw).fit(iter(data), 4, resume=True)
    assert resumed.step == 4
    assert_trees_close(resumed.state, full.state, atol=1e-6)
    assert_trees_close(resumed.opt_state, full.opt_state, atol=1e-6)

    # 2) a stateful stream: its position is stored and restored
    run2 = tmp_path / "stateful"
    with pytest.raises(Interrupt):
        T.Trainer(cfg, run_dir=run2, **kw).fit(CountingStream(data, stop_at=3), 4)
    ck = T.load_checkpoint(run2)
    assert ck.step == 2 and ck.data_position == {"i": 2}
    again = T.Trainer(cfg, run_dir=run2, **kw).fit(CountingStream(data), 4, resume=True)
    assert_trees_close(again.state, full.state, atol=1e-6)

    # 3) a factory ``start_step -> iterator`` (like data.Sampler.iterate) is called at the
    # resume step
    run4, calls = tmp_path / "factory", []

    def factory(start, stop_at=None):
        calls.append(start)
        return _interrupting(data[start:], stop_at) if stop_at else iter(data[start:])

    with pytest.raises(Interrupt):
        T.Trainer(cfg, run_dir=run4, **kw).fit(lambda s: factory(s, stop_at=3), 4)
    again = T.Trainer(cfg, run_dir=run4, **kw).fit(factory, 4, resume=True)
    assert calls == [0, 2]
    assert_trees_close(again.state, full.state, atol=1e-6)

    # metrics history has one line per step logged, none duplicated by the resume
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in lines if r["kind"] == "train"]
    assert steps == sorted(set(steps)) and steps[-1] == 4

    # keep the last k: checkpoint_every=1, keep 2 -> only steps 3, 4 remain
    run3 = tmp_path / "keep"
    T.Trainer(cfg, run_dir=run3, seeds=(3,), checkpoint_every=1, keep_checkpoints=2, **QUIET).fit(
        list(data), 4
    )
    kept = sorted(int(p.name) for p in (run3 / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == [3, 4]
    # overwrite=True replaces the finished run with a fresh one
    fresh = T.Trainer(
        cfg, run_dir=run3, seeds=(3,), checkpoint_every=3, overwrite=True, **QUIET
    ).fit(list(data), 4)
    kept = sorted(int(p.name) for p in (run3 / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == [3, 4] and fresh.checkpoints == [3, 4]
    assert_trees_close(fresh.state, full.state, atol=0)


@pytest.mark.slow
def test_nan_loss_stops_with_step_and_keeps_last_good_checkpoint(tmp_path):
    cfg = tiny_config()
    data = make_batches(cfg, 8, nan_at=4)  # the 5th step sees a NaN
    run = tmp_path / "nan"
    tr = T.Trainer(cfg, run_dir=run, seeds=(0, 1), checkpoint_every=2, log_every=4, progress=False)
    with pytest.raises(T.NonFiniteLossError, match=r"step 5 .*last good checkpoint is step 4"):
        tr.fit(list(data), 8)
    ck = T.load_checkpoint(run)
    assert ck.step == 4
    assert all(np.isfinite(x).all() for x in leaves(ck.model_state))
    # the step-6 checkpoint (due after the NaN) was never written
    steps = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [2, 4]
    # the run resumes from the good checkpoint (and fails at the same step, same data)
    with pytest.raises(T.NonFiniteLossError) as e:
        tr.fit(list(data), 8, resume=True)
    assert e.value.step == 5 and e.value.last_checkpoint == 4


@pytest.mark.slow
def test_load_checkpoint_without_run_objects(tmp_path):
    cfg = tiny_config()
    data = make_batches(cfg, 3)
    stats = compute_norm_stats(
        {
            "rgb": data[0]["obs"]["rgb"],
            "state": data[0]["obs"]["state"],
            "actions": data[0]["actions"],
        }
    )
    cfg = cfg.with_norm_stats(stats)
    extra_stats = {"rgb": {"mean": np.arange(3, dtype=np.float32)}}
    seen = []

    def eval_fn(state, step):
        seen.append(step)
        return {"score": np.asarray([1.0, 2.0]), "tag": "x"}

    res = T.Trainer(
        cfg,
        run_dir=tmp_path,
        seeds=(0, 7),
        checkpoint_every=0,
        norm_stats=extra_stats,
        eval_every=2,
        eval_fn=eval_fn,
        **QUIET,
    ).fit(list(data), 3)
    assert seen == [2, 3]
    ck = T.load_checkpoint(tmp_path, seed_index=1)
    assert ck.step == 3 and ck.seeds == [0, 7] and ck.phase == 0
    assert ck.rng_keys.shape[0] == 2 and ck.rng_keys.dtype == np.uint32
    np.testing.assert_array_equal(ck.norm_stats["rgb"]["mean"], np.arange(3))
    # the config JSON rebuilds the same config, norm stats included
    assert T.config_from_dict(json.loads(json.dumps(ck.config)), cls=TinyConfig) == cfg
    # restore_model gives seed 7's model: same predictions as the live state
    model = T.restore_model(ck, cfg=cfg)
    graphdef, _ = T.init_state(cfg, jax.random.key(0))
    one = T.unstack_seed(res.state, 1)
    live = nnx.merge(graphdef, one.params, one.rest)
    obs = jax.tree.map(jnp.asarray, data[0]["obs"])
    np.testing.assert_allclose(
        model.sample_actions(obs, jax.random.key(0)),
        live.sample_actions(obs, jax.random.key(0)),
        atol=1e-6,
    )
    # the step folder itself and the checkpoints folder are accepted too
    assert T.load_checkpoint(tmp_path / "checkpoints" / "3").step == 3
    evals = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in evals if r["kind"] == "eval"]
    assert [(r["step"], r["seed"], r["score"]) for r in evals] == [
        (2, 0, 1.0),
        (2, 7, 2.0),
        (3, 0, 1.0),
        (3, 7, 2.0),
    ]
    with pytest.raises(FileNotFoundError, match="available steps"):
        T.load_checkpoint(tmp_path, step=99)
    # without explicit statistics, the config's NormStats are stored (as arrays)
    T.Trainer(cfg, run_dir=tmp_path / "b", seeds=(0, 7), **QUIET).fit(list(data), 3)
    stored = T.load_checkpoint(tmp_path / "b").norm_stats
    for key, feats in cfg.norm_stats.to_dict().items():
        for name, values in feats.items():
            np.testing.assert_allclose(stored[key][name], values, rtol=1e-6)


# ------------------------------------------------------------------------------------------
# Multi-seed and phases
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_three_seeds_vmapped_match_separate_runs():
    cfg = tiny_config()
    data = make_batches(cfg, 3)
    together = T.Trainer(cfg, seeds=(0, 1, 2), **QUIET).fit(list(data), 3)
    for i, s in enumerate((0, 1, 2)):
        alone = T.Trainer(cfg, seeds=(s,), **QUIET).fit(list(data), 3)
        assert_trees_close(
            T.unstack_seed(together.state, i), T.unstack_seed(alone.state, 0), atol=2e-6, rtol=2e-5
        )
    # the seeds really differ
    p = leaves(together.state.params)[0]
    assert not np.allclose(p[0], p[1])


@pytest.mark.slow
def test_per_seed_batches_and_phases(tmp_path):
    cfg = tiny_config(two_phase=True)
    tr = T.Trainer(cfg, seeds=(0, 1), batch_per_seed=True, **QUIET)
    assert [p.name for p in tr.phases] == ["head", "all"]
    assert tr.phases[0].optimizer.name == "adam"
    a, b = make_batches(cfg, 4, seed=0), make_batches(cfg, 4, seed=1)
    stacked = [jax.tree.map(lambda x, y: np.stack([x, y]), x, y) for x, y in zip(a, b, strict=True)]
    init = jax.tree.map(to_numpy, tr.init())
    head_only = tr.fit(stacked, 2)  # phase "head" only
    body0 = init.params["body"]["kernel"].get_value()
    np.testing.assert_array_equal(head_only.state.params["body"]["kernel"].get_value(), body0)
    assert not np.allclose(
        head_only.state.params["head"]["kernel"].get_value(),
        init.params["head"]["kernel"].get_value(),
    )
    full = tr.fit(stacked, 4)  # both phases: the body trains in phase "all"
    assert not np.allclose(full.state.params["body"]["kernel"].get_value(), body0)
    # killed at the phase boundary and resumed: the second phase starts exactly as before
    kw = dict(seeds=(0, 1), batch_per_seed=True, checkpoint_every=2, **QUIET)
    with pytest.raises(Interrupt):
        T.Trainer(cfg, run_dir=tmp_path, **kw).fit(_interrupting(stacked, 3), 4)
    ck = T.load_checkpoint(tmp_path)
    assert (ck.step, ck.phase, ck.meta["phase_names"]) == (2, 0, ["head", "all"])
    resumed = T.Trainer(cfg, run_dir=tmp_path, **kw).fit(iter(stacked), 4, resume=True)
    assert_trees_close(resumed.state, full.state, atol=1e-6)
    assert_trees_close(resumed.opt_state, full.opt_state, atol=1e-6)
    with pytest.raises(ValueError, match="leading seed axis"):
        tr.fit(a, 1)


# ------------------------------------------------------------------------------------------
# TensorBoard event files
# ------------------------------------------------------------------------------------------


def test_event_file_parses_with_tensorboard_protobuf(tmp_path):
    event_pb2 = pytest.importorskip("tensorboardX.proto.event_pb2")
    crc = pytest.importorskip("tensorboardX.crc32c")
    w = T.EventWriter(tmp_path)
    w.scalars(3, {"train/loss": 0.25, "train/lr": 1e-4})
    w.scalars(300, {"eval/success": 0.5})
    w.close()
    data = w.path.read_bytes()
    events, pos = [], 0
    while pos < len(data):
        (n,) = np.frombuffer(data[pos : pos + 8], "<u8")
        n = int(n)
        body = data[pos + 12 : pos + 12 + n]
        masked = int(np.frombuffer(data[pos + 12 + n : pos + 16 + n], "<u4")[0])
        c = crc.crc32c(body)
        assert masked == (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF
        ev = event_pb2.Event()
        ev.ParseFromString(body)
        events.append(ev)
        pos += 16 + n
    assert events[0].file_version == "brain.Event:2"
    assert events[1].step == 3 and events[2].step == 300
    vals = {v.tag: v.simple_value for v in events[1].summary.value}
    assert vals == pytest.approx({"train/loss": 0.25, "train/lr": 1e-4})
    assert T.read_events(w.path) == [
        (3, pytest.approx({"train/loss": 0.25, "train/lr": 1e-4})),
        (300, {"eval/success": 0.5}),
    ]
    raw = bytearray(w.path.read_bytes())  # corrupt one byte of the last record
    raw[-6] ^= 0xFF
    w.path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="corrupted"):
        T.read_events(w.path)


def test_trainer_rejects_bad_arguments():
    cfg = tiny_config()
    with pytest.raises(ValueError, match="distinct"):
        T.Trainer(cfg, seeds=(1, 1))
    with pytest.raises(ValueError, match="log_every"):
        T.Trainer(cfg, log_every=0)
    tr = T.Trainer(cfg, devices=jax.devices()[:1], progress=False)
    with pytest.raises(ValueError, match="ran out"):
        tr.fit(iter(make_batches(cfg, 1)), 2)


def test_init_distributed_reads_env(monkeypatch):
    monkeypatch.delenv("JAX_COORDINATOR_ADDRESS", raising=False)
    assert T.init_distributed() is False
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:12345")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES must be an integer"):
        T.init_distributed()


@pytest.mark.parametrize("name", ["act", "diffusion", "vqbet", "pi0"])
def test_policy_configs_round_trip_through_json(name):
    import importlib.util

    import policies

    module = policies.REGISTRY[name].split(":")[0]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not in this checkout")
    stats = compute_norm_stats({"state": np.arange(18.0).reshape(2, 9), "actions": np.ones((3, 9))})
    for preset in policies.presets(name):
        cfg = policies.config(name, preset=preset, condition="wo_spec").with_norm_stats(stats)
        d = json.loads(json.dumps(T.config_to_dict(cfg)))
        assert d["policy"] == name
        assert T.config_from_dict(d) == cfg, (name, preset)
