# CPLA-25: Car-to-Pedestrian Longitudinal Adult, 25 % of the car's width.
# Source: Euro NCAP Test Protocol – AEB/LSS VRU systems v4.5.1 (February 2024), scenario CPLA-25;
# parameters as encoded in vectorgrp/OSC-NCAP-scenarios, OpenSCENARIO/NCAP/AEB_VRU_2023/NCAP_AEB_VRU_CBLA_2023.xosc and
# Variations/NCAP_AEB_VRU_CPLA-25_Variation_2023.xosc (50-80 km/h) (adult walking along the lane in the car's
# direction, 5 km/h, 1 m to reach its speed then 10 m at it before the
# impact, offset to 25 % of the car's width).
# Encoding version 1 (see `test.version`); the rules are in docs/protocol.md.
test:
  name: CPLA-25
  version: 1
  source: "Euro NCAP Test Protocol – AEB/LSS VRU systems v4.5.1 (February 2024), CPLA-25"
  speeds_kmh: [50, 55, 60, 65, 70, 75, 80]
  impact_share: 0.25
  lead_time_s: 2.0
  walk_before_impact_m: 11.0
dt: 0.05
horizon: 2400           # 120 s
car:
  # The test car (docs/protocol.md, "The test car"): the SPEC's body, a top
  # speed above every test speed, AEB-strength full braking.
  length: 4.5
  width: 1.8
  lane_center_y: -1.75
  start_x: 0.0
  destination_x: 271.0
  min_speed: 0.0
  max_speed: 22.5       # m/s (81 km/h)
  acceleration: 2.5     # m/s²
  braking: 9.0          # m/s², full braking
  # initial_speed_min/max: set to the test speed for each run
pedestrian:
  crossing_x: 241.0     # the networks' frame: 30 m before the destination (docs/protocol.md)
  start_delay_max: 0.0
pedestrians:
  - model: walk_5kmh
    motion: {along: {x: 250.0, y: -2.2, direction: with_traffic}}
