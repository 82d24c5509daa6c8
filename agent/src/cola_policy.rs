//! A complete online car for the evaluators: belief filter → COLA adapter →
//! adapted actor, as one simulator [`Agent`].

use crate::{
    actor_probabilities, ActionSelection, BeliefFilter, ColaAdapter, ColaConfig, ColaError,
    GradientBuffer, PolicyNet,
};
use lkmrl_sim::{ActionProbs, Agent, Decision, Observation, SimRng};
use rand::SeedableRng;

/// Base policy + belief + COLA. Gradient draws use a generator of their own
/// (seeded from [`ColaConfig::seed`]), so adding COLA does not shift the
/// simulator's random stream against an unadapted baseline.
#[derive(Debug)]
pub struct ColaPolicy {
    net: PolicyNet,
    name: String,
    selection: ActionSelection,
    belief: BeliefFilter,
    adapter: ColaAdapter,
    draw_rng: SimRng,
    step: u32,
}

impl ColaPolicy {
    pub fn new(
        net: PolicyNet,
        name: impl Into<String>,
        selection: ActionSelection,
        belief: BeliefFilter,
        buffer: GradientBuffer,
        config: ColaConfig,
    ) -> Result<Self, ColaError> {
        let names: Vec<&str> = belief.names().collect();
        let draw_rng = SimRng::seed_from_u64(config.seed);
        let adapter = ColaAdapter::new(net.actor_params(), buffer, &names, config)?;
        Ok(Self {
            net,
            name: name.into(),
            selection,
            belief,
            adapter,
            draw_rng,
            step: 0,
        })
    }

    pub fn belief(&self) -> &BeliefFilter {
        &self.belief
    }

    /// E.g. to switch oracle mode on with the episode's true type.
    pub fn belief_mut(&mut self) -> &mut BeliefFilter {
        &mut self.belief
    }

    pub fn adapter(&self) -> &ColaAdapter {
        &self.adapter
    }
}

impl Agent for ColaPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    /// The adapted actor's distribution (pure: no belief or COLA step).
    #[inline]
    fn probabilities(&self, observation: &Observation) -> ActionProbs {
        actor_probabilities(self.adapter.params(), self.net.normalization(), observation)
    }

    fn reset(&mut self) {
        self.belief.reset();
        self.adapter.reset();
        self.step = 0;
    }

    fn act(&mut self, observation: &Observation, rng: &mut SimRng) -> Decision {
        self.belief.update(self.step, observation);
        self.adapter
            .on_step(self.step, self.belief.probabilities(), &mut self.draw_rng);
        self.step += 1;
        let probs = self.probabilities(observation);
        Decision {
            action: self.selection.select(&probs, rng),
            probs,
        }
    }
}
