"""The script that ran the diagnosis cells of this folder (as it ran; before ``--lr-schedule``
existed it set the schedule by wrapping ``RunConfig.policy_config``, with a 200-step warm-up where
``--lr-schedule cosine`` now warms up over 5% of the steps).

    NEP=100 DD=/tmp/ladder5/data python results/ladder_cpu/diagnosis/cell.py \
        abs100_cos_d0_10k 10000 0.0 cosine 5.0 localization act oracle

Arguments: run name, steps, ACT dropout, schedule, lr scale, task, policy, condition; NEP the
demonstrations, DD the data folder. ``python -m s2a2_jax.ladder --episodes 100`` runs the same
cell (settings in ``s2a2_jax.ladder.POLICY_SETTINGS``).
"""

import dataclasses
import os
import sys
import time

from s2a2_jax import config as C
from s2a2_jax import ladder, run

name, steps, dropout = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
sched, lrs = sys.argv[4], float(sys.argv[5])
task = sys.argv[6] if len(sys.argv) > 6 else "localization"
policy = sys.argv[7] if len(sys.argv) > 7 else "act"
cond = sys.argv[8] if len(sys.argv) > 8 else "oracle"
lc = ladder.LadderConfig(
    tasks=(task,),
    policies=(policy,),
    conditions=(cond,),
    episodes=int(os.environ.get("NEP", "40")),
    eval_episodes=20,
    data_dir=os.environ.get("DD", "/tmp/ladder2/data"),
    out_dir="/tmp/exp",
)
cfg = ladder.run_config(lc, task, policy, cond)
model = dataclasses.replace(cfg.model, dropout=dropout) if policy == "act" else cfg.model
cfg = dataclasses.replace(cfg, run_name=name, steps=steps, lr_scale=lrs, val_every=250, model=model)
orig = C.RunConfig.policy_config


def pc(self, norm_stats=None):
    p = orig(self, norm_stats)
    if sched != "preset":
        opt = dataclasses.replace(p.optimizer, schedule=sched, warmup_steps=200)
        p = dataclasses.replace(p, optimizer=opt)
    return p


C.RunConfig.policy_config = pc
t = time.time()
run.stage_collect(cfg)
run.stage_train(cfg)
t1 = time.time()
s = run.stage_eval(cfg)
print("RESULT", name, s["success_rate_mean"], "train_s", t1 - t, "eval_s", s["eval_seconds"])
