# Sourced by the GPU scripts here: installs the carried wheels (./.whl, see README.md) into
# /tmp/site once per machine and puts them and the repository on PYTHONPATH. The machine's own
# flax and optax match its jax; the wheels of this machine's versions do not, so they are left
# out. A second script started while the first runs finds the marker and does not reinstall
# under it.
if [[ -d .whl ]]; then
  if [[ ! -f /tmp/site/.s2a2_installed ]]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
      --target /tmp/site $(ls .whl/*.whl | grep -v -e "/flax-" -e "/optax-") \
      && touch /tmp/site/.s2a2_installed
  fi
  export PYTHONPATH=/tmp/site:$PWD
fi
export PYTHONUNBUFFERED=1 S2A2_COMPILATION_CACHE="${S2A2_COMPILATION_CACHE:-/tmp/s2a2_jax_cache}"
# A compilation cache carried from an earlier machine (./.xla_cache/xla_cache.tgz.NN, written
# there by `python3 benchmarks/compile_cache.py save OUTDIR`, e.g. SAVE_COMPILATION_CACHE=1 with
# cell_paper_gpu.sh) is unpacked into the cache once per machine.
if compgen -G ".xla_cache/xla_cache.tgz.*" > /dev/null \
    && [[ ! -f "$S2A2_COMPILATION_CACHE/.s2a2_restored" ]]; then
  python3 benchmarks/compile_cache.py restore .xla_cache --cache "$S2A2_COMPILATION_CACHE" \
    && touch "$S2A2_COMPILATION_CACHE/.s2a2_restored"
fi

# For the scripts that run several cells side by side: `split_conditions AFTER WORDS...` puts
# the words before "--" into the array CONDS and those after it into PROBE_ARGS, and refuses an
# empty CONDS (AFTER names the argument they follow, for the message).
split_conditions() {
  local after="$1"
  shift
  CONDS=()
  while [[ $# -gt 0 && "$1" != "--" ]]; do CONDS+=("$1"); shift; done
  [[ "${1:-}" == "--" ]] && shift
  PROBE_ARGS=("$@")
  if [[ ${#CONDS[@]} -eq 0 ]]; then
    echo "$(basename "$0"): name at least one condition after $after" >&2
    return 2
  fi
}
# `share_gpu_memory N`: each of N processes side by side preallocates an equal share of the
# GPU's memory (0.9 / N of it, or of XLA_PYTHON_CLIENT_MEM_FRACTION where the caller set one:
# two such scripts side by side, each started with 0.45).
share_gpu_memory() {
  XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(f'{${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.9} / $1:.2f}')")
  export XLA_PYTHON_CLIENT_MEM_FRACTION
}
