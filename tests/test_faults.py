"""Faults around the node suite, each with the cost the docs state
(docs/reliability.md):

- lock-step against an rclpy responder that stays silent, answers late,
  answers for another step or episode, or sends an unknown action code:
  BRAKE is applied and the missed / late / early / other-episode /
  unknown-code counts in the summary are exact;
- SIGKILL of each node in the middle of a lock-step run, then a restart:
  the others carry on with their documented safe behaviour and the
  summary counts what was lost;
- real time at 20 Hz with two CPU hogs: every missed deadline is counted
  (checked against what the observations show was applied);
- SIGTERM, and a second signal during the shutdown; `start_timeout_s`;
  `set_parameters` refused.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time

from conftest import T_BELIEF, T_CMD, T_OBS, T_STATUS, release_binary, report_totals, wait_service

from lkmrl_msgs.msg import ControlCommand, EpisodeStatus, Observation, PedestrianBelief

DEEP = ("-p", "qos_depth:=2000")
QOS = 2000
BRAKE, CRUISE, ACCELERATE = ControlCommand.BRAKE, ControlCommand.CRUISE, ControlCommand.ACCELERATE


def sim_args(summary, *extra: str) -> tuple:
    return (*DEEP, "-p", "pedestrian_model:=level0_type1", "-p", "status_period_steps:=0",
            "--summary-json", str(summary), *extra)


def finish(sim, summary) -> dict:
    sim.proc.send_signal(signal.SIGINT)
    assert sim.wait(timeout=20) == 0, sim.log()[-3000:]
    return json.loads(summary.read_text())


def next_obs(ros, n: int, timeout: float = 10.0):
    ros.wait_for(lambda: len(ros.received[T_OBS]) > n, timeout, f"observation #{n}")
    return ros.messages(T_OBS)[n]


def test_lockstep_faults_brake_and_are_counted_exactly(node_procs, ros, domain_id, node_models, tmp_path):
    """The test is the policy: it answers each observation, except on the
    scripted fault steps."""
    ros.subscribe(Observation, T_OBS, qos=QOS)
    cmd_pub = ros.publisher(ControlCommand, T_CMD, qos=QOS)
    summary = tmp_path / "summary.json"
    # Debug lines of the node crate: an episode's missed deadlines after its
    # first are logged at debug level (one path for every cause).
    sim = node_procs("lkmrl-simulator", domain_id,
                     *sim_args(summary, "-p", "episodes:=0", "-p", "step_timeout_ms:=150",
                               "-p", "wait_for_subscribers:=1", "-p", "wait_for_command_publisher:=true",
                               "--log-level", "info,lkmrl_nodes=debug"),
                     models=node_models)
    ros.wait_matched(cmd_pub, 1, 20)
    # The fault of each observation index (else a prompt CRUISE).
    script = {3: "silent", 5: "late", 8: "other_step", 11: "other_episode", 14: "unknown", 17: "silent",
              20: "late", 23: "unknown", 26: "other_episode", 29: "other_step", 32: "duplicate"}
    want = {"missed": 0, "late": 0, "early": 0, "other": 0, "unknown": 0}
    n_obs = 40
    for n in range(n_obs):
        o = next_obs(ros, n)
        fault = script.get(n)
        cmd = ControlCommand(episode_id=o.episode_id, step=o.step, action=CRUISE)
        if fault == "silent":
            want["missed"] += 1
        elif fault == "late":  # sent once the simulator braked and moved on
            want["missed"] += 1
            want["late"] += 1
        elif fault == "other_step":
            cmd_pub.publish(ControlCommand(episode_id=o.episode_id, step=o.step + 3, action=CRUISE))
            want["missed"] += 1
            want["early"] += 1
        elif fault == "other_episode":
            cmd_pub.publish(ControlCommand(episode_id=o.episode_id + 7, step=o.step, action=CRUISE))
            want["missed"] += 1
            want["other"] += 1
        elif fault == "unknown":
            cmd_pub.publish(ControlCommand(episode_id=o.episode_id, step=o.step, action=5))
            want["missed"] += 1
            want["unknown"] += 1
        elif fault == "duplicate":  # the second copy arrives after the step: late, not missed
            cmd_pub.publish(cmd)
            cmd_pub.publish(cmd)
            want["late"] += 1
        else:
            cmd_pub.publish(cmd)
        if fault not in (None, "duplicate"):
            nxt = next_obs(ros, n + 1)
            if nxt.episode_id == o.episode_id:
                assert (nxt.step, nxt.car_action) == (o.step + 1, float(BRAKE)), (fault, o.step, nxt)
            if fault == "late":
                cmd_pub.publish(cmd)
    # Answer on for half a second (the last late copies arrive), then stop.
    n, t_end = n_obs, time.monotonic() + 0.5
    while time.monotonic() < t_end:
        o = next_obs(ros, n)
        cmd_pub.publish(ControlCommand(episode_id=o.episode_id, step=o.step, action=CRUISE))
        n += 1
    s = finish(sim, summary)
    # Only the scripted steps braked (the responder answered every other one in time).
    obs = ros.messages(T_OBS)
    braked = [n for n in range(n_obs) if obs[n + 1].episode_id == obs[n].episode_id
              and obs[n + 1].car_action == float(BRAKE)]
    assert braked == sorted(n for n, f in script.items() if f != "duplicate"), braked
    t = s["total"]
    got = {"missed": t["missed_deadlines"], "late": t["late_commands"], "early": t["early_commands"],
           "other": s["other_episode_commands"], "unknown": t["unknown_actions"]}
    report_totals("faults_lockstep", f"lock-step faults: {len(script)} scripted, counted {got}")
    assert got == want, (got, want)
    log = sim.log()
    assert "no command within 150 ms; applying BRAKE" in log
    assert re.search(r"(WARN|DEBUG) .*command has unknown action code 5; applying BRAKE \(a missed deadline\)", log), log[-3000:]


def lockstep_core(node_procs, ros, domain, models, tmp_path, episodes: int, *sim_extra: str):
    """inference + policy + lock-step simulator, started once the rclpy
    echo (see `echo`) hears the core's publishers."""
    inference = node_procs("lkmrl-inference", domain, *DEEP, models=models)
    policy = node_procs("lkmrl-policy", domain, *DEEP, models=models)
    for topic in (T_CMD, T_BELIEF):
        ros.wait_for(lambda t=topic: ros.node.count_publishers(t) >= 1, 20, f"a publisher on {topic}")
    time.sleep(0.5)
    summary = tmp_path / "summary.json"
    sim = node_procs("lkmrl-simulator", domain,
                     *sim_args(summary, "-p", f"episodes:={episodes}", "-p", "wait_for_subscribers:=3",
                               *sim_extra), models=models)
    return inference, policy, sim, summary


def echo(ros):
    for topic, ty in ((T_OBS, Observation), (T_CMD, ControlCommand), (T_BELIEF, PedestrianBelief),
                      (T_STATUS, EpisodeStatus)):
        ros.subscribe(ty, topic, qos=QOS)


def test_sigkill_policy_mid_run_costs_missed_deadlines_only(node_procs, ros, domain_id, node_models, tmp_path):
    echo(ros)
    _, policy, sim, summary = lockstep_core(node_procs, ros, domain_id, node_models, tmp_path, 3,
                                            "-p", "step_timeout_ms:=100")
    ros.wait_for(lambda: len(ros.received[T_CMD]) >= 30, 30, "the run to start")
    policy.proc.kill()
    policy.proc.wait(5)
    killed_at = len(ros.received[T_OBS])
    time.sleep(1.5)  # the simulator brakes on every step meanwhile
    before = len(ros.received[T_CMD])  # the killed node's commands, all heard
    restarted = node_procs("lkmrl-policy", domain_id, *DEEP, models=node_models, name="policy-restarted")
    assert sim.wait(timeout=120) == 0, sim.log()[-3000:]
    s = json.loads(summary.read_text())
    # The echo may hear the restarted node's first commands late; its own
    # count of decisions is exact (one per observation in lock-step).
    assert restarted.stop() == 0
    after = int(re.search(r"stopping: (\d+) decisions", restarted.log()).group(1))
    t = s["total"]
    unanswered = s["steps"] - before - after
    report_totals("faults_sigkill_policy", f"SIGKILL policy at observation #{killed_at}: {s['steps']} steps, {before} answered before the "
          f"kill, {after} by the restarted node, {unanswered} unanswered; missed deadlines "
          f"{t['missed_deadlines']}, late commands {t['late_commands']}")
    assert unanswered > 0, "the kill cost no step?"
    # Every step without a command, and every late one, is a missed deadline.
    assert t["missed_deadlines"] == unanswered + t["late_commands"]
    assert t["episodes"] == 3 and t["collisions"] == 0


def test_sigkill_inference_mid_run_costs_fallback_steps_only(node_procs, ros, domain_id, node_models, tmp_path):
    echo(ros)
    inference, _, sim, summary = lockstep_core(node_procs, ros, domain_id, node_models, tmp_path, 3,
                                               "-p", "step_timeout_ms:=200")
    ros.wait_for(lambda: len(ros.received[T_CMD]) >= 30, 30, "the run to start")
    inference.proc.kill()
    inference.proc.wait(5)
    time.sleep(1.0)
    node_procs("lkmrl-inference", domain_id, *DEEP, models=node_models, name="inference-restarted")
    assert sim.wait(timeout=120) == 0, sim.log()[-3000:]
    s = json.loads(summary.read_text())
    time.sleep(0.3)
    cmds = ros.messages(T_CMD)
    fallback = sum(1 for c in cmds if c.belief_fallback)
    t = s["total"]
    report_totals("faults_sigkill_inference", f"SIGKILL inference: {fallback} decisions on the fallback prior of {len(cmds)}, "
          f"missed deadlines {t['missed_deadlines']}")
    assert fallback > 0 and t["belief_fallback_steps"] == fallback
    assert t["missed_deadlines"] == 0, "the policy kept commanding on the prior"
    assert t["episodes"] == 3 and t["collisions"] == 0


def test_sigkill_simulator_then_restart_starts_over(node_procs, ros, domain_id, node_models, tmp_path):
    echo(ros)
    inference, policy, sim, summary = lockstep_core(node_procs, ros, domain_id, node_models, tmp_path, 3)
    ros.wait_for(lambda: len(ros.received[T_CMD]) >= 40, 30, "the run to start")
    sim.proc.kill()
    sim.proc.wait(5)
    assert not summary.exists(), "a killed simulator writes no summary"
    time.sleep(0.5)
    before = len(ros.received[T_CMD])
    assert inference.alive() and policy.alive()
    summary2 = tmp_path / "summary2.json"
    sim2 = node_procs("lkmrl-simulator", domain_id,
                      *sim_args(summary2, "-p", "episodes:=2", "-p", "wait_for_subscribers:=3"),
                      models=node_models, name="simulator-restarted")
    assert sim2.wait(timeout=120) == 0, sim2.log()[-3000:]
    s = json.loads(summary2.read_text())
    time.sleep(0.3)
    after = ros.messages(T_CMD)[before:]
    first = [c for c in after if c.episode_id == 0]
    report_totals("faults_sigkill_simulator", f"SIGKILL simulator: the first run lost (no summary), the restarted run "
          f"{s['total']['episodes']} episodes, {len(after)} commands, missed {s['total']['missed_deadlines']}")
    # The restarted run reuses episode id 0: the policy starts it afresh
    # (COLA reset, not the old run's belief), and answers every step.
    assert first and first[0].step == 0 and first[0].cola_updates == 0
    assert s["total"]["episodes"] == 2 and s["total"]["missed_deadlines"] == 0
    assert s["total"]["belief_fallback_steps"] == 0
    assert inference.alive() and policy.alive()


def test_realtime_with_cpu_hogs_counts_every_missed_deadline(node_procs, ros, domain_id, node_models, tmp_path):
    """The responder alternates BRAKE / CRUISE by step parity and skips
    every 10th step: the action a step's tick applied (in the next
    observation) shows whether its command was on time."""
    ros.subscribe(Observation, T_OBS, qos=QOS)
    cmd_pub = ros.publisher(ControlCommand, T_CMD, qos=QOS)
    summary = tmp_path / "summary.json"
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        sim = node_procs("lkmrl-simulator", domain_id,
                         *sim_args(summary, "-p", "mode:=realtime", "-p", "rate_hz:=20.0", "-p", "episodes:=0",
                                   "-p", "wait_for_subscribers:=1", "-p", "wait_for_command_publisher:=true"),
                         models=node_models)
        ros.wait_matched(cmd_pub, 1, 20)
        expected = {}
        n, t_end = 0, time.monotonic() + 8.0
        while time.monotonic() < t_end:
            o = next_obs(ros, n)
            action = BRAKE if o.step % 2 == 0 else CRUISE
            expected[(o.episode_id, o.step)] = action
            if o.step % 10 != 9:
                cmd_pub.publish(ControlCommand(episode_id=o.episode_id, step=o.step, action=action))
            n += 1
        s = finish(sim, summary)
    finally:
        for h in hogs:
            h.kill()
    obs = ros.messages(T_OBS)
    applied = {}
    for prev, cur in zip(obs, obs[1:]):
        if cur.episode_id == prev.episode_id and cur.step == prev.step + 1:
            applied[(prev.episode_id, prev.step)] = int(cur.car_action)
    observed_misses = sum(1 for k, a in applied.items() if a != expected.get(k))
    skipped = sum(1 for k in applied if k[1] % 10 == 9)
    reported = s["total"]["missed_deadlines"]
    finished = s["total"]["episodes"] - s["total"]["interrupted"]
    report_totals("faults_realtime", f"real time 20 Hz + 2 CPU hogs: {len(applied)} steps checked, {observed_misses} missed "
          f"({skipped} skipped on purpose), {reported} reported; episodes {s['total']['episodes']}")
    assert observed_misses >= skipped > 0
    # Exact, except that a finished episode's last step shows in no observation.
    assert observed_misses <= reported <= observed_misses + finished, (observed_misses, reported, finished)
    assert "missed deadline" in sim.log()


def test_sigterm_is_graceful_and_a_second_signal_exits_at_once(node_procs, ros, domain_id, node_models, tmp_path):
    statuses = ros.subscribe(EpisodeStatus, T_STATUS)
    summary = tmp_path / "summary.json"
    sim = node_procs("lkmrl-simulator", domain_id,
                     *sim_args(summary, "-p", "mode:=realtime", "-p", "episodes:=0", "-p", "wait_for_subscribers:=0",
                               "-p", "status_period_steps:=5"), models=node_models)
    ros.wait_for(lambda: len(statuses) >= 2, 20, "RUNNING statuses")
    sim.proc.send_signal(signal.SIGTERM)
    assert sim.wait(timeout=15) == 0, sim.log()[-3000:]
    s = json.loads(summary.read_text())
    assert s["episodes"][-1]["outcome"] == "interrupted"
    # A second signal while the node winds down (shutdown_linger_ms) exits with 130.
    summary2 = tmp_path / "summary2.json"
    sim2 = node_procs("lkmrl-simulator", domain_id,
                      *sim_args(summary2, "-p", "mode:=realtime", "-p", "episodes:=0", "-p", "wait_for_subscribers:=0",
                                "-p", "shutdown_linger_ms:=10000"), models=node_models, name="simulator-2")
    sim2.wait_log(r"episode", timeout=20)
    sim2.proc.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    assert sim2.alive(), "still lingering"
    t0 = time.monotonic()
    sim2.proc.send_signal(signal.SIGINT)
    assert sim2.wait(timeout=5) == 130
    assert time.monotonic() - t0 < 2.0
    assert "second stop signal: exiting immediately" in sim2.log()


def test_start_timeout_gives_up_with_the_reason(domain_id):
    t0 = time.monotonic()
    out = subprocess.run([str(release_binary("lkmrl-simulator")), "--domain-id", str(domain_id), "--loopback-only",
                          "-p", "wait_for_subscribers:=2", "-p", "start_timeout_s:=1.0"],
                         capture_output=True, text=True, timeout=30)
    took = time.monotonic() - t0
    assert out.returncode == 1, (out.returncode, out.stdout, out.stderr)
    assert "gave up after 1 s waiting for peers: 0/2 observation subscribers" in out.stderr, out.stderr
    assert took < 10, took


def test_set_parameters_is_refused_with_the_reason(node_procs, ros, domain_id, node_models):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParameters

    node_procs("lkmrl-policy", domain_id, models=node_models)
    client = ros.node.create_client(SetParameters, "/lkmrl/policy/set_parameters")
    wait_service(client, 15, "set_parameters")
    value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=0.5)
    fut = client.call_async(SetParameters.Request(parameters=[Parameter(name="cola.alpha", value=value)]))
    ros.wait_for(fut.done, 10, "set_parameters reply")
    r = fut.result().results[0]
    assert not r.successful and "read at start-up" in r.reason and "-p cola.alpha:=" in r.reason, r
    get = ros.node.create_client(GetParameters, "/lkmrl/policy/get_parameters")
    wait_service(get, 10, "get_parameters")
    fut = get.call_async(GetParameters.Request(names=["cola.alpha"]))
    ros.wait_for(fut.done, 10, "get_parameters reply")
    assert fut.result().values[0].double_value == 0.001, "unchanged (config/nodes.yaml)"


def test_a_non_utf8_argument_is_refused_with_exit_2():
    for binary in ("lkmrl-simulator", "lkmrl-inference", "lkmrl-policy"):
        out = subprocess.run([release_binary(binary), b"--namespace", b"\xff\xfe"], capture_output=True, timeout=20)
        err = out.stderr.decode(errors="replace")
        assert out.returncode == 2, (binary, out.returncode, err)
        assert "is not valid UTF-8" in err and "panicked" not in err, (binary, err)
