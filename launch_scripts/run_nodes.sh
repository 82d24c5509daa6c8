#!/usr/bin/env bash
# Starts the LK-MRL node suite — inference, policy, simulator — with a
# parameter file, and tears all three down cleanly on exit, Ctrl-C or
# SIGTERM (SIGINT to each node, then SIGKILL after a grace period).
#
# Usage: launch_scripts/run_nodes.sh [options] [-- extra args for every node]
#   --params-file PATH   parameter file (default config/nodes.yaml); repeatable,
#                        later files override earlier ones
#   --bin-dir DIR        where the binaries are (default target/release)
#   --domain-id N        DDS domain (default $ROS_DOMAIN_ID, else 0)
#   --loopback-only      loopback-only DDS participants
#   --no-simulator       start only inference + policy (drive them yourself)
#   --sim-arg ARG        extra argument for the simulator only (repeatable)
#   --policy-arg ARG     extra argument for the policy only (repeatable)
#   --inference-arg ARG  extra argument for the inference node only (repeatable)
#   --log-dir DIR        also write each node's output to DIR/<node>.log
#   --quiet-core         with --log-dir: inference/policy output only to their
#                        log files (the terminal shows the simulator)
#   --enclaves PREFIX    DDS Security enclave prefix: each node runs with
#                        --enclave PREFIX/<node> (default /lkmrl; used only when
#                        ROS_SECURITY_ENABLE=true, see docs/security.md)
# The script returns when the simulator finishes (its exit code), or runs
# until interrupted with --no-simulator. Run from anywhere; paths in the
# parameter file are relative to the repository root.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$LKMRL_ROOT"

params=()
bin_dir="target/release"
domain_args=()
loopback=()
with_sim=1
sim_args=()
policy_args=()
inference_args=()
common_args=()
log_dir=""
quiet_core=0
enclaves=/lkmrl
while [[ $# -gt 0 ]]; do
    case "$1" in
        --params-file) params+=("$2"); shift 2 ;;
        --bin-dir) bin_dir="$2"; shift 2 ;;
        --domain-id) domain_args=(--domain-id "$2"); shift 2 ;;
        --loopback-only) loopback=(--loopback-only); shift ;;
        --no-simulator) with_sim=0; shift ;;
        --sim-arg) sim_args+=("$2"); shift 2 ;;
        --policy-arg) policy_args+=("$2"); shift 2 ;;
        --inference-arg) inference_args+=("$2"); shift 2 ;;
        --log-dir) log_dir="$2"; shift 2 ;;
        --quiet-core) quiet_core=1; shift ;;
        --enclaves) enclaves="${2%/}"; shift 2 ;;
        --) shift; common_args=("$@"); break ;;
        -h|--help) sed -n '2,23p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "run_nodes.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done

for b in lkmrl-inference lkmrl-policy lkmrl-simulator; do
    [[ -x "$bin_dir/$b" ]] || { echo "run_nodes.sh: $bin_dir/$b not found; build with: cargo build --release -p lkmrl-nodes" >&2; exit 1; }
done
[[ ${#params[@]} -gt 0 ]] || params=(config/nodes.yaml)
param_args=()
for f in "${params[@]}"; do
    [[ -f "$f" ]] || { echo "run_nodes.sh: parameter file $f not found" >&2; exit 1; }
    param_args+=(--params-file "$f")
done
[[ -n "$log_dir" ]] && mkdir -p "$log_dir"

pids=()
names=()
start_node() { # name args...
    local name="$1"; shift
    if [[ -n "$log_dir" && $quiet_core == 1 ]]; then
        "$@" >"$log_dir/$name.log" 2>&1 &
    elif [[ -n "$log_dir" ]]; then
        "$@" > >(tee "$log_dir/$name.log") 2>&1 &
    else
        "$@" &
    fi
    pids+=($!)
    names+=("$name")
}

teardown_done=0
teardown() {
    [[ $teardown_done == 1 ]] && return
    teardown_done=1
    local i
    for i in "${!pids[@]}"; do
        kill -INT "${pids[$i]}" 2>/dev/null || true
    done
    local deadline=$((SECONDS + 5))
    for i in "${!pids[@]}"; do
        while kill -0 "${pids[$i]}" 2>/dev/null && ((SECONDS < deadline)); do sleep 0.1; done
        if kill -0 "${pids[$i]}" 2>/dev/null; then
            log "${names[$i]} did not stop within 5 s; killing it"
            kill -KILL "${pids[$i]}" 2>/dev/null || true
        fi
        wait "${pids[$i]}" 2>/dev/null || true
    done
}
trap teardown EXIT
trap 'teardown; exit 130' INT
trap 'teardown; exit 143' TERM

node_args=("${param_args[@]}" "${domain_args[@]}" "${loopback[@]}" "${common_args[@]}")
start_node inference "$bin_dir/lkmrl-inference" "${node_args[@]}" --enclave "$enclaves/inference" "${inference_args[@]}"
start_node policy "$bin_dir/lkmrl-policy" "${node_args[@]}" --enclave "$enclaves/policy" "${policy_args[@]}"
if [[ $with_sim == 1 ]]; then
    if [[ -n "$log_dir" ]]; then
        "$bin_dir/lkmrl-simulator" "${node_args[@]}" --enclave "$enclaves/simulator" "${sim_args[@]}" > >(tee "$log_dir/simulator.log") 2>&1 &
    else
        "$bin_dir/lkmrl-simulator" "${node_args[@]}" --enclave "$enclaves/simulator" "${sim_args[@]}" &
    fi
    sim_pid=$!
    # Forward Ctrl-C to the simulator first so it publishes its final status.
    trap 'kill -INT $sim_pid 2>/dev/null || true; wait $sim_pid 2>/dev/null; teardown; exit 130' INT
    trap 'kill -INT $sim_pid 2>/dev/null || true; wait $sim_pid 2>/dev/null; teardown; exit 143' TERM
    # A node that dies (e.g. refused to start: missing model) ends the run.
    while kill -0 "$sim_pid" 2>/dev/null; do
        for i in "${!pids[@]}"; do
            if ! kill -0 "${pids[$i]}" 2>/dev/null; then
                rc=0; wait "${pids[$i]}" || rc=$?
                log "${names[$i]} exited (code $rc); stopping the simulator"
                if [[ -n "$log_dir" && -f "$log_dir/${names[$i]}.log" ]]; then
                    tail -n 5 "$log_dir/${names[$i]}.log" >&2
                fi
                kill -INT "$sim_pid" 2>/dev/null || true
                wait "$sim_pid" 2>/dev/null || true
                teardown
                exit 1
            fi
        done
        sleep 0.2
    done
    rc=0
    wait "$sim_pid" || rc=$?
    teardown
    exit $rc
else
    log "inference + policy running (pids ${pids[*]}); Ctrl-C stops them"
    wait
fi
