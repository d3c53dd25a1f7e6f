#!/usr/bin/env bash
# One ladder cell trained and then evaluated by the closed-loop probe alone (one evaluation, not
# the ladder's and the probe's), for a GPU call too short for both:
#
#   bash benchmarks/ladder_probe_gpu.sh OUTDIR TASK CONDITION EPISODES OBS_NOISE [PROBE-ARGS...]
#   e.g. bash benchmarks/ladder_probe_gpu.sh $OUT li oracle_heard 400 0.03 --variants asis --hold
#        STEPS=30000 bash benchmarks/ladder_probe_gpu.sh $OUT li oracle_heard 400 0.1 --variants asis
#        POLICY=diffusion bash benchmarks/ladder_probe_gpu.sh $OUT localization oracle 400 0.1
#
# ACT (or $POLICY, e.g. diffusion) at the ladder's settings (python -m s2a2_jax.ladder's
# run_config: quick preset, 10,000 steps or $STEPS, k = 0.1; li doubles EPISODES), demonstrations
# collected 200 at a time into ./data/ladder_gpu, the run in ./runs/ladder_gpu (a warm machine
# keeps both; a killed call resumes from the last checkpoint). The probe evaluates the run's
# checkpoint on the same 100 fresh scenes as the ladder's evaluation (the `--stage eval` key) with
# the same execution rule for `asis`, so its success rate is the cell's figure; its JSON and the
# run's small records land in OUTDIR/probe_<run name>/ and OUTDIR/runs/<run name>/ (with
# _steps<STEPS> when set; such a run trains in ./runs/ladder_gpu_<STEPS>).
set -uo pipefail
out="${1:?OUTDIR}"
task="${2:?TASK}"
cond="${3:?CONDITION}"
episodes="${4:?EPISODES}"
noise="${5:?OBS_NOISE}"
shift 5
source benchmarks/device_env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv 2>/dev/null
mkdir -p "$out"
rm -f "$out/run_dir.txt"  # written only once training finished: no stale run is probed
python3 - "$task" "$cond" "$episodes" "$noise" "$out/run_dir.txt" "${STEPS:-}" "${POLICY:-act}" \
  <<'EOF' 2>&1 \
  | grep -v -i "warp\|it/s\|s/it" | tail -40
import sys
from pathlib import Path

from s2a2_jax import ladder, run, workspace

task, cond, episodes, noise = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
steps = int(sys.argv[6]) if sys.argv[6] else None
policy = sys.argv[7]
# A run of another step count gets its own folder (a cell's run name does not hold its steps).
out_dir = "runs/ladder_gpu" if steps is None else f"runs/ladder_gpu_{steps}"
lc = ladder.LadderConfig(tasks=(task,), policies=(policy,), conditions=(cond,), episodes=episodes,
                         eval_episodes=100, collect_batch=200, obs_noise=noise, steps=steps,
                         data_dir="data/ladder_gpu", out_dir=out_dir)
cfg = ladder.run_config(lc, task, policy, cond)
run.stage_collect(cfg)
run.stage_train(cfg)
Path(sys.argv[5]).write_text(str(workspace.run_dir(cfg)))
EOF
run_dir=$(cat "$out/run_dir.txt" 2>/dev/null) || { echo "training did not finish" >&2; exit 1; }
name=$(basename "$run_dir")${STEPS:+_steps$STEPS}
mkdir -p "$out/runs/$name"
cp "$run_dir"/*.json "$run_dir"/*.jsonl "$run_dir"/*.png "$out/runs/$name/" 2>/dev/null
python3 benchmarks/probe_closed_loop.py "$run_dir" "$out/probe_$name" "$@" 2>&1 \
  | grep -v -i "warp\|it/s\|s/it"
