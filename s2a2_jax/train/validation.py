"""Held-out validation during training: the loss and the open-loop action error of every seed on
a fixed set of validation batches, computed by one jitted function.

The :class:`Validator` is the :class:`~s2a2_jax.train.trainer.Trainer`'s hook: the Trainer
calls it after the steps it is due at (:meth:`Validator.due`), which only dispatches the
computation on the device; the results wait there until the Trainer's next metrics fetch
(:meth:`Validator.flush`), so validating adds no host round trip to the loop.

What one validation measures, per seed, on the held-out batches (fixed: the same windows and
the same random key every time):

* ``loss`` (and the model's own loss terms): ``model.loss`` on the normalized batch, exactly the
  training objective (its dropout and sampling noise included; a trainable BatchNorm uses the
  held-out batch's statistics, as in training), so it reads against the training loss of the
  same step.
* ``action_mae_<dim>``: the open-loop action error, the mean absolute difference between the
  chunk ``model.sample_actions`` predicts (unnormalized to world units) and the demonstration's,
  over every chunk step that is not padding; one value per action dimension, in that
  dimension's units (the names say them).
* ``action_mae_normalized``: the same error in the policy's normalized action units, averaged
  over the dimensions (one unitless number for the whole action).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from s2a2_jax.train.mesh import make_mesh
from s2a2_jax.train.step import preprocess_batch

#: Key of every validation's random draws (the loss's dropout and latent noise, the sampler's).
VAL_KEY_SEED = 54_321


def action_errors(
    pred: jax.Array, target: jax.Array, is_pad: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Summed absolute action error per dimension and the count of unpadded chunk steps.

    Args:
        pred, target: (B, horizon, d_action) actions in the same units.
        is_pad: (B, horizon) bool, True where the demonstration's chunk is padding.

    Returns:
        ``(abs_sum (d_action,), count ())``: the mean absolute error is ``abs_sum / count``.
    """
    keep = (~is_pad.astype(bool)).astype(jnp.float32)
    abs_sum = (jnp.abs(pred - target) * keep[..., None]).sum((0, 1))
    return abs_sum, keep.sum()


def make_val_fn(graphdef: Any, cfg: Any, *, normalize: bool) -> Any:
    """The validation function ``(params, rest, batches, key, phase=None) -> metrics``, jitted
    (``phase`` static), for states with a leading seed axis.

    Args:
        graphdef: the model's graph (``nnx.split(model, nnx.Param, ...)``).
        cfg: the policy config (``norm_stats`` used when ``normalize``).
        normalize: the batches are in world units and are normalized here (else they already
            are in the policy's units, and the action error is in those units too).

    Returns:
        A function of ``params``, ``rest`` (S leading), ``batches`` (V leading: the layout of
        :func:`s2a2_jax.data.split.validation_batches`), a PRNG ``key`` and the phase name passed
        to ``model.loss`` (None: not passed), returning ``{"loss": (S,), <model loss terms>:
        (S,), "action_mae": (S, d_action), "action_mae_normalized": (S,)}`` float32.
    """

    def one_seed(params, rest, batches, key, phase):
        kw = {} if phase is None else {"phase": phase}

        def body(carry, xs):
            batch, k = xs
            nb = preprocess_batch(cfg, batch, normalize)
            # Fresh copies: the loss may update BatchNorm statistics (dropped), which must not
            # reach the prediction.
            loss, terms = nnx.merge(graphdef, params, rest, copy=True).loss(nb, k, **kw)
            model = nnx.merge(graphdef, params, rest, copy=True)
            pred_n = model.sample_actions(nb["obs"], k).astype(jnp.float32)
            pred = pred_n
            if normalize:
                from policies.base import unnormalize_actions

                pred = unnormalize_actions(cfg, pred_n)
            world, count = action_errors(
                pred, batch["actions"].astype(jnp.float32), nb["action_is_pad"]
            )
            norm, _ = action_errors(pred_n, nb["actions"], nb["action_is_pad"])
            terms = {k2: jnp.asarray(v, jnp.float32) for k2, v in terms.items()}
            return carry, (jnp.asarray(loss, jnp.float32), terms, world, norm, count)

        n = jax.tree.leaves(batches)[0].shape[0]
        keys = jax.random.split(key, n)
        _, (loss, terms, world, norm, count) = jax.lax.scan(body, None, (batches, keys))
        total = jnp.maximum(count.sum(), 1.0)
        out = {k2: v.mean() for k2, v in terms.items()}
        out["loss"] = loss.mean()
        out["action_mae"] = world.sum(0) / total
        out["action_mae_normalized"] = (norm.sum(0) / total).mean()
        return out

    def multi(params, rest, batches, key, phase=None):
        one = functools.partial(one_seed, phase=phase)
        if jax.tree.leaves(params)[0].shape[0] == 1:
            squeeze = lambda t: jax.tree.map(lambda x: x[0], t)
            out = one(squeeze(params), squeeze(rest), batches, key)
            return jax.tree.map(lambda x: x[None], out)
        return jax.vmap(one, in_axes=(0, 0, None, None))(params, rest, batches, key)

    return jax.jit(multi, static_argnames=("phase",))


def place_val_batches(batches: Mapping[str, Any], mesh: Any) -> Any:
    """The validation batches on the devices of ``mesh``: batch axis (axis 1) split over
    ``"data"`` when it divides by the device count, else replicated. Every process holds the
    same full host arrays (the set is deterministic), so this also serves multi-process runs."""
    host = jax.tree.map(np.asarray, dict(batches))
    b = jax.tree.leaves(host)[0].shape[1]
    spec = P(None, "data") if b % mesh.devices.size == 0 else P()
    sharding = NamedSharding(mesh, spec)
    if jax.process_count() == 1:
        return jax.device_put(host, sharding)
    return jax.tree.map(
        lambda x: jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx]), host
    )


class Validator:
    """Validation on fixed held-out batches, for the Trainer's loop (see the module doc).

    Args:
        cfg: the policy config trained (``create``; ``norm_stats`` when normalizing).
        batches: host validation batches ``{"obs": {k: (V, B, ...)}, "actions": (V, B,
            horizon, d_action), "action_is_pad": (V, B, horizon)}`` in world units (from
            :func:`s2a2_jax.data.split.validation_batches`).
        every: validate every this many optimizer steps (0: only at the end); the run's last
            step is always validated.
        dim_names: a name per action dimension, its unit included (``"joint1_rad"``), for the
            logged ``action_mae_<name>`` keys; default ``dim0 .. dim<d-1>``.
        normalize: normalize the batches with ``cfg.norm_stats`` (default: when the config
            has stats), as the Trainer's step does.
        devices: devices of the data mesh (default all, as the Trainer's).

    Attributes:
        history: ``[(step, {name: (S,) numpy}), ...]`` of every flushed validation, with
            ``action_mae`` as (S, d_action).

    Raises:
        ValueError: ``every < 0``, or ``dim_names`` of another length than the action.
    """

    def __init__(
        self,
        cfg: Any,
        batches: Mapping[str, Any],
        *,
        every: int = 0,
        dim_names: Sequence[str] | None = None,
        normalize: bool | None = None,
        devices: Sequence[jax.Device] | None = None,
    ):
        if every < 0:
            raise ValueError(f"the validation interval must be >= 0, got {every}")
        d_action = int(np.shape(batches["actions"])[-1])
        names = [f"dim{i}" for i in range(d_action)] if dim_names is None else list(dim_names)
        if len(names) != d_action:
            raise ValueError(
                f"dim_names has {len(names)} names for {d_action} action dimensions: {names}"
            )
        has_stats = getattr(cfg, "norm_stats", None) is not None
        self.cfg = cfg
        self.every = int(every)
        self.dim_names = tuple(names)
        self.normalize = has_stats if normalize is None else bool(normalize)
        self.n_windows = int(np.prod(np.shape(batches["action_is_pad"])[:2]))
        self._batches = place_val_batches(batches, make_mesh(devices))
        abstract = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
        graphdef = nnx.split(abstract, nnx.Param, ...)[0]
        self._fn = make_val_fn(graphdef, cfg, normalize=self.normalize)
        self._key = jax.random.key(VAL_KEY_SEED)
        self._pending: list[tuple[int, str, Any]] = []
        self.history: list[tuple[int, dict]] = []

    def due(self, step: int, last: bool) -> bool:
        """Whether to validate after optimizer step ``step`` (``last``: the run's final one)."""
        return last or bool(self.every and step % self.every == 0)

    def __call__(self, state: Any, step: int, phase: str, multi_phase: bool = False) -> None:
        """Dispatches one validation of ``state`` (a TrainState with the seed axis) on the
        device; its result waits for :meth:`flush`.

        Args:
            state: the TrainState after ``step`` optimizer steps.
            step: optimizer steps completed.
            phase: the training phase's name (logged; passed to ``model.loss`` when
                ``multi_phase``).
            multi_phase: the run has several phases.
        """
        out = self._fn(
            state.params, state.rest, self._batches, self._key, phase if multi_phase else None
        )
        self._pending.append((int(step), phase, out))

    def flush(self, logger: Any = None) -> list[tuple[int, dict]]:
        """Fetches the pending validations and logs them: a ``"val"`` row per seed and step
        (``loss``, the loss terms, ``action_mae_<dim>``, ``action_mae_normalized``,
        ``val_windows``) and, per seed, a TensorBoard histogram ``val/action_mae`` of the
        per-dimension errors.

        Args:
            logger: a :class:`~s2a2_jax.train.metrics.MetricsLogger`, or None (keep them in
                :attr:`history` only).

        Returns:
            The validations fetched, as ``(step, metrics)`` (also appended to :attr:`history`).
        """
        if not self._pending:
            return []
        host = jax.device_get([p[2] for p in self._pending])
        done = []
        for (step, phase, _), res in zip(self._pending, host, strict=True):
            res = {k: np.asarray(v) for k, v in res.items()}
            if logger is not None:
                row = {k: v for k, v in res.items() if k != "action_mae"}
                for j, name in enumerate(self.dim_names):
                    row[f"action_mae_{name}"] = res["action_mae"][:, j]
                logger.log("val", step, phase, row, {"val_windows": self.n_windows})
                for i, seed in enumerate(logger.seeds):
                    logger.histogram(step, "val/action_mae", res["action_mae"][i], seed=seed)
            done.append((step, res))
        self._pending = []
        self.history.extend(done)
        return done
