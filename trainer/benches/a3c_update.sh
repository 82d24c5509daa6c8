#!/usr/bin/env bash
# One bench run of the same A3C update in our trainer (Rust over tch,
# libtorch 2.13.0) and in PyTorch-Python 2.13.0 (trainer/benches/a3c_update.py),
# with the ratio; docs/performance.md has the figures. Sets up, once, a
# separate venv with PyTorch ($LKMRL_CACHE/torch-venv; the PyPI wheel pulls
# its CUDA libraries, ~5 GB, unused on this CPU-only machine).
#
# Usage: trainer/benches/a3c_update.sh [ROWS]   (default 10,40,640)
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/../../launch_scripts/common.sh"
cd "$LKMRL_ROOT"
rows=${1:-10,40,640}
venv="$LKMRL_CACHE/torch-venv"
if ! "$venv/bin/python" -c "import torch; assert torch.__version__.startswith('2.13.0')" 2>/dev/null; then
    log "installing PyTorch 2.13.0 into $venv (once)"
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --find-links "$LKMRL_CACHE/wheels" torch==2.13.0 numpy
fi
launch_scripts/setup_libtorch.sh >/dev/null
cargo build --release -q -p lkmrl-trainer
out=target/bench-a3c-update
mkdir -p "$out"
target/release/lkmrl-train --quiet bench --update-only --rows "$rows" >"$out/rust.jsonl"
"$venv/bin/python" trainer/benches/a3c_update.py --rows "$rows" >"$out/python.jsonl"
python3 - "$out" <<'PY'
import json, sys
out = sys.argv[1]
load = lambda f: {r["rows"]: r for r in map(json.loads, open(f"{out}/{f}"))}
rust, py = load("rust.jsonl"), load("python.jsonl")
print("| batch (transitions) | Rust + tch: gradient | whole update | PyTorch-Python: gradient | whole update | ratio (update) |")
print("| --- | --- | --- | --- | --- | --- |")
for n in sorted(rust):
    r, p = rust[n], py[n]
    print(f"| {n} | {r['gradient_us']:.0f} us | {r['update_us']:.0f} us | {p['gradient_us']:.0f} us | "
          f"{p['update_us']:.0f} us | {p['update_us'] / r['update_us']:.2f}x |")
PY
