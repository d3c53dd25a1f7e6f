"""Tests of s2a2_jax.train.optim: the optimizers vs PyTorch, the schedules vs their reference
formulas, bad presets."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from policies.base import OptimizerPreset
from s2a2_jax.train import optim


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
    tx = optim.make_optimizer(preset)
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

    for kind in optim.SCHEDULES:
        preset = OptimizerPreset(
            lr=lr, schedule=kind, warmup_steps=10, decay_steps=50, final_lr=1e-4
        )
        got = np.asarray(jax.vmap(optim.lr_schedule(preset, total_steps=100))(steps))
        np.testing.assert_allclose(got, ref(kind), rtol=1e-5, atol=1e-9, err_msg=kind)
    # lr_scale multiplies the whole schedule
    scaled = optim.lr_schedule(OptimizerPreset(lr=lr), lr_scale=0.5)(3)
    np.testing.assert_allclose(float(scaled), 0.5 * lr, rtol=1e-6)


def test_bad_optimizer_input_raises():
    with pytest.raises(ValueError, match="cosine schedule needs total_steps"):
        optim.lr_schedule(OptimizerPreset(schedule="cosine", train_steps=0))
    with pytest.raises(ValueError, match="missing field"):
        optim.make_optimizer(object())
    with pytest.raises(ValueError, match="lr_scale"):
        optim.lr_schedule(OptimizerPreset(), lr_scale=0.0)
