//! The inference node's logic without DDS: the agent crate's belief filter,
//! reset on every new episode, one belief message per observation answered
//! (in step order: see [`crate::step_order`]; a superseded observation
//! updates the filter without one, see [`crate::newest_first`]).

use lkmrl_agent::{BeliefConfig, BeliefFilter, BeliefUpdate, Hypothesis, PolicyNet, SkipReason};
use lkmrl_msgs::{Observation as ObservationMsg, PedestrianBelief};
use lkmrl_sim::ScenarioConfig;

use crate::config::{InferenceParams, PedModel};
use crate::lifecycle::{Configured, ModelFile};
use crate::models;
use crate::step_order::{Arrival, StepOrder};

/// Builds the filter over `models` (the level-1 pedestrian needs
/// `level1_net`).
pub fn build_filter(
    models: &[PedModel],
    level1_net: Option<PolicyNet>,
    config: BeliefConfig,
    scenario: &ScenarioConfig,
) -> anyhow::Result<BeliefFilter> {
    let mut level1_net = level1_net;
    let mut hypotheses = Vec::with_capacity(models.len());
    for &m in models {
        match m.level0() {
            Some(kind) => hypotheses.push(Hypothesis::level0(kind, scenario)),
            None => {
                let net = level1_net.take().ok_or_else(|| {
                    anyhow::anyhow!("hypothesis `level1` needs the level-1 pedestrian model")
                })?;
                hypotheses.push(Hypothesis::level1(net));
            }
        }
    }
    BeliefFilter::new(hypotheses, config, scenario).map_err(|e| anyhow::anyhow!("{e}"))
}

/// What one observation did, for the node's log.
#[derive(Debug, Clone, PartialEq)]
pub enum InferenceEvent {
    /// A new episode id: the filter was reset.
    NewEpisode { episode: u32 },
    /// The observation had NaN/inf values: belief unchanged.
    NonFinite {
        episode: u32,
        step: u32,
        reason: String,
    },
    /// An observation older than one already answered: dropped, no belief.
    OutOfOrder {
        episode: u32,
        step: u32,
        latest: (u32, u32),
    },
}

/// Counts since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InferenceCounts {
    pub observations: u64,
    /// Observations the filter could not use: NaN/inf values or a
    /// pedestrian action code other than -1, 0, 1.
    pub invalid_observations: u64,
}

/// Observation → belief message.
pub struct InferenceCore {
    filter: BeliefFilter,
    names: Vec<String>,
    order: StepOrder,
    counts: InferenceCounts,
}

impl InferenceCore {
    pub fn new(filter: BeliefFilter) -> Self {
        let names = filter.names().map(str::to_owned).collect();
        Self {
            filter,
            names,
            order: StepOrder::default(),
            counts: InferenceCounts::default(),
        }
    }

    pub fn counts(&self) -> &InferenceCounts {
        &self.counts
    }

    /// (episode, step) of the latest observation answered.
    pub fn position(&self) -> Option<(u32, u32)> {
        self.order.latest()
    }

    pub fn hypotheses(&self) -> &[String] {
        &self.names
    }

    pub fn filter(&self) -> &BeliefFilter {
        &self.filter
    }

    /// Updates on `obs` and returns the belief to publish (header copied from
    /// the observation) and what to log. A duplicate gets the same belief
    /// again without a second update; an older observation gets none.
    pub fn on_observation(
        &mut self,
        obs: &ObservationMsg,
    ) -> (Option<PedestrianBelief>, Vec<InferenceEvent>) {
        let (note, events) = self.update(obs);
        (note.map(|note| self.belief_message(obs, note)), events)
    }

    /// Updates on `obs` like [`Self::on_observation`] but builds no belief:
    /// `obs` was superseded by a newer observation of its episode
    /// ([`crate::newest_first`]), whose belief then includes it.
    pub fn absorb(&mut self, obs: &ObservationMsg) -> Vec<InferenceEvent> {
        self.update(obs).1
    }

    /// The filter step for `obs`: the note of its belief (`None`: no belief,
    /// the observation is older than one answered) and what to log.
    fn update(&mut self, obs: &ObservationMsg) -> (Option<String>, Vec<InferenceEvent>) {
        let mut events = Vec::new();
        let arrival = self.order.classify(obs.episode_id, obs.step);
        let note = match arrival {
            Arrival::Stale => {
                events.push(InferenceEvent::OutOfOrder {
                    episode: obs.episode_id,
                    step: obs.step,
                    latest: self.order.latest().unwrap_or_default(),
                });
                return (None, events);
            }
            Arrival::Duplicate => "duplicate observation: belief unchanged".to_string(),
            Arrival::NewEpisode | Arrival::Next => {
                if arrival == Arrival::NewEpisode {
                    self.filter.reset();
                    events.push(InferenceEvent::NewEpisode {
                        episode: obs.episode_id,
                    });
                }
                self.order.accept(obs.episode_id, obs.step, arrival);
                self.counts.observations += 1;
                match self.filter.update(obs.step, &obs.values()) {
                    BeliefUpdate::Updated => String::new(),
                    BeliefUpdate::Skipped(reason) => {
                        if matches!(
                            reason,
                            SkipReason::NonFinite(_) | SkipReason::InvalidAction(_)
                        ) {
                            self.counts.invalid_observations += 1;
                        }
                        if let SkipReason::NonFinite(e) = reason {
                            events.push(InferenceEvent::NonFinite {
                                episode: obs.episode_id,
                                step: obs.step,
                                reason: e.to_string(),
                            });
                        }
                        format!("update skipped: {reason}")
                    }
                }
            }
        };
        (Some(note), events)
    }

    fn belief_message(&self, obs: &ObservationMsg, note: String) -> PedestrianBelief {
        let (_, most_likely) = self.filter.most_likely();
        PedestrianBelief {
            header: obs.header.clone(),
            episode_id: obs.episode_id,
            step: obs.step,
            hypotheses: self.names.clone(),
            probabilities: self.filter.probabilities().to_vec(),
            most_likely: most_likely.to_string(),
            entropy: self.filter.entropy(),
            updates: self.filter.update_count() as u32,
            oracle: self.filter.is_oracle(),
            note,
        }
    }
}

/// The inference node's core from its parameters (loads the level-1
/// pedestrian model when `level1` is a hypothesis). Bag playback builds its
/// replayed belief with this too.
pub fn build(p: &InferenceParams) -> anyhow::Result<InferenceCore> {
    let scenario = models::load_scenario(&p.scenario_file)?;
    let level1 = if p.hypotheses.contains(&PedModel::Level1) {
        let (net, meta) = models::load_level1_pedestrian(&p.level1_pedestrian_model)?;
        tracing::info!(
            "level-1 pedestrian hypothesis: model {} from {}",
            meta.name,
            p.level1_pedestrian_model
        );
        Some(net)
    } else {
        None
    };
    let config = BeliefConfig {
        switching_prior: p.switching_prior as f32,
        floor: p.floor as f32,
        prior: None,
    };
    let filter = build_filter(&p.hypotheses, level1, config, &scenario)?;
    tracing::info!(
        "belief over {:?} (switching prior {}, floor {})",
        p.hypotheses,
        p.switching_prior,
        p.floor
    );
    Ok(InferenceCore::new(filter))
}

/// The model files `p` makes the inference node load (the level-1
/// pedestrian when it is a hypothesis).
pub fn model_files(p: &InferenceParams) -> anyhow::Result<Vec<ModelFile>> {
    if p.hypotheses.contains(&PedModel::Level1) {
        models::model_pair_files("level1_pedestrian_model", &p.level1_pedestrian_model)
    } else {
        Ok(Vec::new())
    }
}

/// The inference node's configure step: [`build`], then the hashes of the
/// files it loaded.
pub fn configure(p: &InferenceParams) -> anyhow::Result<Configured<InferenceCore>> {
    let core = build(p)?;
    Ok(Configured {
        core,
        models: model_files(p)?,
    })
}
