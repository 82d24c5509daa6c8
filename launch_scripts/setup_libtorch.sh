#!/usr/bin/env bash
# Fetch a CPU-usable libtorch 2.13.0 for the `tch` crate (used by trainer/).
#
# Source: the Python package index's torch 2.13.0 wheel (its torch/include and
# torch/lib form a libtorch), plus the two small NVIDIA wheels whose libcudart
# and libcupti libtorch_cpu.so needs at load time (no GPU is used). Wheels are
# pinned by sha256 and checked on every fresh download.
#
# Result: ${LKMRL_CACHE:-$HOME/.cache/lkmrl}/libtorch-2.13.0/
#           torch/{include,lib,build-version}   <- LIBTORCH
#           nvidia/cu13/lib/{libcudart,libcupti}.so.13  (found via the
#                                  libraries' $ORIGIN/../../nvidia/cu13/lib RPATH)
#         and the symlink <repo>/.libtorch -> that folder, which
#         .cargo/config.toml points LIBTORCH at.
#
# Idempotent: prints nothing when everything is in place. An interrupted run
# is redone (the stamp file is written last). The wheels are deleted after a
# successful extraction (set LKMRL_KEEP_WHEELS=1 to keep them); a later run
# only needs them again if the extracted folder is removed, and then downloads
# them again. See docs/libtorch.md.
set -euo pipefail

TORCH_VERSION=2.13.0
CACHE="${LKMRL_CACHE:-$HOME/.cache/lkmrl}"
WHEELS="$CACHE/wheels"
DEST="$CACHE/libtorch-$TORCH_VERSION"
STAMP="$DEST/.lkmrl-complete"
REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
LINK="$REPO_ROOT/.libtorch"

# requirement | wheel file name | sha256 | what to extract (files, or
# folders ending in /). libtorch_cuda*.so are left out on purpose: if present,
# torch-sys links them, and they need the whole CUDA stack.
WHEEL_TABLE="\
torch==2.13.0|torch-2.13.0-cp311-cp311-manylinux_2_28_x86_64.whl|60fcdcb2f3876e21146cb4524ef06397d727ca9ad5f020818547e25075fe3cb7|torch/include/ torch/lib/libc10.so torch/lib/libtorch.so torch/lib/libtorch_cpu.so torch/lib/libgomp.so.1 torch-2.13.0.dist-info/licenses/
nvidia-cuda-runtime==13.0.96|nvidia_cuda_runtime-13.0.96-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl|7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548|nvidia/cu13/lib/libcudart.so.13 nvidia_cuda_runtime-13.0.96.dist-info/licenses/
nvidia-cuda-cupti==13.0.85|nvidia_cuda_cupti-13.0.85-py3-none-manylinux_2_25_x86_64.whl|4eb01c08e859bf924d222250d2e8f8b8ff6d3db4721288cf35d14252a4d933c8|nvidia/cu13/lib/libcupti.so.13 nvidia_cuda_cupti-13.0.85.dist-info/licenses/"
# Changing the table changes the stamp, so an older extraction is redone.
RECIPE="recipe-1
$WHEEL_TABLE"

say() { echo "setup_libtorch: $*"; }
die() { echo "setup_libtorch: error: $*" >&2; exit 1; }

is_complete() {
    [[ -f "$STAMP" ]] && [[ "$(cat "$STAMP")" == "$RECIPE" ]] &&
        [[ -f "$DEST/torch/lib/libtorch_cpu.so" ]] &&
        [[ -f "$DEST/torch/include/torch/csrc/api/include/torch/all.h" ]] &&
        [[ -f "$DEST/nvidia/cu13/lib/libcudart.so.13" ]] &&
        [[ -f "$DEST/nvidia/cu13/lib/libcupti.so.13" ]]
}

ensure_link() {
    if [[ -L "$LINK" ]]; then
        [[ "$(readlink "$LINK")" == "$DEST" ]] && return 0
        say "repointing $LINK -> $DEST (was $(readlink "$LINK"))"
    elif [[ -e "$LINK" ]]; then
        die "$LINK exists and is not a symlink; move it away and rerun"
    else
        say "linking $LINK -> $DEST"
    fi
    ln -sfn "$DEST" "$LINK"
}

sha256_of() { sha256sum "$1" | cut -d' ' -f1; }

fetch_wheel() { # requirement file sha256
    local req="$1" file="$2" sha="$3" tmp
    if [[ -f "$WHEELS/$file" ]]; then
        [[ "$(sha256_of "$WHEELS/$file")" == "$sha" ]] && return 0
        say "cached $file has a wrong sha256; downloading it again"
        rm -f "$WHEELS/$file"
    fi
    say "downloading $file"
    tmp="$WHEELS/.partial"
    rm -rf "$tmp"
    mkdir -p "$tmp"
    printf '%s --hash=sha256:%s\n' "$req" "$sha" >"$tmp/req.txt"
    python3 -m pip download --quiet --no-deps --only-binary=:all: \
        --require-hashes -r "$tmp/req.txt" -d "$tmp" \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_25_x86_64 \
        --platform manylinux_2_17_x86_64 --python-version 3.11 \
        --implementation cp --abi cp311 ||
        die "pip download of $req failed"
    [[ -f "$tmp/$file" ]] || die "pip did not produce $file"
    local got
    got="$(sha256_of "$tmp/$file")"
    [[ "$got" == "$sha" ]] || die "sha256 mismatch for $file: got $got, want $sha"
    mv "$tmp/$file" "$WHEELS/$file"
    rm -rf "$tmp"
}

extract() { # wheel dest prefixes...
    python3 - "$@" <<'PY'
import os, sys, zipfile
wheel, dest, *wanted = sys.argv[1:]
n = size = 0
with zipfile.ZipFile(wheel) as z:
    for info in z.infolist():
        name = info.filename
        if info.is_dir() or not any(
            name.startswith(w) if w.endswith("/") else name == w for w in wanted
        ):
            continue
        if name.startswith("/") or ".." in name.split("/"):
            sys.exit(f"unsafe path in {wheel}: {name}")
        out = os.path.join(dest, name)
        os.makedirs(os.path.dirname(out), exist_ok=True)
        with z.open(info) as src, open(out, "wb") as dst:  # CRC checked on read
            while chunk := src.read(1 << 20):
                dst.write(chunk)
        mode = (info.external_attr >> 16) & 0o777
        os.chmod(out, mode if mode else 0o644)
        n += 1
        size += info.file_size
for w in wanted:  # every single file asked for must have been there
    if not w.endswith("/") and not os.path.isfile(os.path.join(dest, w)):
        sys.exit(f"{w} not found in {wheel}")
print(f"setup_libtorch:   {os.path.basename(wheel)}: {n} files, {size / 1e6:.1f} MB")
PY
}

if is_complete; then
    ensure_link
    exit 0
fi

command -v python3 >/dev/null || die "python3 is needed"
python3 -m pip --version >/dev/null 2>&1 || die "python3 -m pip is needed"
mkdir -p "$WHEELS"
exec 9>"$CACHE/.setup_libtorch.lock"
flock 9
if is_complete; then # another run finished while we waited for the lock
    ensure_link
    exit 0
fi

say "setting up libtorch $TORCH_VERSION in $DEST"
while IFS='|' read -r req file sha _; do
    fetch_wheel "$req" "$file" "$sha"
done <<<"$WHEEL_TABLE"

TMP_DEST="$DEST.partial"
rm -rf "$TMP_DEST"
mkdir -p "$TMP_DEST"
say "extracting"
while IFS='|' read -r req file sha wanted; do
    # shellcheck disable=SC2086 # the list is space-separated on purpose
    extract "$WHEELS/$file" "$TMP_DEST" $wanted
done <<<"$WHEEL_TABLE"

# torch-sys checks <LIBTORCH>/build-version against the version tch expects;
# the official libtorch archives ship it, the wheel does not: write it from
# the wheel's own version (e.g. 2.13.0+cu130).
TORCH_WHEEL="$(head -n1 <<<"$WHEEL_TABLE" | cut -d'|' -f2)"
python3 - "$WHEELS/$TORCH_WHEEL" "$TMP_DEST/torch/build-version" <<'PY'
import re, sys, zipfile
wheel = sys.argv[1]
text = zipfile.ZipFile(wheel).read("torch/version.py").decode()
version = re.search(r"__version__\s*=\s*'([^']+)'", text).group(1)
open(sys.argv[2], "w").write(version + "\n")
PY

printf '%s' "$RECIPE" >"$TMP_DEST/.lkmrl-complete"
rm -rf "$DEST"
mv "$TMP_DEST" "$DEST"
say "done: $(du -sh "$DEST" | cut -f1) in $DEST (torch $(cat "$DEST/torch/build-version"))"

if [[ "${LKMRL_KEEP_WHEELS:-0}" != 1 ]]; then
    say "removing the downloaded wheels (LKMRL_KEEP_WHEELS=1 keeps them)"
    while IFS='|' read -r _ file _ _; do
        rm -f "$WHEELS/$file"
    done <<<"$WHEEL_TABLE"
    rmdir "$WHEELS" 2>/dev/null || true
fi
ensure_link
