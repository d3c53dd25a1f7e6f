"""Training: optimizer presets, a jitted functional NNX train step, multi-seed vmap, data
parallelism, orbax checkpoints with exact resume, and a logging training loop.

The modules, bottom up:

* :mod:`~s2a2_jax.train.mesh`: multi-host start-up, the ``("data",)`` device mesh, batch
  sharding.
* :mod:`~s2a2_jax.train.optim`: a policy's ``OptimizerPreset`` as an optax transformation,
  its learning-rate schedule, per-phase parameter masking.
* :mod:`~s2a2_jax.train.step`: :class:`TrainState`, training phases, the functional train
  step of one seed and of several (vmapped), the seed keys, the NaN/Inf check.
* :mod:`~s2a2_jax.train.configio`: policy configs to and from JSON.
* :mod:`~s2a2_jax.train.metrics`: ``metrics.jsonl`` and TensorBoard (tensorboardX) output,
  the progress bar.
* :mod:`~s2a2_jax.train.checkpoint`: orbax checkpoints; :func:`load_checkpoint` reads one back
  with nothing but its files, :func:`restore_model` rebuilds the NNX model.
* :mod:`~s2a2_jax.train.stream`: positioning the batch stream for exact resume.
* :mod:`~s2a2_jax.train.validation`: the jitted held-out loss and per-dimension open-loop
  action error of every seed, the trainer's validation hook.
* :mod:`~s2a2_jax.train.trainer`: :class:`Trainer` and :func:`train`: the state, its layout and
  the compiled step; :mod:`~s2a2_jax.train.loop`: the loop of ``Trainer.fit``.

The names below are the API the rest of the project uses; everything else is imported from
its submodule (``from s2a2_jax.train import optim``).
"""

from s2a2_jax.train.checkpoint import FORMAT, Checkpoint, load_checkpoint, restore_model
from s2a2_jax.train.configio import config_from_dict, config_to_dict
from s2a2_jax.train.mesh import init_distributed
from s2a2_jax.train.step import NonFiniteLossError, TrainState
from s2a2_jax.train.trainer import Trainer, TrainResult, train

__all__ = [
    "FORMAT",
    "Checkpoint",
    "NonFiniteLossError",
    "TrainResult",
    "TrainState",
    "Trainer",
    "config_from_dict",
    "config_to_dict",
    "init_distributed",
    "load_checkpoint",
    "restore_model",
    "train",
]
