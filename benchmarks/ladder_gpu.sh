#!/usr/bin/env bash
# The learning ladder (python -m s2a2_jax.ladder) on one GPU, at budgets a CPU cannot afford:
# more demonstrations, 100 evaluation scenes, the second policy.
#
#   bash benchmarks/ladder_gpu.sh OUTDIR SECONDS LADDER-ARGS...
#   e.g. bash benchmarks/ladder_gpu.sh $OUT 540 --tasks li --policies act --conditions oracle --episodes 500
#
# Demonstrations are collected 100 at a time and every cell evaluates 100 fresh scenes (pass
# --collect-batch / --eval-episodes after the other arguments to change that). Finished cells
# land in OUTDIR/ladder/cells at once; copy that folder back into ./results_in_ladder/ (or pass
# RESULTS_IN) before a call on a fresh machine and those cells are skipped. Datasets and runs
# live in ./data/ladder_gpu and ./runs/ladder_gpu (kept by a warm machine between calls).
# On the offline GPU machine, with the wheels carried (see benchmarks/README.md), run from the
# repository root.
set -uo pipefail
out="${1:?OUTDIR}"
secs="${2:?SECONDS}"
shift 2
source benchmarks/device_env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv 2>/dev/null
runs=runs/ladder_gpu
mkdir -p "$runs/cells" "$out/ladder"
cp -r "${RESULTS_IN:-results_in_ladder}/cells/." "$runs/cells/" 2>/dev/null
timeout "$secs" python3 -m s2a2_jax.ladder --collect-batch 100 --eval-episodes 100 "$@" \
  --data-dir data/ladder_gpu --out-dir "$runs" 2>&1 | grep -v -i "warp\|it/s\|s/it" | tail -60 \
  | tee -a "$out/ladder/log.txt"
# The cells and each run's small records (config, evaluation, loss curve, diagnosis).
cp -r "$runs/cells" "$out/ladder/"
for run in "$runs"/*/; do
  [[ "$(basename "$run")" == cells ]] && continue
  mkdir -p "$out/ladder/runs/$(basename "$run")"
  cp "$run"/*.json "$run"/*.jsonl "$run"/*.png "$out/ladder/runs/$(basename "$run")/" 2>/dev/null
done
ls "$out/ladder/cells"
