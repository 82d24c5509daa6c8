//! What the simulator reports: one record per episode, the per-episode log
//! line, and the end-of-run summary (table and JSON).

use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::fmt::Write as _;

/// Percentile by the nearest-rank method (`q` in [0, 1]); `None` when empty.
pub fn percentile(values: &[f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let rank = (q.clamp(0.0, 1.0) * v.len() as f64).ceil() as usize;
    Some(v[rank.clamp(1, v.len()) - 1])
}

/// How an episode ended, as the simulator reports it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeOutcome {
    /// Still running (not finished yet).
    #[default]
    Running,
    Collision,
    Arrived,
    Timeout,
    /// Stopped by a signal before it ended.
    Interrupted,
}

impl From<lkmrl_sim::Outcome> for EpisodeOutcome {
    fn from(o: lkmrl_sim::Outcome) -> Self {
        match o {
            lkmrl_sim::Outcome::Collision => EpisodeOutcome::Collision,
            lkmrl_sim::Outcome::Arrived => EpisodeOutcome::Arrived,
            lkmrl_sim::Outcome::Timeout => EpisodeOutcome::Timeout,
        }
    }
}

impl EpisodeOutcome {
    pub fn name(self) -> &'static str {
        match self {
            EpisodeOutcome::Running => "running",
            EpisodeOutcome::Collision => "collision",
            EpisodeOutcome::Arrived => "arrived",
            EpisodeOutcome::Timeout => "timeout",
            EpisodeOutcome::Interrupted => "interrupted",
        }
    }
}

/// One finished episode as the simulator saw it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode_id: u32,
    pub seed: u64,
    /// True pedestrian model, e.g. `level0_type2`.
    pub pedestrian_model: String,
    pub outcome: EpisodeOutcome,
    pub steps: u32,
    pub car_return: f64,
    pub ped_return: f64,
    /// Seconds; only when arrived.
    pub time_to_destination: Option<f64>,
    pub mean_car_speed: f64,
    pub min_distance: f64,
    /// The car's speed at the collision step, km/h (only on a collision).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub impact_speed_kmh: Option<f64>,
    /// The smallest car–pedestrian gap of the episode as the sim crate
    /// measures it, m: negative after a collision (`min_distance` is it
    /// clamped at 0); infinite with no pedestrian, then left out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_clearance: Option<f64>,
    pub missed_deadlines: u32,
    /// Belief messages received for this episode.
    pub beliefs: u32,
    /// Of those, how many named the true model as most likely.
    pub beliefs_correct: u32,
    /// `most_likely` of the last belief received for this episode.
    pub final_belief: Option<String>,
    /// Commands received for this episode (for the current step or not).
    pub commands: u32,
    /// Highest `cola_updates` reported by the commands of this episode.
    pub cola_updates: u32,
    /// Commands with `safety_override` set (input gate or shield).
    pub safety_overrides: u32,
    /// Of those, the safety shield's.
    #[serde(default)]
    pub shield_overrides: u32,
    /// Of those, for a pedestrian observed outside the assumed bounds.
    #[serde(default)]
    pub assumption_violations: u32,
    /// Commands decided on the uniform prior (stale or missing belief).
    #[serde(default)]
    pub belief_fallback_steps: u32,
    /// Commands for an earlier step of this episode (arrived after the step
    /// was decided without them).
    #[serde(default)]
    pub late_commands: u32,
    /// Commands for a step not reached yet (no policy should send one).
    #[serde(default)]
    pub early_commands: u32,
    /// Commands whose action code is none of BRAKE, CRUISE, ACCELERATE
    /// (never applied).
    #[serde(default)]
    pub unknown_actions: u32,
    /// `decision_latency_us` of every command (policy-side).
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub decision_latency_us: Vec<f64>,
    /// Observation published → command received, µs (simulator-side).
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub round_trip_us: Vec<f64>,
}

impl EpisodeRecord {
    pub fn belief_accuracy(&self) -> Option<f64> {
        (self.beliefs > 0).then(|| self.beliefs_correct as f64 / self.beliefs as f64)
    }

    /// The per-episode log line.
    pub fn line(&self) -> String {
        let mut s = format!(
            "episode {:>3} {:<13} {:<9} steps {:>3}  return {:>7.2}",
            self.episode_id,
            self.pedestrian_model,
            self.outcome.name().to_uppercase(),
            self.steps,
            self.car_return
        );
        match self.time_to_destination {
            Some(t) => {
                let _ = write!(s, "  t {t:>5.2} s");
            }
            None => s.push_str("  t   -    "),
        }
        let _ = write!(s, "  min dist {:>5.2} m", self.min_distance);
        match (&self.final_belief, self.belief_accuracy()) {
            (Some(b), Some(a)) => {
                let _ = write!(s, "  belief {b} (acc {:>3.0}%)", 100.0 * a);
            }
            _ => s.push_str("  belief -"),
        }
        let _ = write!(
            s,
            "  cola {}  missed {}  shield {}",
            self.cola_updates, self.missed_deadlines, self.shield_overrides
        );
        if self.assumption_violations > 0 {
            let _ = write!(s, " (violations {})", self.assumption_violations);
        }
        if let Some(p50) = percentile(&self.decision_latency_us, 0.5) {
            let _ = write!(s, "  decision p50 {p50:.0} us");
        }
        s
    }
}

/// Aggregate figures over a set of episodes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SummaryRow {
    pub pedestrian_model: String,
    pub episodes: usize,
    pub collisions: usize,
    pub arrivals: usize,
    pub timeouts: usize,
    pub interrupted: usize,
    pub collision_rate: f64,
    pub mean_return: Option<f64>,
    pub mean_time_to_destination: Option<f64>,
    pub mean_car_speed: Option<f64>,
    pub min_distance: Option<f64>,
    /// Fraction of belief messages naming the true model.
    pub belief_accuracy: Option<f64>,
    /// Fraction of episodes whose last belief named the true model.
    pub final_belief_accuracy: Option<f64>,
    pub mean_cola_updates: Option<f64>,
    pub missed_deadlines: u64,
    /// Commands with `safety_override` (input gate or shield).
    pub safety_overrides: u64,
    /// Of those, the safety shield's.
    pub shield_overrides: u64,
    /// Of those, for a pedestrian outside the assumed bounds.
    pub assumption_violations: u64,
    /// Commands decided on the uniform prior.
    pub belief_fallback_steps: u64,
    /// Commands received.
    pub commands: u64,
    pub late_commands: u64,
    pub early_commands: u64,
    pub unknown_actions: u64,
    pub decision_latency_p50_us: Option<f64>,
    pub decision_latency_p99_us: Option<f64>,
    pub round_trip_p50_us: Option<f64>,
    pub round_trip_p99_us: Option<f64>,
}

/// A finite-only running mean.
#[derive(Debug, Clone, Copy, Default)]
struct MeanAcc {
    sum: f64,
    n: u64,
}

impl MeanAcc {
    fn add(&mut self, v: f64) {
        if v.is_finite() {
            self.sum += v;
            self.n += 1;
        }
    }

    fn get(&self) -> Option<f64> {
        (self.n > 0).then(|| self.sum / self.n as f64)
    }
}

/// Latency samples kept per summary row. Below this every sample is kept
/// and percentiles are exact; above it a uniform reservoir sample of this
/// size is (Algorithm R, fixed seed), so memory stays bounded on endless
/// runs.
pub const LATENCY_SAMPLES: usize = 1 << 16;

/// A bounded uniform sample of a stream (deterministic).
#[derive(Debug, Clone)]
struct Reservoir {
    values: Vec<f64>,
    seen: u64,
    rng: u64,
}

impl Default for Reservoir {
    fn default() -> Self {
        Self {
            values: Vec::new(),
            seen: 0,
            rng: 0x9E37_79B9_7F4A_7C15,
        }
    }
}

impl Reservoir {
    fn add(&mut self, v: f64) {
        if !v.is_finite() {
            return;
        }
        self.seen += 1;
        if self.values.len() < LATENCY_SAMPLES {
            self.values.push(v);
            return;
        }
        // splitmix64: a uniform index in [0, seen).
        self.rng = self.rng.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.rng;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        let j = ((z ^ (z >> 31)) % self.seen) as usize;
        if j < LATENCY_SAMPLES {
            self.values[j] = v;
        }
    }
}

/// One row of the summary, built one episode at a time in bounded memory.
#[derive(Debug, Clone, Default)]
struct RowAccumulator {
    episodes: usize,
    collisions: usize,
    arrivals: usize,
    timeouts: usize,
    interrupted: usize,
    car_return: MeanAcc,
    time_to_destination: MeanAcc,
    car_speed: MeanAcc,
    min_distance: Option<f64>,
    beliefs: u64,
    beliefs_correct: u64,
    with_final_belief: u64,
    final_belief_correct: u64,
    cola_updates: MeanAcc,
    missed_deadlines: u64,
    safety_overrides: u64,
    shield_overrides: u64,
    assumption_violations: u64,
    belief_fallback_steps: u64,
    commands: u64,
    late_commands: u64,
    early_commands: u64,
    unknown_actions: u64,
    decision_latency: Reservoir,
    round_trip: Reservoir,
}

impl RowAccumulator {
    fn add(&mut self, e: &EpisodeRecord) {
        self.episodes += 1;
        match e.outcome {
            EpisodeOutcome::Collision => self.collisions += 1,
            EpisodeOutcome::Arrived => self.arrivals += 1,
            EpisodeOutcome::Timeout => self.timeouts += 1,
            EpisodeOutcome::Interrupted => self.interrupted += 1,
            EpisodeOutcome::Running => {}
        }
        self.car_return.add(e.car_return);
        if let Some(t) = e.time_to_destination {
            self.time_to_destination.add(t);
        }
        self.car_speed.add(e.mean_car_speed);
        if e.min_distance.is_finite() {
            self.min_distance = Some(
                self.min_distance
                    .map_or(e.min_distance, |d| d.min(e.min_distance)),
            );
        }
        self.beliefs += e.beliefs as u64;
        self.beliefs_correct += e.beliefs_correct as u64;
        if let Some(b) = &e.final_belief {
            self.with_final_belief += 1;
            self.final_belief_correct += u64::from(*b == e.pedestrian_model);
        }
        self.cola_updates.add(e.cola_updates as f64);
        self.missed_deadlines += e.missed_deadlines as u64;
        self.safety_overrides += e.safety_overrides as u64;
        self.shield_overrides += e.shield_overrides as u64;
        self.assumption_violations += e.assumption_violations as u64;
        self.belief_fallback_steps += e.belief_fallback_steps as u64;
        self.commands += e.commands as u64;
        self.late_commands += e.late_commands as u64;
        self.early_commands += e.early_commands as u64;
        self.unknown_actions += e.unknown_actions as u64;
        for &v in &e.decision_latency_us {
            self.decision_latency.add(v);
        }
        for &v in &e.round_trip_us {
            self.round_trip.add(v);
        }
    }

    fn row(&self, name: &str) -> SummaryRow {
        let finished = self.episodes - self.interrupted;
        let ratio = |a: u64, b: u64| (b > 0).then(|| a as f64 / b as f64);
        let lat = &self.decision_latency.values;
        let rtt = &self.round_trip.values;
        SummaryRow {
            pedestrian_model: name.to_string(),
            episodes: self.episodes,
            collisions: self.collisions,
            arrivals: self.arrivals,
            timeouts: self.timeouts,
            interrupted: self.interrupted,
            collision_rate: ratio(self.collisions as u64, finished as u64).unwrap_or(0.0),
            mean_return: self.car_return.get(),
            mean_time_to_destination: self.time_to_destination.get(),
            mean_car_speed: self.car_speed.get(),
            min_distance: self.min_distance,
            belief_accuracy: ratio(self.beliefs_correct, self.beliefs),
            final_belief_accuracy: ratio(self.final_belief_correct, self.with_final_belief),
            mean_cola_updates: self.cola_updates.get(),
            missed_deadlines: self.missed_deadlines,
            safety_overrides: self.safety_overrides,
            shield_overrides: self.shield_overrides,
            assumption_violations: self.assumption_violations,
            belief_fallback_steps: self.belief_fallback_steps,
            commands: self.commands,
            late_commands: self.late_commands,
            early_commands: self.early_commands,
            unknown_actions: self.unknown_actions,
            decision_latency_p50_us: percentile(lat, 0.5),
            decision_latency_p99_us: percentile(lat, 0.99),
            round_trip_p50_us: percentile(rtt, 0.5),
            round_trip_p99_us: percentile(rtt, 0.99),
        }
    }
}

/// Episode records listed in a summary: the latest ones (every episode of
/// a run up to this length; the aggregate rows always cover all).
pub const LISTED_EPISODES: usize = 1000;

/// Builds a [`Summary`] one episode at a time; its memory does not grow
/// with the number of episodes (runs with `episodes: 0` go on for ever).
#[derive(Debug, Clone, Default)]
pub struct SummaryBuilder {
    rows: BTreeMap<String, RowAccumulator>,
    total: RowAccumulator,
    steps: u64,
    listed: VecDeque<EpisodeRecord>,
    omitted: u64,
}

impl SummaryBuilder {
    pub fn add(&mut self, record: EpisodeRecord) {
        self.total.add(&record);
        match self.rows.get_mut(&record.pedestrian_model) {
            Some(row) => row.add(&record),
            None => {
                let mut row = RowAccumulator::default();
                row.add(&record);
                self.rows.insert(record.pedestrian_model.clone(), row);
            }
        }
        self.steps += record.steps as u64;
        if self.listed.len() == LISTED_EPISODES {
            self.listed.pop_front();
            self.omitted += 1;
        }
        self.listed.push_back(record);
    }

    /// Latency samples and listed records held (for the memory test).
    pub fn retained(&self) -> usize {
        self.rows
            .values()
            .chain(std::iter::once(&self.total))
            .map(|r| r.decision_latency.values.len() + r.round_trip.values.len())
            .sum::<usize>()
            + self.listed.len()
    }

    pub fn summary(&self, mode: &str, wall_time_s: f64) -> Summary {
        Summary {
            mode: mode.to_string(),
            wall_time_s,
            steps: self.steps,
            steps_per_second: if wall_time_s > 0.0 {
                self.steps as f64 / wall_time_s
            } else {
                0.0
            },
            rows: self.rows.iter().map(|(name, r)| r.row(name)).collect(),
            total: self.total.row("all"),
            episodes: self.listed.iter().cloned().collect(),
            earlier_episodes_omitted: self.omitted,
            other_episode_commands: 0,
        }
    }
}

/// The end-of-run summary: one row per pedestrian model, then all.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub mode: String,
    pub wall_time_s: f64,
    pub steps: u64,
    pub steps_per_second: f64,
    pub rows: Vec<SummaryRow>,
    pub total: SummaryRow,
    /// The latest [`LISTED_EPISODES`] episodes.
    pub episodes: Vec<EpisodeRecord>,
    /// Episodes counted in the rows but no longer listed.
    #[serde(default)]
    pub earlier_episodes_omitted: u64,
    /// Commands for an episode other than the one running (ignored).
    #[serde(default)]
    pub other_episode_commands: u64,
}

impl Summary {
    /// Writes the summary as pretty JSON (what `--summary-json` names).
    pub fn write_json(&self, path: &std::path::Path) -> anyhow::Result<()> {
        let json = serde_json::to_string_pretty(self)?;
        std::fs::write(path, json + "\n")
            .map_err(|e| anyhow::anyhow!("cannot write the summary to {}: {e}", path.display()))
    }

    pub fn new(mode: &str, wall_time_s: f64, episodes: Vec<EpisodeRecord>) -> Summary {
        let mut b = SummaryBuilder::default();
        for e in episodes {
            b.add(e);
        }
        b.summary(mode, wall_time_s)
    }

    /// The summary table (plain text, fixed width).
    pub fn table(&self) -> String {
        fn opt(v: Option<f64>, scale: f64, prec: usize) -> String {
            v.map_or("-".into(), |x| format!("{:.*}", prec, x * scale))
        }
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{:<13} {:>4} {:>9} {:>6} {:>6} {:>8} {:>8} {:>8} {:>8} {:>6} {:>6} {:>4} {:>6} {:>9} {:>9}",
            "pedestrian",
            "eps",
            "collision",
            "arrive",
            "t_dest",
            "return",
            "belief",
            "final_b",
            "cola_upd",
            "missed",
            "shield",
            "viol",
            "fallbk",
            "dec_p50us",
            "dec_p99us"
        );
        for r in self.rows.iter().chain(std::iter::once(&self.total)) {
            if std::ptr::eq(r, &self.total) {
                let _ = writeln!(s, "{}", "-".repeat(124));
            }
            let _ = writeln!(
                s,
                "{:<13} {:>4} {:>8.1}% {:>6} {:>6} {:>8} {:>7}% {:>7}% {:>8} {:>6} {:>6} {:>4} {:>6} {:>9} {:>9}",
                r.pedestrian_model,
                r.episodes,
                100.0 * r.collision_rate,
                r.arrivals,
                opt(r.mean_time_to_destination, 1.0, 2),
                opt(r.mean_return, 1.0, 2),
                opt(r.belief_accuracy, 100.0, 1),
                opt(r.final_belief_accuracy, 100.0, 1),
                opt(r.mean_cola_updates, 1.0, 1),
                r.missed_deadlines,
                r.shield_overrides,
                r.assumption_violations,
                r.belief_fallback_steps,
                opt(r.decision_latency_p50_us, 1.0, 0),
                opt(r.decision_latency_p99_us, 1.0, 0),
            );
        }
        let t = &self.total;
        let _ = writeln!(
            s,
            "mode {}: {} episodes, {} steps in {:.1} s ({:.0} steps/s); round trip obs->cmd p50 {} us, p99 {} us",
            self.mode,
            t.episodes,
            self.steps,
            self.wall_time_s,
            self.steps_per_second,
            opt(t.round_trip_p50_us, 1.0, 0),
            opt(t.round_trip_p99_us, 1.0, 0)
        );
        let _ = write!(
            s,
            "collision rate {:.1}%  mean time to destination {} s  belief accuracy {}%  COLA updates/episode {}  decision latency p50 {} us p99 {} us",
            100.0 * t.collision_rate,
            opt(t.mean_time_to_destination, 1.0, 2),
            opt(t.belief_accuracy, 100.0, 1),
            opt(t.mean_cola_updates, 1.0, 1),
            opt(t.decision_latency_p50_us, 1.0, 0),
            opt(t.decision_latency_p99_us, 1.0, 0)
        );
        let share = |n: u64| {
            if t.commands > 0 {
                format!(
                    "{:.1}% of {} commands",
                    100.0 * n as f64 / t.commands as f64,
                    t.commands
                )
            } else {
                "no commands".into()
            }
        };
        let _ = write!(
            s,
            "\nsafety shield overrides {} ({}), of which assumption violations {}; other safety overrides {}; decisions on the fallback belief {}",
            t.shield_overrides,
            share(t.shield_overrides),
            t.assumption_violations,
            t.safety_overrides - t.shield_overrides.min(t.safety_overrides),
            t.belief_fallback_steps
        );
        let _ = write!(
            s,
            "\nmissed deadlines {}; stray commands: late {}, early {}, for other episodes {}; unknown action codes {}",
            t.missed_deadlines,
            t.late_commands,
            t.early_commands,
            self.other_episode_commands,
            t.unknown_actions
        );
        s
    }
}
