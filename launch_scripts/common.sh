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
