#!/usr/bin/env bash
# One results-table cell at the paper's scale, stage by stage (L&I, ACT, s2a2 by default):
#
#   bash benchmarks/cell_paper_gpu.sh OUTDIR [STAGES]
#   e.g. STEPS=1000 VARIANTS="device host device_bf16_flat" bash benchmarks/cell_paper_gpu.sh $OUT "collect train eval"
#
# collect: the paper's dataset (``--preset paper``: 200 demonstrations of up to 700 steps at
#   224 px for L&I, 128 episodes collected at once), written to ./data/paper; its wall time is
#   the stage's (compile included).
# train: $STEPS (default 1500) steps of the paper's training run (batch 8 per seed, 3 vmapped
#   seeds, the paper's step count replaced by $STEPS only) once per variant of $VARIANTS
#   (``--sampler``: host threads or the device-resident dataset; _bf16: bf16 compute; _flat:
#   the flat optimizer; _vmap / _map / _matmul: ``--seed-batching vmap`` / ``map`` / ``matmul``,
#   the default being train.py's, matmul), each with the GPU's
#   utilization sampled by nvidia-smi every 200 ms; the steps/s of its log intervals after the
#   first (which holds the compile) give the time the paper's step count would take.
# eval: the first variant's run evaluated as the paper does (100 episodes x 3 seeds of up to 700
#   steps, ``--preset paper``), wall time per stage from train.py's own record.
# evalseeds: the same run's seeds evaluated in one rollout against one after another
#   (``benchmarks/eval_seeds.py``): what each of the paper's 10 periodic evaluations costs.
# Each stage's log and record land in OUTDIR/cell/ at once; the dataset and runs stay on the
# machine ($DATA_DIR, $RUNS_DIR, default ./data/paper, ./runs/paper: a warm machine keeps them), so a later call continues
# (a finished dataset is reported as such; a finished run is evaluated, not retrained).
# `python3 benchmarks/cell_paper_summary.py OUTDIR/cell` turns the records into one JSON.
set -uo pipefail
t0=$(date +%s)
limit="${SECONDS_LIMIT:-540}"
# Seconds left of the call's $SECONDS_LIMIT, keeping $1 for what follows (each command gets
# its own timeout, so the records are still copied when one runs out of time).
left() { echo $(( limit - ($(date +%s) - t0) - ${1:-0} )); }
out="${1:?OUTDIR}"
stages="${2:-collect train eval}"
task="${TASK:-li}" policy="${POLICY:-act}" cond="${CONDITION:-s2a2}"
steps="${STEPS:-1500}"
variants="${VARIANTS:-device host}"
source benchmarks/device_env.sh
export S2A2_COMMIT="${S2A2_COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || echo unknown)}"
work="$out/cell"
mkdir -p "$work"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee "$work/gpu.txt"
echo "commit $S2A2_COMMIT task $task policy $policy condition $cond steps $steps" > "$work/setup.txt"
data="${DATA_DIR:-data/paper}" runs="${RUNS_DIR:-runs/paper}"
common=(--preset paper --task "$task" --data-dir "$data" --out-dir "$runs")
clean() { grep --line-buffered -v -i "warp\|it/s\|s/it\|━"; }
for stage in $stages; do
  case "$stage" in
    collect)
      t=$SECONDS
      timeout "$(left 20)" python3 train.py --stage collect "${common[@]}" 2>&1 | clean \
        > "$work/collect.log"
      echo "collect wall $(( SECONDS - t )) s" | tee -a "$work/collect.log"
      tail -5 "$work/collect.log"
      du -sb "$data" 2>/dev/null | tee "$work/dataset_bytes.txt"
      ;;
    train)
      for v in $variants; do
        # A variant is a sampler, then optional _bf16 (--model.dtype bfloat16), _flat
        # (--flat-optimizer) and _vmap/_map/_matmul (--seed-batching): device, host,
        # device_bf16_flat_map, device_vmap, ...
        s="${v%%_*}" extra=()
        [[ "$v" == *_bf16* ]] && extra+=(--model.dtype bfloat16)
        [[ "$v" == *_flat* ]] && extra+=(--flat-optimizer)
        [[ "$v" == *_vmap* ]] && extra+=(--seed-batching vmap)
        [[ "$v" == *_map* ]] && extra+=(--seed-batching map)
        [[ "$v" == *_matmul* ]] && extra+=(--seed-batching matmul)
        name="${task}_${policy}_${cond}_${v}"
        nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv,noheader \
          -lms 200 > "$work/util_$v.csv" 2>/dev/null &
        smi=$!
        # No periodic evaluation here (the paper preset's is every tenth of --steps; its cost
        # is the evalseeds stage's): the steps alone.
        timeout "$(left 20)" python3 train.py --stage train "${common[@]}" --policy "$policy" \
          --condition "$cond" --steps "$steps" --checkpoint-every "$steps" --val-every 0 \
          --eval-every 0 --log-every 100 \
          --sampler "$s" "${extra[@]}" --run-name "$name" --resume 2>&1 | clean \
          > "$work/train_$v.log"
        kill "$smi" 2>/dev/null
        tail -3 "$work/train_$v.log"
        cp "$runs/$name"/metrics.jsonl "$work/metrics_$v.jsonl" 2>/dev/null
        cp "$runs/$name"/summary.json "$work/summary_train_$v.json" 2>/dev/null
      done
      ;;
    eval)
      v="${variants%% *}"
      name="${task}_${policy}_${cond}_${v}"
      timeout "$(left 10)" python3 train.py --stage eval "${common[@]}" --policy "$policy" \
        --condition "$cond" \
        --steps "$steps" --run-name "$name" 2>&1 | clean > "$work/eval.log"
      tail -6 "$work/eval.log"
      cp "$runs/$name"/summary.json "$work/summary_eval.json" 2>/dev/null
      cp "$runs/$name"/eval.json "$work/eval.json" 2>/dev/null
      ;;
    evalseeds)
      # The periodic evaluation's two forms on the trained run: every seed in one rollout
      # against the seeds one after another ($EVAL_SEEDS_STEPS steps per episode, default 200).
      v="${variants%% *}"
      timeout "$(left 10)" python3 benchmarks/eval_seeds.py "$runs/${task}_${policy}_${cond}_${v}" \
        --steps "${EVAL_SEEDS_STEPS:-200}" --out "$work/eval_seeds.json" 2>&1 | clean \
        > "$work/eval_seeds.log"
      tail -4 "$work/eval_seeds.log"
      ;;
    *) echo "unknown stage $stage (collect, train, eval, evalseeds)"; exit 2 ;;
  esac
done
# SAVE_COMPILATION_CACHE=1: the compilation cache packed into OUTDIR (two parts of 15 MiB at
# most, benchmarks/compile_cache.py), to carry as ./.xla_cache to the next machine.
[[ -n ${SAVE_COMPILATION_CACHE:-} ]] && python3 benchmarks/compile_cache.py save "$out"
ls "$work"
