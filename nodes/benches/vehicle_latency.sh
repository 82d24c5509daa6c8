#!/usr/bin/env bash
# Real-time latency where a vehicle runs (figures for docs/performance.md,
# "Real-time mode"): the shipped models, 20 Hz, loopback only.
#  1. vehicle path: odometry in -> vehicle command out through
#     lkmrl-vehicle-bridge, lkmrl-inference and lkmrl-policy, measured by
#     nodes/examples/vehicle_latency_probe.rs (an Autoware-style vehicle);
#     once at normal priority and once with the four processes under
#     SCHED_FIFO (chrt -f 10, what a vehicle computer would use);
#  2. simulator path: launch_scripts/run_nodes.sh with the simulator in
#     mode:=realtime, observation -> command round trip of every step.
# Runs inside a fresh loopback-only network namespace (root), else with
# loopback-only participants only. Each path runs --rounds times, alternating.
#
# Usage: nodes/benches/vehicle_latency.sh [--samples N] [--episodes N] [--rounds N] [--out DIR]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
source "$ROOT/launch_scripts/common.sh"
cd "$ROOT"
samples=1000
episodes=8
rounds=2
out=target/bench-vehicle
orig=("$@")
while [[ $# -gt 0 ]]; do
    case "$1" in
        --samples) samples="$2"; shift 2 ;;
        --episodes) episodes="$2"; shift 2 ;;
        --rounds) rounds="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        -h|--help) sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "vehicle_latency.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
if [[ -z "${LKMRL_BENCH_INNER:-}" ]]; then
    cargo build --release -q -p lkmrl-nodes --bins --example vehicle_latency_probe --example make_test_models
fi
rerun_in_loopback_netns "$0" "${orig[@]}"
mkdir -p "$out"
models="$(bench_models "$out")"
bin=target/release
pids=()
cleanup() { for p in "${pids[@]}"; do kill -INT "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; pids=(); }
trap cleanup EXIT
prio=() # the scheduling of the vehicle path's processes (empty: normal)
node() { # binary domain log args...
    local b="$1" d="$2" log="$3"; shift 3
    "${prio[@]}" "$bin/$b" --domain-id "$d" --loopback-only "$@" >"$log" 2>&1 &
    pids+=($!)
}
vehicle_path() { # domain label
    local d="$1" label="$2"
    echo "== round $r: vehicle path (bridge + inference + policy), $label, $samples steps at 20 Hz" >&2
    node lkmrl-inference "$d" "$out/inference-$label-$r.log" --params-file config/nodes.yaml \
        -p "level1_pedestrian_model:=$models/level1_pedestrian"
    node lkmrl-policy "$d" "$out/policy-$label-$r.log" --params-file config/nodes.yaml \
        -p "base_policy_model:=$models/level1_car" -p "cola.gradient_buffer:=$models/cola_buffer.safetensors"
    node lkmrl-vehicle-bridge "$d" "$out/bridge-$label-$r.log" --params-file config/vehicle_bridge.yaml
    "${prio[@]}" "$bin/examples/vehicle_latency_probe" --domain-id "$d" --samples "$samples" \
        --json "$out/vehicle-$label-$r.json"
    cleanup
}
for r in $(seq 1 "$rounds"); do
    d=$((60 + 3 * r))
    prio=(env)
    vehicle_path "$d" normal
    if chrt -f 10 true 2>/dev/null; then
        prio=(chrt -f 10)
        vehicle_path $((d + 2)) fifo
    else
        echo "   (SCHED_FIFO not permitted here: skipped)" >&2
    fi
    echo "== round $r: simulator path (run_nodes.sh, mode:=realtime), $episodes episodes" >&2
    launch_scripts/run_nodes.sh --loopback-only --domain-id $((d + 1)) --log-dir "$out/sim-$r" --quiet-core \
        --policy-arg -p --policy-arg "base_policy_model:=$models/level1_car" \
        --policy-arg -p --policy-arg "cola.gradient_buffer:=$models/cola_buffer.safetensors" \
        --inference-arg -p --inference-arg "level1_pedestrian_model:=$models/level1_pedestrian" \
        --sim-arg -p --sim-arg "level1_pedestrian_model:=$models/level1_pedestrian" \
        --sim-arg -p --sim-arg mode:=realtime --sim-arg -p --sim-arg "episodes:=$episodes" \
        --sim-arg --summary-json --sim-arg "$out/sim-$r.json" | grep -E "round trip|missed deadlines"
done
