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
# True when a safety rule replaced the policy's action: the input gate
# (action = BRAKE) or the safety shield (BRAKE, or ACCELERATE when the car is
# committed to clearing the crossing before a pedestrian can reach the lane).
bool safety_override
# Why the override happened, e.g. "shield: ACCELERATE would leave no way to stop
# before the crossing ...; braking"; a note on a stale belief otherwise; empty when none.
string override_reason

# What overrode the policy (override_kind).
uint8 OVERRIDE_NONE=0
uint8 OVERRIDE_INVALID_OBSERVATION=1
uint8 OVERRIDE_NON_FINITE_POLICY=2
uint8 OVERRIDE_SHIELD=3
uint8 OVERRIDE_ASSUMPTION_VIOLATION=4
uint8 OVERRIDE_NO_SAFE_ACTION=5
uint8 OVERRIDE_OUT_OF_ORDER=6
# OVERRIDE_NONE unless safety_override; SHIELD: the braking envelope refused the
# proposal; ASSUMPTION_VIOLATION: the pedestrian was seen outside the assumed
# dynamics bounds; NO_SAFE_ACTION: no action keeps the guarantee any more;
# OUT_OF_ORDER: an observation older than one already answered (BRAKE).
uint8 override_kind
# The policy's own action before the shield (ACCELERATE, CRUISE or BRAKE; BRAKE when
# the input gate refused the observation).
int8 proposed_action
# True when the policy decided on the uniform prior because the belief was stale or missing.
bool belief_fallback
# Time from receiving the observation to publishing this command (microseconds).
float32 decision_latency_us
# What a vehicle applies when no fresh command arrives (docs/safety.md,
# "Commands that come late"): this command covers the `hold_steps` steps
# from `step` on (the shield's `safety.latency_steps`); after them the plan
# the shield verified it with continues with `plan_action` (BRAKE for the
# stop plan, ACCELERATE for the clear plan; BRAKE when no plan was verified:
# unshielded, an input refused, an assumption violated). hold_steps 0 (a
# sender that fills neither) reads as 1 step, then BRAKE.
int8 plan_action
uint8 hold_steps
