#!/usr/bin/env bash
# Every GPU benchmark figure, on the offline GPU machine (see README.md here), in parts that
# each fit one 10-minute device call.
# Usage there (with .whl carried):  bash benchmarks/gpu_all.sh OUTDIR [open|export|speed|all]
#   open:  expert success, collection, policy steps and export latency
#   export: select_action latency of the exported torch programs
#   speed: renderer, front-end, cameras and env throughput
# Each benchmark has its own time limit so one slow row cannot eat the others' budget.
set -uo pipefail
out="${1:-${OUT:-benchmarks/results}}"
part="${2:-all}"
mkdir -p "$out"
source benchmarks/device_env.sh
export S2A2_BENCH_DIR="$out"
nvidia-smi --query-gpu=name,memory.total --format=csv
run() { local t=$1; shift; echo "== $*"; timeout "$t" python3 "$@" 2>&1 | grep -v -i "warp" | tail -40; }
if [[ $part == open || $part == all ]]; then
  run 270 benchmarks/expert_success.py --episodes 200 --batch 200 --mode vmap --n-steps 700 --c-replays 8
  run 180 benchmarks/collect.py --batches 64,256 --size 224 --loader-episodes 4
  run 100 benchmarks/policy_step.py --preset paper --policies act,diffusion,vqbet,pi0 \
    --conditions baseline,s2a2 --batch 32 --infer-batch 1 --dtype float32 --n-repeat 10
fi
if [[ $part == export || $part == all ]]; then
  run 400 benchmarks/export_latency.py --device cuda --policies act,diffusion,vqbet --out export_latency_gpu
  run 180 benchmarks/export_latency.py --device cuda --policies pi0 --in-memory --out export_latency_gpu_pi0
fi
if [[ $part == speed || $part == all ]]; then
  run 120 benchmarks/audio_render.py --batches 1,256,1024,4096
  run 150 -m benchmarks.audio_frontend --out audio_frontend_gpu
  run 100 benchmarks/render_throughput.py --batches 256,1024,4096 --sizes 96x96,224x224
  run 200 benchmarks/env_throughput.py --batches 1,256,1024,4096
fi
