"""lkmrl_cluster (cluster/): training sweeps and fleet bag evaluation on Ray.

- the statistics conventions (t quantiles, Wilson) against table values;
- a local Ray with 2 CPUs: a 2-seed × 2-configuration sweep of a tiny
  trainer config, whose models and experiments results equal, byte for
  byte, those of the serial commands (`workers: 1`), and a rerun that
  skips every finished task (manifest);
- a fleet-eval of 200 synthetic bags plus a corrupt one: the corrupt bag
  is listed with its error, the report equals the serial loop's;
- a two-node cluster on this machine (`ray start --head` + `ray start
  --address`, both on 127.0.0.1, inside the test's loopback-only network
  namespace) running the same, with the worker node SIGKILLed (its whole
  process tree) while it runs a task: the tasks rerun on the head and the
  results still equal the serial ones.

Ray runs only inside a network namespace with loopback alone (the README's
test command runs pytest in one): elsewhere these tests skip.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from conftest import REPO_ROOT, report_totals

sys.path.insert(0, str(REPO_ROOT / "cluster"))
from lkmrl_cluster import fleet, stats  # noqa: E402

RELEASE = REPO_ROOT / "target" / "release"
TRAIN = RELEASE / "lkmrl-train"
BAG = RELEASE / "lkmrl-bag"
TINY = REPO_ROOT / "tests" / "data" / "cluster_tiny_train.yaml"
SEEDS = [1, 2]
FLEET_BAGS = 200
# Experiments on the tiny models: small cells (the figures are not the point).
EXPERIMENTS = ["--episodes", "40", "--validation-episodes", "20", "--alphas", "0.01,0.1", "--rule-speeds", "12,13"]


def only_loopback() -> bool:
    """This process's network namespace has no interface but loopback."""
    lines = Path("/proc/self/net/dev").read_text().splitlines()[2:]
    return [line.split(":")[0].strip() for line in lines] == ["lo"]


pytestmark = pytest.mark.skipif(
    not only_loopback(),
    reason="Ray tests run only in a loopback-only network namespace (launch_scripts/test.sh)",
)


def release_binary(path: Path) -> Path:
    if not path.is_file():
        pytest.fail(f"{path} missing: cargo build --release --bins (the README's test command does)")
    return path


def run(cmd: list, timeout: float = 900, env: dict | None = None, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} exited {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="module")
def ray_env(tmp_path_factory) -> dict:
    """The environment of every Ray process of these tests: the checkout's
    lkmrl_cluster, no usage reports, a token of our own (not ~/.ray)."""
    d = tmp_path_factory.mktemp("ray_auth")
    token = d / "token"
    token.write_text(secrets.token_hex(32))
    env = dict(os.environ)
    env.update(
        PYTHONPATH=str(REPO_ROOT / "cluster") + os.pathsep + env.get("PYTHONPATH", ""),
        RAY_USAGE_STATS_ENABLED="0",
        RAY_AUTH_MODE="token",
        RAY_AUTH_TOKEN_PATH=str(token),
        # A lost node is noticed within a few seconds (default about 30 s).
        RAY_health_check_period_ms="1000",
        RAY_health_check_failure_threshold="3",
    )
    return env


def cluster_cli(args: list, env: dict, timeout: float = 900) -> subprocess.CompletedProcess:
    return run([sys.executable, "-m", "lkmrl_cluster", *args, "--bin-dir", RELEASE, "--quiet"], timeout, env)


# ------------------------------------------------------------ statistics


def test_statistics_conventions() -> None:
    # Student t 0.975 quantiles (standard tables, 3 decimals).
    for df, t in [(1, 12.706), (2, 4.303), (4, 2.776), (9, 2.262), (29, 2.045), (49, 2.010)]:
        assert round(stats.t_quantile(0.975, df), 3) == t
    m = stats.mean_t_interval([1.0, 2.0, 3.0])
    assert m.mean == 2.0 and abs(m.half_width - 4.303 * 1.0 / 3**0.5) < 1e-3
    assert stats.mean_t_interval([5.0]).n == 1
    # Wilson 95 %: 0/10 → [0, 0.2775], 5/10 → [0.2366, 0.7634] (textbook values).
    lo, hi = stats.wilson(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-4
    lo, hi = stats.wilson(5, 10)
    assert abs(lo - 0.2366) < 1e-4 and abs(hi - 0.7634) < 1e-4


def test_an_output_folder_is_kept_only_for_its_own_spec(tmp_path) -> None:
    """A rerun resumes from a task's files only when they were written for
    the same spec; a changed configuration starts from an empty folder."""
    from lkmrl_cluster.engine import Task, claim_output

    out = tmp_path / "seed1"
    task = Task(id="c/seed1", kind="train", commands=[], num_cpus=1, spec={}, output_dir=str(out))
    claim_output(task, "spec-a")
    (out / "level1_pedestrian.json").write_text("{}")
    claim_output(task, "spec-a")
    assert (out / "level1_pedestrian.json").exists()
    claim_output(task, "spec-b")
    assert not (out / "level1_pedestrian.json").exists() and out.is_dir()
    # A folder no run of ours wrote is not trusted either.
    other = tmp_path / "foreign"
    other.mkdir()
    (other / "x").write_text("")
    claim_output(Task(id="f", kind="train", commands=[], num_cpus=1, spec={}, output_dir=str(other)), "spec-a")
    assert not (other / "x").exists()


def test_fleet_eval_options_after_the_separator_replace_the_defaults() -> None:
    m = Path("/m")
    assert fleet.eval_options(m, 0, []) == [
        "--policy", "/m/level1_car", "--pedestrian-model", "/m/level1_pedestrian",
        "--cola-buffer", "/m/cola_buffer.safetensors", "--max-plots", "0"]
    opts = fleet.eval_options(m, 0, ["--policy", "rule", "--no-cola", "--max-plots=3"])
    assert opts == ["--pedestrian-model", "/m/level1_pedestrian", "--cola-buffer", "/m/cola_buffer.safetensors",
                    "--policy", "rule", "--no-cola", "--max-plots=3"]


# ------------------------------------------------------------ sweep


@pytest.fixture(scope="module")
def configs(tmp_path_factory) -> list[Path]:
    """Two configurations: the tiny one and a variant (another entropy bonus)."""
    d = tmp_path_factory.mktemp("configs")
    a = d / "tiny_a.yaml"
    b = d / "tiny_b.yaml"
    text = TINY.read_text()
    a.write_text(text)
    assert "car:\n  workers: 1\n" in text
    b.write_text(text.replace("car:\n  workers: 1\n", "car:\n  workers: 1\n  entropy_coef: 0.03\n"))
    return [a, b]


def safetensors_content(data: bytes) -> tuple[dict, bytes]:
    """The header as JSON and the tensor bytes: the header's `__metadata__`
    map is written in a Rust HashMap's order, which changes from process to
    process even for the serial command run twice."""
    n = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def model_files(dir: Path) -> dict[str, object]:
    """What must be bit for bit equal: weights and buffers (tensor bytes),
    optimiser states (the sidecars and curves hold wall-clock times)."""
    out: dict[str, object] = {}
    for p in sorted(dir.rglob("*")):
        if not p.is_file() or "checkpoints" in p.parts:
            continue
        if p.suffix == ".safetensors":
            out[str(p.relative_to(dir))] = safetensors_content(p.read_bytes())
        elif p.name.endswith(".optim.json"):
            out[str(p.relative_to(dir))] = p.read_bytes()
    return out


@pytest.fixture(scope="module")
def serial_sweep(configs, tmp_path_factory) -> dict:
    """The serial commands: `lkmrl-train all` per seed, then experiments."""
    train = release_binary(TRAIN)
    root = tmp_path_factory.mktemp("serial")
    out = {}
    t = time.monotonic()
    for cfg in configs:
        d = root / cfg.stem
        for seed in SEEDS:
            run([train, "--quiet", "--config", cfg, "--seed", seed, "--models", d / f"seed{seed}", "all"])
        exp = d / "experiments"
        run([train, "--quiet", "--config", cfg, "experiments", "--seeds", ",".join(map(str, SEEDS)),
             "--seeds-dir", d, "--out", exp, "--json", exp / "results.json", *EXPERIMENTS,
             "--test-seed", "2024", "--validation-seed", "1013"])
        out[cfg.stem] = {"models": model_files(d), "results": (exp / "results.json").read_bytes()}
    out["wall_s"] = time.monotonic() - t
    return out


def sweep_args(configs: list[Path], storage: Path) -> list:
    args = ["sweep", "--storage", storage, "--seeds", ",".join(map(str, SEEDS))]
    for c in configs:
        args += ["--config", c]
    return args + EXPERIMENTS


def assert_sweep_equals_serial(storage: Path, configs: list[Path], serial: dict) -> None:
    for cfg in configs:
        d = storage / "sweep" / cfg.stem
        assert (d / "train.yaml").read_bytes() == cfg.read_bytes()
        models = model_files(d)
        assert sorted(models) == sorted(serial[cfg.stem]["models"])
        for name, data in serial[cfg.stem]["models"].items():
            assert models[name] == data, f"{cfg.stem}/{name} differs from the serial run"
        assert (d / "experiments" / "results.json").read_bytes() == serial[cfg.stem]["results"]
    report = json.loads((storage / "sweep_report.json").read_text())
    assert report["failed_tasks"] == []
    for entry in report["configurations"]:
        assert entry["trained_seeds"] == SEEDS
        learned = [r for r in entry["rows"] if r["seeds"] == SEEDS]
        assert learned, "rows over both seeds"
        for r in learned:
            assert r["mean_reward"]["n"] == 2 and r["mean_reward"]["ci95_half_width"] >= 0


def test_local_sweep_equals_serial_and_resumes(configs, serial_sweep, ray_env, tmp_path) -> None:
    storage = tmp_path / "store"
    t = time.monotonic()
    proc = cluster_cli(sweep_args(configs, storage) + ["--num-cpus", "2"], ray_env)
    ray_s = time.monotonic() - t
    assert "6 / 6 tasks done (0 kept" in proc.stdout, proc.stdout
    assert_sweep_equals_serial(storage, configs, serial_sweep)
    # One marker per try: no task needed a retry here.
    attempts = list((storage / "attempts").rglob("*.json"))
    assert len(attempts) == 6
    # Resume: a rerun keeps every finished task.
    t = time.monotonic()
    proc = cluster_cli(sweep_args(configs, storage) + ["--num-cpus", "2"], ray_env)
    resume_s = time.monotonic() - t
    assert "6 / 6 tasks done (6 kept from the manifest)" in proc.stdout, proc.stdout
    assert len(list((storage / "attempts").rglob("*.json"))) == 6
    # A failing run is a failed task: a configuration the trainer refuses.
    bad = tmp_path / "bad.yaml"
    bad.write_text("seed: 1\nno_such_field: 3\n")
    proc = run([sys.executable, "-m", "lkmrl_cluster", "sweep", "--storage", tmp_path / "bad", "--seeds", "1",
                "--config", bad, "--num-cpus", "2", "--bin-dir", RELEASE, "--quiet", "--no-experiments"],
               env=ray_env, check=False)
    assert proc.returncode == 1
    assert "FAILED bad/seed1: exit code 1" in proc.stdout and "no_such_field" in proc.stdout, proc.stdout
    report_totals(
        "cluster_sweep",
        f"cluster sweep ({len(configs)} configs × {len(SEEDS)} seeds, tiny config): serial {serial_sweep['wall_s']:.1f} s, "
        f"local Ray 2 CPUs {ray_s:.1f} s, rerun (all kept) {resume_s:.1f} s; models and experiments results bit for bit equal",
    )


# ------------------------------------------------------------ fleet


@pytest.fixture(scope="module")
def bag_folder(tmp_path_factory) -> tuple[Path, Path]:
    """200 synthetic bags (1–2 episodes each, every level-0 type) and a
    corrupt one (a bag whose .mcap was cut in half)."""
    bag = release_binary(BAG)
    d = tmp_path_factory.mktemp("fleet")
    for i in range(FLEET_BAGS):
        run([bag, "synth", d / f"drive_{i:03d}", "--episodes", str(1 + i % 2), "--seed", str(100 + i)])
    broken = d / "drive_corrupt"
    shutil.copytree(d / "drive_000", broken)
    mcap = next(broken.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2] + b"\x00" * 64)
    return d, broken


def serial_fleet(folder: Path, out: Path) -> tuple[dict, dict, float]:
    """The serial loop: `lkmrl-bag eval --json` per bag, same options."""
    models = REPO_ROOT / "models"
    reports, failures = {}, {}
    t = time.monotonic()
    for bag in fleet.discover(folder):
        cmd = fleet.eval_command(BAG, bag, out / bag.name, [
            "--policy", str(models / "level1_car"), "--pedestrian-model", str(models / "level1_pedestrian"),
            "--cola-buffer", str(models / "cola_buffer.safetensors"), "--max-plots", "0"])
        proc = run(cmd, check=False)
        if proc.returncode == 0:
            reports[str(bag)] = fleet.comparable(json.loads(proc.stdout.splitlines()[-1]))
        else:
            failures[str(bag)] = proc.stderr
    return reports, failures, time.monotonic() - t


@pytest.fixture(scope="module")
def serial_fleet_report(bag_folder, tmp_path_factory) -> tuple[dict, float, int]:
    folder, _ = bag_folder
    reports, failures, wall = serial_fleet(folder, tmp_path_factory.mktemp("serial_fleet"))
    assert len(reports) == FLEET_BAGS and len(failures) == 1
    doc = fleet.aggregate(reports, {b: "" for b in failures}, fleet.NearMiss(1.0, 1.0), 10)
    return doc, wall, sum(r["messages"] for r in reports.values())


def assert_fleet_equals_serial(storage: Path, serial: dict, broken: Path) -> dict:
    report = json.loads((storage / "fleet_report.json").read_text())
    assert report["bags"] == FLEET_BAGS + 1
    assert report["bags_evaluated"] == FLEET_BAGS
    assert [f["bag"] for f in report["failed"]] == [str(broken.resolve())]
    assert "exit code 1" in report["failed"][0]["error"] and str(broken) in report["failed"][0]["error"]
    for key, value in serial.items():
        if key != "failed":
            assert report[key] == json.loads(json.dumps(value)), f"fleet report field {key} differs from the serial loop"
    for png in ("fleet_margins.png", "fleet_bags.png"):
        assert (storage / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Worst bags" in (storage / "fleet_report.md").read_text()
    return report


def test_local_fleet_eval_reports_the_corrupt_bag(bag_folder, serial_fleet_report, ray_env, tmp_path) -> None:
    folder, broken = bag_folder
    serial, serial_s, messages = serial_fleet_report
    storage = tmp_path / "store"
    proc = cluster_cli(["fleet-eval", folder, "--storage", storage, "--models", REPO_ROOT / "models", "--num-cpus", "2"], ray_env)
    assert f"{FLEET_BAGS} bags evaluated, 1 failed to read" in proc.stdout, proc.stdout
    report = assert_fleet_equals_serial(storage, serial, broken)
    report_totals(
        "cluster_fleet",
        f"cluster fleet-eval: {FLEET_BAGS} synthetic bags + 1 corrupt (reported, not fatal), {report['episodes']} episodes, "
        f"{messages} messages: serial loop {serial_s:.1f} s ({FLEET_BAGS / serial_s:.1f} bags/s), "
        f"local Ray 2 CPUs {report['run']['wall_s']:.1f} s ({report['run']['bags_per_s']:.1f} bags/s); report equals the serial loop's",
    )


# ------------------------------------------------------------ two nodes


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                ppid = int(Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(p))
    out, todo = [], [pid]
    while todo:
        q = todo.pop()
        out.append(q)
        todo.extend(children.get(q, []))
    return out


def kill_tree(pid: int) -> int:
    """SIGKILL a process and all its descendants (a lost node); returns how many."""
    pids = descendants(pid)
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return len(pids)


class TwoNodeCluster:
    """`ray start --head` and `ray start --address` (both --block, so each
    node is one process tree we own), 2 CPUs each, on 127.0.0.1."""

    def __init__(self, env: dict):
        self.env = env
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.dirs = [tempfile.mkdtemp(prefix="lkr", dir="/tmp") for _ in range(2)]
        ray = Path(sys.executable).with_name("ray")
        base = [str(ray), "start", "--block", "--node-ip-address=127.0.0.1", "--num-cpus=2", "--disable-usage-stats"]
        self.head = subprocess.Popen(
            base + ["--head", f"--port={self.port}", "--include-dashboard=false", f"--temp-dir={self.dirs[0]}"],
            env=env, stdout=self.log(0), stderr=subprocess.STDOUT, start_new_session=True)
        self.wait_nodes(1)
        self.worker_cmd = base + [f"--address={self.address}", f"--temp-dir={self.dirs[1]}"]
        self.worker = None
        self.start_worker()

    def start_worker(self) -> None:
        """(Re)starts the worker node and waits until both nodes are alive."""
        if self.worker is None or self.worker.poll() is not None or not self.alive_nodes() == 2:
            self.worker = subprocess.Popen(self.worker_cmd, env=self.env, stdout=self.log(1),
                                           stderr=subprocess.STDOUT, start_new_session=True)
            self.wait_nodes(2)

    def log(self, node: int):
        return open(Path(self.dirs[node]) / "ray_start.log", "a")

    def logs(self) -> str:
        return "\n".join((Path(d) / "ray_start.log").read_text()[-2000:] for d in self.dirs)

    def alive_nodes(self) -> int:
        code = "import ray; ray.init(address=%r, log_to_driver=False); print(sum(n['Alive'] for n in ray.nodes()))" % self.address
        proc = run([sys.executable, "-c", code], timeout=60, env=self.env, check=False)
        return int(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 and proc.stdout.strip() else 0

    def wait_nodes(self, n: int, timeout: float = 120) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.alive_nodes() == n:
                return
            time.sleep(1)
        raise AssertionError(f"the cluster did not reach {n} live nodes in {timeout} s:\n{self.logs()}")

    def worker_pids(self) -> set[int]:
        return set(descendants(self.worker.pid))

    def kill_worker_node(self) -> int:
        return kill_tree(self.worker.pid)

    def close(self) -> None:
        for p in (self.worker, self.head):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in (self.worker, self.head):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                kill_tree(p.pid)
        for p in (self.worker, self.head):
            kill_tree(p.pid)  # whatever a node left behind
        for d in self.dirs:
            shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster(ray_env):
    c = TwoNodeCluster(ray_env)
    yield c
    c.close()


@pytest.fixture
def two_nodes(cluster):
    """The two-node cluster with its worker node (re)started."""
    cluster.start_worker()
    return cluster


def run_and_kill_worker(two_nodes: TwoNodeCluster, args: list, storage: Path, env: dict, min_started: int = 1, midway=None):
    """Starts the CLI against the cluster; once the worker node runs
    `min_started` tasks (attempt markers from worker processes of that
    node) and `midway(task)` holds for one of them, SIGKILLs the worker
    node's whole process tree; returns the CLI's result and those tasks."""
    cli = subprocess.Popen(
        [sys.executable, "-m", "lkmrl_cluster", *map(str, args), "--address", two_nodes.address,
         "--bin-dir", str(RELEASE), "--quiet"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victims: list[str] = []
    end = time.monotonic() + 600
    while not victims and time.monotonic() < end and cli.poll() is None:
        worker_pids = two_nodes.worker_pids()
        started = []
        for marker in (storage / "attempts").rglob("*.json") if (storage / "attempts").exists() else []:
            try:
                m = json.loads(marker.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if m["pid"] in worker_pids:
                started.append(m["task"])
        if len(started) >= min_started and (midway is None or any(map(midway, started))):
            victims = started
            two_nodes.kill_worker_node()
            break
        time.sleep(0.2)
    out, err = cli.communicate(timeout=900)
    assert victims, f"no task ran on the worker node before the run ended:\n{out}\n{err}"
    return cli.returncode, out, err, victims


def tries(storage: Path, task_dir: str) -> int:
    return len(list((storage / "attempts" / task_dir).glob("*.json")))


def test_two_node_sweep_survives_losing_the_worker_node(two_nodes, configs, serial_sweep, ray_env, tmp_path) -> None:
    storage = tmp_path / "store"

    def midway(task: str) -> bool:
        """Killed mid-training: a checkpoint or a finished stage on disk."""
        models = storage / "sweep" / task
        return any(models.glob("checkpoints/*.ckpt.json")) or any(models.glob("level1_*.json"))

    code, out, err, victims = run_and_kill_worker(two_nodes, sweep_args(configs, storage), storage, ray_env, midway=midway)
    assert code == 0, f"{out}\n{err}"
    assert "6 / 6 tasks done" in out, out
    # The task that was running on the lost node ran again (on the head).
    assert any(tries(storage, v.replace("/", "_")) >= 2 for v in victims), victims
    assert_sweep_equals_serial(storage, configs, serial_sweep)
    report_totals("cluster_two_node_sweep", f"two-node sweep: worker node SIGKILLed while running {victims}; "
                  "rerun on the head, models and experiments results bit for bit equal to the serial run")


def test_two_node_fleet_survives_losing_the_worker_node(two_nodes, bag_folder, serial_fleet_report, ray_env, tmp_path) -> None:
    folder, broken = bag_folder
    serial, _, _ = serial_fleet_report
    storage = tmp_path / "store"
    args = ["fleet-eval", folder, "--storage", storage, "--models", REPO_ROOT / "models"]
    code, out, err, victims = run_and_kill_worker(two_nodes, args, storage, ray_env, min_started=3)
    assert code == 0, f"{out}\n{err}"
    assert f"{FLEET_BAGS} bags evaluated, 1 failed to read" in out, out
    assert_fleet_equals_serial(storage, serial, broken)
    report_totals("cluster_two_node_fleet", f"two-node fleet-eval: worker node SIGKILLed after starting {len(victims)} bag tasks; "
                  f"{FLEET_BAGS} bags evaluated, the corrupt one reported, report equal to the serial loop's")
