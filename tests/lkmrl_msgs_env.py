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
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
POINTER = REPO_ROOT / "target" / "lkmrl_msgs.prefix"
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


def prefix() -> Path:
    """This tree's lkmrl_msgs prefix ($LKMRL_MSGS_PREFIX, else the pointer file)."""
    explicit = os.environ.get("LKMRL_MSGS_PREFIX")
    if explicit:
        p = Path(explicit)
    else:
        try:
            p = Path(POINTER.read_text().strip())
        except FileNotFoundError:
            raise NotSetUp(f"{POINTER} is missing: run launch_scripts/setup_python.sh") from None
    if not (p / ".lkmrl-complete").is_file():
        raise NotSetUp(f"{p} is not a complete lkmrl_msgs build: run launch_scripts/setup_python.sh")
    return p


def activate(build: Path | None = None) -> Path:
    """Preloads and puts first on sys.path this tree's lkmrl_msgs (or the
    given `build` prefix, complete or not: the set-up's own check); returns
    its prefix."""
    p = build if build is not None else prefix()
    site = p / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    if str(site) not in sys.path:
        sys.path.insert(0, str(site))
    for name in LIBRARIES:
        lib = p / "lib" / f"liblkmrl_msgs__{name}.so"
        ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    loaded = sys.modules.get("lkmrl_msgs")
    if loaded is not None and not str(getattr(loaded, "__file__", "")).startswith(str(site)):
        raise RuntimeError(f"lkmrl_msgs was imported from {loaded.__file__} before activate()")
    return p
