"""One run of the node suite over a lossy, delayed loopback, inside the fresh
network namespace it is started in (tests/test_load.py starts it with
`unshare -n`): brings `lo` up, makes every packet on it wait `--delay-ms`
and drops `--loss` of them (tests/lossy_loopback.py, a process of its
own), starts inference,
policy and a simulator in `--mode` lockstep or realtime for `--episodes`,
with an rclpy echo of observations and commands, and writes a JSON report:
the simulator's summary, the wall time, the largest gap between two
observations, and per step the commanded and the applied action.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from conftest import T_CMD, T_OBS, NodeProcess, Rclpy  # noqa: E402

DEEP = ("-p", "qos_depth:=2000")  # the echo must hear every sample despite the loss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("lockstep", "realtime"), required=True)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--loss", type=float, default=0.05)
    ap.add_argument("--delay-ms", type=float, default=20.0)
    ap.add_argument("--models", type=Path, required=True)
    ap.add_argument("--domain-id", type=int, default=7)
    ap.add_argument("--log-dir", type=Path, required=True)
    ap.add_argument("--timeout-s", type=float, default=120.0)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    subprocess.run(["ip", "link", "set", "lo", "up", "multicast", "on"], check=True)
    subprocess.run(["ip", "route", "add", "224.0.0.0/4", "dev", "lo"], check=True)
    link = subprocess.Popen([sys.executable, str(Path(__file__).with_name("lossy_loopback.py")), "--loss",
                             str(a.loss), "--delay-ms", str(a.delay_ms), "--seed", str(a.domain_id)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
    if link.stdout.readline().strip() != "ready":
        sys.exit("the lossy loopback did not start")
    from lkmrl_msgs.msg import ControlCommand, Observation

    ros = Rclpy(a.domain_id, name=f"lossy_echo_{a.mode}")
    procs = []
    try:
        observations = ros.subscribe(Observation, T_OBS, qos=2000)
        ros.subscribe(ControlCommand, T_CMD, qos=2000)
        procs += [NodeProcess("lkmrl-inference", a.domain_id, a.log_dir, *DEEP, models=a.models),
                  NodeProcess("lkmrl-policy", a.domain_id, a.log_dir, *DEEP, models=a.models)]
        for p in procs:
            p.wait_log(r"node /lkmrl/\w+ up", timeout=30)
        summary = a.log_dir / f"summary-{a.mode}.json"
        sim = NodeProcess("lkmrl-simulator", a.domain_id, a.log_dir, *DEEP, "-p", f"mode:={a.mode}",
                          "-p", f"episodes:={a.episodes}", "-p", "wait_for_subscribers:=3",
                          "-p", "status_period_steps:=0", "--summary-json", str(summary),
                          models=a.models, name=f"simulator-{a.mode}")
        procs.append(sim)
        started = time.monotonic()
        rc = sim.wait(timeout=a.timeout_s)
        wall = time.monotonic() - started
        time.sleep(1.0)  # the echo hears the last repairs
        obs = ros.timed(T_OBS)
        cmds = {(c.episode_id, c.step): c.action for c in ros.messages(T_CMD)}
        gaps = [t1 - t0 for (t0, _), (t1, _) in zip(obs, obs[1:])]
        # The link is healthy again before anything is torn down.
        link.send_signal(signal.SIGTERM)
        link_stats = json.loads(link.communicate(timeout=10)[0])
        steps = []
        for (_, prev), (_, cur) in zip(obs, obs[1:]):
            if cur.episode_id == prev.episode_id and cur.step == prev.step + 1:
                steps.append([prev.episode_id, prev.step, cmds.get((prev.episode_id, prev.step)), int(cur.car_action)])
        report = {
            "mode": a.mode, "rc": rc, "wall_s": wall, **link_stats,
            "max_observation_gap_s": max(gaps, default=None), "observations_heard": len(obs),
            "commands_heard": len(cmds), "steps": steps,
            "summary": json.loads(summary.read_text()) if summary.exists() else None,
            "policy_log_tail": procs[1].log()[-2000:],
        }
        a.out.write_text(json.dumps(report))
    finally:
        for p in procs:
            p.stop()
        if link.poll() is None:
            link.kill()
        ros.close()


if __name__ == "__main__":
    main()
