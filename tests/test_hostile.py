"""Hostile input over DDS: each node gets at least 1000 generated hostile
messages on the topics it subscribes to, half as typed rclpy messages, half
as raw CDR bytes (rclpy's `publish(bytes)`), in bursts. After every burst
the node must answer a reference message exactly as it answered it before
any hostile input, and at the end it must still be running.

- typed: NaN / inf / huge values, megabyte strings, beliefs with 10^5
  hypotheses and with mismatched lengths, bad probabilities, unknown action
  codes, duplicate / out-of-order / far-future steps, mixed episode ids;
- raw CDR, mutated from real serialized messages: truncations, flipped
  bits, every kind of aligned 4-byte field set to a huge (sequence or
  string) length, another type's bytes, empty, short and random payloads,
  a foreign encapsulation header, trailing bytes.

Totals are printed per node (`pytest -s`); docs/reliability.md has them.
"""

from __future__ import annotations

import json
import math
import random
import signal
import struct
import time

import pytest
from conftest import RUST_SIDE_MATCH_S, T_BELIEF, T_CMD, T_OBS, make_obs, report_totals

from lkmrl_msgs.msg import ControlCommand, EpisodeStatus, Observation, PedestrianBelief

BURSTS = 24
BIG_BURSTS = (0, BURSTS // 2)  # the bursts with megabyte messages
TYPED_PER_BURST = 25
RAW_PER_BURST = 25  # 24 × 50 = 1200 hostile messages per node
DEEP = ("-p", "qos_depth:=2000")  # every hostile message is delivered, none dropped
QOS = 2000
HYPS = ["level0_type1", "level0_type2", "level0_type3", "level1"]

# Episode ids of hostile messages: never REF_EPISODE, nor within two
# flipped bits or one overwritten field of it.
HOSTILE_EPISODES = [0, 1, 2, 3, 41, 2**31, 2**32 - 1]
REF_EPISODE = 777_777
REF_STEPS = 6
# Hostile commands for the simulator carry ids no running episode reaches.
FOREIGN_EPISODE = 0xDEAD_0000
BAD_FLOATS = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e30, -1e30, 1e-45, -0.0]
HUGE_LENGTHS = [0xFFFF_FFFF, 0x7FFF_FFFF, 0x1000_0000, 0x00FF_FFFF]


def serialize(msg) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


# ----------------------------------------------------------------- raw CDR


def raw_mutants(rng: random.Random, templates: list[bytes], foreign: list[bytes], n: int) -> list[bytes]:
    """`n` payloads mutated from real serialized messages (round robin over
    the kinds of damage)."""
    out = []
    for i in range(n):
        t = bytearray(rng.choice(templates))
        kind = i % 8
        if kind == 0:  # truncated anywhere, header included
            out.append(bytes(t[: rng.randrange(0, len(t))]))
        elif kind == 1:  # one or two flipped bits past the header
            for _ in range(rng.randint(1, 2)):
                j = rng.randrange(4, len(t))
                t[j] ^= 1 << rng.randrange(8)
            out.append(bytes(t))
        elif kind == 2:  # a huge length at an aligned field (strings, sequences)
            j = rng.randrange(4, len(t) - 3, 4)
            struct.pack_into("<I", t, j, rng.choice(HUGE_LENGTHS))
            out.append(bytes(t))
        elif kind == 3:  # another type's bytes
            out.append(rng.choice(foreign))
        elif kind == 4:  # empty or shorter than any message
            out.append(bytes(rng.randrange(0, 12)))
        elif kind == 5:  # random bytes behind a valid header
            out.append(b"\x00\x01\x00\x00" + rng.randbytes(rng.randrange(0, 2048)))
        elif kind == 6:  # another encapsulation (big endian, XCDR2, junk)
            t[0:2] = rng.choice([b"\x00\x00", b"\x00\x06", b"\x00\x07", b"\xff\xff"])
            out.append(bytes(t))
        else:  # trailing bytes after a whole message
            out.append(bytes(t) + rng.randbytes(rng.randrange(1, 64)))
    return out


# ------------------------------------------------------------ typed hostile


def hostile_values(rng: random.Random, base: list[float]) -> list[float]:
    v = list(base)
    for k in rng.sample(range(12), rng.randint(0, 4)):
        v[k] = rng.choice(BAD_FLOATS)
    return v


class StepPicker:
    """Steps per episode id: duplicates, older, far-future and next steps."""

    def __init__(self, rng: random.Random, episodes: list[int]):
        self.rng, self.episodes, self.last, self.i = rng, episodes, {}, 0

    def __call__(self) -> tuple[int, int]:
        e = self.rng.choice(self.episodes)
        s = self.last.get(e, 0)
        kind = self.i % 5
        self.i += 1
        step = [s, max(0, s - self.rng.randint(1, 5)), self.rng.choice([2**31, 2**32 - 1, s + 10**6]), s + 1, 0][kind]
        self.last[e] = max(s, step) if step < 2**31 else s
        return e, step


def typed_observations(rng: random.Random, n: int, base: list[list[float]], pick: StepPicker,
                       big: bool = False) -> list:
    """`big`: one of them carries a 1 MB string (such samples take seconds
    through DDS fragmentation, so only a few bursts have one)."""
    msgs = []
    for i in range(n):
        e, s = pick()
        m = make_obs(e, s, hostile_values(rng, rng.choice(base)))
        if i == 7:
            m.header.frame_id = "x" * (1_000_000 if big else 10_000)
        msgs.append(m)
    return msgs


def typed_beliefs(rng: random.Random, n: int, pick: StepPicker, big: bool = False) -> list:
    """`big`: the first one has 10^5 hypotheses, another megabyte strings."""
    msgs = []
    for i in range(n):
        e, s = pick()
        b = PedestrianBelief(episode_id=e, step=s, hypotheses=list(HYPS), probabilities=[0.25] * 4,
                             most_likely="level0_type1")
        kind = i % 8
        if kind == 0 and i == 0 and big:  # 10^5 hypotheses
            b.hypotheses = [f"h{k}" for k in range(100_000)]
            b.probabilities = [1e-5] * 100_000
        elif kind == 0:  # more hypotheses than the node has
            b.hypotheses = [f"h{k}" for k in range(64)]
            b.probabilities = [1 / 64] * 64
        elif kind == 1:  # lengths disagree
            b.probabilities = [0.5] * rng.choice([0, 1, 3, 5, 64])
        elif kind == 2:  # bad probabilities
            b.probabilities = [rng.choice([math.nan, math.inf, -1.0, 3.4e38, 0.25]) for _ in range(4)]
        elif kind == 3:
            b.probabilities = [0.0] * 4
        elif kind == 4:  # names the node does not know, or repeated
            b.hypotheses = rng.choice([["a", "b", "c", "d"], ["level0_type1"] * 4, HYPS[::-1][:3] + ["x"]])
        elif kind == 5:
            b.hypotheses, b.probabilities = [], []
        elif kind == 6:
            b.most_likely = "y" * (1_000_000 if big and i == 6 else 10_000)
            b.note = "z" * 10_000
        else:  # a well-formed belief for a hostile episode/step
            b.probabilities = [0.7, 0.1, 0.1, 0.1]
        msgs.append(b)
    return msgs


def typed_commands(rng: random.Random, n: int, episode: int, step: int, big: bool = False) -> tuple[list, dict]:
    """Hostile commands while the simulator waits for (episode, step): none
    is the valid command it waits for. Returns them and what the simulator
    must count (late, early, other-episode, unknown action code)."""
    msgs, want = [], {"late": 0, "early": 0, "other": 0, "unknown": 0}
    for i in range(n):
        kind = i % 6
        c = ControlCommand(episode_id=episode, step=step, action=ControlCommand.ACCELERATE)
        if kind == 0 and step > 0:
            c.step = rng.randrange(0, step)
        elif kind in (0, 1):
            c.step = step + rng.choice([1, 2, 10**6, 2**32 - 1 - step])
        elif kind == 2:
            c.episode_id = rng.choice([episode + 1, episode + 1000, 2**32 - 1, FOREIGN_EPISODE])
        elif kind == 3:  # an unknown action code for another step
            c.step = step + 1
            c.action = rng.choice([v for v in range(-128, 128) if v not in (-1, 0, 1)])
        elif kind == 4:
            c.episode_id = FOREIGN_EPISODE + i
            c.throttle, c.brake = math.nan, math.inf
            c.action_probabilities = [math.nan, -1.0, 3.4e38]
            c.decision_latency_us = math.inf
        else:
            c.episode_id = FOREIGN_EPISODE + i
            c.override_reason = "r" * (1_000_000 if big and i == 5 else 10_000)
            c.cola_updates = 2**32 - 1
        if c.episode_id != episode:
            want["other"] += 1
        elif c.step < step:
            want["late"] += 1
        else:
            want["early"] += 1
        if c.episode_id == episode and c.action not in (-1, 0, 1):
            want["unknown"] += 1
        msgs.append(c)
    return msgs, want


# ------------------------------------------------------------------ helpers


def reference_obs(streams) -> list:
    vals = [s["values"] for s in streams if s["model"] == "level0_type1"][:REF_STEPS]
    return [make_obs(REF_EPISODE, i, v) for i, v in enumerate(vals)]


def base_values(streams) -> list[list[float]]:
    return [s["values"] for s in streams[::17]]


def obs_templates(rng, streams) -> list[bytes]:
    pick = StepPicker(rng, HOSTILE_EPISODES)
    return [serialize(make_obs(*pick(), v)) for v in base_values(streams)[:12]]


def report(node: str, typed: int, raw: int, checks: int) -> None:
    report_totals(f"hostile_{node.split()[0]}", f"hostile corpus, {node}: {typed + raw} cases ({typed} typed via rclpy, {raw} raw CDR), "
          f"{checks} reference answers checked, crashes: 0")


def assert_alive(proc) -> None:
    assert proc.alive(), f"{proc.name} died:\n{proc.log()[-3000:]}"
    assert "panicked" not in proc.log(), proc.log()[-3000:]


def command_key(c) -> tuple:
    return (c.step, c.action, tuple(c.action_probabilities), c.cola_updates, c.override_kind, c.proposed_action,
            c.belief_fallback, c.safety_override)


def belief_key(b) -> tuple:
    return (b.step, tuple(b.hypotheses), tuple(b.probabilities), b.most_likely, b.updates, b.note)


# -------------------------------------------------------------------- tests


def test_inference_node_survives_hostile_observations(node_procs, ros, domain_id, node_models, streams):
    rng = random.Random(1201)
    inference = node_procs("lkmrl-inference", domain_id, *DEEP, models=node_models)
    beliefs = ros.subscribe(PedestrianBelief, T_BELIEF, qos=QOS)
    pub = ros.publisher(Observation, T_OBS, qos=QOS)
    ros.wait_matched(pub, 1, 20)
    ros.wait_for(lambda: ros.node.count_publishers(T_BELIEF) >= 1, 20, "the belief publisher")
    time.sleep(RUST_SIDE_MATCH_S)
    ref = reference_obs(streams)
    templates = obs_templates(rng, streams)
    foreign = [serialize(b) for b in typed_beliefs(rng, 8, StepPicker(rng, HOSTILE_EPISODES))[1:]]
    foreign += [serialize(ControlCommand(episode_id=e)) for e in HOSTILE_EPISODES]
    pick = StepPicker(rng, HOSTILE_EPISODES)

    def answer_reference(k: int) -> list:
        # Step by step (each observation once the previous one is answered:
        # a burst would be answered by its newest observation only).
        for i, m in enumerate(ref):
            pub.publish(m)
            want = REF_STEPS * k + i + 1
            ros.wait_for(lambda: sum(1 for _, b in beliefs if b.episode_id == REF_EPISODE) >= want, 30,
                         f"reference belief {i} after burst {k}")
        want = REF_STEPS * (k + 1)
        got = [b for _, b in list(beliefs) if b.episode_id == REF_EPISODE]
        assert len(got) == want, f"{len(got)} reference beliefs, expected {want}"
        return [belief_key(b) for b in got[-REF_STEPS:]]

    expected = answer_reference(0)
    assert [k[0] for k in expected] == list(range(REF_STEPS))
    typed = raw = 0
    for burst in range(BURSTS):
        for m in typed_observations(rng, TYPED_PER_BURST, base_values(streams), pick, burst in BIG_BURSTS):
            pub.publish(m)
        for b in raw_mutants(rng, templates, foreign, RAW_PER_BURST):
            pub.publish(b)
        typed += TYPED_PER_BURST
        raw += RAW_PER_BURST
        assert answer_reference(burst + 1) == expected, f"a different answer after burst {burst}"
        assert_alive(inference)
    report("lkmrl-inference (observation)", typed, raw, BURSTS + 1)


def test_policy_node_survives_hostile_observations_and_beliefs(node_procs, ros, domain_id, node_models, streams):
    rng = random.Random(1202)
    policy = node_procs("lkmrl-policy", domain_id, *DEEP, "-p", "belief_wait_ms:=50", "-p",
                        "belief_timeout_ms:=5000", models=node_models)
    commands = ros.subscribe(ControlCommand, T_CMD, qos=QOS)
    obs_pub = ros.publisher(Observation, T_OBS, qos=QOS)
    belief_pub = ros.publisher(PedestrianBelief, T_BELIEF, qos=QOS)
    ros.wait_matched(obs_pub, 1, 20)
    ros.wait_matched(belief_pub, 1, 20)
    ros.wait_for(lambda: ros.node.count_publishers(T_CMD) >= 1, 20, "the command publisher")
    time.sleep(RUST_SIDE_MATCH_S)
    ref = reference_obs(streams)
    ref_beliefs = [PedestrianBelief(episode_id=REF_EPISODE, step=i, hypotheses=list(HYPS),
                                    probabilities=[0.1 + 0.1 * (i % 3), 0.2, 0.3, 0.4 - 0.1 * (i % 3)],
                                    most_likely="level0_type3") for i in range(REF_STEPS)]
    obs_t = obs_templates(rng, streams)
    belief_t = [serialize(b) for b in typed_beliefs(rng, 16, StepPicker(rng, HOSTILE_EPISODES)) if len(b.hypotheses) < 10]
    pick = StepPicker(rng, HOSTILE_EPISODES)

    def answer_reference(k: int) -> list:
        # Step by step (the belief of a step, its observation, its command),
        # so each decision has exactly its own belief.
        for i, (b, o) in enumerate(zip(ref_beliefs, ref)):
            belief_pub.publish(b)
            time.sleep(0.003)
            obs_pub.publish(o)
            want = REF_STEPS * k + i + 1
            ros.wait_for(lambda: sum(1 for _, c in commands if c.episode_id == REF_EPISODE) >= want, 30,
                         f"reference command {i} after burst {k}")
        want = REF_STEPS * (k + 1)
        got = [c for _, c in list(commands) if c.episode_id == REF_EPISODE]
        assert len(got) == want, f"{len(got)} reference commands, expected {want}"
        return [command_key(c) for c in got[-REF_STEPS:]]

    expected = answer_reference(0)
    assert [k[0] for k in expected] == list(range(REF_STEPS))
    assert not any(k[6] for k in expected), "the reference decisions used the belief sent"
    typed = raw = 0
    for burst in range(BURSTS):
        n_obs = TYPED_PER_BURST // 2
        for m in typed_observations(rng, n_obs, base_values(streams), pick, burst in BIG_BURSTS):
            obs_pub.publish(m)
        for b in typed_beliefs(rng, TYPED_PER_BURST - n_obs, pick, burst in BIG_BURSTS):
            belief_pub.publish(b)
        for b in raw_mutants(rng, obs_t, belief_t, RAW_PER_BURST // 2):
            obs_pub.publish(b)
        for b in raw_mutants(rng, belief_t, obs_t, RAW_PER_BURST - RAW_PER_BURST // 2):
            belief_pub.publish(b)
        typed += TYPED_PER_BURST
        raw += RAW_PER_BURST
        assert answer_reference(burst + 1) == expected, f"a different answer after burst {burst}"
        assert_alive(policy)
    report("lkmrl-policy (observation + belief)", typed, raw, BURSTS + 1)


def test_simulator_survives_hostile_commands_and_beliefs(node_procs, ros, domain_id, node_models, tmp_path):
    rng = random.Random(1203)
    observations = ros.subscribe(Observation, T_OBS, qos=QOS)
    cmd_pub = ros.publisher(ControlCommand, T_CMD, qos=QOS)
    belief_pub = ros.publisher(PedestrianBelief, T_BELIEF, qos=QOS)
    summary = tmp_path / "summary.json"
    sim = node_procs("lkmrl-simulator", domain_id, *DEEP, "-p", "episodes:=0", "-p", "step_timeout_ms:=600000",
                     "-p", "pedestrian_model:=level0_type1", "-p", "wait_for_subscribers:=1",
                     "-p", "status_period_steps:=0", "--summary-json", str(summary), models=node_models)
    ros.wait_matched(cmd_pub, 1, 20)
    ros.wait_for(lambda: len(observations) >= 1, 20, "the first observation")
    templates = [serialize(ControlCommand(episode_id=FOREIGN_EPISODE + k, step=k, action=(k % 3) - 1))
                 for k in range(8)]
    foreign = [serialize(make_obs(FOREIGN_EPISODE + k, k, [1.0] * 12)) for k in range(4)]
    foreign += [serialize(EpisodeStatus(episode_id=FOREIGN_EPISODE))]
    belief_t = [serialize(PedestrianBelief(episode_id=FOREIGN_EPISODE + k, step=k, hypotheses=HYPS,
                                           probabilities=[0.25] * 4)) for k in range(4)]
    pick = StepPicker(rng, [0, 1, 2, 2**32 - 1, FOREIGN_EPISODE])
    want = {"late": 0, "early": 0, "other": 0, "unknown": 0}
    typed = raw = checks = 0
    for burst in range(BURSTS):
        cur = ros.messages(T_OBS)[-1]
        episode, step = cur.episode_id, cur.step
        n_cmd = TYPED_PER_BURST - 5
        cmds, counts = typed_commands(rng, n_cmd, episode, step, burst in BIG_BURSTS)
        for c in cmds:
            cmd_pub.publish(c)
        for b in typed_beliefs(rng, TYPED_PER_BURST - n_cmd, pick, burst in BIG_BURSTS):
            belief_pub.publish(b)
        for b in raw_mutants(rng, templates, foreign, RAW_PER_BURST - 5):
            cmd_pub.publish(b)
        for b in raw_mutants(rng, belief_t, templates, 5):
            belief_pub.publish(b)
        for k, v in counts.items():
            want[k] += v
        typed += TYPED_PER_BURST
        raw += RAW_PER_BURST
        # The valid command of the step: the next observation shows it applied.
        action = [ControlCommand.ACCELERATE, ControlCommand.CRUISE][burst % 2]
        n = len(observations)
        cmd_pub.publish(ControlCommand(episode_id=episode, step=step, action=action))
        ros.wait_for(lambda: len(observations) > n, 30, f"the next observation after burst {burst}")
        nxt = ros.messages(T_OBS)[n]
        if nxt.episode_id == episode:
            assert (nxt.step, nxt.car_action) == (step + 1, float(action)), (episode, step, nxt)
        else:
            assert (nxt.episode_id, nxt.step) == (episode + 1, 0), nxt
        checks += 1
        assert_alive(sim)
    sim.proc.send_signal(signal.SIGINT)
    assert sim.wait(timeout=20) == 0, sim.log()[-3000:]
    s = json.loads(summary.read_text())
    t = s["total"]
    assert t["missed_deadlines"] == 0, "no hostile message was taken for the awaited command"
    assert (t["late_commands"], t["early_commands"], t["unknown_actions"]) == (want["late"], want["early"],
                                                                               want["unknown"]), (t, want)
    # Raw mutants that still decode add commands for other episodes.
    assert s["other_episode_commands"] >= want["other"], (s["other_episode_commands"], want)
    report("lkmrl-simulator (control_command + pedestrian_belief)", typed, raw, checks)
