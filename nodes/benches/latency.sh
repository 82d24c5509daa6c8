#!/usr/bin/env bash
# Node-suite benchmark (figures for docs/performance.md):
#  1. end-to-end decision latency through DDS — observation published →
#     command received, p50/p99 — measured by the same Rust client
#     (nodes/examples/latency_probe.rs) against
#       a. lkmrl-policy, COLA off, greedy (the same computation as the baseline),
#       b. lkmrl-policy, COLA on, with lkmrl-inference running (the real suite),
#       c. the rclpy relay (nodes/benches/rclpy_relay.py: same forward pass in numpy);
#  2. lock-step simulator steps per second with our nodes and with the relay.
# Runs inside a fresh loopback-only network namespace (root), else with
# loopback-only participants only.
#
# Usage: nodes/benches/latency.sh [--samples N] [--episodes N] [--out DIR]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
source "$ROOT/launch_scripts/common.sh"
cd "$ROOT"
samples=3000
episodes=32
out=target/bench-nodes
orig=("$@")
while [[ $# -gt 0 ]]; do
    case "$1" in
        --samples) samples="$2"; shift 2 ;;
        --episodes) episodes="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        *) echo "latency.sh: unknown option $1" >&2; exit 2 ;;
    esac
done
if [[ -z "${LKMRL_BENCH_INNER:-}" ]]; then
    cargo build --release -q -p lkmrl-nodes --bins --example latency_probe --example make_test_models
    "$LKMRL_ROOT/launch_scripts/setup_python.sh" >/dev/null
fi
rerun_in_loopback_netns "$0" "${orig[@]}"
mkdir -p "$out"
models="$(bench_models "$out")"
PY="$LKMRL_VENV/bin/python"
bin=target/release
pids=()
cleanup() { for p in "${pids[@]}"; do kill -INT "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; pids=(); }
trap cleanup EXIT
node() { # binary domain args...
    local b="$1" d="$2"; shift 2
    "$bin/$b" --params-file config/nodes.yaml --domain-id "$d" --loopback-only \
        "$@" >"$out/$b-$d.log" 2>&1 &
    pids+=($!)
}
ped=(-p "level1_pedestrian_model:=$models/level1_pedestrian")
pol=(-p "base_policy_model:=$models/level1_car" -p "cola.gradient_buffer:=$models/cola_buffer.safetensors")
probe() { # domain label
    "$bin/examples/latency_probe" --domain-id "$1" --samples "$samples" --warmup 300 --label "$2" --json "$out/$2.json"
}

echo "== latency: lkmrl-policy, COLA off, greedy" >&2
node lkmrl-policy 91 "${pol[@]}" -p cola.enabled:=false -p action_selection:=greedy
probe 91 rust_policy_cola_off; cleanup

echo "== latency: lkmrl-policy, COLA on, + lkmrl-inference" >&2
node lkmrl-inference 92 "${ped[@]}"
node lkmrl-policy 92 "${pol[@]}"
probe 92 rust_suite_cola_on; cleanup

echo "== latency: rclpy relay (numpy forward pass)" >&2
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST "$PY" nodes/benches/rclpy_relay.py "$models/level1_car" --domain-id 93 \
    >"$out/rclpy_relay-93.log" 2>&1 &
pids+=($!)
probe 93 rclpy_relay; cleanup

echo "== lock-step steps/s: simulator + lkmrl-inference + lkmrl-policy (COLA on)" >&2
node lkmrl-inference 94 "${ped[@]}"
node lkmrl-policy 94 "${pol[@]}"
"$bin/lkmrl-simulator" --params-file config/nodes.yaml --domain-id 94 --loopback-only "${ped[@]}" \
    -p episodes:="$episodes" --summary-json "$out/lockstep_rust.json" >"$out/lkmrl-simulator-94.log" 2>&1
cleanup

echo "== lock-step steps/s: simulator + rclpy relay" >&2
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST "$PY" nodes/benches/rclpy_relay.py "$models/level1_car" --domain-id 95 \
    >"$out/rclpy_relay-95.log" 2>&1 &
pids+=($!)
"$bin/lkmrl-simulator" --params-file config/nodes.yaml --domain-id 95 --loopback-only "${ped[@]}" \
    -p episodes:="$episodes" -p wait_for_subscribers:=1 --summary-json "$out/lockstep_rclpy.json" \
    >"$out/lkmrl-simulator-95.log" 2>&1
cleanup

"$PY" - "$out" <<'PY'
import json, sys
out = sys.argv[1]
L = {k: json.load(open(f"{out}/{k}.json")) for k in ("rust_policy_cola_off", "rust_suite_cola_on", "rclpy_relay")}
S = {k: json.load(open(f"{out}/lockstep_{k}.json")) for k in ("rust", "rclpy")}
base = L["rclpy_relay"]["round_trip"]
print(f"{'responder':<34} {'n':>5} {'rtt p50 us':>10} {'rtt p99 us':>10} {'decision p50 us':>15} {'p50 ratio':>9} {'p99 ratio':>9}")
for k, r in L.items():
    rt, d = r["round_trip"], r["responder_decision"]
    print(f"{k:<34} {rt['n']:>5} {rt['p50_us']:>10.0f} {rt['p99_us']:>10.0f} {d['p50_us']:>15.1f} "
          f"{base['p50_us'] / rt['p50_us']:>8.2f}x {base['p99_us'] / rt['p99_us']:>8.2f}x")
for k, s in S.items():
    t = s["total"]
    print(f"lock-step with {k:<6}: {s['steps']} steps, {t['episodes']} episodes in {s['wall_time_s']:.2f} s = "
          f"{s['steps_per_second']:.0f} steps/s; sim-side round trip p50 {t['round_trip_p50_us']:.0f} us, "
          f"p99 {t['round_trip_p99_us']:.0f} us; missed deadlines {t['missed_deadlines']}")
print(f"lock-step speed-up Rust/rclpy: {S['rust']['steps_per_second'] / S['rclpy']['steps_per_second']:.2f}x")
json.dump({"latency": L, "lockstep": {k: {kk: v for kk, v in s.items() if kk != "episodes"} for k, s in S.items()}},
          open(f"{out}/results.json", "w"), indent=2)
PY
