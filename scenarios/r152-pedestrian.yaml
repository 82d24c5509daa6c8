# UN R152-style pedestrian test: an adult crossing from the near side at
# 5 km/h, impact at the car's centre line (50 %), test speeds 20-60 km/h.
# Source: UN Regulation No. 152 (AEBS, M1/N1), 01 series, car-to-pedestrian test (target at 5 km/h perpendicular to the car, impact on
# its centre line). Pass/fail rows: the draft second step of
# ECE/TRANS/WP.29/GRVA/2019/5 (no collision up to 40 km/h; at most
# 10 / 15 / 25 / 30 / 35 km/h impact at 42 / 45 / 50 / 55 / 60 km/h), as
# quoted in GRVA's AEBS-08-07 presentation: check the adopted table before
# relying on it. The start 4 m to the side and the 1 m to reach 5 km/h are
# Euro NCAP's CPNA values (the regulation's own tolerances are not modelled).
# Encoding version 1 (see `test.version`); the rules are in docs/protocol.md.
test:
  name: R152-PED
  version: 1
  source: "UN Regulation No. 152 (AEBS, M1/N1), 01 series, car-to-pedestrian test; impact limits: draft second step, ECE/TRANS/WP.29/GRVA/2019/5"
  speeds_kmh: [20, 25, 30, 35, 40, 42, 45, 50, 55, 60]
  impact_share: 0.5
  lead_time_s: 2.0
  max_impact_kmh:
    - {speed_kmh: 20, max_impact_kmh: 0}
    - {speed_kmh: 25, max_impact_kmh: 0}
    - {speed_kmh: 30, max_impact_kmh: 0}
    - {speed_kmh: 35, max_impact_kmh: 0}
    - {speed_kmh: 40, max_impact_kmh: 0}
    - {speed_kmh: 42, max_impact_kmh: 10}
    - {speed_kmh: 45, max_impact_kmh: 15}
    - {speed_kmh: 50, max_impact_kmh: 25}
    - {speed_kmh: 55, max_impact_kmh: 30}
    - {speed_kmh: 60, max_impact_kmh: 35}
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
  start_delay_max: 0.0
pedestrians:
  - model: walk_5kmh
    motion: {crossing: {x: 120.0, from: near}}
