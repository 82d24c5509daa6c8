"""Running one of the release binaries as a subprocess, on whichever node a
task lands: argument list (never a shell), exit code checked, stderr kept
for the error, and the child tied to the task's worker process."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

# Keep at most this much of a failed run's stderr in its error.
STDERR_TAIL = 4000


class RunFailed(Exception):
    """A binary exited with a non-zero status (or was killed by a signal).

    An application failure: Ray does not retry it (no `retry_exceptions`),
    it is reported as the task's error."""

    def __init__(self, argv: list[str], returncode: int, stderr: str):
        self.argv = list(argv)
        self.returncode = returncode
        self.stderr = stderr
        super().__init__(argv, returncode, stderr)

    def reason(self) -> str:
        """The exit status and the binary's own error: anyhow's `Error: …`
        with its `Caused by` chain, or `lkmrl-bag: error: …` (a backtrace,
        if RUST_BACKTRACE asked for one, is left out), else stderr's last line."""
        how = f"killed by signal {-self.returncode}" if self.returncode < 0 else f"exit code {self.returncode}"
        text = self.stderr.split("Stack backtrace:", 1)[0]
        lines = [line.strip() for line in text.splitlines() if line.strip()]
        start = next((i for i, line in enumerate(lines) if line.startswith("Error:") or ": error:" in line), None)
        if start is None:
            return f"{how}: {lines[-1]}" if lines else how
        message = [lines[start]] + [
            re.sub(r"^\d+: ", "", line) for line in lines[start + 1 :] if line != "Caused by:"
        ]
        return f"{how}: " + "; ".join(message)

    def __str__(self) -> str:
        return f"{Path(self.argv[0]).name} failed ({self.reason()})\n  command: {' '.join(self.argv)}"


@dataclass
class Completed:
    stdout: str
    stderr: str
    seconds: float


def _tie_to_parent() -> list[str]:
    """`setpriv --pdeathsig KILL` when available: the binary is killed if the
    Ray worker running it dies (a lost node must not leave an orphan that
    keeps writing the files the task's retry writes)."""
    setpriv = shutil.which("setpriv")
    return [setpriv, "--pdeathsig", "KILL", "--"] if setpriv else []


def run(argv: list[str], cwd: str | None = None, env: dict | None = None) -> Completed:
    """Runs `argv` (no shell); raises RunFailed unless it exits 0."""
    import time

    if not Path(argv[0]).is_file():
        raise RunFailed(argv, 127, f"error: binary {argv[0]} not found on this node")
    full_env = dict(os.environ)
    full_env.setdefault("RUST_LOG", "warn")
    if env:
        full_env.update(env)
    t = time.monotonic()
    proc = subprocess.run(
        _tie_to_parent() + list(argv),
        cwd=cwd,
        env=full_env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        check=False,
    )
    seconds = time.monotonic() - t
    if proc.returncode != 0:
        raise RunFailed(list(argv), proc.returncode, proc.stderr[-STDERR_TAIL:])
    return Completed(proc.stdout, proc.stderr, seconds)
