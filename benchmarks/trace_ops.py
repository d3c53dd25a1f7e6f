"""Where a traced program spends its device time: the ops of a ``jax.profiler`` trace, ranked.

Reads the Chrome-format trace (``*.trace.json.gz``) that ``jax.profiler.trace`` writes beside
its ``.xplane.pb`` (``benchmarks/policy_step.py --trace-dir``, ``benchmarks/audio_profile.py
--trace-dir``) and sums the duration of every event on the device's lanes by name: the
``XLA Ops`` lane (one event per HLO op: ``fusion.12``, ``convolution.3``, ``custom-call.7``)
when the trace has one, else the CUDA stream lanes (one event per kernel). Each row gets a
family (convolution, matmul, fusion, reduction, copy/transpose, collective, solver, other) from
its name, so the table says at a glance whether a step is bound by its convolutions or by the
many small elementwise kernels around them. Beside the busy time it measures the idle time
between the lane's events (``gaps``: how many, and how long in all, by size), so a step whose
wall time exceeds its kernels' time shows whether the difference is many short launch gaps
between small kernels or a few long stalls. Nothing here needs TensorBoard or xprof.

Usage::

    python -m benchmarks.trace_ops TRACE_DIR [--top 25] [--lane "XLA Ops"] [--json out.json]

``TRACE_DIR`` is the folder given to ``jax.profiler.trace`` (the newest trace under it is read)
or a ``.trace.json.gz`` file. Times are per traced call when ``--calls N`` says how many calls
the trace holds.
"""

from __future__ import annotations

import argparse
import gzip
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

#: Families by name pattern, first match wins (HLO op names and common CUDA kernel names).
FAMILIES = (
    ("convolution", re.compile(r"convolution|conv_|cudnn|implicit_gemm|wgrad|dgrad|fprop", re.I)),
    ("matmul", re.compile(r"dot|gemm|cublas|cutlass|xmma|sm\d+_|matmul|triton_gemm", re.I)),
    ("solver", re.compile(r"syevj|heevj|syevd|heevd|cusolver|eig|potrf|getrf", re.I)),
    ("collective", re.compile(r"all-reduce|all-gather|reduce-scatter|nccl|collective", re.I)),
    ("reduction", re.compile(r"reduce|argmax|argmin|scan|sort", re.I)),
    ("copy/transpose", re.compile(r"copy|transpose|memcpy|memset|dynamic-update|pad", re.I)),
    ("fusion", re.compile(r"fusion|loop_|input_|triton|kernel", re.I)),
)


def family(name: str) -> str:
    for fam, pat in FAMILIES:
        if pat.search(name):
            return fam
    return "other"


def find_trace(path: str | Path) -> Path:
    """The trace file itself, or the newest ``*.trace.json.gz`` under a folder."""
    p = Path(path)
    if p.is_file():
        return p
    if not p.is_dir():
        raise FileNotFoundError(f"{p}: no such trace file or folder")
    found = sorted(p.rglob("*.trace.json.gz"), key=lambda f: f.stat().st_mtime)
    if not found:
        raise FileNotFoundError(
            f"{p}: no *.trace.json.gz under it (is it the folder given to jax.profiler.trace?)"
        )
    return found[-1]


def load_events(path: str | Path) -> dict:
    with gzip.open(find_trace(path), "rt") as f:
        return json.load(f)


def lanes(trace: dict) -> dict[tuple[int, int], tuple[str, str]]:
    """``(pid, tid) -> (process name, thread name)`` from the trace's metadata events."""
    procs, threads = {}, {}
    for e in trace.get("traceEvents", []):
        if e.get("ph") != "M":
            continue
        if e.get("name") == "process_name":
            procs[e["pid"]] = e.get("args", {}).get("name", "")
        elif e.get("name") == "thread_name":
            threads[(e["pid"], e.get("tid"))] = e.get("args", {}).get("name", "")
    return {k: (procs.get(k[0], ""), v) for k, v in threads.items()}


def pick_lanes(names: dict, lane: str | None = None) -> list[tuple[int, int]]:
    """The lanes to sum: ``lane`` when given (a thread-name substring), else the device's
    ``XLA Ops`` lanes, else its stream lanes (kernels), else every lane of a device process."""
    device = {k: v for k, v in names.items() if v[0].startswith("/device:")}
    known = sorted({f"{p} / {t}" for p, t in names.values()})
    if lane is not None:
        chosen = [k for k, v in names.items() if lane.lower() in v[1].lower()]
        if not chosen:
            raise ValueError(f"--lane {lane!r}: no lane of that name; the trace has: {known}")
        return chosen
    for want in ("xla ops", "stream"):
        chosen = [k for k, v in device.items() if want in v[1].lower()]
        if chosen:
            return chosen
    if device:
        return list(device)
    raise ValueError(f"no device lanes in this trace (a CPU-only trace?); lanes: {known}")


def self_times(events: list[dict]) -> list[tuple[str, float]]:
    """``(name, self time)`` of one lane's complete events: an event's duration less that of
    the events nested inside it (a CPU trace nests each op in its executor's span; a GPU
    ``XLA Ops`` lane has no nesting and keeps every duration whole)."""
    order = sorted(events, key=lambda e: (float(e["ts"]), -float(e.get("dur", 0.0))))
    out: list[list] = []
    stack: list[tuple[float, int]] = []  # (end, index into out) of the open events
    for e in order:
        ts, dur = float(e["ts"]), float(e.get("dur", 0.0))
        while stack and stack[-1][0] <= ts:
            stack.pop()
        if stack:
            out[stack[-1][1]][1] -= dur
        out.append([e["name"], dur])
        stack.append((ts + dur, len(out) - 1))
    return [(n, max(t, 0.0)) for n, t in out]


#: Upper edges (microseconds) of the idle-gap size classes; the last class is open.
GAP_EDGES_US = (2.0, 5.0, 10.0, 50.0, 1000.0)


def gap_table(events: list[dict], calls: int = 1) -> dict:
    """The idle time of a set of lanes between their first event's start and last event's end:
    the union of the events' intervals is taken (events on parallel lanes overlap), and each
    gap between its pieces is put in a size class of :data:`GAP_EDGES_US`. Per call
    (``calls``), like the op times; gaps between traced calls (the host's time between one
    call's end and the next's dispatch) fall in the longest classes."""
    spans = sorted((float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0.0))) for e in events)
    gaps: list[float] = []
    if spans:
        start, end = spans[0]
        for ts, te in spans[1:]:
            if ts > end:
                gaps.append(ts - end)
            end = max(end, te)
        span = end - start
    else:
        span = 0.0
    labels = [f"<{GAP_EDGES_US[0]:g}us"]
    labels += [
        f"{lo:g}-{hi:g}us" for lo, hi in zip(GAP_EDGES_US[:-1], GAP_EDGES_US[1:], strict=True)
    ]
    labels.append(f">{GAP_EDGES_US[-1]:g}us")
    classes = {k: {"count_per_call": 0.0, "us_per_call": 0.0} for k in labels}
    for g in gaps:
        k = labels[sum(g >= e for e in GAP_EDGES_US)]
        classes[k]["count_per_call"] += 1 / calls
        classes[k]["us_per_call"] += g / calls
    return {
        "span_us_per_call": span / calls,
        "idle_us_per_call": sum(gaps) / calls,
        "classes": classes,
    }


def op_table(trace: dict, lane: str | None = None, calls: int = 1) -> dict:
    """Per-name self-time totals on the chosen lanes (``rows``, sorted by time, and their
    ``families``), times in microseconds per call."""
    if calls < 1:
        raise ValueError(f"--calls must be >= 1, got {calls}")
    names = lanes(trace)
    chosen = set(pick_lanes(names, lane))
    per_lane = defaultdict(list)
    for e in trace.get("traceEvents", []):
        if e.get("ph") == "X" and (e.get("pid"), e.get("tid")) in chosen:
            per_lane[(e["pid"], e["tid"])].append(e)
    gaps = gap_table([e for ev in per_lane.values() for e in ev], calls)
    total = defaultdict(float)
    count = defaultdict(int)
    for events in per_lane.values():
        for name, self_us in self_times(events):
            total[name] += self_us
            count[name] += 1
    busy = sum(total.values())
    rows = [
        {
            "name": n,
            "family": family(n),
            "us_per_call": t / calls,
            "count_per_call": count[n] / calls,
            "share": t / busy if busy else 0.0,
        }
        for n, t in sorted(total.items(), key=lambda kv: -kv[1])
    ]
    fams = defaultdict(float)
    for r in rows:
        fams[r["family"]] += r["us_per_call"]
    return {
        "lanes": sorted({f"{names[k][0]} / {names[k][1]}" for k in chosen}),
        "calls": calls,
        "busy_us_per_call": busy / calls,
        "families": dict(sorted(fams.items(), key=lambda kv: -kv[1])),
        "gaps": gaps,
        "rows": rows,
    }


def format_table(tab: dict, top: int = 25) -> str:
    busy = tab["busy_us_per_call"]
    out = [
        f"lanes: {', '.join(tab['lanes'])}",
        f"lane time {busy / 1e3:.3f} ms per call ({tab['calls']} call(s) traced)",
        "",
        "family            ms/call   share",
    ]
    for fam, us in tab["families"].items():
        out.append(f"{fam:<16} {us / 1e3:8.3f}  {us / busy if busy else 0:6.1%}")
    gaps = tab.get("gaps")
    if gaps:
        out += [
            "",
            f"span {gaps['span_us_per_call'] / 1e3:.3f} ms per call, idle between events "
            f"{gaps['idle_us_per_call'] / 1e3:.3f} ms",
            "idle gaps        n/call   ms/call",
        ]
        for k, c in gaps["classes"].items():
            out.append(f"{k:<14} {c['count_per_call']:8.1f}  {c['us_per_call'] / 1e3:8.3f}")
    out += ["", f"top {top} ops              ms/call   share   n/call  family"]
    for r in tab["rows"][:top]:
        name = r["name"] if len(r["name"]) <= 40 else r["name"][:37] + "..."
        out.append(
            f"{name:<40} {r['us_per_call'] / 1e3:8.3f}  {r['share']:6.1%}  "
            f"{r['count_per_call']:6.1f}  {r['family']}"
        )
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trace", help="trace folder (given to jax.profiler.trace) or .trace.json.gz")
    ap.add_argument("--top", type=int, default=25, help="rows to print")
    ap.add_argument("--lane", default=None, help="sum this lane (thread-name substring)")
    ap.add_argument("--calls", type=int, default=1, help="calls the trace holds (per-call times)")
    ap.add_argument("--json", default=None, help="also write the table here")
    a = ap.parse_args(argv)
    try:
        tab = op_table(load_events(a.trace), a.lane, a.calls)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_table(tab, a.top))
    if a.json:
        Path(a.json).write_text(json.dumps(tab, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
