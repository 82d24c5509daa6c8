"""Bags of the running node suite (release binaries of nodes/, lock-step).

- `lkmrl-bag record` records the four topics while the simulator, the
  inference node and the policy node run 4 episodes; the bag opens in
  rosbags and holds every step;
- `lkmrl-bag eval` on that bag produces the report; with the recorded belief
  and the same (seeded test) models and greedy selection it reproduces every
  recorded command exactly, and its own belief filter matches the recorded
  belief;
- every message the nodes published re-serializes to the recorded bytes with
  a rosbags typestore built from msgs/msg/*.msg;
- the recorded bag round-trips through `play` -> `record` unchanged;
- `lkmrl-bag render` draws an episode of it, one GIF frame per scene.

Loopback-only participants, a DDS domain per test (see conftest.py); the
README's test command also runs this inside a loopback-only network namespace.
"""

from __future__ import annotations

import json
import signal
from collections import Counter
import subprocess
import time
from pathlib import Path

import pytest
from conftest import NodeProcess, next_domain_id

from PIL import Image
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader

from test_bags import (  # noqa: F401
    TOPICS, bag_exe, dds_env, dump, info, lkmrl_typestore, per_topic, run, start_recorder,
)

EPISODES = 4


@pytest.fixture(scope="module")
def suite_bag(bag_exe: Path, node_models: Path, tmp_path_factory) -> tuple[Path, Path]:
    out = tmp_path_factory.mktemp("suite")
    bag = out / "suite"
    domain = next_domain_id()
    rec = start_recorder(bag_exe, bag, dds_env(str(domain)))
    procs = []
    try:
        procs.append(NodeProcess("lkmrl-inference", domain, out, models=node_models))
        procs.append(NodeProcess("lkmrl-policy", domain, out, "-p", "action_selection:=greedy", models=node_models))
        sim = NodeProcess(
            "lkmrl-simulator", domain, out,
            "-p", f"episodes:={EPISODES}", "-p", "wait_for_subscribers:=3",
            "--summary-json", str(out / "summary.json"),
            models=node_models,
        )
        procs.append(sim)
        assert sim.wait(timeout=120) == 0, sim.log()[-3000:]
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGINT)
        _out, err = rec.communicate(timeout=30)
        for p in procs:
            p.stop()
    assert rec.returncode == 0, err
    return bag, out


def test_node_suite_recording_is_complete(bag_exe: Path, suite_bag) -> None:
    bag, out = suite_bag
    summary = info(bag_exe, bag)
    counts = {t["topic"]: t["count"] for t in summary["topics"]}
    assert counts["/lkmrl/observation"] == counts["/lkmrl/control_command"] == counts["/lkmrl/pedestrian_belief"] > EPISODES * 10
    msgs = dump(bag_exe, bag, "--decode", "--sorted")
    status = [m["decoded"] for m in msgs if m["topic"] == "/lkmrl/episode_status"]
    finished = {s["episode_id"] for s in status if s["outcome"] != 0}
    assert finished == set(range(EPISODES))
    with AnyReader([bag]) as reader:
        assert sum(1 for _ in reader.messages()) == summary["message_count"]
    # Every step the simulator ran is in the bag.
    sim_summary = json.loads((out / "summary.json").read_text())
    assert sim_summary["total"]["episodes"] == EPISODES
    observed = Counter(m["decoded"]["episode_id"] for m in msgs if m["topic"] == "/lkmrl/observation")
    assert {e["episode_id"]: e["steps"] for e in sim_summary["episodes"]} == dict(observed)


def test_node_suite_messages_reserialize_to_the_recorded_bytes(suite_bag) -> None:
    """What the running nodes published (beliefs with skip notes, shield
    overrides, ...) re-serializes byte for byte with a typestore built from
    msgs/msg/*.msg: the Rust CDR is rosbags' CDR."""
    bag, _ = suite_bag
    store = lkmrl_typestore()
    seen = Counter()
    with Reader(bag) as reader:
        for c, _t, raw in reader.messages():
            msg = store.deserialize_cdr(raw, c.msgtype)
            assert store.serialize_cdr(msg, c.msgtype) == raw, (c.msgtype, raw.hex())
            seen[c.msgtype] += 1
    # The simulator publishes its scene every step and the inference node the
    # per-track beliefs beside the single-pedestrian topics; all are recorded.
    suite_types = set(TOPICS.values()) | {"lkmrl_msgs/msg/Scene", "lkmrl_msgs/msg/PedestrianBeliefArray"}
    assert set(seen) == suite_types and min(seen.values()) >= EPISODES, seen


def test_eval_on_node_suite_bag_reproduces_the_policy(bag_exe: Path, node_models: Path, suite_bag, tmp_path: Path) -> None:
    bag, _ = suite_bag
    # The replay runs the policy node's core with the node's parameters.
    models = ["--policy", node_models / "level1_car", "--pedestrian-model", node_models / "level1_pedestrian",
              "--cola-buffer", node_models / "cola_buffer.safetensors", "-p", "action_selection:=greedy"]
    report_dir = tmp_path / "eval"
    proc = run(bag_exe, "eval", bag, *models, "--belief-source", "recorded", "-o", report_dir)
    assert "agreement with recorded commands: 100.0 %" in proc.stdout, proc.stdout
    report = json.loads((report_dir / "summary.json").read_text())
    assert len(report["episodes"]) == EPISODES
    for e in report["episodes"]:
        assert e["agreement"] == 1.0 and e["mean_probability_tv"] < 1e-5, e
        assert e["cola_updates"] == e["recorded_cola_updates"], e
        assert e["safety_overrides"] == e["safety_overrides_recorded"], e
        # Our filter on the recorded observations = the inference node.
        assert e["belief_accuracy"] == pytest.approx(e["recorded_belief_accuracy"]), e
        # The replay's minimum is over the observed states (steps 0..n-1),
        # the simulator's also covers the state after the last step: 0 after
        # a collision, far past the crossing after an arrival.
        assert e["recorded_min_distance_m"] <= e["min_clearance_m"] + 1e-3, e
        if e["outcome"] == "collision":
            assert e["recorded_min_distance_m"] == 0.0 < e["min_clearance_m"], e
        elif e["outcome"] == "arrived":
            assert e["min_clearance_m"] == pytest.approx(e["recorded_min_distance_m"], abs=1e-3), e
    md = (report_dir / "report.md").read_text()
    assert "| episode | steps | outcome | true model |" in md
    pngs = sorted(p.name for p in report_dir.glob("*.png"))
    assert "agreement.png" in pngs and len(pngs) == 2 * EPISODES + 1
    for p in report_dir.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    # The default mode (this run's own belief) works too.
    run(bag_exe, "eval", bag, *models, "-o", tmp_path / "eval2")
    assert (tmp_path / "eval2" / "report.md").exists()


def test_node_suite_bag_roundtrips_through_play_and_record(bag_exe: Path, suite_bag, tmp_path: Path) -> None:
    bag, _ = suite_bag
    env = dds_env(str(next_domain_id()))
    again = tmp_path / "again"
    rec = start_recorder(bag_exe, again, env)
    try:
        play = subprocess.run([str(bag_exe), "play", str(bag), "--wait-for-subscribers", "10"],
                              capture_output=True, text=True, env=env, timeout=120)
        assert play.returncode == 0, play.stderr
        time.sleep(1.0)
    finally:
        rec.send_signal(signal.SIGINT)
        _out, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err
    original, replayed = dump(bag_exe, bag, "--sorted"), dump(bag_exe, again, "--sorted")
    # On a loss, say which topic lost what (by counts) and what the player
    # and the recorder logged (play warns about unacknowledged topics).
    counts = lambda ms: Counter(m["topic"] for m in ms)  # noqa: E731
    lost = counts(original) - counts(replayed)
    assert len(replayed) == len(original), f"lost {dict(lost)}; play: {play.stderr[-2000:]}; record: {err[-2000:]}"
    assert per_topic(replayed) == per_topic(original)
    # Per topic the order is DDS's guarantee (above); messages of different
    # topics within one step may swap places, as in any recording.
    obs = lambda ms: [m["data"] for m in ms if m["topic"] == "/lkmrl/observation"]  # noqa: E731
    assert obs(replayed) == obs(original)


def test_node_suite_bag_renders_one_frame_per_scene(bag_exe: Path, suite_bag, tmp_path: Path) -> None:
    """`lkmrl-bag render` draws an episode of the node suite's bag from its
    scenes: one GIF frame per recorded scene of that episode, of the asked
    size (the frames themselves are described in docs/visualization.md)."""
    bag, _ = suite_bag
    scenes = Counter(m["decoded"]["episode_id"] for m in dump(bag_exe, bag, "--decode", "--topics", "scene"))
    assert set(scenes) == set(range(EPISODES))
    out = tmp_path / "episode1.gif"
    proc = run(bag_exe, "render", bag, "--out", out, "--episode", "1", "--size", "480x200")
    assert f"episode 1 ({scenes[1]} frames, from /lkmrl/scene;" in proc.stdout, proc.stdout
    with Image.open(out) as im:
        assert (im.format, im.size, im.n_frames) == ("GIF", (480, 200), scenes[1])
