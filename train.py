"""S2A2-JAX: collect expert demonstrations, train a policy, evaluate it in parallel, export it.

Examples:
    python train.py                                   # quick preset: the whole loop on a CPU
    python train.py --preset paper --task li --policy act --condition s2a2
    python train.py --stage collect --task li --episodes 200
    python train.py --stage eval --run-name li_act_s2a2_s0
    python train.py --stage export --run-name li_act_s2a2_s0

``--preset NAME`` (quick, ci, paper) sets consistent defaults; every other flag overrides them.
"""

from __future__ import annotations

import sys


def _split_preset(argv: list[str]) -> tuple[str, list[str]]:
    """Removes ``--preset X`` / ``--preset=X`` from argv and returns (name, rest)."""
    name, rest, i = "quick", [], 0
    while i < len(argv):
        a = argv[i]
        if a == "--preset":
            if i + 1 >= len(argv):
                raise ValueError("--preset needs a value (quick, ci, paper)")
            name, i = argv[i + 1], i + 2
            continue
        if a.startswith("--preset="):
            name = a.split("=", 1)[1]
        else:
            rest.append(a)
        i += 1
    return name, rest


def _peek(argv: list[str], flag: str) -> str | None:
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return None


def _check_flags(argv: list[str]) -> None:
    """Rejects unknown ``--flags`` with the list of valid ones and the closest match."""
    import dataclasses
    import difflib

    from s2a2_jax.config import RunConfig

    valid = ["--help", "-h"]
    for f in dataclasses.fields(RunConfig):
        flag = "--" + f.name.replace("_", "-")
        valid.append(flag)
        if f.type in ("bool", bool):
            valid.append("--no-" + f.name.replace("_", "-"))
    for a in argv:
        if not a.startswith("--"):
            continue
        flag = a.split("=", 1)[0]
        if flag not in valid:
            close = difflib.get_close_matches(flag, valid, n=1)
            hint = f" Did you mean {close[0]}?" if close else ""
            raise ValueError(f"unknown flag {flag}.{hint} Valid flags: {' '.join(valid)}")


def parse(argv: list[str] | None = None):
    """Parses the command line into a ``RunConfig`` (exits with a message on bad input)."""
    import tyro

    from s2a2_jax.config import RunConfig, preset

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        name, rest = _split_preset(argv)
        overrides = {}
        for flag, field in (("--task", "task"), ("--policy", "policy")):
            v = _peek(rest, flag)
            if v is not None:
                overrides[field] = v
        _check_flags(rest)
        base = preset(name, **overrides)
        return tyro.cli(RunConfig, default=base, args=rest, description=__doc__)
    except ValueError as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv: list[str] | None = None) -> int:
    cfg = parse(argv)
    from s2a2_jax.run import run

    run(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
