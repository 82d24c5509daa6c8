# The car's longitudinal command (published on `control_command`).

# Action codes (same as the simulator's): +1 accelerate, 0 cruise, -1 brake.
int8 ACCELERATE=1
int8 CRUISE=0
int8 BRAKE=-1

# stamp = time of the observation this command answers.
std_msgs/Header header
# Episode and step of that observation.
uint32 episode_id
uint32 step

# Chosen action code: ACCELERATE, CRUISE or BRAKE.
int8 action
# Throttle pedal in [0, 1] (1 when action = ACCELERATE, else 0).
float32 throttle
# Brake pedal in [0, 1] (1 when action = BRAKE, else 0).
float32 brake
# Policy softmax over the actions, order BRAKE, CRUISE, ACCELERATE (sums to 1).
float32[3] action_probabilities
# COLA adaptation steps applied to the policy so far this episode.
uint32 cola_updates
# True when a safety rule replaced the policy's action (then action = BRAKE).
bool safety_override
# Why the override happened (e.g. "non-finite observation", "stale belief"); empty otherwise.
string override_reason
# Time from receiving the observation to publishing this command (microseconds).
float32 decision_latency_us
