"""Chunk execution with asynchronous planning: time-aligned take-over, late plans keep executing
the current chunk's tail, nothing ever waits for a plan after the first."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from s2a2_jax.export.planner import ChunkExecutor  # noqa: E402


class FakePolicy:
    """Chunk planned from the observation of step t: action i is t + i (so a time-aligned
    executor returns action == step at every step). ``delay_s`` makes plans slow; ``gate``
    holds a plan until set."""

    def __init__(self, horizon=40, chunk_steps=10, delay_s=0.0):
        self.cfg = {"exec_start": 0, "horizon": horizon}
        self.chunk_steps = chunk_steps
        self.delay_s = delay_s
        self.gate = threading.Event()
        self.gate.set()

    def reset(self):
        pass

    def observe(self, obs):
        return {"t": torch.tensor([[float(obs["t"])]])}

    def predict_chunk(self, hist):
        self.gate.wait()
        time.sleep(self.delay_s)
        t0 = float(hist["t"][0, -1])
        h = self.cfg["horizon"]
        return (t0 + torch.arange(h, dtype=torch.float32))[None, :, None].repeat(1, 1, 2)


def _run(ex, n, period_s=0.0):
    out = []
    for t in range(n):
        out.append(ex.step({"t": t})[0])
        time.sleep(period_s)
    return np.array(out)


def test_synchronous_chunk_execution():
    ex = ChunkExecutor(FakePolicy(chunk_steps=10), asynchronous=False)
    acts = _run(ex, 35)
    np.testing.assert_array_equal(acts, np.arange(35))
    assert ex.stats.plans == 4 and ex.stats.late_plans == 0


def test_async_on_time_plans_are_time_aligned():
    with ChunkExecutor(FakePolicy(chunk_steps=10), lead_steps=4) as ex:
        acts = _run(ex, 45, period_s=0.005)
    np.testing.assert_array_equal(acts, np.arange(45))
    assert ex.stats.plans >= 5 and ex.stats.late_plans == 0 and ex.stats.tail_steps == 0


def test_late_plan_executes_the_tail_without_stalling():
    pol = FakePolicy(horizon=25, chunk_steps=10)
    with ChunkExecutor(pol, lead_steps=2) as ex:
        acts = [ex.step({"t": t})[0] for t in range(1)]
        pol.gate.clear()  # every later plan hangs until released
        t0 = time.perf_counter()
        acts += [ex.step({"t": t})[0] for t in range(1, 30)]
        loop_s = time.perf_counter() - t0
        assert loop_s < 0.5  # no step waited for the hung plan
        assert ex.stats.late_plans == 1
        assert ex.stats.tail_steps == 15 and ex.stats.held_steps == 5
        # the tail stays time-aligned; past the chunk the last action is held
        np.testing.assert_array_equal(acts[:25], np.arange(25))
        np.testing.assert_array_equal(acts[25:], 24)
        pol.gate.set()
        time.sleep(0.05)
        a = ex.step({"t": 30})[0]
        assert a == 30  # the late plan (from step 8) took over, aligned to now
    with pytest.raises(ValueError, match="lead_steps"):
        ChunkExecutor(FakePolicy(chunk_steps=10), lead_steps=10)
