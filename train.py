"""S2A2-JAX: collect expert demonstrations, train a policy, evaluate it in parallel, export it.

Examples:
    python train.py                                   # quick preset: the whole loop on a CPU
    python train.py --preset paper --task li --policy act --condition s2a2
    python train.py --stage collect --task li --episodes 200
    python train.py --policy diffusion --model.horizon 32 --audio.map-variant B
    python train.py --stage eval --run-name li_act_s2a2_s0
    python train.py --stage export --run-name li_act_s2a2_s0

``--preset NAME`` (quick, ci, paper) sets consistent defaults; every flag given overrides them.
``--model.*`` sets fields of the policy's config, ``--audio.*`` the arrays, room and front-end.
The stages after training (eval, analyze, export) read the run's saved config; only
``--eval-episodes``, ``--video-episodes``, ``--export-dir``, ``--setup`` (the robot rig's
calibration, for the export), ``--out-dir`` and ``--run-name`` may be given there. Compiled
programs are cached in ``$XDG_CACHE_HOME/s2a2_jax/jax`` (else ``~/.cache/s2a2_jax/jax``);
``S2A2_COMPILATION_CACHE=off`` disables it, a path moves it.
An error of the run (bad input or files, a NaN stop, a full disk) prints one line naming its
cause and exits with 1; ``--debug`` (or ``S2A2_DEBUG=1``) shows the traceback instead.
"""

from __future__ import annotations

import sys


def parse(argv: list[str] | None = None):
    """Parses the command line into a resolved ``RunConfig`` (exits with a message on bad input).

    Stages after training take the run's saved config (``s2a2_jax.workspace.resolve_stage``).
    """
    import tyro

    from s2a2_jax import workspace
    from s2a2_jax.config import RunConfig

    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = tyro.cli(RunConfig, args=argv, description=__doc__)
    try:
        return workspace.resolve_stage(cfg)
    except (ValueError, FileNotFoundError) as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


#: Environment variable that, set to anything but "" or "0", shows the traceback of an error
#: (as ``--debug`` does) instead of the one-line message.
DEBUG_ENV = "S2A2_DEBUG"
#: Errors reported in one line: bad input or files (ValueError: DatasetError, damaged
#: checkpoints, failed export checks), the file system (OSError: disk full, permissions),
#: the run (RuntimeError: NaN stop, XLA out of memory), MemoryError. Anything else is a bug
#: and keeps its traceback.
REPORTED = (ValueError, OSError, RuntimeError, MemoryError)


def main(argv: list[str] | None = None) -> int:
    """Runs the stages; returns the exit code (1 after a reported error, 130 on Ctrl-C).

    ``--debug`` anywhere on the line (or ``S2A2_DEBUG=1``) lets errors raise with their
    traceback.
    """
    import os

    from s2a2_jax import run

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    argv = [a for a in argv if a != "--debug"]
    run.enable_compilation_cache()
    cfg = parse(argv)
    try:
        run.run(cfg)
    except KeyboardInterrupt:
        if debug:
            raise
        print(
            "train.py: interrupted (a rerun resumes collection; --resume resumes training)",
            file=sys.stderr,
        )
        return 130
    except REPORTED as e:
        if debug:
            raise
        print(f"train.py: error: {one_line(e)}", file=sys.stderr)
        print(f"  (--debug or {DEBUG_ENV}=1 shows the traceback)", file=sys.stderr)
        return 1
    return 0


def one_line(e: BaseException) -> str:
    """``"<Type>: <first line of the message>"`` of an exception (its cause's when empty)."""
    msg = str(e).strip() or (str(e.__cause__).strip() if e.__cause__ else "")
    first = msg.splitlines()[0] if msg else "(no message)"
    return f"{type(e).__name__}: {first}"


if __name__ == "__main__":
    raise SystemExit(main())
