#!/usr/bin/env bash
# Sets up the Python/rclpy test environment of lkmrl:
#   1. Debian build tools if missing (cc, c++, make),
#   2. a venv at ${LKMRL_CACHE:-$HOME/.cache/lkmrl}/venv with the exact pins of
#      tests/requirements.txt (ROS 2 Kilted wheels: rclpy + Fast DDS, the
#      rosidl build tools, rosbags, pytest),
#   3. the ROS 2 interface package msgs/ (lkmrl_msgs), built with plain cmake
#      against that venv into a prefix of its own keyed by the hash of the
#      msgs/ sources: ${LKMRL_CACHE}/lkmrl_msgs/<hash>/. Worktrees with
#      different .msg files (branches) each get their own build and never
#      overwrite each other's; the same sources share one. The prefix of
#      this tree is written to target/lkmrl_msgs.prefix, which
#      tests/lkmrl_msgs_env.py reads (tests/conftest.py and the benches call
#      it before importing lkmrl_msgs: it preloads the prefix's libraries
#      and puts its package first on sys.path, so it wins over any other
#      lkmrl_msgs, e.g. one an older set-up installed into the venv).
#   3b. the upstream interface packages of msgs/upstream/ that have no wheel
#      (vision_msgs, ackermann_msgs, autoware_perception_msgs,
#      autoware_control_msgs), built the same way from their verbatim .msg
#      files into one prefix keyed by their hash:
#      ${LKMRL_CACHE}/upstream_msgs/<hash>/ (pointer target/upstream_msgs.prefix,
#      read by tests/lkmrl_msgs_env.py's activate_upstream()).
#   4. the Python package cluster/ (lkmrl_cluster: sweeps and fleet evaluation
#      on Ray), installed (not editable) into the venv, so
#      `python -m lkmrl_cluster` works there.
#
# Idempotent: the venv keeps a stamp (hash of the requirements), each
# lkmrl_msgs prefix a completion mark; a second run is a fast no-op. A
# change of any file under msgs/msg, CMakeLists.txt, package.xml or the
# requirements gives a new hash, hence a new build. Prefixes unused for 14
# days are removed. Safe to run concurrently (one run at a time holds a lock).
#
# Environment:
#   LKMRL_CACHE   cache folder (default ~/.cache/lkmrl), outside the repo so
#                 fresh clones reuse it
#   LKMRL_PYTHON  interpreter for the venv (default python3; must be 3.11)
#   LKMRL_FORCE=1 rebuild this tree's lkmrl_msgs even if it is complete
#
# Usage: launch_scripts/setup_python.sh && "$HOME/.cache/lkmrl/venv/bin/python" -m pytest tests
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
CACHE="${LKMRL_CACHE:-$HOME/.cache/lkmrl}"
VENV="$CACHE/venv"
REQ="$REPO/tests/requirements.txt"
PY="${LKMRL_PYTHON:-python3}"
REQ_STAMP="$VENV/.lkmrl-requirements.sha256"
POINTER="$REPO/target/lkmrl_msgs.prefix"
CLUSTER_STAMP="$VENV/.lkmrl-cluster.sha256"
START=$SECONDS

log() { echo "setup_python: $*"; }

mkdir -p "$CACHE"
exec 9>"$CACHE/setup.lock"
if ! flock -n 9; then
    log "another setup is running; waiting for it"
    flock 9
fi

hash_of() { sha256sum "$@" | sha256sum | cut -d' ' -f1; }

req_hash="$(hash_of "$REQ")"
msgs_inputs=(CMakeLists.txt package.xml)
while IFS= read -r f; do msgs_inputs+=("$f"); done < <(cd "$REPO/msgs" && find msg cmake -type f | LC_ALL=C sort)
msgs_hash="$(cd "$REPO/msgs" && hash_of "${msgs_inputs[@]}")"
# The msgs build depends on the venv contents too.
msgs_hash="$(printf '%s %s\n' "$msgs_hash" "$req_hash" | sha256sum | cut -d' ' -f1)"
MSGS_PREFIX="$CACHE/lkmrl_msgs/${msgs_hash:0:16}"
BUILD="$CACHE/build/lkmrl_msgs-${msgs_hash:0:16}"
MSGS_DONE="$MSGS_PREFIX/.lkmrl-complete"

# Upstream packages without a wheel: the folders of msgs/upstream/ with a
# CMakeLists.txt of ours.
UPSTREAM_PKGS=()
while IFS= read -r f; do UPSTREAM_PKGS+=("$(basename "$(dirname "$f")")"); done \
    < <(cd "$REPO/msgs/upstream" && find . -mindepth 2 -maxdepth 2 -name CMakeLists.txt | LC_ALL=C sort)
upstream_inputs=(cmake/wheel_include_dirs.cmake upstream/rosidl_package.cmake)
while IFS= read -r f; do upstream_inputs+=("$f"); done \
    < <(cd "$REPO/msgs" && for p in "${UPSTREAM_PKGS[@]}"; do find "upstream/$p" -type f; done | LC_ALL=C sort)
upstream_hash="$(cd "$REPO/msgs" && hash_of "${upstream_inputs[@]}")"
upstream_hash="$(printf '%s %s\n' "$upstream_hash" "$req_hash" | sha256sum | cut -d' ' -f1)"
UPSTREAM_PREFIX="$CACHE/upstream_msgs/${upstream_hash:0:16}"
UPSTREAM_DONE="$UPSTREAM_PREFIX/.lkmrl-complete"
UPSTREAM_POINTER="$REPO/target/upstream_msgs.prefix"

# Records this tree's prefixes for tests/lkmrl_msgs_env.py and marks them used.
use_prefix() {
    mkdir -p "$(dirname "$POINTER")"
    printf '%s\n' "$MSGS_PREFIX" >"$POINTER.tmp" && mv "$POINTER.tmp" "$POINTER"
    touch "$MSGS_DONE"
    printf '%s\n' "$UPSTREAM_PREFIX" >"$UPSTREAM_POINTER.tmp" && mv "$UPSTREAM_POINTER.tmp" "$UPSTREAM_POINTER"
    touch "$UPSTREAM_DONE"
}

cluster_hash="$(cd "$REPO/cluster" && hash_of pyproject.toml $(find lkmrl_cluster -name '*.py' | LC_ALL=C sort))"
cluster_hash="$(printf '%s %s\n' "$cluster_hash" "$req_hash" | sha256sum | cut -d' ' -f1)"

venv_ok() {
    [[ -x "$VENV/bin/python" ]] && "$VENV/bin/python" -c '' 2>/dev/null
}

# ---- fast path -------------------------------------------------------------
if [[ "${LKMRL_FORCE:-0}" != 1 && -x "$VENV/bin/python" \
      && "$(cat "$REQ_STAMP" 2>/dev/null)" == "$req_hash" && -f "$MSGS_DONE" && -f "$UPSTREAM_DONE" \
      && "$(cat "$CLUSTER_STAMP" 2>/dev/null)" == "$cluster_hash" ]]; then
    use_prefix
    log "up to date ($VENV, lkmrl_msgs in $MSGS_PREFIX)"
    exit 0
fi

# ---- 1. Debian packages ----------------------------------------------------
missing=()
command -v cc >/dev/null || missing+=(gcc)
command -v c++ >/dev/null || missing+=(g++)
command -v make >/dev/null || missing+=(make)
if ! command -v "$PY" >/dev/null; then
    missing+=(python3 python3-venv python3-dev)
elif [[ "$(command -v "$PY")" == /usr/bin/* ]]; then
    # Debian's own Python needs these for venv + the C extension build.
    "$PY" -c 'import ensurepip' 2>/dev/null || missing+=(python3-venv)
    "$PY" -c 'import sysconfig, os, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' \
        || missing+=(python3-dev)
fi
if ((${#missing[@]})); then
    log "installing Debian packages: ${missing[*]}"
    if [[ $(id -u) -eq 0 ]]; then SUDO=(); else SUDO=(sudo); fi
    "${SUDO[@]}" apt-get update -qq
    DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -qq "${missing[@]}"
fi

pyver="$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
if [[ "$pyver" != 3.11 ]]; then
    log "warning: $PY is Python $pyver; the pinned ROS 2 wheels are for CPython 3.11 (set LKMRL_PYTHON)"
fi

# ---- 2. venv ---------------------------------------------------------------
if ! venv_ok; then
    log "creating venv $VENV with $("$PY" --version 2>&1)"
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    rm -f "$REQ_STAMP"
fi
if [[ "$(cat "$REQ_STAMP" 2>/dev/null)" != "$req_hash" ]]; then
    log "installing pinned packages from tests/requirements.txt (pip)"
    t=$SECONDS
    "$VENV/bin/python" -m pip install --disable-pip-version-check --no-input -q -r "$REQ"
    echo "$req_hash" >"$REQ_STAMP"
    log "packages installed in $((SECONDS - t)) s"
fi

# Builds and installs the ROS 2 interface package in $1 with plain cmake
# (build dir $2, install prefix $3) against the venv's wheels.
cmake_install() {
    local src="$1" build="$2" prefix="$3"
    mkdir -p "$build"
    (
        export VIRTUAL_ENV="$VENV"
        export PATH="$VENV/bin:$PATH"
        # Else "No 'rosidl_typesupport_c' found"; the prefix for packages
        # built into it before.
        export AMENT_PREFIX_PATH="$VENV:$prefix"
        unset CMAKE_PREFIX_PATH PYTHONPATH
        # RPATH (not RUNPATH): the prefix's libraries find each other before
        # anything on LD_LIBRARY_PATH (the ROS wheels put the venv's lib there).
        cmake -S "$src" -B "$build" \
            -DCMAKE_BUILD_TYPE=Release \
            -DCMAKE_INSTALL_PREFIX="$prefix" \
            -DCMAKE_INSTALL_RPATH="$prefix/lib" \
            -DCMAKE_SHARED_LINKER_FLAGS=-Wl,--disable-new-dtags \
            -DCMAKE_MODULE_LINKER_FLAGS=-Wl,--disable-new-dtags \
            -DPython3_EXECUTABLE="$VENV/bin/python" \
            -DBUILD_TESTING=OFF >"$build/configure.log" 2>&1 \
            || { tail -40 "$build/configure.log"; exit 1; }
        cmake --build "$build" -j"$(nproc)" >"$build/build.log" 2>&1 \
            || { tail -40 "$build/build.log"; exit 1; }
        cmake --install "$build" >"$build/install.log" 2>&1 \
            || { tail -40 "$build/install.log"; exit 1; }
    )
}

# ---- 3. lkmrl_msgs ---------------------------------------------------------
if [[ "${LKMRL_FORCE:-0}" == 1 || ! -f "$MSGS_DONE" ]]; then
    log "building msgs/ (lkmrl_msgs) with cmake into $MSGS_PREFIX (build dir $BUILD)"
    t=$SECONDS
    rm -rf "$BUILD" "$MSGS_PREFIX"
    cmake_install "$REPO/msgs" "$BUILD" "$MSGS_PREFIX"
    "$VENV/bin/python" -c "
import sys; from pathlib import Path; sys.path.insert(0, '$REPO/tests')
import lkmrl_msgs_env; lkmrl_msgs_env.activate(Path('$MSGS_PREFIX'))
from rclpy.serialization import serialize_message
from lkmrl_msgs.msg import Observation, PedestrianBelief, ControlCommand, EpisodeStatus, Scene, PedestrianBeliefArray
serialize_message(Scene())" \
        || { log "lkmrl_msgs built but does not import"; exit 1; }
    rm -rf "$BUILD"
    touch "$MSGS_DONE"
    log "lkmrl_msgs built and installed in $((SECONDS - t)) s"
fi

# ---- 3b. upstream interface packages without a wheel -------------------------
if [[ "${LKMRL_FORCE:-0}" == 1 || ! -f "$UPSTREAM_DONE" ]]; then
    log "building ${UPSTREAM_PKGS[*]} (msgs/upstream) into $UPSTREAM_PREFIX"
    t=$SECONDS
    rm -rf "$UPSTREAM_PREFIX"
    for pkg in "${UPSTREAM_PKGS[@]}"; do
        build="$CACHE/build/$pkg-${upstream_hash:0:16}"
        rm -rf "$build"
        cmake_install "$REPO/msgs/upstream/$pkg" "$build" "$UPSTREAM_PREFIX"
        rm -rf "$build"
    done
    "$VENV/bin/python" -c "
import sys; from pathlib import Path; sys.path.insert(0, '$REPO/tests')
import lkmrl_msgs_env; lkmrl_msgs_env.activate_upstream(Path('$UPSTREAM_PREFIX'))
from rclpy.serialization import serialize_message
from vision_msgs.msg import Detection3DArray
from ackermann_msgs.msg import AckermannDriveStamped
from autoware_perception_msgs.msg import PredictedObjects
from autoware_control_msgs.msg import Control
for m in (Detection3DArray, AckermannDriveStamped, PredictedObjects, Control): serialize_message(m())" \
        || { log "upstream messages built but do not import"; exit 1; }
    touch "$UPSTREAM_DONE"
    log "upstream messages built and installed in $((SECONDS - t)) s"
fi
use_prefix
# Builds of other sources nobody has set up for two weeks (by their mark).
for d in "$CACHE"/lkmrl_msgs/*/ "$CACHE"/upstream_msgs/*/; do
    d="${d%/}"
    [[ "$d" == "$MSGS_PREFIX" || "$d" == "$UPSTREAM_PREFIX" ]] && continue
    if [[ -z "$(find "$d/.lkmrl-complete" -newermt '-14 days' 2>/dev/null)" ]]; then
        log "removing $d (unused for 14 days)"
        rm -rf "$d"
    fi
done

# ---- 4. lkmrl_cluster ------------------------------------------------------
if [[ "${LKMRL_FORCE:-0}" == 1 || "$(cat "$CLUSTER_STAMP" 2>/dev/null)" != "$cluster_hash" ]]; then
    log "installing cluster/ (lkmrl_cluster) into $VENV"
    # Its dependencies are the pins above (--no-deps); the build backend is
    # pinned in cluster/pyproject.toml.
    "$VENV/bin/python" -m pip install --disable-pip-version-check --no-input -q \
        --no-deps --force-reinstall "$REPO/cluster"
    # pip leaves a build/ folder next to the sources.
    rm -rf "$REPO/cluster/build" "$REPO/cluster/"*.egg-info
    "$VENV/bin/python" -c 'import lkmrl_cluster' || { log "lkmrl_cluster installed but does not import"; exit 1; }
    echo "$cluster_hash" >"$CLUSTER_STAMP"
fi

log "done in $((SECONDS - START)) s; use $VENV/bin/python"
