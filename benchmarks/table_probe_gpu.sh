#!/usr/bin/env bash
# Results-table cells of one task trained side by side on one GPU at the table's budget, one seed
# each, then evaluated by the closed-loop probe, whose carry summary tells how each failure ends
# (never lifted, dropped on the way, held above a box, placed in the wrong box):
#
#   bash benchmarks/table_probe_gpu.sh OUTDIR TASK CONDITION... [-- PROBE-ARGS...]
#   e.g. bash benchmarks/table_probe_gpu.sh $OUT identification wo_spat baseline s2a2 \
#            -- --variants asis
#
# The budget is benchmarks/reproduce_table.sh's (100 demonstrations of 400 steps at 64 px, ACT
# `quick`, 5,000 steps at batch 32, lr x 3 cosine, k = 0.1; EPISODES, STEPS, SIZE override it)
# with one seed instead of three (the probe evaluates one model). The demonstrations are collected
# once with the whole GPU into ./data/repro (the table's own datasets); every cell then trains in
# its own process with an equal share of the GPU's memory into ./runs/repro_probe/<task>_act_<condition>
# (resumed from its newest checkpoint when the call is repeated on a warm machine) and is probed
# into OUTDIR/probe_<task>_act_<condition>/; its small records land in OUTDIR/runs/, its log in
# OUTDIR/log_<condition>.txt.
set -uo pipefail
out="${1:?OUTDIR}"
task="${2:?TASK}"
shift 2
source benchmarks/device_env.sh
split_conditions TASK "$@" || exit 2
export S2A2_COMMIT="${S2A2_COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || echo unknown)}"
nvidia-smi --query-gpu=name,memory.total --format=csv 2>/dev/null
mkdir -p "$out"
EPISODES="${EPISODES:-100}" STEPS="${STEPS:-5000}" SIZE="${SIZE:-64}"
BUDGET=(--preset quick --task "$task" --policy act --episodes "$EPISODES"
        --collect-batch "$EPISODES" --episode-steps 400 --image-size "$SIZE" --steps "$STEPS"
        --batch-size 32 --lr-scale 3 --lr-schedule cosine --n-seeds 1 --eval-episodes 100
        --video-episodes 0 --log-every 250
        --checkpoint-every "$(( STEPS / 4 > 250 ? STEPS / 4 : 250 ))"
        --model.temporal-ensemble-coeff "${ENSEMBLE:-0.1}" --resume
        --data-dir data/repro --out-dir runs/repro_probe)
python3 train.py --stage collect "${BUDGET[@]}" --condition "${CONDS[0]}" 2>&1 \
  | grep -v -i "warp\|it/s\|s/it" | tail -5
share_gpu_memory "${#CONDS[@]}"
pids=()
for cond in "${CONDS[@]}"; do
  name="${task}_act_${cond}"
  (
    python3 train.py --stage train "${BUDGET[@]}" --condition "$cond" --run-name "$name" 2>&1 \
      | grep -v -i "warp\|it/s\|s/it" | tail -8 || { echo "training failed" >&2; exit 1; }
    run_dir="runs/repro_probe/$name"
    mkdir -p "$out/runs/$name"
    cp "$run_dir"/*.json "$run_dir"/*.jsonl "$run_dir"/*.png "$out/runs/$name/" 2>/dev/null
    python3 benchmarks/probe_closed_loop.py "$run_dir" "$out/probe_$name" "${PROBE_ARGS[@]}" 2>&1 \
      | grep -v -i "warp\|it/s\|s/it"
  ) > "$out/log_$cond.txt" 2>&1 &
  pids+=($!)
done
rc=0
for pid in "${pids[@]}"; do wait "$pid" || rc=1; done
for cond in "${CONDS[@]}"; do echo "== $cond"; tail -12 "$out/log_$cond.txt"; done
exit $rc
