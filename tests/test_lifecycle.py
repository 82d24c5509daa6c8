"""ROS 2 citizenship of the node suite, driven from rclpy (Fast DDS):
managed (lifecycle) nodes and /diagnostics.

- the Rust types of diagnostic_msgs / lifecycle_msgs equal the installed
  definitions and cross CDR both ways with rclpy (no DDS);
- the lifecycle services (`change_state`, `get_state`,
  `get_available_states`, `get_available_transitions`,
  `get_transition_graph`) and `transition_event` of the policy node through
  every transition with rclpy service clients, an invalid transition refused,
  shutdown exits 0;
- an inactive policy (and inference) publishes nothing; after activate the
  commands come; after deactivate they stop again;
- a failed configure (corrupt policy model, missing inference model): the
  node stays unconfigured, says why in the log and on /diagnostics (ERROR);
  after the file is fixed, configure succeeds and the models status carries
  the files' SHA-256;
- /diagnostics content and levels: stale belief (WARN), shield overrides
  counted (OK), assumption violation (WARN), totals equal to what the
  commands say;
- a short lock-step run (the demo in small) whose simulator prints the
  peers' /diagnostics after the summary, totals equal to the summary's.

Every node is a release binary, loopback-only, on a domain of its own; the
`ros2` CLI (ros2cli / ros2lifecycle) is not available from the wheels, so the
calls `ros2 lifecycle set/get/list` make are made from rclpy here.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import RUST_SIDE_MATCH_S, NodeProcess, Rclpy, cargo_executable, next_domain_id, publish_stream

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from lifecycle_msgs.msg import State, Transition, TransitionDescription, TransitionEvent
from lifecycle_msgs.srv import ChangeState, GetAvailableStates, GetAvailableTransitions, GetState
from lkmrl_msgs.msg import ControlCommand, Observation, PedestrianBelief
from rclpy.serialization import deserialize_message, serialize_message
from test_nodes import T_BELIEF, T_CMD, T_OBS, approach_stream

POLICY = "/lkmrl/policy"
INFERENCE = "/lkmrl/inference"
FAST_DIAG = ("-p", "diagnostics.period_s:=0.3")
OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)


# ------------------------------------------------------------------ helpers


class Lifecycle:
    """rclpy clients of one node's lifecycle services (what `ros2 lifecycle` calls)."""

    def __init__(self, ros: Rclpy, node: str):
        self.ros = ros
        self.clients = {
            "change_state": ros.node.create_client(ChangeState, f"{node}/change_state"),
            "get_state": ros.node.create_client(GetState, f"{node}/get_state"),
            "get_available_states": ros.node.create_client(GetAvailableStates, f"{node}/get_available_states"),
            "get_available_transitions": ros.node.create_client(
                GetAvailableTransitions, f"{node}/get_available_transitions"),
            "get_transition_graph": ros.node.create_client(GetAvailableTransitions, f"{node}/get_transition_graph"),
        }
        for name, client in self.clients.items():
            assert client.wait_for_service(timeout_sec=20), f"no {node}/{name} service"
        # The node's reply writers match our readers on its side later (see
        # conftest.wait_service): a change_state sent 0.3 s after the node
        # started was answered there and never arrived.
        time.sleep(RUST_SIDE_MATCH_S)

    def call(self, name: str, request=None, timeout: float = 10.0):
        client = self.clients[name]
        fut = client.call_async(request if request is not None else client.srv_type.Request())
        self.ros.wait_for(fut.done, timeout, f"{name} reply")
        return fut.result()

    def change(self, id: int = 0, label: str = "") -> bool:
        return self.call("change_state", ChangeState.Request(transition=Transition(id=id, label=label))).success

    def state(self) -> tuple[int, str]:
        s = self.call("get_state").current_state
        return s.id, s.label

    def available(self) -> list[tuple[int, str, int, int]]:
        return [(t.transition.id, t.transition.label, t.start_state.id, t.goal_state.id)
                for t in self.call("get_available_transitions").available_transitions]


def statuses(arrays: list, name: str) -> list:
    """Every status called `name` in the received arrays, oldest first."""
    return [s for a in arrays for s in a.status if s.name == name]


def values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


def wait_status(ros: Rclpy, name: str, predicate, timeout: float, what: str):
    """Waits for a /diagnostics status `name` satisfying `predicate`; returns it."""
    found = []

    def check():
        found[:] = [s for s in statuses(ros.messages("/diagnostics"), name) if predicate(s)]
        return bool(found)

    try:
        ros.wait_for(check, timeout, what)
    except AssertionError:
        seen = statuses(ros.messages("/diagnostics"), name)[-3:]
        raise AssertionError(f"{what}; last {name}: "
                             + "; ".join(f"{s.level!r} {s.message} {values(s)}" for s in seen)) from None
    return found[0]


def subscribe_diagnostics(ros: Rclpy) -> None:
    ros.subscribe(DiagnosticArray, "/diagnostics", qos=100)


def policy_ready(ros: Rclpy, pub, readers: int = 1) -> None:
    ros.wait_matched(pub, readers, 20)
    ros.wait_for(lambda: ros.node.count_publishers(T_CMD) >= 1, 20, "a command publisher")
    time.sleep(RUST_SIDE_MATCH_S)


def copy_models(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        shutil.copy(f, dst / f.name)
    return dst


# ------------------------------------------------------ wire types (no DDS)

RCLPY_TYPES = {
    "diagnostic_msgs/msg/DiagnosticArray": DiagnosticArray,
    "diagnostic_msgs/msg/DiagnosticStatus": DiagnosticStatus,
    "diagnostic_msgs/msg/KeyValue": KeyValue,
    "lifecycle_msgs/msg/State": State,
    "lifecycle_msgs/msg/Transition": Transition,
    "lifecycle_msgs/msg/TransitionDescription": TransitionDescription,
    "lifecycle_msgs/msg/TransitionEvent": TransitionEvent,
}
WIRE_SAMPLES = {
    "diagnostic_msgs/msg/DiagnosticArray": {
        "header": {"stamp": {"sec": 1_700_000_000, "nanosec": 123_456_789}, "frame_id": ""},
        "status": [
            {"level": 1, "name": "lkmrl_policy: belief", "message": "stale belief: 3 of 6 decisions",
             "hardware_id": "/lkmrl/policy",
             "values": [{"key": "fallback_steps", "value": "3"}, {"key": "belief_age_ms", "value": "none"}]},
            {"level": 3, "name": "lkmrl_policy: cola", "message": "", "hardware_id": "x", "values": []},
        ],
    },
    "lifecycle_msgs/msg/TransitionEvent": {
        "timestamp": 1_723_456_789_012_345_678,
        "transition": {"id": 10, "label": "transition_success"},
        "start_state": {"id": 10, "label": "configuring"},
        "goal_state": {"id": 2, "label": "inactive"},
    },
    "lifecycle_msgs/msg/TransitionDescription": {
        "transition": {"id": 7, "label": "shutdown"},
        "start_state": {"id": 3, "label": "active"},
        "goal_state": {"id": 12, "label": "shuttingdown"},
    },
}


def to_dict(msg):
    """An rclpy message as plain data (`byte` fields as ints)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {name: to_dict(getattr(msg, name)) for name in msg.get_fields_and_field_types()}
    if isinstance(msg, bytes):
        return msg[0]
    if isinstance(msg, (list, tuple)):
        return [to_dict(m) for m in msg]
    return msg


def from_dict(cls, data: dict):
    """The rclpy message `cls` holding `data` (the inverse of to_dict)."""
    msg = cls()
    for name, value in data.items():
        current = getattr(msg, name)
        if hasattr(current, "get_fields_and_field_types"):
            setattr(msg, name, from_dict(type(current), value))
        elif isinstance(current, bytes):
            setattr(msg, name, bytes([value]))
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            item_type = msg.get_fields_and_field_types()[name]  # sequence<pkg/Type>
            pkg, typ = re.fullmatch(r"sequence<(\w+)/(\w+)>", item_type).groups()
            item_cls = getattr(sys.modules[f"{pkg}.msg"], typ)
            setattr(msg, name, [from_dict(item_cls, v) for v in value])
        else:
            setattr(msg, name, value)
    return msg


@pytest.fixture(scope="module")
def rust_bridge():
    exe = cargo_executable("lkmrl-msgs", example="cdr_roundtrip")

    def batch(requests: list[dict]) -> list[dict]:
        out = subprocess.run([str(exe)], input="".join(json.dumps(r) + "\n" for r in requests),
                             capture_output=True, text=True, timeout=60, check=True).stdout
        answers = [json.loads(line) for line in out.splitlines()]
        for a in answers:
            assert "error" not in a, a
        return answers

    return batch


def test_upstream_types_match_rclpy(rust_bridge):
    """Definitions verbatim from the installed packages, same fields as
    rclpy's type support, CDR both ways (DiagnosticArray nests
    DiagnosticStatus and KeyValue; the events nest State and Transition)."""
    schema = rust_bridge([{"op": "schema"}])[0]["types"]
    share = Path(sys.prefix) / "share"
    for ros_type, cls in RCLPY_TYPES.items():
        pkg, _, name = ros_type.split("/")
        assert schema[ros_type]["definition"] == (share / pkg / "msg" / f"{name}.msg").read_text(), ros_type
        assert schema[ros_type]["dds_type"] == f"{pkg}::msg::dds_::{name}_"
        assert [f[0] for f in schema[ros_type]["fields"]] == list(cls.get_fields_and_field_types()), ros_type
    for ros_type, sample in WIRE_SAMPLES.items():
        cls = RCLPY_TYPES[ros_type]
        encoded, = rust_bridge([{"op": "encode", "type": ros_type, "msg": sample}])
        assert to_dict(deserialize_message(bytes.fromhex(encoded["hex"]), cls)) == sample, ros_type
        decoded, = rust_bridge([{"op": "decode", "type": ros_type,
                                 "hex": serialize_message(from_dict(cls, sample)).hex()}])
        assert decoded["msg"] == sample, ros_type


# -------------------------------------------------------------- lifecycle


def test_every_transition_through_the_lifecycle_services(node_procs, ros, domain_id, node_models):
    policy = node_procs("lkmrl-policy", domain_id, "-p", "autostart:=false", *FAST_DIAG, models=node_models)
    events = ros.subscribe(TransitionEvent, f"{POLICY}/transition_event")
    lc = Lifecycle(ros, POLICY)
    ros.wait_for(lambda: ros.node.count_publishers(f"{POLICY}/transition_event") >= 1, 10, "event publisher")
    time.sleep(RUST_SIDE_MATCH_S)
    policy.wait_log(r"autostart off: unconfigured")

    assert lc.state() == (1, "unconfigured")
    states = lc.call("get_available_states").available_states
    assert [(s.id, s.label) for s in states] == [
        (0, "unknown"), (1, "unconfigured"), (2, "inactive"), (3, "active"), (4, "finalized"),
        (10, "configuring"), (11, "cleaningup"), (12, "shuttingdown"), (13, "activating"),
        (14, "deactivating"), (15, "errorprocessing")]
    graph = lc.call("get_transition_graph").available_transitions
    assert len(graph) == 25
    assert (graph[1].transition.id, graph[1].transition.label, graph[1].start_state.id, graph[1].goal_state.id) \
        == (10, "transition_success", 10, 2)
    assert lc.available() == [(1, "configure", 1, 10), (5, "shutdown", 1, 12)]

    # Invalid: activate while unconfigured is refused, nothing happens.
    assert lc.change(Transition.TRANSITION_ACTIVATE) is False
    assert lc.state() == (1, "unconfigured")
    policy.wait_log(r"WARN.*change_state refused: transition id 3 is not available in state unconfigured")

    def cycle(id, label, want_state, want_available, events_so_far):
        assert lc.change(id, label) is True
        assert lc.state() == want_state
        assert lc.available() == want_available
        ros.wait_for(lambda: len(ros.messages(f"{POLICY}/transition_event")) >= events_so_far + 2, 5, "2 events")

    cycle(Transition.TRANSITION_CONFIGURE, "", (2, "inactive"),
          [(2, "cleanup", 2, 11), (3, "activate", 2, 13), (6, "shutdown", 2, 12)], 0)
    cycle(0, "activate", (3, "active"), [(4, "deactivate", 3, 14), (7, "shutdown", 3, 12)], 2)
    cycle(Transition.TRANSITION_DEACTIVATE, "", (2, "inactive"),
          [(2, "cleanup", 2, 11), (3, "activate", 2, 13), (6, "shutdown", 2, 12)], 4)
    cycle(Transition.TRANSITION_CLEANUP, "", (1, "unconfigured"), [(1, "configure", 1, 10), (5, "shutdown", 1, 12)], 6)
    cycle(Transition.TRANSITION_CONFIGURE, "", (2, "inactive"),
          [(2, "cleanup", 2, 11), (3, "activate", 2, 13), (6, "shutdown", 2, 12)], 8)
    cycle(Transition.TRANSITION_ACTIVATE, "", (3, "active"), [(4, "deactivate", 3, 14), (7, "shutdown", 3, 12)], 10)
    # Shutdown by label (as `ros2 lifecycle set /lkmrl/policy shutdown` sends it): finalized, then exit 0.
    assert lc.change(0, "shutdown") is True
    assert policy.wait(timeout=10) == 0, policy.log()[-2000:]
    ros.wait_for(lambda: len(ros.messages(f"{POLICY}/transition_event")) >= 14, 5, "the shutdown events")
    got = [(e.transition.id, e.transition.label, e.start_state.id, e.start_state.label, e.goal_state.id,
            e.goal_state.label) for e in ros.messages(f"{POLICY}/transition_event")]
    assert got == [
        (1, "configure", 1, "unconfigured", 10, "configuring"),
        (10, "transition_success", 10, "configuring", 2, "inactive"),
        (3, "activate", 2, "inactive", 13, "activating"),
        (30, "transition_success", 13, "activating", 3, "active"),
        (4, "deactivate", 3, "active", 14, "deactivating"),
        (40, "transition_success", 14, "deactivating", 2, "inactive"),
        (2, "cleanup", 2, "inactive", 11, "cleaningup"),
        (20, "transition_success", 11, "cleaningup", 1, "unconfigured"),
        (1, "configure", 1, "unconfigured", 10, "configuring"),
        (10, "transition_success", 10, "configuring", 2, "inactive"),
        (3, "activate", 2, "inactive", 13, "activating"),
        (30, "transition_success", 13, "activating", 3, "active"),
        (7, "shutdown", 3, "active", 12, "shuttingdown"),
        (50, "transition_success", 12, "shuttingdown", 4, "finalized"),
    ]
    stamps = [e.timestamp for e in ros.messages(f"{POLICY}/transition_event")]
    assert stamps == sorted(stamps) and abs(stamps[-1] / 1e9 - time.time()) < 30
    assert "shutdown: active -> finalized, exiting" in policy.log()
    assert "deactivate: active -> inactive, not publishing commands" in policy.log()


def test_inactive_nodes_publish_nothing_until_activated(node_procs, ros, domain_id, node_models):
    off = ("-p", "autostart:=false", *FAST_DIAG)
    inference = node_procs("lkmrl-inference", domain_id, *off, models=node_models)
    policy = node_procs("lkmrl-policy", domain_id, *off, models=node_models)
    subscribe_diagnostics(ros)
    cmds = ros.subscribe(ControlCommand, T_CMD)
    beliefs = ros.subscribe(PedestrianBelief, T_BELIEF)
    pub = ros.publisher(Observation, T_OBS)
    lc_policy, lc_inference = Lifecycle(ros, POLICY), Lifecycle(ros, INFERENCE)
    assert lc_inference.state() == (1, "unconfigured")
    policy_ready(ros, pub, readers=2)
    far = [(1, k, v) for _, k, v in approach_stream(1, 2.0, 8.0, 200, -5.0, 0.0)]

    def publish(frm: int, to: int, answers=()) -> None:
        publish_stream(ros, pub, far[frm:to], period=0.01, answers=answers)

    # Unconfigured: a second of observations, no belief, no command.
    publish(0, 60)
    time.sleep(0.5)
    assert len(cmds) == 0 and len(beliefs) == 0
    wait_status(ros, "lkmrl_policy: lifecycle", lambda s: s.level == ERROR and s.message.startswith("unconfigured"),
                5, "policy lifecycle ERROR while unconfigured")
    # Configured, still inactive: nothing either.
    assert lc_policy.change(Transition.TRANSITION_CONFIGURE) and lc_inference.change(Transition.TRANSITION_CONFIGURE)
    publish(60, 100)
    time.sleep(0.5)
    assert len(cmds) == 0 and len(beliefs) == 0
    inactive = wait_status(ros, "lkmrl_policy: lifecycle", lambda s: values(s).get("state") == "inactive", 5,
                           "policy lifecycle inactive")
    assert inactive.level == ERROR and inactive.message == "inactive, not publishing commands: activate to resume"
    assert wait_status(ros, "lkmrl_policy: belief", lambda s: True, 5, "policy belief").level == STALE
    policy.wait_log(r"node (unconfigured|inactive): ignoring observations, publishing no commands")
    # Active: every further observation gets a belief and a command.
    assert lc_inference.change(Transition.TRANSITION_ACTIVATE) and lc_policy.change(Transition.TRANSITION_ACTIVATE)
    publish(100, 140, answers=(T_CMD, T_BELIEF))
    ros.wait_for(lambda: len(cmds) >= 40 and len(beliefs) >= 40, 10, "40 commands and beliefs")
    assert sorted(c.step for c in ros.messages(T_CMD)) == list(range(100, 140))
    wait_status(ros, "lkmrl_policy: lifecycle", lambda s: s.level == OK, 5, "policy lifecycle OK")
    ignored = values(wait_status(ros, "lkmrl_policy: lifecycle", lambda s: s.level == OK, 5, "ignored count"))
    assert ignored["inputs_ignored_total"] == "100"
    # Deactivated policy: commands stop, beliefs go on.
    assert lc_policy.change(Transition.TRANSITION_DEACTIVATE)
    n_cmds, n_beliefs = len(cmds), len(beliefs)
    publish(140, 180, answers=(T_BELIEF,))
    ros.wait_for(lambda: len(beliefs) >= n_beliefs + 40, 10, "beliefs while the policy is inactive")
    time.sleep(0.3)
    assert len(cmds) == n_cmds, "an inactive policy sent commands"
    assert inference.alive() and policy.alive()


def test_failed_configure_stays_unconfigured_with_the_reason(node_procs, ros, domain_id, node_models, tmp_path):
    models = copy_models(node_models, tmp_path / "models")
    weights = models / "level1_car.safetensors"
    good = weights.read_bytes()
    weights.write_bytes(good[:1000])  # truncated: corrupt
    off = ("-p", "autostart:=false", *FAST_DIAG)
    policy = node_procs("lkmrl-policy", domain_id, *off, "-p", f"base_policy_model:={models}/level1_car",
                        "-p", f"cola.gradient_buffer:={models}/cola_buffer.safetensors")
    inference = node_procs("lkmrl-inference", domain_id, *off, "-p", "level1_pedestrian_model:=/nonexistent/ped")
    subscribe_diagnostics(ros)
    lc_policy, lc_inference = Lifecycle(ros, POLICY), Lifecycle(ros, INFERENCE)

    assert lc_policy.change(Transition.TRANSITION_CONFIGURE) is False
    assert lc_policy.state() == (1, "unconfigured")
    assert lc_policy.available() == [(1, "configure", 1, 10), (5, "shutdown", 1, 12)]
    policy.wait_log(r"ERROR.*configure failed, staying unconfigured: cannot load base policy model .*level1_car")
    lifecycle = wait_status(ros, "lkmrl_policy: lifecycle", lambda s: "configure failed" in s.message, 5,
                            "policy lifecycle: configure failed")
    assert lifecycle.level == ERROR
    assert "level1_car" in values(lifecycle)["configure_error"]
    m = wait_status(ros, "lkmrl_policy: models", lambda s: s.level == ERROR, 5, "policy models ERROR")
    assert m.message.startswith("configure failed: cannot load base policy model") and "level1_car" in m.message

    # Missing model (inference): ERROR naming the file.
    assert lc_inference.change(Transition.TRANSITION_CONFIGURE) is False
    assert lc_inference.state() == (1, "unconfigured")
    m = wait_status(ros, "lkmrl_inference: models", lambda s: s.level == ERROR, 5, "inference models ERROR")
    assert "/nonexistent/ped.safetensors does not exist" in m.message, m.message
    inference.wait_log(r"ERROR.*configure failed, staying unconfigured: .*/nonexistent/ped.safetensors does not exist")

    # Fixed file: configure succeeds; the models status has the files' hashes.
    weights.write_bytes(good)
    assert lc_policy.change(Transition.TRANSITION_CONFIGURE) is True
    assert lc_policy.state() == (2, "inactive")
    m = wait_status(ros, "lkmrl_policy: models", lambda s: s.level == OK, 5, "policy models OK")
    kv = values(m)
    assert m.message == "3 model files loaded"
    for label, path in (("base_policy_model.safetensors", weights), ("base_policy_model.json", models / "level1_car.json"),
                        ("cola.gradient_buffer", models / "cola_buffer.safetensors")):
        assert kv[label] == str(path)
        assert kv[f"{label}.sha256"] == hashlib.sha256(path.read_bytes()).hexdigest(), label
    assert "configure_error" not in values(wait_status(ros, "lkmrl_policy: lifecycle",
                                                       lambda s: values(s)["state"] == "inactive", 5, "inactive"))
    assert policy.alive() and inference.alive()


# ------------------------------------------------------------ diagnostics


def test_diagnostics_stale_belief_shield_and_assumption_violation(node_procs, ros, domain_id, node_models):
    """The policy alone (no inference node: every belief is stale)."""
    policy = node_procs("lkmrl-policy", domain_id, *FAST_DIAG, "-p", "action_selection:=greedy", models=node_models)
    subscribe_diagnostics(ros)
    cmds = ros.subscribe(ControlCommand, T_CMD)
    pub = ros.publisher(Observation, T_OBS)
    policy_ready(ros, pub)
    hw = wait_status(ros, "lkmrl_policy: belief", lambda s: True, 5, "a first report")
    assert hw.hardware_id == POLICY and hw.level == OK and hw.message.startswith("idle")

    def send(items):
        publish_stream(ros, pub, items, period=0.01, answers=(T_CMD,))

    # Stale belief: past max_belief_lag_steps on the uniform prior.
    send(approach_stream(1, 2.0, 8.0, 30, -5.0, 0.0))
    ros.wait_for(lambda: len(cmds) >= 30, 10, "30 commands")
    fallback = sum(c.belief_fallback for c in ros.messages(T_CMD))
    assert fallback == 20  # steps 10..29
    b = wait_status(ros, "lkmrl_policy: belief", lambda s: values(s)["fallback_steps_total"] == str(fallback), 5,
                    "the fallback total")
    belief_warns = [s for s in statuses(ros.messages("/diagnostics"), "lkmrl_policy: belief") if s.level == WARN]
    assert belief_warns and all(s.message.startswith("stale belief: ") for s in belief_warns)
    assert sum(int(values(s)["fallback_steps"]) for s in belief_warns) == fallback
    assert values(b)["belief_age_ms"] == "none"

    # The shield: a car on a collision course, overrides counted, level OK.
    send(approach_stream(3, 5.0, 10.0, 40, -1.75, 0.0))
    ros.wait_for(lambda: len(cmds) >= 70, 10, "70 commands")
    # The shield's overrides: braking envelope, no safe action, assumption violation.
    kinds = (ControlCommand.OVERRIDE_SHIELD, ControlCommand.OVERRIDE_NO_SAFE_ACTION,
             ControlCommand.OVERRIDE_ASSUMPTION_VIOLATION)
    shield = sum(c.override_kind in kinds for c in ros.messages(T_CMD))
    assert shield > 0
    sh = wait_status(ros, "lkmrl_policy: safety shield",
                     lambda s: values(s)["shield_overrides_total"] == str(shield), 5, "the shield total")
    assert sh.level == OK and values(sh)["assumption_violations_total"] == "0"
    periods = [s for s in statuses(ros.messages("/diagnostics"), "lkmrl_policy: safety shield")]
    assert sum(int(values(s)["shield_overrides"]) for s in periods) == shield
    assert any(s.message == f"{values(s)['shield_overrides']} shield overrides in the last period"
               and values(s)["shield_overrides"] != "0" for s in periods)

    # Assumption violation: a pedestrian faster than the assumed 2.5 m/s.
    send(approach_stream(4, 0.0, 8.0, 5, -4.0, 3.0))
    ros.wait_for(lambda: len(cmds) >= 75, 10, "75 commands")
    shield += 5  # violations are the shield's overrides too
    violations = sum(c.override_kind == ControlCommand.OVERRIDE_ASSUMPTION_VIOLATION for c in ros.messages(T_CMD))
    assert violations == 5
    sh = wait_status(ros, "lkmrl_policy: safety shield", lambda s: values(s)["assumption_violations"] != "0", 5,
                     "an assumption violation")
    assert sh.level == WARN and sh.message.startswith("assumption violated: ")
    wait_status(ros, "lkmrl_policy: safety shield",
                lambda s: values(s)["assumption_violations_total"] == "5"
                and values(s)["shield_overrides_total"] == str(shield), 5,
                "5 violations in total, counted as shield overrides too")
    # Latency and deadlines were measured on every command; COLA counted.
    lat = wait_status(ros, "lkmrl_policy: decision latency", lambda s: values(s)["samples"] != "0", 5, "latency")
    lv = values(lat)
    p50, p99, warn_us = float(lv["p50_us"]), float(lv["p99_us"]), 1000 * float(lv["p99_warn_ms"])
    assert p99 >= p50 > 0 and float(lv["max_us"]) >= p99
    # The level follows the threshold it reports (WARN above it, OK at or
    # below; nodes/tests/logic.rs drives both), the message its figures
    # (rounded to whole µs there, to 0.1 µs in the values).
    if p99 > warn_us:
        m = re.fullmatch(r"p99 (\d+) us above ([\d.]+) ms", lat.message)
        assert lat.level == WARN and m and abs(int(m[1]) - p99) <= 1 and float(m[2]) == warn_us / 1000, lat
    else:
        m = re.fullmatch(r"p50 (\d+) us, p99 (\d+) us", lat.message)
        assert lat.level == OK and m and abs(int(m[1]) - p50) <= 1 and abs(int(m[2]) - p99) <= 1, lat
    cola_updates = sum(max(c.cola_updates for c in ros.messages(T_CMD) if c.episode_id == e) for e in (1, 3, 4))
    assert cola_updates > 0
    cola = wait_status(ros, "lkmrl_policy: cola", lambda s: values(s)["updates_total"] == str(cola_updates), 5,
                       "the COLA total of the three episodes")
    assert cola.level == OK and values(cola)["enabled"] == "true"
    lc = statuses(ros.messages("/diagnostics"), "lkmrl_policy: lifecycle")[-1]
    assert lc.level == OK and values(lc)["state"] == "active" and values(lc)["autostart"] == "true"
    assert policy.alive()


def test_demo_like_run_shows_peer_diagnostics(node_procs, ros, domain_id, node_models, tmp_path):
    """A lock-step run of 4 episodes: the simulator prints the next
    /diagnostics report of inference and policy after its summary; its totals
    equal the summary's, and the rclpy echo sees the same."""
    subscribe_diagnostics(ros)
    node_procs("lkmrl-inference", domain_id, models=node_models)
    node_procs("lkmrl-policy", domain_id, models=node_models)
    summary_path = tmp_path / "summary.json"
    sim = node_procs("lkmrl-simulator", domain_id, "-p", "episodes:=4", "-p", "print_peer_diagnostics:=true",
                     "--summary-json", str(summary_path), models=node_models)
    assert sim.wait(timeout=90) == 0, sim.log()[-3000:]
    log = sim.log()
    block = log.split("/diagnostics of the peers after the run:", 1)[1]
    for name in ("lkmrl_inference: lifecycle", "lkmrl_inference: belief", "lkmrl_policy: models",
                 "lkmrl_policy: belief", "lkmrl_policy: safety shield", "lkmrl_policy: decision latency"):
        assert f"] {name}: " in block, (name, block)
    summary = json.loads(summary_path.read_text())
    shield = sum(e["shield_overrides"] for e in summary["episodes"])
    fallback = sum(e["belief_fallback_steps"] for e in summary["episodes"])
    decisions = sum(e["commands"] for e in summary["episodes"])
    assert re.search(rf"shield_overrides_total={shield}\b", block), block
    assert re.search(rf"fallback_steps_total={fallback}\b", block), block
    assert "[OK   ] lkmrl_policy: lifecycle: active: publishing commands" in block
    assert "[OK   ] lkmrl_inference: lifecycle: active: publishing beliefs" in block
    # The same report reached rclpy; the simulator's own says finished.
    sh = wait_status(ros, "lkmrl_policy: safety shield",
                     lambda s: values(s)["shield_overrides_total"] == str(shield), 5, "the shield total on rclpy")
    assert sh.hardware_id == POLICY
    sim_episodes = wait_status(ros, "lkmrl_simulator: episodes", lambda s: values(s)["phase"] == "finished", 5,
                               "the simulator's final report")
    assert values(sim_episodes)["episodes_completed"] == "4"
    deadlines = wait_status(ros, "lkmrl_simulator: deadlines", lambda s: True, 5, "simulator deadlines")
    assert values(deadlines)["missed_deadlines_total"] == "0"
    wait_status(ros, "lkmrl_inference: belief", lambda s: values(s)["observations_total"] == str(decisions), 5,
                "every observation counted by the inference node")
    print(block)
