#!/usr/bin/env bash
# The main demo: builds the node suite (release), then runs inference +
# policy + the lock-step simulator with the shipped models for a default set
# of episodes covering every pedestrian type, printing one line per episode
# and the summary table (collision rate, time to destination, belief
# accuracy, COLA updates, safety-shield overrides, decision latency p50/p99),
# then the policy's and the inference node's next /diagnostics report (shield
# overrides, belief state, models with their SHA-256, latency; docs/nodes.md).
# Then a block of street-scene episodes (config/scenes/street.yaml: three
# pedestrians, one stepping out from behind a parked van) through the same
# nodes on the scene / pedestrian_beliefs topics, and a summary of both
# blocks (episodes, collisions, arrivals, mean time to destination).
# Every command passes the runtime safety shield (docs/safety.md).
# With --protocol, instead: the standard pedestrian test protocol
# (scenarios/*.yaml, docs/protocol.md) through the same nodes, one node-suite
# run per car, test and speed (the simulator plays the test's scene at that
# speed, then the empty road), printed per test and speed with the columns
# of `lkmrl-train protocol`.
#
# DDS stays on this machine: loopback-only participants on a domain id of
# the demo's own, and, when the user may create network namespaces (root),
# additionally a fresh loopback-only network namespace.
#
# Usage: launch_scripts/run_demo.sh [options]
#   --episodes-per-type N  episodes per pedestrian type (default 8; 4 types)
#   --scene-episodes N     episodes of the street-scene block (default 12; 0: none)
#   --scene FILE           scene of that block (default config/scenes/street.yaml)
#   --level 1|2            base car policy: models/level1_car or level2_car (default 1)
#   --policy rule          the rule car instead of a learned policy
#   --no-cola              the base policy without COLA adaptation
#   --no-shield            without the safety shield (comparison only: may collide)
#   --greedy               greedy actions instead of sampling
#   --seed N               simulator seed (default 0)
#   --domain-id N          DDS domain (default 87)
#   --summary-json PATH    also write the summary as JSON (default target/demo/summary.json)
#   --record-bag DIR       record the six /lkmrl topics of both blocks into a
#                          rosbag2 MCAP bag DIR
#   --secure               DDS Security (Enforce): makes an SROS2 keystore with
#                          launch_scripts/make_keystore.sh in a temporary folder
#                          and gives every node its enclave (docs/security.md)
#   --test-models          use seeded random test models even if trained ones exist
#   --no-build             skip `cargo build --release`
#   --protocol             run the protocol (below) instead of the two blocks
#   --protocol-all         every test speed of every file (default: each
#                          file's lowest, middle and highest speed)
#   --protocol-cars LIST   comma separated, of rule, autoware, level1, level2
#                          (default rule,autoware)
#   --protocol-scenario F  only this scenario file (repeatable)
#   --protocol-speeds LIST only these test speeds, km/h (comma separated;
#                          each file runs those on its grid)
#   --protocol-repeats N   runs per speed of a learned car (default 1; the
#                          scripted cars are deterministic and run once)
#   --protocol-seed N      run r is seeded derive_seed(N, r) (default 2024,
#                          lkmrl-train protocol's --eval-seed)
#   --protocol-json PATH   also write every run's records as JSON
#   --out DIR              parameter files, logs and summaries (default target/demo)
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$LKMRL_ROOT"

per_type=8
scene_episodes=12
scene_file=config/scenes/street.yaml
level=1
base_policy=network
shield=true
cola=true
selection=sample
seed=0
domain=87
summary="target/demo/summary.json"
record_bag=""
force_test_models=0
build=1
secure=0
protocol=0
protocol_all=0
protocol_cars=rule,autoware
protocol_files=()
protocol_speeds=""
protocol_repeats=1
protocol_seed=2024
protocol_json=""
out=target/demo
orig_args=("$@")
while [[ $# -gt 0 ]]; do
    case "$1" in
        --episodes-per-type) per_type="$2"; shift 2 ;;
        --scene-episodes) scene_episodes="$2"; shift 2 ;;
        --scene) scene_file="$2"; shift 2 ;;
        --level) level="$2"; shift 2 ;;
        --no-cola) cola=false; shift ;;
        --policy)
            case "$2" in
                rule) base_policy=rule ;;
                network) base_policy=network ;;
                *) echo "run_demo.sh: --policy must be rule or network" >&2; exit 2 ;;
            esac
            shift 2 ;;
        --no-shield) shield=false; shift ;;
        --greedy) selection=greedy; shift ;;
        --seed) seed="$2"; shift 2 ;;
        --domain-id) domain="$2"; shift 2 ;;
        --summary-json) summary="$2"; shift 2 ;;
        --record-bag) record_bag="$2"; shift 2 ;;
        --test-models) force_test_models=1; shift ;;
        --secure) secure=1; shift ;;
        --no-build) build=0; shift ;;
        --protocol) protocol=1; shift ;;
        --protocol-all) protocol_all=1; shift ;;
        --protocol-cars) protocol_cars="$2"; shift 2 ;;
        --protocol-scenario) protocol_files+=("$2"); shift 2 ;;
        --protocol-speeds) protocol_speeds="$2"; shift 2 ;;
        --protocol-repeats) protocol_repeats="$2"; shift 2 ;;
        --protocol-seed) protocol_seed="$2"; shift 2 ;;
        --protocol-json) protocol_json="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        -h|--help) sed -n '2,56p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "run_demo.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
[[ "$level" == 1 || "$level" == 2 ]] || { echo "run_demo.sh: --level must be 1 or 2" >&2; exit 2; }
[[ "$scene_episodes" =~ ^[0-9]+$ ]] || { echo "run_demo.sh: --scene-episodes must be a whole number" >&2; exit 2; }
[[ "$scene_episodes" == 0 || -f "$scene_file" ]] || { echo "run_demo.sh: --scene $scene_file does not exist" >&2; exit 2; }
if [[ $protocol == 1 ]]; then
    [[ "$protocol_repeats" =~ ^[1-9][0-9]*$ ]] || { echo "run_demo.sh: --protocol-repeats must be a positive whole number" >&2; exit 2; }
    [[ "$protocol_seed" =~ ^[0-9]+$ ]] || { echo "run_demo.sh: --protocol-seed must be a whole number" >&2; exit 2; }
    for c in ${protocol_cars//,/ }; do
        case "$c" in
            rule|autoware|level1|level2) ;;
            *) echo "run_demo.sh: --protocol-cars: unknown car $c (known: rule, autoware, level1, level2)" >&2; exit 2 ;;
        esac
    done
    [[ ${#protocol_files[@]} -gt 0 ]] || protocol_files=(scenarios/*.yaml)
    for f in "${protocol_files[@]}"; do
        [[ -f "$f" ]] || { echo "run_demo.sh: --protocol-scenario $f does not exist" >&2; exit 2; }
    done
    # The learned cars read both cars' models (checked below).
    [[ ",$protocol_cars," == *",level2,"* ]] && level=2
fi
# Each car has its own COLA buffer and the α validated for it
# (docs/results/mode1.md, mode2.md).
if [[ "$level" == 2 ]]; then
    buffer=cola_buffer_level2.safetensors; alpha=0.001
else
    buffer=cola_buffer.safetensors; alpha=0.001
fi

if [[ $build == 1 && -z "${LKMRL_DEMO_INNER:-}" ]]; then
    log "building the node suite (cargo build --release)"
    cargo build --release -q -p lkmrl-nodes --bins
    if [[ -n "$record_bag" ]]; then
        cargo build --release -q -p lkmrl-bag-tool --bin lkmrl-bag
    fi
fi

# Models: the trainer's in models/, else seeded random TEST models.
models=models
missing=()
for f in "level${level}_car.safetensors" "level${level}_car.json" level1_pedestrian.safetensors \
         level1_pedestrian.json "$buffer"; do
    [[ -f "models/$f" ]] || missing+=("models/$f")
done
if [[ $force_test_models == 1 || ${#missing[@]} -gt 0 ]]; then
    models=target/lkmrl-test-models
    if [[ -z "${LKMRL_DEMO_INNER:-}" ]]; then
        if [[ ${#missing[@]} -gt 0 ]]; then
            log "trained models not found (missing: ${missing[*]})"
        fi
        log "USING SEEDED RANDOM TEST MODELS ($models, nodes/examples/make_test_models.rs):"
        log "the figures below exercise the node suite; they say nothing about LK-MRL driving quality"
        cargo run --release -q -p lkmrl-nodes --example make_test_models -- "$models" >/dev/null
    fi
fi

# Re-run inside a loopback-only network namespace when we may (after the
# build, which may need the package registry).
if [[ -z "${LKMRL_DEMO_INNER:-}" ]] && unshare -n true 2>/dev/null; then
    export LKMRL_DEMO_INNER=1
    in_loopback_netns "$0" "${orig_args[@]}"
    exit $?
fi

mkdir -p "$out/logs" "$(dirname "$summary")"

# ---- the protocol (--protocol): one node-suite run per car, test and speed ----
if [[ $protocol == 1 ]]; then
    pdir="$out/protocol"
    rm -rf "$pdir"
    mkdir -p "$pdir/logs"
    # A file's test speeds: all of them, the ones asked for, or its lowest,
    # middle and highest.
    file_speeds() {
        local all
        all=$(sed -n 's/^ *speeds_kmh: *\[\(.*\)\]/\1/p' "$1" | tr -d ' ')
        if [[ -n "$protocol_speeds" ]]; then
            local v
            for v in ${protocol_speeds//,/ }; do
                [[ ",$all," == *",$v,"* ]] && printf '%s ' "$v"
            done
            echo
        elif [[ $protocol_all == 1 ]]; then
            echo "${all//,/ }"
        else
            local a=(${all//,/ })
            local n=${#a[@]}
            printf '%s\n' "${a[0]}" "${a[$((n / 2))]}" "${a[$((n - 1))]}" | uniq | tr '\n' ' '
        fi
    }
    car_params() { # car -> the policy's parameters of that car
        case "$1" in
            rule) echo "    base_policy: rule" ;;
            autoware) echo "    base_policy: autoware" ;;
            level1) printf '    base_policy: network\n    base_policy_model: %s\n    cola:\n      enabled: true\n      alpha: 0.001\n      gradient_buffer: %s\n' \
                "$models/level1_car" "$models/cola_buffer.safetensors" ;;
            level2) printf '    base_policy: network\n    base_policy_model: %s\n    cola:\n      enabled: false\n' "$models/level2_car" ;;
        esac
    }
    log "protocol through the node suite: cars $protocol_cars, safety shield $shield, models $models, domain $domain"
    rc=0
    for f in "${protocol_files[@]}"; do
        stem=$(basename "$f" .yaml)
        for v in $(file_speeds "$f"); do
            for c in ${protocol_cars//,/ }; do
                runs=1
                [[ $c == level1 || $c == level2 ]] && runs=$protocol_repeats
                run="${stem}_${v}_${c}"
                {
                    echo "# Written by launch_scripts/run_demo.sh --protocol ($f at $v km/h, car $c)."
                    echo "/**:"
                    echo "  ros__parameters:"
                    echo "    scenario_file: $f"
                    echo "    test_speed_kmh: $v"
                    echo "simulator:"
                    echo "  ros__parameters:"
                    echo "    episodes: $((2 * runs))"
                    echo "    seed: $protocol_seed"
                    echo "    level1_pedestrian_model: $models/level1_pedestrian"
                    echo "    status_period_steps: 0"
                    echo "inference:"
                    echo "  ros__parameters:"
                    echo "    level1_pedestrian_model: $models/level1_pedestrian"
                    echo "policy:"
                    echo "  ros__parameters:"
                    car_params "$c"
                    echo "    action_selection: $selection"
                    echo "    safety:"
                    echo "      enabled: $shield"
                } >"$pdir/$run.yaml"
                "$LKMRL_ROOT/launch_scripts/run_nodes.sh" --params-file config/nodes.yaml \
                    --params-file "$pdir/$run.yaml" --domain-id "$domain" --loopback-only \
                    --log-dir "$pdir/logs/$run" --quiet-core --sim-arg --summary-json \
                    --sim-arg "$pdir/$run.json" >"$pdir/logs/$run.out" 2>&1 || {
                    rc=$?
                    log "protocol run $run failed (exit $rc); its output: $pdir/logs/$run.out"
                    break 3
                }
                echo "  $run done"
            done
        done
    done
    python3 - "$pdir" "${protocol_json:-}" <<'PY'
import glob, json, os, sys

pdir, out = sys.argv[1], sys.argv[2]
cars = {"rule": "rule car", "autoware": "Autoware-style car", "level1": "level-1 car + COLA", "level2": "level-2 car"}
rows = []
for path in sorted(glob.glob(os.path.join(pdir, "*.json"))):
    stem, speed, car = os.path.basename(path)[:-5].rsplit("_", 2)
    episodes = json.load(open(path))["episodes"]
    tests = [e for e in episodes if e["pedestrian_model"] != "empty_road"]
    empty = [e for e in episodes if e["pedestrian_model"] == "empty_road"]
    rows.append({"scenario": stem, "speed_kmh": float(speed), "car": car, "tests": tests, "empty_road": empty})
rows.sort(key=lambda r: (r["scenario"], r["speed_kmh"], list(cars).index(r["car"])))
print(f"\n{'test':<18} {'km/h':>5}  {'car':<20} {'avoided':>7} {'impact':>7} {'reduct.':>7} {'min clr':>8} {'time lost':>9} {'overrides':>9}")
for r in rows:
    t = r["tests"]
    avoided = sum(e["outcome"] != "collision" for e in t)
    impact = max([e.get("impact_speed_kmh") or 0.0 for e in t], default=0.0)
    clearance = min(e.get("min_clearance", float("inf")) for e in t)
    # As lkmrl-train protocol: the mean over runs that arrived on both roads.
    lost = [a["time_to_destination"] - b["time_to_destination"] for a, b in zip(t, r["empty_road"])
            if a["time_to_destination"] is not None and b["time_to_destination"] is not None]
    timeouts = sum(e["outcome"] == "timeout" for e in t)
    lost = "timeout" if not lost else f"{sum(lost) / len(lost):.2f} s" + (f" ({timeouts} timeout)" if timeouts else "")
    overrides = sum(e["shield_overrides"] for e in t) / max(len(t), 1)
    print(f"{r['scenario']:<18} {r['speed_kmh']:>5g}  {cars[r['car']]:<20} {avoided:>3}/{len(t):<3} {impact:>7.1f} "
          f"{r['speed_kmh'] - impact:>7.1f} {clearance:>6.2f} m {lost:>9} {overrides:>9.1f}")
if out:
    json.dump(rows, open(out, "w"), indent=1)
PY
    log "protocol node-suite runs: $pdir (parameter files, summaries, logs)"
    exit $rc
fi
episodes=$((per_type * 4))
overlay="$out/params.yaml"
cat >"$overlay" <<YAML
# Written by launch_scripts/run_demo.sh (applied after config/nodes.yaml).
simulator:
  ros__parameters:
    mode: lockstep
    episodes: $episodes
    pedestrian_model: mix
    mix_models: [level0_type1, level0_type2, level0_type3, level1]
    mix_order: cycle
    seed: $seed
    level1_pedestrian_model: $models/level1_pedestrian
    print_peer_diagnostics: true
inference:
  ros__parameters:
    level1_pedestrian_model: $models/level1_pedestrian
policy:
  ros__parameters:
    base_policy: $base_policy
    base_policy_model: $models/level${level}_car
    action_selection: $selection
    cola:
      enabled: $cola
      alpha: $alpha
      gradient_buffer: $models/$buffer
    safety:
      enabled: $shield
YAML

keystore=""
if [[ $secure == 1 ]]; then
    keystore=$(mktemp -d "${TMPDIR:-/tmp}/lkmrl-keystore.XXXXXX")
    "$LKMRL_ROOT/launch_scripts/make_keystore.sh" "$keystore" >"$out/logs/keystore.log"
    export ROS_SECURITY_ENABLE=true ROS_SECURITY_STRATEGY=Enforce ROS_SECURITY_KEYSTORE="$keystore"
    log "DDS Security (Enforce): keystore $keystore, enclaves /lkmrl/<node>"
fi

sim_args=(--summary-json "$summary")
if [[ $secure == 1 ]]; then
    # The simulator starts once its own peers have matched; under DDS
    # Security the inference -> policy pair may still be exchanging keys
    # then (docs/security.md), so settle longer before the first episode or
    # the first beliefs reach the policy late and the summary differs.
    sim_args+=(-p start_delay_ms:=5000)
fi
recorder_pid=""
if [[ -n "$record_bag" ]]; then
    # ---- HOOK (bags): record the run with the bags crate's recorder. ----
    if [[ -x target/release/lkmrl-bag ]]; then
        log "recording the /lkmrl topics into $record_bag"
        target/release/lkmrl-bag record --output "$record_bag" --domain-id "$domain" --enclave /lkmrl/bag_record \
            >"$out/logs/recorder.log" 2>&1 &
        recorder_pid=$!
        # The simulator starts once the recorder subscribed too.
        sim_args+=(-p wait_for_subscribers:=3)
    else
        log "--record-bag: target/release/lkmrl-bag not found (bags crate not built); not recording"
    fi
    # ---- end of HOOK (bags) ----
fi
stop_recorder() {
    if [[ -n "$recorder_pid" ]] && kill -0 "$recorder_pid" 2>/dev/null; then
        kill -INT "$recorder_pid" 2>/dev/null || true
        wait "$recorder_pid" 2>/dev/null || true
        log "bag: $record_bag (recorder log $out/logs/recorder.log)"
    fi
    recorder_pid=""
}
finish() {
    stop_recorder
    [[ -n "$keystore" ]] && rm -rf "$keystore"
    return 0
}
trap finish EXIT

car="level-$level car, COLA $cola"
[[ $base_policy == rule ]] && car="rule car"
log "lock-step run: $episodes episodes ($per_type per pedestrian type), $car, safety shield $shield, models $models, domain $domain"
sim_arg_opts=()
for a in "${sim_args[@]}"; do sim_arg_opts+=(--sim-arg "$a"); done
rc=0
"$LKMRL_ROOT/launch_scripts/run_nodes.sh" --params-file config/nodes.yaml --params-file "$overlay" \
    --domain-id "$domain" --loopback-only --log-dir "$out/logs" --quiet-core "${sim_arg_opts[@]}" || rc=$?

# ---- the street-scene block: the same nodes and models on a scene file ----
scene_summary="${summary%.json}_scene.json"
if [[ $rc == 0 && $scene_episodes -gt 0 ]]; then
    scene_overlay="$out/params_scene.yaml"
    {
        echo "# Written by launch_scripts/run_demo.sh (the street-scene block, after $overlay)."
        for node in simulator inference policy; do
            echo "$node:"
            echo "  ros__parameters:"
            echo "    scenario_file: $scene_file"
            [[ $node == simulator ]] && echo "    episodes: $scene_episodes"
        done
    } >"$scene_overlay"
    scene_args=()
    for a in "${sim_args[@]}"; do
        [[ "$a" == "$summary" ]] && a="$scene_summary"
        scene_args+=(--sim-arg "$a")
    done
    log "street-scene block: $scene_episodes episodes of $scene_file, $car, safety shield $shield"
    "$LKMRL_ROOT/launch_scripts/run_nodes.sh" --params-file config/nodes.yaml --params-file "$overlay" \
        --params-file "$scene_overlay" --domain-id "$domain" --loopback-only --log-dir "$out/logs/scene" \
        --quiet-core "${scene_args[@]}" || rc=$?
fi
stop_recorder

# ---- both blocks in one table (from the simulator's summary JSONs) ----
block_line() {
    python3 - "$1" "$2" <<'PY'
import json, sys
name, path = sys.argv[1], sys.argv[2]
t = json.load(open(path))["total"]
mean = t.get("mean_time_to_destination")
mean = f"{mean:.2f} s" if mean is not None else "-"
print(f"  {name:<28} {t['episodes']:>8} {t['collisions']:>10} {t['arrivals']:>8} {t['timeouts']:>8}  {mean:>9}")
PY
}
if [[ -f "$summary" ]]; then
    echo
    echo "demo summary ($car, safety shield $shield)"
    printf '  %-28s %8s %10s %8s %8s  %9s\n' block episodes collisions arrivals timeouts "mean time"
    block_line "one pedestrian (4 types)" "$summary"
    if [[ $scene_episodes -gt 0 && -f "$scene_summary" ]]; then
        block_line "scene $(basename "$scene_file")" "$scene_summary"
    fi
fi
[[ $scene_episodes -gt 0 ]] && log "street-scene summary JSON: $scene_summary"
log "summary JSON: $summary; node logs: $out/logs/"
exit $rc
