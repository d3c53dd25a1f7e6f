#!/usr/bin/env bash
# One cell of any policy (VQ-BeT included, which the ladder does not train) through train.py:
# collect the task's demonstrations once, train with --resume until done or the call's time is
# spent, then evaluate the finished run with the closed-loop probe:
#
#   bash benchmarks/train_probe_gpu.sh OUTDIR TASK POLICY CONDITION EPISODES [PROBE-ARGS...]
#   e.g. STEPS=20000 bash benchmarks/train_probe_gpu.sh $OUT localization vqbet oracle 400 \
#            --variants q15 asis
#
# The quick preset at batch 32, 32 px, a cosine schedule, observation noise $NOISE (default 0.1,
# the ladder's), a held-out check and a checkpoint every 2,500 steps; demonstrations in
# ./data/ladder_gpu (the ladder's GPU scripts collect the same episodes there), the run in
# ./runs/<policy>_gpu/<task>_<policy>_<condition> (a warm machine keeps both: the next call
# resumes from the last checkpoint and, once trained, only probes). $SECONDS_LIMIT (default 570)
# bounds the whole script. Another process may run beside it (give each an
# XLA_PYTHON_CLIENT_MEM_FRACTION). The run's small records, the training log and the probe's
# JSON and traces are packed into OUTDIR/<run name>.tgz: the device returns a few files per call.
set -uo pipefail
t0=$(date +%s)
out="${1:?OUTDIR}"
task="${2:?TASK}"
policy="${3:?POLICY}"
cond="${4:?CONDITION}"
episodes="${5:?EPISODES}"
shift 5
limit="${SECONDS_LIMIT:-570}"
source benchmarks/device_env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv 2>/dev/null
name="${task}_${policy}_${cond}"
run="runs/${policy}_gpu/$name"
work="$out/$name"
mkdir -p "$work"
left() { echo $(( limit - ($(date +%s) - t0) - ${1:-0} )); }
# Resumable: a complete dataset is reported as such, a partial one (a cut call) is finished.
timeout "$(left 30)" python3 train.py --stage collect --task "$task" --episodes "$episodes" \
  --episode-steps 400 --image-size 32 --collect-batch 200 --data-dir data/ladder_gpu \
  2>&1 | grep -v -i "warp\|it/s\|s/it" | tee -a "$work/collect.log" | tail -3
timeout "$(left 10)" python3 train.py --stage train --task "$task" --policy "$policy" \
  --condition "$cond" --preset quick --steps "${STEPS:-20000}" --batch-size 32 \
  --episodes "$episodes" --image-size 32 --lr-schedule cosine --model.obs-noise "${NOISE:-0.1}" \
  --val-every 2500 --checkpoint-every 2500 --resume --data-dir data/ladder_gpu \
  --out-dir "runs/${policy}_gpu" --run-name "$name" 2>&1 \
  | grep -v -i "warp\|it/s\|s/it" >> "$work/train.log"
rc=${PIPESTATUS[0]}
echo "train exit $rc at $(( $(date +%s) - t0 )) s" >> "$work/train.log"
tail -3 "$work/train.log"
cp "$run"/*.json "$run"/*.jsonl "$run"/*.png "$work/" 2>/dev/null
if [[ $rc == 0 ]]; then
  timeout "$(left 5)" python3 benchmarks/probe_closed_loop.py "$run" "$work/probe" "$@" 2>&1 \
    | grep -v -i "warp" | tee "$work/probe.log" | tail -4
fi
tar czf "$out/$name.tgz" -C "$out" "$name" && rm -rf "$work"
