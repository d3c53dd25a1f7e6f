"""Carries JAX's persistent compilation cache from one GPU machine to the next.

The offline GPU machine starts bare on each lease, so every program compiles again there (ACT's
paper-preset training step of three seeds with matmul convolutions: 216 s on an H200). A call
can bring back a few files of at most 16 MiB each, and the next call can carry a folder of the
working tree, so:

    python3 benchmarks/compile_cache.py save "$OUT"       # on the machine, at the end of a call
    # here: copy the call's xla_cache.tgz.* into ./.xla_cache/ (ignored by git), carry it
    python3 benchmarks/compile_cache.py restore .xla_cache  # on the next machine, first

``save`` packs the cache folder (``$S2A2_COMPILATION_CACHE``, else ``--cache``) into
``xla_cache.tgz.00``, ``.01``, ... of at most ``--part-mib`` each, at most ``--max-parts``:
when the whole cache does not fit, the largest entries that fit (mostly the programs that take
longest to compile) are kept and the rest left out, as it says. ``restore`` unpacks the parts
into the cache folder, keeping the entries already there. Restore into a folder of the same path as
the one saved: JAX's cache key holds the folder's path (through the XLA autotuning cache it
places inside), and ``benchmarks/device_env.sh`` uses ``/tmp/s2a2_jax_cache`` on every machine
and restores ``./.xla_cache`` there itself. JAX reads an entry only for the same program, JAX
version, compile options and device kind, so a cache from another kind of card costs nothing
but its unpacking.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import tarfile
import tempfile
import zlib
from pathlib import Path

PREFIX = "xla_cache.tgz."
MIB = 1 << 20


def _entries(cache: Path) -> list[list[Path]]:
    """The cache's entries, largest first (ties by name, for a deterministic pack): each the
    files of one program (JAX writes ``<key>-cache`` and its ``<key>-atime`` beside it)."""
    groups: dict[str, list[Path]] = {}
    for p in sorted(cache.rglob("*")):
        if p.is_file() and not p.name.startswith("."):
            key = str(p.relative_to(cache)).removesuffix("-cache").removesuffix("-atime")
            groups.setdefault(key, []).append(p)
    size = lambda g: sum(f.stat().st_size for f in g)
    return [groups[k] for k in sorted(groups, key=lambda k: (-size(groups[k]), k))]


def _pack(cache: Path, entries: list[list[Path]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=6) as tar:
        for f in (f for g in entries for f in g):
            tar.add(f, arcname=str(f.relative_to(cache)))
    return buf.getvalue()


def save(cache: Path, out: Path, part_bytes: int = 15 * MIB, max_parts: int = 2) -> dict:
    """Packs ``cache`` into parts ``out/xla_cache.tgz.NN``; returns what was packed.

    The entries are taken largest first, each that still fits ``part_bytes * max_parts``
    compressed (from its own compressed size; the pack is checked and trimmed). Parts of an earlier
    save in ``out`` are replaced; each part is written to a temporary name and renamed, so a
    killed save leaves no partial part.

    Raises:
        ValueError: ``part_bytes`` or ``max_parts`` below 1, or ``cache`` not a folder.
    """
    if part_bytes < 1 or max_parts < 1:
        raise ValueError(f"part_bytes and max_parts must be >= 1, got {part_bytes} and {max_parts}")
    cache, out = Path(cache), Path(out)
    if not cache.is_dir():
        raise ValueError(f"compilation cache folder {str(cache)!r} does not exist")
    entries = _entries(cache)
    limit = part_bytes * max_parts
    # Each entry's compressed size once (a tar member's header and padding: under 2 KiB), then
    # the largest entries first, each that still fits; packed once, and checked.
    est = [
        len(zlib.compress(b"".join(f.read_bytes() for f in g), 6)) + 2048 * len(g) for g in entries
    ]
    chosen, total = [], 0
    for g, n in zip(entries, est, strict=True):
        if total + n <= limit:
            chosen.append(g)
            total += n
    blob = _pack(cache, chosen) if chosen else b""
    while chosen and len(blob) > limit:
        chosen.pop()
        blob = _pack(cache, chosen) if chosen else b""
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob(PREFIX + "*"):
        old.unlink()
    parts = [blob[i : i + part_bytes] for i in range(0, len(blob), part_bytes)]
    for i, part in enumerate(parts):
        fd, tmp = tempfile.mkstemp(dir=out, prefix=".part")
        with os.fdopen(fd, "wb") as fh:
            fh.write(part)
        os.replace(tmp, out / f"{PREFIX}{i:02d}")
    return {
        "entries": len(chosen),
        "left_out": len(entries) - len(chosen),
        "entry_bytes": sum(f.stat().st_size for g in chosen for f in g),
        "packed_bytes": len(blob),
        "parts": len(parts),
    }


def restore(src: Path, cache: Path) -> dict:
    """Unpacks the parts ``src/xla_cache.tgz.NN`` into ``cache``, keeping entries already
    there; returns how many were added and kept.

    Raises:
        ValueError: no parts in ``src``, or a gap in their numbering (a part missing).
    """
    src, cache = Path(src), Path(cache)
    parts = sorted(src.glob(PREFIX + "*"))
    if not parts:
        raise ValueError(f"no {PREFIX}NN parts in {str(src)!r}")
    want = [f"{PREFIX}{i:02d}" for i in range(len(parts))]
    if [p.name for p in parts] != want:
        raise ValueError(f"parts in {str(src)!r} are {[p.name for p in parts]}, expected {want}")
    blob = b"".join(p.read_bytes() for p in parts)
    cache.mkdir(parents=True, exist_ok=True)
    added = kept = 0
    with tarfile.open(fileobj=io.BytesIO(blob), mode="r:gz") as tar:
        for member in tar.getmembers():
            target = (cache / member.name).resolve()
            if not member.isfile() or cache.resolve() not in target.parents:
                raise ValueError(f"refusing the cache entry {member.name!r} (not a file inside)")
            if target.exists():
                kept += 1
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            data = tar.extractfile(member).read()
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".entry")
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.replace(tmp, target)
            added += 1
    return {"added": added, "kept": kept, "parts": len(parts)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("action", choices=["save", "restore"])
    p.add_argument("folder", help="save: where the parts go; restore: where they are")
    p.add_argument(
        "--cache",
        default=os.environ.get("S2A2_COMPILATION_CACHE", "/tmp/s2a2_jax_cache"),
        help="the compilation cache folder (default $S2A2_COMPILATION_CACHE)",
    )
    p.add_argument("--part-mib", type=int, default=15, help="size of a part (save)")
    p.add_argument("--max-parts", type=int, default=2, help="parts at most (save)")
    a = p.parse_args(argv)
    try:
        if a.action == "save":
            r = save(Path(a.cache), Path(a.folder), a.part_mib * MIB, a.max_parts)
            print(
                f"compilation cache: {r['entries']} entries ({r['entry_bytes'] / MIB:.1f} MiB) "
                f"in {r['parts']} part(s) of {r['packed_bytes'] / MIB:.1f} MiB in {a.folder}"
                + (f"; {r['left_out']} smaller entries left out" if r["left_out"] else "")
            )
        else:
            r = restore(Path(a.folder), Path(a.cache))
            print(f"compilation cache: {r['added']} entries added, {r['kept']} already there")
    except ValueError as e:
        print(f"compile_cache: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
