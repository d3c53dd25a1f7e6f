"""Demonstration collection: the scripted expert playing through the full pipeline, its
successful episodes stored in the dataset format of :mod:`s2a2_jax.data`.

Collection resumes: episode ``i`` always uses ``fold_in(key, i)``; ``dataset.json`` records how many
attempts are done, and an episode folder without its record (killed between rename and record) is
discarded, its attempt replayed.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import expert
from s2a2_jax import frontend_record
from s2a2_jax.data import (
    OPTIONAL_FIELDS,
    STEP_FIELDS,
    DatasetError,
    atomic_json,
    compute_stats,
    quantize_frames,
    save_stats,
    write_episode,
)
from s2a2_jax.data.format import file_digests, stats_digest
from s2a2_jax.data.schema import (
    EPISODES_DIR,
    META_FILE,
    check_seed,
    check_settings,
    episode_name,
    episode_record,
    new_meta,
    read_meta,
)
from s2a2_jax.pipeline import ObsConfig, Pipeline


def collect(
    task: str,
    n_episodes: int,
    key: jax.Array | int,
    out_dir: str | os.PathLike,
    *,
    image_size: int = 224,
    episode_steps: int = 700,
    batch: int = 64,
    audio_rate_hz: int = 10,
    seed: int | None = None,
    env_overrides: dict | None = None,
    progress: bool = True,
    max_attempts: int | None = None,
    segment_steps: int | None = None,
    action_noise: expert.ActionNoise | None = None,
) -> Path:
    """Collects ``n_episodes`` successful expert demonstrations of ``task`` into ``out_dir``.

    The scripted expert (``envs.expert``) plans with privileged truth and acts on the environment
    inside the full :class:`~s2a2_jax.pipeline.Pipeline` (physics, both cameras, room acoustics,
    front-end). Episodes are played in jitted segments of ``segment_steps`` control steps (a
    ``lax.scan``; maps quantized on the device), so an episode stops being simulated soon after
    it ends and the host never holds more than the running episodes. On an accelerator ``batch``
    episodes run at once (vmapped, one compiled shape); on the CPU one episode runs per call
    (vmapped MJX is far slower there) and each round plays only the episodes still needed.
    Stored episodes are written on background threads while the next ones play.

    Only successful episodes are stored (``n_failed`` counts the others); an episode is stored up
    to the step at which it ended. Resumable: a killed run continues from the attempts recorded
    in ``dataset.json`` (attempt ``i`` always replays the same episode, and an episode folder
    without its record is discarded, so nothing is duplicated).

    Args:
        task: ``envs.names()``.
        n_episodes: successful episodes wanted in total.
        key: a ``jax.random`` key or an int seed; attempt ``i`` uses ``fold_in(key, i)``.
        out_dir: the dataset folder.
        image_size: stored resolution of cameras, map and spectrogram (px).
        episode_steps: control steps per attempt (700 in the paper).
        batch: episodes simulated in parallel (accelerator) or per round (CPU).
        audio_rate_hz: acoustic update rate.
        seed: recorded seed (default: the int ``key``, else 0).
        env_overrides: passed to ``envs.make``.
        progress: show a progress bar.
        max_attempts: give up (DatasetError) after this many attempts (default 4 x n_episodes + 2
            batches).
        segment_steps: control steps per compiled segment (default: about 32, dividing
            ``episode_steps`` evenly).
        action_noise: perturb the executed arm commands (``envs.expert.ActionNoise``; the
            stored actions stay the expert's clean commands); recorded in ``dataset.json`` as
            ``action_noise`` so a replay adds it again (:func:`executed_actions`). Default off.

    Returns:
        The dataset folder.

    Raises:
        ValueError: a count below 1.
        DatasetError: the folder holds a dataset of other settings, or too many attempts failed.
    """
    if n_episodes < 1 or batch < 1 or episode_steps < 1:
        raise ValueError(
            f"n_episodes, batch and episode_steps must be >= 1, got {n_episodes}, {batch}, "
            f"{episode_steps}"
        )
    if segment_steps is not None and segment_steps < 1:
        raise ValueError(f"segment_steps must be >= 1, got {segment_steps}")
    if isinstance(key, int):
        seed = key if seed is None else seed
        key = jax.random.key(check_seed(key, "key"))
    seed = check_seed(0 if seed is None else seed)
    root = Path(out_dir)
    noise = action_noise or expert.ActionNoise()
    meta = _open_or_create(root, task, image_size, seed, audio_rate_hz, noise)
    _drop_unrecorded(root, meta)
    if len(meta["episodes"]) < n_episodes:
        check_expert(meta, root / META_FILE)
    if len(meta["episodes"]) < n_episodes and (meta.get("complete") or "stats_digest" in meta):
        # Extending a finished dataset: mark it incomplete on disk first, so a run killed
        # during the extension is never taken for finished with statistics of fewer episodes.
        meta["complete"] = False
        meta.pop("stats_digest", None)
        atomic_json(root / META_FILE, meta)
    max_attempts = max_attempts or 4 * n_episodes + 2 * batch
    seg = segment_steps or default_segment_steps(episode_steps)
    overrides = tuple(sorted((env_overrides or {}).items()))
    # The noise's size is an input of the compiled collector, its knot period part of it.
    # A dataset recorded before the audio pre-roll existed is continued without it.
    preroll = dataset_preroll(meta)
    cache_key = (
        task, overrides, image_size, audio_rate_hz, seg, int(noise.period_steps), preroll
    )  # fmt: skip
    if cache_key not in _COLLECT_CACHE:
        _COLLECT_CACHE[cache_key] = _Collector(
            task, env_overrides, image_size, audio_rate_hz, seg, noise.period_steps,
            audio_preroll=preroll,
        )  # fmt: skip
    collector = _COLLECT_CACHE[cache_key]
    # What the features are computed with travels with the dataset (and on to the policy).
    pipe = collector.pipeline
    meta.setdefault(
        "frontend",
        frontend_record.make(
            pipe.audio_config, pipe.geometry, frontend_record.SIM_SETUP, "collect"
        ),
    )
    bar = _Bar(progress, f"collect {task}", n_episodes, len(meta["episodes"]))
    pool = ThreadPoolExecutor(max_workers=writer_threads(), thread_name_prefix="s2a2-write")
    timing = {"play_s": 0.0, "write_wait_s": 0.0, "stats_s": 0.0, "episodes_written": 0}
    try:
        while len(meta["episodes"]) < n_episodes:
            if meta["n_attempts"] >= max_attempts:
                raise DatasetError(
                    f"{root}: only {len(meta['episodes'])} of {n_episodes} successful episodes "
                    f"after {meta['n_attempts']} attempts; the expert fails too often"
                )
            first = meta["n_attempts"]
            needed = n_episodes - len(meta["episodes"])
            n_play = batch if collector.batched else min(batch, needed, max_attempts - first)
            idx = jnp.arange(first, first + n_play)
            keys = jax.vmap(lambda i: episode_reset_key(key, i))(idx)
            # The first ``needed`` successes in attempt order are kept (a batch can hold more):
            # a success is written once it is sure to be among them, dropped once it is sure
            # not to be, and held until then (``_Keep``).
            keep = _Keep(n_play, needed)
            written: dict[int, tuple[Any, dict]] = {}
            t = time.perf_counter()
            for j, ep in collector.play(keys, episode_steps, noise.joint_rad):
                timing["play_s"] += time.perf_counter() - t
                if not ep["success"]:
                    meta["n_failed"] += 1
                for jj, ep_kept in keep.finished(j, ep):
                    index = first + jj
                    written[index] = (pool.submit(_write, root, index, ep_kept["steps"]), ep_kept)
                    bar.advance()
                t = time.perf_counter()
            t = time.perf_counter()
            for index in sorted(written):
                future, ep = written[index]
                path, files = future.result()
                meta["episodes"].append(
                    episode_record(
                        index,
                        ep["length"],
                        seed,
                        ep["sound_id"],
                        ep["source_pos_start"],
                        _folder_bytes(path),
                        files,
                    )
                )
                # Where the looped sound started: with the source track, what re-featurization
                # (s2a2_jax.featurize) needs to render this episode's audio again.
                meta["episodes"][-1]["sound_offset"] = ep["sound_offset"]
            timing["write_wait_s"] += time.perf_counter() - t
            timing["episodes_written"] += len(written)
            meta["n_attempts"] = first + n_play
            atomic_json(root / META_FILE, meta)
    finally:
        pool.shutdown(wait=True)
        bar.close()
    # Statistics first (atomic rename), then the record naming them, written last: a run
    # killed in between leaves ``complete`` false and is finished by the next one.
    t = time.perf_counter()
    save_stats(root, compute_stats(root, meta["episodes"]))
    timing["stats_s"] = time.perf_counter() - t
    meta["stats_digest"] = stats_digest(root, meta["episodes"])
    meta["complete"] = True
    # Where the last run that collected anything spent its time (simulating and fetching the
    # episodes, waiting for the writer threads after each batch, the statistics), for the
    # record; a run over a complete dataset changes nothing.
    if timing["episodes_written"]:
        meta["last_collect_timing"] = {k: round(v, 3) for k, v in timing.items()}
    atomic_json(root / META_FILE, meta)
    return root


def writer_threads() -> int:
    """Threads compressing and writing episodes while the next ones play: all cores but two
    (the simulation's host thread and the system), at least 2, at most 8."""
    return max(2, min(8, (os.cpu_count() or 2) - 2))


class _Keep:
    """Which finished episodes of a batch of ``n`` attempts are among its first ``needed``
    successes in attempt order, decided as early as it can be.

    ``finished(j, episode)`` takes attempt ``j``'s outcome (any order) and returns the
    ``(j, episode)`` successes that are now sure to be kept, in attempt order: a success is
    kept once the successes before it plus the attempts before it still running are fewer
    than ``needed``, and dropped (never written) once ``needed`` successes precede it.
    """

    def __init__(self, n: int, needed: int):
        self.needed = needed
        self.outcome: list[bool | None] = [None] * n  # None: still running
        self.held: dict[int, dict] = {}

    def finished(self, j: int, episode: dict) -> list[tuple[int, dict]]:
        self.outcome[j] = bool(episode["success"])
        if episode["success"]:
            self.held[j] = episode
        out = []
        for i in sorted(self.held):
            before = self.outcome[:i]
            succ = sum(1 for o in before if o)
            running = sum(1 for o in before if o is None)
            if succ >= self.needed:
                del self.held[i]
            elif succ + running < self.needed:
                out.append((i, self.held.pop(i)))
        return out


def expert_record() -> dict:
    """The scripted expert's settings (``envs.expert.ExpertConfig``) as stored in
    ``dataset.json`` under ``"expert"``: its timing shapes every demonstration."""
    return dataclasses.asdict(expert.ExpertConfig())


def check_expert(meta: dict, path: Path) -> None:
    """Refuses to add episodes of today's expert to a dataset whose episodes another expert
    played (or whose record predates the ``"expert"`` field, so that cannot be told): one
    dataset would hold two behaviours at one state. Reading such a dataset stays allowed.

    Raises:
        DatasetError: naming the differing settings and the way out.
    """
    have, want = meta.get("expert"), expert_record()
    if "imported" in meta:
        raise DatasetError(
            f"{path}: the {len(meta['episodes'])} episodes here were imported (recorded on a "
            "robot, not played by the scripted expert); collecting into this folder would mix "
            "simulated demonstrations with them. Train with --episodes at most "
            f"{len(meta['episodes'])}, or collect into another --data-dir"
        )
    if not meta["episodes"] and have is None:
        meta["expert"] = want
        return
    if have is None:
        raise DatasetError(
            f"{path}: the {len(meta['episodes'])} episodes here were collected before datasets "
            "recorded the expert's settings, so whether today's expert plays as they do cannot "
            "be told; extending it could mix two behaviours. Use another --data-dir or delete "
            "the folder"
        )
    diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
    if diff:
        named = ", ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in sorted(diff.items()))
        raise DatasetError(
            f"{path}: the episodes here were played by an expert with other settings ({named}); "
            "use another --data-dir or delete the folder"
        )


def episode_reset_key(key, index):
    """The reset key of collection attempt ``index`` (a stored episode's ``index``) from the
    collection's key (``jax.random.key(seed)``): replaying a demonstration starts from it."""
    return jax.random.fold_in(key, index)


def noise_key(reset_key):
    """The key of an episode's action noise (``envs.expert.action_noise``) from its reset
    key (the expert's own choices use ``fold_in(env_key, 1)``)."""
    return jax.random.fold_in(Pipeline.env_key(reset_key), 2)


def dataset_noise(meta: dict) -> expert.ActionNoise:
    """The action noise a dataset was collected with (none for a record without one)."""
    return expert.ActionNoise.from_record(meta.get("action_noise"))


def executed_actions(meta: dict, reset_key, actions) -> jax.Array:
    """The commands the arm executed in a stored episode: its stored (clean) ``actions`` (T, 9)
    plus the collection's action noise (:func:`dataset_noise`), replayed from the episode's
    reset key (:func:`episode_reset_key`). Equal to ``actions`` for a dataset without noise."""
    actions = jnp.asarray(actions, jnp.float32)
    noise = dataset_noise(meta)
    if noise.joint_rad == 0.0:
        return actions
    k = noise_key(reset_key)
    offset = lambda t: expert.action_noise(k, t, noise.joint_rad, noise.period_steps)
    return actions + jax.vmap(offset)(jnp.arange(actions.shape[0]))


def _write(root: Path, index: int, steps: dict) -> tuple[Path, dict]:
    """Writes one episode folder; returns it and the digests of its files (for its record)."""
    path = write_episode(root, index, steps)
    return path, file_digests(path)


def _drop_unrecorded(root: Path, meta: dict) -> None:
    """Deletes what a killed collection left behind, and nothing else: temporary episode
    folders (``.tmp-NNNNNN``) and episode folders of attempts not yet recorded as done
    (index >= ``n_attempts``: renamed into place before the record was written; the attempt
    is replayed). Other entries stay.

    Raises:
        DatasetError: the record is missing (a new one) while episode folders exist: they are
            not deleted; restore ``dataset.json`` or use another folder.
    """
    eps_dir = root / EPISODES_DIR
    if not eps_dir.is_dir():
        return
    entries = list(eps_dir.iterdir())
    stored = [d for d in entries if d.is_dir() and d.name.isdigit()]
    if not (root / META_FILE).is_file() and stored:
        raise DatasetError(
            f"{root / META_FILE}: missing, but {eps_dir} holds {len(stored)} episode folders; "
            "refusing to delete them (restore dataset.json, or collect into another --data-dir)"
        )
    recorded = {episode_name(e["index"]) for e in meta["episodes"]}
    for d in entries:
        tmp = d.name.startswith(".tmp-") and d.name[5:].isdigit()
        replayed = d.is_dir() and d.name.isdigit() and int(d.name) >= meta["n_attempts"]
        if (tmp or replayed) and d.name not in recorded:
            shutil.rmtree(d) if d.is_dir() else d.unlink()


def default_segment_steps(episode_steps: int, target: int = 32) -> int:
    """About ``target`` control steps per compiled segment, tiling ``episode_steps`` evenly."""
    n_seg = -(-episode_steps // target)
    return -(-episode_steps // n_seg)


def dataset_preroll(meta: dict) -> bool:
    """Whether the dataset's features were computed with the audio pre-roll
    (``ObsConfig.audio_preroll``; a record without the key predates it: False)."""
    return bool(meta.get("audio_preroll", False))


def _open_or_create(
    root: Path, task: str, image_size: int, seed: int, audio_rate_hz: int, noise
) -> dict:
    """The record of the dataset in ``root`` to continue, or a new one (``root`` is created)."""
    meta_path = root / META_FILE
    if meta_path.is_file():
        meta = read_meta(meta_path, hint="; delete the folder to start over")
        check_settings(
            meta,
            meta_path,
            task=task,
            image_size=image_size,
            seed=seed,
            audio_rate_hz=audio_rate_hz,
        )
        if dataset_noise(meta) != noise:
            raise DatasetError(
                f"{meta_path}: existing dataset was collected with action noise "
                f"{dataset_noise(meta).record()}, this collection asks {noise.record()}; use "
                "another --data-dir or delete the folder"
            )
        return meta
    root.mkdir(parents=True, exist_ok=True)
    meta = new_meta(task, image_size, audio_rate_hz, seed)
    meta["audio_preroll"] = True  # the expert's record: check_expert, before the first episode
    if noise.joint_rad > 0:
        meta["action_noise"] = noise.record()
    return meta


#: Compiled collectors by (task, overrides, size, audio rate, segment), reused across calls.
_COLLECT_CACHE: dict = {}


class _Collector:
    """The expert playing through the pipeline, compiled once per shape.

    ``play(keys, episode_steps, noise_rad)`` yields ``(j, episode)`` for each key as its episode
    ends (in any order when batched): ``episode["success"]`` and, for a success, ``length``,
    ``steps`` (the ``STEP_FIELDS`` arrays, truncated to the episode), ``sound_id`` and
    ``source_pos_start``.
    """

    def __init__(
        self,
        task,
        env_overrides,
        image_size,
        audio_rate_hz,
        segment_steps,
        noise_period_steps=10,
        batched=None,
        audio_preroll=True,
    ):
        # On the CPU, vmapped MJX runs far slower than one environment per call (measured in
        # benchmarks/env_throughput.py), so episodes are played one at a time there, one jitted
        # control step per call: a scanned segment (physics substeps unrolled, see
        # ``ObsConfig.unroll_physics``) runs each step somewhat faster but compiles several
        # times longer, which pays only over collections of many thousand steps.
        self.batched = jax.default_backend() != "cpu" if batched is None else bool(batched)
        env = envs.make(task, **(env_overrides or {}))
        obs_config = ObsConfig(
            image_size=image_size,
            audio_rate_hz=audio_rate_hz,
            unroll_physics=None if self.batched else False,
            audio_preroll=audio_preroll,
        )
        pipe = Pipeline(env, obs_config=obs_config)
        ex = expert.make_expert(env)
        period = int(noise_period_steps)
        self.pipeline = pipe
        self.segment_steps = int(segment_steps) if self.batched else 1

        def init(k, joint_rad):
            # The expert is seeded as ``envs.expert.rollout`` seeds it, so the episode is the one
            # ``expert.rollout(env, pipe.env_key(k))`` would play (physics runs once, in the
            # pipeline).
            ps = pipe.reset(k)
            es = ex.init(ps.env, jax.random.fold_in(pipe.env_key(k), 1))
            return ps, es, (noise_key(k), jnp.asarray(joint_rad, jnp.float32))

        def record(ps, action):
            o = ps.obs
            smap, smap_rng = quantize_frames(o["spatial_map"], channels_last=True)
            spec, spec_rng = quantize_frames(o["spectrogram"], channels_last=False)
            return {
                "state": o["state"],
                "action": action,
                "source_pos": ps.env.info["source_pos"],
                "source_active": ps.env.info["source_active"],
                "rgb": o["rgb"],
                "spatial_map": smap,
                "spatial_map_range": smap_rng,
                "spectrogram": spec,
                "spectrogram_range": spec_rng,
                **{k: o[k] for k in OPTIONAL_FIELDS},  # the diagnostic conditions' vectors
                "sound_id": ps.env.info["sound_id"],
                "sound_offset": ps.sound_offset,
                "success": ps.env.metrics["success"] > 0,
                "done": ps.env.done > 0,
            }

        def act(es, env_state, nk):
            """The expert's clean command (stored) and the command executed (with noise)."""
            es_new, action = ex.act(es, env_state)
            live = env_state.done <= 0
            es_new = jax.tree.map(lambda a, b: jnp.where(live, a, b), es_new, es)
            k, joint_rad = nk
            offset = expert.action_noise(k, env_state.info["step"], joint_rad, period)
            return es_new, action, action + offset

        def body(carry, _):  # one environment
            ps, es, nk = carry
            es_new, action, executed = act(es, ps.env, nk)
            rec = record(ps, action)
            ps, _ = pipe.step(ps, executed)
            return (ps, es_new, nk), rec

        def body_batch(carry, _):  # a batch in lock step, time-major records
            ps, es, nk = carry
            es_new, action, executed = jax.vmap(act)(es, ps.env, nk)
            rec = jax.vmap(record)(ps, action)
            ps, _ = pipe.step_batch(ps, executed)
            return (ps, es_new, nk), rec

        def segment(carry):  # one environment, one control step (a length-1 time axis)
            carry, rec = body(carry, None)
            env_state = carry[0].env
            rec = jax.tree.map(lambda x: x[None], rec)
            return carry, rec, (env_state.done > 0, env_state.metrics["success"] > 0)

        def segment_batch(carry):
            carry, rec = jax.lax.scan(body_batch, carry, None, length=self.segment_steps)
            env_state = carry[0].env
            rec = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), rec)  # (B, S, ...)
            return carry, rec, (env_state.done > 0, env_state.metrics["success"] > 0)

        if self.batched:
            self._init = jax.jit(jax.vmap(init, in_axes=(0, None)))
            self._segment = jax.jit(segment_batch, donate_argnums=0)
        else:
            self._init = jax.jit(init)
            self._segment = jax.jit(segment)

    def play(self, keys, episode_steps: int, noise_rad: float = 0.0):
        if self.batched:
            yield from self._play(keys, episode_steps, noise_rad, single=False)
            return
        for j in range(keys.shape[0]):
            for _, ep in self._play(keys[j], episode_steps, noise_rad, single=True):
                yield j, ep

    def _play(self, keys, episode_steps: int, noise_rad: float, single: bool):
        carry = self._init(keys, np.float32(noise_rad))
        n = 1 if single else int(keys.shape[0])
        chunks: list[dict] = []
        pending = set(range(n))
        t = 0
        out = self._segment(carry)
        while pending:
            carry, rec, fin = out
            if not single:
                # The next segment is dispatched before this one's records are fetched, so the
                # device simulates while the host copies and assembles (one extra segment is
                # simulated and dropped when the batch ends).
                out = self._segment(carry)
            rec, fin = jax.device_get((rec, fin))
            if single:
                rec, fin = jax.tree.map(lambda x: np.asarray(x)[None], (rec, fin))
            chunks.append(rec)
            t += self.segment_steps
            for j in sorted(pending):
                if fin[0][j] or t >= episode_steps:
                    pending.discard(j)
                    yield j, self._episode(chunks, fin, j, episode_steps)
            if single and pending:
                out = self._segment(carry)

    @staticmethod
    def _episode(chunks, fin, j, episode_steps):
        done = np.concatenate([c["done"][j] for c in chunks] + [fin[0][j : j + 1]])
        success = np.concatenate([c["success"][j] for c in chunks] + [fin[1][j : j + 1]])
        # Index t of the records is the state after t actions; the last entry is the state
        # after the final segment. The episode ended at the first done state.
        ended = np.where(done[: episode_steps + 1])[0]
        if not len(ended) or not success[ended[0]]:
            return {"success": False}
        t_end = int(ended[0])
        fields = (*STEP_FIELDS, *OPTIONAL_FIELDS)
        steps = {k: np.concatenate([c[k][j] for c in chunks])[:t_end] for k in fields}
        first = chunks[0]
        return {
            "success": True,
            "length": t_end,
            "steps": steps,
            "sound_id": int(first["sound_id"][j, 0]),
            "sound_offset": int(first["sound_offset"][j, 0]),
            "source_pos_start": np.asarray(first["source_pos"][j, 0]).tolist(),
        }


def _folder_bytes(d: Path) -> int:
    return int(sum(f.stat().st_size for f in d.iterdir()))


class _Bar:
    """A rich progress bar of collected episodes, or nothing when not ``enabled``."""

    def __init__(self, enabled: bool, title: str, total: int, done: int):
        self._p = None
        if enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._p = Progress(
                "[progress.description]{task.description}",
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
            )
            self._p.start()
            self._t = self._p.add_task(title, total=total, completed=done)

    def advance(self, n: int = 1):
        if self._p is not None:
            self._p.advance(self._t, n)

    def close(self):
        if self._p is not None:
            self._p.stop()
