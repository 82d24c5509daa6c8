"""lkmrl-bags against the Python `rosbags` library (the independent checker).

- bags written here open in rosbags (`Reader` and `AnyReader`, bag directory
  and bare .mcap file), every topic and count is there, the QoS of
  metadata.yaml and of the channels agree, and our custom types deserialize
  from the embedded ros2msg schemas with the values Rust wrote;
- bags written by rosbags (mcap without and with zstd chunk compression,
  sqlite3; metadata versions 8 and 9) read back here with identical contents
  (topic, timestamp, payload bytes, order); rosbag2 file/message compression
  is refused with a clear error;
- DDS: a bag played with `lkmrl-bag play` and recorded with `lkmrl-bag record`
  comes back unchanged (same payloads, same order per topic); a recorder
  killed with SIGKILL is salvaged by `recover` (test_bags_nodes.py covers the
  running node suite).

DDS tests use loopback-only participants and a ROS_DOMAIN_ID of their own;
the README's test command also runs them inside a loopback-only network
namespace.
"""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO_ROOT, cargo_executable, next_domain_id

from rosbags.highlevel import AnyReader
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

MSG_DIR = REPO_ROOT / "msgs" / "msg"
TOPICS = {
    "/lkmrl/observation": "lkmrl_msgs/msg/Observation",
    "/lkmrl/pedestrian_belief": "lkmrl_msgs/msg/PedestrianBelief",
    "/lkmrl/control_command": "lkmrl_msgs/msg/ControlCommand",
    "/lkmrl/episode_status": "lkmrl_msgs/msg/EpisodeStatus",
}


# ---------------------------------------------------------------- helpers


@pytest.fixture(scope="session")
def bag_exe() -> Path:
    return cargo_executable("lkmrl-bag-tool", bin="lkmrl-bag")


def run(exe: Path, *args: str | Path, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [str(exe), *map(str, args)], capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"lkmrl-bag {' '.join(map(str, args))} failed:\n{proc.stderr}")
    return proc


def dump(exe: Path, bag: Path, *extra: str) -> list[dict]:
    out = run(exe, "dump", bag, *extra).stdout
    return [json.loads(line) for line in out.splitlines()]


def info(exe: Path, bag: Path) -> dict:
    return json.loads(run(exe, "info", "--json", bag).stdout)


ROS_SHARE = Path(sys.prefix) / "share"  # the ROS 2 wheels' interface files
PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
              "int32", "uint32", "int64", "uint64", "string", "wstring", "time", "duration"}


def msg_text(pkg: str, name: str) -> str:
    path = MSG_DIR / f"{name}.msg" if pkg == "lkmrl_msgs" else ROS_SHARE / pkg / "msg" / f"{name}.msg"
    return path.read_text()


def msg_dependencies(pkg: str, text: str) -> list[tuple[str, str]]:
    """The message types a .msg text's fields use, sorted (rosbag2's std::set)."""
    deps = set()
    for line in text.splitlines():
        words = line.split("#", 1)[0].split()
        if len(words) < 2 or "=" in words[1]:  # blank, or a constant
            continue
        base = re.split(r"[\[<]", words[0], maxsplit=1)[0]
        if base in PRIMITIVES:
            continue
        if "/" in base:
            deps.add(tuple(base.split("/")))
        else:
            deps.add(("std_msgs", base) if base == "Header" else (pkg, base))
    return sorted(deps)


def rosbag2_msgdef(ros_type: str) -> str:
    """The `ros2msg` text rosbag2's LocalMessageDefinitionSource embeds for a
    type: its .msg text, then depth-first each new dependency after a line
    of 80 `=` and `MSG: pkg/Name`."""
    seen: set[tuple[str, str]] = set()

    def text_of(pkg: str, name: str) -> str:
        out = msg_text(pkg, name)
        for dep in msg_dependencies(pkg, msg_text(pkg, name)):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + "=" * 80 + f"\nMSG: {dep[0]}/{dep[1]}\n" + text_of(*dep)
        return out

    pkg, _, name = ros_type.split("/")
    return text_of(pkg, name)


def lkmrl_typestore():
    """A typestore with the lkmrl_msgs types from the .msg files."""
    store = get_typestore(Stores.ROS2_KILTED)
    types = {}
    for f in sorted(MSG_DIR.glob("*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"lkmrl_msgs/msg/{f.stem}"))
    store.register(types)
    return store


def to_plain(msg):
    """rosbags message -> dict/list/scalars (drops constants and __msgtype__)."""
    if hasattr(msg, "__dataclass_fields__"):
        return {
            k: to_plain(getattr(msg, k))
            for k in msg.__dataclass_fields__
            if k != "__msgtype__" and not k.isupper()  # constants are class fields too
        }
    if hasattr(msg, "tolist"):
        return msg.tolist()
    if isinstance(msg, (list, tuple)):
        return [to_plain(x) for x in msg]
    return msg


def same(a, b) -> bool:
    """Equal, with NaN == NaN and f32 values compared exactly."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        # serde prints the shortest text of the f32; compare as f32.
        fa, fb = struct.unpack("<f", struct.pack("<f", a))[0], struct.unpack("<f", struct.pack("<f", b))[0]
        return fa == fb or (a != a and b != b)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b
    return a == b


def rust_values(decoded: dict) -> dict:
    """Rust's JSON (serde) -> the shape of to_plain(): NaN comes as null."""
    def fix(v):
        if v is None:
            return float("nan")
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list):
            return [fix(x) for x in v]
        return v
    return fix(decoded)


@pytest.fixture(scope="module")
def our_bag(bag_exe: Path, tmp_path_factory) -> Path:
    bag = tmp_path_factory.mktemp("ours") / "synth"
    run(bag_exe, "synth", bag, "--episodes", "4", "--seed", "11")
    return bag


# ---------------------------------------------------------------- our bags in rosbags


def test_our_bag_opens_in_rosbags_reader(bag_exe: Path, our_bag: Path) -> None:
    summary = info(bag_exe, our_bag)
    counts = {t["topic"]: t["count"] for t in summary["topics"]}
    # One message of each topic per step (synth writes the status after it).
    steps = counts["/lkmrl/observation"]
    assert counts == {t: steps for t in TOPICS} and steps >= 4 * 10, counts
    mcap_file = next(our_bag.glob("*.mcap"))
    for path in (our_bag, mcap_file):
        with Reader(path) as reader:
            got = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
            assert got == {t: (TOPICS[t], counts[t]) for t in TOPICS}, path
            # The QoS of metadata.yaml equals the channel's (else rosbags
            # silently yields nothing): count what actually comes out.
            n = sum(1 for _ in reader.messages())
            assert n == summary["message_count"] == sum(counts.values()), path
            for c in reader.connections:
                qos = c.ext.offered_qos_profiles
                assert len(qos) == 1
                assert qos[0].reliability == QosReliability.RELIABLE
                assert qos[0].durability == QosDurability.VOLATILE
                assert qos[0].history == QosHistory.KEEP_LAST and qos[0].depth == 10
                # The definition rosbag2 embeds, built here from the .msg
                # files (ours, and the ROS 2 wheels' std_msgs/builtin_interfaces).
                assert c.msgdef.format == MessageDefinitionFormat.MSG, c.topic
                assert c.msgdef.data == rosbag2_msgdef(c.msgtype), c.topic
            # rosbags' end time is the last log time + 1 ns.
            assert (reader.start_time, reader.duration) == (summary["start_ns"], summary["duration_ns"] + 1)


def test_our_types_deserialize_from_embedded_schemas(bag_exe: Path, our_bag: Path) -> None:
    """AnyReader builds the types from the bag's own ros2msg schemas; every
    message decodes to the values Rust serialized."""
    rust = dump(bag_exe, our_bag, "--decode", "--sorted")
    for path in (our_bag, next(our_bag.glob("*.mcap"))):
        with AnyReader([path]) as reader:
            msgs = [
                (c.topic, t, to_plain(reader.deserialize(raw, c.msgtype)))
                for c, t, raw in reader.messages()
            ]
        assert len(msgs) == len(rust)
        # rosbags orders by log time; ties keep file order like our --sorted.
        for (topic, t, values), r in zip(msgs, rust):
            assert (topic, t) == (r["topic"], r["log_time"])
            assert same(values, rust_values(r["decoded"])), (topic, values, r["decoded"])
    # Spot-check meaning, not just equality.
    obs = [r["decoded"] for r in rust if r["topic"] == "/lkmrl/observation"]
    assert obs[0]["step"] == 0 and obs[0]["car_distance_to_destination"] == 60.0
    status = [r["decoded"] for r in rust if r["topic"] == "/lkmrl/episode_status"]
    assert {s["pedestrian_model"] for s in status} >= {"level0_type1", "level0_type2", "level0_type3"}


def test_rosbags_typestore_from_msg_files_matches_schema(our_bag: Path) -> None:
    """The embedded schema and the .msg files describe the same types:
    deserialize with a typestore built from msgs/msg/*.msg too."""
    store = lkmrl_typestore()
    with Reader(our_bag) as reader:
        for c, _t, raw in reader.messages():
            msg = store.deserialize_cdr(raw, c.msgtype)
            assert msg.header.frame_id == "road"
            assert store.serialize_cdr(msg, c.msgtype) == raw, (c.msgtype, raw.hex())


# ---------------------------------------------------------------- rosbags bags here


def qos_profile(depth: int = 10, reliable: bool = True) -> Qos:
    inf = QosTime(9223372036, 854775807)
    return Qos(
        QosHistory.KEEP_LAST,
        depth,
        QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        QosDurability.VOLATILE,
        inf,
        inf,
        QosLiveliness.AUTOMATIC,
        inf,
        False,
    )


def write_rosbags_bag(path: Path, plugin: StoragePlugin, version: int, compression: CompressionMode | None) -> list[tuple[str, int, bytes]]:
    """A bag with our four types and a std_msgs/String topic, via rosbags."""
    store = lkmrl_typestore()
    Observation = store.types["lkmrl_msgs/msg/Observation"]
    Command = store.types["lkmrl_msgs/msg/ControlCommand"]
    Belief = store.types["lkmrl_msgs/msg/PedestrianBelief"]
    String = store.types["std_msgs/msg/String"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    import numpy as np

    written = []
    writer = Writer(path, version=version, storage_plugin=plugin)
    if compression is not None:
        writer.set_compression(compression, CompressionFormat.ZSTD)
    with writer:
        conns = {
            "/lkmrl/observation": writer.add_connection("/lkmrl/observation", Observation.__msgtype__, typestore=store, offered_qos_profiles=[qos_profile()]),
            "/lkmrl/control_command": writer.add_connection("/lkmrl/control_command", Command.__msgtype__, typestore=store, offered_qos_profiles=[qos_profile(5)]),
            "/lkmrl/pedestrian_belief": writer.add_connection("/lkmrl/pedestrian_belief", Belief.__msgtype__, typestore=store),
            "/chatter": writer.add_connection("/chatter", String.__msgtype__, typestore=store, offered_qos_profiles=[qos_profile(1, reliable=False)]),
        }
        t0 = 1_700_000_000_000_000_000
        for k in range(300):
            t = t0 + k * 50_000_000
            header = Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="road")
            v = [float(k) + i * 0.25 for i in range(12)]
            o = Observation(header, 3, k, *v)
            msgs = [("/lkmrl/observation", t, store.serialize_cdr(o, o.__msgtype__))]
            c = Command(header, 3, k, 1 if k % 3 == 0 else -1, 1.0, 0.0, np.array([0.1, 0.2, 0.7], dtype=np.float32), k // 10, k == 7, "stale belief" if k == 7 else "", 3 if k == 7 else 0, 1, k == 9, 12.5, -1, 1)
            msgs.append(("/lkmrl/control_command", t + 1000, store.serialize_cdr(c, c.__msgtype__)))
            if k % 2 == 0:
                b = Belief(header, 3, k, ["level0_type1", "level1"], np.array([0.25, 0.75], dtype=np.float32), "level1", 0.56, k, False, "")
                msgs.append(("/lkmrl/pedestrian_belief", t + 2000, store.serialize_cdr(b, b.__msgtype__)))
            if k % 10 == 0:
                s = String(data=f"hello {k} ünïcode")
                msgs.append(("/chatter", t + 3000, store.serialize_cdr(s, s.__msgtype__)))
            for topic, ts, raw in msgs:
                writer.write(conns[topic], ts, raw)
                written.append((topic, ts, bytes(raw)))
    return written


@pytest.mark.parametrize(
    "plugin,version,compression",
    [
        (StoragePlugin.MCAP, 9, None),
        (StoragePlugin.MCAP, 9, CompressionMode.STORAGE),
        (StoragePlugin.MCAP, 8, None),
        (StoragePlugin.SQLITE3, 9, None),
        (StoragePlugin.SQLITE3, 8, None),
    ],
    ids=["mcap-v9", "mcap-v9-zstd-chunks", "mcap-v8", "sqlite3-v9", "sqlite3-v8"],
)
def test_rosbags_written_bag_reads_back_identically(bag_exe: Path, tmp_path: Path, plugin, version, compression) -> None:
    bag = tmp_path / "rb"
    written = write_rosbags_bag(bag, plugin, version, compression)
    # What rosbags itself reads back is the reference order (by timestamp).
    with Reader(bag) as reader:
        reference = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    assert sorted(reference, key=lambda x: x[1]) == sorted(written, key=lambda x: x[1])
    storage_files = [p for p in bag.iterdir() if p.suffix in (".mcap", ".db3")]
    assert len(storage_files) == 1
    for path in (bag, storage_files[0]):
        ours = [(m["topic"], m["log_time"], bytes.fromhex(m["data"])) for m in dump(bag_exe, path, "--sorted")]
        assert ours == reference, path
        summary = info(bag_exe, path)
        assert summary["storage_identifier"] == ("mcap" if plugin == StoragePlugin.MCAP else "sqlite3")
        assert {t["topic"]: t["count"] for t in summary["topics"]} == {
            "/lkmrl/observation": 300, "/lkmrl/control_command": 300,
            "/lkmrl/pedestrian_belief": 150, "/chatter": 30,
        }
        assert summary["start_ns"] == written[0][1]
    # QoS as rosbags wrote it.
    topics = {t["topic"]: t for t in info(bag_exe, bag)["topics"]}
    assert topics["/lkmrl/control_command"]["offered_qos_profiles"][0]["depth"] == 5
    assert topics["/chatter"]["offered_qos_profiles"][0]["reliability"] == "best_effort"
    assert topics["/lkmrl/pedestrian_belief"]["offered_qos_profiles"] == []
    # Our decoder agrees with rosbags on the custom types' values.
    decoded = [m for m in dump(bag_exe, bag, "--decode", "--sorted") if m["topic"] == "/lkmrl/control_command"]
    assert decoded[7]["decoded"]["safety_override"] is True
    assert decoded[7]["decoded"]["override_reason"] == "stale belief"
    assert decoded[7]["decoded"]["override_kind"] == 3 and decoded[9]["decoded"]["belief_fallback"] is True
    assert decoded[3]["decoded"]["action_probabilities"] == pytest.approx([0.1, 0.2, 0.7])
    human = run(bag_exe, "info", bag).stdout
    assert "Topic: /chatter | Type: std_msgs/msg/String | Count: 30 | Serialization Format: cdr" in human


@pytest.mark.parametrize("plugin", [StoragePlugin.MCAP, StoragePlugin.SQLITE3], ids=["mcap", "sqlite3"])
@pytest.mark.parametrize("mode", [CompressionMode.FILE, CompressionMode.MESSAGE], ids=["file", "message"])
def test_rosbag2_file_and_message_compression_is_a_clear_error(bag_exe: Path, tmp_path: Path, plugin, mode) -> None:
    bag = tmp_path / "compressed"
    write_rosbags_bag(bag, plugin, 9, mode)
    with Reader(bag) as reader:  # rosbags itself reads it
        assert sum(1 for _ in reader.messages()) == 300 + 300 + 150 + 30
    proc = run(bag_exe, "info", bag, check=False)
    assert proc.returncode == 1
    assert "compression" in proc.stderr and "not supported" in proc.stderr, proc.stderr
    assert "metadata.yaml" in proc.stderr and "Traceback" not in proc.stderr and "panicked" not in proc.stderr


# ---------------------------------------------------------------- DDS: play -> record

def next_domain() -> str:
    """A DDS domain no other test of this session uses (shared counter of
    conftest.py: stale endpoints of a finished test cannot leak into the next)."""
    return str(next_domain_id())


def dds_env(domain: str) -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = domain
    env.setdefault("ROS_DISTRO", "kilted")
    env.setdefault("RUST_LOG", "info,rustdds=error,ros2_client=error")
    return env


def start_recorder(exe: Path, out: Path, env: dict, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [str(exe), "record", "-o", str(out), "--ready-line", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    line = proc.stdout.readline()
    assert line.strip() == "ready", (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc


def per_topic(messages: list[dict]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for m in messages:
        out.setdefault(m["topic"], []).append(m["data"])
    return out


def test_play_then_record_roundtrip_is_unchanged(bag_exe: Path, our_bag: Path, tmp_path: Path) -> None:
    env = dds_env(next_domain())
    recorded = tmp_path / "recorded"
    rec = start_recorder(bag_exe, recorded, env)
    try:
        play = subprocess.run(
            [str(bag_exe), "play", str(our_bag), "--rate", "4", "--wait-for-subscribers", "10"],
            capture_output=True, text=True, env=env, timeout=120,
        )
        assert play.returncode == 0, play.stderr
        time.sleep(1.0)
    finally:
        rec.send_signal(signal.SIGINT)
        out, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err
    original = dump(bag_exe, our_bag, "--sorted")
    again = dump(bag_exe, recorded, "--sorted")
    assert per_topic(again) == per_topic(original)  # same payloads, same order per topic
    assert len(again) == len(original)
    # The recording is a proper rosbag2 bag: rosbags reads all of it.
    with AnyReader([recorded]) as reader:
        assert sum(1 for _ in reader.messages()) == len(original)
    # Timing kept (rate 4): the recorded span is about a quarter of the original.
    span = lambda ms: (ms[-1]["log_time"] - ms[0]["log_time"]) / 1e9  # noqa: E731
    assert 0.15 < span(again) / span(original) < 0.5, (span(again), span(original))


def test_play_options_topics_offset_and_sigkill_recover(bag_exe: Path, our_bag: Path, tmp_path: Path) -> None:
    """--topics/--start-offset select what is played; a recorder killed with
    SIGKILL leaves an unreadable file that `recover` salvages."""
    env = dds_env(next_domain())
    recorded = tmp_path / "killed"
    rec = start_recorder(bag_exe, recorded, env, "--flush-interval", "0.2", "--topics", "observation,control_command")
    try:
        play = subprocess.Popen(
            [str(bag_exe), "play", str(our_bag), "--topics", "observation,control_command",
             "--start-offset", "1.0", "--rate", "2", "--wait-for-subscribers", "10"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )
        time.sleep(4.0)  # part of the bag is played
        rec.kill()
        rec.wait(timeout=10)
        play.wait(timeout=120)
        assert play.returncode == 0, play.stderr.read()
    finally:
        if rec.poll() is None:
            rec.kill()
    assert not (recorded / "metadata.yaml").exists()
    proc = run(bag_exe, "info", recorded, check=False)
    assert proc.returncode == 1 and "recover" in proc.stderr, proc.stderr
    rec_out = run(bag_exe, "recover", recorded).stdout
    assert "recovered" in rec_out
    salvaged = dump(bag_exe, recorded, "--sorted")
    assert salvaged, rec_out
    original = [m for m in dump(bag_exe, our_bag, "--sorted") if m["topic"] in ("/lkmrl/observation", "/lkmrl/control_command")]
    t_first = original[0]["log_time"]
    played = [m for m in original if m["log_time"] >= t_first + 1_000_000_000]
    got, want = per_topic(salvaged), per_topic(played)
    assert set(got) <= set(want)
    for topic, seq in got.items():
        assert seq == want[topic][: len(seq)], topic  # a prefix of what was played
    with Reader(recorded) as reader:
        assert sum(1 for _ in reader.messages()) == len(salvaged)
    assert any(p.name.endswith(".damaged") for p in recorded.iterdir())


def test_play_loop_and_fast_rate(bag_exe: Path, tmp_path: Path) -> None:
    """--loop starts over at the end (until a signal); the recorder's
    --max-messages stops it after two and a half passes."""
    small = tmp_path / "small"
    run(bag_exe, "synth", small, "--episodes", "1", "--seed", "5")
    original = dump(bag_exe, small, "--sorted")
    n = len(original)
    env = dds_env(next_domain())
    recorded = tmp_path / "looped"
    want = 2 * n + n // 2
    rec = start_recorder(bag_exe, recorded, env, "--max-messages", str(want))
    play = subprocess.Popen([str(bag_exe), "play", str(small), "--loop", "--rate", "20", "--wait-for-subscribers", "10"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        rec.wait(timeout=60)
    finally:
        play.send_signal(signal.SIGINT)
        _out, perr = play.communicate(timeout=30)
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, rec.stderr.read()
    assert play.returncode == 0, perr
    got = dump(bag_exe, recorded, "--sorted")
    assert len(got) == want
    base = per_topic(original)
    for topic, seq in per_topic(got).items():
        assert seq == (base[topic] * 3)[: len(seq)], topic
        assert len(seq) > 2 * len(base[topic]) - 5, (topic, len(seq))
