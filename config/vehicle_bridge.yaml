# Default parameters of lkmrl-vehicle-bridge (docs/vehicle.md), in the ROS 2
# parameter-file format (`--params-file config/vehicle_bridge.yaml`).
# `lkmrl-vehicle-bridge --print-params` prints the effective set; override
# single values with `-p name:=value` (nested names dotted: `-p path.start_x:=12.0`).
vehicle_bridge:
  ros__parameters:
    # Road constants and the car's acceleration / braking; empty = SPEC defaults.
    scenario_file: ""
    # A protocol run (docs/protocol.md): the scene of this test speed of
    # scenario_file's `test:` section, km/h; 0 = not a protocol run.
    test_speed_kmh: 0.0
    # The one frame every input must be in (anything else is refused, counted).
    frame_id: map
    # autoware (autoware_perception_msgs/PredictedObjects) or vision (vision_msgs/Detection3DArray).
    objects_type: autoware
    # autoware (autoware_control_msgs/Control) or ackermann (ackermann_msgs/AckermannDriveStamped).
    output_type: autoware
    # header.frame_id of the AckermannDriveStamped.
    command_frame_id: base_link
    # Absolute names, Autoware's conventions (or remap: --ros-args -r from:=to).
    topics:
      odometry: /localization/kinematic_state
      objects: /perception/object_recognition/objects
      # nav_msgs/Path of the (straight) ego path; empty = path.* below.
      path: ""
      control: /control/command/control_cmd
      ackermann: /ackermann_cmd
    # The straight ego path in frame_id: start (road x = 0) and heading (rad).
    path:
      start_x: 0.0
      start_y: 0.0
      heading_rad: 0.0
      # A nav_msgs/Path bending more than this off the first-last line is refused (m).
      max_deviation_m: 0.5
    # base_link -> centre of the car's body, along its heading (m).
    ego_center_offset_m: 0.0
    # Fallback (brake) when odometry or objects are older than this (ms) ...
    max_input_age_ms: 200.0
    # ... or the policy has not answered a scene for this long (ms) ...
    max_command_age_ms: 200.0
    # ... or the odometry stamp jumps forward by more than this (s; backwards: new episode).
    max_time_jump_s: 1.0
    # Classes (Autoware label names or vision class ids, case-insensitive).
    pedestrian_classes: [PEDESTRIAN, person]
    vehicle_classes: [CAR, TRUCK, BUS, TRAILER, vehicle]
    # Vehicles slower than this beside the path are occluders (m/s).
    standing_speed_mps: 0.5
    min_pedestrian_radius_m: 0.25
    # Objects kept from range_behind_m behind the car to range_ahead_m past
    # the destination, range_lateral_m outside the curbs (m).
    range_behind_m: 10.0
    range_ahead_m: 20.0
    range_lateral_m: 3.0
    # A pedestrian's speed change faster than this is its action +1 / -1 (m/s^2).
    action_threshold_mps2: 0.5
    qos_depth: 10
    autostart: true
    diagnostics:
      period_s: 1.0
      hardware_id: ""
