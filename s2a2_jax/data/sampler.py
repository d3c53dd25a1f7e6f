"""Training batches from a dataset: random (episode, step) windows, prepared ahead on threads."""

from __future__ import annotations

import threading
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from s2a2_jax import vocab
from s2a2_jax.data.chunked import ChunkedArray, dequantize_frames
from s2a2_jax.data.schema import OBS_KEYS, RANGE_OF, DatasetError, has_channels

if TYPE_CHECKING:
    from s2a2_jax.data.format import Dataset


def window_indices(
    t: np.ndarray, length: np.ndarray, n_obs: int, horizon: int, exec_start: int = 0
):
    """Observation-history and action-chunk indices for steps ``t`` of episodes of ``length``.

    Observation indices ``t - n_obs + 1 .. t`` are clamped at 0; action indices
    ``t - exec_start .. t - exec_start + horizon - 1`` (the policy contract: ``actions[:, h]`` is
    the action at ``t_last_obs - exec_start + h``) are clamped to ``[0, length - 1]`` and flagged
    as padding past the end of the episode (indices before its start repeat the first action and
    are not padding, as in LeRobot).

    Args:
        t: (B,) int steps of the last observation.
        length: (B,) int stored steps of each step's episode.
        n_obs, horizon: observation history and action chunk lengths.
        exec_start: offset of the chunk's first action before the last observation.

    Returns:
        (obs_idx (B, n_obs), act_idx (B, horizon), action_is_pad (B, horizon) bool).
    """
    t = np.asarray(t)[:, None]
    length = np.asarray(length)[:, None]
    obs_idx = np.maximum(t + np.arange(-n_obs + 1, 1)[None], 0)
    raw = t - exec_start + np.arange(horizon)[None]
    return obs_idx, np.clip(raw, 0, length - 1), raw >= length


class Sampler:
    """Random (episode, step) windows as policy batches, prepared on host threads.

    Each batch is ``{"obs": {...}, "actions": (B, horizon, 9), "action_is_pad": (B, horizon)}``
    with observation arrays of shape (B, n_obs, ...): ``rgb`` float32 in [0, 1]
    (B, n_obs, 2, H, W, 3),
    ``spatial_map`` float32 (B, n_obs, H, W, N), ``spectrogram`` float32 (B, n_obs, H, W)
    (both dequantized to the pipeline's units),
    ``state`` float32 (B, n_obs, 9). Normalization is the policy's business (stats in
    ``dataset.stats``).

    Args:
        dataset: an open :class:`~s2a2_jax.data.format.Dataset`.
        obs_keys: which observation keys to produce (the policy condition's).
        batch_size, n_obs, horizon: batch shape.
        seed: sampling seed (same seed, same batch sequence).
        seeds: one independent batch stream per seed, for a multi-seed run: each batch then
            has a leading seed axis ``(S, B, ...)`` whose slice ``s`` is the batch
            ``Sampler(..., seed=seeds[s])`` gives at that index (``seed`` is then unused).
        prefetch: batches prepared ahead on ``workers`` threads.
        workers: threads preparing batches in :meth:`iterate`.
        exec_start: as for :func:`window_indices`.

    Raises:
        ValueError: an unknown observation key, or a batch dimension below 1.
    """

    def __init__(
        self,
        dataset: Dataset,
        obs_keys,
        batch_size: int,
        n_obs: int,
        horizon: int,
        seed: int = 0,
        prefetch: int = 4,
        workers: int = 2,
        exec_start: int = 0,
        seeds: Sequence[int] | None = None,
    ):
        bad = [k for k in obs_keys if k not in OBS_KEYS]
        if bad:
            raise vocab.unknown("observation keys", bad, OBS_KEYS)
        if batch_size < 1 or n_obs < 1 or horizon < 1:
            raise ValueError(
                f"batch_size, n_obs, horizon must be >= 1: {batch_size, n_obs, horizon}"
            )
        lacking = [
            k for k in obs_keys if any(k not in dataset.stored(i) for i in range(len(dataset)))
        ]
        if lacking:  # the optional vectors of the diagnostic conditions
            raise DatasetError(
                f"{dataset.root}: no {lacking} vectors stored (a dataset imported or collected "
                "before the oracle* conditions existed); collect the dataset again"
            )
        self.ds = dataset
        self.obs_keys = tuple(obs_keys)
        self.batch_size, self.n_obs, self.horizon = batch_size, n_obs, horizon
        self.seed = seed
        self.seeds = None if seeds is None else tuple(int(x) for x in seeds)
        if self.seeds is not None and (not self.seeds or len(set(self.seeds)) != len(self.seeds)):
            raise ValueError(f"seeds must be distinct and at least one, got {seeds}")
        self.exec_start = exec_start
        self._lengths = dataset.lengths()
        self._cum = np.concatenate([[0], np.cumsum(self._lengths)])
        self.prefetch, self.workers = prefetch, workers

    @property
    def n_steps(self) -> int:
        """Total stored steps (sampling is uniform over them)."""
        return int(self._cum[-1])

    def batch(self, i: int) -> dict:
        """Batch number ``i`` (deterministic in ``seed`` and ``i``; with ``seeds``, one batch
        per seed stacked on a leading axis, each deterministic in its seed and ``i``)."""
        if self.seeds is None:
            return self._batch(self.seed, i)
        per_seed = [self._batch(s, i) for s in self.seeds]
        return {
            "obs": {k: np.stack([b["obs"][k] for b in per_seed]) for k in self.obs_keys},
            "actions": np.stack([b["actions"] for b in per_seed]),
            "action_is_pad": np.stack([b["action_is_pad"] for b in per_seed]),
        }

    def indices(self, seed: int, i: int):
        """Which stored steps batch ``i`` of ``seed`` reads: ``(episode (B,), obs_idx (B, n_obs),
        act_idx (B, horizon), action_is_pad (B, horizon))``, the step indices within each
        episode (:func:`window_indices`). Deterministic in ``seed`` and ``i``."""
        rng = np.random.default_rng([seed, i])
        flat = rng.integers(0, self.n_steps, size=self.batch_size)
        ep = np.searchsorted(self._cum, flat, side="right") - 1
        t = flat - self._cum[ep]
        obs_idx, act_idx, pad = window_indices(
            t, self._lengths[ep], self.n_obs, self.horizon, self.exec_start
        )
        return ep, obs_idx, act_idx, pad

    def _batch(self, seed: int, i: int) -> dict:
        ep, obs_idx, act_idx, pad = self.indices(seed, i)
        obs: dict[str, list] = {k: [] for k in self.obs_keys}
        actions = []
        for b in range(self.batch_size):
            arrs = self.ds.stored(ep[b])
            for k in self.obs_keys:
                src = arrs[k]
                v = src.rows(obs_idx[b]) if isinstance(src, ChunkedArray) else src[obs_idx[b]]
                if k in RANGE_OF:
                    v = dequantize_frames(v, arrs[RANGE_OF[k]][obs_idx[b]], has_channels(k))
                elif k == "rgb":
                    v = np.asarray(v, np.float32) / 255.0
                obs[k].append(np.asarray(v))
            actions.append(np.asarray(arrs["action"][act_idx[b]]))
        return {
            "obs": {k: np.stack(v) for k, v in obs.items()},
            "actions": np.stack(actions).astype(np.float32),
            "action_is_pad": pad,
        }

    def iterate(self, start: int = 0, stop: int | None = None) -> Iterator[dict]:
        """Batches ``start, start + 1, ...`` prepared ahead on background threads.

        Workers take batch indices at most ``prefetch + workers`` ahead of the consumer, so at
        most that many batches wait in memory, and the batch the consumer waits for is never
        held back by later ones that finished first. An exception raised preparing a batch is
        raised here, in the consumer, when that batch is due.
        """
        stop_flag = threading.Event()
        state = {"next": start, "consumed": start}
        results: dict[int, Any] = {}
        cond = threading.Condition()
        ahead = self.prefetch + self.workers

        def work():
            while True:
                with cond:
                    while state["next"] >= state["consumed"] + ahead and not stop_flag.is_set():
                        cond.wait(0.1)
                    i = state["next"]
                    if stop_flag.is_set() or (stop is not None and i >= stop):
                        return
                    state["next"] = i + 1
                try:
                    b = self.batch(i)
                except Exception as e:  # surfaced in the consumer
                    b = e
                with cond:
                    results[i] = b
                    cond.notify_all()

        threads = [threading.Thread(target=work, daemon=True) for _ in range(self.workers)]
        for th in threads:
            th.start()
        i = start
        try:
            while stop is None or i < stop:
                with cond:
                    while i not in results:
                        cond.wait(0.1)
                    b = results.pop(i)
                    state["consumed"] = i + 1
                    cond.notify_all()
                if isinstance(b, Exception):
                    raise b
                yield b
                i += 1
        finally:
            stop_flag.set()
