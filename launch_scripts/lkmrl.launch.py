"""ROS 2 launch file for the LK-MRL node suite.

For users with a ROS 2 installation (`ros2 launch`); it cannot be run in
this repository's own test environment (the ROS 2 wheels used there have no
`launch`/`ros2cli`), so it is not exercised by the tests — run_nodes.sh is
the tested equivalent. The node binaries are plain cargo builds, not ament
packages, so they are started with ExecuteProcess and ROS 2 arguments
(`--ros-args -r __ns:=... --params-file ...`), which they understand.

    cargo build --release -p lkmrl-nodes
    ros2 launch launch_scripts/lkmrl.launch.py                      # all three
    ros2 launch launch_scripts/lkmrl.launch.py with_simulator:=false
    ros2 launch launch_scripts/lkmrl.launch.py params_file:=my.yaml namespace:=/car1 domain_id:=7
    ros2 launch launch_scripts/lkmrl.launch.py with_simulator:=false autostart:=false
    ros2 lifecycle set /lkmrl/policy configure && ros2 lifecycle set /lkmrl/policy activate

Inference and policy are managed (lifecycle) nodes: with autostart (the
default) each configures and activates itself at start, as Nav2's lifecycle
manager would; with autostart:=false they wait unconfigured for
`ros2 lifecycle set` (or any lifecycle manager). The simulator is unmanaged.

Arguments: params_file (default config/nodes.yaml), extra_params_file
(applied after it; default none), namespace (/lkmrl), bin_dir
(target/release), with_simulator (true), domain_id ('' = $ROS_DOMAIN_ID),
loopback_only (false), log_level (info), autostart (true). When the
simulator finishes its episodes the whole launch shuts down. Each node gets
the DDS Security enclave <namespace>/<node> (`--enclave`), used when
ROS_SECURITY_ENABLE=true with ROS_SECURITY_KEYSTORE (docs/security.md).
"""

import os

from launch import LaunchDescription
from launch.actions import (
    DeclareLaunchArgument,
    EmitEvent,
    ExecuteProcess,
    OpaqueFunction,
    RegisterEventHandler,
)
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

ARGUMENTS = {
    "params_file": (os.path.join(REPO, "config", "nodes.yaml"), "ROS 2 parameter file of the three nodes"),
    "extra_params_file": ("", "a second parameter file applied after params_file"),
    "namespace": ("/lkmrl", "namespace of the nodes and their topics"),
    "bin_dir": (os.path.join(REPO, "target", "release"), "where lkmrl-simulator/inference/policy are"),
    "with_simulator": ("true", "also start the simulator (false: drive inference + policy yourself)"),
    "domain_id": ("", "DDS domain; empty = $ROS_DOMAIN_ID (else 0)"),
    "loopback_only": ("false", "loopback-only DDS participants"),
    "log_level": ("info", "log filter of the nodes' stdout"),
    "autostart": ("true", "inference + policy configure and activate themselves (false: wait for ros2 lifecycle)"),
}


def _truthy(value: str) -> bool:
    return value.strip().lower() in ("1", "true", "yes", "on")


def _nodes(context, *_args, **_kwargs):
    arg = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    ros_args = ["--ros-args", "-r", f"__ns:={arg['namespace']}", "--params-file", arg["params_file"]]
    if arg["extra_params_file"]:
        ros_args += ["--params-file", arg["extra_params_file"]]
    ros_args += ["--log-level", arg["log_level"]]
    options = ["--loopback-only"] if _truthy(arg["loopback_only"]) else []
    env = {"ROS_DOMAIN_ID": arg["domain_id"]} if arg["domain_id"] else {}

    def node(binary: str, name: str, extra: list[str] = ()) -> ExecuteProcess:
        enclave = ["--enclave", f"{arg['namespace'].rstrip('/')}/{name}"]
        return ExecuteProcess(
            cmd=[os.path.join(arg["bin_dir"], binary), *options, *ros_args, *enclave, *extra],
            cwd=REPO,  # model paths in the parameter file are relative to the repository
            name=name,
            output="screen",
            additional_env=env,
            sigterm_timeout="5",
        )

    managed = ["-p", f"autostart:={'true' if _truthy(arg['autostart']) else 'false'}"]
    actions = [node("lkmrl-inference", "inference", managed), node("lkmrl-policy", "policy", managed)]
    if _truthy(arg["with_simulator"]):
        simulator = node("lkmrl-simulator", "simulator")
        actions.append(simulator)
        actions.append(
            RegisterEventHandler(
                OnProcessExit(target_action=simulator, on_exit=[EmitEvent(event=Shutdown(reason="simulator finished"))])
            )
        )
    return actions


def generate_launch_description() -> LaunchDescription:
    declared = [DeclareLaunchArgument(name, default_value=default, description=doc)
                for name, (default, doc) in ARGUMENTS.items()]
    return LaunchDescription([*declared, OpaqueFunction(function=_nodes)])
