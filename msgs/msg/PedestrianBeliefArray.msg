# Beliefs over the types of the pedestrians of a Scene, one per track
# (published on `pedestrian_beliefs`, one per scene). Tracks are created,
# kept and dropped by the rules in docs/nodes.md (at most max_tracks at once).

# stamp = time of the scene the beliefs were updated from.
std_msgs/Header header
# Episode and step of that scene.
uint32 episode_id
uint32 step

# Every track with a belief now, in track order: the ones seen in that
# scene and the ones kept while unseen.
TrackBelief[] beliefs
# Most tracks with a belief at once (the inference node's tracks.max_tracks).
uint32 max_tracks
# Pedestrians seen in that scene that got no belief because max_tracks
# tracks were in use (their decisions use the uniform prior; the safety
# shield sees them all the same).
uint32 refused_tracks
# Pedestrian-steps refused so, since the node was configured.
uint64 refused_updates_total
