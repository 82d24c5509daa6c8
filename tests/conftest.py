"""Shared helpers of the Python test suite.

Run the suite with the venv that launch_scripts/setup_python.sh makes:

    launch_scripts/setup_python.sh
    ~/.cache/lkmrl/venv/bin/python -m pytest tests -q
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("LKMRL_CACHE", Path.home() / ".cache" / "lkmrl"))
VENV = CACHE / "venv"
SETUP_HINT = (
    "run launch_scripts/setup_python.sh, then "
    f"{VENV}/bin/python -m pytest {REPO_ROOT / 'tests'}"
)

# Safety net: any rclpy participant a test creates stays on this machine.
# (Tests that need isolation across runs still pick their own ROS_DOMAIN_ID.)
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def pytest_configure(config: pytest.Config) -> None:
    # lark (used by rosidl_parser inside the ROS wheels) imports deprecated modules.
    config.addinivalue_line("filterwarnings", "ignore:module 'sre_:DeprecationWarning")


def pytest_sessionstart(session: pytest.Session) -> None:
    """Fail fast, with the fix, when not run in the lkmrl venv."""
    try:
        import rclpy  # noqa: F401
    except ImportError as e:
        pytest.exit(f"rclpy not importable ({e}) with {sys.executable}: {SETUP_HINT}", returncode=4)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@functools.lru_cache(maxsize=None)
def cargo_executable(package: str, *, example: str | None = None, bin: str | None = None) -> Path:
    """Builds a Rust binary/example of the workspace once per session
    (`cargo build`, debug profile) and returns its path. Waiting on the cargo
    build lock held by someone else is normal."""
    cmd = ["cargo", "build", "-q", "-p", package, "--message-format=json-render-diagnostics"]
    if example:
        cmd += ["--example", example]
    if bin:
        cmd += ["--bin", bin]
    proc = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=1200)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
    want = example or bin
    for line in proc.stdout.splitlines():
        msg = json.loads(line)
        if (
            msg.get("reason") == "compiler-artifact"
            and msg.get("executable")
            and msg["target"]["name"] == want
        ):
            return Path(msg["executable"])
    raise RuntimeError(f"{' '.join(cmd)}: no executable {want!r} in cargo's output")
