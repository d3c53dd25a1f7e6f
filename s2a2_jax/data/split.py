"""Held-out demonstrations: a deterministic train/validation split of a dataset's episodes,
a read-only view of a dataset restricted to some of them, and the fixed validation batches.

The split depends only on the episode count, the number held out and the seed, so a resumed run
(or a later stage) finds the same held-out episodes. Training samples from the ``train`` view
only; the validation batches are drawn once, by the same :class:`~s2a2_jax.data.sampler.Sampler`
(same observation keys, history and chunk windows as training), from the ``val`` view.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from s2a2_jax.data.sampler import Sampler

if TYPE_CHECKING:
    from s2a2_jax.data.format import Dataset

#: Fewest demonstrations a dataset needs before any is held out (a smaller one trains on all).
MIN_EPISODES_TO_HOLD_OUT = 4
#: Validation windows drawn (rounded up to whole validation batches).
VAL_WINDOWS = 64
#: Fewest windows per validation batch (fewer, longer batch loops compile and run slower).
MIN_VAL_BATCH = 16
#: Mixed into the split's and the validation batches' seeds, so neither repeats a training draw.
_SPLIT_SALT = 0x5A17
_BATCH_SALT = 0x7A1


def split_episodes(n_episodes: int, n_val: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Which episodes train and which are held out, deterministic in ``seed``.

    Args:
        n_episodes: episodes in the dataset (N).
        n_val: episodes to hold out, ``0 <= n_val < N``.
        seed: the run's (base) seed.

    Returns:
        ``(train (N - n_val,), val (n_val,))``: sorted int64 episode positions (indices into
        ``Dataset.episodes``), disjoint, together ``0 .. N - 1``.

    Raises:
        ValueError: ``n_val`` negative, or leaving no episode to train on.
    """
    if n_val < 0 or (n_val and n_val >= n_episodes):
        raise ValueError(
            f"cannot hold out {n_val} of {n_episodes} demonstrations: --val-episodes must be "
            f">= 0 and leave at least one to train on (0 to {max(n_episodes - 1, 0)})"
        )
    order = np.random.default_rng([int(seed), _SPLIT_SALT]).permutation(n_episodes)
    return np.sort(order[n_val:]).astype(np.int64), np.sort(order[:n_val]).astype(np.int64)


def validation_batch_size(train_batch_size: int) -> int:
    """The validation batch size of a run: the smallest multiple of its training batch size
    (which the device count divides) holding at least :data:`MIN_VAL_BATCH` windows."""
    b = int(train_batch_size)
    return b * -(-MIN_VAL_BATCH // b)


class EpisodeSubset:
    """A dataset restricted to some of its episodes, read through the same methods
    (:class:`~s2a2_jax.data.sampler.Sampler` takes it as a dataset).

    Args:
        dataset: an open :class:`~s2a2_jax.data.format.Dataset`.
        positions: the episodes kept (indices into ``dataset.episodes``), in this order.

    Raises:
        ValueError: no position, a repeated one, or one out of range.
    """

    def __init__(self, dataset: Dataset, positions: Sequence[int]):
        pos = np.asarray(positions, np.int64).reshape(-1)
        n = len(dataset)
        if pos.size == 0 or len(set(pos.tolist())) != pos.size or pos.min() < 0 or pos.max() >= n:
            raise ValueError(
                f"episode positions must be distinct integers in 0 .. {n - 1}, got {pos.tolist()}"
            )
        self.base = dataset
        self.positions = pos
        self.episodes = [dataset.episodes[int(p)] for p in pos]

    @property
    def root(self):
        return self.base.root

    @property
    def meta(self) -> dict:
        return self.base.meta

    @property
    def stats(self) -> Any:
        """The full dataset's normalization statistics (the policy's, unchanged)."""
        return self.base.stats

    @property
    def task(self) -> str:
        return self.base.task

    @property
    def image_size(self) -> int:
        return self.base.image_size

    def __len__(self) -> int:
        return len(self.positions)

    def stored(self, i: int) -> dict[str, Any]:
        """``dataset.stored`` of the ``i``-th kept episode."""
        return self.base.stored(int(self.positions[i]))

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """``dataset.episode`` of the ``i``-th kept episode."""
        return self.base.episode(int(self.positions[i]))

    def lengths(self) -> np.ndarray:
        """(len(self),) int: stored steps of each kept episode."""
        return self.base.lengths()[self.positions]


class Split(NamedTuple):
    """A dataset split into training and held-out episodes.

    Attributes:
        train: the episodes to train on (the whole dataset when nothing is held out).
        val: the held-out episodes, or None.
        train_positions, val_positions: their sorted positions in ``Dataset.episodes``.
    """

    train: Any
    val: EpisodeSubset | None
    train_positions: np.ndarray
    val_positions: np.ndarray

    def record(self) -> dict[str, Any]:
        """The JSON record of the split (positions and the episodes' attempt indices)."""
        base = self.train.base if isinstance(self.train, EpisodeSubset) else self.train
        index = lambda pos: [int(base.episodes[int(p)]["index"]) for p in pos]
        return {
            "n_episodes": len(base),
            "train_positions": self.train_positions.tolist(),
            "val_positions": self.val_positions.tolist(),
            "train_episode_indices": index(self.train_positions),
            "val_episode_indices": index(self.val_positions),
        }


def holdout(dataset: Dataset, n_val: int, seed: int) -> Split:
    """Holds ``n_val`` episodes of ``dataset`` out of training (:func:`split_episodes`).

    A dataset of fewer than :data:`MIN_EPISODES_TO_HOLD_OUT` episodes holds none out (its
    ``val`` is None), as does ``n_val == 0``.

    Raises:
        ValueError: as :func:`split_episodes`.
    """
    n = len(dataset)
    if n < MIN_EPISODES_TO_HOLD_OUT:
        n_val = 0
    train, val = split_episodes(n, n_val, seed)
    if not n_val:
        return Split(dataset, None, train, val)
    return Split(EpisodeSubset(dataset, train), EpisodeSubset(dataset, val), train, val)


def validation_batches(
    dataset: Any,
    obs_keys: Sequence[str],
    batch_size: int,
    n_obs: int,
    horizon: int,
    *,
    exec_start: int = 0,
    seed: int = 0,
    n_windows: int = VAL_WINDOWS,
) -> dict[str, Any]:
    """The fixed validation set: ``ceil(n_windows / batch_size)`` sampler batches of
    ``dataset`` (the held-out view), stacked on a leading axis.

    Args:
        dataset: the episodes to draw from (usually ``Split.val``).
        obs_keys, batch_size, n_obs, horizon, exec_start: as the training sampler's.
        seed: the run's seed (the windows are the same for the same seed).
        n_windows: windows wanted.

    Returns:
        ``{"obs": {key: (V, B, n_obs, ...)}, "actions": (V, B, horizon, d_action) float32 in
        world units, "action_is_pad": (V, B, horizon) bool}``.
    """
    n_batches = max(1, -(-int(n_windows) // int(batch_size)))
    sampler = Sampler(
        dataset,
        obs_keys,
        batch_size,
        n_obs,
        horizon,
        seed=int(seed) + _BATCH_SALT,
        exec_start=exec_start,
    )
    batches = [sampler.batch(i) for i in range(n_batches)]
    return {
        "obs": {k: np.stack([b["obs"][k] for b in batches]) for k in batches[0]["obs"]},
        "actions": np.stack([b["actions"] for b in batches]),
        "action_is_pad": np.stack([b["action_is_pad"] for b in batches]),
    }
