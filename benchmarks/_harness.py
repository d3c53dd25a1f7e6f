"""Shared benchmark helpers: honest timing of jitted functions, device facts, tables and JSON.

Timing rules: the first call (compile + first run) is timed separately and reported as
``compile_s``; every later call is synchronised with ``jax.block_until_ready`` and the median of
``n_repeat`` runs is reported with the 10th and 90th percentiles (the machines are noisy: quote
medians and ratios, never single runs).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(os.environ.get("S2A2_BENCH_DIR", Path(__file__).resolve().parent / "results"))


def _block(x):
    import jax

    return jax.block_until_ready(x)


def _percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    if len(s) == 1:
        return s[0]
    pos = (len(s) - 1) * q
    lo, hi = int(pos), min(int(pos) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def time_fn(
    fn: Callable,
    *args,
    n_repeat: int = 10,
    n_warmup: int = 1,
    min_time_s: float = 0.0,
    sync: bool = True,
    **kwargs,
) -> dict[str, Any]:
    """Times ``fn(*args, **kwargs)``.

    Args:
        fn: the function (usually jitted). Its output is blocked on when ``sync``.
        n_repeat: timed runs after warm-up (at least 1).
        n_warmup: untimed runs after the first (compiling) call.
        min_time_s: keep repeating until at least this much time was measured.
        sync: call ``jax.block_until_ready`` on the output (set False for host-only functions).

    Returns:
        ``{"compile_s", "median_s", "p10_s", "p90_s", "mean_s", "runs"}``; ``compile_s`` is the
        wall time of the first call (compilation plus one execution).
    """
    if n_repeat < 1:
        raise ValueError(f"n_repeat must be >= 1, got {n_repeat}")
    done = _block if sync else (lambda x: x)
    t0 = time.perf_counter()
    done(fn(*args, **kwargs))
    compile_s = time.perf_counter() - t0
    for _ in range(max(0, n_warmup)):
        done(fn(*args, **kwargs))
    times: list[float] = []
    while len(times) < n_repeat or sum(times) < min_time_s:
        t = time.perf_counter()
        done(fn(*args, **kwargs))
        times.append(time.perf_counter() - t)
        if len(times) > 10_000:
            break
    return {
        "compile_s": compile_s,
        "median_s": statistics.median(times),
        "p10_s": _percentile(times, 0.1),
        "p90_s": _percentile(times, 0.9),
        "mean_s": statistics.fmean(times),
        "runs": len(times),
    }


def device_info() -> dict[str, Any]:
    """Device kind, platform, count, jax/jaxlib versions, Python and host facts."""
    info: dict[str, Any] = {
        "python": platform.python_version(),
        "host": platform.node(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
    }
    try:
        import jax
        import jaxlib

        devs = jax.devices()
        info.update(
            jax=jax.__version__,
            jaxlib=jaxlib.__version__,
            backend=jax.default_backend(),
            device_kind=devs[0].device_kind,
            device_count=len(devs),
        )
    except Exception as e:  # pragma: no cover - reported, not fatal
        info["jax_error"] = repr(e)
    return info


def device_label() -> str:
    """A short label such as ``'gpu:NVIDIA H100 80GB HBM3 x1'``."""
    i = device_info()
    return f"{i.get('backend', '?')}:{i.get('device_kind', '?')} x{i.get('device_count', '?')}"


def write_json(name: str, payload: dict[str, Any]) -> Path:
    """Writes ``payload`` plus device facts to ``benchmarks/results/<name>.json`` (atomically)."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    out = RESULTS_DIR / f"{name}.json"
    data = {
        "benchmark": name,
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "device": device_info(),
        **payload,
    }
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default))
    os.replace(tmp, out)
    print(f"wrote {out}")
    return out


def _json_default(o):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(o)


def _fmt(v) -> str:
    if isinstance(v, float):
        if v == 0 or 1e-3 <= abs(v) < 1e6:
            return f"{v:,.4g}" if abs(v) < 1000 else f"{v:,.0f}"
        return f"{v:.3e}"
    return str(v)


def print_table(title: str, columns: list[str], rows: list[list[Any]]) -> None:
    """Prints a table with rich when available, else as aligned text."""
    try:
        from rich.console import Console
        from rich.table import Table

        t = Table(title=f"{title}  [{device_label()}]")
        for c in columns:
            t.add_column(c, justify="right")
        for r in rows:
            t.add_row(*[_fmt(v) for v in r])
        Console().print(t)
    except ImportError:  # pragma: no cover
        print(f"{title}  [{device_label()}]")
        w = [max(len(c), *(len(_fmt(r[i])) for r in rows)) for i, c in enumerate(columns)]
        print("  ".join(c.rjust(n) for c, n in zip(columns, w, strict=True)))
        for r in rows:
            print("  ".join(_fmt(v).rjust(n) for v, n in zip(r, w, strict=True)))


def parse_policies(text: str) -> list[str]:
    """Parses ``"act,pi0"`` into policy names, refusing an unknown one (names the allowed)."""
    import policies

    names = [n for n in text.split(",") if n.strip()]
    for n in names:
        if n not in policies.names():
            raise ValueError(f"--policies: unknown policy {n!r} (allowed: {policies.names()})")
    if not names:
        raise ValueError(f"--policies must name at least one policy, got {text!r}")
    return names


def parse_batches(text: str) -> list[int]:
    """Parses ``"1,8,64"`` into ``[1, 8, 64]`` with a clear error."""
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as e:
        raise ValueError(f"--batches must be comma-separated integers, got {text!r}") from e
    if not out or any(b < 1 for b in out):
        raise ValueError(f"--batches must list positive integers, got {text!r}")
    return out
