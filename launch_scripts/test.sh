#!/usr/bin/env bash
# The whole test suite: set-up, format and lint checks, every Rust test and
# the Python (rclpy / rosbags) harness. Tests that start DDS participants run
# inside a loopback-only network namespace.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$LKMRL_ROOT"

"$LKMRL_ROOT/launch_scripts/setup.sh"

log "cargo fmt --check"
cargo fmt --all -- --check
log "cargo clippy (all targets, warnings are errors)"
cargo clippy --workspace --all-targets -- -D warnings
log "building tests and release binaries"
cargo test --workspace --no-run -q
cargo build --workspace --release -q --bins

# Corpus, property and fault tests write their totals (cases tried,
# crashes, counts) here; they are printed at the end.
export LKMRL_TOTALS_DIR="$LKMRL_ROOT/target/test-totals"
rm -rf "$LKMRL_TOTALS_DIR"
mkdir -p "$LKMRL_TOTALS_DIR"

log "Rust tests (loopback-only network namespace)"
in_loopback_netns cargo test --workspace --offline -q

log "Python harness (rclpy, rosbags) (loopback-only network namespace)"
in_loopback_netns "$LKMRL_VENV/bin/python" -m pytest -q tests

log "totals of the corpus, property and fault tests"
for f in "$LKMRL_TOTALS_DIR"/*.txt; do
  [ -e "$f" ] || continue
  echo "--- $(basename "$f" .txt)"
  cat "$f"
done
