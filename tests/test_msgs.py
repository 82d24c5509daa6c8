"""lkmrl_msgs: the rclpy build of msgs/ and the Rust crate lkmrl-msgs agree.

- every message type imports in rclpy (the nested ones of Scene and
  PedestrianBeliefArray too); their fields (names, types, order)
  and constants equal what the Rust crate generated from the same .msg files;
- CDR made by Rust deserializes in rclpy with the right values, and CDR made
  by rclpy (Fast DDS type support) deserializes in Rust;
- the Rust `ros2msg` schema text (for MCAP) parses in rosbags, and rosbags
  decodes the Rust CDR with it.

No DDS traffic: serialization only. The Rust side is msgs/examples/cdr_roundtrip.rs.
"""

from __future__ import annotations

import json
import math
import re
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import LKMRL_MSGS_PREFIX, REPO_ROOT, SETUP_HINT, cargo_executable

try:
    from lkmrl_msgs.msg import (
        ControlCommand,
        EpisodeStatus,
        Observation,
        Occluder,
        PedestrianBelief,
        PedestrianBeliefArray,
        Scene,
        ScenePedestrian,
        TrackBelief,
    )
except ImportError as e:  # pragma: no cover - environment problem
    pytest.exit(f"lkmrl_msgs not importable ({e}): {SETUP_HINT}", returncode=4)

from rclpy.serialization import deserialize_message, serialize_message

CLASSES = {
    "lkmrl_msgs/msg/Observation": Observation,
    "lkmrl_msgs/msg/PedestrianBelief": PedestrianBelief,
    "lkmrl_msgs/msg/ControlCommand": ControlCommand,
    "lkmrl_msgs/msg/EpisodeStatus": EpisodeStatus,
    "lkmrl_msgs/msg/Occluder": Occluder,
    "lkmrl_msgs/msg/ScenePedestrian": ScenePedestrian,
    "lkmrl_msgs/msg/Scene": Scene,
    "lkmrl_msgs/msg/TrackBelief": TrackBelief,
    "lkmrl_msgs/msg/PedestrianBeliefArray": PedestrianBeliefArray,
}
# Element types of the message-typed fields (rclpy builds those from dicts here).
NESTED = {
    ("lkmrl_msgs/msg/Scene", "pedestrians"): ScenePedestrian,
    ("lkmrl_msgs/msg/Scene", "occluders"): Occluder,
    ("lkmrl_msgs/msg/PedestrianBeliefArray", "beliefs"): TrackBelief,
}
MSG_DIR = REPO_ROOT / "msgs" / "msg"

# .msg primitive -> the name rclpy's get_fields_and_field_types() uses.
IDL_NAMES = {
    "bool": "boolean",
    "byte": "octet",
    "char": "uint8",
    "float32": "float",
    "float64": "double",
    "string": "string",
    **{f"{s}int{n}": f"{s}int{n}" for s in ("", "u") for n in (8, 16, 32, 64)},
}


def idl_type(msg_type: str) -> str:
    m = re.fullmatch(r"([\w/]+)(?:\[(<=)?(\d*)\])?", msg_type)
    assert m, msg_type
    base, bounded, size = m.groups()
    # A message of this package named without its package, as rclpy names it.
    base = IDL_NAMES.get(base, base if "/" in base else f"lkmrl_msgs/{base}")
    if m.group(0).endswith("]"):
        if bounded:
            return f"sequence<{base}, {size}>"
        return f"{base}[{size}]" if size else f"sequence<{base}>"
    return base


# ---------------------------------------------------------------- Rust bridge


class Rust:
    """Talks to msgs/examples/cdr_roundtrip (one process per batch)."""

    def __init__(self) -> None:
        self.exe = cargo_executable("lkmrl-msgs", example="cdr_roundtrip")

    def batch(self, requests: list[dict]) -> list[dict]:
        stdin = "".join(json.dumps(r) + "\n" for r in requests)
        proc = subprocess.run(
            [str(self.exe)], input=stdin, capture_output=True, text=True, timeout=60, check=True
        )
        answers = [json.loads(line) for line in proc.stdout.splitlines()]
        assert len(answers) == len(requests), proc.stderr
        for a in answers:
            assert "error" not in a, a["error"]
        return answers

    def call(self, **request) -> dict:
        return self.batch([request])[0]

    def encode(self, ros_type: str, msg: dict) -> bytes:
        return bytes.fromhex(self.call(op="encode", type=ros_type, msg=msg)["hex"])

    def decode(self, ros_type: str, data: bytes) -> dict:
        return self.call(op="decode", type=ros_type, hex=data.hex())


@pytest.fixture(scope="module")
def rust() -> Rust:
    return Rust()


@pytest.fixture(scope="module")
def schema(rust: Rust) -> dict:
    return rust.call(op="schema")["types"]


# ------------------------------------------------------------------- samples

SAMPLES: dict[str, dict] = {
    "lkmrl_msgs/msg/Observation": {
        "header": {"stamp": {"sec": 12, "nanosec": 350_000_000}, "frame_id": "road"},
        "episode_id": 7,
        "step": 247,
        "car_distance_to_destination": 31.25,
        "ped_distance_to_far_curb": 6.1,
        "car_speed": 8.7,
        "ped_speed": 1.3888,
        "car_action": 1.0,
        "ped_action": -1.0,
        "prev_car_distance_to_destination": 31.685,
        "prev_ped_distance_to_far_curb": 6.17,
        "prev_car_speed": 8.575,
        "prev_ped_speed": 1.4388,
        "prev_car_action": 0.0,
        "prev_ped_action": 1.0,
    },
    "lkmrl_msgs/msg/PedestrianBelief": {
        "header": {"stamp": {"sec": 3, "nanosec": 5}, "frame_id": "road"},
        "episode_id": 2,
        "step": 40,
        "hypotheses": ["level0_type1", "level0_type2", "level0_type3", "level1"],
        "probabilities": [0.05, 0.7, 0.15, 0.1],
        "most_likely": "level0_type2",
        "entropy": 0.9146,
        "updates": 39,
        "oracle": False,
        "note": "skipped: non-finite observation",
    },
    "lkmrl_msgs/msg/ControlCommand": {
        "header": {"stamp": {"sec": -1, "nanosec": 999_999_999}, "frame_id": "x"},
        "episode_id": 4_000_000_000,
        "step": 1,
        "action": -1,
        "throttle": 0.0,
        "brake": 1.0,
        "action_probabilities": [0.8, 0.15, 0.05],
        "cola_updates": 12,
        "safety_override": True,
        "override_reason": "shield: CRUISE would leave no way to stop before the crossing",
        "override_kind": 3,
        "proposed_action": 0,
        "belief_fallback": True,
        "decision_latency_us": 187.5,
        "plan_action": 1,
        "hold_steps": 2,
    },
    "lkmrl_msgs/msg/EpisodeStatus": {
        "header": {"stamp": {"sec": 30, "nanosec": 0}, "frame_id": "road"},
        "episode_id": 9,
        "step": 412,
        "outcome": 2,
        "car_return": 7.93,
        "ped_return": -0.41,
        "time_to_destination": 20.6,
        "mean_car_speed": 2.91,
        "min_distance": 1.72,
        "pedestrian_model": "level1",
        "missed_deadlines": 3,
        "safety_overrides": 40,
        "shield_overrides": 38,
        "assumption_violations": 2,
        "belief_fallback_steps": 5,
    },
    "lkmrl_msgs/msg/Occluder": {"x_min": 20.0, "x_max": 25.5, "y_min": -4.5, "y_max": -2.9},
    "lkmrl_msgs/msg/ScenePedestrian": {
        "track_id": 3_000_000_000,
        "motion": 3,
        "line": -3.3,
        "radius": 0.25,
        "x": 41.5,
        "y": -3.3,
        "speed": 1.4,
        "vx": -1.4,
        "vy": 0.0,
        "action": -1,
        "observed": True,
    },
    "lkmrl_msgs/msg/Scene": {
        "header": {"stamp": {"sec": 2, "nanosec": 150_000_000}, "frame_id": "road"},
        "episode_id": 5,
        "step": 43,
        "car_x": 17.25,
        "car_speed": 9.1,
        "car_action": -1,
        "destination_x": 60.0,
        "lane_center_y": -1.75,
        "car_length": 4.5,
        "car_width": 1.8,
        "near_curb_y": -5.0,
        "far_curb_y": 5.0,
        "pedestrians": [
            {"track_id": 0, "motion": 1, "line": 38.0, "radius": 0.3, "x": 38.0, "y": 3.1,
             "speed": 1.2, "vx": 0.0, "vy": -1.2, "action": 1, "observed": True},
            {"track_id": 1, "motion": 0, "line": 27.0, "radius": 0.3, "x": 27.0, "y": -4.2,
             "speed": 0.0, "vx": 0.0, "vy": 0.0, "action": 0, "observed": False},
        ],
        "occluders": [{"x_min": 20.0, "x_max": 25.5, "y_min": -4.5, "y_max": -2.9}],
    },
    "lkmrl_msgs/msg/TrackBelief": {
        "track_id": 2,
        "hypotheses": ["level0_type1", "level1"],
        "probabilities": [0.3, 0.7],
        "most_likely": "level1",
        "entropy": 0.61,
        "updates": 12,
        "seen": False,
        "note": "not seen",
    },
    "lkmrl_msgs/msg/PedestrianBeliefArray": {
        "header": {"stamp": {"sec": 2, "nanosec": 150_000_000}, "frame_id": "road"},
        "episode_id": 5,
        "step": 43,
        "beliefs": [
            {"track_id": 0, "hypotheses": ["a", "b"], "probabilities": [0.5, 0.5], "most_likely": "a",
             "entropy": 0.69, "updates": 3, "seen": True, "note": ""},
            {"track_id": 7, "hypotheses": ["a", "b"], "probabilities": [0.1, 0.9], "most_likely": "b",
             "entropy": 0.33, "updates": 30, "seen": False, "note": "not seen"},
        ],
        "max_tracks": 16,
        "refused_tracks": 2,
        "refused_updates_total": 12_000_000_000,
    },
}


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def ros_type_of(cls) -> str:
    return next(t for t, c in CLASSES.items() if c is cls)


def to_rclpy(cls, values: dict):
    """Builds an rclpy message (nested header and message arrays included) from a plain dict."""
    msg = cls()
    for name, value in values.items():
        if name == "header":
            msg.header.stamp.sec = value["stamp"]["sec"]
            msg.header.stamp.nanosec = value["stamp"]["nanosec"]
            msg.header.frame_id = value["frame_id"]
        elif (ros_type_of(cls), name) in NESTED:
            element = NESTED[(ros_type_of(cls), name)]
            setattr(msg, name, [to_rclpy(element, v) for v in value])
        else:
            setattr(msg, name, value)
    return msg


def assert_same(ros_type: str, msg, values: dict) -> None:
    """rclpy message `msg` holds `values` (float32 fields compared after rounding)."""
    types = dict(CLASSES[ros_type].get_fields_and_field_types())
    for name, want in values.items():
        got = getattr(msg, name)
        if name == "header":
            assert got.stamp.sec == want["stamp"]["sec"]
            assert got.stamp.nanosec == want["stamp"]["nanosec"]
            assert got.frame_id == want["frame_id"]
        elif (ros_type, name) in NESTED:
            element = ros_type_of(NESTED[(ros_type, name)])
            assert len(got) == len(want), name
            for g, w in zip(got, want):
                assert_same(element, g, w)
        elif types[name].startswith("float") or types[name] == "sequence<float>":
            got_list = list(got) if not isinstance(got, float) else [got]
            want_list = want if isinstance(want, list) else [want]
            assert [float(g) for g in got_list] == [f32(w) for w in want_list], name
        elif types[name].startswith("sequence"):
            assert list(got) == want, name
        else:
            assert got == want, name


def assert_json_same(got: dict, values: dict) -> None:
    """Rust-decoded message (JSON, float32 as shortest decimal) holds `values`."""
    for name, want in values.items():
        g = got[name]
        if isinstance(want, list) and want and isinstance(want[0], dict):
            assert len(g) == len(want), name
            for gi, wi in zip(g, want):
                assert_json_same(gi, wi)
        elif isinstance(want, float) or (isinstance(want, list) and want and isinstance(want[0], float)):
            gl = g if isinstance(g, list) else [g]
            wl = want if isinstance(want, list) else [want]
            assert [f32(x) for x in gl] == [f32(x) for x in wl], name
        else:
            assert g == want, name


# --------------------------------------------------------------------- tests


def parse_msg_fields(text: str) -> tuple[list[tuple[str, str]], list[tuple[str, str, str]]]:
    fields, constants = [], []
    for line in text.splitlines():
        code = line.split("#", 1)[0].strip()
        if not code:
            continue
        typ, rest = code.split(None, 1)
        if "=" in rest:
            name, value = rest.split("=", 1)
            constants.append((name.strip(), typ, value.strip()))
        else:
            fields.append((rest.strip(), typ))
    return fields, constants


def test_same_message_set_everywhere(schema):
    files = sorted(f"lkmrl_msgs/msg/{p.stem}" for p in MSG_DIR.glob("*.msg"))
    rust_types = sorted(t for t in schema if t.startswith("lkmrl_msgs/"))
    assert files == rust_types == sorted(CLASSES)


def test_venv_build_is_current():
    """The lkmrl_msgs Python imports is this tree's build, made from these
    .msg files (else: rerun launch_scripts/setup_python.sh)."""
    import lkmrl_msgs

    assert LKMRL_MSGS_PREFIX is not None
    assert Path(lkmrl_msgs.__file__).is_relative_to(LKMRL_MSGS_PREFIX), lkmrl_msgs.__file__
    installed_dir = LKMRL_MSGS_PREFIX / "share" / "lkmrl_msgs" / "msg"
    assert sorted(p.name for p in installed_dir.glob("*.msg")) == sorted(p.name for p in MSG_DIR.glob("*.msg"))
    for p in MSG_DIR.glob("*.msg"):
        installed = installed_dir / p.name
        assert installed.read_text() == p.read_text(), f"stale build: {installed}"


@pytest.mark.parametrize("ros_type", sorted(CLASSES))
def test_rclpy_fields_equal_rust(schema, ros_type):
    cls = CLASSES[ros_type]
    rclpy_fields = list(cls.get_fields_and_field_types().items())
    rust_fields = [(name, idl_type(ros)) for name, ros, _rust in schema[ros_type]["fields"]]
    assert rclpy_fields == rust_fields
    # and both equal the .msg file itself
    fields, constants = parse_msg_fields((MSG_DIR / f"{cls.__name__}.msg").read_text())
    assert [(n, idl_type(t)) for n, t in fields] == rclpy_fields
    assert [tuple(c) for c in schema[ros_type]["constants"]] == constants
    assert schema[ros_type]["dds_type"] == f"lkmrl_msgs::msg::dds_::{cls.__name__}_"


@pytest.mark.parametrize("ros_type", sorted(CLASSES))
def test_constants_equal(schema, ros_type):
    cls = CLASSES[ros_type]
    for name, _typ, value in schema[ros_type]["constants"]:
        assert getattr(cls, name) == int(value), name
    if cls is ControlCommand:
        assert (cls.ACCELERATE, cls.CRUISE, cls.BRAKE) == (1, 0, -1)
    if cls is EpisodeStatus:
        assert (cls.RUNNING, cls.COLLISION, cls.ARRIVED, cls.TIMEOUT) == (0, 1, 2, 3)


def test_upstream_definitions_match_installed(schema):
    """The std_msgs/Header and builtin_interfaces/Time texts the Rust crate
    embeds (for MCAP schemas) are those of the installed ROS packages."""
    prefix = Path(sys.prefix) / "share"
    assert schema["std_msgs/msg/Header"]["definition"] == (prefix / "std_msgs/msg/Header.msg").read_text()
    assert (
        schema["builtin_interfaces/msg/Time"]["definition"]
        == (prefix / "builtin_interfaces/msg/Time.msg").read_text()
    )


@pytest.mark.parametrize("ros_type", sorted(CLASSES))
def test_rust_cdr_deserializes_in_rclpy(rust, ros_type):
    data = rust.encode(ros_type, SAMPLES[ros_type])
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR_LE
    msg = deserialize_message(data, CLASSES[ros_type])
    assert_same(ros_type, msg, SAMPLES[ros_type])


@pytest.mark.parametrize("ros_type", sorted(CLASSES))
def test_rclpy_cdr_deserializes_in_rust(rust, ros_type):
    original = to_rclpy(CLASSES[ros_type], SAMPLES[ros_type])
    data = serialize_message(original)
    answer = rust.decode(ros_type, data)
    assert_json_same(answer["msg"], SAMPLES[ros_type])
    # Rust's re-encoding reads back in rclpy as the same message (compared
    # after rclpy's own round trip: rclpy keeps unrounded doubles in `original`) ...
    rust_bytes = bytes.fromhex(answer["hex"])
    cls = CLASSES[ros_type]
    assert deserialize_message(rust_bytes, cls) == deserialize_message(data, cls)
    # ... and equals Fast DDS's bytes except padding: Fast DDS leaves padding
    # bytes uninitialised (Rust writes zeros) and may pad the payload to a
    # multiple of 4 bytes (it does after ScenePedestrian's last two 1-byte
    # fields, not after a string); Rust ends at the last field.
    assert len(data) in (len(rust_bytes), len(rust_bytes) + (-len(rust_bytes)) % 4)
    diff = [i for i, (a, b) in enumerate(zip(rust_bytes, data)) if a != b]
    assert all(rust_bytes[i] == 0 for i in diff), diff


def test_defaults_round_trip(rust):
    """Empty strings and sequences, zero values."""
    answers = rust.batch(
        [{"op": "encode", "type": t, "msg": {}} for t in sorted(CLASSES)]
    )
    for ros_type, a in zip(sorted(CLASSES), answers):
        cls = CLASSES[ros_type]
        assert deserialize_message(bytes.fromhex(a["hex"]), cls) == cls()
        back = rust.decode(ros_type, serialize_message(cls()))
        assert back["hex"] == a["hex"]


def test_nan_and_inf_cross_both_ways(rust):
    status = to_rclpy(EpisodeStatus, SAMPLES["lkmrl_msgs/msg/EpisodeStatus"])
    status.outcome = EpisodeStatus.COLLISION
    status.time_to_destination = math.nan
    status.min_distance = math.inf
    answer = rust.decode("EpisodeStatus", serialize_message(status))
    assert answer["msg"]["time_to_destination"] is None  # JSON has no NaN
    assert "time_to_destination: NaN" in answer["debug"]
    assert "min_distance: inf" in answer["debug"]
    back = deserialize_message(bytes.fromhex(answer["hex"]), EpisodeStatus)
    assert math.isnan(back.time_to_destination)
    assert back.min_distance == math.inf


def test_observation_value_order(rust):
    """The 12 policy inputs are the Observation fields after header, episode_id
    and step, in the paper's order [d_c, d_p, v_c, v_p, a_c, a_p] at t, then t-1."""
    names = list(Observation.get_fields_and_field_types())[3:]
    six = ["car_distance_to_destination", "ped_distance_to_far_curb", "car_speed",
           "ped_speed", "car_action", "ped_action"]
    assert names == six + [f"prev_{n}" for n in six]


@pytest.mark.parametrize("ros_type", sorted(CLASSES))
def test_schema_text_works_in_rosbags(rust, schema, ros_type):
    """The Rust MCAP schema (ros2msg with dependencies) registers in rosbags,
    and rosbags decodes Rust's CDR with it."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    text = schema[ros_type]["schema"]
    if "header" in SAMPLES[ros_type]:
        assert "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n" in text
    for store in (Stores.EMPTY, Stores.ROS2_KILTED):
        typestore = get_typestore(store)
        typestore.register(get_types_from_msg(text, ros_type))
        decoded = typestore.deserialize_cdr(rust.encode(ros_type, SAMPLES[ros_type]), ros_type)
        assert_rosbags_same(decoded, SAMPLES[ros_type])


def assert_rosbags_same(decoded, values: dict) -> None:
    """A message rosbags decoded holds `values` (nested messages compared field by field)."""
    for name, want in values.items():
        got = getattr(decoded, name)
        if name == "header":
            assert (got.stamp.sec, got.stamp.nanosec, got.frame_id) == (
                want["stamp"]["sec"], want["stamp"]["nanosec"], want["frame_id"])
        elif isinstance(want, float):
            assert f32(float(got)) == f32(want), name
        elif isinstance(want, list) and want and isinstance(want[0], dict):
            assert len(got) == len(want), name
            for g, w in zip(got, want):
                assert_rosbags_same(g, w)
        elif isinstance(want, list) and want and isinstance(want[0], float):
            assert [f32(float(g)) for g in got] == [f32(w) for w in want], name
        else:
            assert (list(got) if isinstance(want, list) else got) == want, name
