"""Adversarial training and checkpoint cases: diverging parameters under a finite loss, damaged
checkpoints of every item, all checkpoints damaged (tiny policy: each run compiles in seconds).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from tiny_policy import QUIET, assert_trees_close, leaves, make_batches, tiny_config

from s2a2_jax.train.checkpoint import CheckpointDamagedError, load_checkpoint
from s2a2_jax.train.step import NonFiniteLossError
from s2a2_jax.train.trainer import Trainer


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A 4-step tiny run with checkpoints at 2 and 4, its batches and final state."""
    cfg = tiny_config()
    data = make_batches(cfg, 6)
    run = tmp_path_factory.mktemp("run")
    kw = dict(seeds=(3,), checkpoint_every=2, **QUIET)
    full = Trainer(cfg, run_dir=run, **kw).fit(list(data), 4)
    return cfg, data, run, kw, full


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _damage(step_dir, how: str):
    """Damages one checkpoint step folder in place."""
    files = sorted(p for p in (step_dir / "model").rglob("*") if p.is_file())
    if how == "garbage":  # every file of the model item overwritten with noise
        for p in files:
            p.write_bytes(np.random.default_rng(0).bytes(max(16, p.stat().st_size)))
    elif how == "truncated":
        for p in files:
            p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])
    elif how == "meta":
        for p in (step_dir / "meta").rglob("*"):
            if p.is_file():
                p.write_text("{not json")
    elif how == "missing":
        import shutil

        shutil.rmtree(step_dir / "model")


def test_parameters_overflowing_under_a_finite_loss_stop_before_any_checkpoint(tmp_path):
    # lr x 1e42 is inf in float32: step 1's loss and gradient are finite, its update is not.
    base = tiny_config()
    opt = dataclasses.replace(base.optimizer, schedule="constant", warmup_steps=0)
    cfg = tiny_config(optimizer=opt)
    tr = Trainer(
        cfg, run_dir=tmp_path / "r", seeds=(0,), checkpoint_every=1, lr_scale=1e42, **QUIET
    )
    with pytest.raises(NonFiniteLossError, match="step 1 .*no checkpoint was written") as e:
        tr.fit(list(make_batches(cfg, 4)), 4)
    assert e.value.step == 1 and e.value.last_checkpoint is None
    steps = [p.name for p in (tmp_path / "r" / "checkpoints").iterdir() if p.name.isdigit()]
    assert steps == []  # no checkpoint of non-finite parameters was written


@pytest.mark.parametrize("how", ["garbage", "truncated", "meta", "missing"])
def test_damaged_latest_checkpoint_falls_back_with_a_warning(trained, tmp_path, how):
    cfg, data, run, kw, full = trained
    run = _copy(run, tmp_path / "run")
    _damage(run / "checkpoints" / "4", how)
    with pytest.warns(UserWarning, match=r"checkpoints/4 is damaged"):
        ck = load_checkpoint(run)
    assert ck.step == 2 and all(np.isfinite(x).all() for x in leaves(ck.model_state))
    if how != "garbage":
        return
    # training resumes from step 2, reproduces the uninterrupted run, keeps the damaged folder
    with pytest.warns(UserWarning, match=r"checkpoints/4 is damaged"):
        again = Trainer(cfg, run_dir=run, **kw).fit(list(data), 4, resume=True)
    assert again.step == 4
    assert_trees_close(again.state, full.state, atol=1e-6)
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert "damaged-4" in names and "4" in names
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new step 4 is intact: no warning
        assert load_checkpoint(run).step == 4


def test_all_checkpoints_damaged_is_one_clear_error(trained, tmp_path):
    cfg, data, run, kw, _ = trained
    run = _copy(run, tmp_path / "run")
    for s in ("2", "4"):
        _damage(run / "checkpoints" / s, "garbage")
    with pytest.warns(UserWarning), pytest.raises(CheckpointDamagedError) as e:
        load_checkpoint(run)
    msg = str(e.value)
    assert "no intact checkpoint" in msg and "step 4:" in msg and "step 2:" in msg
    assert len(msg) < 2000
    with pytest.warns(UserWarning), pytest.raises(CheckpointDamagedError):
        Trainer(cfg, run_dir=run, **kw).fit(list(data), 4, resume=True)
