# Belief over the pedestrian's type (published on `pedestrian_belief`), from the
# Bayesian type-inference filter, or the true type in oracle mode.

# stamp = time of the observation the belief was updated from.
std_msgs/Header header
# Episode and step of that observation.
uint32 episode_id
uint32 step

# Hypothesis names, e.g. "level0_type1", "level0_type2", "level0_type3", "level1".
string[] hypotheses
# Posterior probability of each hypothesis (same order and length, sums to 1).
float32[] probabilities
# Name of the hypothesis with the highest probability.
string most_likely
# Shannon entropy of the belief (nats); ln(4) = 1.386 for a uniform belief over 4.
float32 entropy
# How many likelihood updates were applied this episode.
uint32 updates
# True when the belief is the true type (oracle mode), not inferred.
bool oracle
# Why the last update was skipped (e.g. non-finite observation); empty otherwise.
string note
