"""Makes this tree's build of lkmrl_msgs the one Python imports.

launch_scripts/setup_python.sh builds msgs/ into a prefix keyed by the hash
of its sources (${LKMRL_CACHE}/lkmrl_msgs/<hash>/, so that branches with
different .msg files never overwrite each other's build) and writes that
prefix to target/lkmrl_msgs.prefix. `activate()` must run before anything
imports lkmrl_msgs: it preloads the prefix's libraries (rclpy's type
support looks them up by file name, which then resolves to these loaded
ones, whatever an older lkmrl_msgs on LD_LIBRARY_PATH holds) and puts the
prefix's Python package first on sys.path. tests/conftest.py and the Python
benches call it.

The upstream interface packages without a wheel (msgs/upstream/: vision_msgs,
ackermann_msgs, autoware_perception_msgs, autoware_control_msgs) are built by
the same set-up into ${LKMRL_CACHE}/upstream_msgs/<hash>/, recorded in
target/upstream_msgs.prefix; `activate_upstream()` does the same for them.
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
POINTER = REPO_ROOT / "target" / "lkmrl_msgs.prefix"
UPSTREAM_POINTER = REPO_ROOT / "target" / "upstream_msgs.prefix"
# The packages of msgs/upstream/ that have no wheel (each has a CMakeLists.txt).
UPSTREAM_PACKAGES = tuple(
    sorted(p.parent.name for p in (REPO_ROOT / "msgs" / "upstream").glob("*/CMakeLists.txt"))
)
# Dependency order: each library's own lkmrl_msgs libraries are loaded first.
LIBRARIES = (
    "rosidl_generator_c",
    "rosidl_typesupport_introspection_c",
    "rosidl_typesupport_fastrtps_c",
    "rosidl_typesupport_c",
    "rosidl_generator_py",
    "rosidl_typesupport_cpp",
    "rosidl_typesupport_introspection_cpp",
    "rosidl_typesupport_fastrtps_cpp",
)


class NotSetUp(RuntimeError):
    """No complete build of lkmrl_msgs for this tree."""


def _prefix(env: str, pointer: Path, what: str) -> Path:
    explicit = os.environ.get(env)
    if explicit:
        p = Path(explicit)
    else:
        try:
            p = Path(pointer.read_text().strip())
        except FileNotFoundError:
            raise NotSetUp(f"{pointer} is missing: run launch_scripts/setup_python.sh") from None
    if not (p / ".lkmrl-complete").is_file():
        raise NotSetUp(f"{p} is not a complete {what} build: run launch_scripts/setup_python.sh")
    return p


def prefix() -> Path:
    """This tree's lkmrl_msgs prefix ($LKMRL_MSGS_PREFIX, else the pointer file)."""
    return _prefix("LKMRL_MSGS_PREFIX", POINTER, "lkmrl_msgs")


def _load(p: Path, package: str) -> Path:
    """Preloads `package`'s libraries from prefix `p`, puts its site-packages
    first on sys.path, and checks no other copy was imported already."""
    site = p / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    if str(site) not in sys.path:
        sys.path.insert(0, str(site))
    for name in LIBRARIES:
        lib = p / "lib" / f"lib{package}__{name}.so"
        ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    loaded = sys.modules.get(package)
    if loaded is not None and not str(getattr(loaded, "__file__", "")).startswith(str(site)):
        raise RuntimeError(f"{package} was imported from {loaded.__file__} before activation")
    return p


def activate(build: Path | None = None) -> Path:
    """Preloads and puts first on sys.path this tree's lkmrl_msgs (or the
    given `build` prefix, complete or not: the set-up's own check); returns
    its prefix."""
    return _load(build if build is not None else prefix(), "lkmrl_msgs")


def activate_upstream(build: Path | None = None) -> Path:
    """The same for the upstream packages without a wheel (UPSTREAM_PACKAGES)."""
    p = build if build is not None else _prefix("LKMRL_UPSTREAM_MSGS_PREFIX", UPSTREAM_POINTER, "upstream messages")
    for package in UPSTREAM_PACKAGES:
        _load(p, package)
    return p
