"""lkmrl-vehicle-bridge over DDS with an rclpy "vehicle".

The vehicle publishes real nav_msgs/Odometry and an object list
(autoware_perception_msgs/PredictedObjects, or vision_msgs/Detection3DArray
on CARLA-style remapped topics) of a drive with a pedestrian stepping into
the path, and drives on the autoware_control_msgs/Control (or
ackermann_msgs/AckermannDriveStamped) it gets back through bridge,
inference and policy; the car must not hit the pedestrian. Without a
policy, rclpy plays the policy: stale odometry makes the bridge brake and
report on /diagnostics, and fresh data recovers; odometry in another frame
is refused.

The same drive, written as a bag by the rosbags library alone (the
vehicle's own message types, rclpy's CDR, a rosbags typestore built from
msgs/upstream/), replays through `lkmrl-bag eval`: the vehicle bridge's core
builds the same scenes offline and the replayed vehicle commands equal the
ones the vehicle got.

Lock-step in simulated time: each 50 ms step is published once the
previous one was answered, so a loaded machine slows the test, not the
car. Geometry: the ego path starts at map (0, 0) heading +x (the bridge's
default), so road x = map x and road y = lane_center_y (-1.75) + map y.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest
from conftest import REPO_ROOT, RUST_SIDE_MATCH_S, start_core
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from test_bags import bag_exe, run  # noqa: F401

import lkmrl_msgs_env

lkmrl_msgs_env.activate_upstream()

from ackermann_msgs.msg import AckermannDriveStamped  # noqa: E402
from autoware_control_msgs.msg import Control  # noqa: E402
from autoware_perception_msgs.msg import (  # noqa: E402
    ObjectClassification,
    PredictedObject,
    PredictedObjects,
)
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from lkmrl_msgs.msg import ControlCommand, Observation, Scene  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from vision_msgs.msg import Detection3D, Detection3DArray, ObjectHypothesisWithPose  # noqa: E402

DT = 0.05
LANE_Y = -1.75
CAR_LENGTH, CAR_WIDTH, BRAKING, ACCELERATION = 4.5, 1.8, 5.0, 2.5
# The scenario's pedestrian (radius 0.3 m): the bridge also publishes the
# 12-value observation, which describes only that one.
PED_X, PED_RADIUS, PED_SPEED = 30.0, 0.3, 1.4
T0 = 1.0
STATUS = "lkmrl_vehicle_bridge: vehicle"


def stamp(msg, t: float) -> None:
    msg.sec = int(math.floor(t))
    msg.nanosec = int(round((t - math.floor(t)) * 1e9)) % 1_000_000_000


def odometry(t: float, x: float, v: float, frame: str = "map") -> Odometry:
    o = Odometry()
    stamp(o.header.stamp, t)
    o.header.frame_id = frame
    o.child_frame_id = "base_link"
    o.pose.pose.position.x = x
    o.pose.pose.orientation.w = 1.0
    o.twist.twist.linear.x = v
    return o


def predicted(t: float, ped_y: float, ped_vy: float) -> PredictedObjects:
    """The pedestrian at map (PED_X, ped_y) walking +y (its heading, so its
    own-frame twist is +x), and a bicycle far off the road (dropped)."""
    msg = PredictedObjects()
    stamp(msg.header.stamp, t)
    msg.header.frame_id = "map"
    for uuid, label, x, y in ((1, ObjectClassification.PEDESTRIAN, PED_X, ped_y),
                              (2, ObjectClassification.BICYCLE, 10.0, 40.0)):
        o = PredictedObject()
        o.object_id.uuid = [uuid] * 16
        o.existence_probability = 1.0
        c = ObjectClassification()
        c.label, c.probability = label, 0.9
        o.classification = [c]
        pose = o.kinematics.initial_pose_with_covariance.pose
        pose.position.x, pose.position.y = x, y
        pose.orientation.z, pose.orientation.w = math.sin(math.pi / 4), math.cos(math.pi / 4)
        o.kinematics.initial_twist_with_covariance.twist.linear.x = ped_vy
        o.shape.dimensions.x = o.shape.dimensions.y = 2 * PED_RADIUS
        msg.objects.append(o)
    return msg


def detections(t: float, ped_y: float, _ped_vy: float) -> Detection3DArray:
    msg = Detection3DArray()
    stamp(msg.header.stamp, t)
    msg.header.frame_id = "map"
    d = Detection3D()
    d.header = msg.header
    d.id = "walker-17"
    h = ObjectHypothesisWithPose()
    h.hypothesis.class_id, h.hypothesis.score = "person", 0.9
    d.results = [h]
    d.bbox.center.position.x, d.bbox.center.position.y = PED_X, ped_y
    d.bbox.center.orientation.w = 1.0
    d.bbox.size.x = d.bbox.size.y = 2 * PED_RADIUS
    msg.detections = [d]
    return msg


def forwards(cmd, action: int, v: float) -> bool:
    """A vehicle command of the policy's `action` at speed `v` (acceleration
    and, for BRAKE, the target speed; the bridge's own brake targets 0)."""
    accel = {ControlCommand.ACCELERATE: ACCELERATION, ControlCommand.CRUISE: 0.0, ControlCommand.BRAKE: -BRAKING}
    if isinstance(cmd, Control):
        a, target = cmd.longitudinal.acceleration, cmd.longitudinal.velocity
    else:
        a, target = math.copysign(cmd.drive.acceleration, accel[action]), cmd.drive.speed
    brake_ok = action != ControlCommand.BRAKE or abs(target - max(v - BRAKING * DT, 0.0)) < 1e-4
    return abs(a - accel[action]) < 1e-6 and brake_ok


def collides(car_x: float, ped_y_road: float) -> bool:
    """The car's body (a box on its lane) and the pedestrian's disk overlap."""
    dx = max(abs(PED_X - car_x) - CAR_LENGTH / 2, 0.0)
    dy = max(abs(ped_y_road - LANE_Y) - CAR_WIDTH / 2, 0.0)
    return math.hypot(dx, dy) < PED_RADIUS


def drive(ros, node_procs, domain, node_models, *, vision: bool) -> dict:
    """Bridge + inference + policy; 90 steps of the drive. Returns what it saw."""
    topics = {"odom": "/localization/kinematic_state", "objects": "/perception/object_recognition/objects",
              "cmd": "/control/command/control_cmd"}
    # Lock-step on a loaded machine: a step may wait long for its answer;
    # staleness is tested on its own below.
    args = ["-p", "max_input_age_ms:=5000", "-p", "max_command_age_ms:=5000"]
    if vision:
        # The CARLA ROS bridge's names, by ros2-run-style remapping.
        topics = {"odom": "/carla/ego/odometry", "objects": "/carla/ego/objects",
                  "cmd": "/carla/ego/ackermann_cmd"}
        args += ["-p", "objects_type:=vision", "-p", "output_type:=ackermann", "--ros-args",
                "-r", f"/localization/kinematic_state:={topics['odom']}",
                "-r", f"/perception/object_recognition/objects:={topics['objects']}",
                "-r", f"/ackermann_cmd:={topics['cmd']}", "--"]
    start_core(node_procs, domain, node_models)
    bridge = node_procs("lkmrl-vehicle-bridge", domain, *args)
    cmd_type = AckermannDriveStamped if vision else Control
    vehicle_cmds = ros.subscribe(cmd_type, topics["cmd"])
    ros.subscribe(ControlCommand, "/lkmrl/control_command")
    ros.subscribe(DiagnosticArray, "/diagnostics")
    scenes = ros.subscribe(Scene, "/lkmrl/scene")
    ros.subscribe(Observation, "/lkmrl/observation")
    odom_pub = ros.publisher(Odometry, topics["odom"])
    objects_pub = ros.publisher(Detection3DArray if vision else PredictedObjects, topics["objects"])
    ros.wait_matched(odom_pub, 1, 60)
    ros.wait_matched(objects_pub, 1, 60)
    ros.wait_for(lambda: ros.node.count_subscribers("/lkmrl/scene") >= 2, 60, "inference and policy on scene")
    for topic in ("/lkmrl/control_command", topics["cmd"], "/lkmrl/scene", "/lkmrl/observation"):
        ros.wait_publishers(topic, 1, 60)
    # Matched on our side is not matched on the writer's: a Volatile sample
    # sent before is lost. Proof that the nodes' writers reach us: the
    # bridge's fallback brakes (it brakes until the first input) and every
    # node's /diagnostics report.
    ros.wait_for(lambda: len(ros.messages(topics["cmd"])) > 0, 30, "the bridge's fallback brake")
    ros.wait_for(lambda: {s.name.split(":")[0] for a in ros.messages("/diagnostics") for s in a.status}
                 >= {"lkmrl_policy", "lkmrl_inference", "lkmrl_vehicle_bridge"}, 30, "every node's /diagnostics")
    time.sleep(0.2)
    make_objects = detections if vision else predicted
    x, v = 0.0, 10.0
    ped_y = -3.25  # map y of the near curb (road y -5)
    trace = []
    published = []  # (drive time, topic, message) as the vehicle sent them
    for k in range(90):
        t = T0 + k * DT
        walking = k >= 10
        if walking:
            ped_y += PED_SPEED * DT
        n = len(ros.messages(topics["cmd"]))
        objects, odom = make_objects(t, ped_y, PED_SPEED if walking else 0.0), odometry(t, x, v)
        objects_pub.publish(objects)
        # Perception ahead of localization, as the bag's log times have it:
        # the bridge takes the objects before the odometry that makes the
        # step's scene (else the scene holds the previous objects, moved
        # to the odometry's stamp).
        time.sleep(0.02)
        odom_pub.publish(odom)
        published += [(t, topics["objects"], objects), (t, topics["odom"], odom)]
        ros.wait_for(lambda: any(m.step == k for m in ros.messages("/lkmrl/control_command")), 20,
                     f"the policy's command for step {k}")
        # The bridge's forwarding of the policy's command for this step (a
        # loaded machine may also see, first, a fallback brake still in
        # flight at step 0, or the previous command's plan action if the
        # answer took longer than a step).
        action = [m for m in ros.messages("/lkmrl/control_command") if m.step == k][-1].action

        def answers():
            return [c for c in ros.messages(topics["cmd"])[n:] if forwards(c, action, v)]
        ros.wait_for(lambda: answers(), 5, f"the vehicle command after step {k}")
        cmd = answers()[0]
        published.append((t, topics["cmd"], cmd))
        if vision:
            # Ackermann: the target speed, and the acceleration's magnitude.
            accel = math.copysign(cmd.drive.acceleration, cmd.drive.speed - v) if cmd.drive.speed != v else 0.0
            v = max(cmd.drive.speed, 0.0)
        else:
            accel = cmd.longitudinal.acceleration
            v = max(v + accel * DT, 0.0)
        x += v * DT
        trace.append((k, x, v, accel, ped_y + LANE_Y))
        assert not collides(x, ped_y + LANE_Y), f"collision at step {k}: car x {x:.2f}, trace {trace[-5:]}"
    return {"trace": trace, "scenes": ros.messages("/lkmrl/scene"), "cmds": ros.messages(topics["cmd"]),
            "observations": ros.messages("/lkmrl/observation"),
            "policy": ros.messages("/lkmrl/control_command"), "bridge": bridge, "published": published}


def upstream_typestore():
    """rosbags' ROS 2 store plus the upstream packages it lacks (Autoware,
    vision_msgs, ackermann_msgs, ...), from the definitions in msgs/upstream."""
    store = get_typestore(Stores.ROS2_KILTED)
    types = {}
    for f in sorted((REPO_ROOT / "msgs" / "upstream").glob("*/msg/*.msg")):
        name = f"{f.parent.parent.name}/msg/{f.stem}"
        if name not in store.fielddefs:
            types.update(get_types_from_msg(f.read_text(), name))
    store.register(types)
    return store


def write_drive_bag(path: Path, published) -> None:
    """The drive as a rosbag2 MCAP bag, written by rosbags: each message at
    its drive time (objects, odometry, then the vehicle's command 10 ms
    later), its CDR the bytes rclpy put on the wire."""
    store = upstream_typestore()
    connections = {}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for t, topic, msg in published:
            msgtype = type(msg).__module__.split(".")[0] + "/msg/" + type(msg).__name__
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            raw = serialize_message(msg)
            # rosbags reads what rclpy wrote (values, not bytes: Fast CDR
            # leaves alignment padding uninitialised).
            store.deserialize_cdr(raw, msgtype)
            lag = {Odometry: 1_000, Control: 10_000_000, AckermannDriveStamped: 10_000_000}.get(type(msg), 0)
            writer.write(connections[topic], int(round(t * 1e9)) + lag, raw)


def check_drive_bag(seen: dict, bag_exe: Path, models: Path, tmp_path: Path, extra=()) -> dict:
    """The drive's bag replays through lkmrl-bag eval: the bridge's core
    builds one scene per odometry, and the policy's replayed commands, turned
    into vehicle commands, are the ones the vehicle got (the same cores with
    the same parameters and seeds on the same inputs)."""
    bag = tmp_path / "drive"
    write_drive_bag(bag, seen["published"])
    out = tmp_path / "drive_eval"
    proc = run(bag_exe, "eval", bag, "--params-file", REPO_ROOT / "config" / "nodes.yaml",
               "--policy", models / "level1_car", "--pedestrian-model", models / "level1_pedestrian",
               "--cola-buffer", models / "cola_buffer.safetensors", *extra, "-o", out)
    assert "agreement with recorded vehicle commands: 100.0 %" in proc.stdout, proc.stdout + proc.stderr
    report = json.loads((out / "summary.json").read_text())
    d = report["drive"]
    steps = len(seen["trace"])
    assert d["bridge"]["odometry"] == d["bridge"]["objects"] == d["bridge"]["scenes"] == steps, d
    assert d["vehicle_commands_compared"] == d["vehicle_commands_agreeing"] == steps, d
    # The bridge braked on its own only before the first odometry, as live.
    assert d["bridge"]["fallbacks"] == 1 and d["fallback_commands"] >= 1, d
    [episode] = report["episodes"]
    assert episode["steps"] == steps and episode["shield_overrides"] > 0, episode
    live_brakes = sum(1 for c in seen["policy"] if c.action == ControlCommand.BRAKE)
    assert episode["decisions"][0] == live_brakes > 0, (episode["decisions"], live_brakes)
    assert "vehicle drive through the vehicle bridge's core" in (out / "report.md").read_text()
    return report


def check_drive(seen: dict) -> None:
    trace, scenes = seen["trace"], seen["scenes"]
    # The bridge projected the pedestrian onto the path: on its crossing
    # line, from the near curb, walking at its speed once it walks.
    walking = [s for s in scenes if s.step >= 12]
    assert walking and all(len(s.pedestrians) == 1 for s in walking), "one pedestrian per scene (bicycle dropped)"
    p = walking[-1].pedestrians[0]
    assert abs(p.x - PED_X) < 1e-3 and p.line == p.x and p.motion == 0, p
    assert abs(p.speed - PED_SPEED) < 0.05, p
    # One pedestrian on the scenario's crossing line (x 30), no occluders:
    # the 12-value observation of every scene too, d_c = 60 - x_c and
    # d_p = 5 - y_p (the SPEC's frame).
    observations = {(o.episode_id, o.step): o for o in seen["observations"]}
    assert len(observations) == len(scenes)
    for s in scenes[::10]:
        o = observations[(s.episode_id, s.step)]
        assert abs(o.car_distance_to_destination - (60.0 - s.car_x)) < 1e-3
        assert abs(o.ped_distance_to_far_curb - (5.0 - s.pedestrians[0].y)) < 1e-3
        assert o.car_speed == s.car_speed and o.ped_speed == s.pedestrians[0].speed
    # The pedestrian crossed the car's lane while the car was coming: it
    # braked (commanded -BRAKING).
    braked = [k for k, _x, _v, a, _y in trace if abs(a + BRAKING) < 1e-6]
    assert braked, "no brake command reached the vehicle"
    in_lane = [k for k, _x, _v, _a, y in trace if abs(y - LANE_Y) < CAR_WIDTH / 2 + PED_RADIUS]
    assert in_lane, "the drive must cover the pedestrian crossing the lane"
    # No collision (checked every step); and the car slowed down for it
    # (the shield lets it creep up to its stopping margin).
    slowest = min(v for k, _x, v, _a, _y in trace if k in in_lane)
    assert slowest < 3.0, f"still {slowest:.2f} m/s while the pedestrian was in the lane"
    assert any(c.safety_override for c in seen["policy"]), "the shield never had to act: the drive tests nothing"
    # Every step was the policy's: the one fallback is before the first input.
    assert seen["bridge"].log().count("braking on its own") == 1, seen["bridge"].log()[-2000:]


def test_autoware_drive_brakes_for_the_pedestrian(ros, node_procs, domain_id, node_models, bag_exe, tmp_path):
    seen = drive(ros, node_procs, domain_id, node_models, vision=False)
    check_drive(seen)
    cmd = seen["cmds"][-1]
    assert cmd.longitudinal.is_defined_acceleration and cmd.lateral.steering_tire_angle == 0.0
    check_drive_bag(seen, bag_exe, node_models, tmp_path)


def test_carla_style_drive_with_detections_and_ackermann(ros, node_procs, domain_id, node_models, bag_exe,
                                                        tmp_path):
    seen = drive(ros, node_procs, domain_id, node_models, vision=True)
    check_drive(seen)
    assert all(c.header.frame_id == "base_link" for c in seen["cmds"])
    # The CARLA names: the bridge's topic parameters name nothing here, the
    # types find the topics; the Ackermann type sets the comparison.
    check_drive_bag(seen, bag_exe, node_models, tmp_path, extra=("--bridge-param", "output_type:=ackermann"))


def bridge_alone(ros, node_procs, domain, *args):
    bridge = node_procs("lkmrl-vehicle-bridge", domain, "-p", "diagnostics.period_s:=0.2", *args)
    controls = ros.subscribe(Control, "/control/command/control_cmd")
    ros.subscribe(DiagnosticArray, "/diagnostics")
    scenes = ros.subscribe(Scene, "/lkmrl/scene")
    odom_pub = ros.publisher(Odometry, "/localization/kinematic_state")
    objects_pub = ros.publisher(PredictedObjects, "/perception/object_recognition/objects")
    policy_pub = ros.publisher(ControlCommand, "/lkmrl/control_command")
    for pub in (odom_pub, objects_pub, policy_pub):
        ros.wait_matched(pub, 1, 60)
    ros.wait_for(lambda: ros.node.count_publishers("/lkmrl/scene") >= 1, 60, "the bridge's scene writer")
    time.sleep(RUST_SIDE_MATCH_S)
    return bridge, controls, scenes, odom_pub, objects_pub, policy_pub


def vehicle_status(ros):
    statuses = [s for a in ros.messages("/diagnostics") for s in a.status if s.name == STATUS]
    return statuses[-1] if statuses else None


def test_stale_odometry_brakes_reports_and_recovers(ros, node_procs, domain_id):
    # A 1 s gap in odometry is staleness here, not a time jump.
    bridge, controls, scenes, odom_pub, objects_pub, policy_pub = bridge_alone(
        ros, node_procs, domain_id, "-p", "max_time_jump_s:=2.0")

    def healthy_step(k: int, t: float) -> None:
        objects_pub.publish(predicted(t, -3.25, 0.0))
        odom_pub.publish(odometry(t, 5.0 + k * 0.5, 10.0))
        ros.wait_for(lambda: any(s.step == k for s in ros.messages("/lkmrl/scene")), 10, f"scene {k}")
        scene = [s for s in ros.messages("/lkmrl/scene") if s.step == k][-1]
        answer = ControlCommand()
        answer.episode_id, answer.step, answer.action = scene.episode_id, k, ControlCommand.CRUISE
        n = len(ros.messages("/control/command/control_cmd"))
        policy_pub.publish(answer)
        # CRUISE forwarded: acceleration 0, velocity the current speed.
        ros.wait_for(lambda: any(c.longitudinal.acceleration == 0.0 and c.longitudinal.velocity == 10.0
                                 for c in ros.messages("/control/command/control_cmd")[n:]), 10,
                     f"the CRUISE of step {k} forwarded")

    for k in range(5):
        healthy_step(k, T0 + k * DT)
    # Odometry stops; objects keep coming for a second.
    stopped = time.monotonic()
    n = len(ros.messages("/control/command/control_cmd"))
    for i in range(20):
        objects_pub.publish(predicted(T0 + (5 + i) * DT, -3.25, 0.0))
        time.sleep(DT)
    fallback = [(r, c) for r, c in ros.timed("/control/command/control_cmd")[n:]
                if c.longitudinal.velocity == 0.0 and c.longitudinal.acceleration == -BRAKING]
    assert fallback, "no fallback brake while odometry was missing"
    # Within max_input_age_ms (200) + one 25 ms check + delivery.
    assert fallback[0][0] - stopped < 0.6, fallback[0][0] - stopped
    ros.wait_for(lambda: vehicle_status(ros) is not None and vehicle_status(ros).level == b"\x02", 5,
                 "an ERROR vehicle status")
    status = vehicle_status(ros)
    assert "odometry stale" in status.message, status.message
    values = {kv.key: kv.value for kv in status.values}
    # The fallbacks: before the first input, and this one.
    assert int(values["fallback_commands_total"]) >= 1 and int(values["fallbacks_total"]) >= 2
    bridge.wait_log(r"braking on its own \(fallback\): odometry stale")
    # Fresh odometry (and objects): scenes and forwarded commands again.
    for k in range(5, 8):
        healthy_step(k, T0 + (25 + k) * DT)
    bridge.wait_log(r"inputs fresh again")
    ros.wait_for(lambda: vehicle_status(ros).level == b"\x00", 5, "the vehicle status OK again")


def test_odometry_in_another_frame_is_refused(ros, node_procs, domain_id):
    bridge, controls, scenes, odom_pub, objects_pub, _policy = bridge_alone(ros, node_procs, domain_id)
    for k in range(10):
        objects_pub.publish(predicted(T0 + k * DT, -3.25, 0.0))
        odom_pub.publish(odometry(T0 + k * DT, 5.0, 10.0, frame="odom"))
        time.sleep(DT)
    ros.wait_for(lambda: vehicle_status(ros) is not None
                 and int({kv.key: kv.value for kv in vehicle_status(ros).values}["refused_frame_total"]) >= 10,
                 5, "10 refused odometry messages counted")
    status = vehicle_status(ros)
    assert status.level == b"\x02" and "no odometry yet" in status.message, status.message
    assert ros.messages("/lkmrl/scene") == [], "no scene from odometry in the wrong frame"
    assert all(c.longitudinal.velocity == 0.0 and c.longitudinal.acceleration == -BRAKING
               for c in ros.messages("/control/command/control_cmd")), "only fallback brakes"
    assert ros.messages("/control/command/control_cmd"), "the vehicle is told to brake, not left alone"
    bridge.wait_log(r"odometry in frame `odom`, expected `map`: refused")
