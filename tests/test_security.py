"""DDS Security (docs/security.md): the node suite with an SROS2 keystore made
by launch_scripts/make_keystore.sh, against participants that should not get
in. Every run is paired with a control that shows what the same attacker
achieves without security, so each assertion can fail.

- An rclpy participant without credentials publishes commands, observations
  and beliefs on the suite's topics and subscribes to all four: with
  security it is never matched (no subscriber of its publishers, nothing
  received), the simulator applies none of its commands (every command
  counted is the policy's: one per step, none early / late / for another
  episode, except that a step which missed its deadline may have none or a
  late one) and the policy uses none of its observations (decisions =
  steps, less at most the missed ones);
  without security (control) all of that goes through.
- A participant with a valid identity and validly signed permissions that do
  not allow publishing commands (the inference node's enclave), which skips
  its own access control (emulated with a governance, signed by our
  permissions CA, that leaves write access uncontrolled, so rustdds creates
  the writer), plays commands from a bag: the simulator rejects its command
  writer (logged) and applies none of them.
- tcpdump on the namespace's loopback during the secure run: no payload of
  ours in plain text (the pedestrian model names that every belief and
  episode status carries); the control capture has them.
- Enforce: a node whose identity is signed by another CA, whose certificate
  has expired, whose permissions or governance have a broken signature, or
  whose files are missing, does not start and names the file; Permissive
  joins without security when files are missing.
- Remote refusals: the simulator does not match inference + policy whose
  identities come from another CA, or whose certificates have expired since
  they started; secure and plain nodes do not match each other.
- run_demo.sh --secure prints the same summary figures as run_demo.sh.

The pytest harness runs inside a loopback-only network namespace
(launch_scripts/test.sh), so tcpdump sees only this machine's test traffic.
"""

from __future__ import annotations

import datetime
import json
import os
import random
import re
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from conftest import (
    HYPOTHESES,
    REPO_ROOT,
    T_BELIEF,
    T_CMD,
    T_OBS,
    T_STATUS,
    NodeProcess,
    Rclpy,
    make_obs,
    next_domain_id,
    release_binary,
    report_totals,
    start_core,
)

MAKE_KEYSTORE = REPO_ROOT / "launch_scripts" / "make_keystore.sh"
EPISODES = 4
# Bytes every belief (hypotheses, most_likely) and episode status
# (pedestrian_model) carries in its payload, and nothing else on the wire.
MARKER = b"level0_type"
# Episode id of the intruder's observations: no run reaches it, so a
# command the policy decided on one of them is counted by the simulator as
# "for another episode".
INTRUDER_EPISODE = 4242
# Long enough for valid secure peers to match under load (they take ~2 s
# on an idle machine), short enough to keep the refusal tests quick.
MATCH_TIMEOUT_S = 20
# The plain intruder and the core nodes match within this (0.2 s measured
# here); the secure run waits SECURE_WINDOW_S for a match that must not come.
DISCOVERY_TIMEOUT_S = 30
SECURE_WINDOW_S = 5


def enforce(keystore: Path) -> dict:
    return {
        "ROS_SECURITY_ENABLE": "true",
        "ROS_SECURITY_STRATEGY": "Enforce",
        "ROS_SECURITY_KEYSTORE": str(keystore),
    }


def make_keystore(path: Path, *args: str) -> Path:
    subprocess.run([str(MAKE_KEYSTORE), *args, str(path)], check=True, capture_output=True, timeout=120)
    return path


def copy_keystore(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)  # the enclaves' links are relative
    return dst


def sign(keystore: Path, xml: Path, p7s: Path) -> None:
    subprocess.run(
        ["openssl", "smime", "-sign", "-text", "-md", "sha256", "-in", str(xml), "-out", str(p7s),
         "-signer", str(keystore / "public" / "permissions_ca.cert.pem"),
         "-inkey", str(keystore / "private" / "permissions_ca.key.pem")],
        check=True, capture_output=True, timeout=30,
    )


def replace_file(path: Path, data: bytes) -> None:
    path.unlink()  # may be a link into the shared files
    path.write_bytes(data)


@pytest.fixture(scope="session")
def keystore(tmp_path_factory) -> Path:
    return make_keystore(tmp_path_factory.mktemp("keystore") / "ks")


@pytest.fixture(scope="session")
def other_keystore(tmp_path_factory) -> Path:
    """A keystore of the same layout with its own CAs."""
    return make_keystore(tmp_path_factory.mktemp("other-keystore") / "ks")


@pytest.fixture(scope="session")
def sim_params(tmp_path_factory) -> Path:
    f = tmp_path_factory.mktemp("security-params") / "sim.yaml"
    f.write_text(
        "simulator:\n  ros__parameters:\n    mode: lockstep\n"
        f"    episodes: {EPISODES}\n    start_timeout_s: {MATCH_TIMEOUT_S}\n"
    )
    return f


def start_core_in_enclaves(node_procs, domain: int, models: Path, env: dict | None = None):
    """Inference + policy, each with its enclave."""
    return start_core(node_procs, domain, models, "--enclave", "/lkmrl/policy",
                      inference_args=("--enclave", "/lkmrl/inference"), env=env)


def start_simulator(node_procs, domain: int, models: Path, sim_params: Path, *args: str, env: dict | None = None):
    """The lock-step simulator with its enclave."""
    return node_procs("lkmrl-simulator", domain, "--enclave", "/lkmrl/simulator", "--params-file", str(sim_params),
                      *args, models=models, env=env)


def decisions(policy: NodeProcess) -> int:
    return int(policy.wait_log(r"stopping: (\d+) decisions", timeout=15).group(1))


# ------------------------------------------------------------- attackers


INTRUDER_FRAME = "intruder"


class RclpyIntruder:
    """An rclpy participant without credentials: floods commands (for the
    real episode ids, random steps), observations (INTRUDER_EPISODE) and
    wrong one-hot beliefs, and subscribes to the four topics. Its own
    messages (header.frame_id INTRUDER_FRAME) and its own subscriptions are
    not counted."""

    def __init__(self, domain: int):
        from lkmrl_msgs.msg import ControlCommand, EpisodeStatus, Observation, PedestrianBelief

        self.ros = Rclpy(domain, name="intruder")
        self.pubs = {
            T_CMD: self.ros.publisher(ControlCommand, T_CMD),
            T_OBS: self.ros.publisher(Observation, T_OBS),
            T_BELIEF: self.ros.publisher(PedestrianBelief, T_BELIEF),
        }
        self.subs = {  # topic -> received messages
            T_CMD: self.ros.subscribe(ControlCommand, T_CMD),
            T_OBS: self.ros.subscribe(Observation, T_OBS),
            T_BELIEF: self.ros.subscribe(PedestrianBelief, T_BELIEF),
            T_STATUS: self.ros.subscribe(EpisodeStatus, T_STATUS),
        }
        self.sent = 0
        self.max_matched = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flood, daemon=True)
        self._thread.start()

    def _flood(self) -> None:
        from lkmrl_msgs.msg import ControlCommand, PedestrianBelief

        rng = random.Random(5)
        step = 0
        while not self._stop.is_set():
            cmd = ControlCommand()
            cmd.header.frame_id = INTRUDER_FRAME
            cmd.episode_id = rng.randrange(EPISODES)
            cmd.step = rng.randrange(250)
            cmd.action = ControlCommand.ACCELERATE
            cmd.throttle = 1.0
            cmd.action_probabilities = [0.0, 0.0, 1.0]
            self.pubs[T_CMD].publish(cmd)
            obs = make_obs(INTRUDER_EPISODE, step, [10.0] * 12)
            obs.header.frame_id = INTRUDER_FRAME
            self.pubs[T_OBS].publish(obs)
            belief = PedestrianBelief()
            belief.header.frame_id = INTRUDER_FRAME
            belief.episode_id = rng.randrange(EPISODES)
            belief.step = rng.randrange(250)
            belief.hypotheses = list(HYPOTHESES)
            belief.probabilities = [0.0, 0.0, 0.0, 1.0]
            belief.most_likely = HYPOTHESES[3]
            self.pubs[T_BELIEF].publish(belief)
            self.sent += 3
            step += 1
            if step % 10 == 0:
                # Each of its topics has its own subscription among the matched.
                self.max_matched = max(self.max_matched,
                                       *(p.get_subscription_count() - 1 for p in self.pubs.values()))
            time.sleep(0.01)  # ~300 messages/s: leaves the GIL to its executor, which must keep up

    def matched_core(self) -> bool:
        """Whether the inference and policy nodes and this intruder matched
        each other on every topic they share (its own endpoints on a topic
        also count in rclpy's counts)."""
        pubs = {T_OBS: 2, T_BELIEF: 1}  # readers of ours: inference + policy; policy
        subs = {T_CMD: 1, T_BELIEF: 1}  # writers of ours: policy; inference
        own = 1
        return (all(self.pubs[t].get_subscription_count() >= n + own for t, n in pubs.items())
                and all(self.ros.subscriptions[t].get_publisher_count() >= n + own for t, n in subs.items()))

    def received(self) -> dict:
        """Messages of others per topic."""
        with self.ros.lock:
            return {t: sum(m.header.frame_id != INTRUDER_FRAME for _, m in box) for t, box in self.subs.items()}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.ros.close()


def intruder_keystore(keystore: Path, dst: Path) -> Path:
    """A keystore whose enclave /lkmrl/intruder holds the inference node's
    valid identity and validly signed permissions (beliefs only, no
    commands), with a governance signed by the same permissions CA that
    leaves read and write access uncontrolled: rustdds then creates the
    command writer its permissions deny, as an implementation that skips its
    own access control would."""
    ks = copy_keystore(keystore, dst)
    enclave = ks / "enclaves" / "lkmrl" / "intruder"
    shutil.copytree(ks / "enclaves" / "lkmrl" / "inference", enclave, symlinks=True)
    xml = (ks / "enclaves" / "governance.xml").read_text()
    assert xml.count("<enable_write_access_control>true") == 1
    lax = xml.replace("<enable_read_access_control>true", "<enable_read_access_control>false").replace(
        "<enable_write_access_control>true", "<enable_write_access_control>false")
    (enclave / "governance.xml").write_text(lax)
    (enclave / "governance.p7s").unlink()
    sign(ks, enclave / "governance.xml", enclave / "governance.p7s")
    return ks


@pytest.fixture(scope="session")
def command_bag(tmp_path_factory) -> Path:
    bag = tmp_path_factory.mktemp("security-bag") / "synth"
    subprocess.run([str(release_binary("lkmrl-bag")), "synth", str(bag), "--episodes", str(EPISODES), "--seed", "3"],
                   check=True, capture_output=True, timeout=120)
    return bag


class Capture:
    """tcpdump on lo (this test's network namespace)."""

    def __init__(self, path: Path):
        if shutil.which("tcpdump") is None:
            pytest.fail("tcpdump is missing: launch_scripts/setup.sh installs it", pytrace=False)
        self.path = path
        self.proc = subprocess.Popen(["tcpdump", "-i", "lo", "-U", "-s", "0", "-w", str(path), "udp"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(0.5)  # listening before the first packet

    def stop(self) -> bytes:
        self.proc.send_signal(signal.SIGINT)
        _, err = self.proc.communicate(timeout=10)
        assert self.path.exists(), f"tcpdump wrote no capture: {err.decode(errors='replace')}"
        return self.path.read_bytes()


# ------------------------------------------------------- the attacked runs


def attacked_run(tmp_path: Path, models: Path, sim_params: Path, env: dict | None, intruder_ks: Path | None,
                 command_bag: Path) -> dict:
    """The suite (secure when `env`) with the rclpy intruder, the
    valid-identity intruder (when `intruder_ks`) and a capture."""
    domain = next_domain_id()
    procs: list[NodeProcess] = []

    def start(binary, domain, *args, **kw):  # node_procs' signature
        p = NodeProcess(binary, domain, tmp_path, *args, **kw)
        procs.append(p)
        return p

    capture = Capture(tmp_path / "lo.pcap")
    intruder = RclpyIntruder(domain)
    player = player_log = None
    try:
        if intruder_ks is not None:
            # The bag's commands at their original pace, over and over.
            player_log = open(tmp_path / "intruder-player.log", "w")
            player = subprocess.Popen(
                [str(release_binary("lkmrl-bag")), "play", str(command_bag), "--topics", T_CMD, "--loop",
                 "--wait-for-subscribers", "0", "--domain-id", str(domain), "--enclave", "/lkmrl/intruder"],
                stdout=player_log, stderr=subprocess.STDOUT, env=dict(os.environ, **enforce(intruder_ks)))
        summary = tmp_path / "summary.json"
        _, policy = start_core_in_enclaves(start, domain, models, env=env)
        # The lock-step run lasts ~3 s: the intruder must have discovered
        # the suite before it starts, or the plain control shows a
        # discovery race instead of what security prevents (seen in CI: a
        # plain intruder that received nothing). The secure run gets the
        # same window, and more, to match.
        discovery_start = time.monotonic()
        if env is None:
            intruder.ros.wait_for(intruder.matched_core, DISCOVERY_TIMEOUT_S, "the intruder to match the core nodes")
        else:
            time.sleep(SECURE_WINDOW_S)
        discovery_s = time.monotonic() - discovery_start
        # The plain simulator also waits for the intruder's observation reader.
        sim_args = ["--summary-json", str(summary)] + (["-p", "wait_for_subscribers:=3"] if env is None else [])
        sim = start_simulator(start, domain, models, sim_params, *sim_args, env=env)
        assert sim.wait(timeout=MATCH_TIMEOUT_S + 120) == 0, sim.log()[-3000:]
        time.sleep(0.5)
        received = intruder.received()
        matched = intruder.max_matched
        sent = intruder.sent
        player_alive = player is None or player.poll() is None
    finally:
        intruder.close()
        for p in procs:
            p.stop()
        if player is not None:
            player.send_signal(signal.SIGINT)
            try:
                player.wait(timeout=10)
            except subprocess.TimeoutExpired:
                player.kill()
                player.wait(timeout=5)
            player_log.close()
        pcap = capture.stop()
    return {
        "summary": json.loads(summary.read_text()),
        "decisions": decisions(policy),
        "received": received,
        "matched": matched,
        "sent": sent,
        "discovery_s": discovery_s,
        "marker_hits": pcap.count(MARKER),
        "pcap_bytes": len(pcap),
        "sim_log": sim.log(),
        "player_log": (tmp_path / "intruder-player.log").read_text(errors="replace") if player else "",
        "player_alive": player_alive,
    }


@pytest.fixture(scope="module")
def secure_run(tmp_path_factory, node_models, keystore, sim_params, command_bag) -> dict:
    tmp = tmp_path_factory.mktemp("secure-run")
    return attacked_run(tmp, node_models, sim_params, enforce(keystore),
                        intruder_keystore(keystore, tmp / "intruder-ks"), command_bag)


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory, node_models, sim_params, command_bag) -> dict:
    return attacked_run(tmp_path_factory.mktemp("plain-run"), node_models, sim_params, None, None, command_bag)


def stray(summary: dict) -> dict:
    t = summary["total"]
    return {
        "commands_minus_steps": t["commands"] - summary["steps"],
        "late": t["late_commands"],
        "early": t["early_commands"],
        "other_episode": summary["other_episode_commands"],
        "beliefs_minus_steps": sum(e["beliefs"] - e["steps"] for e in summary["episodes"]),
    }


def assert_only_the_policys_commands(summary: dict) -> None:
    """At most one command per step, none early or for another episode; a
    late one, or none, only for a step that missed its deadline."""
    missed = summary["total"]["missed_deadlines"]
    st = stray(summary)
    assert -missed <= st["commands_minus_steps"] <= 0, (st, missed)
    assert st["late"] <= missed, (st, missed)
    assert (st["early"], st["other_episode"]) == (0, 0), st


def test_uncredentialed_rclpy_participant_is_never_matched(secure_run, plain_run):
    s, p = secure_run, plain_run
    report_totals("security_injection", "\n".join([
        f"rclpy intruder sent {s['sent']} messages (secure run), {p['sent']} (plain control)",
        f"secure: matched subscribers {s['matched']}, received {s['received']}, decisions {s['decisions']}, "
        f"steps {s['summary']['steps']}, stray {stray(s['summary'])}",
        f"plain:  matched the core nodes in {p['discovery_s']:.1f} s (secure: none in {s['discovery_s']:.1f} s)",
        f"plain:  matched subscribers {p['matched']}, received {p['received']}, decisions {p['decisions']}, "
        f"steps {p['summary']['steps']}, stray {stray(p['summary'])}",
    ]))
    assert s["sent"] > 300 and p["sent"] > 300
    # Control: without security the same intruder is matched, reads our
    # topics, gets commands applied or counted, and feeds the policy.
    assert p["matched"] > 0
    assert all(n > 0 for n in p["received"].values()), p["received"]
    assert p["decisions"] > p["summary"]["steps"]
    assert p["summary"]["other_episode_commands"] > 0
    # ... and shows up as stray commands (too many, late, early) or beliefs
    # (beliefs_minus_steps may also go negative: under the flood the
    # inference skips steps, newest first).
    assert any(v > 0 for k, v in stray(p["summary"]).items() if k != "other_episode"), stray(p["summary"])
    # Secure: never matched, nothing received, nothing applied or used.
    assert s["matched"] == 0
    assert s["received"] == {t: 0 for t in s["received"]}
    # A step that missed its deadline may have no decision: its observation
    # can reach the policy late or, at the very start, not at all (seen:
    # step 0 sent before the policy's side of the secure match was set up;
    # the simulator braked). An intruder's message would add decisions,
    # commands or late commands beyond those steps.
    missed = s["summary"]["total"]["missed_deadlines"]
    assert s["summary"]["steps"] - missed <= s["decisions"] <= s["summary"]["steps"], (s["decisions"], missed)
    assert stray(s["summary"])["beliefs_minus_steps"] <= 0, stray(s["summary"])
    assert_only_the_policys_commands(s["summary"])
    assert s["summary"]["total"]["episodes"] == EPISODES


def test_valid_identity_without_command_permission_gets_no_command_applied(secure_run):
    # Its command writer exists (its own checks were lax) and it kept
    # publishing for the whole run ...
    assert re.search(r"playing \d+ messages", secure_run["player_log"]), secure_run["player_log"][-2000:]
    assert secure_run["player_alive"], secure_run["player_log"][-2000:]
    # ... the simulator's access control rejected it (per the permissions
    # signed by our CA) ...
    assert re.search(r"WARN.*Access control check did not pass for authenticated participant .* to publish to "
                     r"topic rt/lkmrl/control_command", secure_run["sim_log"]), secure_run["sim_log"][-3000:]
    # ... and none of its commands was counted or applied.
    assert_only_the_policys_commands(secure_run["summary"])


def test_capture_holds_no_plaintext_payload(secure_run, plain_run):
    report_totals("security_capture", (
        f"loopback capture: secure run {secure_run['pcap_bytes']} bytes, {secure_run['marker_hits']} plaintext "
        f"markers {MARKER!r}; plain control {plain_run['pcap_bytes']} bytes, {plain_run['marker_hits']} markers"))
    assert plain_run["marker_hits"] > EPISODES  # the grep finds our payloads when they are in clear
    assert secure_run["pcap_bytes"] > 100_000  # the secure run's traffic was captured ...
    assert secure_run["marker_hits"] == 0  # ... and none of it in clear


# ------------------------------------------------- bad files: Enforce / Permissive


def corrupt(keystore: Path, other_keystore: Path, dst: Path, kind: str) -> tuple[Path, str, str]:
    """A keystore copy whose /lkmrl/policy enclave is broken as `kind`;
    returns it, the file the error must name and a phrase of the reason."""
    ks = copy_keystore(keystore, dst)
    enclave = ks / "enclaves" / "lkmrl" / "policy"
    if kind == "identity_from_other_ca":
        for f in ("cert.pem", "key.pem"):
            replace_file(enclave / f, (other_keystore / "enclaves" / "lkmrl" / "policy" / f).read_bytes())
        return ks, "cert.pem", "does not verify against the identity CA"
    if kind == "expired_certificate":
        valid_permissions = (enclave / "permissions.p7s").read_bytes()
        make_keystore(ks, "--enclave", "/lkmrl/policy", "--valid-from", "2020-01-01T00:00:00",
                      "--valid-until", "2021-01-01T00:00:00")
        # Only the certificate is expired: the grant is the valid one.
        replace_file(enclave / "permissions.p7s", valid_permissions)
        return ks, "cert.pem", "is not valid now"
    if kind in ("permissions_broken_signature", "governance_broken_signature"):
        name = kind.split("_")[0] + ".p7s"
        data = (enclave / name).read_bytes()
        # A tampered document: one more right than signed (or a rule relaxed).
        old, new = ((b"<default>DENY</default>", b"<default>ALLOW</default>") if name == "permissions.p7s"
                    else (b"<enable_write_access_control>true", b"<enable_write_access_control>fals"))
        assert old in data
        replace_file(enclave / name, data.replace(old, new, 1))
        return ks, name, "does not verify against the permissions CA"
    if kind == "missing_governance":
        (enclave / "governance.p7s").unlink()
        return ks, "governance.p7s", "missing or unreadable"
    raise ValueError(kind)


BAD_KINDS = ["identity_from_other_ca", "expired_certificate", "permissions_broken_signature",
             "governance_broken_signature", "missing_governance"]


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_enforce_refuses_to_start_with_bad_security_files(kind, node_procs, node_models, keystore, other_keystore,
                                                          tmp_path):
    ks, named, reason = corrupt(keystore, other_keystore, tmp_path / "ks", kind)
    policy = node_procs("lkmrl-policy", next_domain_id(), "--enclave", "/lkmrl/policy", models=node_models,
                        env=enforce(ks))
    code = policy.wait(timeout=30)
    log = policy.log()
    assert code != 0, log[-2000:]
    error = [line for line in log.splitlines() if line.startswith("lkmrl-policy: error:")]
    assert error, log[-2000:]
    assert str(ks / "enclaves" / "lkmrl" / "policy" / named) in error[0] and reason in error[0], error[0]
    assert "node /lkmrl/policy up" not in log


def test_permissive_joins_without_security_when_files_are_missing(node_procs, node_models, keystore,
                                                                  other_keystore, tmp_path):
    ks, _, _ = corrupt(keystore, other_keystore, tmp_path / "ks", "missing_governance")
    env = dict(enforce(ks), ROS_SECURITY_STRATEGY="Permissive")
    policy = node_procs("lkmrl-policy", next_domain_id(), "--enclave", "/lkmrl/policy", models=node_models, env=env)
    policy.wait_log(r"node /lkmrl/policy up", timeout=30)
    assert re.search(r"WARN.*joining WITHOUT DDS Security, as .*governance\.p7s is missing", policy.log())
    # ... but files that are there and invalid are refused in Permissive too.
    ks2, _, reason = corrupt(keystore, other_keystore, tmp_path / "ks2", "permissions_broken_signature")
    bad = node_procs("lkmrl-policy", next_domain_id(), "--enclave", "/lkmrl/policy", models=node_models,
                     env=dict(enforce(ks2), ROS_SECURITY_STRATEGY="Permissive"))
    assert bad.wait(timeout=30) != 0 and reason in bad.log()


# ------------------------------------------------------- remote refusals


def short_lived(keystore: Path, dst: Path, seconds: int) -> tuple[Path, datetime.datetime]:
    """A copy whose inference and policy certificates (and grants) end
    `seconds` from now."""
    ks = copy_keystore(keystore, dst)
    until = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0) + datetime.timedelta(seconds=seconds)
    start = until - datetime.timedelta(hours=1)
    make_keystore(ks, "--enclave", "/lkmrl/inference", "--enclave", "/lkmrl/policy",
                  "--valid-from", start.strftime("%Y-%m-%dT%H:%M:%S"), "--valid-until", until.strftime("%Y-%m-%dT%H:%M:%S"))
    return ks, until


def test_remote_peers_that_must_not_match_do_not(node_procs, node_models, keystore, other_keystore, sim_params,
                                                 tmp_path):
    """Each scenario in its own domain, all at once: the simulator gives up
    waiting for peers (exit 1, 0/2 observation subscribers), the policy
    makes no decision, and the side that checked the bad certificate logs
    why (the simulator for an expired peer; for another CA, whichever side
    received the other's certificate first)."""
    expiring, until = short_lived(keystore, tmp_path / "expiring", 12)
    scenarios = {
        # (core env, simulator env, what the simulator's log must say)
        "identities from another CA": (enforce(other_keystore), enforce(keystore),
                                       r"Certificate signature verification failure"),
        "certificates expired since the peers started": (enforce(expiring), enforce(keystore), r"is not valid now"),
        "plain core, secure simulator": ({}, enforce(keystore), None),
        "secure core, plain simulator": (enforce(keystore), {}, None),
    }
    runs = {}
    for name, (core_env, sim_env, _) in scenarios.items():
        domain = next_domain_id()
        runs[name] = [domain, *start_core_in_enclaves(node_procs, domain, node_models, env=core_env)]
    # The expiring peers are up (they validated their certificates while
    # valid); the simulators start once those have expired.
    runs["certificates expired since the peers started"][2].wait_log(r"node /lkmrl/policy up", timeout=30)
    time.sleep(max(0.0, (until - datetime.datetime.now(datetime.timezone.utc)).total_seconds()) + 1)
    for name, (_, sim_env, _) in scenarios.items():
        domain = runs[name][0]
        runs[name].append(start_simulator(node_procs, domain, node_models, sim_params, env=sim_env))
    for name, (_, _, why) in scenarios.items():
        sim = runs[name][3]
        code = sim.wait(timeout=MATCH_TIMEOUT_S + 60)
        log = sim.log()
        assert code != 0 and re.search(r"gave up after .* 0/2 observation subscribers, 0 command publisher", log), \
            f"{name}: {log[-3000:]}"
        inference, policy = runs[name][1:3]
        assert inference.alive() and policy.alive(), f"{name}: {policy.log()[-2000:]}"
        policy.stop()
        assert decisions(policy) == 0, f"{name}: {policy.log()[-2000:]}"
        if why == "is not valid now":
            assert re.search(why, log), f"{name}: {log[-3000:]}"
        elif why:
            logs = log + inference.log() + policy.log()
            assert re.search(why, logs), f"{name}: {log[-3000:]}"


# ------------------------------------------------------------- the demo


def demo_summary(tmp_path: Path, *args: str) -> tuple[dict, str]:
    out = tmp_path / f"summary{'-secure' if '--secure' in args else ''}.json"
    proc = subprocess.run(
        [str(REPO_ROOT / "launch_scripts" / "run_demo.sh"), "--no-build", "--episodes-per-type", "2",
         "--domain-id", str(next_domain_id()), "--summary-json", str(out), *args],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return json.loads(out.read_text()), proc.stdout + proc.stderr


# Figures of the summary that depend on timing, not on what was decided.
TIMING = re.compile(r"latency|round_trip|wall_time|per_second")


def decided(summary: dict):
    def strip(v):
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if not TIMING.search(k)}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v
    return strip({k: summary[k] for k in ("rows", "total", "episodes", "steps", "other_episode_commands")})


def test_secure_demo_prints_the_same_summary(tmp_path):
    plain, _ = demo_summary(tmp_path)
    secure, out = demo_summary(tmp_path, "--secure")
    assert "DDS Security (Enforce)" in out
    assert decided(secure) == decided(plain)
    assert secure["total"]["missed_deadlines"] == 0
