//! The simulator node's I/O around [`crate::sim_core::SimRun`]: publishing
//! what the run outputs, its `/diagnostics` reports, waiting for its peers
//! before the first episode, and reading the peers' reports after the run.
//! The `lkmrl-simulator` binary wires these to its topics; the run itself
//! stays in the sans-IO core.

use crate::config::{SimMode, SimulatorParams, INFERENCE_NODE, POLICY_NODE};
use crate::diagnostics::{status_prefix, PeerReports, SimView, SimulatorDiagnostics};
use crate::sim_core::{Output, SimProgress};
use crate::{managed, ros, LkTopic};
use futures::{FutureExt, StreamExt};
use lkmrl_msgs::{DiagnosticArray, EpisodeStatus, Observation, Scene, Time};
use ros2_client::{Node, Publisher, Subscription};
use std::pin::pin;
use std::time::{Duration, Instant};

/// The simulator's publishers.
pub struct Writers<'a> {
    pub observation: &'a Publisher<Observation>,
    pub scene: &'a Publisher<Scene>,
    pub status: &'a Publisher<EpisodeStatus>,
}

/// Publishes (and logs) what the run output.
pub async fn perform(out: &mut Vec<Output>, w: &Writers<'_>) {
    for o in out.drain(..) {
        match o {
            Output::Observation(m) => {
                ros::publish(w.observation, LkTopic::Observation, m).await;
            }
            Output::Scene(m) => {
                ros::publish(w.scene, LkTopic::Scene, m).await;
            }
            Output::Status(m) => {
                ros::publish(w.status, LkTopic::EpisodeStatus, m).await;
            }
            Output::EpisodeDone(r) => tracing::info!("{}", r.line()),
            Output::Log(level, line) => crate::logging::log_at(level, &line),
        }
    }
}

/// The simulator's `/diagnostics` reports.
pub struct SimDiagnostics<'a> {
    reporter: SimulatorDiagnostics,
    publisher: &'a Publisher<DiagnosticArray>,
    p: &'a SimulatorParams,
    period: Duration,
    last: Instant,
}

impl<'a> SimDiagnostics<'a> {
    pub fn new(
        reporter: SimulatorDiagnostics,
        publisher: &'a Publisher<DiagnosticArray>,
        p: &'a SimulatorParams,
        period: Duration,
    ) -> Self {
        Self {
            reporter,
            publisher,
            p,
            period,
            last: Instant::now(),
        }
    }

    /// Publishes a report now.
    pub async fn publish(&mut self, phase: &str, progress: SimProgress) {
        let status = self.reporter.report(&SimView {
            phase,
            mode: self.p.mode.name(),
            episodes_planned: self.p.episodes,
            step_timeout_ms: self.p.step_timeout_ms,
            default_action: self.p.default_action.name(),
            progress,
        });
        managed::publish_diagnostics(self.publisher, status).await;
        self.last = Instant::now();
    }

    /// Publishes a report when a period has passed since the last one.
    pub async fn tick(&mut self, phase: &str, progress: SimProgress) {
        if self.last.elapsed() >= self.period {
            self.publish(phase, progress).await;
        }
    }
}

/// After the run: the first `/diagnostics` report of the inference and
/// policy nodes stamped after `ended` (so its totals include the end),
/// waiting at most two of our periods plus half a second.
pub async fn peer_diagnostics(
    sub: &Subscription<DiagnosticArray>,
    namespace: &str,
    period: Duration,
    ended: Time,
) -> String {
    let expected = [INFERENCE_NODE, POLICY_NODE]
        .map(|n| status_prefix(&ros::fully_qualified(namespace, n)))
        .to_vec();
    let mut peers = PeerReports::new(expected);
    let mut arrays = pin!(sub.async_stream());
    let mut timer = FutureExt::fuse(smol::Timer::after(period * 2 + Duration::from_millis(500)));
    while !peers.complete() {
        futures::select_biased! {
            r = arrays.select_next_some() => match r {
                Ok((a, _)) if a.header.stamp.as_nanos() >= ended.as_nanos() => peers.offer(&a),
                Ok(_) => {}
                Err(e) => tracing::warn!("cannot read a diagnostics report: {e:?}"),
            },
            _ = timer => break,
        }
    }
    peers.render()
}

/// Waits until `p.wait_for_subscribers` observation subscribers and (in
/// lock-step) a command publisher matched. `Ok(false)` when stopped first.
pub async fn wait_for_peers(
    node: &Node,
    namespace: &str,
    p: &SimulatorParams,
    stop: &crate::shutdown::Shutdown,
    diag: &mut SimDiagnostics<'_>,
) -> anyhow::Result<bool> {
    let want_cmd = p.mode == SimMode::Lockstep && p.wait_for_command_publisher;
    let obs_topic = LkTopic::Observation.full_name(namespace);
    let cmd_topic = LkTopic::ControlCommand.full_name(namespace);
    let started = Instant::now();
    let mut last_report = started;
    loop {
        // Discovered endpoints on the DDS topics (this node has no reader of
        // its own observations nor writer of commands, so all are remote).
        let readers = node.subscription_count(&obs_topic);
        let writers = node.publisher_count(&cmd_topic);
        if readers >= p.wait_for_subscribers && (!want_cmd || writers >= 1) {
            tracing::info!(
                "peers matched after {:.2} s: {readers} observation subscriber(s), {writers} \
                 command publisher(s)",
                started.elapsed().as_secs_f64()
            );
            return Ok(true);
        }
        if p.start_timeout_s > 0.0 && started.elapsed().as_secs_f64() > p.start_timeout_s {
            anyhow::bail!(
                "gave up after {} s waiting for peers: {readers}/{} observation subscribers, \
                 {writers} command publisher(s){} — start the inference and policy nodes \
                 (launch_scripts/run_nodes.sh) in the same domain and namespace, or set \
                 wait_for_subscribers:=0 / wait_for_command_publisher:=false",
                p.start_timeout_s,
                p.wait_for_subscribers,
                if want_cmd { " (need 1)" } else { "" }
            );
        }
        if last_report.elapsed() > Duration::from_secs(5) {
            last_report = Instant::now();
            tracing::info!(
                "waiting for peers: {readers}/{} observation subscribers, {writers} command \
                 publisher(s)",
                p.wait_for_subscribers
            );
        }
        if stop.requested() {
            return Ok(false);
        }
        diag.tick("waiting for peers", SimProgress::default()).await;
        smol::Timer::after(Duration::from_millis(50)).await;
    }
}
