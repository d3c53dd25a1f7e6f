"""Optimizers as data: a policy's ``OptimizerPreset`` (the paper's hyperparameter table) as an
optax transformation, its learning-rate schedule, and per-phase parameter masking.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from s2a2_jax.vocab import check_choice

SCHEDULES = ("constant", "cosine", "warmup", "cosine_decay")
"""Learning-rate schedules of :func:`lr_schedule`."""
OPTIMIZERS = ("adam", "adamw")
"""Optimizer names of :func:`make_optimizer`."""


def optimizer_preset(cfg: Any) -> Any:
    """The OptimizerPreset of a policy config (``cfg.optimizer``) or a preset itself.

    Raises:
        ValueError: ``cfg`` is neither (names the missing field).
    """
    opt = getattr(cfg, "optimizer", cfg)
    for f in ("name", "lr", "weight_decay", "schedule"):
        if not hasattr(opt, f):
            raise ValueError(
                f"expected a policy config with an `optimizer` preset or an OptimizerPreset, got "
                f"{type(cfg).__name__} (missing field {f!r})"
            )
    return opt


def lr_schedule(cfg: Any, total_steps: int | None = None, lr_scale: float = 1.0) -> optax.Schedule:
    """The learning-rate schedule of a policy's optimizer preset.

    Schedules (``opt.schedule``):

    * ``constant``: ``lr`` throughout (ACT).
    * ``cosine``: linear warm-up from 0 to ``lr`` over ``warmup_steps``, then cosine decay to 0
      at ``total_steps`` (diffusers' ``get_cosine_schedule_with_warmup``, Diffusion Policy).
    * ``warmup``: linear warm-up from 0 to ``lr`` over ``warmup_steps``, then constant (the
      paper's "warmup only", VQ-BeT).
    * ``cosine_decay``: linear warm-up from ``lr / (warmup_steps + 1)`` to ``lr``, cosine decay
      to ``final_lr`` at step ``decay_steps`` (warm-up included), then constant (openpi's
      ``CosineDecaySchedule``, pi0).

    Args:
        cfg: a policy config (uses ``cfg.optimizer``) or an OptimizerPreset.
        total_steps: length of the run for ``cosine`` (default ``opt.train_steps``).
        lr_scale: multiplies every learning rate of the schedule; > 0.

    Returns:
        ``step (int array) -> learning rate (float32)``.

    Raises:
        ValueError: an unknown schedule, ``lr_scale <= 0``, ``cosine`` without a positive run
            length, or ``cosine_decay`` with ``decay_steps <= warmup_steps``.
    """
    opt = optimizer_preset(cfg)
    check_choice("lr schedule", opt.schedule, SCHEDULES)
    if not lr_scale > 0:
        raise ValueError(f"lr_scale must be > 0, got {lr_scale}")
    lr = float(opt.lr) * lr_scale
    warmup = int(getattr(opt, "warmup_steps", 0) or 0)
    if opt.schedule == "constant":
        return optax.constant_schedule(lr)
    if opt.schedule == "warmup":
        if warmup <= 0:
            return optax.constant_schedule(lr)
        return optax.linear_schedule(0.0, lr, warmup)
    if opt.schedule == "cosine":
        total = int(total_steps if total_steps is not None else getattr(opt, "train_steps", 0))
        if total <= 0:
            raise ValueError(f"the cosine schedule needs total_steps > 0, got {total}")
        decay = max(total - warmup, 1)

        def cosine(step):
            step = jnp.asarray(step, jnp.float32)
            warm = lr * step / max(warmup, 1)
            progress = jnp.clip((step - warmup) / decay, 0.0, 1.0)
            cos = lr * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
            return jnp.where(step < warmup, warm, cos)

        return cosine
    decay_steps = int(getattr(opt, "decay_steps", 0) or 0)
    final = float(getattr(opt, "final_lr", 0.0)) * lr_scale
    if decay_steps <= warmup:
        raise ValueError(
            f"cosine_decay needs decay_steps > warmup_steps, got {decay_steps} <= {warmup}"
        )
    return optax.warmup_cosine_decay_schedule(
        init_value=lr / (warmup + 1),
        peak_value=lr,
        warmup_steps=warmup,
        decay_steps=decay_steps,
        end_value=final,
    )


def make_optimizer(
    cfg: Any,
    total_steps: int | None = None,
    *,
    lr_scale: float = 1.0,
    grad_clip_norm: float | None = -1.0,
) -> optax.GradientTransformation:
    """The optax optimizer of a policy's preset (paper's hyperparameter table).

    Order of operations, matching PyTorch's ``clip_grad_norm_`` followed by ``torch.optim``:
    clip the global gradient norm, then

    * ``adamw``: Adam moments, plus decoupled weight decay ``lr * wd * p`` (torch ``AdamW``);
    * ``adam``: L2 term ``wd * p`` added to the gradient *before* the Adam moments (torch
      ``Adam(weight_decay=wd)``, which LeRobot's Diffusion Policy and VQ-BeT use).

    Weight decay applies to every parameter (LeRobot does not exclude norms or biases).

    Args:
        cfg: a policy config (its ``optimizer`` field) or an OptimizerPreset.
        total_steps: run length for the ``cosine`` schedule (default the preset's train_steps).
        lr_scale: multiplier on every learning rate.
        grad_clip_norm: global-norm clip; ``-1`` (default) takes the preset's
            ``grad_clip_norm``; ``None`` or ``0`` disables clipping.

    Returns:
        An ``optax.GradientTransformation``.

    Raises:
        ValueError: an unknown optimizer name, or a bad schedule (see :func:`lr_schedule`).
    """
    opt = optimizer_preset(cfg)
    check_choice("optimizer", opt.name, OPTIMIZERS)
    if grad_clip_norm is not None and grad_clip_norm < 0:
        grad_clip_norm = getattr(opt, "grad_clip_norm", None)
    b1, b2 = (float(b) for b in getattr(opt, "betas", (0.9, 0.999)))
    eps = float(getattr(opt, "eps", 1e-8))
    wd = float(opt.weight_decay)
    schedule = lr_schedule(opt, total_steps, lr_scale)
    parts = []
    if grad_clip_norm:
        parts.append(optax.clip_by_global_norm(float(grad_clip_norm)))
    if opt.name == "adam" and wd:
        parts.append(optax.add_decayed_weights(wd))
    parts.append(optax.scale_by_adam(b1=b1, b2=b2, eps=eps))
    if opt.name == "adamw" and wd:
        parts.append(optax.add_decayed_weights(wd))
    parts.append(optax.scale_by_learning_rate(schedule))
    return optax.chain(*parts)


def param_mask(params: Any, trainable: Any) -> Any:
    """A pytree of bools shaped like ``nnx.to_pure_dict(params)``: True where the NNX filter
    ``trainable`` selects the parameter."""
    pred = nnx.filterlib.to_predicate(trainable)
    flat = nnx.to_flat_state(params)
    mask = {path: bool(pred(path, var)) for path, var in flat}
    return jax.tree_util.tree_map_with_path(
        lambda kp, _: mask[tuple(getattr(k, "key", getattr(k, "idx", k)) for k in kp)],
        nnx.to_pure_dict(params),
    )


def masked_optimizer(
    tx: optax.GradientTransformation, params: Any, trainable: Any
) -> optax.GradientTransformation:
    """``tx`` on the parameters the NNX filter ``trainable`` selects; zero updates (and no
    optimizer state, so no weight decay either) elsewhere. ``trainable=None``: ``tx`` itself.

    Args:
        tx: the optimizer of the selected parameters.
        params: the ``nnx.State`` of parameters (abstract shapes suffice).
        trainable: an NNX filter, or None for all parameters.
    """
    if trainable is None:
        return tx
    labels = jax.tree.map(lambda m: "train" if m else "frozen", param_mask(params, trainable))
    template = jax.tree.map(lambda x: x, params)
    nnx.replace_by_pure_dict(template, labels)
    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, template)
