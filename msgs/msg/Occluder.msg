# A parked vehicle (or anything else) beside the car's lane that blocks the
# view: an axis-aligned box in the road frame (metres; x along the road,
# y across it, as in Scene).

float32 x_min
float32 x_max
float32 y_min
float32 y_max
