# CPNCO-50: Car-to-Pedestrian Nearside Child Obstructed, impact at 50 % of the car's width.
# Source: Euro NCAP Test Protocol – AEB/LSS VRU systems v4.5.1 (February 2024), scenario CPNCO-50;
# parameters as encoded in vectorgrp/OSC-NCAP-scenarios, OpenSCENARIO/NCAP/AEB_VRU_2023/NCAP_AEB_VRU_CPNCO_2023.xosc and Variations/NCAP_AEB_VRU_CPNCO-50_Variation_2023.xosc (child 0.298 m wide, 5 km/h, 4 m lateral start, 1 m to reach its speed, behind two parked cars, 10-60 km/h).
# Encoding version 1 (see `test.version`); the rules are in docs/protocol.md.
test:
  name: CPNCO-50
  version: 1
  source: "Euro NCAP Test Protocol – AEB/LSS VRU systems v4.5.1 (February 2024), CPNCO-50"
  speeds_kmh: [10, 15, 20, 25, 30, 35, 40, 45, 50, 55, 60]
  impact_share: 0.5
  lead_time_s: 2.0
dt: 0.05
horizon: 2400           # 120 s
car:
  # The test car (docs/protocol.md, "The test car"): the SPEC's body, a top
  # speed above every test speed, AEB-strength full braking.
  length: 4.5
  width: 1.8
  lane_center_y: -1.75
  start_x: 0.0
  destination_x: 180.0
  min_speed: 0.0
  max_speed: 22.5       # m/s (81 km/h)
  acceleration: 2.5     # m/s²
  braking: 9.0          # m/s², full braking
  # initial_speed_min/max: set to the test speed for each run
pedestrian:
  crossing_x: 150.0     # the networks' frame: 30 m before the destination (docs/protocol.md)
  start_y: -5.75
  goal_y: 5.0
  acceleration: 1.0
  start_delay_max: 0.0
pedestrians:
  - model: walk_5kmh
    motion: {crossing: {x: 120.0, from: near}}
    radius: 0.15
occluders:
  # Two parked cars on the near side, 1 m from the car's side (J), 1 m
  # apart (I); the child crosses 1 m past the nearer car's front (I).
  - {x_min: 109.116, x_max: 113.534, y_min: -5.47, y_max: -3.65}   # larger car, 4.418 m
  - {x_min: 114.534, x_max: 118.85, y_min: -5.47, y_max: -3.65}    # smaller car, 4.316 m
