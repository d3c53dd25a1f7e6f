"""A trained run evaluated on fresh scenes under other execution rules (the cells of README.md).

    python results/ladder_cpu/2026-12-18/exec_variants.py RUN_DIR EPISODES KEY SPEC [SPEC ...]

KEY: the evaluation key (20000 is the rung's own, ``stage_eval``'s ``20_000 + seed``; 30000 a
second set of scenes). SPEC: ``k:n``, temporal-ensembling coefficient k (``none``: no
ensembling) and actions executed per inference n. Prints ``successes/episodes`` per SPEC.
"""

import dataclasses
import sys
import time

import jax
import numpy as np

from policies import base as pbase
from s2a2_jax import evaluate as ev
from s2a2_jax import run, workspace


def main(argv):
    out, n, key0, specs = argv[0], int(argv[1]), int(argv[2]), argv[3:]
    cfg = workspace.load_run_config(out)
    trained = workspace.load_trained(cfg)
    pipe = run.eval_pipeline(cfg)
    model = trained.model(0)
    for spec in specs:
        coeff, n_steps = spec.split(":")
        pcfg = dataclasses.replace(
            trained.policy_config,
            temporal_ensemble_coeff=None if coeff == "none" else float(coeff),
            n_action_steps=int(n_steps),
        )
        t0 = time.time()
        res = ev.evaluate(
            pipe, pcfg, pbase.split(model), jax.random.key(key0 + cfg.seed),
            n_episodes=n, n_steps=cfg.episode_steps,
        )  # fmt: skip
        k = int(np.asarray(res.success).sum())
        print(f"key {key0} exec {spec}: {k}/{n}  ({time.time() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
