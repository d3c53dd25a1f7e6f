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
