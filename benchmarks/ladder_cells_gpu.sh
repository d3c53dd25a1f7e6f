#!/usr/bin/env bash
# Several ladder cells of one task trained side by side on one GPU, each then evaluated by the
# closed-loop probe (as benchmarks/ladder_probe_gpu.sh does for one cell):
#
#   bash benchmarks/ladder_cells_gpu.sh OUTDIR TASK EPISODES OBS_NOISE CONDITION... [-- PROBE-ARGS...]
#   e.g. STEPS=20000 bash benchmarks/ladder_cells_gpu.sh $OUT li 100 0.1 oracle_heard oracle \
#            -- --variants asis
#
# The demonstrations are collected first, one condition after the other with the whole GPU
# (conditions that read the same dataset find it complete and skip); then every cell trains
# and is probed in its own process, each given an equal share of the GPU's memory. The ACT
# `quick` step at the ladder's batch leaves most of the GPU idle, so two cells side by side take
# little longer than one. $POLICY (default act) names the policy. Each cell's probe lands in
# OUTDIR/<task>_<condition>/ as ladder_probe_gpu.sh writes it, the run's small records in
# OUTDIR/runs/<run name>/, its log in OUTDIR/log_<task>_<condition>.txt, so two tasks can share
# one OUTDIR: two calls side by side, each started with XLA_PYTHON_CLIENT_MEM_FRACTION=0.45
# (source benchmarks/device_env.sh once before, so they do not install the wheels together).
set -uo pipefail
out="${1:?OUTDIR}"
task="${2:?TASK}"
episodes="${3:?EPISODES}"
noise="${4:?OBS_NOISE}"
shift 4
source benchmarks/device_env.sh
split_conditions OBS_NOISE "$@" || exit 2
mkdir -p "$out"
for cond in "${CONDS[@]}"; do
  python3 - "$task" "$cond" "$episodes" "$noise" "${POLICY:-act}" <<'EOF' 2>&1 | grep -v -i "warp\|it/s\|s/it" | tail -5
import sys

from s2a2_jax import ladder, run

task, cond, episodes, noise = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
policy = sys.argv[5]
lc = ladder.LadderConfig(tasks=(task,), policies=(policy,), conditions=(cond,), episodes=episodes,
                         eval_episodes=100, collect_batch=200, obs_noise=noise,
                         data_dir="data/ladder_gpu")
run.stage_collect(ladder.run_config(lc, task, policy, cond))
EOF
done
share_gpu_memory "${#CONDS[@]}"
pids=()
for cond in "${CONDS[@]}"; do
  bash benchmarks/ladder_probe_gpu.sh "$out/${task}_$cond" "$task" "$cond" "$episodes" "$noise" \
    "${PROBE_ARGS[@]}" \
    > "$out/log_${task}_$cond.txt" 2>&1 &
  pids+=($!)
done
rc=0
for pid in "${pids[@]}"; do wait "$pid" || rc=1; done
# The runs' records one level up (OUTDIR/runs/<run name>/): the device returns two levels only.
mkdir -p "$out/runs"
for cond in "${CONDS[@]}"; do
  cell="$out/${task}_$cond"
  mv "$cell/runs/"* "$out/runs/" 2>/dev/null && rmdir "$cell/runs"
  echo "== $task $cond"; tail -25 "$out/log_${task}_$cond.txt"
done
exit $rc
