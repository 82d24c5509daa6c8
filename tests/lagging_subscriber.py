"""A subscriber that lags: an rclpy node subscribed (RELIABLE, KEEP_LAST 10,
rclpy's defaults) to the commands and beliefs, which does not spin until a
line arrives on stdin, then spins for `--spin-s` seconds and prints what it
received as JSON: `{"commands": [[episode, step], ...], "beliefs": [...]}`.
Prints `matched` once both publishers are seen. Used by tests/test_load.py.

    python tests/lagging_subscriber.py --domain-id 140 --spin-s 5
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import lkmrl_msgs_env  # this script's directory (tests/) is first on sys.path
import rclpy

lkmrl_msgs_env.activate()  # this tree's lkmrl_msgs build, before it is imported

from lkmrl_msgs.msg import ControlCommand, PedestrianBelief  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--domain-id", type=int, required=True)
    ap.add_argument("--spin-s", type=float, default=5.0)
    a = ap.parse_args()
    rclpy.init(domain_id=a.domain_id)
    node = rclpy.create_node("lagging_subscriber")
    got = {"commands": [], "beliefs": []}
    node.create_subscription(ControlCommand, "/lkmrl/control_command",
                             lambda m: got["commands"].append([m.episode_id, m.step]), 10)
    node.create_subscription(PedestrianBelief, "/lkmrl/pedestrian_belief",
                             lambda m: got["beliefs"].append([m.episode_id, m.step]), 10)
    deadline = time.monotonic() + 30
    while not (node.count_publishers("/lkmrl/control_command") and node.count_publishers("/lkmrl/pedestrian_belief")):
        if time.monotonic() > deadline:
            sys.exit("no command or belief publisher within 30 s")
        time.sleep(0.05)  # graph queries need no spinning
    print("matched", flush=True)
    sys.stdin.readline()  # lagging: no callback runs until told
    end = time.monotonic() + a.spin_s
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.01)
    print(json.dumps(got), flush=True)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
