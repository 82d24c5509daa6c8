"""Baseline for the node-suite latency benchmark: an rclpy "policy" doing the
same job as lkmrl-policy with COLA off — observation → safety check → the
same actor forward pass (numpy, weights read from the same safetensors
file) → greedy action → ControlCommand — so the only difference to our node
is the runtime (rclpy + Fast DDS + Python vs Rust + rustdds).

    ~/.cache/lkmrl/venv/bin/python nodes/benches/rclpy_relay.py MODEL_STEM [--domain-id N]

Runs until SIGINT/SIGTERM. Same topics and QoS (RELIABLE, VOLATILE,
KEEP_LAST 10) as the nodes; ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import rclpy  # noqa: E402

# This tree's lkmrl_msgs build (tests/lkmrl_msgs_env.py), before it is imported.
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
import lkmrl_msgs_env  # noqa: E402

lkmrl_msgs_env.activate()
from lkmrl_msgs.msg import ControlCommand, Observation  # noqa: E402

FIELDS = [
    "car_distance_to_destination", "ped_distance_to_far_curb", "car_speed", "ped_speed",
    "car_action", "ped_action", "prev_car_distance_to_destination", "prev_ped_distance_to_far_curb",
    "prev_car_speed", "prev_ped_speed", "prev_car_action", "prev_ped_action",
]


def load_safetensors(path: str) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        assert info["dtype"] == "F32", (name, info["dtype"])
        a, b = info["data_offsets"]
        out[name] = np.frombuffer(data[8 + n + a:8 + n + b], dtype="<f4").reshape(info["shape"])
    return out


class Actor:
    def __init__(self, stem: str):
        t = load_safetensors(stem + ".safetensors")
        self.mean, self.std = t["norm.mean"], t["norm.std"]
        self.layers = [(t[f"actor.{l}.weight"], t[f"actor.{l}.bias"]) for l in ("fc1", "fc2", "out")]

    def probabilities(self, x: np.ndarray) -> np.ndarray:
        h = (x - self.mean) / self.std
        for i, (w, b) in enumerate(self.layers):
            h = w @ h + b
            if i < 2:
                h = np.maximum(h, 0.0)
        z = np.exp(h - h.max())
        return z / z.sum()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0")))
    ap.add_argument("--namespace", default="/lkmrl")
    args = ap.parse_args()
    actor = Actor(args.model)
    rclpy.init(domain_id=args.domain_id)
    node = rclpy.create_node("rclpy_relay", namespace=args.namespace)
    pub = node.create_publisher(ControlCommand, "control_command", 10)

    def on_obs(msg: Observation) -> None:
        t0 = time.perf_counter()
        x = np.array([getattr(msg, f) for f in FIELDS], dtype=np.float32)
        cmd = ControlCommand()
        cmd.header = msg.header
        cmd.episode_id, cmd.step = msg.episode_id, msg.step
        if not np.isfinite(x).all():
            cmd.action, cmd.brake, cmd.safety_override = -1, 1.0, True
            cmd.action_probabilities = [1.0, 0.0, 0.0]
            cmd.override_reason = "non-finite observation"
        else:
            p = actor.probabilities(x)
            a = int(np.argmax(p)) - 1
            cmd.action = a
            cmd.throttle = 1.0 if a == 1 else 0.0
            cmd.brake = 1.0 if a == -1 else 0.0
            cmd.action_probabilities = [float(v) for v in p]
        cmd.decision_latency_us = (time.perf_counter() - t0) * 1e6
        pub.publish(cmd)

    node.create_subscription(Observation, "observation", on_obs, 10)
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
