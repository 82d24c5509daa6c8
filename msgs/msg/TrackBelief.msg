# The belief over one pedestrian track's type (an element of
# PedestrianBeliefArray), from the Bayesian type-inference filter of that
# track, or the true type in oracle mode.

# The track (ScenePedestrian.track_id) this belief is of.
uint32 track_id
# Hypothesis names, e.g. "level0_type1", "level0_type2", "level0_type3", "level1".
string[] hypotheses
# Posterior probability of each hypothesis (same order and length, sums to 1).
float32[] probabilities
# Name of the hypothesis with the highest probability.
string most_likely
# Shannon entropy of the belief (nats).
float32 entropy
# How many likelihood updates were applied to this track this episode.
uint32 updates
# True when the track was seen in the scene this belief answers (else it is
# kept from earlier steps, unchanged).
bool seen
# Why this step did not update the belief (e.g. "not seen", a skipped
# update's reason); empty when it did.
string note
