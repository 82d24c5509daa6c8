#!/usr/bin/env bash
# Installs everything the build and the tests need, idempotently:
# Debian packages, the Rust components, libtorch for the trainer and the
# Python venv with the ROS 2 wheels, rosbags and our lkmrl_msgs.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"

# iptables: the lossy-loopback test (tests/lossy_loopback.py) queues the
# loopback's packets to user space, this kernel having no netem qdisc.
# libssl-dev + openssl: rustdds' DDS Security plugins (openssl-sys) and
# launch_scripts/make_keystore.sh; tcpdump: the secure-capture test.
debs=(pkg-config libfontconfig1-dev fonts-dejavu-core iproute2 util-linux iptables libssl-dev openssl tcpdump)
missing=()
for d in "${debs[@]}"; do
  dpkg-query -W -f='${Status}' "$d" 2>/dev/null | grep -q "install ok installed" || missing+=("$d")
done
if [ ${#missing[@]} -gt 0 ]; then
  log "installing Debian packages: ${missing[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi

for comp in rustfmt clippy; do
  rustup component list --installed 2>/dev/null | grep -q "^$comp" || { log "adding rust component $comp"; rustup component add "$comp"; }
done

"$LKMRL_ROOT/launch_scripts/setup_libtorch.sh"
"$LKMRL_ROOT/launch_scripts/setup_python.sh"
