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
``--eval-episodes``, ``--video-episodes``, ``--export-dir``, ``--out-dir`` and ``--run-name`` may
be given there. Compiled programs are cached in ``$XDG_CACHE_HOME/s2a2_jax/jax`` (else
``~/.cache/s2a2_jax/jax``); ``S2A2_COMPILATION_CACHE=off`` disables it, a path moves it.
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


def main(argv: list[str] | None = None) -> int:
    from s2a2_jax import run

    run.enable_compilation_cache()
    cfg = parse(argv)
    run.run(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
