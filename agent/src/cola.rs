//! COLA, Conjectural Online Lookahead Adaptation (paper Algorithm 2, SPEC
//! §4): every L steps the actor moves along the mean of D stored actor-loss
//! gradients, `θ ← θ − (α/D) Σ g`, each drawn for a hypothesis taken from the
//! current type mix and from the window *ahead* of now (lookahead). The
//! adapted actor goes back to the base at every episode start.
//!
//! The update allocates nothing: all working space is sized at construction.

use crate::gradient_buffer::GradientBuffer;
use crate::layout::ACTOR_PARAMS;
use crate::network::argmax;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// How the type mix the draws follow is formed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MixRule {
    /// Each draw's hypothesis is sampled from the current belief.
    #[default]
    Belief,
    /// The paper's variant: the mix is the fraction of the last L steps on
    /// which each hypothesis was the most likely. The D draws are split in
    /// proportion to the votes (largest remainder), not sampled, so the
    /// split is exact.
    ArgmaxVotes,
}

/// COLA settings (defaults: the paper's α = 1e-3, L = 10, D = 200).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ColaConfig {
    /// Step size α.
    pub alpha: f32,
    /// Lookahead horizon L, steps; must equal the buffer's window length.
    pub window_length: u32,
    /// Gradients drawn per update, D.
    pub draws: usize,
    pub mix_rule: MixRule,
}

impl Default for ColaConfig {
    fn default() -> Self {
        Self {
            alpha: 1e-3,
            window_length: 10,
            draws: 200,
            mix_rule: MixRule::Belief,
        }
    }
}

/// Why an adapter could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ColaError {
    #[error("base actor has {found} parameters, expected {ACTOR_PARAMS}")]
    BaseLength { found: usize },
    #[error("window_length {config} differs from the gradient buffer's {buffer}")]
    WindowLength { config: u32, buffer: u32 },
    #[error("draws must be at least 1")]
    NoDraws,
    #[error("alpha {0} must be finite")]
    Alpha(f32),
    #[error("no belief hypothesis {belief:?} has gradients in the buffer {buffer:?}")]
    NoCommonHypothesis {
        belief: Vec<String>,
        buffer: Vec<String>,
    },
}

/// Counts since the last reset (one episode).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ColaStats {
    /// Updates that moved the actor (at least one gradient drawn).
    pub updates_applied: u64,
    /// Gradients drawn, per belief hypothesis.
    pub draws_per_hypothesis: Vec<u64>,
    /// Draws that found no gradient: the hypothesis has no buffer entry, or
    /// none of its episodes lasted to the lookahead window.
    pub skipped_draws: u64,
}

/// Per buffer hypothesis, its episodes ordered by window count (longest
/// first), so the episodes that reach window `w` are a prefix.
#[derive(Debug, Clone)]
struct EpisodeIndex {
    by_length: Vec<u32>,
    counts_desc: Vec<u32>,
}

impl EpisodeIndex {
    fn new(window_counts: &[u32]) -> Self {
        let mut by_length: Vec<u32> = (0..window_counts.len() as u32).collect();
        by_length.sort_by_key(|&e| std::cmp::Reverse(window_counts[e as usize]));
        let counts_desc = by_length
            .iter()
            .map(|&e| window_counts[e as usize])
            .collect();
        Self {
            by_length,
            counts_desc,
        }
    }

    /// How many episodes have a window `w`.
    #[inline]
    fn reaching(&self, window: usize) -> usize {
        self.counts_desc.partition_point(|&c| c as usize > window)
    }
}

/// The online adapter: base and adapted actor plus the buffer to draw from.
#[derive(Debug, Clone)]
pub struct ColaAdapter {
    config: ColaConfig,
    buffer: GradientBuffer,
    /// Belief index → buffer hypothesis index.
    buffer_index: Vec<Option<usize>>,
    episodes: Vec<EpisodeIndex>,
    base: Box<[f32]>,
    adapted: Box<[f32]>,
    sum: Box<[f32; ACTOR_PARAMS]>,
    /// Per buffer hypothesis and episode: times drawn in this update.
    hits: Vec<Vec<u32>>,
    /// Episodes drawn in this update for the current hypothesis (capacity D).
    touched: Vec<u32>,
    /// Draws per belief hypothesis for the update in progress.
    allocation: Vec<u32>,
    /// Working space of the vote split.
    remainders: Vec<u64>,
    /// Most likely hypothesis of each of the last L steps (ring).
    votes: Vec<usize>,
    vote_count: usize,
    stats: ColaStats,
}

impl ColaAdapter {
    /// `hypotheses` are the belief's names in probability order. Belief
    /// hypotheses the buffer lacks are allowed (their draws are skipped),
    /// but at least one must match.
    pub fn new<S: AsRef<str>>(
        base_actor: &[f32],
        buffer: GradientBuffer,
        hypotheses: &[S],
        config: ColaConfig,
    ) -> Result<Self, ColaError> {
        if base_actor.len() != ACTOR_PARAMS {
            return Err(ColaError::BaseLength {
                found: base_actor.len(),
            });
        }
        if config.window_length != buffer.window_length() {
            return Err(ColaError::WindowLength {
                config: config.window_length,
                buffer: buffer.window_length(),
            });
        }
        if config.draws == 0 {
            return Err(ColaError::NoDraws);
        }
        if !config.alpha.is_finite() {
            return Err(ColaError::Alpha(config.alpha));
        }
        let buffer_index: Vec<Option<usize>> = hypotheses
            .iter()
            .map(|h| {
                buffer
                    .hypotheses()
                    .iter()
                    .position(|b| b.name() == h.as_ref())
            })
            .collect();
        if buffer_index.iter().all(Option::is_none) {
            return Err(ColaError::NoCommonHypothesis {
                belief: hypotheses.iter().map(|h| h.as_ref().to_owned()).collect(),
                buffer: buffer
                    .hypotheses()
                    .iter()
                    .map(|b| b.name().to_owned())
                    .collect(),
            });
        }
        let episodes = buffer
            .hypotheses()
            .iter()
            .map(|h| EpisodeIndex::new(h.window_counts()))
            .collect();
        let hits = buffer
            .hypotheses()
            .iter()
            .map(|h| vec![0; h.episodes()])
            .collect();
        let n = hypotheses.len();
        let draws = config.draws;
        Ok(Self {
            votes: vec![0; config.window_length as usize],
            config,
            buffer,
            buffer_index,
            episodes,
            base: base_actor.into(),
            adapted: base_actor.into(),
            sum: Box::new([0.0; ACTOR_PARAMS]),
            hits,
            touched: Vec::with_capacity(draws),
            allocation: vec![0; n],
            remainders: vec![0; n],
            vote_count: 0,
            stats: ColaStats {
                draws_per_hypothesis: vec![0; n],
                ..ColaStats::default()
            },
        })
    }

    /// Episode start: back to the base actor, votes and counts cleared.
    pub fn reset(&mut self) {
        self.adapted.copy_from_slice(&self.base);
        self.vote_count = 0;
        self.stats.updates_applied = 0;
        self.stats.skipped_draws = 0;
        self.stats.draws_per_hypothesis.fill(0);
    }

    /// The current (adapted) actor parameters.
    pub fn params(&self) -> &[f32] {
        &self.adapted
    }

    pub fn base_params(&self) -> &[f32] {
        &self.base
    }

    pub fn config(&self) -> &ColaConfig {
        &self.config
    }

    pub fn buffer(&self) -> &GradientBuffer {
        &self.buffer
    }

    /// Number of belief hypotheses `on_step` expects.
    pub fn hypothesis_count(&self) -> usize {
        self.buffer_index.len()
    }

    pub fn stats(&self) -> &ColaStats {
        &self.stats
    }

    /// Call once per step `t` of the episode (0 at reset) with the belief
    /// after `s_t`, before acting. At `t = kL` (k ≥ 1) it adapts the actor
    /// with gradients of window `k`, the one covering steps `[t, t+L)`.
    /// Returns whether the actor changed.
    pub fn on_step(&mut self, step: u32, belief: &[f32], rng: &mut impl Rng) -> bool {
        assert_eq!(
            belief.len(),
            self.buffer_index.len(),
            "belief length differs from the hypotheses the adapter was built for"
        );
        self.record_vote(belief);
        let l = self.config.window_length;
        if step < l || !step.is_multiple_of(l) {
            return false;
        }
        self.update((step / l) as usize, belief, rng)
    }

    fn record_vote(&mut self, belief: &[f32]) {
        let len = self.votes.len();
        self.votes[self.vote_count % len] = argmax(belief);
        self.vote_count += 1;
    }

    fn update(&mut self, window: usize, belief: &[f32], rng: &mut impl Rng) -> bool {
        let draws = self.config.draws;
        let allocated = match self.config.mix_rule {
            MixRule::Belief => sample_allocation(belief, draws, &mut self.allocation, rng),
            MixRule::ArgmaxVotes => {
                let recorded = self.vote_count.min(self.votes.len());
                self.allocation.fill(0);
                for &v in &self.votes[..recorded] {
                    self.allocation[v] += 1;
                }
                split_by_votes(&mut self.allocation, &mut self.remainders, draws)
            }
        };
        if !allocated {
            self.stats.skipped_draws += draws as u64;
            return false;
        }
        self.sum.fill(0.0);
        let mut drawn = 0u64;
        for h in 0..self.allocation.len() {
            let wanted = u64::from(self.allocation[h]);
            let source = self.buffer_index[h].map(|b| (b, self.episodes[b].reaching(window)));
            let Some((b, reaching)) = source.filter(|&(_, r)| r > 0) else {
                self.stats.skipped_draws += wanted;
                continue;
            };
            // Draw all episodes first, then read each distinct gradient
            // once with its multiplicity: Σ g is the same, and a small
            // buffer (many repeats) costs far fewer memory reads.
            let index = &self.episodes[b];
            let hits = &mut self.hits[b];
            for _ in 0..wanted {
                // Uniform over the episodes that reach the window: the same
                // distribution as redrawing a random episode until one does.
                let episode = index.by_length[rng.random_range(0..reaching)];
                if hits[episode as usize] == 0 {
                    self.touched.push(episode);
                }
                hits[episode as usize] += 1;
            }
            let gradients = &self.buffer.hypotheses()[b];
            for &episode in &self.touched {
                let e = episode as usize;
                gradients.accumulate(e, window, hits[e] as f32, &mut self.sum);
                hits[e] = 0;
            }
            self.touched.clear();
            self.stats.draws_per_hypothesis[h] += wanted;
            drawn += wanted;
        }
        if drawn == 0 {
            return false;
        }
        // Divide by D, not by the gradients found: a skipped draw counts as
        // a zero gradient, so missing data shrinks the step instead of
        // re-weighting the mix towards the hypotheses that have data.
        let scale = self.config.alpha / draws as f32;
        self.adapted
            .iter_mut()
            .zip(self.sum.iter())
            .for_each(|(theta, s)| *theta -= scale * s);
        self.stats.updates_applied += 1;
        true
    }
}

/// D categorical draws from `weights` (need not be normalised), counted per
/// hypothesis into `out`. False when the weights give no distribution.
fn sample_allocation(weights: &[f32], draws: usize, out: &mut [u32], rng: &mut impl Rng) -> bool {
    let total: f32 = weights.iter().sum();
    if !total.is_finite() || total <= 0.0 || weights.iter().any(|&w| w < 0.0) {
        return false;
    }
    out.fill(0);
    for _ in 0..draws {
        let mut u = rng.random::<f32>() * total;
        // The last positive weight takes any round-off remainder.
        let mut pick = weights.iter().rposition(|&w| w > 0.0).unwrap_or(0);
        for (i, &w) in weights.iter().enumerate() {
            if u < w {
                pick = i;
                break;
            }
            u -= w;
        }
        out[pick] += 1;
    }
    true
}

/// Turns vote counts (in place) into a split of `draws` proportional to
/// them: floors first, then one more draw each to the largest remainders
/// (ties: lower index). False when there are no votes.
fn split_by_votes(votes: &mut [u32], remainders: &mut [u64], draws: usize) -> bool {
    let total: u64 = votes.iter().map(|&v| u64::from(v)).sum();
    if total == 0 {
        return false;
    }
    let draws = draws as u64;
    let mut given = 0u64;
    for (v, r) in votes.iter_mut().zip(remainders.iter_mut()) {
        let share = u64::from(*v) * draws;
        *v = (share / total) as u32;
        *r = share % total;
        given += u64::from(*v);
    }
    while given < draws {
        let best = argmax(remainders);
        votes[best] += 1;
        remainders[best] = 0;
        given += 1;
    }
    true
}
