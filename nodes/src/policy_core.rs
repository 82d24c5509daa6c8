//! The policy node's logic without DDS, so it is tested directly and bag
//! playback replays exactly what the node would have commanded: the
//! messages around the agent crate's [`CarController`] (the one decision
//! function: input gate, COLA, action selection, safety shield), belief
//! freshness (fallback to the uniform prior), per-episode reset and the
//! counts the node reports.
//!
//! Two inputs decide: the paper's 12-value `observation` (one pedestrian)
//! with the single `pedestrian_belief`, and the `scene` (any number of
//! pedestrians, through a [`SceneTracker`]) with the per-track
//! `pedestrian_beliefs`. Each `(episode, step)` is decided once: the
//! simulator publishes both for a scene of one pedestrian, and the copy
//! that arrives second is dropped and counted ([`PolicyCounts::copies_dropped`]).
//!
//! Time is a [`Duration`] since any fixed origin (the node uses its start,
//! bag playback the log times), so replays see the same freshness.

use crate::config::{model_names, BasePolicy, PolicyParams};
use crate::lifecycle::{Configured, ModelFile};
use crate::models;
use crate::scene_msg;
use crate::step_order::{Arrival, StepOrder};
use lkmrl_agent::{
    Beliefs, CarController, CarDecision, CarPolicy, ColaAdapter, ColaConfig, ControllerConfig,
    Override, PolicyNet, Role, ShieldReason,
};
use lkmrl_msgs::{
    ControlCommand, Header, Observation as ObservationMsg, PedestrianBelief, PedestrianBeliefArray,
    Scene as SceneMsg,
};
use lkmrl_sim::{Action, AutowareStyleCar, RuleCar, SceneSnapshot, SceneTracker, SceneView};
use std::time::Duration;

/// Settings of [`PolicyCore`] besides the controller.
#[derive(Debug, Clone)]
pub struct PolicyCoreConfig {
    pub belief_timeout: Duration,
    pub max_belief_lag_steps: u32,
    /// How long an input may wait for the belief of its own step
    /// ([`PolicyCore::belief_deadline`]); zero: decide at once.
    pub belief_wait: Duration,
}

/// Why the belief was not used for a decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Staleness {
    /// No belief for this episode yet.
    Missing,
    /// The newest belief is for another episode.
    OtherEpisode { belief_episode: u32 },
    /// Received longer ago than the timeout.
    TooOld { age_ms: u64 },
    /// More than `max_belief_lag_steps` steps behind the observation.
    Behind { belief_step: u32, step: u32 },
}

impl std::fmt::Display for Staleness {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Staleness::Missing => write!(f, "no belief received for this episode"),
            Staleness::OtherEpisode { belief_episode } => {
                write!(f, "latest belief is for episode {belief_episode}")
            }
            Staleness::TooOld { age_ms } => write!(f, "latest belief is {age_ms} ms old"),
            Staleness::Behind { belief_step, step } => {
                write!(
                    f,
                    "latest belief is for step {belief_step}, observation is step {step}"
                )
            }
        }
    }
}

/// Which belief a decision used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BeliefUse {
    /// A fresh belief (step it was computed at).
    Fresh { step: u32 },
    /// Early in the episode, before any belief could arrive: the prior,
    /// silently (the filter starts from it too).
    Prior,
    /// The uniform prior because the belief is stale.
    Fallback(Staleness),
}

/// Why a belief message was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BeliefError {
    #[error("beliefs (episode {episode}, step {step}), track {track}: {problem}")]
    Track {
        episode: u32,
        step: u32,
        track: u32,
        problem: Box<BeliefError>,
    },
    #[error("belief (episode {episode}, step {step}) has {hypotheses} hypotheses but {probabilities} probabilities")]
    Lengths {
        episode: u32,
        step: u32,
        hypotheses: usize,
        probabilities: usize,
    },
    #[error("belief (episode {episode}, step {step}) has probability {value}")]
    BadProbability { episode: u32, step: u32, value: f32 },
    #[error("belief (episode {episode}, step {step}) gives no weight to any hypothesis of this node ({ours:?}; it has {theirs:?})")]
    NoKnownHypothesis {
        episode: u32,
        step: u32,
        ours: Vec<String>,
        theirs: Vec<String>,
    },
}

/// Something the node should log about a decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PolicyEvent {
    /// First fallback of the episode (log as a warning once).
    FallbackStarted {
        episode: u32,
        step: u32,
        why: Staleness,
    },
    /// Fresh beliefs again after the first fallback of the episode (info,
    /// once per episode).
    BeliefRecovered { episode: u32, step: u32 },
    /// The first override of each kind in an episode (later ones are
    /// counted, not logged).
    FirstOverride {
        episode: u32,
        step: u32,
        /// The action applied instead of the proposal.
        action: Action,
        reason: Override,
    },
}

/// One decision with what the node reports about it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyDecision {
    pub decision: CarDecision,
    pub belief: BeliefUse,
    /// True when this observation started a new episode (adapter reset).
    pub new_episode: bool,
    /// Steps the command covers before its plan's action takes over (the
    /// shield's latency; 1 unshielded).
    pub hold_steps: u8,
}

/// `override_kind` of a command.
pub fn override_kind(reason: Option<&Override>) -> u8 {
    match reason {
        None => ControlCommand::OVERRIDE_NONE,
        Some(Override::InvalidObservation(_) | Override::InvalidScene(_)) => {
            ControlCommand::OVERRIDE_INVALID_OBSERVATION
        }
        Some(Override::NonFiniteProbabilities) => ControlCommand::OVERRIDE_NON_FINITE_POLICY,
        Some(Override::Shield(ShieldReason::Envelope { .. })) => ControlCommand::OVERRIDE_SHIELD,
        Some(Override::Shield(ShieldReason::AssumptionViolation(_))) => {
            ControlCommand::OVERRIDE_ASSUMPTION_VIOLATION
        }
        Some(Override::Shield(ShieldReason::NoSafeAction { .. })) => {
            ControlCommand::OVERRIDE_NO_SAFE_ACTION
        }
        Some(Override::OutOfOrder { .. }) => ControlCommand::OVERRIDE_OUT_OF_ORDER,
    }
}

impl PolicyDecision {
    pub fn action(&self) -> Action {
        self.decision.action
    }

    pub fn safety_override(&self) -> bool {
        self.decision.override_reason.is_some()
    }

    /// The command answering `obs` (the caller fills `decision_latency_us`).
    pub fn to_command(&self, obs: &ObservationMsg) -> ControlCommand {
        self.command(&obs.header, obs.episode_id, obs.step)
    }

    /// The command answering `scene`.
    pub fn to_scene_command(&self, scene: &SceneMsg) -> ControlCommand {
        self.command(&scene.header, scene.episode_id, scene.step)
    }

    /// The command answering the input of `(episode_id, step)` with `header`.
    pub fn command(&self, header: &Header, episode_id: u32, step: u32) -> ControlCommand {
        let d = &self.decision;
        let override_reason = match (&d.override_reason, &self.belief) {
            (Some(r), _) => r.to_string(),
            (None, BeliefUse::Fallback(why)) => format!("stale belief ({why}): uniform prior used"),
            (None, _) => String::new(),
        };
        ControlCommand {
            header: header.clone(),
            episode_id,
            step,
            action: d.action.code(),
            throttle: if d.action == Action::Accelerate {
                1.0
            } else {
                0.0
            },
            brake: if d.action == Action::Decelerate {
                1.0
            } else {
                0.0
            },
            action_probabilities: d.probs,
            cola_updates: d.cola_updates,
            safety_override: d.override_reason.is_some(),
            override_reason,
            override_kind: override_kind(d.override_reason.as_ref()),
            proposed_action: d.proposed.unwrap_or(Action::Decelerate).code(),
            belief_fallback: matches!(self.belief, BeliefUse::Fallback(_)),
            decision_latency_us: 0.0,
            plan_action: d.plan.map_or(Action::Decelerate, |p| p.action()).code(),
            hold_steps: self.hold_steps,
        }
    }
}

/// Counts since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PolicyCounts {
    pub decisions: u64,
    /// Decisions on the fallback prior.
    pub fallback_steps: u64,
    /// Decisions whose action is not the proposal (gate or shield).
    pub safety_overrides: u64,
    /// Of those, the shield's.
    pub shield_overrides: u64,
    /// Of those, for a pedestrian outside the assumed bounds.
    pub assumption_violations: u64,
    /// Observations of a step already decided on (answered with the same
    /// command again; COLA not stepped twice).
    pub duplicates: u64,
    /// Observations older than one already decided on (BRAKE, no state change).
    pub out_of_order: u64,
    /// COLA updates of the actor, all episodes.
    pub cola_updates: u64,
    /// Decisions on a `scene` (the others on an `observation`).
    pub scene_decisions: u64,
    /// Inputs dropped as the second copy of a step decided from the other
    /// topic (a scene of one pedestrian comes as both).
    pub copies_dropped: u64,
}

impl std::fmt::Display for PolicyCounts {
    /// The node's stop line.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} decisions ({} on scenes, {} copies dropped), {} on the fallback prior, {} safety \
             overrides ({} by the shield, {} assumption violations)",
            self.decisions,
            self.scene_decisions,
            self.copies_dropped,
            self.fallback_steps,
            self.safety_overrides,
            self.shield_overrides,
            self.assumption_violations
        )
    }
}

/// The newest stored belief: which step it is of and when it arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BeliefStamp {
    pub episode: u32,
    pub step: u32,
    pub received: Duration,
}

#[derive(Debug, Clone)]
struct StoredBelief {
    episode: u32,
    step: u32,
    probs: Vec<f32>,
    received: Duration,
}

/// The newest per-track beliefs (probabilities mapped to our order).
#[derive(Debug, Clone)]
struct StoredTracks {
    episode: u32,
    step: u32,
    received: Duration,
    /// `(track, probabilities)` of the tracks with a usable belief.
    tracks: Vec<(u32, Vec<f32>)>,
}

/// Which input topic a step came on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Observation,
    Scene,
}

/// A belief message the core stores: the single pedestrian's belief (read
/// by observations) or the per-track beliefs (read by scenes).
pub trait BeliefInput {
    /// The input topic whose decisions read it.
    const FOR: Source;
    /// What it is, in log lines.
    const NAME: &'static str;
    /// [`PolicyCore::on_belief`] or [`PolicyCore::on_beliefs`].
    fn store(&self, core: &mut PolicyCore, now: Duration) -> Result<(), BeliefError>;
}

impl BeliefInput for PedestrianBelief {
    const FOR: Source = Source::Observation;
    const NAME: &'static str = "belief";
    fn store(&self, core: &mut PolicyCore, now: Duration) -> Result<(), BeliefError> {
        core.on_belief(self, now)
    }
}

impl BeliefInput for PedestrianBeliefArray {
    const FOR: Source = Source::Scene;
    const NAME: &'static str = "track beliefs";
    fn store(&self, core: &mut PolicyCore, now: Duration) -> Result<(), BeliefError> {
        core.on_beliefs(self, now)
    }
}

/// What the core did with an input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Answer {
    /// Decided (or answered again / braked as out of order): send this.
    Decided(PolicyDecision),
    /// The second copy of a step already decided from the other topic:
    /// send nothing (counted).
    Copy,
}

impl Answer {
    pub fn decision(self) -> Option<PolicyDecision> {
        match self {
            Answer::Decided(d) => Some(d),
            Answer::Copy => None,
        }
    }
}

/// The beliefs of a scene view's pedestrians, looked up by track: the
/// stored track's belief when fresh, the prior otherwise.
struct TrackLookup<'a> {
    view: &'a SceneView,
    tracks: Option<&'a [(u32, Vec<f32>)]>,
    prior: &'a [f32],
}

impl Beliefs for TrackLookup<'_> {
    fn of(&self, i: usize) -> &[f32] {
        let Some(p) = self.view.pedestrians.get(i) else {
            return self.prior;
        };
        self.tracks
            .and_then(|t| t.iter().find(|(track, _)| *track == p.track))
            .map_or(self.prior, |(_, probs)| probs.as_slice())
    }
}

/// Observation or scene + latest belief → command.
pub struct PolicyCore {
    controller: CarController,
    hypotheses: Vec<String>,
    prior: Vec<f32>,
    cfg: PolicyCoreConfig,
    order: StepOrder,
    /// The decision of the latest step, answered again on a duplicate.
    last_decision: Option<PolicyDecision>,
    belief: Option<StoredBelief>,
    /// Scratch for mapping a belief message (kept to reuse its capacity).
    mapped: Vec<f32>,
    in_fallback: bool,
    fallback_warned: bool,
    recovery_reported: bool,
    /// Override kinds already logged this episode (bit per `override_kind`).
    overrides_logged: u8,
    /// COLA updates of the current episode already in `counts`.
    episode_cola_updates: u32,
    counts: PolicyCounts,
    events: Vec<PolicyEvent>,
    /// The view of the observation being decided (reused).
    view: SceneView,
    /// The newest per-track beliefs (scene path).
    track_beliefs: Option<StoredTracks>,
    /// Steps in order per input topic, to tell the other topic's copy of a
    /// decided step from a duplicate or a stale one.
    observation_order: StepOrder,
    scene_order: StepOrder,
    /// Scenes in, views out (history of each track).
    tracker: SceneTracker,
    /// The episode whose observation-decided pedestrian (track 0 in the
    /// shield's memory) no scene has named yet.
    unnamed_pedestrian: Option<u32>,
    snapshot: SceneSnapshot,
    /// The topic the latest decision came from.
    decided_from: Source,
}

impl PolicyCore {
    /// `hypotheses`: belief names in the order COLA was built with.
    pub fn new(controller: CarController, hypotheses: Vec<String>, cfg: PolicyCoreConfig) -> Self {
        let n = hypotheses.len().max(1);
        Self {
            controller,
            prior: vec![1.0 / n as f32; hypotheses.len()],
            mapped: Vec::with_capacity(hypotheses.len()),
            hypotheses,
            cfg,
            order: StepOrder::default(),
            last_decision: None,
            belief: None,
            in_fallback: false,
            fallback_warned: false,
            recovery_reported: false,
            overrides_logged: 0,
            episode_cola_updates: 0,
            counts: PolicyCounts::default(),
            events: Vec::with_capacity(8),
            view: SceneView::with_capacity(),
            track_beliefs: None,
            observation_order: StepOrder::default(),
            scene_order: StepOrder::default(),
            tracker: SceneTracker::new(),
            unnamed_pedestrian: None,
            snapshot: SceneSnapshot::default(),
            decided_from: Source::Observation,
        }
    }

    /// The view of the newest scene (its tracker's), e.g. for drawing what
    /// the shield keeps clear of in it.
    pub fn scene_view(&self) -> &SceneView {
        self.tracker.view()
    }

    /// The newest stored belief of `track`: its most likely hypothesis and
    /// that one's probability.
    pub fn track_label(&self, track: u32) -> Option<(&str, f32)> {
        let stored = self.track_beliefs.as_ref()?;
        let (_, probs) = stored.tracks.iter().find(|(t, _)| *t == track)?;
        let (i, p) = probs.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
        Some((self.hypotheses.get(i)?.as_str(), *p))
    }

    pub fn hypotheses(&self) -> &[String] {
        &self.hypotheses
    }

    pub fn controller(&self) -> &CarController {
        &self.controller
    }

    pub fn cola_enabled(&self) -> bool {
        self.controller.cola().is_some()
    }

    pub fn counts(&self) -> &PolicyCounts {
        &self.counts
    }

    /// The newest stored belief, single or per track (for the
    /// diagnostics' freshness figures).
    pub fn last_belief(&self) -> Option<BeliefStamp> {
        let single = self.belief.as_ref().map(|b| BeliefStamp {
            episode: b.episode,
            step: b.step,
            received: b.received,
        });
        let tracks = self.track_beliefs.as_ref().map(|b| BeliefStamp {
            episode: b.episode,
            step: b.step,
            received: b.received,
        });
        match (single, tracks) {
            (Some(a), Some(b)) => Some(if b.received > a.received { b } else { a }),
            (a, b) => a.or(b),
        }
    }

    /// Events since the last call (to be logged by the node).
    pub fn drain_events(&mut self) -> std::vec::Drain<'_, PolicyEvent> {
        self.events.drain(..)
    }

    /// Stores a belief message (probabilities mapped to our hypothesis order
    /// by name). A malformed message is refused with the reason and the
    /// previous belief kept.
    pub fn on_belief(&mut self, msg: &PedestrianBelief, now: Duration) -> Result<(), BeliefError> {
        self.map_belief(msg)?;
        match self.belief.as_mut() {
            Some(b) => {
                b.episode = msg.episode_id;
                b.step = msg.step;
                b.received = now;
                b.probs.clear();
                b.probs.extend_from_slice(&self.mapped);
            }
            None => {
                self.belief = Some(StoredBelief {
                    episode: msg.episode_id,
                    step: msg.step,
                    probs: self.mapped.clone(),
                    received: now,
                })
            }
        }
        Ok(())
    }

    /// Stores per-track beliefs (each mapped to our hypothesis order by
    /// name). A malformed track refuses the whole message, naming the
    /// track; the previous beliefs are kept.
    pub fn on_beliefs(
        &mut self,
        msg: &PedestrianBeliefArray,
        now: Duration,
    ) -> Result<(), BeliefError> {
        let (episode, step) = (msg.episode_id, msg.step);
        for b in &msg.beliefs {
            self.map_probabilities(episode, step, &b.hypotheses, &b.probabilities)
                .map_err(|problem| BeliefError::Track {
                    episode,
                    step,
                    track: b.track_id,
                    problem: Box::new(problem),
                })?;
        }
        let stored = self.track_beliefs.get_or_insert_with(|| StoredTracks {
            episode,
            step,
            received: now,
            tracks: Vec::with_capacity(msg.beliefs.len()),
        });
        let mut tracks = std::mem::take(&mut stored.tracks);
        tracks.truncate(msg.beliefs.len());
        for (k, b) in msg.beliefs.iter().enumerate() {
            // Checked above: this maps.
            let _ = self.map_probabilities(episode, step, &b.hypotheses, &b.probabilities);
            match tracks.get_mut(k) {
                Some((track, probs)) => {
                    *track = b.track_id;
                    probs.clear();
                    probs.extend_from_slice(&self.mapped);
                }
                None => tracks.push((b.track_id, self.mapped.clone())),
            }
        }
        self.track_beliefs = Some(StoredTracks {
            episode,
            step,
            received: now,
            tracks,
        });
        Ok(())
    }

    fn map_belief(&mut self, msg: &PedestrianBelief) -> Result<(), BeliefError> {
        self.map_probabilities(
            msg.episode_id,
            msg.step,
            &msg.hypotheses,
            &msg.probabilities,
        )
    }

    /// `probabilities` (of `hypotheses`) in our hypothesis order, normalised,
    /// into `self.mapped`.
    fn map_probabilities(
        &mut self,
        episode: u32,
        step: u32,
        hypotheses: &[String],
        probabilities: &[f32],
    ) -> Result<(), BeliefError> {
        let msg = (hypotheses, probabilities);
        if msg.0.len() != msg.1.len() {
            return Err(BeliefError::Lengths {
                episode,
                step,
                hypotheses: msg.0.len(),
                probabilities: msg.1.len(),
            });
        }
        if let Some(&value) = msg.1.iter().find(|p| !(p.is_finite() && **p >= 0.0)) {
            return Err(BeliefError::BadProbability {
                episode,
                step,
                value,
            });
        }
        self.mapped.clear();
        self.mapped.resize(self.hypotheses.len(), 0.0);
        for (name, p) in msg.0.iter().zip(msg.1) {
            if let Some(i) = self.hypotheses.iter().position(|h| h == name) {
                self.mapped[i] = *p;
            }
        }
        let sum: f32 = self.mapped.iter().sum();
        if !(sum.is_finite() && sum > 0.0) {
            return Err(BeliefError::NoKnownHypothesis {
                episode,
                step,
                ours: self.hypotheses.clone(),
                theirs: msg.0.to_vec(),
            });
        }
        self.mapped.iter_mut().for_each(|p| *p /= sum);
        Ok(())
    }

    fn start_episode(&mut self, episode: u32) {
        self.last_decision = None;
        self.in_fallback = false;
        self.fallback_warned = false;
        self.recovery_reported = false;
        self.overrides_logged = 0;
        self.episode_cola_updates = 0;
        self.tracker.reset();
        self.controller.begin_episode(episode as u64);
    }

    /// Whether a stamp of `(episode, step)` received at `received` is
    /// fresh for `(episode_now, step_now)`, or why not.
    fn freshness(
        &self,
        stamp: Option<(u32, u32, Duration)>,
        episode: u32,
        step: u32,
        now: Duration,
    ) -> Result<u32, Staleness> {
        let Some((b_episode, b_step, received)) = stamp else {
            return Err(Staleness::Missing);
        };
        if b_episode != episode {
            return Err(Staleness::OtherEpisode {
                belief_episode: b_episode,
            });
        }
        let age = now.saturating_sub(received);
        if age > self.cfg.belief_timeout {
            return Err(Staleness::TooOld {
                age_ms: age.as_millis() as u64,
            });
        }
        if b_step.saturating_add(self.cfg.max_belief_lag_steps) < step {
            return Err(Staleness::Behind {
                belief_step: b_step,
                step,
            });
        }
        Ok(b_step)
    }

    /// The stamp of the belief `source` decides with.
    fn stamp(&self, source: Source) -> Option<(u32, u32, Duration)> {
        match source {
            Source::Observation => self
                .belief
                .as_ref()
                .map(|b| (b.episode, b.step, b.received)),
            Source::Scene => self
                .track_beliefs
                .as_ref()
                .map(|b| (b.episode, b.step, b.received)),
        }
    }

    /// The belief wait, sans IO: until when an input of `source` at
    /// `(episode, step)`, received at `received`, should wait for the
    /// belief of its own step before it is decided — `None` when it should
    /// be decided now: that belief (or a later one of the episode) is here,
    /// the input is the copy of a step decided from the other
    /// topic (no decision is coming), or `belief_wait` is zero. Past the deadline it
    /// is decided with what is stored (and [`Self::on_observation`] judges
    /// that belief's staleness). The node waits on its belief stream until
    /// then; bag eval replays the recorded arrivals with the same rule.
    pub fn belief_deadline(
        &self,
        source: Source,
        episode: u32,
        step: u32,
        received: Duration,
    ) -> Option<Duration> {
        let wait = !self.cfg.belief_wait.is_zero()
            && !self.is_copy(source, episode, step)
            && !self.has_for(source, episode, step);
        wait.then(|| received + self.cfg.belief_wait)
    }

    fn has_for(&self, source: Source, episode: u32, step: u32) -> bool {
        !self.predates_restart(source, episode, step)
            && self
                .stamp(source)
                .is_some_and(|(e, s, _)| e == episode && s >= step)
    }

    /// The stored belief of `source` is of an earlier run of this episode
    /// id: the input starts the episode at step 0 (a restarted simulator
    /// reuses its ids) and the belief is for a later step.
    fn predates_restart(&self, source: Source, episode: u32, step: u32) -> bool {
        step == 0
            && self.order.classify(episode, step) == Arrival::NewEpisode
            && self
                .stamp(source)
                .is_some_and(|(e, s, _)| e == episode && s > step)
    }

    /// Decides on one observation received at `now`. A duplicate gets the
    /// same command again; an observation older than one already decided on
    /// gets BRAKE and changes nothing (no COLA step, no reset). For a
    /// stream of observations only; with scenes interleaved use
    /// [`on_observation`](PolicyCore::on_observation) (here the copy of a
    /// step decided from its scene gets that step's command again).
    pub fn decide(&mut self, obs: &ObservationMsg, now: Duration) -> PolicyDecision {
        match self.on_observation(obs, now) {
            Answer::Decided(d) => d,
            Answer::Copy => self
                .last_decision
                .unwrap_or_else(|| self.out_of_order(obs.episode_id, obs.step)),
        }
    }

    /// An observation received at `now`: decided, or dropped as the copy
    /// of a step decided from its scene.
    pub fn on_observation(&mut self, obs: &ObservationMsg, now: Duration) -> Answer {
        let (episode, step) = (obs.episode_id, obs.step);
        let arrival = match self.admit(Source::Observation, episode, step) {
            Ok(arrival) => arrival,
            Err(answer) => return answer,
        };
        let values = obs.values();
        self.view
            .set_from_observation(self.controller.scenario(), &values);
        // The observation has no track id; its pedestrian is the one of this
        // episode's newest scene, if it showed one (a vehicle bridge's ids
        // are not the simulator's 0): the shield must remember one
        // pedestrian whichever topic a step was decided from.
        match self.single_scene_track(episode) {
            Some(track) => self.view.pedestrians[0].track = track,
            // No scene named it yet: track 0, re-keyed when one does.
            None => self.unnamed_pedestrian = Some(episode),
        }
        let belief_use = self.belief_use(Source::Observation, episode, step, now);
        let belief: &[f32] = match (&belief_use, &self.belief) {
            (BeliefUse::Fresh { .. }, Some(b)) => &b.probs,
            _ => &self.prior,
        };
        let decision = self.controller.decide(step, &self.view, &[belief][..]);
        Answer::Decided(self.finish(
            Source::Observation,
            episode,
            step,
            arrival,
            decision,
            belief_use,
        ))
    }

    /// A scene received at `now`: decided (a malformed one gets BRAKE with
    /// the field named), or dropped as the copy of a step decided from its
    /// observation.
    pub fn on_scene(&mut self, msg: &SceneMsg, now: Duration) -> Answer {
        let (episode, step) = (msg.episode_id, msg.step);
        let arrival = match self.admit(Source::Scene, episode, step) {
            Ok(arrival) => arrival,
            Err(answer) => {
                if answer == Answer::Copy {
                    // Its history still matters to the next scene's view.
                    self.track(msg);
                }
                return answer;
            }
        };
        let decision =
            match scene_msg::read_scene(msg, self.controller.scenario(), &mut self.snapshot) {
                Err(fault) => {
                    self.tracker.reset();
                    self.controller.refuse(Override::InvalidScene(fault))
                }
                Ok(()) => {
                    let belief_use = self.belief_use(Source::Scene, episode, step, now);
                    self.tracker
                        .update(self.controller.scenario(), &self.snapshot);
                    self.name_pedestrian(episode);
                    let view = self.tracker.view();
                    let tracks = match (&belief_use, &self.track_beliefs) {
                        (BeliefUse::Fresh { .. }, Some(b)) => Some(b.tracks.as_slice()),
                        _ => None,
                    };
                    let beliefs = TrackLookup {
                        view,
                        tracks,
                        prior: &self.prior,
                    };
                    let d = self.controller.decide(step, view, &beliefs);
                    self.counts.scene_decisions += 1;
                    return Answer::Decided(self.finish(
                        Source::Scene,
                        episode,
                        step,
                        arrival,
                        d,
                        belief_use,
                    ));
                }
            };
        Answer::Decided(self.finish(
            Source::Scene,
            episode,
            step,
            arrival,
            decision,
            BeliefUse::Prior,
        ))
    }

    /// The track of the one pedestrian of this episode's newest scene.
    fn single_scene_track(&self, episode: u32) -> Option<u32> {
        let same_episode = self.scene_order.latest().is_some_and(|(e, _)| e == episode);
        match self.tracker.view().pedestrians.as_slice() {
            [p] if same_episode => Some(p.track),
            _ => None,
        }
    }

    /// Updates the tracker with a scene that is not decided on.
    fn track(&mut self, msg: &SceneMsg) {
        match scene_msg::read_scene(msg, self.controller.scenario(), &mut self.snapshot) {
            Ok(()) => {
                self.tracker
                    .update(self.controller.scenario(), &self.snapshot);
                self.name_pedestrian(msg.episode_id);
            }
            Err(_) => self.tracker.reset(),
        }
    }

    /// After a scene of `episode`: the pedestrian an observation of this
    /// episode decided on as track 0 is the scene's one pedestrian.
    fn name_pedestrian(&mut self, episode: u32) {
        if self.unnamed_pedestrian != Some(episode) {
            return;
        }
        if let Some(track) = self.single_scene_track(episode) {
            self.controller.rename_pedestrian(0, track);
            self.unnamed_pedestrian = None;
        }
    }

    /// True when an input of `source` at `(episode, step)` would be the
    /// copy of a step decided from the other topic: a step of the episode
    /// decided so far (or of one left just before) that this topic has not
    /// brought yet (the node also skips its belief wait then). Step 0 of
    /// the current episode is a restart only when the topic bringing it
    /// has been in this episode already.
    pub fn is_copy(&self, source: Source, episode: u32, step: u32) -> bool {
        let own = match source {
            Source::Observation => &self.observation_order,
            Source::Scene => &self.scene_order,
        };
        let new_for_source = match own.classify(episode, step) {
            Arrival::Next => true,
            Arrival::NewEpisode => own.latest().is_none_or(|(e, _)| e != episode),
            Arrival::Duplicate | Arrival::Stale => false,
        };
        let decided = match self.order.classify(episode, step) {
            Arrival::Duplicate | Arrival::Stale => true,
            Arrival::NewEpisode => self.order.latest().is_some_and(|(e, _)| e == episode),
            Arrival::Next => false,
        };
        new_for_source && decided
    }

    /// Where an input of `source` at `(episode, step)` stands: to be decided
    /// (with its arrival), or answered at once (`Err`): the other topic's
    /// copy of a decided step, a duplicate (the same command again), an
    /// out-of-order step (BRAKE, nothing changes).
    fn admit(&mut self, source: Source, episode: u32, step: u32) -> Result<Arrival, Answer> {
        let copy = self.is_copy(source, episode, step);
        let arrival = self.order.classify(episode, step);
        let own = match source {
            Source::Observation => &mut self.observation_order,
            Source::Scene => &mut self.scene_order,
        };
        own.accept(episode, step, own.classify(episode, step));
        match arrival {
            _ if copy => {
                self.counts.copies_dropped += 1;
                Err(Answer::Copy)
            }
            Arrival::Duplicate => match self.last_decision {
                Some(d) => {
                    self.counts.decisions += 1;
                    self.counts.duplicates += 1;
                    Err(Answer::Decided(d))
                }
                // Nothing to repeat (none decided this episode): decide it.
                None => Ok(arrival),
            },
            Arrival::Stale => Err(Answer::Decided(self.out_of_order(episode, step))),
            Arrival::NewEpisode => {
                if self.predates_restart(Source::Observation, episode, step) {
                    self.belief = None;
                }
                if self.predates_restart(Source::Scene, episode, step) {
                    self.track_beliefs = None;
                }
                self.start_episode(episode);
                self.order.accept(episode, step, arrival);
                Ok(arrival)
            }
            Arrival::Next => {
                self.order.accept(episode, step, arrival);
                Ok(arrival)
            }
        }
    }

    /// Belief: fresh, or the uniform prior (said once per episode).
    fn belief_use(&mut self, source: Source, episode: u32, step: u32, now: Duration) -> BeliefUse {
        let belief_use = match self.freshness(self.stamp(source), episode, step, now) {
            Ok(step) => BeliefUse::Fresh { step },
            Err(why) => {
                let early = step < self.cfg.max_belief_lag_steps
                    && matches!(why, Staleness::Missing | Staleness::OtherEpisode { .. });
                if early {
                    BeliefUse::Prior
                } else {
                    BeliefUse::Fallback(why)
                }
            }
        };
        self.note_belief_use(episode, step, &belief_use);
        belief_use
    }

    /// Counts a decision and keeps it for a duplicate.
    fn finish(
        &mut self,
        source: Source,
        episode: u32,
        step: u32,
        arrival: Arrival,
        decision: CarDecision,
        belief: BeliefUse,
    ) -> PolicyDecision {
        self.count(episode, step, &decision);
        self.decided_from = source;
        let d = PolicyDecision {
            decision,
            belief,
            new_episode: arrival == Arrival::NewEpisode,
            hold_steps: self.hold_steps(),
        };
        self.last_decision = Some(PolicyDecision {
            new_episode: false,
            ..d
        });
        d
    }

    /// The topic the latest decision came from.
    pub fn decided_from(&self) -> Source {
        self.decided_from
    }

    /// BRAKE for an out-of-order input; no state changes.
    fn out_of_order(&mut self, episode: u32, step: u32) -> PolicyDecision {
        let (latest_episode, latest_step) = self.order.latest().unwrap_or_default();
        let reason = Override::OutOfOrder {
            episode,
            step,
            latest_episode,
            latest_step,
        };
        self.counts.out_of_order += 1;
        let decision = CarDecision::refused(reason, self.controller.cola_updates());
        self.count(episode, step, &decision);
        PolicyDecision {
            decision,
            belief: BeliefUse::Prior,
            new_episode: false,
            hold_steps: self.hold_steps(),
        }
    }

    /// The shield's latency in steps (1 unshielded).
    fn hold_steps(&self) -> u8 {
        self.controller.shield().map_or(1, |s| {
            s.config().latency_steps.min(u32::from(u8::MAX)) as u8
        })
    }

    fn note_belief_use(&mut self, episode: u32, step: u32, belief: &BeliefUse) {
        match belief {
            BeliefUse::Fallback(why) => {
                self.counts.fallback_steps += 1;
                if !self.in_fallback && !self.fallback_warned {
                    self.events.push(PolicyEvent::FallbackStarted {
                        episode,
                        step,
                        why: *why,
                    });
                    self.fallback_warned = true;
                }
                self.in_fallback = true;
            }
            BeliefUse::Fresh { .. } if self.in_fallback => {
                self.in_fallback = false;
                if !self.recovery_reported {
                    self.recovery_reported = true;
                    self.events
                        .push(PolicyEvent::BeliefRecovered { episode, step });
                }
            }
            _ => {}
        }
    }

    fn count(&mut self, episode: u32, step: u32, d: &CarDecision) {
        self.counts.decisions += 1;
        let new_updates = d.cola_updates.saturating_sub(self.episode_cola_updates);
        self.counts.cola_updates += u64::from(new_updates);
        self.episode_cola_updates = self.episode_cola_updates.max(d.cola_updates);
        let Some(reason) = d.override_reason else {
            return;
        };
        self.counts.safety_overrides += 1;
        if reason.is_shield() {
            self.counts.shield_overrides += 1;
        }
        if reason.is_assumption_violation() {
            self.counts.assumption_violations += 1;
        }
        let bit = 1u8 << override_kind(Some(&reason));
        if self.overrides_logged & bit == 0 {
            self.overrides_logged |= bit;
            self.events.push(PolicyEvent::FirstOverride {
                episode,
                step,
                action: d.action,
                reason,
            });
        }
    }
}

/// The policy node's core from its parameters: loads and checks the model
/// and the COLA buffer (every failure names the file), builds the shield.
/// Bag playback builds its replay with this too.
pub fn build(p: &PolicyParams) -> anyhow::Result<PolicyCore> {
    let scenario = models::load_node_scenario(&p.scenario_file, p.test_speed_kmh)?;
    // A protocol run: the scripted cars hold the test speed, as the
    // offline runner sets them (`lkmrl-train protocol`, docs/protocol.md).
    let test_speed = (p.test_speed_kmh > 0.0).then(|| p.test_speed_kmh / 3.6);
    if p.base_policy != BasePolicy::Network && p.cola.enabled {
        tracing::info!("COLA does not apply to a scripted car; ignored");
    }
    let policy = match p.base_policy {
        BasePolicy::Rule => {
            let mut rule = p.rule.config();
            rule.target_speed = test_speed.unwrap_or(rule.target_speed);
            tracing::info!("base policy: rule car, target {} m/s", rule.target_speed);
            CarPolicy::Scripted(Box::new(RuleCar::new(&scenario, &rule)))
        }
        BasePolicy::Autoware => {
            let mut config = p.autoware.config();
            config.target_speed = test_speed.unwrap_or(config.target_speed);
            tracing::info!(
                "base policy: Autoware-style car, target {} m/s",
                config.target_speed
            );
            CarPolicy::Scripted(Box::new(AutowareStyleCar::new(&scenario, &config)))
        }
        BasePolicy::Network => {
            let (net, meta) = models::load_policy(&p.base_policy_model, "base policy", Role::Car)?;
            tracing::info!(
                "base policy {} (level {}, seed {}) from {}",
                meta.name,
                meta.level,
                meta.seed,
                p.base_policy_model
            );
            let cola = if p.cola.enabled {
                Some(build_cola(p, &net, &meta.name)?)
            } else {
                tracing::info!("COLA off: base policy as trained");
                None
            };
            CarPolicy::Network { net, cola }
        }
    };
    let shield = p.safety.shield();
    match &shield {
        Some(s) => tracing::info!(
            "safety shield on: latency {} step(s), margin {} m, tolerance {}",
            s.latency_steps,
            s.margin_m,
            s.tolerance
        ),
        None => tracing::warn!(
            "safety shield OFF (safety.enabled:=false): nothing stops the policy from \
             driving into a pedestrian; for comparisons only"
        ),
    }
    let controller = CarController::new(
        policy,
        &scenario,
        ControllerConfig {
            selection: p.action_selection,
            seed: p.seed,
            cola_seed: p.cola.seed,
            shield,
            combination: p.combination,
        },
    )?;
    Ok(PolicyCore::new(
        controller,
        model_names(&p.hypotheses),
        PolicyCoreConfig {
            belief_timeout: Duration::from_millis(p.belief_timeout_ms),
            max_belief_lag_steps: p.max_belief_lag_steps,
            belief_wait: Duration::from_millis(p.belief_wait_ms),
        },
    ))
}

/// The model files `p` makes the policy load (none for the rule car).
pub fn model_files(p: &PolicyParams) -> anyhow::Result<Vec<ModelFile>> {
    if p.base_policy != BasePolicy::Network {
        return Ok(Vec::new());
    }
    let mut files = models::model_pair_files("base_policy_model", &p.base_policy_model)?;
    if p.cola.enabled {
        files.push(models::model_file(
            "cola.gradient_buffer",
            std::path::Path::new(&p.cola.gradient_buffer),
        )?);
    }
    Ok(files)
}

/// The policy node's configure step: [`build`], then the hashes of the
/// files it loaded.
pub fn configure(p: &PolicyParams) -> anyhow::Result<Configured<PolicyCore>> {
    let core = build(p)?;
    Ok(Configured {
        core,
        models: model_files(p)?,
    })
}

fn build_cola(p: &PolicyParams, net: &PolicyNet, model: &str) -> anyhow::Result<ColaAdapter> {
    let buffer = models::load_buffer(&p.cola.gradient_buffer)?;
    let config = ColaConfig {
        alpha: p.cola.alpha as f32,
        window_length: p.cola.window_length,
        draws: p.cola.draws,
        mix_rule: p.cola.mix_rule,
    };
    let adapter = ColaAdapter::new(
        net.actor_params(),
        buffer,
        &model_names(&p.hypotheses),
        config,
    )
    .map_err(|e| anyhow::anyhow!("cannot use COLA buffer {}: {e}", p.cola.gradient_buffer))?;
    if adapter.buffer().source_model() != model {
        tracing::warn!(
            "COLA buffer {} was made for model `{}`, base policy is `{model}`",
            p.cola.gradient_buffer,
            adapter.buffer().source_model(),
        );
    }
    tracing::info!(
        "COLA on: alpha {}, L {}, D {}, mix {:?}, buffer {} ({} hypotheses)",
        p.cola.alpha,
        p.cola.window_length,
        p.cola.draws,
        p.cola.mix_rule,
        p.cola.gradient_buffer,
        adapter.buffer().hypotheses().len()
    );
    Ok(adapter)
}
