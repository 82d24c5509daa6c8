//! One belief filter per pedestrian track, for scenes with several
//! pedestrians. Rules (also in `docs/design.md`):
//!
//! - a track gets a filter, at the prior, the first step it is seen;
//! - every step it is seen the filter updates with the track's own 12
//!   values ([`SceneView::observation`]); a step it is not seen changes
//!   nothing (the next update after a gap re-anchors, see
//!   [`BeliefFilter::update`]);
//! - a track unseen for more than `keep_unseen_steps` is dropped (a track
//!   seen again later starts from the prior);
//! - at most `max_tracks` filters exist: a new track beyond that gets no
//!   belief (the decision uses the uniform prior for it) and is counted;
//!   the shield sees it all the same.
//!
//! Filters are made at construction and recycled: updating allocates nothing.

use crate::BeliefFilter;
use lkmrl_sim::{ScenarioConfig, SceneView};
use serde::{Deserialize, Serialize};

/// Track-keeping settings (the inference node's `tracks.*` parameters).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackConfig {
    /// Most tracks with a belief at once.
    pub max_tracks: usize,
    /// Steps a track may go unseen before its belief is dropped.
    pub keep_unseen_steps: u32,
}

impl Default for TrackConfig {
    fn default() -> Self {
        Self {
            max_tracks: 16,
            keep_unseen_steps: 40,
        }
    }
}

#[derive(Debug, Clone)]
struct Slot {
    track: Option<u32>,
    last_seen: u32,
    filter: BeliefFilter,
}

/// Beliefs of the pedestrians of a scene, by track.
#[derive(Debug, Clone)]
pub struct TrackBeliefs {
    slots: Vec<Slot>,
    config: TrackConfig,
    /// Slot of each pedestrian of the last view (`None`: no belief).
    index: Vec<Option<usize>>,
    /// Oracle truths by track (evaluations in the paper's oracle setting).
    oracle: Vec<(u32, String)>,
    refused_updates: u64,
    dropped_tracks: u64,
}

impl TrackBeliefs {
    /// `max_tracks` copies of `template` (its hypotheses, settings and
    /// prior), each reset.
    pub fn new(template: BeliefFilter, config: TrackConfig) -> Self {
        let mut filter = template;
        filter.reset();
        let slots = (0..config.max_tracks.max(1))
            .map(|_| Slot {
                track: None,
                last_seen: 0,
                filter: filter.clone(),
            })
            .collect();
        Self {
            index: Vec::with_capacity(config.max_tracks.max(1)),
            slots,
            config,
            oracle: Vec::new(),
            refused_updates: 0,
            dropped_tracks: 0,
        }
    }

    pub fn config(&self) -> &TrackConfig {
        &self.config
    }

    /// Hypothesis names in probability order.
    pub fn names(&self) -> impl ExactSizeIterator<Item = &str> {
        self.slots[0].filter.names()
    }

    /// Episode start: every track forgotten.
    pub fn reset(&mut self) {
        for s in &mut self.slots {
            s.track = None;
            s.filter.reset();
        }
        self.index.clear();
    }

    /// Oracle mode for `track`: its belief reports `truth` one-hot (or the
    /// inferred belief again with `None`). Applies now and whenever the
    /// track gets a filter.
    pub fn set_oracle(
        &mut self,
        track: u32,
        truth: Option<&str>,
    ) -> Result<(), crate::BeliefError> {
        self.slots[0].filter.clone().set_oracle(truth)?;
        self.oracle.retain(|(t, _)| *t != track);
        if let Some(name) = truth {
            self.oracle.push((track, name.to_owned()));
        }
        for s in self.slots.iter_mut().filter(|s| s.track == Some(track)) {
            s.filter.set_oracle(truth)?;
        }
        Ok(())
    }

    /// Updates every seen pedestrian's belief with its observation at `step`.
    pub fn update(&mut self, cfg: &ScenarioConfig, step: u32, view: &SceneView) {
        let keep = self.config.keep_unseen_steps;
        for s in &mut self.slots {
            if s.track.is_some() && step.saturating_sub(s.last_seen) > keep {
                s.track = None;
                s.filter.reset();
                self.dropped_tracks += 1;
            }
        }
        self.index.clear();
        for (i, p) in view.pedestrians.iter().enumerate() {
            let slot = match self.slots.iter().position(|s| s.track == Some(p.track)) {
                Some(k) => Some(k),
                None => self.open(p.track),
            };
            if let Some(k) = slot {
                let s = &mut self.slots[k];
                s.last_seen = step;
                s.filter.update(step, &view.observation(cfg, i));
            } else {
                self.refused_updates += 1;
            }
            self.index.push(slot);
        }
    }

    fn open(&mut self, track: u32) -> Option<usize> {
        let k = self.slots.iter().position(|s| s.track.is_none())?;
        let s = &mut self.slots[k];
        s.track = Some(track);
        s.filter.reset();
        let truth = self
            .oracle
            .iter()
            .find(|(t, _)| *t == track)
            .map(|(_, n)| n.as_str());
        // The name was checked by `set_oracle`.
        let _ = s.filter.set_oracle(truth);
        Some(k)
    }

    /// The belief of pedestrian `i` of the last view (empty: none).
    pub fn belief(&self, i: usize) -> &[f32] {
        match self.index.get(i).copied().flatten() {
            Some(k) => self.slots[k].filter.probabilities(),
            None => &[],
        }
    }

    /// The filter of pedestrian `i` of the last view.
    pub fn filter_of(&self, i: usize) -> Option<&BeliefFilter> {
        self.index
            .get(i)
            .copied()
            .flatten()
            .map(|k| &self.slots[k].filter)
    }

    /// The filter of a track, if it has one.
    pub fn filter_of_track(&self, track: u32) -> Option<&BeliefFilter> {
        self.slots
            .iter()
            .find(|s| s.track == Some(track))
            .map(|s| &s.filter)
    }

    /// Tracks with a belief now.
    pub fn tracks(&self) -> impl Iterator<Item = (u32, &BeliefFilter)> {
        self.slots
            .iter()
            .filter_map(|s| s.track.map(|t| (t, &s.filter)))
    }

    /// Pedestrian-steps that got no belief because `max_tracks` were in use.
    pub fn refused_updates(&self) -> u64 {
        self.refused_updates
    }

    /// Tracks dropped after going unseen too long.
    pub fn dropped_tracks(&self) -> u64 {
        self.dropped_tracks
    }
}

/// Beliefs per pedestrian of a view, by index.
pub trait Beliefs {
    /// Pedestrian `i`'s belief over COLA's hypotheses (empty: none).
    fn of(&self, i: usize) -> &[f32];
}

impl Beliefs for TrackBeliefs {
    fn of(&self, i: usize) -> &[f32] {
        self.belief(i)
    }
}

impl Beliefs for [&[f32]] {
    fn of(&self, i: usize) -> &[f32] {
        self.get(i).copied().unwrap_or(&[])
    }
}

/// No beliefs at all (a controller without COLA).
pub struct NoBeliefs;

impl Beliefs for NoBeliefs {
    fn of(&self, _: usize) -> &[f32] {
        &[]
    }
}
