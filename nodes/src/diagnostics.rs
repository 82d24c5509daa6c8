//! `/diagnostics` without DDS: what each node reports once a period
//! (`diagnostics.period_s`, 1 s) as `diagnostic_msgs/DiagnosticStatus`es,
//! following `diagnostic_updater`'s conventions — one status per concern,
//! named `<node>: <concern>` (`lkmrl_policy: safety shield`), a
//! `hardware_id`, level OK / WARN / ERROR / STALE, key/values.
//!
//! Fed from the cores' counters: the reporters keep the counts of the
//! previous report and give per-period figures plus totals (since the core
//! was configured). The only per-step work is
//! [`PolicyDiagnostics::record_decision`] (a push into a pre-allocated
//! window, no allocation, no log) and the [`LoadCounter`]'s increments;
//! everything else runs at report time.
//! Levels and keys are documented in docs/nodes.md ("Diagnostics").

use crate::config::{DiagnosticsParams, PolicyDiagnosticsParams};
use crate::inference_core::{InferenceCore, InferenceCounts};
use crate::lifecycle::{Managed, ModelFile, StateId};
use crate::policy_core::{PolicyCore, PolicyCounts};
use crate::report::percentile;
use crate::sim_core::SimProgress;
use lkmrl_msgs::{DiagnosticArray, DiagnosticStatus, KeyValue};
use std::collections::BTreeMap;
use std::fmt::{Display, Write as _};
use std::time::Duration;

pub const OK: u8 = DiagnosticStatus::OK;
pub const WARN: u8 = DiagnosticStatus::WARN;
pub const ERROR: u8 = DiagnosticStatus::ERROR;
pub const STALE: u8 = DiagnosticStatus::STALE;

/// Level name as `ros2 topic echo` users know them.
pub fn level_name(level: u8) -> &'static str {
    match level {
        OK => "OK",
        WARN => "WARN",
        ERROR => "ERROR",
        STALE => "STALE",
        _ => "?",
    }
}

/// `/lkmrl/policy` → `lkmrl_policy`: the status-name prefix of a node
/// (unique per namespace and node, like diagnostic_updater's node name).
pub fn status_prefix(fqn: &str) -> String {
    fqn.trim_matches('/').replace('/', "_")
}

/// Name prefix and hardware id of a node's statuses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    prefix: String,
    hardware_id: String,
}

impl Identity {
    /// `hardware_id` empty = the node's fully qualified name.
    pub fn new(fqn: &str, hardware_id: &str) -> Self {
        Self {
            prefix: status_prefix(fqn),
            hardware_id: if hardware_id.is_empty() {
                fqn.to_string()
            } else {
                hardware_id.to_string()
            },
        }
    }

    fn status(&self, concern: &str) -> Status {
        Status(DiagnosticStatus {
            level: OK,
            name: format!("{}: {concern}", self.prefix),
            message: String::new(),
            hardware_id: self.hardware_id.clone(),
            values: Vec::new(),
        })
    }
}

/// A status under construction.
struct Status(DiagnosticStatus);

impl Status {
    fn level(mut self, level: u8, message: impl Into<String>) -> Self {
        self.0.level = level;
        self.0.message = message.into();
        self
    }

    fn kv(mut self, key: &str, value: impl Display) -> Self {
        self.0.values.push(KeyValue {
            key: key.to_string(),
            value: value.to_string(),
        });
        self
    }

    fn done(self) -> DiagnosticStatus {
        self.0
    }
}

/// STALE: the concern is not evaluated while the node is not active.
fn not_active(id: &Identity, concern: &str, state: StateId) -> DiagnosticStatus {
    id.status(concern)
        .level(STALE, format!("not evaluated: node {}", state.label()))
        .done()
}

/// A managed node's reporter: its statuses for the period ending at `now`
/// (the time base of the core's stamps), given its lifecycle and core.
pub trait Reporter<C> {
    fn report(&mut self, v: &ManagedView, core: Option<&C>, now: Duration)
        -> Vec<DiagnosticStatus>;
}

/// What the lifecycle and models statuses need to know of a managed node.
pub struct ManagedView<'a> {
    pub state: StateId,
    pub configured: bool,
    pub autostart: bool,
    pub last_failure: Option<&'a str>,
    pub models: &'a [ModelFile],
    pub ignored_total: u64,
    /// What the node publishes while active (`commands`, `beliefs`).
    pub output: &'static str,
}

impl<'a> ManagedView<'a> {
    pub fn of<C>(m: &'a Managed<C>, autostart: bool, output: &'static str) -> Self {
        Self {
            state: m.state(),
            configured: m.core().is_some(),
            autostart,
            last_failure: m.last_failure(),
            models: m.models(),
            ignored_total: m.ignored_total(),
            output,
        }
    }
}

/// `<node>: lifecycle`: OK only while active; a node that cannot publish
/// (unconfigured, inactive, finalized, a failed configure) is an ERROR.
fn lifecycle_status(id: &Identity, v: &ManagedView) -> DiagnosticStatus {
    let (level, message) = match (v.state, v.last_failure) {
        (StateId::Active, _) => (OK, format!("active: publishing {}", v.output)),
        (StateId::Unconfigured, Some(why)) => (
            ERROR,
            format!(
                "unconfigured, not publishing {}: configure failed: {why}",
                v.output
            ),
        ),
        (StateId::Unconfigured, None) => (
            ERROR,
            format!(
                "unconfigured, not publishing {}: configure, then activate",
                v.output
            ),
        ),
        (StateId::Inactive, _) => (
            ERROR,
            format!("inactive, not publishing {}: activate to resume", v.output),
        ),
        (state, _) => (
            ERROR,
            format!("{}, not publishing {}", state.label(), v.output),
        ),
    };
    let mut s = id
        .status("lifecycle")
        .level(level, message)
        .kv("state", v.state.label())
        .kv("state_id", v.state.id())
        .kv("autostart", v.autostart)
        .kv("inputs_ignored_total", v.ignored_total);
    if let Some(why) = v.last_failure {
        s = s.kv("configure_error", why);
    }
    s.done()
}

/// `<node>: models`: the loaded files with their SHA-256; ERROR when the
/// last configure failed, WARN when not loaded (unconfigured).
fn models_status(id: &Identity, v: &ManagedView) -> DiagnosticStatus {
    let s = id.status("models");
    let s = match (v.last_failure, v.configured) {
        (Some(why), _) => s.level(ERROR, format!("configure failed: {why}")),
        (None, true) if v.models.is_empty() => s.level(OK, "no model files needed"),
        (None, true) => s.level(OK, format!("{} model files loaded", v.models.len())),
        (None, false) => s.level(WARN, "not loaded: node unconfigured"),
    };
    v.models
        .iter()
        .fold(s, |s, m| {
            s.kv(&m.label, m.path.display())
                .kv(&format!("{}.sha256", m.label), &m.sha256)
        })
        .done()
}

/// Latencies of the current period in a window allocated once: the newest
/// `capacity` samples (a ring once full).
#[derive(Debug, Clone)]
pub struct LatencyWindow {
    samples_us: Vec<f64>,
    capacity: usize,
    next: usize,
    seen: u64,
}

/// Latency figures of a period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencySummary {
    pub count: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl LatencyWindow {
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            samples_us: Vec::with_capacity(capacity),
            capacity,
            next: 0,
            seen: 0,
        }
    }

    /// O(1), never allocates (the vector stays within its capacity).
    pub fn record(&mut self, us: f64) {
        if self.samples_us.len() < self.capacity {
            self.samples_us.push(us);
        } else {
            self.samples_us[self.next] = us;
            self.next = (self.next + 1) % self.capacity;
        }
        self.seen += 1;
    }

    /// The period's figures (nearest rank, as the simulator's summary),
    /// then empties the window. `None` when nothing was recorded.
    pub fn take(&mut self) -> Option<LatencySummary> {
        let summary = match (
            percentile(&self.samples_us, 0.5),
            percentile(&self.samples_us, 0.99),
            percentile(&self.samples_us, 1.0),
        ) {
            (Some(p50_us), Some(p99_us), Some(max_us)) => Some(LatencySummary {
                count: self.seen,
                p50_us,
                p99_us,
                max_us,
            }),
            _ => None,
        };
        self.samples_us.clear();
        self.next = 0;
        self.seen = 0;
        summary
    }
}

/// Samples kept per period for the latency percentiles (a lock-step run
/// decides a few thousand times a second; at 20 Hz all are kept).
pub const LATENCY_WINDOW: usize = 4096;

/// The status name of [`LoadCounter`] (policy, inference, vehicle bridge).
pub const LOAD_CONCERN: &str = "load";

/// Load of a node that answers observations (policy, inference): the
/// observations (and scenes) superseded by newer ones before their turn (newest first,
/// [`crate::newest_first`]) and the answers that could not be published
/// within [`crate::ros::PUBLISH_WAIT_LIMIT`]. Fed per turn by the node
/// (counter increments, no allocation); reported as `<node>: load`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoadCounter {
    superseded: u64,
    superseded_total: u64,
    superseded_scenes: u64,
    superseded_scenes_total: u64,
    unpublished: u64,
    unpublished_total: u64,
}

impl LoadCounter {
    /// The totals of superseded observations and scenes so far (monotonic
    /// counts, as [`crate::newest_first::NewestFirst::superseded`] gives
    /// them; a node that answers every scene passes 0).
    pub fn record_superseded_totals(&mut self, observations: u64, scenes: u64) {
        self.superseded += observations.saturating_sub(self.superseded_total);
        self.superseded_total = observations;
        self.superseded_scenes += scenes.saturating_sub(self.superseded_scenes_total);
        self.superseded_scenes_total = scenes;
    }

    /// One answer that could not be published.
    pub fn record_unpublished(&mut self) {
        self.unpublished += 1;
        self.unpublished_total += 1;
    }

    /// The `load` status of the period; starts the next period. `output`
    /// names what the node publishes (`commands`, `beliefs`).
    fn status(&mut self, id: &Identity, output: &str) -> DiagnosticStatus {
        let superseded = std::mem::take(&mut self.superseded);
        let superseded_scenes = std::mem::take(&mut self.superseded_scenes);
        let unpublished = std::mem::take(&mut self.unpublished);
        let mut problems = Vec::new();
        for (n, what) in [(superseded, "observations"), (superseded_scenes, "scenes")] {
            if n > 0 {
                problems.push(format!(
                    "{n} {what} superseded by newer ones before their turn (answering the newest)"
                ));
            }
        }
        if unpublished > 0 {
            problems.push(format!("{unpublished} {output} not published"));
        }
        let (level, message) = if problems.is_empty() {
            (OK, "keeping up: every observation answered".to_string())
        } else {
            (WARN, problems.join("; "))
        };
        id.status(LOAD_CONCERN)
            .level(level, message)
            .kv("superseded_observations", superseded)
            .kv("superseded_observations_total", self.superseded_total)
            .kv("superseded_scenes", superseded_scenes)
            .kv("superseded_scenes_total", self.superseded_scenes_total)
            .kv(&format!("unpublished_{output}"), unpublished)
            .kv(
                &format!("unpublished_{output}_total"),
                self.unpublished_total,
            )
            .done()
    }
}

/// Per-period difference of counters; a counter that went backwards (a new
/// core after cleanup + configure) counts from zero.
fn since(now: u64, before: u64) -> u64 {
    if now >= before {
        now - before
    } else {
        now
    }
}

fn policy_delta(now: &PolicyCounts, before: &PolicyCounts) -> PolicyCounts {
    let before = if now.decisions < before.decisions {
        PolicyCounts::default()
    } else {
        *before
    };
    PolicyCounts {
        decisions: since(now.decisions, before.decisions),
        fallback_steps: since(now.fallback_steps, before.fallback_steps),
        safety_overrides: since(now.safety_overrides, before.safety_overrides),
        shield_overrides: since(now.shield_overrides, before.shield_overrides),
        assumption_violations: since(now.assumption_violations, before.assumption_violations),
        duplicates: since(now.duplicates, before.duplicates),
        out_of_order: since(now.out_of_order, before.out_of_order),
        cola_updates: since(now.cola_updates, before.cola_updates),
        scene_decisions: since(now.scene_decisions, before.scene_decisions),
        copies_dropped: since(now.copies_dropped, before.copies_dropped),
    }
}

/// Overrides by the input gate (NaN/inf, out of range, non-finite policy):
/// all overrides but the shield's and the out-of-order brakes.
fn invalid_inputs(c: &PolicyCounts) -> u64 {
    c.safety_overrides
        .saturating_sub(c.shield_overrides)
        .saturating_sub(c.out_of_order)
}

/// The policy node's concerns after lifecycle and models, in report order
/// (status names `<node>: <concern>`; the tests read them from here).
pub mod policy_concern {
    pub const BELIEF: &str = "belief";
    pub const SHIELD: &str = "safety shield";
    pub const DEADLINES: &str = "deadlines";
    pub const LATENCY: &str = "decision latency";
    pub const COLA: &str = "cola";
    /// [`super::LoadCounter`]'s status.
    pub const LOAD: &str = super::LOAD_CONCERN;
    pub const ALL: [&str; 6] = [BELIEF, SHIELD, DEADLINES, LATENCY, COLA, LOAD];
}

/// The policy node's statuses: lifecycle, models, then [`policy_concern::ALL`].
pub struct PolicyDiagnostics {
    id: Identity,
    belief_stale_warn: Duration,
    deadline_us: f64,
    latency_p99_warn_us: f64,
    last: PolicyCounts,
    latency: LatencyWindow,
    missed: u64,
    missed_total: u64,
    /// When the last decision's observation arrived (the belief's age is
    /// judged then: an idle tail of the period is no stale belief).
    last_decision_at: Option<Duration>,
    /// Superseded observations and unpublished commands.
    pub load: LoadCounter,
}

impl PolicyDiagnostics {
    pub fn new(fqn: &str, p: &PolicyDiagnosticsParams) -> Self {
        Self {
            id: Identity::new(fqn, &p.hardware_id),
            belief_stale_warn: Duration::from_millis(p.belief_stale_warn_ms),
            deadline_us: p.deadline_ms * 1e3,
            latency_p99_warn_us: p.latency_p99_warn_ms * 1e3,
            last: PolicyCounts::default(),
            latency: LatencyWindow::new(LATENCY_WINDOW),
            missed: 0,
            missed_total: 0,
            last_decision_at: None,
            load: LoadCounter::default(),
        }
    }

    /// One published command: its decision latency and when its observation
    /// arrived (the core's time base). Hot path: no allocation.
    pub fn record_decision(&mut self, latency_us: f64, at: Duration) {
        self.last_decision_at = Some(at);
        self.latency.record(latency_us);
        if latency_us > self.deadline_us {
            self.missed += 1;
            self.missed_total += 1;
        }
    }
}

impl PolicyDiagnostics {
    /// Belief freshness: its age now, and at the last decision (judged).
    fn belief_status(
        &self,
        core: &PolicyCore,
        d: &PolicyCounts,
        counts: &PolicyCounts,
        now: Duration,
    ) -> DiagnosticStatus {
        let stamp = core.last_belief();
        let age_now = stamp.map(|b| now.saturating_sub(b.received));
        let decided_at = self.last_decision_at.unwrap_or(now);
        let age = stamp.map(|b| decided_at.saturating_sub(b.received));
        let ms = |a: Option<Duration>| a.map_or("none".to_string(), |a| a.as_millis().to_string());
        let age_ms = ms(age);
        let (level, message) = if d.decisions == 0 {
            (OK, "idle: no observations in the last period".to_string())
        } else if d.fallback_steps > 0 {
            (
                WARN,
                format!(
                    "stale belief: {} of {} decisions on the uniform prior",
                    d.fallback_steps, d.decisions
                ),
            )
        } else {
            match age {
                None => (WARN, "stale belief: no belief received".to_string()),
                Some(a) if a > self.belief_stale_warn => (
                    WARN,
                    format!("stale belief: {age_ms} ms old at the last decision"),
                ),
                Some(_) => (OK, format!("fresh: {age_ms} ms old at the last decision")),
            }
        };
        self.id
            .status(policy_concern::BELIEF)
            .level(level, message)
            .kv("decisions", d.decisions)
            .kv("fallback_steps", d.fallback_steps)
            .kv("fallback_steps_total", counts.fallback_steps)
            .kv("belief_age_ms", ms(age_now))
            .kv("belief_age_at_last_decision_ms", &age_ms)
            .kv("belief_episode", opt(stamp.map(|b| b.episode)))
            .kv("belief_step", opt(stamp.map(|b| b.step)))
            .kv("belief_stale_warn_ms", self.belief_stale_warn.as_millis())
            .done()
    }

    fn deadlines_status(
        &self,
        missed: u64,
        d: &PolicyCounts,
        counts: &PolicyCounts,
    ) -> DiagnosticStatus {
        let (level, message) = if missed > 0 {
            (
                WARN,
                format!(
                    "{missed} decisions slower than {} ms",
                    self.deadline_us / 1e3
                ),
            )
        } else {
            (OK, "no missed deadlines".to_string())
        };
        self.id
            .status(policy_concern::DEADLINES)
            .level(level, message)
            .kv("deadline_ms", self.deadline_us / 1e3)
            .kv("missed_deadlines", missed)
            .kv("missed_deadlines_total", self.missed_total)
            .kv("decisions", d.decisions)
            .kv("scene_decisions", d.scene_decisions)
            .kv("copies_dropped_total", counts.copies_dropped)
            .done()
    }

    fn latency_status(&self, latency: Option<LatencySummary>) -> DiagnosticStatus {
        let warn_ms = self.latency_p99_warn_us / 1e3;
        let s = self.id.status(policy_concern::LATENCY);
        let s = match latency {
            None => s
                .level(OK, "no decisions in the last period")
                .kv("samples", 0),
            Some(l) => {
                let (level, message) = if l.p99_us > self.latency_p99_warn_us {
                    (WARN, format!("p99 {:.0} us above {warn_ms} ms", l.p99_us))
                } else {
                    (
                        OK,
                        format!("p50 {:.0} us, p99 {:.0} us", l.p50_us, l.p99_us),
                    )
                };
                s.level(level, message)
                    .kv("samples", l.count)
                    .kv("p50_us", format!("{:.1}", l.p50_us))
                    .kv("p99_us", format!("{:.1}", l.p99_us))
                    .kv("max_us", format!("{:.1}", l.max_us))
            }
        };
        s.kv("p99_warn_ms", warn_ms).done()
    }
}

/// The shield: enabled, its overrides, assumption violations and the
/// invalid inputs braked.
fn shield_status(
    id: &Identity,
    core: &PolicyCore,
    d: &PolicyCounts,
    counts: &PolicyCounts,
) -> DiagnosticStatus {
    let enabled = core.controller().shield().is_some();
    let invalid = invalid_inputs(d);
    let mut warnings = Vec::new();
    if !enabled {
        warnings.push("shield disabled (safety.enabled false)".to_string());
    }
    if d.assumption_violations > 0 {
        warnings.push(format!(
            "assumption violated: {} commands braked for a pedestrian outside the assumed bounds",
            d.assumption_violations
        ));
    }
    if invalid > 0 {
        warnings.push(format!("{invalid} invalid observations braked"));
    }
    let (level, message) = if warnings.is_empty() {
        (
            OK,
            format!("{} shield overrides in the last period", d.shield_overrides),
        )
    } else {
        (WARN, warnings.join("; "))
    };
    id.status(policy_concern::SHIELD)
        .level(level, message)
        .kv("enabled", enabled)
        .kv("shield_overrides", d.shield_overrides)
        .kv("shield_overrides_total", counts.shield_overrides)
        .kv("assumption_violations", d.assumption_violations)
        .kv("assumption_violations_total", counts.assumption_violations)
        .kv("invalid_observations", invalid)
        .kv("invalid_observations_total", invalid_inputs(counts))
        .kv("safety_overrides_total", counts.safety_overrides)
        .kv("out_of_order_total", counts.out_of_order)
        .kv("duplicates_total", counts.duplicates)
        .done()
}

/// COLA: enabled, its updates.
fn cola_status(
    id: &Identity,
    core: &PolicyCore,
    d: &PolicyCounts,
    counts: &PolicyCounts,
) -> DiagnosticStatus {
    let cola = core.cola_enabled();
    id.status(policy_concern::COLA)
        .level(
            OK,
            if cola {
                format!("{} updates in the last period", d.cola_updates)
            } else {
                "COLA off: base policy as trained".to_string()
            },
        )
        .kv("enabled", cola)
        .kv("updates", d.cola_updates)
        .kv("updates_total", counts.cola_updates)
        .kv("episode_updates", core.controller().cola_updates())
        .done()
}

impl Reporter<PolicyCore> for PolicyDiagnostics {
    /// The statuses of the period ending at `now`; starts the next period.
    fn report(
        &mut self,
        v: &ManagedView,
        core: Option<&PolicyCore>,
        now: Duration,
    ) -> Vec<DiagnosticStatus> {
        let counts = core.map(|c| *c.counts()).unwrap_or_default();
        let d = policy_delta(&counts, &self.last);
        self.last = counts;
        let latency = self.latency.take();
        let missed = std::mem::take(&mut self.missed);
        let id = &self.id;
        let mut out = vec![lifecycle_status(id, v), models_status(id, v)];
        let Some(core) = core.filter(|_| v.state == StateId::Active) else {
            for concern in policy_concern::ALL {
                out.push(not_active(id, concern, v.state));
            }
            return out;
        };
        out.push(self.belief_status(core, &d, &counts, now));
        out.push(shield_status(id, core, &d, &counts));
        out.push(self.deadlines_status(missed, &d, &counts));
        out.push(self.latency_status(latency));
        out.push(cola_status(id, core, &d, &counts));
        out.push(self.load.status(id, v.output));
        out
    }
}

fn opt<T: Display>(v: Option<T>) -> String {
    v.map_or("none".to_string(), |v| v.to_string())
}

/// The inference node's statuses: lifecycle, models, belief, load.
pub struct InferenceDiagnostics {
    id: Identity,
    last: InferenceCounts,
    /// Superseded observations and unpublished beliefs.
    pub load: LoadCounter,
}

impl InferenceDiagnostics {
    pub fn new(fqn: &str, p: &DiagnosticsParams) -> Self {
        Self {
            id: Identity::new(fqn, &p.hardware_id),
            last: InferenceCounts::default(),
            load: LoadCounter::default(),
        }
    }
}

impl Reporter<InferenceCore> for InferenceDiagnostics {
    fn report(
        &mut self,
        v: &ManagedView,
        core: Option<&InferenceCore>,
        _now: Duration,
    ) -> Vec<DiagnosticStatus> {
        let counts = core.map(|c| *c.counts()).unwrap_or_default();
        let before = if counts.observations < self.last.observations {
            InferenceCounts::default()
        } else {
            self.last
        };
        self.last = counts;
        let observations = counts.observations - before.observations;
        let invalid = since(counts.invalid_observations, before.invalid_observations);
        let id = &self.id;
        let mut out = vec![lifecycle_status(id, v), models_status(id, v)];
        let core = match (v.state, core) {
            (StateId::Active, Some(core)) => core,
            (state, _) => {
                out.push(not_active(id, "belief", state));
                out.push(not_active(id, "tracks", state));
                out.push(not_active(id, "load", state));
                return out;
            }
        };
        let filter = core.filter();
        let (best, most_likely) = filter.most_likely();
        let p = filter.probabilities().get(best).copied().unwrap_or(0.0);
        let (level, message) = if observations == 0 {
            (OK, "idle: no observations in the last period".to_string())
        } else if invalid > 0 {
            (
                WARN,
                format!(
                    "{invalid} of {observations} observations invalid: belief not updated on them"
                ),
            )
        } else {
            (OK, format!("most likely {most_likely} (p {p:.3})"))
        };
        let (episode, step) = core.position().unzip();
        out.push(
            id.status("belief")
                .level(level, message)
                .kv("observations", observations)
                .kv("observations_total", counts.observations)
                .kv("invalid_observations", invalid)
                .kv("invalid_observations_total", counts.invalid_observations)
                .kv("episode", opt(episode))
                .kv("step", opt(step))
                .kv("most_likely", most_likely)
                .kv("most_likely_probability", format!("{p:.4}"))
                .kv("entropy", format!("{:.4}", filter.entropy()))
                .kv("updates", filter.update_count())
                .done(),
        );
        out.push(tracks_status(id, core, &counts, &before));
        out.push(self.load.status(id, v.output));
        out
    }
}

/// The scene path's per-track beliefs: WARN when pedestrians got no
/// belief because `tracks.max_tracks` were in use, or scenes were refused.
fn tracks_status(
    id: &Identity,
    core: &InferenceCore,
    counts: &InferenceCounts,
    before: &InferenceCounts,
) -> DiagnosticStatus {
    let scenes = since(counts.scenes, before.scenes);
    let refused = since(counts.refused_updates, before.refused_updates);
    let invalid = since(counts.invalid_scenes, before.invalid_scenes);
    let config = core.track_beliefs().config();
    let mut warnings = Vec::new();
    if refused > 0 {
        warnings.push(format!(
            "{refused} pedestrian-steps without a belief: more than tracks.max_tracks ({}) \
             tracks at once (decided on the uniform prior; the shield sees them all)",
            config.max_tracks
        ));
    }
    if invalid > 0 {
        warnings.push(format!(
            "{invalid} invalid scenes: beliefs not updated on them"
        ));
    }
    let (level, message) = if !warnings.is_empty() {
        (WARN, warnings.join("; "))
    } else if scenes == 0 {
        (OK, "idle: no scenes in the last period".to_string())
    } else {
        (OK, format!("{} tracks with a belief", counts.tracks))
    };
    let (episode, step) = core.scene_position().unzip();
    id.status("tracks")
        .level(level, message)
        .kv("scenes", scenes)
        .kv("scenes_total", counts.scenes)
        .kv("invalid_scenes", invalid)
        .kv("invalid_scenes_total", counts.invalid_scenes)
        .kv("tracks", counts.tracks)
        .kv("max_tracks", config.max_tracks)
        .kv("keep_unseen_steps", config.keep_unseen_steps)
        .kv("refused_updates", refused)
        .kv("refused_updates_total", counts.refused_updates)
        .kv("dropped_tracks_total", counts.dropped_tracks)
        .kv("episode", opt(episode))
        .kv("step", opt(step))
        .done()
}

/// What the simulator is doing (its statuses' context).
pub struct SimView<'a> {
    /// `waiting for peers`, `running`, `finished`.
    pub phase: &'a str,
    pub mode: &'a str,
    pub episodes_planned: u32,
    pub step_timeout_ms: u64,
    pub default_action: &'a str,
    pub progress: SimProgress,
}

/// The simulator's statuses: episodes, deadlines. The simulator is not a
/// managed node.
pub struct SimulatorDiagnostics {
    id: Identity,
    last_missed: u64,
}

impl SimulatorDiagnostics {
    pub fn new(fqn: &str, p: &DiagnosticsParams) -> Self {
        Self {
            id: Identity::new(fqn, &p.hardware_id),
            last_missed: 0,
        }
    }

    pub fn report(&mut self, v: &SimView) -> Vec<DiagnosticStatus> {
        let p = &v.progress;
        let missed = since(p.missed_deadlines, self.last_missed);
        self.last_missed = p.missed_deadlines;
        let planned = if v.episodes_planned == 0 {
            "unlimited".to_string()
        } else {
            v.episodes_planned.to_string()
        };
        let (episode, step, model) = match &p.current {
            Some((e, s, m)) => (e.to_string(), s.to_string(), m.as_str()),
            None => ("none".to_string(), "none".to_string(), "none"),
        };
        let episodes = self
            .id
            .status("episodes")
            .level(
                OK,
                format!(
                    "{}: {} of {planned} episodes done",
                    v.phase, p.episodes_completed
                ),
            )
            .kv("phase", v.phase)
            .kv("mode", v.mode)
            .kv("episodes_completed", p.episodes_completed)
            .kv("episodes_planned", &planned)
            .kv("episode", episode)
            .kv("step", step)
            .kv("pedestrian_model", model)
            .kv("collisions", p.collisions)
            .kv("arrivals", p.arrivals)
            .kv("timeouts", p.timeouts)
            .done();
        let (level, message) = if missed > 0 {
            (
                WARN,
                format!(
                    "{missed} missed deadlines in the last period: {} applied",
                    v.default_action
                ),
            )
        } else {
            (OK, "no missed deadlines".to_string())
        };
        let deadlines = self
            .id
            .status("deadlines")
            .level(level, message)
            .kv("missed_deadlines", missed)
            .kv("missed_deadlines_total", p.missed_deadlines)
            .kv("step_timeout_ms", v.step_timeout_ms)
            .kv("default_action", v.default_action)
            .done();
        vec![episodes, deadlines]
    }
}

/// Collects the first report of each of some peers (status-name prefixes),
/// for the simulator's end-of-run print.
#[derive(Debug, Clone, Default)]
pub struct PeerReports {
    expected: Vec<String>,
    got: BTreeMap<String, Vec<DiagnosticStatus>>,
}

impl PeerReports {
    pub fn new(expected: Vec<String>) -> Self {
        Self {
            expected,
            got: BTreeMap::new(),
        }
    }

    /// Keeps the statuses of an expected peer that has none yet.
    pub fn offer(&mut self, array: &DiagnosticArray) {
        for prefix in &self.expected {
            if self.got.contains_key(prefix) {
                continue;
            }
            let mine: Vec<DiagnosticStatus> = array
                .status
                .iter()
                .filter(|s| {
                    s.name
                        .strip_prefix(prefix.as_str())
                        .is_some_and(|rest| rest.starts_with(": "))
                })
                .cloned()
                .collect();
            if !mine.is_empty() {
                self.got.insert(prefix.clone(), mine);
            }
        }
    }

    pub fn complete(&self) -> bool {
        self.expected.iter().all(|p| self.got.contains_key(p))
    }

    /// Text block: one line per status, its key/values indented below.
    pub fn render(&self) -> String {
        let mut out = String::new();
        for prefix in &self.expected {
            match self.got.get(prefix) {
                Some(statuses) => out.push_str(&render_statuses(statuses)),
                None => {
                    let _ = writeln!(out, "{prefix}: no /diagnostics report received");
                }
            }
        }
        out
    }
}

/// `[LEVEL] name: message` and `    key=value ...` per status.
pub fn render_statuses(statuses: &[DiagnosticStatus]) -> String {
    let mut out = String::new();
    for s in statuses {
        let _ = writeln!(
            out,
            "[{:<5}] {}: {}",
            level_name(s.level),
            s.name,
            s.message
        );
        if !s.values.is_empty() {
            let kv: Vec<String> = s
                .values
                .iter()
                .map(|kv| format!("{}={}", kv.key, kv.value))
                .collect();
            let _ = writeln!(out, "        {}", kv.join(" "));
        }
    }
    out
}

/// The vehicle bridge's statuses: lifecycle, models (none), vehicle.
pub struct BridgeDiagnostics {
    id: Identity,
    last: crate::bridge_core::BridgeCounts,
    /// Unpublished scenes and commands.
    pub load: LoadCounter,
}

impl BridgeDiagnostics {
    pub fn new(fqn: &str, p: &DiagnosticsParams) -> Self {
        Self {
            id: Identity::new(fqn, &p.hardware_id),
            last: Default::default(),
            load: LoadCounter::default(),
        }
    }
}

impl Reporter<crate::bridge_core::BridgeCore> for BridgeDiagnostics {
    /// `<node>: vehicle`: ERROR while the bridge brakes on its own (the
    /// reason), WARN when inputs were refused or objects dropped for
    /// capacity in the period, else OK; the counters of the period and
    /// totals.
    fn report(
        &mut self,
        v: &ManagedView,
        core: Option<&crate::bridge_core::BridgeCore>,
        _now: Duration,
    ) -> Vec<DiagnosticStatus> {
        let id = &self.id;
        let mut out = vec![lifecycle_status(id, v), models_status(id, v)];
        let core = match (v.state, core) {
            (StateId::Active, Some(core)) => core,
            (state, _) => {
                out.push(not_active(id, "vehicle", state));
                return out;
            }
        };
        let c = *core.counts();
        let b = self.last;
        self.last = c;
        let refused = since(c.refused_frame, b.refused_frame)
            + since(c.refused_non_finite, b.refused_non_finite)
            + since(c.refused_paths, b.refused_paths);
        let too_many = since(c.dropped_too_many, b.dropped_too_many);
        let (level, message) = match core.fallback() {
            Some(why) => (ERROR, format!("braking (fallback): {why}")),
            None if refused > 0 => (WARN, format!("{refused} input messages refused")),
            None if too_many > 0 => (
                WARN,
                format!("{too_many} objects beyond what a scene holds, dropped"),
            ),
            None if c.scenes == b.scenes => (OK, "idle: no scenes in the last period".into()),
            None => (OK, "forwarding policy commands".into()),
        };
        let (episode, step) = core.position();
        let mut s = id.status("vehicle").level(level, message);
        for (key, now, before) in [
            ("odometry", c.odometry, b.odometry),
            ("objects", c.objects, b.objects),
            ("scenes", c.scenes, b.scenes),
            ("commands", c.commands, b.commands),
            (
                "fallback_commands",
                c.fallback_commands,
                b.fallback_commands,
            ),
            ("plan_commands", c.plan_commands, b.plan_commands),
            ("refused_frame", c.refused_frame, b.refused_frame),
            (
                "refused_non_finite",
                c.refused_non_finite,
                b.refused_non_finite,
            ),
            ("refused_paths", c.refused_paths, b.refused_paths),
            ("time_jumps", c.time_jumps, b.time_jumps),
            ("late_commands", c.late_commands, b.late_commands),
            ("dropped_class", c.dropped_class, b.dropped_class),
            (
                "dropped_out_of_range",
                c.dropped_out_of_range,
                b.dropped_out_of_range,
            ),
            ("dropped_too_many", c.dropped_too_many, b.dropped_too_many),
            ("dropped_vehicles", c.dropped_vehicles, b.dropped_vehicles),
        ] {
            s = s
                .kv(key, since(now, before))
                .kv(&format!("{key}_total"), now);
        }
        out.push(
            s.kv("fallbacks_total", c.fallbacks)
                .kv("pedestrians_total", c.pedestrians)
                .kv("occluders_total", c.occluders)
                .kv("episode", episode)
                .kv("step", step)
                .kv("frame_id", &core.params().frame_id)
                .done(),
        );
        out.push(self.load.status(id, v.output));
        out
    }
}
