# Progress and outcome of the current episode (published on `episode_status`).

# Outcome codes.
uint8 RUNNING=0
uint8 COLLISION=1
uint8 ARRIVED=2
uint8 TIMEOUT=3

# stamp = simulation time of the step reported.
std_msgs/Header header
# Episode and step reported (the last step when the episode has ended).
uint32 episode_id
uint32 step

# RUNNING while the episode goes on, else how it ended.
uint8 outcome
# Undiscounted return of the car so far this episode.
float32 car_return
# Undiscounted return of the pedestrian so far this episode.
float32 ped_return
# Time from episode start to the car's arrival (s); NaN unless outcome = ARRIVED.
float32 time_to_destination
# Mean car speed over the steps so far (m/s).
float32 mean_car_speed
# Closest car-pedestrian clearance seen so far this episode (m; 0 on collision).
float32 min_distance
# True pedestrian model, e.g. "level0_type2", "level1".
string pedestrian_model
# Steps whose control command did not arrive in time (lock-step timeout or real-time deadline).
uint32 missed_deadlines
# Commands of this episode with safety_override set (input gate or shield).
uint32 safety_overrides
# Of those, the safety shield's (override_kind SHIELD, ASSUMPTION_VIOLATION or NO_SAFE_ACTION).
uint32 shield_overrides
# Of those, the ones for a pedestrian observed outside the assumed bounds.
uint32 assumption_violations
# Commands of this episode decided on the uniform prior (stale or missing belief).
uint32 belief_fallback_steps
