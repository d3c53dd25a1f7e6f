"""Orbax checkpoints of a training run: saving and restoring the exact train state, and reading
a checkpoint back with nothing but its files.

Layout: ``run_dir/checkpoints/<step>/`` (orbax writes each step to a temporary folder and
renames it when complete) with the items ``model`` (``{"params", "rest"}`` as plain nested
dicts, seed axis first), ``opt`` (the optax state), ``norm`` (normalization statistics, when
the run has them) and ``meta`` (JSON: format tag, policy config, step, phase, seeds, raw RNG key
data, data-loader position, run length). Step ``N`` holds the state after ``N`` optimizer steps.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from policies import compat
from s2a2_jax.train.configio import config_from_dict, to_jsonable
from s2a2_jax.train.step import TrainState, tree_all_finite, unstack_seed

FORMAT = "s2a2-trainer-3"
"""Checkpoint format tag stored in every checkpoint's meta JSON."""
#: Readable checkpoint formats and the policy layout version (``policies.compat``) each holds.
#: An older format is upgraded on load (layout 1: older encoder field and parameter names;
#: layout 2: the pi0-style policy's layers unstacked); training resumes from format 2 too when
#: the upgrade leaves that policy's trees as they are (every policy but pi0).
FORMAT_LAYOUTS = {"s2a2-trainer-1": 1, "s2a2-trainer-2": 2, FORMAT: 3}
RESUMABLE_FORMATS = ("s2a2-trainer-2", FORMAT)


class Checkpoint(NamedTuple):
    """What :func:`load_checkpoint` returns.

    Attributes:
        config: the policy config as a dict (``configio.config_from_dict`` rebuilds it).
        model_state: ``{"params": nested dict, "rest": nested dict}`` of numpy arrays, leading
            seed axis ``(S, ...)`` unless ``seed_index`` was given; keys as in
            ``nnx.to_pure_dict`` of ``nnx.split(model, nnx.Param, ...)`` (list indices as
            strings).
        norm_stats: the stored normalization statistics (nested dict of numpy arrays) or None.
        step: optimizer steps completed.
        phase: index of the training phase the run was in.
        seeds: the run's integer seeds (one per entry of the seed axis).
        rng_keys: (S, key_size) uint32 raw key data of the per-seed training keys.
        data_position: what the batch iterator's ``state_dict()`` returned (or
            ``{"batches_consumed": n}``), or None.
        meta: the whole meta JSON (everything above that is JSON, plus ``num_steps`` etc.).
    """

    config: dict
    model_state: dict
    norm_stats: Any
    step: int
    phase: int
    seeds: list
    rng_keys: np.ndarray
    data_position: Any
    meta: dict


def _ocp():
    import orbax.checkpoint as ocp

    return ocp


def checkpoint_manager(directory: str | os.PathLike, keep: int = 3, create: bool = True):
    """An orbax CheckpointManager over ``directory`` keeping the last ``keep`` steps.

    Items per step: ``model`` and ``opt`` and ``norm`` (pytrees), ``meta`` (JSON). Orbax writes
    each step to a temporary folder and renames it when complete (atomic).
    """
    ocp = _ocp()
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create)
    tree = ocp.PyTreeCheckpointHandler
    handlers = {"model": tree(), "opt": tree(), "norm": tree(), "meta": ocp.JsonCheckpointHandler()}
    return ocp.CheckpointManager(
        Path(directory).absolute(), options=options, item_handlers=handlers
    )


def key_data_tree(tree: Any) -> Any:
    """``tree`` with typed PRNG key leaves as their raw uint32 key data (orbax stores plain
    arrays); abstract ``ShapeDtypeStruct`` keys become abstract key data."""

    def conv(x):
        if hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            if isinstance(x, jax.ShapeDtypeStruct):
                return jax.eval_shape(jax.random.key_data, x)
            return jax.random.key_data(x)
        return x

    return jax.tree.map(conv, tree)


def _array_tree(x: Any) -> Any:
    """Nested dicts with numpy leaves: lists/tuples of numbers become arrays (so statistics
    given as ``NormStats.to_dict()`` lists are stored as arrays, not one scalar per entry)."""
    if isinstance(x, Mapping):
        return {str(k): _array_tree(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)) and not all(isinstance(v, (int, float, bool)) for v in x):
        return {str(i): _array_tree(v) for i, v in enumerate(x)}
    return np.asarray(x)


def _fill(template: Any, pure: Any) -> Any:
    """Copies ``pure`` (nested dict of arrays, string or int keys) into a copy of the nnx.State
    ``template``; raw uint32 key data becomes typed PRNG keys where the template has keys."""

    def replace(var, value):
        t = var.get_value()
        if jax.dtypes.issubdtype(t.dtype, jax.dtypes.prng_key):
            value = jax.random.wrap_key_data(value)
        return var.replace(value)

    out = jax.tree.map(lambda x: x, template)
    nnx.replace_by_pure_dict(out, pure, replace)
    return out


def _model_tree(state: TrainState) -> dict[str, Any]:
    """The ``model`` item of a (possibly abstract) train state."""
    return {
        "params": nnx.to_pure_dict(state.params),
        "rest": key_data_tree(nnx.to_pure_dict(state.rest)),
    }


def has_norm_stats(norm_stats: Any) -> bool:
    """Whether ``norm_stats`` (any pytree of arrays or lists, or None) holds any array."""
    return norm_stats is not None and bool(jax.tree.leaves(_array_tree(norm_stats)))


def save_checkpoint(
    mgr, step: int, *, state: TrainState, opt_state: Any, norm_stats: Any, meta: Mapping
) -> None:
    """Saves the train state of every seed as checkpoint ``step`` (asynchronously: call
    ``mgr.wait_until_finished()`` before reading it).

    Args:
        mgr: from :func:`checkpoint_manager`.
        step: optimizer steps completed.
        state: the :class:`TrainState` with the seed axis.
        opt_state: the optimizer state with the seed axis.
        norm_stats: normalization statistics to store (any pytree of arrays or lists), or None.
        meta: the run's JSON fields (``config``, ``phase``, ``seeds``, ``rng_keys``,
            ``data_position``, ...); ``format``, ``step``, ``has_norm_stats`` and
            ``saved_at_unix_s`` are added.
    """
    ocp = _ocp()
    if not bool(jax.device_get(tree_all_finite(state.params))):
        raise ValueError(
            f"refusing to save checkpoint {step} in {mgr.directory}: its parameters hold "
            "NaN/Inf (the run diverged; the earlier checkpoints are the good ones)"
        )
    stored = to_jsonable(dict(meta))
    stored.update(
        format=FORMAT,
        step=int(step),
        has_norm_stats=has_norm_stats(norm_stats),
        saved_at_unix_s=time.time(),
    )
    items = {
        "model": ocp.args.PyTreeSave(_model_tree(state)),
        "opt": ocp.args.PyTreeSave(opt_state),
        "meta": ocp.args.JsonSave(stored),
    }
    if stored["has_norm_stats"]:
        items["norm"] = ocp.args.PyTreeSave(_array_tree(norm_stats))
    mgr.save(step, args=ocp.args.Composite(**items), force=True)


def read_meta(mgr, step: int) -> dict[str, Any]:
    """The meta JSON of checkpoint ``step``.

    Raises:
        ValueError: it is not a checkpoint of this format.
    """
    ocp = _ocp()
    meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    found = meta.get("format") if isinstance(meta, Mapping) else None
    if found not in FORMAT_LAYOUTS:
        raise ValueError(
            f"{mgr.directory}/{step} is not a readable s2a2 trainer checkpoint: format "
            f"{found!r} found, expected {FORMAT!r} (readable: {', '.join(FORMAT_LAYOUTS)})"
        )
    return dict(meta)


class NotResumableError(ValueError):
    """A checkpoint that is intact but belongs to another run setup (format, seeds, policy
    config, optimizer layout): resuming from it is refused, and no older checkpoint is tried."""


def check_resumable(
    meta: Mapping[str, Any],
    where: str,
    *,
    seeds: Sequence[int],
    config: Mapping[str, Any],
    num_steps: int,
) -> None:
    """Checks that a run may resume from a checkpoint; warns when its length changed.

    Args:
        meta: the checkpoint's meta (:func:`read_meta`).
        where: the checkpoint's folder, for the messages.
        seeds: the resuming run's seeds.
        config: the resuming run's ``configio.config_to_dict`` of its policy config.
        num_steps: the resuming run's total steps.

    Raises:
        NotResumableError: (a ValueError) an older checkpoint format whose policy trees
            differ from today's (it loads for evaluation and export, but training resumes only
            from the current layout: :data:`RESUMABLE_FORMATS` and
            ``policies.compat.changes_tree``), other seeds, or a policy config differing in
            some field (names them).
    """
    fmt = meta.get("format")
    policy = str(meta.get("config", {}).get("policy"))
    if fmt != FORMAT and (
        fmt not in RESUMABLE_FORMATS or compat.changes_tree(policy, FORMAT_LAYOUTS[fmt])
    ):
        raise NotResumableError(
            f"checkpoint at {where} has format {fmt!r}; resuming {policy} training needs "
            f"{FORMAT!r} (evaluate or export it, or retrain with --overwrite)"
        )
    if list(meta["seeds"]) != list(seeds):
        raise NotResumableError(
            f"checkpoint at {where} was trained with seeds {meta['seeds']}, this run has seeds "
            f"{list(seeds)}"
        )
    stored = meta["config"]
    diff = sorted(k for k in set(stored) | set(config) if stored.get(k) != config.get(k))
    if diff:
        raise NotResumableError(
            f"checkpoint at {where} has a different policy config (fields {diff}); resume with "
            "the same config or start a new run"
        )
    if meta.get("num_steps") != num_steps:
        # stacklevel: the caller of Trainer.fit (check_resumable <- _restore <- fit).
        warnings.warn(
            f"resuming a run planned for {meta.get('num_steps')} steps with num_steps="
            f"{num_steps}: the cosine schedule (if any) changes",
            stacklevel=4,
        )


def restore_train_state(
    mgr, step: int, *, abstract_state: TrainState, abstract_opt: Any, sharding: Any
) -> tuple[TrainState, Any]:
    """Restores checkpoint ``step`` onto the devices, exactly as saved.

    Args:
        mgr: from :func:`checkpoint_manager`.
        step: the checkpoint's step.
        abstract_state: shapes and dtypes of the :class:`TrainState` (seed axis included).
        abstract_opt: shapes and dtypes of the optimizer state.
        sharding: the sharding every restored array gets (replicated over the data mesh), or
            a function ``shape -> sharding`` giving each array its own (sharded state); the
            checkpoint may have been written under another sharding or device count.

    Returns:
        ``(state, opt_state)``; ``state.step`` is ``step`` and ``state.nonfinite_step`` -1 for
        every seed.
    """
    ocp = _ocp()
    sharding_of = sharding if callable(sharding) else (lambda _shape: sharding)

    def target(tree):
        tree = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding_of(x.shape)), tree
        )
        restore_args = ocp.checkpoint_utils.construct_restore_args(tree)
        return ocp.args.PyTreeRestore(item=tree, restore_args=restore_args)

    restored = mgr.restore(
        step,
        args=ocp.args.Composite(
            model=target(_model_tree(abstract_state)), opt=target(abstract_opt)
        ),
    )
    n_seeds = abstract_state.step.shape[0]
    state = TrainState(
        params=_fill(abstract_state.params, restored["model"]["params"]),
        rest=_fill(abstract_state.rest, restored["model"].get("rest", {})),
        step=jax.device_put(np.full((n_seeds,), step, np.int32), sharding_of((n_seeds,))),
        nonfinite_step=jax.device_put(np.full((n_seeds,), -1, np.int32), sharding_of((n_seeds,))),
    )
    return state, restored["opt"]


def _resolve_checkpoint_dir(path: str | os.PathLike) -> tuple[Path, int | None]:
    """Accepts a run dir, its ``checkpoints`` folder or one step folder."""
    path = Path(path).absolute()
    if (path / "meta").is_dir() and path.name.isdigit():
        return path.parent, int(path.name)
    if (path / "checkpoints").is_dir():
        return path / "checkpoints", None
    return path, None


def _numpy_restore_args(metadata: Any) -> Any:
    ocp = _ocp()
    tree = getattr(metadata, "tree", metadata)
    return jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)


def load_checkpoint(
    path: str | os.PathLike, step: int | None = None, seed_index: int | None = None
) -> Checkpoint:
    """Reads a checkpoint with nothing but its files (no Python objects of the run needed).

    Args:
        path: a run directory, its ``checkpoints`` folder, or one step folder.
        step: which step (default: the latest, or the step folder's).
        seed_index: keep only this seed (drops the seed axis of ``model_state``).

    Returns:
        A :class:`Checkpoint` (``config, model_state, norm_stats, step, phase, seeds,
        rng_keys, data_position, meta``).

    Raises:
        FileNotFoundError: no checkpoint there.
        CheckpointDamagedError: the step asked for is damaged, or (no step given) every one is;
            with no step given, a damaged latest checkpoint falls back to the newest intact
            one with a warning naming the damaged step.
        ValueError: not a checkpoint of this format, or a bad seed_index.
    """
    directory, dir_step = _resolve_checkpoint_dir(path)
    if not directory.is_dir():
        raise FileNotFoundError(f"no checkpoint directory at {directory}")
    if step is None and dir_step is None:
        # The latest intact one: a damaged newer checkpoint is skipped with a warning.
        mgr = checkpoint_manager(directory, create=False)
        try:
            steps = sorted(mgr.all_steps(), reverse=True)
        finally:
            mgr.close()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {directory}")
        return newest_intact(
            directory, steps, lambda s: _load_step(directory, s, seed_index), stacklevel=3
        )
    return _load_step(directory, dir_step if step is None else step, seed_index)


class CheckpointDamagedError(ValueError):
    """A checkpoint's files cannot be read back (truncated, corrupted, missing items) or its
    parameters are not finite."""


def newest_intact(directory: Path, steps: Sequence[int], load, stacklevel: int = 2):
    """``load(step)`` of the first of ``steps`` (newest first) that loads.

    A step whose load raises anything but one of this package's deliberate ``ValueError``
    checks (another config, other seeds, an older format for resuming) counts as damaged: a
    warning names it and the cause, and the next older step is tried.

    Raises:
        CheckpointDamagedError: every step is damaged (names each with its cause).
        ValueError: a mismatch (not damage) of some step, raised as is.
    """
    causes = []
    for step in steps:
        try:
            return load(step)
        except CheckpointDamagedError as e:
            cause = str(e)
        except (ValueError, FileNotFoundError) as e:
            if not _is_damage(e):
                raise
            cause = f"{type(e).__name__}: {e}"
        except Exception as e:  # noqa: BLE001 - orbax/tensorstore raise many types on damage
            cause = f"{type(e).__name__}: {e}"
        cause = cause.strip().splitlines()[0][:300] if cause.strip() else "unreadable"
        causes.append(f"step {step}: {cause}")
        warnings.warn(
            f"checkpoint {directory}/{step} is damaged ({cause}); trying the previous one",
            stacklevel=stacklevel,
        )
    raise CheckpointDamagedError(
        f"no intact checkpoint in {directory}: "
        + "; ".join(causes)
        + " (retrain with --overwrite, or restore the folder from a copy)"
    )


def resume_newest_intact(mgr, restore) -> tuple[int, Any]:
    """``(step, restore(step))`` of the newest checkpoint of ``mgr`` that restores, for a run
    that continues training (see :func:`newest_intact` for what counts as damaged).

    Each damaged newer step folder is renamed ``damaged-<step>`` beside the others (kept for
    inspection, never deleted; orbax ignores it), so the resumed run saves its next
    checkpoints again instead of being shadowed by a newer damaged step.

    Raises:
        CheckpointDamagedError: no step restores.
    """
    directory = Path(mgr.directory)
    steps = sorted(mgr.all_steps(), reverse=True)
    out = newest_intact(directory, steps, lambda s: (s, restore(s)), stacklevel=4)
    for s in steps:
        if s <= out[0]:
            break
        aside = directory / f"damaged-{s}"
        n = 1
        while aside.exists():
            aside, n = directory / f"damaged-{s}-{n}", n + 1
        os.replace(directory / str(s), aside)
    mgr.reload()
    return out


def _is_damage(e: Exception) -> bool:
    """Whether a ValueError/FileNotFoundError came from reading the files, not from this
    package's deliberate checks of formats, seeds, configs and the optimizer layout
    (:class:`NotResumableError`)."""
    return not isinstance(e, NotResumableError)


def _check_finite_params(model_state: Mapping, where: str) -> None:
    bad = [
        jax.tree_util.keystr(path)
        for path, x in jax.tree_util.tree_leaves_with_path(model_state.get("params", {}))
        if np.issubdtype(np.asarray(x).dtype, np.inexact) and not np.isfinite(x).all()
    ]
    if bad:
        raise CheckpointDamagedError(f"{where}: parameters hold NaN/Inf ({bad[:3]})")


def _load_step(directory: Path, step: int | None, seed_index: int | None) -> Checkpoint:
    """:func:`load_checkpoint` of one given step."""
    ocp = _ocp()
    mgr = checkpoint_manager(directory, create=False)
    try:
        steps = mgr.all_steps()
        if step is None or step not in steps:
            raise FileNotFoundError(
                f"no checkpoint for step {step} in {directory}; available steps: {sorted(steps)}"
            )
        meta = read_meta(mgr, step)
        item_meta = mgr.item_metadata(step)
        items = {"model": item_meta["model"]}
        if meta.get("has_norm_stats"):
            items["norm"] = item_meta["norm"]
        args = {
            k: ocp.args.PyTreeRestore(restore_args=_numpy_restore_args(v)) for k, v in items.items()
        }
        restored = mgr.restore(step, args=ocp.args.Composite(**args))
    finally:
        mgr.close()
    model_state = jax.tree.map(np.asarray, dict(restored["model"]))
    for k in ("params", "rest"):
        model_state.setdefault(k, {})
    _check_finite_params(model_state, f"{directory}/{step}")
    if seed_index is not None:
        n = len(meta["seeds"])
        if not 0 <= seed_index < n:
            raise ValueError(f"seed_index {seed_index} out of range for {n} seeds")
        model_state = unstack_seed(model_state, seed_index)
    norm = restored["norm"] if meta.get("has_norm_stats") else None
    if norm is not None:
        norm = jax.tree.map(np.asarray, norm)
    config = meta["config"]
    layout = FORMAT_LAYOUTS[meta["format"]]
    if layout != compat.LAYOUT_VERSION:
        config, model_state = compat.upgrade_checkpoint(
            config, model_state, layout, seed_axis=seed_index is None
        )
    return Checkpoint(
        config=config,
        model_state=model_state,
        norm_stats=norm,
        step=int(meta["step"]),
        phase=int(meta.get("phase", 0)),
        seeds=list(meta["seeds"]),
        rng_keys=np.asarray(meta["rng_keys"], np.uint32),
        data_position=meta.get("data_position"),
        meta=meta,
    )


def restore_model(ckpt: Checkpoint, seed_index: int = 0, cfg: Any = None) -> nnx.Module:
    """Builds the NNX model of one seed of a :class:`Checkpoint`.

    Args:
        ckpt: from :func:`load_checkpoint` (with or without ``seed_index``).
        seed_index: which seed when ``ckpt.model_state`` still has the seed axis.
        cfg: the policy config (default: rebuilt from ``ckpt.config``).
    """
    cfg = config_from_dict(ckpt.config) if cfg is None else cfg
    abstract = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    graphdef, params, rest = nnx.split(abstract, nnx.Param, ...)
    state = ckpt.model_state
    leaf = next(iter(jax.tree.leaves(state["params"])), None)
    ref = next(iter(jax.tree.leaves(params)), None)
    if leaf is not None and ref is not None and np.ndim(leaf) == len(ref.shape) + 1:
        state = unstack_seed(state, seed_index)
    state = jax.tree.map(jnp.asarray, state)
    return nnx.merge(graphdef, _fill(params, state["params"]), _fill(rest, state.get("rest", {})))
