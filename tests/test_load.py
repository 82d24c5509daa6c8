"""Load and slow peers (docs/reliability.md, "Load, slow readers, lossy
links"):

- a 60 s observation flood from the fastest publisher here (a ros2-client
  one, nodes/examples/observation_flood.rs) while an rclpy subscriber of
  the commands and beliefs lags (does not spin): memory stays flat, the
  nodes keep deciding (newest first, the superseded observations counted
  on /diagnostics), and afterwards a fresh episode is answered within 1 s
  and then every step, the lagging subscriber included;
- raw RTPS readers that never acknowledge, or keep asking for samples the
  writers no longer hold, on every topic the nodes publish, during a
  lock-step run: no writer stalls (each goes past twice the 8192 samples
  at which rustdds 0.15.1 stopped), the other subscribers keep receiving,
  the nodes keep commanding;
- a lossy, delayed loopback (5 % of the packets dropped, every one delayed
  20 ms), in lock-step and in real time at once: the episodes complete,
  every missed deadline is counted, nothing stalls.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import time

from conftest import (REPO_ROOT, T_BELIEF, T_CMD, T_OBS, T_STATUS, cargo_executable, make_obs, next_domain_id,
                      report_totals, start_core, wait_ready)
from rtps_raw import RawReader, dds_topic, dds_type

from lkmrl_msgs.msg import ControlCommand, EpisodeStatus, Observation, PedestrianBelief

FLOOD_S = 60.0
# rustdds 0.15.1's reliable send window: a writer stopped there for ever.
OLD_WINDOW = 8192
OUR_NODES = ("/lkmrl/inference", "/lkmrl/policy", "/lkmrl/simulator")


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def status_values(arrays: list, name: str) -> list[tuple[float, dict]]:
    """(receive time, key/values) of every status `name` in timed arrays."""
    return [(t, {kv.key: kv.value for kv in s.values})
            for t, a in arrays for s in a.status if s.name == name]


def test_observation_flood_with_a_lagging_subscriber(node_procs, ros, domain_id, node_models, streams):
    from diagnostic_msgs.msg import DiagnosticArray

    inference, policy = start_core(node_procs, domain_id, node_models)
    ros.subscribe(DiagnosticArray, "/diagnostics", qos=100)
    ros.subscribe(ControlCommand, T_CMD)
    ros.subscribe(PedestrianBelief, T_BELIEF)
    pub = ros.publisher(Observation, T_OBS)
    wait_ready(ros, pub)
    lagging = subprocess.Popen([sys.executable, str(REPO_ROOT / "tests" / "lagging_subscriber.py"),
                                "--domain-id", str(domain_id), "--spin-s", "6"],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    flooder = cargo_executable("lkmrl-nodes", example="observation_flood", release=True)
    try:
        assert lagging.stdout.readline().strip() == "matched"
        wall_offset = time.time() - time.monotonic()
        t0 = time.monotonic()
        flood = subprocess.Popen([str(flooder), "--domain-id", str(domain_id), "--seconds", str(FLOOD_S),
                                  "--episode", "1", "--subscribers", "2"], stdout=subprocess.PIPE, text=True)
        memory = []  # (s since start, inference MB, policy MB)
        while flood.poll() is None:
            memory.append((time.monotonic() - t0, rss_mb(inference.proc.pid), rss_mb(policy.proc.pid)))
            time.sleep(1.0)
            assert time.monotonic() - t0 < FLOOD_S + 40, "the flood did not end"
        t_end = time.monotonic()
        held = json.loads(flood.stdout.read())
        assert flood.returncode == 0
        # The lagging subscriber starts spinning; a fresh episode at 20 Hz.
        lagging.stdin.write("go\n")
        lagging.stdin.flush()
        fresh = [s["values"] for s in streams if s["model"] == "level0_type1"][:60]
        sent = []
        for k, v in enumerate(fresh):
            sent.append(time.monotonic())
            pub.publish(make_obs(2, k, v))
            time.sleep(max(0.0, sent[0] + 0.05 * (k + 1) - time.monotonic()))
        steps = set(range(len(fresh)))
        ros.wait_for(lambda: {c.step for _, c in ros.received[T_CMD] if c.episode_id == 2} >= steps
                     and {b.step for _, b in ros.received[T_BELIEF] if b.episode_id == 2} >= steps, 5,
                     "a command and a belief for every step of the fresh episode")
        lag = json.loads(lagging.stdout.readline())
    finally:
        lagging.kill()
    cmds = ros.timed(T_CMD)
    first = min(t for t, c in cmds if c.episode_id == 2 and c.step == 0) - sent[0]
    during = [c for t, c in cmds if c.episode_id == 1 and t0 <= t <= t_end]
    staleness_ms = sorted((t + wall_offset - (c.header.stamp.sec + c.header.stamp.nanosec * 1e-9)) * 1e3
                          for t, c in cmds if c.episode_id == 1 and t0 <= t <= t_end)
    # /diagnostics of the flood's periods (a report every second).
    diags = ros.timed("/diagnostics")
    in_flood = lambda rows: [v for t, v in rows if t0 + 2 <= t <= t_end]  # noqa: E731
    decided = [int(v["decisions"]) for v in in_flood(status_values(diags, "lkmrl_policy: deadlines"))]
    updated = [int(v["observations"]) for v in in_flood(status_values(diags, "lkmrl_inference: belief"))]
    last = {node: status_values(diags, f"lkmrl_{node}: load")[-1][1] for node in ("policy", "inference")}
    # Memory: flat once warm (the issue saw growth over the first 20 s).
    warm = [m for m in memory if m[0] >= 20]
    growth = [max(m[i] for m in warm) - warm[0][i] for i in (1, 2)]
    peak = [max(m[i] for m in memory) for i in (1, 2)]
    series = ", ".join(f"{t:.0f} s {a:.1f}/{b:.1f}" for t, a, b in memory[::10])
    totals = (f"flood {held['seconds']:.0f} s at {held['rate']:.0f} obs/s (per second min {min(held['per_second'])}, "
              f"max {max(held['per_second'])}), unpublished {held['unpublished']}; policy {statistics.median(decided):.0f} "
              f"decisions/s (min {min(decided)}), inference {statistics.median(updated):.0f} updates/s "
              f"(min {min(updated)}); superseded policy {last['policy']['superseded_observations_total']}, "
              f"inference {last['inference']['superseded_observations_total']}; command staleness p50 "
              f"{staleness_ms[len(staleness_ms) // 2]:.1f} ms p99 {staleness_ms[int(len(staleness_ms) * 0.99)]:.1f} ms "
              f"({len(staleness_ms)} heard); RSS start {memory[0][1]:.0f}/{memory[0][2]:.0f} MB, peak "
              f"{peak[0]:.0f}/{peak[1]:.0f} MB, growth after 20 s {growth[0]:.1f}/{growth[1]:.1f} MB "
              f"(inference/policy; every 10 s: {series}); fresh episode: first command after {first * 1e3:.0f} ms, "
              f"{len(steps)} steps answered")
    report_totals("load_flood", totals)
    assert held["unpublished"] == 0 and min(held["per_second"]) > 0, held
    # Never a stall: every second of the flood both nodes answered.
    assert decided and min(decided) > 0 and min(updated) > 0, (decided, updated)
    assert during, "no command heard during the flood"
    # Newest first engaged: observations were superseded, and counted.
    for node in ("policy", "inference"):
        assert int(last[node]["superseded_observations_total"]) > 0, last
    assert last["policy"]["unpublished_commands_total"] == "0", last
    assert last["inference"]["unpublished_beliefs_total"] == "0", last
    assert max(growth) < 16.0 and max(peak) < 256.0, memory
    assert first < 1.0, first
    assert {s for e, s in lag["commands"] if e == 2} == steps, "the lagging subscriber missed fresh commands"
    assert {s for e, s in lag["beliefs"] if e == 2} == steps, "the lagging subscriber missed fresh beliefs"
    for node in (inference, policy):
        assert "publish failed" not in node.log(), node.log()[-2000:]
        assert node.alive()


def published_topics(ros) -> set[tuple[str, str]]:
    """(topic, type) of everything our nodes publish, from the ROS graph."""
    out = set()
    for name, ns in ros.node.get_node_names_and_namespaces():
        if f"{ns.rstrip('/')}/{name}" in OUR_NODES:
            for topic, types in ros.node.get_publisher_names_and_types_by_node(name, ns):
                out |= {(topic, t) for t in types}
    return out


def test_readers_that_never_acknowledge_stall_no_writer(node_procs, ros, domain_id, node_models, tmp_path):
    topics = [(T_OBS, "lkmrl_msgs/msg/Observation"), (T_BELIEF, "lkmrl_msgs/msg/PedestrianBelief"),
              (T_CMD, "lkmrl_msgs/msg/ControlCommand"), (T_STATUS, "lkmrl_msgs/msg/EpisodeStatus"),
              ("/lkmrl/scene", "lkmrl_msgs/msg/Scene"),
              ("/lkmrl/pedestrian_beliefs", "lkmrl_msgs/msg/PedestrianBeliefArray"),
              ("/lkmrl/markers", "visualization_msgs/msg/MarkerArray"),
              ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"), ("/rosout", "rcl_interfaces/msg/Log"),
              ("/lkmrl/inference/transition_event", "lifecycle_msgs/msg/TransitionEvent"),
              ("/lkmrl/policy/transition_event", "lifecycle_msgs/msg/TransitionEvent"),
              ("/parameter_events", "rcl_interfaces/msg/ParameterEvent")]
    wire = [(dds_topic(t), dds_type(ty)) for t, ty in topics]
    silent, nack = RawReader(domain_id, wire, "silent"), RawReader(domain_id, wire, "nack")
    try:
        for t, ty in ((T_OBS, Observation), (T_BELIEF, PedestrianBelief), (T_CMD, ControlCommand),
                      (T_STATUS, EpisodeStatus)):
            ros.subscribe(ty, t)
        inference, policy = start_core(node_procs, domain_id, node_models)
        for topic in (T_CMD, T_BELIEF):
            ros.wait_for(lambda t=topic: ros.node.count_publishers(t) >= 1, 20, f"a publisher on {topic}")
        summary = tmp_path / "summary.json"
        # Observation readers: inference, policy, the echo and both raw readers.
        sim = node_procs("lkmrl-simulator", domain_id, "-p", "episodes:=0", "-p", "wait_for_subscribers:=5",
                         "-p", "status_period_steps:=5", "--summary-json", str(summary), models=node_models)
        target = 2 * OLD_WINDOW
        writers = [dds_topic(t) for t in (T_OBS, T_BELIEF, T_CMD)]
        t0 = time.monotonic()
        heard = []  # (s, commands the echo heard so far)
        def newest() -> dict[str, int]:
            return {w: max(silent.snapshot()[w].last_sn.values(), default=0) for w in writers}

        while min(newest().values()) <= target:
            assert time.monotonic() - t0 < 90, f"a writer stalled: newest sequence numbers {newest()}"
            heard.append((time.monotonic() - t0, len(ros.received[T_CMD])))
            time.sleep(0.5)
        wall = time.monotonic() - t0
        graph = published_topics(ros)
        sim.proc.send_signal(signal.SIGINT)
        assert sim.wait(timeout=30) == 0, sim.log()[-3000:]
        s = json.loads(summary.read_text())
        quiet, asking = silent.snapshot(), nack.snapshot()
    finally:
        silent.close()
        nack.close()
    missing = graph - set(topics)
    assert not missing, f"topics our nodes publish that the raw readers do not cover: {missing}"
    lines = []
    for (t, _), (w, _) in zip(topics, wire):
        q, k = quiet[w], asking[w]
        lines.append(f"{t}: sn {max(q.last_sn.values(), default=0)}, {q.heartbeats} heartbeats, "
                     f"{k.acknacks_sent} nacks")
        if (t, dict(topics)[t]) in graph:
            # Matched: the writer sends them heartbeats (and DATA when it
            # publishes after they joined).
            assert q.heartbeats > 0 and k.heartbeats > 0, f"a raw reader never heard {t}"
        assert q.acknacks_sent == 0
    assert all(asking[dds_topic(t)].acknacks_sent > 0 for t in (T_OBS, T_BELIEF, T_CMD))
    # The echo kept hearing commands: in every second of the run's second half.
    half = [n for t, n in heard if t >= wall / 2]
    per_second = [b - a for a, b in zip(half, half[2:])]
    steps, missed = s["steps"], s["total"]["missed_deadlines"]
    report_totals("load_raw_readers", f"raw readers (silent + nack) on {len(topics)} topics: {steps} lock-step steps "
                  f"in {wall:.0f} s, every writer past SN {target}; missed deadlines {missed}; the echo heard "
                  f"commands every second (min {min(per_second)} per second); " + "; ".join(lines))
    assert min(per_second) > 0, heard
    # The nodes kept commanding: lock-step ran on, nearly every step answered in time.
    assert steps > target and missed <= steps // 200, (steps, missed)
    assert inference.alive() and policy.alive()


def lossy_run(mode: str, models, tmp_path) -> tuple[subprocess.Popen, object]:
    out = tmp_path / f"lossy-{mode}.json"
    log_dir = tmp_path / mode
    log_dir.mkdir()
    cmd = ["unshare", "-n", sys.executable, str(REPO_ROOT / "tests" / "lossy_run.py"), "--mode", mode,
           "--episodes", "2", "--models", str(models), "--domain-id", str(next_domain_id()),
           "--log-dir", str(log_dir), "--out", str(out)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True), out


def test_lossy_delayed_loopback_lockstep_and_realtime(node_models, tmp_path):
    """Each run in a network namespace of its own, both at once."""
    runs = {mode: lossy_run(mode, node_models, tmp_path) for mode in ("lockstep", "realtime")}
    results = {}
    try:
        for mode, (proc, out) in runs.items():
            output, _ = proc.communicate(timeout=180)
            assert proc.returncode == 0 and out.exists(), output[-3000:]
            results[mode] = json.loads(out.read_text())
    finally:
        for proc, _ in runs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    lines = []
    for mode, r in results.items():
        s = r["summary"]
        assert r["rc"] == 0 and s, r["policy_log_tail"]
        t = s["total"]
        # Episodes complete, none cut short; no stall.
        assert t["episodes"] == 2 and t["interrupted"] == 0, t
        assert r["max_observation_gap_s"] < 2.0, r["max_observation_gap_s"]
        # Every deadline the echo saw missed (the applied action is not the
        # commanded one) is counted; and no more than could hide: a miss
        # looks on time when what was applied instead (lock-step: BRAKE;
        # real time: an earlier command, held) is the commanded action.
        steps = r["steps"]
        seen = sum(1 for _, _, want, got in steps if want is not None and got != want)
        if mode == "lockstep":
            hidden = sum(1 for _, _, want, got in steps if want in (None, ControlCommand.BRAKE))
        else:
            earlier = {(e, k): want for e, k, want, _ in steps}
            hidden = sum(1 for e, k, want, got in steps
                         if want is None or (got == want and want in {earlier.get((e, k - d)) for d in (1, 2, 3)}))
        reported = t["missed_deadlines"]
        lines.append(f"{mode}: {s['steps']} steps, {s['steps_per_second']:.1f} steps/s, {r['dropped']} of "
                     f"{r['packets']} packets dropped, missed deadlines {reported} ({seen} seen by the echo), "
                     f"late commands {t['late_commands']}, fallback beliefs {t['belief_fallback_steps']}, "
                     f"largest observation gap {r['max_observation_gap_s'] * 1e3:.0f} ms")
        assert seen <= reported <= seen + hidden + t["episodes"], (mode, seen, reported, hidden)
        assert 0.02 < r["dropped"] / r["packets"] < 0.09, r
    report_totals("load_lossy", "lossy loopback (5 % loss, 20 ms delay): " + "; ".join(lines))
    assert results["realtime"]["summary"]["steps_per_second"] > 18.0
