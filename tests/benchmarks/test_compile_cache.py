"""The compilation cache carried between machines: packed under a size limit, the largest
entries first, and unpacked into a fresh cache that JAX then reads instead of compiling."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from benchmarks import compile_cache as cc

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _fake_cache(folder, sizes):
    """Incompressible entries ``k<i>-cache`` of the given sizes, each with its ``-atime``."""
    rng = np.random.default_rng(0)
    folder.mkdir()
    for i, n in enumerate(sizes):
        (folder / f"k{i}-cache").write_bytes(rng.bytes(n))
        (folder / f"k{i}-atime").write_bytes(b"12345678")


def test_save_keeps_the_largest_entries_that_fit_and_restore_adds_them(tmp_path):
    kib = 1024
    _fake_cache(tmp_path / "cache", [10 * kib, 40 * kib, 30 * kib])
    out = tmp_path / "out"
    r = cc.save(tmp_path / "cache", out, part_bytes=32 * kib, max_parts=2)
    # 40 + 30 KiB of random bytes do not fit 64 KiB compressed; 40 + 10 do
    assert (r["entries"], r["left_out"], r["parts"]) == (2, 1, 2)
    assert sorted(p.name for p in out.iterdir()) == ["xla_cache.tgz.00", "xla_cache.tgz.01"]
    assert (out / "xla_cache.tgz.00").stat().st_size == 32 * kib
    restored = tmp_path / "fresh"
    assert cc.restore(out, restored) == {"added": 4, "kept": 0, "parts": 2}
    assert sorted(p.name for p in restored.iterdir()) == [
        "k0-atime",
        "k0-cache",
        "k1-atime",
        "k1-cache",
    ]
    assert (restored / "k1-cache").read_bytes() == (tmp_path / "cache" / "k1-cache").read_bytes()
    assert cc.restore(out, restored)["kept"] == 4  # entries already there are kept
    # everything fits a larger budget: one part, a new save replacing the old parts
    r = cc.save(tmp_path / "cache", out, part_bytes=200 * kib, max_parts=1)
    assert (r["entries"], r["left_out"], r["parts"]) == (3, 0, 1)
    assert [p.name for p in out.iterdir()] == ["xla_cache.tgz.00"]


def test_bad_input_is_named(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        cc.save(tmp_path / "nope", tmp_path / "out")
    with pytest.raises(ValueError, match="max_parts must be >= 1, got 1024 and 0"):
        cc.save(tmp_path, tmp_path / "out", part_bytes=1024, max_parts=0)
    with pytest.raises(ValueError, match="no xla_cache.tgz.NN parts"):
        cc.restore(tmp_path, tmp_path / "c")
    _fake_cache(tmp_path / "cache", [4096, 4096])
    cc.save(tmp_path / "cache", tmp_path / "out", part_bytes=2048, max_parts=8)
    (tmp_path / "out" / "xla_cache.tgz.01").unlink()
    with pytest.raises(ValueError, match="expected"):
        cc.restore(tmp_path / "out", tmp_path / "c")
    assert cc.main(["restore", str(tmp_path / "empty")]) == 2


_COMPILE = """
import json, sys
from s2a2_jax.run import CompileStats, enable_compilation_cache
enable_compilation_cache(sys.argv[1])
import jax, jax.numpy as jnp
with CompileStats() as s:
    f = jax.jit(lambda x: jnp.sin(x) @ x.T + jnp.cumsum(x, axis=0))
    f(jnp.ones((64, 64))).block_until_ready()
print(json.dumps(s.as_dict()))
"""


def _compile_in(cache):
    env = dict(os.environ, PYTHONPATH=ROOT)
    run = subprocess.run(
        [sys.executable, "-c", _COMPILE, str(cache)], capture_output=True, text=True, env=env
    )
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_a_carried_cache_is_read_by_a_fresh_process(tmp_path):
    """Packed, removed (a new machine) and unpacked at the same path (JAX's cache key holds
    the folder's path): the next process reads the program instead of compiling it."""
    import shutil

    cache = tmp_path / "s2a2_jax_cache"
    first = _compile_in(cache)
    assert first["compiles"] >= 1 and first["cache_hits"] == 0
    r = cc.save(cache, tmp_path / "out")
    assert r["entries"] >= 1 and r["left_out"] == 0
    shutil.rmtree(cache)
    assert _compile_in(tmp_path / "elsewhere")["cache_hits"] == 0  # an empty cache: compiled
    cc.restore(tmp_path / "out", cache)
    assert _compile_in(cache)["cache_hits"] >= 1
