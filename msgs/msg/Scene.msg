# One step of a street scene as the car's sensors report it (published on
# `scene`): the ego car, the pedestrians (seen or, from the simulator, also
# hidden ones) and the occluders, in the road frame: x along the road (the
# car drives towards +x), y across it (the car's lane at y < 0), metres.

# stamp = simulation time of this step; frame_id = "road".
std_msgs/Header header
# Episode counter (starts at 0, +1 per episode) and step within it (dt = 0.05 s).
uint32 episode_id
uint32 step

# The ego car: centre of its body along the road (m), speed (m/s), and the
# code of the action last applied (ACCELERATE=1, CRUISE=0, BRAKE=-1 as in
# ControlCommand).
float32 car_x
float32 car_speed
int8 car_action

# The road the positions refer to (must equal the consumer's scenario;
# the policy node brakes on a scene whose constants differ from its own):
# the car's destination x, the y of its lane's centre line, its body
# length and width, and the near (car's side) and far curbs' y (m).
float32 destination_x
float32 lane_center_y
float32 car_length
float32 car_width
float32 near_curb_y
float32 far_curb_y

# Pedestrians in track order (at most 8 from the simulator).
ScenePedestrian[] pedestrians
# Parked vehicles beside the lane that hide pedestrians.
Occluder[] occluders
