#!/usr/bin/env bash
# Cost of DDS Security (figures for docs/performance.md): observation ->
# command round trip through DDS, p50/p99, measured by the Rust client
# nodes/examples/latency_probe.rs (as the vehicle bridge would see it)
# against lkmrl-inference + lkmrl-policy (COLA on, the real suite), without
# and with DDS Security (a keystore from launch_scripts/make_keystore.sh,
# Enforce, each node its enclave; the probe runs as /lkmrl/bridge). Plain and
# secure runs alternate, ROUNDS times, so load changes hit both alike.
# Runs inside a fresh loopback-only network namespace (root), else with
# loopback-only participants only.
#
# Usage: nodes/benches/security_latency.sh [--samples N] [--rounds R] [--out DIR]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
source "$ROOT/launch_scripts/common.sh"
cd "$ROOT"
samples=2000
rounds=3
out=target/bench-security
orig=("$@")
while [[ $# -gt 0 ]]; do
    case "$1" in
        --samples) samples="$2"; shift 2 ;;
        --rounds) rounds="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        *) echo "security_latency.sh: unknown option $1" >&2; exit 2 ;;
    esac
done
if [[ -z "${LKMRL_BENCH_INNER:-}" ]]; then
    cargo build --release -q -p lkmrl-nodes --bins --example latency_probe --example make_test_models
fi
rerun_in_loopback_netns "$0" "${orig[@]}"
mkdir -p "$out"
models="$(bench_models "$out")"
keystore="$out/keystore"
rm -rf "$keystore"
launch_scripts/make_keystore.sh "$keystore" >/dev/null
bin=target/release
pids=()
cleanup() { for p in "${pids[@]}"; do kill -INT "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; pids=(); }
trap cleanup EXIT
secure_env=(ROS_SECURITY_ENABLE=true ROS_SECURITY_STRATEGY=Enforce "ROS_SECURITY_KEYSTORE=$keystore")
run() { # mode round domain
    local mode="$1" round="$2" d="$3" envs=()
    [[ $mode == secure ]] && envs=("${secure_env[@]}")
    env "${envs[@]}" "$bin/lkmrl-inference" --params-file config/nodes.yaml --domain-id "$d" --loopback-only \
        --enclave /lkmrl/inference -p "level1_pedestrian_model:=$models/level1_pedestrian" \
        >"$out/inference-$mode-$round.log" 2>&1 &
    pids+=($!)
    env "${envs[@]}" "$bin/lkmrl-policy" --params-file config/nodes.yaml --domain-id "$d" --loopback-only \
        --enclave /lkmrl/policy -p "base_policy_model:=$models/level1_car" \
        -p "cola.gradient_buffer:=$models/cola_buffer.safetensors" >"$out/policy-$mode-$round.log" 2>&1 &
    pids+=($!)
    echo "== $mode, round $round" >&2
    env "${envs[@]}" "$bin/examples/latency_probe" --domain-id "$d" --samples "$samples" --warmup 300 \
        --enclave /lkmrl/bridge --node-name bridge --label "$mode-$round" --json "$out/$mode-$round.json" \
        >"$out/probe-$mode-$round.log" 2>&1
    cleanup
}
for r in $(seq 1 "$rounds"); do
    run plain "$r" $((100 + 2 * r))
    run secure "$r" $((101 + 2 * r))
done

PY=python3
[[ -x "$LKMRL_VENV/bin/python" ]] && PY="$LKMRL_VENV/bin/python"
"$PY" - "$out" "$rounds" <<'PY'
import json, statistics, sys
out, rounds = sys.argv[1], int(sys.argv[2])
rows = {m: [json.load(open(f"{out}/{m}-{r}.json"))["round_trip"] for r in range(1, rounds + 1)] for m in ("plain", "secure")}
print(f"{'mode':<7} {'round':>5} {'n':>5} {'p50 us':>8} {'p99 us':>8}")
for m, rs in rows.items():
    for i, rt in enumerate(rs, 1):
        print(f"{m:<7} {i:>5} {rt['n']:>5} {rt['p50_us']:>8.0f} {rt['p99_us']:>8.0f}")
med = {m: {q: statistics.median(rt[q] for rt in rs) for q in ("p50_us", "p99_us")} for m, rs in rows.items()}
for q in ("p50_us", "p99_us"):
    print(f"median over rounds {q[:3]}: plain {med['plain'][q]:.0f} us, secure {med['secure'][q]:.0f} us, "
          f"secure/plain {med['secure'][q] / med['plain'][q]:.2f}x")
json.dump({"rounds": rows, "median": med}, open(f"{out}/results.json", "w"), indent=2)
PY
