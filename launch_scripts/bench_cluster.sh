#!/usr/bin/env bash
# lkmrl_cluster measurements (docs/performance.md, "Cluster"): Ray's overhead
# per task, fleet-eval throughput and the multi-seed pipeline, serial vs a
# local Ray, in a loopback-only network namespace. Options: see
# cluster/benches/cluster_bench.py --help (e.g. --skip pipeline).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$LKMRL_ROOT"
"$LKMRL_ROOT/launch_scripts/setup.sh" >/dev/null
cargo build --release -q -p lkmrl-trainer -p lkmrl-bag-tool --bins
export RAY_USAGE_STATS_ENABLED=0
in_loopback_netns "$LKMRL_VENV/bin/python" cluster/benches/cluster_bench.py "$@"
