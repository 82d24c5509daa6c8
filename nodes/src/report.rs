//! What the simulator reports: one record per episode, the per-episode log
//! line, and the end-of-run summary (table and JSON).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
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

fn mean(values: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for v in values {
        if v.is_finite() {
            s += v;
            n += 1;
        }
    }
    (n > 0).then(|| s / n as f64)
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
    pub decision_latency_p50_us: Option<f64>,
    pub decision_latency_p99_us: Option<f64>,
    pub round_trip_p50_us: Option<f64>,
    pub round_trip_p99_us: Option<f64>,
}

impl SummaryRow {
    pub fn of(name: &str, eps: &[&EpisodeRecord]) -> SummaryRow {
        let count = |o: EpisodeOutcome| eps.iter().filter(|e| e.outcome == o).count();
        let finished = eps
            .iter()
            .filter(|e| e.outcome != EpisodeOutcome::Interrupted)
            .count();
        let collisions = count(EpisodeOutcome::Collision);
        let lat: Vec<f64> = eps
            .iter()
            .flat_map(|e| e.decision_latency_us.iter().copied())
            .collect();
        let rtt: Vec<f64> = eps
            .iter()
            .flat_map(|e| e.round_trip_us.iter().copied())
            .collect();
        let beliefs: u64 = eps.iter().map(|e| e.beliefs as u64).sum();
        let correct: u64 = eps.iter().map(|e| e.beliefs_correct as u64).sum();
        let with_final: Vec<bool> = eps
            .iter()
            .filter_map(|e| e.final_belief.as_ref().map(|b| *b == e.pedestrian_model))
            .collect();
        SummaryRow {
            pedestrian_model: name.to_string(),
            episodes: eps.len(),
            collisions,
            arrivals: count(EpisodeOutcome::Arrived),
            timeouts: count(EpisodeOutcome::Timeout),
            interrupted: count(EpisodeOutcome::Interrupted),
            collision_rate: if finished > 0 {
                collisions as f64 / finished as f64
            } else {
                0.0
            },
            mean_return: mean(eps.iter().map(|e| e.car_return)),
            mean_time_to_destination: mean(eps.iter().filter_map(|e| e.time_to_destination)),
            mean_car_speed: mean(eps.iter().map(|e| e.mean_car_speed)),
            min_distance: eps
                .iter()
                .map(|e| e.min_distance)
                .filter(|d| d.is_finite())
                .reduce(f64::min),
            belief_accuracy: (beliefs > 0).then(|| correct as f64 / beliefs as f64),
            final_belief_accuracy: (!with_final.is_empty()).then(|| {
                with_final.iter().filter(|c| **c).count() as f64 / with_final.len() as f64
            }),
            mean_cola_updates: mean(eps.iter().map(|e| e.cola_updates as f64)),
            missed_deadlines: eps.iter().map(|e| e.missed_deadlines as u64).sum(),
            safety_overrides: eps.iter().map(|e| e.safety_overrides as u64).sum(),
            shield_overrides: eps.iter().map(|e| e.shield_overrides as u64).sum(),
            assumption_violations: eps.iter().map(|e| e.assumption_violations as u64).sum(),
            belief_fallback_steps: eps.iter().map(|e| e.belief_fallback_steps as u64).sum(),
            commands: eps.iter().map(|e| e.commands as u64).sum(),
            decision_latency_p50_us: percentile(&lat, 0.5),
            decision_latency_p99_us: percentile(&lat, 0.99),
            round_trip_p50_us: percentile(&rtt, 0.5),
            round_trip_p99_us: percentile(&rtt, 0.99),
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
    pub episodes: Vec<EpisodeRecord>,
}

impl Summary {
    pub fn new(mode: &str, wall_time_s: f64, episodes: Vec<EpisodeRecord>) -> Summary {
        let mut by_model: BTreeMap<&str, Vec<&EpisodeRecord>> = BTreeMap::new();
        for e in &episodes {
            by_model.entry(&e.pedestrian_model).or_default().push(e);
        }
        let rows = by_model
            .iter()
            .map(|(name, eps)| SummaryRow::of(name, eps))
            .collect();
        let all: Vec<&EpisodeRecord> = episodes.iter().collect();
        let total = SummaryRow::of("all", &all);
        let steps: u64 = episodes.iter().map(|e| e.steps as u64).sum();
        Summary {
            mode: mode.to_string(),
            wall_time_s,
            steps,
            steps_per_second: if wall_time_s > 0.0 {
                steps as f64 / wall_time_s
            } else {
                0.0
            },
            rows,
            total,
            episodes,
        }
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
        s
    }
}
