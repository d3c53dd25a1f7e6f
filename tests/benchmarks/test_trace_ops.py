"""The trace ranking: self times on the device's op lane, per call, by family."""

import gzip
import json

import pytest

from benchmarks import trace_ops


def _trace(tmp_path):
    """A GPU-shaped trace: an ``XLA Ops`` lane and a stream lane on the device, a host lane,
    two traced calls; one op nests another (its self time excludes the child)."""
    m = lambda pid, tid, what, name: {
        "ph": "M",
        "pid": pid,
        **({"tid": tid} if tid is not None else {}),
        "name": what,
        "args": {"name": name},
    }
    x = lambda pid, tid, name, ts, dur: {
        "ph": "X",
        "pid": pid,
        "tid": tid,
        "name": name,
        "ts": ts,
        "dur": dur,
    }
    ev = [
        m(1, None, "process_name", "/host:CPU"),
        m(1, 5, "thread_name", "python"),
        m(2, None, "process_name", "/device:GPU:0"),
        m(2, 7, "thread_name", "XLA Ops"),
        m(2, 8, "thread_name", "Stream #13(compute)"),
        x(1, 5, "host_side_work", 0, 1000),  # not a device lane: ignored
        x(2, 8, "sm90_xmma_fprop_implicit_gemm", 0, 900),  # a kernel lane: not the op lane
    ]
    for call in range(2):
        t0 = call * 1000
        ev += [
            x(2, 7, "convolution.3", t0, 300),
            x(2, 7, "loop_add_fusion.1", t0 + 300, 100),
            x(2, 7, "custom-call.2", t0 + 400, 200),  # holds a nested op of 50
            x(2, 7, "copy.4", t0 + 450, 50),
            x(2, 7, "dot.9", t0 + 600, 150),
        ]
    path = tmp_path / "plugins" / "profile" / "run" / "vm.trace.json.gz"
    path.parent.mkdir(parents=True)
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": ev}, f)
    return path


def test_ranks_self_time_per_call_on_the_op_lane(tmp_path):
    _trace(tmp_path)
    tab = trace_ops.op_table(trace_ops.load_events(tmp_path), calls=2)
    assert tab["lanes"] == ["/device:GPU:0 / XLA Ops"]
    got = {r["name"]: (r["us_per_call"], r["family"]) for r in tab["rows"]}
    assert got == {
        "convolution.3": (300, "convolution"),
        "loop_add_fusion.1": (100, "fusion"),
        "custom-call.2": (150, "other"),
        "copy.4": (50, "copy/transpose"),
        "dot.9": (150, "matmul"),
    }
    assert [r["name"] for r in tab["rows"]][0] == "convolution.3"
    assert tab["busy_us_per_call"] == pytest.approx(750)
    assert sum(r["share"] for r in tab["rows"]) == pytest.approx(1.0)
    assert tab["families"]["convolution"] == 300
    text = trace_ops.format_table(tab, top=2)
    assert "convolution.3" in text and "copy.4" not in text
    # The kernel lane by name, when asked.
    kern = trace_ops.op_table(trace_ops.load_events(tmp_path), lane="stream")
    assert [(r["name"], r["family"]) for r in kern["rows"]] == [
        ("sm90_xmma_fprop_implicit_gemm", "convolution")
    ]


def test_refuses_what_it_cannot_rank(tmp_path, capsys):
    _trace(tmp_path)
    trace = trace_ops.load_events(tmp_path)
    with pytest.raises(ValueError, match="--calls must be >= 1, got 0"):
        trace_ops.op_table(trace, calls=0)
    with pytest.raises(ValueError, match="--lane 'tpu': no lane of that name"):
        trace_ops.op_table(trace, lane="tpu")
    host_only = {"traceEvents": [e for e in trace["traceEvents"] if e.get("pid") == 1]}
    with pytest.raises(ValueError, match="no device lanes"):
        trace_ops.op_table(host_only)
    assert trace_ops.main([str(tmp_path / "missing")]) == 2
    assert "no such trace file or folder" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert trace_ops.main([str(empty)]) == 2
    out = tmp_path / "ops.json"
    assert trace_ops.main([str(tmp_path), "--calls", "2", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["rows"][0]["name"] == "convolution.3"


def test_idle_gaps_by_size_on_the_union_of_lanes(tmp_path):
    _trace(tmp_path)
    tab = trace_ops.op_table(trace_ops.load_events(tmp_path), calls=2)
    # The op lane: each call busy from 0 to 750 of its 1,000; the one gap between the calls
    # (250) is the only idle time, the nested op adds none.
    g = tab["gaps"]
    assert g["span_us_per_call"] == pytest.approx(875)
    assert g["idle_us_per_call"] == pytest.approx(125)
    assert g["classes"]["50-1000us"] == {"count_per_call": 0.5, "us_per_call": 125}
    assert "idle between events 0.125 ms" in trace_ops.format_table(tab)
    # Overlapping events (two lanes) leave no gap; each gap lands in its size class.
    ev = lambda ts, te: {"ts": ts, "dur": te - ts}
    g = trace_ops.gap_table([ev(0, 10), ev(11, 20), ev(25, 30), ev(28, 40), ev(2040, 2050)])
    assert g["span_us_per_call"] == 2050
    assert g["idle_us_per_call"] == pytest.approx(1 + 5 + 2000)
    got = {k: c["count_per_call"] for k, c in g["classes"].items() if c["count_per_call"]}
    assert got == {"<2us": 1, "5-10us": 1, ">1000us": 1}
    assert trace_ops.gap_table([])["span_us_per_call"] == 0
