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

import lkmrl_msgs_env

REPO_ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("LKMRL_CACHE", Path.home() / ".cache" / "lkmrl"))
VENV = CACHE / "venv"
SETUP_HINT = (
    "run launch_scripts/setup_python.sh, then "
    f"{VENV}/bin/python -m pytest {REPO_ROOT / 'tests'}"
)

# This tree's lkmrl_msgs (launch_scripts/setup_python.sh builds one per set
# of .msg files), before any test module imports it.
try:
    LKMRL_MSGS_PREFIX: Path | None = lkmrl_msgs_env.activate()
    _MSGS_PROBLEM = ""
except (lkmrl_msgs_env.NotSetUp, OSError) as e:
    LKMRL_MSGS_PREFIX = None
    _MSGS_PROBLEM = str(e)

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
    if LKMRL_MSGS_PREFIX is None:
        pytest.exit(f"lkmrl_msgs not set up ({_MSGS_PROBLEM}): {SETUP_HINT}", returncode=4)


def report_totals(name: str, text: str) -> None:
    """Print a test's totals and, when LKMRL_TOTALS_DIR is set (the README's
    test command sets it and prints every file at its end, since pytest -q
    hides a passing test's output), write them to <dir>/<name>.txt."""
    print(f"\n{text}")
    out = os.environ.get("LKMRL_TOTALS_DIR")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / f"{name}.txt").write_text(text + "\n")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@functools.lru_cache(maxsize=None)
def cargo_executable(package: str, *, example: str | None = None, bin: str | None = None,
                     release: bool = False) -> Path:
    """Builds a Rust binary/example of the workspace once per session
    (`cargo build`, debug profile unless `release`) and returns its path.
    Waiting on the cargo build lock held by someone else is normal."""
    cmd = ["cargo", "build", "-q", "-p", package, "--message-format=json-render-diagnostics"]
    if release:
        cmd.append("--release")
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


# ---------------------------------------------------------------- node suite
# Helpers of tests/test_nodes*.py (owned by the nodes/ work): the release
# binaries, test models, per-test DDS domains, node processes and an rclpy
# harness. Every participant is loopback-only (our nodes get --loopback-only,
# rclpy ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST above); test.sh also runs the
# suite inside a loopback-only network namespace.

import itertools
import re
import signal
import threading
import time

NODE_BINARIES = ("lkmrl-simulator", "lkmrl-inference", "lkmrl-policy")
_domain_counter = itertools.count()
# Observed here: rustdds participants that start within the first second of
# a Fast DDS (rclpy) participant's life may never match some of its
# endpoints (the first test of a pytest process failed 4 of 4 runs, none
# after a 1 s pause). Node processes therefore start no earlier than this
# after the youngest harness participant was created.
RCLPY_SETTLE_S = 1.0
_rclpy_created = [0.0]
# Matched on rclpy's side is not matched on ours: a Rust node joining a
# running rclpy participant matches it on its side 0.2-1.2 s later
# (measured here), and a sample sent before that waits for a heartbeat
# (seen: the first observation reached the policy 2.8 s late) or is lost
# (an inactive policy counted 43 of 100 ignored observations).
RUST_SIDE_MATCH_S = 1.2


def wait_service(client, timeout: float, what: str) -> None:
    """`client`'s service discovered on rclpy's side, then RUST_SIDE_MATCH_S
    for the Rust server to match our reply reader: a reply sent before that
    is lost (a lifecycle change_state sent 0.3 s after the node started was
    answered on the node's side and never arrived)."""
    assert client.wait_for_service(timeout_sec=timeout), f"no {what} service"
    time.sleep(RUST_SIDE_MATCH_S)


# Fast DDS keeps a dead participant's endpoints ~50 s: every test gets a
# domain of its own (ids 120..219; RTPS ports stay below 65535).
_DOMAIN_BASE = 120 + os.getpid() % 50


def next_domain_id() -> int:
    return 120 + (_DOMAIN_BASE - 120 + next(_domain_counter)) % 100


def release_binary(name: str) -> Path:
    """A node binary from target/release (built by launch_scripts/test.sh)."""
    path = REPO_ROOT / "target" / "release" / name
    if not path.is_file():
        pytest.fail(
            f"{path} is missing: build the nodes first with "
            "`cargo build --release -p lkmrl-nodes` (launch_scripts/test.sh does)",
            pytrace=False,
        )
    return path


@pytest.fixture(scope="session")
def node_models(tmp_path_factory) -> Path:
    """Seeded random (untrained) models + COLA buffer written by
    nodes/examples/make_test_models.rs through the agent crate."""
    out = tmp_path_factory.mktemp("lkmrl-test-models")
    exe = cargo_executable("lkmrl-nodes", example="make_test_models")
    subprocess.run([str(exe), str(out), "7"], check=True, capture_output=True, timeout=120)
    return out


def model_overrides(models: Path) -> list[str]:
    """`-p` overrides pointing a node at the test models (per node kind)."""
    return {
        "lkmrl-simulator": [f"level1_pedestrian_model:={models}/level1_pedestrian"],
        "lkmrl-inference": [f"level1_pedestrian_model:={models}/level1_pedestrian"],
        "lkmrl-policy": [
            f"base_policy_model:={models}/level1_car",
            f"cola.gradient_buffer:={models}/cola_buffer.safetensors",
        ],
    }


class NodeProcess:
    """One of our node binaries, output captured to a log file."""

    def __init__(self, binary: str, domain: int, log_dir: Path, *args: str, models: Path | None = None,
                 name: str | None = None, env: dict | None = None):
        self.binary = binary
        self.name = name or binary
        time.sleep(max(0.0, _rclpy_created[0] + RCLPY_SETTLE_S - time.monotonic()))
        self.log_path = log_dir / f"{self.name}-{next(_domain_counter)}.log"
        overrides = []
        if models is not None:
            for p in model_overrides(models)[binary]:
                overrides += ["-p", p]
        self.cmd = [
            str(release_binary(binary)),
            "--params-file", str(REPO_ROOT / "config" / "nodes.yaml"),
            "--domain-id", str(domain),
            "--loopback-only",
            *overrides,
            *args,
        ]
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), RUST_LOG=os.environ.get("LKMRL_TEST_RUST_LOG", ""),
                   **(env or {}))
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(self.cmd, cwd=REPO_ROOT, stdout=self._log, stderr=subprocess.STDOUT, env=env)

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_log(self, pattern: str, timeout: float = 10.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.log())
            if m:
                return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{self.name}: no log line matching {pattern!r} within {timeout} s:\n{self.log()[-3000:]}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._log.close()
        return self.proc.returncode


class Rclpy:
    """An rclpy context + node on one domain, spun by a background thread;
    subscriptions collect messages into lists."""

    def __init__(self, domain: int, name: str = "lkmrl_harness"):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.rclpy = rclpy
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        _rclpy_created[0] = time.monotonic()
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.RLock()
        self.received: dict[str, list] = {}
        self.subscriptions: dict[str, object] = {}
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except Exception:  # shutdown races
            pass

    def subscribe(self, msg_type, topic: str, qos=10) -> list:
        box: list = []
        self.received[topic] = box

        def cb(msg, box=box):
            with self.lock:
                box.append((time.monotonic(), msg))

        self.subscriptions[topic] = self.node.create_subscription(msg_type, topic, cb, qos)
        return box

    def messages(self, topic: str) -> list:
        with self.lock:
            return [m for _, m in self.received[topic]]

    def timed(self, topic: str) -> list:
        with self.lock:
            return list(self.received[topic])

    def publisher(self, msg_type, topic: str, qos=10):
        return self.node.create_publisher(msg_type, topic, qos)

    def wait_for(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():
                    return
            time.sleep(0.02)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def wait_matched(self, publisher, count: int = 1, timeout: float = 15.0) -> None:
        self.wait_for(lambda: publisher.get_subscription_count() >= count, timeout,
                      f"{count} subscriber(s) of {publisher.topic_name}")

    def wait_publishers(self, topic: str, count: int = 1, timeout: float = 15.0) -> None:
        """Until `count` writers have matched our subscription of `topic`
        (seeing them in the graph is not enough: a Volatile sample sent
        before the match is lost)."""
        sub = self.subscriptions[topic]
        self.wait_for(lambda: sub.get_publisher_count() >= count, timeout,
                      f"{count} publisher(s) matched on {topic}")

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=1.0)
        except Exception:
            pass
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.context)
        self._thread.join(timeout=2)


@pytest.fixture
def domain_id() -> int:
    return next_domain_id()


@pytest.fixture
def node_procs(tmp_path):
    """Starts node processes; stops (SIGINT, then kill) all at teardown and
    prints their logs when the test failed."""
    procs: list[NodeProcess] = []

    def start(binary: str, domain: int, *args: str, models: Path | None = None, name: str | None = None,
              env: dict | None = None):
        p = NodeProcess(binary, domain, tmp_path, *args, models=models, name=name, env=env)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()


@pytest.fixture
def ros(domain_id):
    h = Rclpy(domain_id)
    yield h
    h.close()


# ----------------------------------------------------- topics and streams
# Shared by the node tests (test_nodes*.py, test_hostile.py, test_faults.py).

NS = "/lkmrl"
T_OBS = f"{NS}/observation"
T_BELIEF = f"{NS}/pedestrian_belief"
T_CMD = f"{NS}/control_command"
T_STATUS = f"{NS}/episode_status"
HYPOTHESES = ["level0_type1", "level0_type2", "level0_type3", "level1"]
FIELDS = [
    "car_distance_to_destination",
    "ped_distance_to_far_curb",
    "car_speed",
    "ped_speed",
    "car_action",
    "ped_action",
    "prev_car_distance_to_destination",
    "prev_ped_distance_to_far_curb",
    "prev_car_speed",
    "prev_ped_speed",
    "prev_car_action",
    "prev_ped_action",
]


def values_of(msg) -> list[float]:
    return [getattr(msg, f) for f in FIELDS]


def make_obs(episode: int, step: int, values) -> "Observation":
    from lkmrl_msgs.msg import Observation

    m = Observation()
    m.header.frame_id = "road"
    m.episode_id = episode
    m.step = step
    for f, v in zip(FIELDS, values):
        setattr(m, f, float(v))
    return m


@pytest.fixture(scope="session")
def streams(node_models) -> list[dict]:
    """One 200-step observation stream per pedestrian model (Rust, sim crate)."""
    exe = cargo_executable("lkmrl-nodes", example="pedestrian_streams")
    out = subprocess.run(
        [str(exe), "--models", ",".join(HYPOTHESES), "--steps", "200", "--seed", "11",
         "--level1-model", str(node_models / "level1_pedestrian")],
        check=True, capture_output=True, text=True, timeout=60,
    ).stdout
    return [json.loads(line) for line in out.splitlines()]


def start_core(node_procs, domain, models, *policy_args: str, inference_args=(), env: dict | None = None):
    inference = node_procs("lkmrl-inference", domain, *inference_args, models=models, env=env)
    policy = node_procs("lkmrl-policy", domain, *policy_args, models=models, env=env)
    return inference, policy


def connect(ros, with_status: bool = False):
    """rclpy publisher of observations + echo subscriptions."""
    from lkmrl_msgs.msg import ControlCommand, EpisodeStatus, Observation, PedestrianBelief

    subs = {
        T_BELIEF: ros.subscribe(PedestrianBelief, T_BELIEF),
        T_CMD: ros.subscribe(ControlCommand, T_CMD),
    }
    if with_status:
        subs[T_STATUS] = ros.subscribe(EpisodeStatus, T_STATUS)
    pub = ros.publisher(Observation, T_OBS)
    return pub, subs


def wait_ready(ros, pub, n_obs_readers: int = 2, timeout: float = 60.0) -> None:
    ros.wait_matched(pub, n_obs_readers, timeout)
    for topic in (T_BELIEF, T_CMD):
        ros.wait_for(lambda t=topic: ros.node.count_publishers(t) >= 1, timeout, f"a publisher on {topic}")
        if topic in ros.subscriptions:
            ros.wait_publishers(topic, 1, timeout)
    time.sleep(RUST_SIDE_MATCH_S)


def publish_stream(ros, pub, items, period: float = 0.003, answers=None, timeout: float = 10.0):
    """Publishes `items` ((episode, step, values)) one at a time, each once
    the previous one was answered on every topic of `answers` (default: the
    commands and / or beliefs `ros` subscribed to; `()` waits for nothing),
    `period` apart. Under load the nodes answer only the newest observation
    of a burst (docs/nodes.md, "Newest first"): a peer that wants every step
    answered waits for each answer, as the lock-step simulator does."""
    if answers is None:
        answers = [t for t in (T_CMD, T_BELIEF) if t in ros.received]
    for episode, step, values in items:
        pub.publish(make_obs(episode, step, values))
        for topic in answers:
            ros.wait_for(lambda t=topic: any(m.episode_id == episode and m.step == step
                                             for _, m in reversed(ros.received[t])), timeout,
                         f"the answer on {topic} to episode {episode} step {step}")
        time.sleep(period)


