# A street scene for the node suite (the simulator's `scenario_file`; the
# scenario format of the sim crate with `pedestrians:` and `occluders:`,
# validated on load with the field named). Everything not listed keeps the
# SPEC's value: the car drives from x = 0 to x = 60 m in its lane centred
# at y = -1.75 m, the curbs are at y = -5 (the car's side) and y = +5.
#
# A pedestrian's motion is a one-key map: `{crossing: {x, from: near|far}}`
# or `{along: {x, y, direction: with_traffic|against_traffic}}`; `model` (a
# pedestrian model name) is optional.
#
# Three pedestrians and one parked van:
# - track 0 crosses from the far curb at x = 40 m; its model is the
#   episode's (the simulator's pedestrian_model / mix schedule);
# - track 1 waits behind a van parked on the car's side and steps out at
#   x = 29.6 m, walking at 5 km/h (level-0 type 2): hidden from the car's
#   front until it clears the van or the car gets close, so the shield
#   keeps room for a "phantom" at the van's edge all along;
# - track 2 walks along the car's lane ahead of it, with traffic, at 5 km/h
#   from x = 44 m: the car has to follow it until it has passed the
#   destination.
# launch_scripts/run_demo.sh runs a block of episodes of this scene after
# the single-pedestrian ones.

pedestrians:
  - motion: {crossing: {x: 40.0, from: far}}
  - model: level0_type2
    motion: {crossing: {x: 29.6, from: near}}
    start_delay: 1.0
  - model: level0_type2
    motion: {along: {x: 44.0, y: -1.75, direction: with_traffic}}
    initial_speed: 1.4
    start_delay: 0.0

occluders:
  # A parked van on the car's side, at the road's edge (half on the curb).
  - { x_min: 23.5, x_max: 29.0, y_min: -4.9, y_max: -3.2 }
