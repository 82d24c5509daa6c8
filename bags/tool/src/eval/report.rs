//! What `lkmrl-bag eval` reports: per-episode results, the whole report
//! (`summary.json` is its JSON form), its Markdown form (`report.md`), and
//! the per-step traces the plots draw.

use serde::Serialize;
use std::fmt::Write as _;
use std::path::PathBuf;

/// Per-episode results.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeEval {
    pub episode_id: u32,
    pub steps: usize,
    /// Recorded outcome (`running` when no final status was recorded).
    pub outcome: String,
    pub true_model: Option<String>,
    /// Replayed decisions [brake, cruise, accelerate].
    pub decisions: [u32; 3],
    /// Recorded decisions [brake, cruise, accelerate].
    pub recorded_decisions: [u32; 3],
    pub commands_compared: u32,
    /// Compared steps whose replayed action equals the recorded one.
    pub commands_agreeing: u32,
    /// `commands_agreeing / commands_compared`.
    pub agreement: Option<f64>,
    /// Mean total-variation distance of the action probabilities.
    pub mean_probability_tv: Option<f64>,
    pub safety_overrides_recorded: u32,
    /// Replayed decisions the safety shield overrode.
    pub shield_overrides: u32,
    /// Replayed decisions overridden by the shield or the input gate.
    pub safety_overrides: u32,
    /// Of the shield's, those made because the pedestrian was seen outside
    /// the shield's assumed dynamics bounds.
    pub assumption_violations: u32,
    /// Steps with a replayed belief and a known true model.
    pub belief_steps: u32,
    /// Of those, steps whose most likely replayed hypothesis is the truth.
    pub belief_correct_steps: u32,
    /// `belief_correct_steps / belief_steps`.
    pub belief_accuracy: Option<f64>,
    pub final_true_probability: Option<f64>,
    /// The recorded belief's accuracy (from pedestrian_belief).
    pub recorded_belief_accuracy: Option<f64>,
    pub min_clearance_m: f64,
    /// `min_distance` of the last recorded episode_status (includes the final step).
    pub recorded_min_distance_m: Option<f64>,
    pub min_ttc_s: Option<f64>,
    pub cola_updates: u64,
    pub recorded_cola_updates: Option<u32>,
    /// Log time from the first to the last observation, s (wall time in a
    /// lock-step recording).
    pub duration_s: f64,
    /// Simulation time of the last observation, `step × dt`, s.
    pub sim_duration_s: f64,
}

/// The whole evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub bag: PathBuf,
    pub output: PathBuf,
    pub policy: String,
    pub cola: bool,
    /// The replay ran with the safety shield (the node's default).
    pub shield: bool,
    /// `replayed`, `recorded` or `oracle`.
    pub belief_source: String,
    pub hypotheses: Vec<String>,
    pub episodes: Vec<EpisodeEval>,
    pub observations: usize,
    /// Messages read from the bag (its four lkmrl topics).
    pub messages: u64,
    /// Agreeing steps over compared steps, all episodes pooled, with its
    /// 95 % Wilson interval.
    pub overall_agreement: Option<f64>,
    pub overall_agreement_ci: Option<(f64, f64)>,
    /// Correct steps over steps with a known truth, pooled, with its 95 %
    /// Wilson interval.
    pub overall_belief_accuracy: Option<f64>,
    pub overall_belief_accuracy_ci: Option<(f64, f64)>,
    pub min_clearance_m: Option<f64>,
    pub min_ttc_s: Option<f64>,
    /// A vehicle drive's bridge totals and vehicle-command agreement.
    pub drive: Option<super::DriveEval>,
    pub plots: Vec<PathBuf>,
}

impl std::fmt::Display for EvalReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "evaluated {} episodes ({} observations) of {} with {}{}",
            self.episodes.len(),
            self.observations,
            self.bag.display(),
            self.policy,
            if self.cola { " + COLA" } else { "" }
        )?;
        writeln!(
            f,
            "  agreement with recorded commands: {}",
            pct_ci(self.overall_agreement, self.overall_agreement_ci)
        )?;
        if let Some(d) = &self.drive {
            writeln!(
                f,
                "  drive: {} scenes from {} odometry and {} object lists ({} refused), \
                 {} vehicle commands, {} fallback brakes",
                d.bridge.scenes,
                d.bridge.odometry,
                d.bridge.objects,
                d.bridge.refused_frame + d.bridge.refused_non_finite + d.bridge.refused_paths,
                d.vehicle_commands,
                d.fallback_commands
            )?;
            writeln!(
                f,
                "  agreement with recorded vehicle commands: {}",
                pct_ci(d.vehicle_agreement, d.vehicle_agreement_ci)
            )?;
        }
        writeln!(
            f,
            "  belief accuracy (replayed):       {}",
            pct_ci(
                self.overall_belief_accuracy,
                self.overall_belief_accuracy_ci
            )
        )?;
        writeln!(
            f,
            "  min clearance: {}   min TTC: {}",
            self.min_clearance_m
                .map_or("n/a".into(), |v| format!("{v:.2} m")),
            self.min_ttc_s.map_or("n/a".into(), |v| format!("{v:.2} s"))
        )?;
        write!(f, "  report: {}", self.output.join("report.md").display())
    }
}

/// A share in percent with its 95 % Wilson interval, e.g.
/// `97.5 % [96.9, 98.0]`.
fn pct_ci(v: Option<f64>, ci: Option<(f64, f64)>) -> String {
    match (v, ci) {
        (Some(v), Some((lo, hi))) => {
            format!("{:.1} % [{:.1}, {:.1}]", 100.0 * v, 100.0 * lo, 100.0 * hi)
        }
        _ => "n/a".to_string(),
    }
}

/// One evaluated step (kept for the plots), at simulation time `t` (s
/// since the episode's start).
#[derive(Debug, Clone)]
pub(crate) struct StepTrace {
    pub(crate) t: f64,
    pub(crate) belief: Vec<f32>,
    pub(crate) recorded_belief: Option<Vec<f32>>,
    pub(crate) action: i8,
    pub(crate) recorded_action: Option<i8>,
    pub(crate) clearance: f32,
    pub(crate) ttc: Option<f32>,
    pub(crate) speed: f32,
}

/// `report.md`.
pub(crate) fn markdown(r: &EvalReport) -> String {
    let pct = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{:.1} %", 100.0 * v));
    let num =
        |v: Option<f64>, unit: &str| v.map_or("n/a".to_string(), |v| format!("{v:.2} {unit}"));
    let mut s = String::new();
    let _ = writeln!(s, "# Bag playback evaluation\n");
    let _ = writeln!(s, "- bag: `{}`", r.bag.display());
    let _ = writeln!(
        s,
        "- policy: `{}`{}",
        r.policy,
        if r.cola {
            " with COLA"
        } else {
            " (base, no COLA)"
        }
    );
    let _ = writeln!(s, "- hypotheses: {}", r.hypotheses.join(", "));
    let _ = writeln!(s, "- belief fed to COLA: {}", r.belief_source);
    let _ = writeln!(
        s,
        "- episodes: {}, observations: {}",
        r.episodes.len(),
        r.observations
    );
    let _ = writeln!(
        s,
        "- agreement with the recorded commands: **{}**",
        pct_ci(r.overall_agreement, r.overall_agreement_ci)
    );
    if let Some(d) = &r.drive {
        let b = &d.bridge;
        let _ = writeln!(
            s,
            "- vehicle drive through the vehicle bridge's core: odometry `{}`, objects `{}`, \
             recorded commands {}",
            d.odometry_topic,
            d.objects_topic,
            d.command_topic
                .as_deref()
                .map_or("none".into(), |t| format!(
                    "`{t}` ({})",
                    d.recorded_vehicle_commands
                ))
        );
        let _ = writeln!(
            s,
            "- bridge: {} odometry, {} object lists, {} scenes; refused: {} frame, {} non-finite, \
             {} paths; dropped objects: {} by class, {} out of range, {} over the limit; \
             {} time jumps; {} fallbacks, {} fallback brakes",
            b.odometry,
            b.objects,
            b.scenes,
            b.refused_frame,
            b.refused_non_finite,
            b.refused_paths,
            b.dropped_class,
            b.dropped_out_of_range,
            b.dropped_too_many,
            b.time_jumps,
            b.fallbacks,
            d.fallback_commands
        );
        let _ = writeln!(
            s,
            "- agreement with the recorded vehicle commands (speed and acceleration within 1e-4): \
             **{}** of {} compared",
            pct_ci(d.vehicle_agreement, d.vehicle_agreement_ci),
            d.vehicle_commands_compared
        );
    }
    let _ = writeln!(
        s,
        "- belief accuracy (replayed filter, most likely = true model): {}",
        pct_ci(r.overall_belief_accuracy, r.overall_belief_accuracy_ci)
    );
    let _ = writeln!(
        s,
        "- minimum clearance: {}, minimum time to collision: {}\n",
        num(r.min_clearance_m, "m"),
        num(r.min_ttc_s, "s")
    );
    let _ = writeln!(s, "Decisions are the replayed policy's greedy actions (B/C/A = brake, cruise, accelerate). \
        Agreement compares them with the recorded `control_command` of the same step; TV is the mean \
        total-variation distance between the replayed and recorded action probabilities. Clearance and \
        TTC come from the observation values and the scenario geometry (TTC: time until the car's passage \
        of the crossing overlaps the pedestrian's presence in the car's corridor, constant speeds).\n");
    let _ = writeln!(s, "| episode | steps | outcome | true model | decisions B/C/A | recorded B/C/A | agreement | TV | belief acc. | recorded belief acc. | P(true) at end | min clearance (m) | recorded min distance (m) | min TTC (s) | COLA updates (replay/recorded) |");
    let _ = writeln!(
        s,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for e in &r.episodes {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {}/{}/{} | {}/{}/{} | {} | {} | {} | {} | {} | {:.2} | {} | {} | {}/{} |",
            e.episode_id,
            e.steps,
            e.outcome,
            e.true_model.as_deref().unwrap_or("—"),
            e.decisions[0],
            e.decisions[1],
            e.decisions[2],
            e.recorded_decisions[0],
            e.recorded_decisions[1],
            e.recorded_decisions[2],
            pct(e.agreement),
            e.mean_probability_tv.map_or("n/a".into(), |v| format!("{v:.3}")),
            pct(e.belief_accuracy),
            pct(e.recorded_belief_accuracy),
            e.final_true_probability.map_or("n/a".into(), |v| format!("{v:.2}")),
            e.min_clearance_m,
            e.recorded_min_distance_m.map_or("—".into(), |v| format!("{v:.2}")),
            e.min_ttc_s.map_or("—".into(), |v| format!("{v:.2}")),
            e.cola_updates,
            e.recorded_cola_updates.map_or("—".into(), |v| v.to_string()),
        );
    }
    if !r.plots.is_empty() {
        let _ = writeln!(s, "\n## Plots\n");
        for p in &r.plots {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let _ = writeln!(s, "![{name}]({name})");
        }
    }
    s
}
