"""Tests of s2a2_jax.train.trainer: exact resume (plain, stateful and factory streams), NaN stop
with a loadable checkpoint, multi-seed vmap == separate runs, per-seed batches and phases, bad
arguments."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from tiny_policy import (
    QUIET,
    CountingStream,
    Interrupt,
    assert_trees_close,
    interrupting,
    leaves,
    make_batches,
    tiny_config,
    to_numpy,
)

from s2a2_jax.train.checkpoint import load_checkpoint
from s2a2_jax.train.step import NonFiniteLossError, unstack_seed
from s2a2_jax.train.trainer import Trainer


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path):
    cfg = tiny_config()
    data = make_batches(cfg, 6)
    kw = dict(seeds=(3,), checkpoint_every=2, **QUIET)
    full = Trainer(cfg, run_dir=tmp_path / "full", **kw).fit(list(data), 4)

    # 1) a plain iterator killed while fetching batch 3; resume skips the consumed batches
    run = tmp_path / "killed"
    with pytest.raises(Interrupt):
        Trainer(cfg, run_dir=run, **kw).fit(interrupting(data, 3), 4)
    assert load_checkpoint(run).step == 2
    with pytest.raises(ValueError, match="already holds checkpoints"):
        Trainer(cfg, run_dir=run, **kw).fit(iter(data), 4)
    resumed = Trainer(cfg, run_dir=run, **kw).fit(iter(data), 4, resume=True)
    assert resumed.step == 4
    assert_trees_close(resumed.state, full.state, atol=1e-6)
    assert_trees_close(resumed.opt_state, full.opt_state, atol=1e-6)

    # 2) a stateful stream: its position is stored and restored
    run2 = tmp_path / "stateful"
    with pytest.raises(Interrupt):
        Trainer(cfg, run_dir=run2, **kw).fit(CountingStream(data, stop_at=3), 4)
    ck = load_checkpoint(run2)
    assert ck.step == 2 and ck.data_position == {"i": 2}
    again = Trainer(cfg, run_dir=run2, **kw).fit(CountingStream(data), 4, resume=True)
    assert_trees_close(again.state, full.state, atol=1e-6)

    # 3) a factory ``start_step -> iterator`` (like data.Sampler.iterate) is called at the
    # resume step
    run4, calls = tmp_path / "factory", []

    def factory(start, stop_at=None):
        calls.append(start)
        return interrupting(data[start:], stop_at) if stop_at else iter(data[start:])

    with pytest.raises(Interrupt):
        Trainer(cfg, run_dir=run4, **kw).fit(lambda s: factory(s, stop_at=3), 4)
    again = Trainer(cfg, run_dir=run4, **kw).fit(factory, 4, resume=True)
    assert calls == [0, 2]
    assert_trees_close(again.state, full.state, atol=1e-6)

    # metrics history has one line per step logged, none duplicated by the resume
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in lines if r["kind"] == "train"]
    assert steps == sorted(set(steps)) and steps[-1] == 4

    # keep the last k: checkpoint_every=1, keep 2 -> only steps 3, 4 remain
    run3 = tmp_path / "keep"
    Trainer(cfg, run_dir=run3, seeds=(3,), checkpoint_every=1, keep_checkpoints=2, **QUIET).fit(
        list(data), 4
    )
    kept = sorted(int(p.name) for p in (run3 / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == [3, 4]
    # overwrite=True replaces the finished run with a fresh one
    fresh = Trainer(cfg, run_dir=run3, seeds=(3,), checkpoint_every=3, overwrite=True, **QUIET).fit(
        list(data), 4
    )
    kept = sorted(int(p.name) for p in (run3 / "checkpoints").iterdir() if p.name.isdigit())
    assert kept == [3, 4] and fresh.checkpoints == [3, 4]
    assert_trees_close(fresh.state, full.state, atol=0)


@pytest.mark.slow
def test_nan_loss_stops_with_step_and_keeps_last_good_checkpoint(tmp_path):
    cfg = tiny_config()
    data = make_batches(cfg, 8, nan_at=4)  # the 5th step sees a NaN
    run = tmp_path / "nan"
    tr = Trainer(cfg, run_dir=run, seeds=(0, 1), checkpoint_every=2, log_every=4, progress=False)
    with pytest.raises(NonFiniteLossError, match=r"step 5 .*last good checkpoint is step 4"):
        tr.fit(list(data), 8)
    ck = load_checkpoint(run)
    assert ck.step == 4
    assert all(np.isfinite(x).all() for x in leaves(ck.model_state))
    # the step-6 checkpoint (due after the NaN) was never written
    steps = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [2, 4]
    # the run resumes from the good checkpoint (and fails at the same step, same data)
    with pytest.raises(NonFiniteLossError) as e:
        tr.fit(list(data), 8, resume=True)
    assert e.value.step == 5 and e.value.last_checkpoint == 4


@pytest.mark.slow
def test_three_seeds_vmapped_match_separate_runs():
    cfg = tiny_config()
    data = make_batches(cfg, 3)
    together = Trainer(cfg, seeds=(0, 1, 2), **QUIET).fit(list(data), 3)
    for i, s in enumerate((0, 1, 2)):
        alone = Trainer(cfg, seeds=(s,), **QUIET).fit(list(data), 3)
        assert_trees_close(
            unstack_seed(together.state, i), unstack_seed(alone.state, 0), atol=2e-6, rtol=2e-5
        )
    # the seeds really differ
    p = leaves(together.state.params)[0]
    assert not np.allclose(p[0], p[1])


@pytest.mark.slow
def test_per_seed_batches_and_phases(tmp_path):
    cfg = tiny_config(two_phase=True)
    tr = Trainer(cfg, seeds=(0, 1), batch_per_seed=True, **QUIET)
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
        Trainer(cfg, run_dir=tmp_path, **kw).fit(interrupting(stacked, 3), 4)
    ck = load_checkpoint(tmp_path)
    assert (ck.step, ck.phase, ck.meta["phase_names"]) == (2, 0, ["head", "all"])
    resumed = Trainer(cfg, run_dir=tmp_path, **kw).fit(iter(stacked), 4, resume=True)
    assert_trees_close(resumed.state, full.state, atol=1e-6)
    assert_trees_close(resumed.opt_state, full.opt_state, atol=1e-6)
    with pytest.raises(ValueError, match="leading seed axis"):
        tr.fit(a, 1)


def test_trainer_rejects_bad_arguments():
    cfg = tiny_config()
    with pytest.raises(ValueError, match="distinct"):
        Trainer(cfg, seeds=(1, 1))
    with pytest.raises(ValueError, match="log_every"):
        Trainer(cfg, log_every=0)
    tr = Trainer(cfg, devices=jax.devices()[:1], progress=False)
    with pytest.raises(ValueError, match="ran out"):
        tr.fit(iter(make_batches(cfg, 1)), 2)


def test_flat_optimizer_makes_the_same_updates_and_resumes_only_as_saved(tmp_path):
    """The optimizer on one flattened vector (both phases, the first masked to the head)
    trains the same parameters as the per-array one; a checkpoint of one form does not resume
    under the other."""
    cfg = tiny_config(two_phase=True)
    data = make_batches(cfg, 4)
    tree = Trainer(cfg, seeds=(0, 1), **QUIET).fit(data, 4)
    kw = dict(seeds=(0, 1), flat_optimizer=True, checkpoint_every=2, **QUIET)
    flat = Trainer(cfg, run_dir=tmp_path, **kw).fit(data, 4)
    assert_trees_close(flat.state.params, tree.state.params, atol=1e-6)
    # the flat state is one vector per Adam moment, not one array per parameter
    assert len(leaves(flat.opt_state)) < len(leaves(tree.opt_state))
    assert load_checkpoint(tmp_path).meta["flat_optimizer"] is True
    with pytest.raises(ValueError, match=r"one flattened vector \(flat_optimizer=True\); this"):
        Trainer(cfg, run_dir=tmp_path, seeds=(0, 1), **QUIET).fit(data, 6, resume=True)
    resumed = Trainer(cfg, run_dir=tmp_path, **kw).fit(data * 2, 6, resume=True)
    assert resumed.step == 6


@pytest.mark.filterwarnings("ignore:resuming a run planned")
def test_seed_batching_forms_train_the_same_parameters_and_resume_across(tmp_path):
    """Seeds stepped one after another (``map``) train what the vmapped step trains (per-seed
    batches, both phases); a checkpoint of one form resumes under another (the default,
    ``matmul``)."""
    cfg = tiny_config(two_phase=True)
    data = [jax.tree.map(lambda x: np.stack([x, x[::-1]]), b) for b in make_batches(cfg, 4)]
    kw = dict(seeds=(0, 1), batch_per_seed=True, **QUIET)
    vm = Trainer(cfg, seed_batching="vmap", **kw).fit(data, 4)
    mapped = Trainer(cfg, run_dir=tmp_path, seed_batching="map", checkpoint_every=2, **kw)
    mapped = mapped.fit(data[:2], 2)
    default = Trainer(cfg, run_dir=tmp_path, **kw)
    assert default.seed_batching == "matmul"
    resumed = default.fit(data, 4, resume=True)
    assert resumed.step == 4
    assert_trees_close(resumed.state.params, vm.state.params, atol=1e-6)
    with pytest.raises(ValueError, match="unknown seed_batching 'scan'"):
        Trainer(cfg, seed_batching="scan")
