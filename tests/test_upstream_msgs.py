"""The upstream (foreign) message types of lkmrl-msgs against the real packages.

For every type of msgs/upstream/ (nav_msgs/Odometry, autoware_perception_msgs/
PredictedObjects, visualization_msgs/MarkerArray, ...): the ROS 2 package is
the rclpy one, from its wheel or, for the packages without a wheel, built
from the same verbatim .msg files by launch_scripts/setup_python.sh. Checked:

- the definition files of the wheel packages equal the installed ones;
- rclpy's field names, types and order equal Rust's;
- a sample with every field set to a distinct non-default value: rclpy's CDR
  (Fast DDS type support) decodes in Rust to the same values and Rust's
  re-encoding has the same bytes; Rust's CDR of the same values decodes in
  rclpy to an equal message and has the same bytes;
- the default messages are equal both ways (`geometry_msgs/Quaternion`'s
  `w` defaults to 1);
- the Rust `ros2msg` schema text (MCAP) registers in rosbags and decodes the
  rclpy bytes.

"Same bytes" allows only what Fast DDS leaves undefined: padding bytes (Rust
writes zeros there) and up to 3 bytes of trailing padding. Samples are built
from rclpy's own type description, so a field Rust lacks or orders
differently fails. No DDS traffic: serialization only.
"""

from __future__ import annotations

import importlib
import itertools
import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO_ROOT, SETUP_HINT, cargo_executable

import lkmrl_msgs_env

try:
    UPSTREAM_PREFIX = lkmrl_msgs_env.activate_upstream()
except (lkmrl_msgs_env.NotSetUp, OSError) as e:  # pragma: no cover - environment problem
    pytest.exit(f"upstream messages not set up ({e}): {SETUP_HINT}", returncode=4)

from rclpy.serialization import deserialize_message, serialize_message
from rosidl_parser import definition as idl

UPSTREAM_DIR = REPO_ROOT / "msgs" / "upstream"
FILES = sorted(UPSTREAM_DIR.glob("*/msg/*.msg"))
TYPES = [f"{p.parent.parent.name}/msg/{p.stem}" for p in FILES]
# Packages built here from msgs/upstream (no wheel); the others come from wheels.
BUILT_HERE = set(lkmrl_msgs_env.UPSTREAM_PACKAGES)


def rclpy_class(ros_type: str):
    pkg, _, name = ros_type.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


# ---------------------------------------------------------------- Rust bridge


class Rust:
    """msgs/examples/cdr_roundtrip, one process per batch of requests."""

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


@pytest.fixture(scope="module")
def rust() -> Rust:
    return Rust()


@pytest.fixture(scope="module")
def schema(rust: Rust) -> dict:
    return rust.batch([{"op": "schema"}])[0]["types"]


# ------------------------------------------------- samples from rclpy's types


def sample(cls, counter: itertools.count):
    """An rclpy message of `cls` with every field set to a distinct
    non-default value (float32 values exactly representable)."""
    msg = cls()
    for name, slot in zip(cls.get_fields_and_field_types(), cls.SLOT_TYPES):
        setattr(msg, name, value_of(slot, counter))
    return msg


def value_of(slot, counter: itertools.count):
    if isinstance(slot, idl.AbstractNestedType):
        if isinstance(slot, idl.Array):
            n = slot.size
        elif isinstance(slot, idl.BoundedSequence):
            n = min(2, slot.maximum_size)
        else:
            n = 2
        return [value_of(slot.value_type, counter) for _ in range(n)]
    if isinstance(slot, idl.NamespacedType):
        pkg, _, name = slot.namespaces + [slot.name]
        return sample(rclpy_class(f"{pkg}/msg/{name}"), counter)
    if isinstance(slot, idl.AbstractString):
        return f"s{next(counter)}-ü"
    k = next(counter)
    t = slot.typename
    if t == "boolean":
        return k % 2 == 1
    if t == "octet":
        return bytes([k % 250 + 1])
    if t in ("uint8", "char"):
        return k % 250 + 1
    if t == "int8":
        return -(k % 120) - 1
    if t.startswith("uint"):
        return k * 1009 + 3
    if t.startswith("int"):
        return -(k * 1013 + 7)
    if t == "float":
        return k * 0.25 + 0.5
    if t in ("double", "long double"):
        return k * 1.1 + 0.001
    raise AssertionError(f"no sample for {t}")


def to_plain(value):
    """rclpy message / sequence / scalar -> the JSON form serde uses."""
    if hasattr(value, "get_fields_and_field_types"):
        return {name: to_plain(getattr(value, name)) for name in value.get_fields_and_field_types()}
    if isinstance(value, bytes):
        return value[0] if len(value) == 1 else list(value)
    if isinstance(value, str):
        return value
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
        return [to_plain(v) for v in value]
    return value


def assert_same_bytes(rust_bytes: bytes, dds_bytes: bytes) -> None:
    """Equal except where Fast DDS leaves bytes undefined (padding, Rust's
    zeros) and trailing padding to a multiple of 4."""
    assert len(dds_bytes) in (len(rust_bytes), len(rust_bytes) + (-len(rust_bytes)) % 4), (
        len(rust_bytes), len(dds_bytes))
    diff = [i for i, (a, b) in enumerate(zip(rust_bytes, dds_bytes)) if a != b]
    assert all(rust_bytes[i] == 0 for i in diff), f"bytes differ at {diff[:8]}"


# --------------------------------------------------------------------- tests


def test_every_upstream_type_has_a_rust_type(schema):
    assert sorted(t for t in schema if not t.startswith("lkmrl_msgs/")) == sorted(TYPES)
    assert BUILT_HERE == {"ackermann_msgs", "autoware_control_msgs", "autoware_perception_msgs", "vision_msgs"}


@pytest.mark.parametrize("path", FILES, ids=TYPES)
def test_definition_is_the_installed_one(path: Path, schema):
    pkg = path.parent.parent.name
    share = (UPSTREAM_PREFIX if pkg in BUILT_HERE else Path(sys.prefix)) / "share" / pkg / "msg" / path.name
    assert share.read_text() == path.read_text()
    ros_type = f"{pkg}/msg/{path.stem}"
    assert schema[ros_type]["definition"] == path.read_text()


def idl_name(slot) -> str:
    """The type names of rclpy's get_fields_and_field_types()."""
    if isinstance(slot, idl.NamespacedType):
        return "/".join(slot.namespaces[:1] + [slot.name])
    if isinstance(slot, idl.AbstractString):
        return "string"
    return slot.typename


@pytest.mark.parametrize("ros_type", TYPES)
def test_fields_equal_rclpy(ros_type, schema):
    cls = rclpy_class(ros_type)
    rclpy_fields = list(cls.get_fields_and_field_types().items())
    rust_fields = schema[ros_type]["fields"]
    assert [n for n, _ in rclpy_fields] == [f[0] for f in rust_fields]
    for (name, rclpy_type), (_, ros, _rust) in zip(rclpy_fields, rust_fields):
        # .msg `geometry_msgs/Pose[]` is rclpy's `sequence<geometry_msgs/Pose>`,
        # `float64[36]` is `double[36]`, a bare `Marker` is `<pkg>/Marker`.
        base = ros.split("[")[0]
        pkg = ros_type.split("/")[0]
        base = {"float64": "double", "float32": "float", "byte": "octet", "bool": "boolean"}.get(base, base)
        if base[0].isupper():
            base = f"{pkg}/{base}"
        if ros.endswith("[]"):
            want = f"sequence<{base}>"
        elif "[<=" in ros:
            want = f"sequence<{base}, {ros.split('[<=')[1][:-1]}>"
        elif "[" in ros:
            want = f"{base}[{ros.split('[')[1][:-1]}]"
        else:
            want = base
        assert rclpy_type == want, name
    # Constants: the same names and values (rclpy keeps them on the metaclass).
    rclpy_constants = getattr(type(cls), f"_{type(cls).__name__}__constants")
    rust_constants = {name: value for name, _, value in schema[ros_type]["constants"]}
    assert sorted(rclpy_constants) == sorted(rust_constants)
    for name, value in rust_constants.items():
        got = rclpy_constants[name]
        want = bytes([int(value)]) if isinstance(got, bytes) else type(got)(value)
        assert got == want, name


@pytest.mark.parametrize("ros_type", TYPES)
def test_rclpy_cdr_to_rust_and_back(rust, ros_type):
    cls = rclpy_class(ros_type)
    msg = sample(cls, itertools.count(1))
    dds = serialize_message(msg)
    [answer] = rust.batch([{"op": "decode", "type": ros_type, "hex": dds.hex()}])
    assert answer["msg"] == to_plain(msg)
    assert_same_bytes(bytes.fromhex(answer["hex"]), dds)


@pytest.mark.parametrize("ros_type", TYPES)
def test_rust_cdr_to_rclpy(rust, ros_type):
    cls = rclpy_class(ros_type)
    msg = sample(cls, itertools.count(1))
    [answer] = rust.batch([{"op": "encode", "type": ros_type, "msg": to_plain(msg)}])
    data = bytes.fromhex(answer["hex"])
    assert data[:4] == b"\x00\x01\x00\x00"
    assert deserialize_message(data, cls) == msg
    assert_same_bytes(data, serialize_message(msg))


def test_defaults_equal_both_ways(rust):
    answers = rust.batch([{"op": "encode", "type": t, "msg": {}} for t in TYPES])
    for ros_type, answer in zip(TYPES, answers):
        cls = rclpy_class(ros_type)
        assert deserialize_message(bytes.fromhex(answer["hex"]), cls) == cls(), ros_type
        assert_same_bytes(bytes.fromhex(answer["hex"]), serialize_message(cls()))
    quaternion = rclpy_class("geometry_msgs/msg/Quaternion")()
    assert quaternion.w == 1.0  # the case the Rust Default must follow


@pytest.mark.parametrize("ros_type", TYPES)
def test_schema_text_decodes_in_rosbags(schema, ros_type):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.EMPTY)
    typestore.register(get_types_from_msg(schema[ros_type]["schema"], ros_type))
    msg = sample(rclpy_class(ros_type), itertools.count(1))
    dds = serialize_message(msg)
    decoded = typestore.deserialize_cdr(dds, ros_type)
    assert_same_bytes(bytes(typestore.serialize_cdr(decoded, ros_type)), dds)
