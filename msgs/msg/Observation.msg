# One simulator step as the car's policy sees it (published on `observation`).
# Units SI: metres, metres per second. Actions are the codes applied in that
# step: +1 accelerate, 0 cruise, -1 brake / move backward, carried as float.

# stamp = simulation time of this step; frame_id = "road" (x along the road).
std_msgs/Header header
# Episode counter of the simulator (starts at 0, +1 per episode).
uint32 episode_id
# Step within the episode (0 = first observation after reset; dt = 0.05 s).
uint32 step

# The 12 values the policy network sees, in this order (t, then t-1). Actions are codes -1/0/+1 as float.
# d_c = 60 - x_c: remaining distance of the car to its destination (m).
float32 car_distance_to_destination
# d_p = 5 - y_p: remaining distance of the pedestrian to the far curb (m).
float32 ped_distance_to_far_curb
# v_c: car speed (m/s), in [0, 15].
float32 car_speed
# v_p: pedestrian speed across the road (m/s), in [-2.0, 2.5]; negative = stepping back.
float32 ped_speed
# a_c: last car action code applied (-1 brake, 0 cruise, +1 accelerate).
float32 car_action
# a_p: last pedestrian action code applied (-1 move backward, 0 keep speed, +1 accelerate).
float32 ped_action
# The same six values one step earlier (t-1); at step 0 they repeat the values at t.
float32 prev_car_distance_to_destination
float32 prev_ped_distance_to_far_curb
float32 prev_car_speed
float32 prev_ped_speed
float32 prev_car_action
float32 prev_ped_action
