# Shared by the launch scripts: repository root, cache folder, logging.
# Sourced, not run.
LKMRL_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
LKMRL_CACHE="${LKMRL_CACHE:-$HOME/.cache/lkmrl}"
LKMRL_VENV="$LKMRL_CACHE/venv"
export LKMRL_ROOT LKMRL_CACHE LKMRL_VENV
log() { printf '[lkmrl] %s\n' "$*" >&2; }

# Runs a command in a fresh network namespace that has only loopback (with
# multicast routed to it), so DDS discovery can never leave this machine.
in_loopback_netns() {
  unshare -n bash -c 'ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo && exec "$@"' lkmrl-netns "$@"
}

# For the benchmark scripts: re-runs the calling script ("$0" and its
# arguments) inside in_loopback_netns when this user may create a network
# namespace (once: LKMRL_BENCH_INNER marks the inner run); else returns and
# the script goes on with loopback-only participants.
rerun_in_loopback_netns() {
  [[ -n "${LKMRL_BENCH_INNER:-}" ]] && return 0
  if unshare -n true 2>/dev/null; then
    export LKMRL_BENCH_INNER=1
    exec bash -c 'source "$1/launch_scripts/common.sh"; shift; in_loopback_netns "$@"' _ "$LKMRL_ROOT" "$@"
  fi
  log "cannot create a network namespace here (unshare -n refused): running with loopback-only participants"
}

# For the benchmark scripts: the shipped models folder, or (when a trained
# model is missing) random test models made in "$1/test-models"; prints it.
bench_models() {
  local m
  for m in level1_car cola_buffer level1_pedestrian; do
    if [[ ! -f "$LKMRL_ROOT/models/$m.safetensors" ]]; then
      "$LKMRL_ROOT/target/release/examples/make_test_models" "$1/test-models" >/dev/null
      log "trained models missing, using random test models in $1/test-models"
      echo "$1/test-models"
      return
    fi
  done
  echo models
}
