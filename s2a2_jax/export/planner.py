"""The robot's control loop around a loaded policy: chunk execution with asynchronous planning,
and the audio features updated from a source on their own thread.

Usage at 30 Hz::

    policy = S2A2Policy.from_exported("export/", chunk_steps=ROBOT_CHUNK_STEPS)
    policy.attach_source(FileSource(wav, setup, window_s=1.0, realtime=True))  # or LiveSource
    with AudioThread(policy), ChunkExecutor(policy, lead_steps=8) as ex:
        while True:
            action = ex.step({"rgb": frames, "state": state})   # never waits for a plan

:class:`ChunkExecutor` executes ``chunk_steps`` actions of each chunk. With ``asynchronous``
(the default) the next chunk is planned on a worker thread from the observation ``lead_steps``
before the current chunk's end; it takes over at that end, time-aligned (its action for *now*,
skipping the ones whose time has passed while it was planned). A plan still running at the end
is *late*: the executor keeps executing the tail of the current chunk (its actions beyond
``chunk_steps``) and counts it; past the end of the chunk it repeats the last action and counts
the step. The first chunk of an episode is planned synchronously. With ``asynchronous=False``
it is the synchronous chunk execution of the paper (plan, execute ``chunk_steps``, plan...).

Imports torch only through the runner (no jax until the front-end runs).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np


@dataclasses.dataclass
class ExecutorStats:
    """Counters of a :class:`ChunkExecutor` (since its last :meth:`ChunkExecutor.reset`).

    Attributes:
        steps: actions returned.
        plans: chunks planned (the synchronous first ones included).
        late_plans: plans still running when the current chunk's ``chunk_steps`` ran out.
        tail_steps: actions taken from a chunk's tail (beyond ``chunk_steps``) while late.
        held_steps: steps that repeated a chunk's last action (the whole chunk used up).
        plan_latency_s: wall-clock seconds of every plan (submission to result).
    """

    steps: int = 0
    plans: int = 0
    late_plans: int = 0
    tail_steps: int = 0
    held_steps: int = 0
    plan_latency_s: list = dataclasses.field(default_factory=list)

    def as_dict(self) -> dict:
        """The counters, with the plan latency's mean / p99 / max in milliseconds."""
        lat = np.asarray(self.plan_latency_s, np.float64) * 1e3
        out = {k: v for k, v in dataclasses.asdict(self).items() if k != "plan_latency_s"}
        if lat.size:
            out.update(
                plan_ms_mean=float(lat.mean()),
                plan_ms_p99=float(np.percentile(lat, 99)),
                plan_ms_max=float(lat.max()),
            )
        return out


class ChunkExecutor:
    """Chunk execution of a :class:`~s2a2_jax.export.runner.S2A2Policy` (see module docstring).

    Args:
        policy: the loaded policy (its ``chunk_steps`` is the default).
        chunk_steps: actions executed per chunk before the next takes over.
        lead_steps: with ``asynchronous``, steps before the chunk's end at which the next plan
            starts (its latency budget: ``lead_steps`` control periods).
        asynchronous: plan on a worker thread (else synchronously, as the paper).

    Raises:
        ValueError: ``chunk_steps`` beyond the chunk, or ``lead_steps`` not in
            ``0..chunk_steps - 1``.
    """

    def __init__(
        self,
        policy,
        chunk_steps: int | None = None,
        lead_steps: int = 5,
        asynchronous: bool = True,
    ):
        cfg = policy.cfg
        self.policy = policy
        self.start = int(cfg["exec_start"])
        self.length = int(cfg["horizon"]) - self.start
        self.chunk_steps = int(policy.chunk_steps if chunk_steps is None else chunk_steps)
        if not 1 <= self.chunk_steps <= self.length:
            raise ValueError(f"chunk_steps={self.chunk_steps} must be in 1..{self.length}")
        if not 0 <= int(lead_steps) < self.chunk_steps:
            raise ValueError(f"lead_steps={lead_steps} must be in 0..{self.chunk_steps - 1}")
        self.lead_steps = int(lead_steps)
        self.asynchronous = bool(asynchronous)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="s2a2-plan") if asynchronous else None
        self.reset()

    def reset(self) -> None:
        """Starts an episode (the policy's history and the counters too); waits for a plan in
        flight."""
        pending = getattr(self, "_pending", None)
        if pending is not None:
            pending[1].result()
        self.policy.reset()
        self.stats = ExecutorStats()
        self.t = 0
        self._chunk: np.ndarray | None = None
        self._t0 = 0
        self._pending: tuple[int, Future] | None = None
        self._late = False

    def close(self) -> None:
        """Stops the worker thread (after the plan in flight)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)

    def __enter__(self) -> ChunkExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _plan(self, hist) -> np.ndarray:
        t = time.perf_counter()
        chunk = self.policy.predict_chunk(hist)[0, self.start :].numpy()
        self.stats.plan_latency_s.append(time.perf_counter() - t)
        self.stats.plans += 1
        return chunk

    def step(self, obs: dict) -> np.ndarray:
        """One control step: observations in (as ``S2A2Policy.select_action``), the action
        (d_action,) float32 out, without waiting for a plan (but the first of an episode)."""
        hist = self.policy.observe(obs)
        t = self.t
        if self._chunk is None:
            self._chunk, self._t0 = self._plan(hist), t
        elif self.t - self._t0 >= self.chunk_steps:
            self._take_over(hist, t)
        age = t - self._t0
        if (
            self.asynchronous
            and self._pending is None
            and age >= self.chunk_steps - self.lead_steps
        ):
            self._pending = (t, self._pool.submit(self._plan, hist))
        if age >= self.length:
            self.stats.held_steps += 1
        elif age >= self.chunk_steps:
            self.stats.tail_steps += 1
        self.stats.steps += 1
        self.t += 1
        return np.asarray(self._chunk[min(age, self.length - 1)], np.float32)

    def _take_over(self, hist, t: int) -> None:
        if not self.asynchronous:
            self._chunk, self._t0 = self._plan(hist), t
            return
        if self._pending is None:  # lead_steps 0 on the first step past a chunk's end
            self._pending = (t, self._pool.submit(self._plan, hist))
        t_obs, fut = self._pending
        if fut.done():
            self._chunk, self._t0 = fut.result(), t_obs
            self._pending, self._late = None, False
        elif not self._late:
            self._late = True
            self.stats.late_plans += 1


class AudioThread:
    """Keeps a policy's acoustic features current from its attached source, on a thread.

    ``source.read_window()`` (waits for the next hop) and ``policy.update_audio`` in a loop until
    stopped or the source ends (a replay; ``ended`` is set); an error in the front-end is counted
    in ``errors`` and the loop goes on (the policy keeps its last features).
    ``update_latency_s`` holds the front-end time of every update.

    Args:
        policy: an ``S2A2Policy`` with a source attached.
        timeout_s: passed to ``read_audio``.
    """

    def __init__(self, policy, timeout_s: float | None = None):
        if policy.source is None:
            raise ValueError("the policy has no audio source attached (attach_source first)")
        self.policy = policy
        self.timeout_s = timeout_s
        self.updates = 0
        self.errors = 0
        self.last_error: str | None = None
        self.update_latency_s: list[float] = []
        self.ended = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="s2a2-audio", daemon=True)

    def _run(self) -> None:
        source = self.policy.source
        with source:
            while not self._stop.is_set():
                try:
                    window, _ = source.read_window(self.timeout_s)
                except EOFError:
                    break
                t = time.perf_counter()
                try:
                    self.policy.update_audio(window)
                except Exception as e:  # noqa: BLE001 - the control loop must not die
                    self.errors += 1
                    self.last_error = f"{type(e).__name__}: {e}"
                    continue
                self.update_latency_s.append(time.perf_counter() - t)
                self.updates += 1
        self.ended.set()

    def start(self) -> AudioThread:
        """Starts the thread; returns self."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stops after the current update."""
        self._stop.set()
        self._thread.join(timeout=10.0)

    def __enter__(self) -> AudioThread:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
