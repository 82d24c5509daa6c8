"""The LK-MRL nodes behind lkmrl-vehicle-bridge on the CARLA ROS bridge's topics:
vehicle.launch.py with stack:=carla (docs/vehicle.md). Not run by the tests
(no ros2 launch in the test environment).

    ros2 launch launch_scripts/vehicle_carla.launch.py
"""

import os

from launch import LaunchDescription
from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource


def generate_launch_description() -> LaunchDescription:
    here = os.path.dirname(os.path.abspath(__file__))
    return LaunchDescription([
        IncludeLaunchDescription(
            PythonLaunchDescriptionSource(os.path.join(here, "vehicle.launch.py")),
            launch_arguments={"stack": "carla"}.items(),
        )
    ])
