"""The Ray side: joining or starting Ray, one generic remote task that runs
a task's commands (release binaries) in order, and a driver loop that
submits tasks as their dependencies finish, records each finished task in
the manifest (resume) and shows a progress bar.

Retries: every task kind here is idempotent (its commands write only under
its own output folder, the same files for the same inputs, and
`lkmrl-train all` resumes from its checkpoints and keeps finished stages),
so system failures (a worker process or a node dies) are retried
(`max_retries`, default 3, Ray's default). A command's non-zero exit is an
application failure: not retried (`retry_exceptions` stays False), the task
is reported failed with the command's error.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import runner


@dataclass
class Task:
    """One Ray task: commands run in order on one node."""

    id: str
    kind: str
    commands: list[list[str]]
    num_cpus: float
    # What defines the result (commands, input files' identities, the
    # dependencies' specs): a changed spec reruns the task on resume.
    spec: dict
    deps: list[str] = field(default_factory=list)
    # Where the result comes from: the last command's stdout (one JSON
    # line) or a JSON file the commands write.
    result_stdout_json: bool = False
    result_file: str | None = None
    # Folder of the attempt markers (node, pid, start time of each try).
    attempts_dir: str | None = None
    # The folder the commands write; the driver empties it when it holds
    # the output of another spec (a changed configuration must not resume
    # from, or keep, the old one's files).
    output_dir: str | None = None

    def spec_hash(self, dep_hashes: dict[str, str]) -> str:
        blob = json.dumps(
            {"spec": self.spec, "deps": {d: dep_hashes[d] for d in self.deps}},
            sort_keys=True,
        )
        return hashlib.sha256(blob.encode()).hexdigest()


def file_identity(path: str | Path) -> dict:
    """Path, size and modification time: what a rerun compares (hashing
    100 000 bags' contents would cost more than evaluating them)."""
    st = os.stat(path)
    return {"path": str(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def content_hash(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ------------------------------------------------------------------ Ray


def connect(address: str | None, num_cpus: int | None) -> str:
    """Joins the cluster at `address` (else $RAY_ADDRESS); with neither,
    starts a local Ray instance in this process (`num_cpus` CPUs, all on
    127.0.0.1). Returns a description for the log."""
    import ray

    address = address or os.environ.get("RAY_ADDRESS") or None
    common = {"log_to_driver": False, "configure_logging": False}
    if address:
        ray.init(address=address, **common)
        how = f"joined the Ray cluster at {address}"
    else:
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            **common,
        )
        how = "started a local Ray instance"
    cpus = ray.cluster_resources().get("CPU", 0)
    nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
    return f"{how}: {nodes} node(s), {cpus:g} CPUs"


def _remote_execute():
    import ray

    @ray.remote
    def execute(task: dict) -> dict:
        """Runs one task's commands on this node; returns its result."""
        node = ray.get_runtime_context().get_node_id()
        started = time.time()
        if task["attempts_dir"]:
            d = Path(task["attempts_dir"])
            d.mkdir(parents=True, exist_ok=True)
            (d / f"{node[:12]}-{os.getpid()}-{time.time_ns()}.json").write_text(
                json.dumps({"task": task["id"], "node_id": node, "pid": os.getpid(), "started": started})
            )
        out = None
        for argv in task["commands"]:
            out = runner.run(argv)
        result: Any = None
        if task["result_stdout_json"] and out is not None:
            lines = [line for line in out.stdout.splitlines() if line.strip()]
            if not lines:
                raise runner.RunFailed(task["commands"][-1], 0, "error: no JSON line on stdout")
            result = json.loads(lines[-1])
        elif task["result_file"]:
            result = json.loads(Path(task["result_file"]).read_text())
        return {
            "node_id": node,
            "pid": os.getpid(),
            "seconds": time.time() - started,
            "result": result,
        }

    return execute


# ----------------------------------------------------------- manifest


class Manifest:
    """`<storage>/manifest.jsonl`: one line per finished task (id, spec
    hash, result file), appended by the driver only. A rerun keeps a task
    whose line's spec hash matches and whose result file exists."""

    def __init__(self, storage: Path, fresh: bool):
        self.path = storage / "manifest.jsonl"
        self.results_dir = storage / "results"
        self.results_dir.mkdir(parents=True, exist_ok=True)
        self.done: dict[str, dict] = {}
        self.fresh = fresh
        if fresh and self.path.exists():
            self.path.unlink()
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    entry = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by a killed driver
                self.done[entry["id"]] = entry

    def result_path(self, task_id: str) -> Path:
        return self.results_dir / (task_id.replace("/", "__") + ".json")

    def finished(self, task_id: str, spec_hash: str) -> Any | None:
        entry = self.done.get(task_id)
        if not entry or entry.get("spec_hash") != spec_hash:
            return None
        p = Path(entry["result"])
        if not p.exists():
            return None
        return json.loads(p.read_text())

    def record(self, task_id: str, spec_hash: str, outcome: dict) -> None:
        p = self.result_path(task_id)
        tmp = p.with_suffix(".tmp")
        tmp.write_text(json.dumps(outcome))
        tmp.replace(p)
        entry = {"id": task_id, "spec_hash": spec_hash, "result": str(p), "finished": time.time()}
        with self.path.open("a") as f:
            f.write(json.dumps(entry) + "\n")
        self.done[task_id] = entry


# -------------------------------------------------------- driver loop

SPEC_MARKER = ".lkmrl_cluster_spec"


def claim_output(task: Task, spec_hash: str) -> None:
    """Makes `task.output_dir` this spec's: kept (to resume) when it was
    written for the same spec, emptied otherwise."""
    if not task.output_dir:
        return
    import shutil

    d = Path(task.output_dir)
    marker = d / SPEC_MARKER
    if d.exists() and (not marker.exists() or marker.read_text().strip() != spec_hash):
        shutil.rmtree(d)
    d.mkdir(parents=True, exist_ok=True)
    marker.write_text(spec_hash + "\n")


@dataclass
class Outcome:
    ok: bool
    # The task's return value (ok), or its error (not ok).
    value: Any
    error: str | None = None
    resumed: bool = False


def _error_text(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)
    if isinstance(cause, runner.RunFailed):
        return cause.reason()
    if cause is not None:
        return f"{type(cause).__name__}: {cause}"
    first = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {first[0] if first else ''}"


def run_tasks(
    tasks: list[Task],
    manifest: Manifest,
    max_retries: int,
    progress: bool,
    desc: str,
) -> dict[str, Outcome]:
    """Runs `tasks` (a DAG by `deps`) on Ray; returns every task's outcome.
    A failed task fails its dependants (not run)."""
    import ray
    from tqdm import tqdm

    by_id = {t.id: t for t in tasks}
    hashes: dict[str, str] = {}
    for t in tasks:  # tasks come in dependency order
        hashes[t.id] = t.spec_hash(hashes)
    outcomes: dict[str, Outcome] = {}
    if manifest.fresh:
        # Nothing of an earlier run is kept: outputs are claimed anew.
        for t in tasks:
            if t.output_dir and (Path(t.output_dir) / SPEC_MARKER).exists():
                (Path(t.output_dir) / SPEC_MARKER).unlink()
    for t in tasks:
        prior = manifest.finished(t.id, hashes[t.id])
        if prior is not None and all(outcomes.get(d, Outcome(False, None)).ok for d in t.deps):
            outcomes[t.id] = Outcome(True, prior, resumed=True)
    execute = _remote_execute()
    bar = tqdm(
        total=len(tasks),
        initial=len(outcomes),
        desc=desc,
        unit="task",
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    pending: dict[Any, str] = {}
    # Tasks in submission order; those whose dependencies are not finished
    # wait aside (few: one experiments task per configuration). At most
    # `window` tasks are in flight, so that each ray.wait stays small with
    # 100 000 bags (it is linear in the refs it is given).
    queue = deque(t for t in tasks if t.id not in outcomes)
    blocked: list[Task] = []
    window = max(64, 4 * int(ray.cluster_resources().get("CPU", 1)))

    def start(t: Task) -> None:
        failed = [d for d in t.deps if not outcomes[d].ok]
        if failed:
            outcomes[t.id] = Outcome(False, None, f"not run: {failed[0]} failed")
            bar.update(1)
            return
        claim_output(t, hashes[t.id])
        payload = {
            "id": t.id,
            "commands": t.commands,
            "result_stdout_json": t.result_stdout_json,
            "result_file": t.result_file,
            "attempts_dir": t.attempts_dir,
        }
        ref = execute.options(
            num_cpus=t.num_cpus, max_retries=max_retries, retry_exceptions=False, name=t.id
        ).remote(payload)
        pending[ref] = t.id

    def submit_ready() -> None:
        waiting = list(blocked)
        blocked.clear()
        for t in waiting:
            (start if all(d in outcomes for d in t.deps) else blocked.append)(t)
        while queue and len(pending) < window:
            t = queue.popleft()
            (start if all(d in outcomes for d in t.deps) else blocked.append)(t)

    failures = 0
    submit_ready()
    while pending:
        ray.wait(list(pending), num_returns=1)
        ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0)
        for ref in ready:
            tid = pending.pop(ref)
            try:
                value = ray.get(ref)
                outcomes[tid] = Outcome(True, value)
                manifest.record(tid, hashes[tid], value)
            except (ray.exceptions.RayError, runner.RunFailed) as e:
                outcomes[tid] = Outcome(False, None, _error_text(e))
                failures += 1
                bar.set_postfix(failed=failures)
            bar.update(1)
        submit_ready()
    bar.close()
    assert set(outcomes) == set(by_id), "every task has an outcome"
    return outcomes
