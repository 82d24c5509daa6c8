//! The inference node's logic without DDS: the agent crate's belief filter,
//! reset on every new episode, one belief message per observation answered
//! (in step order: see [`crate::step_order`]; a superseded observation
//! updates the filter without one, see [`crate::newest_first`]), and one
//! filter per pedestrian track of a scene ([`TrackBeliefs`], rules in
//! docs/nodes.md), one belief array per scene.

use lkmrl_agent::{
    BeliefConfig, BeliefFilter, BeliefUpdate, Hypothesis, PolicyNet, SkipReason, TrackBeliefs,
    TrackConfig,
};
use lkmrl_msgs::{
    Header, Observation as ObservationMsg, PedestrianBelief, PedestrianBeliefArray,
    Scene as SceneMsg, TrackBelief,
};
use lkmrl_sim::{ScenarioConfig, SceneSnapshot, SceneTracker};

use crate::config::{InferenceParams, PedModel};
use crate::lifecycle::{Configured, ModelFile};
use crate::models;
use crate::scene_msg;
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
    /// A scene message with a field no scene can have: beliefs unchanged.
    InvalidScene {
        episode: u32,
        step: u32,
        reason: String,
    },
    /// Pedestrians of a scene got no belief: `max_tracks` tracks in use.
    TracksRefused {
        episode: u32,
        step: u32,
        refused: u32,
        max_tracks: usize,
    },
}

/// Counts since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InferenceCounts {
    pub observations: u64,
    /// Observations the filter could not use: NaN/inf values or a
    /// pedestrian action code other than -1, 0, 1.
    pub invalid_observations: u64,
    /// Scenes answered (duplicates not counted again).
    pub scenes: u64,
    /// Scenes refused for a malformed field.
    pub invalid_scenes: u64,
    /// Pedestrian-steps of scenes that got no belief because `max_tracks`
    /// tracks were in use.
    pub refused_updates: u64,
    /// Tracks dropped after going unseen longer than `keep_unseen_steps`.
    pub dropped_tracks: u64,
    /// Tracks with a belief after the latest scene.
    pub tracks: u64,
}

/// Observation → belief message; scene → belief array.
pub struct InferenceCore {
    filter: BeliefFilter,
    names: Vec<String>,
    order: StepOrder,
    counts: InferenceCounts,
    scenario: ScenarioConfig,
    tracks: TrackBeliefs,
    tracker: SceneTracker,
    snapshot: SceneSnapshot,
    scene_order: StepOrder,
    /// The array of the latest scene, answered again on a duplicate.
    last_array: Option<PedestrianBeliefArray>,
    /// Update counts of the tracks seen in a scene, before its update (reused).
    updates_before: Vec<(u32, u64)>,
}

impl InferenceCore {
    /// The core over `filter` for observations of the SPEC scenario (and
    /// scenes of it with the default track rules).
    pub fn new(filter: BeliefFilter) -> Self {
        Self::with_scenes(filter, &ScenarioConfig::default(), TrackConfig::default())
    }

    /// The core over `filter` (built for `scenario`); each pedestrian
    /// track of a scene gets a copy of it, under the rules of `tracks`.
    pub fn with_scenes(
        filter: BeliefFilter,
        scenario: &ScenarioConfig,
        tracks: TrackConfig,
    ) -> Self {
        let names = filter.names().map(str::to_owned).collect();
        Self {
            tracks: TrackBeliefs::new(filter.clone(), tracks),
            filter,
            names,
            order: StepOrder::default(),
            counts: InferenceCounts::default(),
            scenario: scenario.clone(),
            tracker: SceneTracker::new(),
            snapshot: SceneSnapshot::default(),
            scene_order: StepOrder::default(),
            last_array: None,
            updates_before: Vec::new(),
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

    /// The per-track beliefs of the scene path.
    pub fn track_beliefs(&self) -> &TrackBeliefs {
        &self.tracks
    }

    /// (episode, step) of the latest scene answered.
    pub fn scene_position(&self) -> Option<(u32, u32)> {
        self.scene_order.latest()
    }

    /// Updates the tracks on `scene` like [`Self::on_scene`] and drops the
    /// answer: `scene` was superseded by a newer scene of its episode
    /// ([`crate::newest_first`]), whose beliefs then include it.
    pub fn absorb_scene(&mut self, scene: &SceneMsg) -> Vec<InferenceEvent> {
        self.on_scene(scene).1
    }

    /// Updates each seen pedestrian's track on `scene` and returns the
    /// belief array to publish (header copied from the scene) and what to
    /// log. A duplicate gets the same array again without a second update;
    /// an older scene gets none; a malformed one leaves every belief as it
    /// was (the array says why in each note).
    pub fn on_scene(
        &mut self,
        scene: &SceneMsg,
    ) -> (Option<PedestrianBeliefArray>, Vec<InferenceEvent>) {
        let mut events = Vec::new();
        let (episode, step) = (scene.episode_id, scene.step);
        let arrival = self.scene_order.classify(episode, step);
        match arrival {
            Arrival::Stale => {
                events.push(InferenceEvent::OutOfOrder {
                    episode,
                    step,
                    latest: self.scene_order.latest().unwrap_or_default(),
                });
                return (None, events);
            }
            Arrival::Duplicate => {
                if let Some(a) = &self.last_array {
                    return (Some(a.clone()), events);
                }
            }
            Arrival::NewEpisode => {
                self.tracks.reset();
                self.tracker.reset();
                events.push(InferenceEvent::NewEpisode { episode });
            }
            Arrival::Next => {}
        }
        self.scene_order.accept(episode, step, arrival);
        self.counts.scenes += 1;
        let array = match scene_msg::read_scene(scene, &self.scenario, &mut self.snapshot) {
            Err(fault) => {
                self.counts.invalid_scenes += 1;
                self.tracker.reset();
                let reason = format!("invalid scene: {fault}");
                let note = format!("update skipped: {reason}");
                events.push(InferenceEvent::InvalidScene {
                    episode,
                    step,
                    reason,
                });
                self.array(&scene.header, episode, step, 0, |_, _| {
                    (false, note.clone())
                })
            }
            Ok(()) => self.update_tracks(&scene.header, episode, step, &mut events),
        };
        self.last_array = Some(array.clone());
        (Some(array), events)
    }

    fn update_tracks(
        &mut self,
        header: &Header,
        episode: u32,
        step: u32,
        events: &mut Vec<InferenceEvent>,
    ) -> PedestrianBeliefArray {
        let view = self.tracker.update(&self.scenario, &self.snapshot);
        let mut seen = std::mem::take(&mut self.updates_before);
        seen.clear();
        for p in &view.pedestrians {
            let before = self
                .tracks
                .filter_of_track(p.track)
                .map_or(0, |f| f.update_count());
            seen.push((p.track, before));
        }
        let refused_before = self.tracks.refused_updates();
        let dropped_before = self.tracks.dropped_tracks();
        self.tracks.update(&self.scenario, step, view);
        let refused = (self.tracks.refused_updates() - refused_before) as u32;
        self.counts.refused_updates = self.tracks.refused_updates();
        self.counts.dropped_tracks += self.tracks.dropped_tracks() - dropped_before;
        if refused > 0 {
            events.push(InferenceEvent::TracksRefused {
                episode,
                step,
                refused,
                max_tracks: self.tracks.config().max_tracks,
            });
        }
        let array = self.array(header, episode, step, refused, |track, filter| {
            match seen.iter().find(|(t, _)| *t == track) {
                None => (false, "not seen".to_string()),
                Some(&(_, before)) if filter.update_count() > before => (true, String::new()),
                Some(_) => (
                    true,
                    filter
                        .last_skip_reason()
                        .map_or(String::new(), |r| format!("update skipped: {r}")),
                ),
            }
        });
        self.updates_before = seen;
        array
    }

    /// The array of every track with a belief, in track order, each with
    /// `(seen, note)` from `status`.
    fn array(
        &mut self,
        header: &Header,
        episode: u32,
        step: u32,
        refused: u32,
        status: impl Fn(u32, &BeliefFilter) -> (bool, String),
    ) -> PedestrianBeliefArray {
        let mut beliefs: Vec<TrackBelief> = self
            .tracks
            .tracks()
            .map(|(track, filter)| {
                let (seen, note) = status(track, filter);
                TrackBelief {
                    track_id: track,
                    hypotheses: self.names.clone(),
                    probabilities: filter.probabilities().to_vec(),
                    most_likely: filter.most_likely().1.to_string(),
                    entropy: filter.entropy(),
                    updates: filter.update_count() as u32,
                    seen,
                    note,
                }
            })
            .collect();
        beliefs.sort_by_key(|b| b.track_id);
        self.counts.tracks = beliefs.len() as u64;
        PedestrianBeliefArray {
            header: header.clone(),
            episode_id: episode,
            step,
            beliefs,
            max_tracks: self.tracks.config().max_tracks as u32,
            refused_tracks: refused,
            refused_updates_total: self.tracks.refused_updates(),
        }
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
    let scenario = models::load_node_scenario(&p.scenario_file, p.test_speed_kmh)?;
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
        "belief over {:?} (switching prior {}, floor {}); scenes: at most {} tracks, kept {} \
         steps unseen",
        p.hypotheses,
        p.switching_prior,
        p.floor,
        p.tracks.max_tracks,
        p.tracks.keep_unseen_steps
    );
    Ok(InferenceCore::with_scenes(
        filter,
        &scenario,
        p.tracks.clone(),
    ))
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
