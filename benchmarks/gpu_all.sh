#!/usr/bin/env bash
# Every GPU benchmark figure, on the offline GPU machine (see README.md here), in parts that
# each fit one 10-minute device call.
# Usage there (with .whl carried):
#   bash benchmarks/gpu_all.sh OUTDIR [open|export|speed|all|profile|stepgaps|seeds|convmm|policies|pi0]
#   open:  expert success, collection, policy steps and export latency
#   export: select_action latency of the exported torch programs
#   speed: renderer, front-end, cameras and env throughput
#   profile: ACT's paper-preset training step at batch 64 (fp32/TF32, bf16) traced and its ops
#            ranked (benchmarks/trace_ops.py), and the front-end's MUSIC options timed beside the
#            default eigh
#   stepgaps: the same ACT step three ways (about 8 minutes), each in its own process and
#            folder: as it is, traced (its idle gaps by size); its optimizer on one flattened
#            vector (--flat-optimizer), traced; XLA's command buffers (CUDA graphs) off
#            (PROFILE_PRESET=tiny runs the same on a CPU, to check the script)
#   seeds:   ACT's paper-preset step of the cell, 3 seeds of batch 8 (s2a2), vmapped, mapped and
#            vmapped with matmul convolutions (--seed-batching: grouped convolutions against
#            plain ones against batched matmuls), the forms of SEED_FORMS (default "vmap map
#            matmul") for each dtype of PROFILE_DTYPES, each in its own process, traced and its
#            ops ranked, in OUTDIR/seeds_<dtype>_<form>/ (one already there is skipped: with a
#            folder kept on the machine a later call continues; about 9 minutes per dtype on an H200)
#   convmm:  one seed of ACT at the paper preset (training at batch 64, inference at batch 8)
#            with XLA's convolutions and with every convolution as patches x kernel
#            (--conv-matmul), per dtype of PROFILE_DTYPES, each in its own process, in
#            OUTDIR/convmm_<dtype>_<plain|conv_matmul>/ (one already there is skipped)
#   policies: the policies of POLICIES (required, e.g. POLICIES=vqbet; one per call) at the paper
#            preset, each condition of CONDITIONS (default "s2a2 baseline") in its own process,
#            fp32/TF32 and bf16, training at batch 32 and inference at batch 8, in
#            OUTDIR/<policy>_<condition>/
#   pi0:     the pi0-style policy at the paper preset, s2a2, the rows of PI0_ROWS (default
#            "bfloat16 seeds3 float32"), one process of up to 280 s each: bf16 and fp32 training
#            and inference, and seeds3 its bf16 step with 3 vmapped seeds (its device memory;
#            compiled, not run, if it does not fit: at batch 32 it needs 183 GB). All three
#            fit one call
# Each benchmark has its own time limit so one slow row cannot eat the others' budget.
set -uo pipefail
out="${1:-${OUT:-benchmarks/results}}"
part="${2:-all}"
mkdir -p "$out"
source benchmarks/device_env.sh
export S2A2_BENCH_DIR="$out"
nvidia-smi --query-gpu=name,memory.total --format=csv
run() { local t=$1; shift; echo "== $*"; timeout "$t" python3 "$@" 2>&1 | grep -v -i "warp" | tail -40; }
ranked() {  # rank the traces under $1/traces into $1/ops_*.json; the raw traces are large: dropped
  for d in "$1"/traces/*/; do
    echo "== ops of $(basename "$1")/$(basename "$d")"
    python3 -m benchmarks.trace_ops "$d" --calls 3 --top 30 --json "$1/ops_$(basename "$d").json"
  done
  rm -rf "$1/traces"
}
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
if [[ $part == profile ]]; then
  run 300 benchmarks/policy_step.py --preset paper --policies act --conditions s2a2 --batch 64 \
    --dtype "${PROFILE_DTYPES:-float32,bfloat16}" --skip-infer --n-repeat 10 --trace-dir "$out/traces"
  ranked "$out"
  for eig in eigh jacobi subspace_iter; do
    run 150 -m benchmarks.audio_frontend --batches 1024 --ref-updates 1 --music-eig "$eig" --no-real \
      --out "audio_frontend_gpu_$eig"
  done
  run 150 benchmarks/audio_profile.py --batches 1024 --music-eig subspace_iter \
    --out audio_profile_gpu_subspace_iter
fi
if [[ $part == stepgaps ]]; then
  step=(benchmarks/policy_step.py --preset "${PROFILE_PRESET:-paper}" --policies act --conditions s2a2 --batch 64
        --dtype "${PROFILE_DTYPES:-float32,bfloat16}" --skip-infer --n-repeat 10)
  S2A2_BENCH_DIR="$out/as_is" run 190 "${step[@]}" --trace-dir "$out/as_is/traces"
  ranked "$out/as_is"
  S2A2_BENCH_DIR="$out/flat_optimizer" run 190 "${step[@]}" --flat-optimizer \
    --trace-dir "$out/flat_optimizer/traces"
  ranked "$out/flat_optimizer"
  XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" S2A2_BENCH_DIR="$out/no_command_buffers" \
    run 170 "${step[@]}"
fi
if [[ $part == seeds ]]; then
  # One process per form: on an H200 the three programs compile in 56 (vmap), 174 (map) and
  # 216 s (matmul), so one process of all three outlived its limit.
  for dt in ${PROFILE_DTYPES:-float32 bfloat16}; do
    for sb in ${SEED_FORMS:-vmap map matmul}; do
      [[ -f "$out/seeds_${dt}_$sb/policy_step.json" ]] && { echo "seeds_${dt}_$sb: done"; continue; }
      S2A2_BENCH_DIR="$out/seeds_${dt}_$sb" run 300 benchmarks/policy_step.py \
        --preset "${PROFILE_PRESET:-paper}" --policies act --conditions s2a2 --batch 8 --n-seeds 3 \
        --seed-batching "$sb" --dtype "$dt" --skip-infer --n-repeat 10 \
        --trace-dir "$out/seeds_${dt}_$sb/traces"
      ranked "$out/seeds_${dt}_$sb"
    done
  done
fi
if [[ $part == convmm ]]; then
  # One seed: ACT's paper-preset step at batch 64 and inference at batch 8, XLA's convolutions
  # against the matmul form (--conv-matmul), one process per (dtype, form) of PROFILE_DTYPES.
  for dt in ${PROFILE_DTYPES:-float32 bfloat16}; do
    for form in plain conv_matmul; do
      d="$out/convmm_${dt}_$form"
      [[ -f "$d/policy_step.json" ]] && { echo "convmm_${dt}_$form: done"; continue; }
      extra=(); [[ $form == conv_matmul ]] && extra=(--conv-matmul)
      S2A2_BENCH_DIR="$d" run 240 benchmarks/policy_step.py --preset paper --policies act \
        --conditions s2a2 --batch 64 --infer-batch 8 --dtype "$dt" --n-repeat 10 "${extra[@]}"
    done
  done
fi
if [[ $part == policies ]]; then
  [[ -n ${POLICIES:-} ]] || { echo "policies: set POLICIES, e.g. POLICIES=vqbet" >&2; exit 2; }
  # One (policy, condition) per process: at the paper preset one training program compiles in
  # 37-87 s on an H200, so a process of both conditions (8 programs) outlived its limit.
  for pol in ${POLICIES//,/ }; do
    for cond in ${CONDITIONS:-s2a2 baseline}; do
      S2A2_BENCH_DIR="$out/${pol}_$cond" run 280 benchmarks/policy_step.py \
        --preset "${PROFILE_PRESET:-paper}" --policies "$pol" --conditions "$cond" --batch 32 \
        --infer-batch 8 --dtype "${PROFILE_DTYPES:-float32,bfloat16}" --n-repeat 10
    done
  done
fi
if [[ $part == pi0 ]]; then
  # one process per row (each compiles its programs in about 70 s on an H200)
  for row in ${PI0_ROWS:-bfloat16 seeds3 float32}; do
    case $row in
      bfloat16|float32)
        S2A2_BENCH_DIR="$out/pi0_$row" run 280 benchmarks/policy_step.py \
          --preset "${PROFILE_PRESET:-paper}" --policies pi0 --conditions s2a2 --batch 32 \
          --infer-batch 8 --dtype "$row" --n-repeat 5 ;;
      seeds3)
        S2A2_BENCH_DIR="$out/pi0_3seeds" run 280 benchmarks/policy_step.py \
          --preset "${PROFILE_PRESET:-paper}" --policies pi0 --conditions s2a2 --batch 32 \
          --dtype bfloat16 --skip-infer --n-seeds 3 --n-repeat 5 ;;
      *) echo "PI0_ROWS: unknown row $row (allowed: bfloat16 float32 seeds3)" >&2; exit 2 ;;
    esac
  done
fi
