"""ROS 2 launch file: the LK-MRL inference and policy nodes behind
lkmrl-vehicle-bridge, for a vehicle stack (docs/vehicle.md).

Like lkmrl.launch.py it needs a ROS 2 installation (`ros2 launch`) and is
not run by this repository's tests (the wheels used there have no
`launch`); tests/test_vehicle.py starts the same three processes with the
same arguments. The binaries are plain cargo builds started with
ExecuteProcess and ROS 2 arguments.

    cargo build --release -p lkmrl-nodes
    ros2 launch launch_scripts/vehicle_autoware.launch.py
    ros2 launch launch_scripts/vehicle_carla.launch.py role_name:=hero

Arguments: stack (autoware | carla), role_name (CARLA, default ego_vehicle),
params_file (config/nodes.yaml), bridge_params_file
(config/vehicle_bridge.yaml), scenario_file (the road constants and car
parameters; '' = SPEC defaults), bin_dir (target/release), domain_id
('' = $ROS_DOMAIN_ID), log_level (info).
"""

import os

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
from launch.substitutions import LaunchConfiguration

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

ARGUMENTS = {
    "stack": ("autoware", "autoware (Autoware's topics and messages) or carla (CARLA ROS bridge)"),
    "role_name": ("ego_vehicle", "CARLA role name of the ego vehicle"),
    "params_file": (os.path.join(REPO, "config", "nodes.yaml"), "parameters of inference and policy"),
    "bridge_params_file": (os.path.join(REPO, "config", "vehicle_bridge.yaml"), "parameters of the bridge"),
    "scenario_file": ("", "scenario YAML: road constants and car parameters ('' = SPEC defaults)"),
    "bin_dir": (os.path.join(REPO, "target", "release"), "where the lkmrl binaries are"),
    "domain_id": ("", "DDS domain; empty = $ROS_DOMAIN_ID (else 0)"),
    "log_level": ("info", "log filter of the nodes' stdout"),
}


def bridge_arguments(stack: str, role: str) -> list[str]:
    """Parameters and remappings of the bridge for `stack`."""
    if stack == "autoware":
        # The defaults are Autoware's topics: odometry, PredictedObjects, Control.
        return []
    if stack == "carla":
        carla = f"/carla/{role}"
        # CARLA publishes derived_object_msgs/ObjectArray on {carla}/objects;
        # the bridge reads vision_msgs/Detection3DArray, so a converter must
        # publish {carla}/detections (not shipped here, docs/vehicle.md).
        return [
            "-p", "objects_type:=vision", "-p", "output_type:=ackermann",
            "-r", f"/localization/kinematic_state:={carla}/odometry",
            "-r", f"/perception/object_recognition/objects:={carla}/detections",
            "-r", f"/ackermann_cmd:={carla}/ackermann_cmd_stamped",
        ]
    raise ValueError(f"stack must be autoware or carla, got {stack!r}")


def _nodes(context, *_args, **_kwargs):
    arg = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    env = {"ROS_DOMAIN_ID": arg["domain_id"]} if arg["domain_id"] else {}
    common = ["--log-level", arg["log_level"], "-p", f"scenario_file:={arg['scenario_file']}"]

    def node(binary: str, name: str, params_file: str, extra: list[str] = ()) -> ExecuteProcess:
        return ExecuteProcess(
            cmd=[os.path.join(arg["bin_dir"], binary), "--ros-args", "--params-file", params_file,
                 *common, *extra],
            cwd=REPO,
            name=name,
            output="screen",
            additional_env=env,
            sigterm_timeout="5",
        )

    return [
        node("lkmrl-inference", "inference", arg["params_file"]),
        node("lkmrl-policy", "policy", arg["params_file"]),
        node("lkmrl-vehicle-bridge", "vehicle_bridge", arg["bridge_params_file"],
             bridge_arguments(arg["stack"], arg["role_name"])),
    ]


def generate_launch_description() -> LaunchDescription:
    declared = [DeclareLaunchArgument(name, default_value=default, description=doc)
                for name, (default, doc) in ARGUMENTS.items()]
    return LaunchDescription([*declared, OpaqueFunction(function=_nodes)])
