#!/usr/bin/env bash
# The training ablation of docs/training.md: trains the level-1 car once per
# config/ablation/*.yaml (A3C, seed 1, against the level-0 mixture) into
# target/ablation/<row>/, then evaluates each on the validation seeds (1013,
# 4000 episodes of the mixture): shielded with sampled and greedy actions,
# and unshielded. Prints one markdown row per config.
#
# Usage: launch_scripts/ablation.sh [ROW_GLOB]   (e.g. '0[89]*')
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$LKMRL_ROOT"
"$LKMRL_ROOT/launch_scripts/setup_libtorch.sh" >/dev/null
cargo build --release -q -p lkmrl-trainer
train=target/release/lkmrl-train
episodes=${LKMRL_ABLATION_EPISODES:-4000}
echo "| row | return shielded, sampled | greedy | return unshielded | collisions unshielded | time to destination s | shield overrides | training episodes | env steps | minutes |"
echo "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
for cfg in config/ablation/${1:-*}.yaml; do
    row=$(basename "$cfg" .yaml)
    out=target/ablation/$row
    mkdir -p "$out"
    "$train" --quiet --fresh --config "$cfg" --models "$out" car >"$out/train.log" 2>&1 || { echo "| $row | training failed, see $out/train.log |"; continue; }
    model="$out/level1_car"
    ev() { "$train" --quiet --models "$out" evaluate --car "$model" --episodes "$episodes" --eval-seed 1013 --json "$@" | head -1; }
    s=$(ev); g=$(ev --greedy); u=$(ev --no-shield)
    python3 - "$row" "$model.json" "$s" "$g" "$u" <<'PY'
import json, sys
row, meta, s, g, u = sys.argv[1], json.load(open(sys.argv[2])), *map(json.loads, sys.argv[3:])
t = meta["training"]
ci = lambda c: f'{c["mean_reward"]:.2f} ± {c["mean_reward_ci"]:.2f}'
print(f'| {row} | {ci(s)} | {ci(g)} | {ci(u)} | {100*u["collision_rate"]:.2f}% | {s["time_to_destination"] or float("nan"):.2f} | '
      f'{100*s["override_rate"]:.1f}% | {t["episodes"]} | {t["env_steps"]/1e6:.1f} M | {t["wall_s"]/60:.1f} |')
PY
done
