"""Optimizer settings as data: one :class:`OptimizerPreset` per policy from the paper's
training-hyperparameter table. The trainer turns them into optax transformations; the policies
themselves never read them.
"""

from __future__ import annotations

import dataclasses

from s2a2_jax.vocab import check_choice

OPTIMIZERS = ("adam", "adamw")
SCHEDULES = ("constant", "cosine", "warmup", "cosine_decay")
PRECISIONS = ("fp32", "bf16_mixed")


@dataclasses.dataclass(frozen=True, kw_only=True)
class OptimizerPreset:
    """Optimizer settings as data; the trainer turns them into an optax transformation."""

    name: str = "adamw"
    """``"adam"`` or ``"adamw"``."""
    lr: float = 1e-4
    """Peak learning rate."""
    weight_decay: float = 0.0
    """Weight decay (decoupled for AdamW, L2-free decoupled too for Adam as in torch.optim.Adam
    with weight_decay: the trainer decides; the paper's values are tiny for Adam)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas."""
    eps: float = 1e-8
    """Adam epsilon."""
    schedule: str = "constant"
    """``"constant"``, ``"cosine"`` (warm-up then cosine to 0 over train_steps), ``"warmup"``
    (linear warm-up then constant) or ``"cosine_decay"`` (warm-up, cosine to final_lr over
    decay_steps, then constant)."""
    warmup_steps: int = 0
    """Linear warm-up steps."""
    decay_steps: int = 0
    """Cosine decay steps (``cosine_decay`` only)."""
    final_lr: float = 0.0
    """Learning rate at the end of the decay (``cosine_decay`` only)."""
    batch_size: int = 8
    """Training batch size."""
    train_steps: int = 100_000
    """Number of optimizer steps (200k for the exploratory and L&I tasks)."""
    grad_clip_norm: float = 10.0
    """Global gradient-norm clip (LeRobot default 10; pi0 uses 1)."""
    precision: str = "fp32"
    """``"fp32"`` or ``"bf16_mixed"``."""

    def __post_init__(self):
        check_choice("optimizer", self.name, OPTIMIZERS)
        check_choice("lr schedule", self.schedule, SCHEDULES)
        check_choice("precision", self.precision, PRECISIONS)


#: The paper's table, one entry per policy (LeRobot values where the table is silent: betas,
#: eps and gradient clipping).
OPTIMIZER_PRESETS: dict[str, OptimizerPreset] = {
    "act": OptimizerPreset(
        name="adamw", lr=1e-5, weight_decay=1e-4, schedule="constant", batch_size=8
    ),
    "diffusion": OptimizerPreset(
        name="adam",
        lr=1e-4,
        weight_decay=1e-6,
        betas=(0.95, 0.999),
        schedule="cosine",
        warmup_steps=500,
        batch_size=32,
    ),
    "vqbet": OptimizerPreset(
        name="adam",
        lr=1e-4,
        weight_decay=1e-6,
        betas=(0.95, 0.999),
        schedule="warmup",
        warmup_steps=500,
        batch_size=32,
    ),
    "pi0": OptimizerPreset(
        name="adamw",
        lr=2.5e-5,
        weight_decay=1e-2,
        betas=(0.9, 0.95),
        schedule="cosine_decay",
        warmup_steps=1_000,
        decay_steps=30_000,
        final_lr=2.5e-6,
        batch_size=4,
        grad_clip_norm=1.0,
        precision="bf16_mixed",
    ),
}
