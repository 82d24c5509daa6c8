# One pedestrian of a Scene: a track of the perception (or of the simulator)
# with the line it moves on and its state. Units SI: metres, metres per
# second; positions in the road frame of Scene (x along the road, y across).

# How it moves (motion): across the road on the line x = line, starting
# from the near curb (the car's side, y < 0) or the far curb; or along the
# road on the line y = line, with traffic (+x) or against it (-x).
uint8 CROSSING_FROM_NEAR=0
uint8 CROSSING_FROM_FAR=1
uint8 ALONG_WITH_TRAFFIC=2
uint8 ALONG_AGAINST_TRAFFIC=3

# Stable identity across steps (the simulator's pedestrian index, a
# perception track id); beliefs are per track.
uint32 track_id
# CROSSING_FROM_NEAR, CROSSING_FROM_FAR, ALONG_WITH_TRAFFIC or ALONG_AGAINST_TRAFFIC.
uint8 motion
# The fixed coordinate of its line: x of a crossing line, y of a walking line (m).
float32 line
# Radius of the pedestrian's disk (m).
float32 radius
# Position of its centre (m).
float32 x
float32 y
# Speed along its line (m/s): towards the far curb when crossing from the
# near one (and vice versa), along its direction when walking; negative =
# stepping back.
float32 speed
# The same motion as a velocity in the road frame (m/s).
float32 vx
float32 vy
# Code of its last action: +1 accelerate, 0 keep speed, -1 decelerate / move backward.
int8 action
# True when the car's front sees it (line of sight past every occluder).
# The simulator also reports hidden pedestrians (observed = false) for
# display and evaluation; the car's side decides on observed ones only.
bool observed
