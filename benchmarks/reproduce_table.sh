#!/usr/bin/env bash
# The paper's central effect at a reduced budget on one GPU, as resumable results-table cells.
#
#   bash benchmarks/reproduce_table.sh OUTDIR [PART] [SECONDS]
#
# PART: localization (ACT, s2a2 vs baseline), identification (ACT, all four conditions),
# li (ACT, all four conditions) or all; CONDITIONS="wo_spat ..." keeps only those of its cells.
# Every cell uses the same budget (BUDGET below: same demonstrations, steps, resolution and 3
# vmapped seeds for every condition; 100 evaluation episodes per seed). Each finished cell's JSON lands in OUTDIR/table/cells/ at once and a later
# call skips it: copy OUTDIR/table back into ./results_in/ (or pass RESULTS_IN) before the next
# call on a fresh machine and the campaign continues. SECONDS bounds the call (default 540).
# Datasets and runs live in ./data/repro and ./runs/repro (ignored by git, so a warm machine keeps
# them between calls) and every run resumes from its newest checkpoint: a cell longer than one call
# continues in the next call on the same machine. ACT executes with temporal ensembling k = 0.1
# (the learning ladder's measured best; the paper's ACT uses ACT's default 0.01).
# On the offline GPU machine, with the wheels carried (see benchmarks/README.md), run from the
# repository root.
set -uo pipefail
out="${1:-${OUT:-results/repro}}"
part="${2:-localization}"
secs="${3:-540}"
source benchmarks/device_env.sh
export S2A2_COMMIT="${S2A2_COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || echo unknown)}"
nvidia-smi --query-gpu=name,memory.total --format=csv 2>/dev/null
mkdir -p "$out/table"
cp -r "${RESULTS_IN:-results_in}/." "$out/table/" 2>/dev/null
# The budget (override with EPISODES=..., STEPS=..., SIZE=...; record what you ran).
EPISODES="${EPISODES:-100}" STEPS="${STEPS:-5000}" SIZE="${SIZE:-64}"
BUDGET=(--preset quick --episodes "$EPISODES" --collect-batch "$EPISODES" --episode-steps 400
        --image-size "$SIZE" --steps "$STEPS" --batch-size 32 --lr-scale 3 --lr-schedule cosine
        --n-seeds 3 --eval-episodes 100 --video-episodes 0 --log-every 250
        --checkpoint-every "$(( STEPS / 4 > 250 ? STEPS / 4 : 250 ))"
        --model.temporal-ensemble-coeff "${ENSEMBLE:-0.1}" --resume
        --data-dir data/repro --out-dir runs/repro)
case "$part" in
  localization) tasks=(localization); conds=(s2a2 baseline) ;;
  identification) tasks=(identification); conds=(s2a2 wo_spat wo_spec baseline) ;;
  li) tasks=(li); conds=(s2a2 wo_spec wo_spat baseline) ;;
  all) tasks=(localization identification li); conds=(s2a2 baseline wo_spec wo_spat) ;;
  *) echo "unknown part $part (localization, identification, li, all)"; exit 2 ;;
esac
# CONDITIONS="wo_spat baseline" runs only those cells of PART's task(s): two processes with
# different CONDITIONS share one GPU (and one dataset, once collected) side by side.
[[ -n "${CONDITIONS:-}" ]] && read -r -a conds <<< "$CONDITIONS"
grid=(--table.tasks "${tasks[@]}" --table.conditions "${conds[@]}")
timeout "$secs" python3 train.py --stage table "${BUDGET[@]}" --table.policies act "${grid[@]}" \
  --table.results-dir "$out/table" 2>&1 | grep -v -i "warp\|it/s\|s/it" | tail -80 \
  | tee "$out/table/log_$part.txt"
# Each run's small records (config, metrics, evaluation, loss curve) beside the cells.
for run in runs/repro/*/; do
  [[ -d "$run" ]] || continue
  mkdir -p "$out/table/runs/$(basename "$run")"
  cp "$run"/*.json "$run"/*.jsonl "$run"/*.png "$out/table/runs/$(basename "$run")/" 2>/dev/null
done
ls "$out/table/cells" 2>/dev/null
