//! The policy node's I/O around [`PolicyCore`]: storing belief messages as
//! they arrive, waiting on a belief stream as long as the core's
//! [`PolicyCore::belief_deadline`] says, publishing the markers, and the
//! log lines of the core's events. The `lkmrl-policy` binary wires these to
//! its topics; every decision stays in the core.

use crate::logging::LogBudget;
use crate::markers::{self, ShieldPicture, TrackLabel};
use crate::policy_core::{BeliefInput, PolicyCore, PolicyEvent};
use crate::ros;
use futures::stream::FusedStream;
use futures::{FutureExt, Stream, StreamExt};
use lkmrl_agent::{Override, ShieldReason};
use lkmrl_msgs::visualization_msgs::MarkerArray;
use lkmrl_msgs::{ControlCommand, Scene};
use ros2_client::{MessageInfo, ReadResult};
use std::time::{Duration, Instant};

/// Stores a received belief message (a malformed or unreadable one is
/// refused with a rate-limited warning).
pub fn take_belief<M: BeliefInput>(
    core: &mut PolicyCore,
    r: ReadResult<(M, MessageInfo)>,
    origin: Instant,
    bad_input: &mut LogBudget,
) {
    let problem = match r {
        Ok((b, _)) => match b.store(core, origin.elapsed()) {
            Ok(()) => return,
            Err(e) => format!("ignoring {}: {e}", M::NAME),
        },
        Err(e) => format!("cannot read {}: {e:?}", M::NAME),
    };
    bad_input.warn(format_args!("{problem}"));
}

/// Before deciding the input `(episode, step)` received at `received`:
/// takes every belief already waiting on `beliefs`, then waits on it until
/// the core's [`PolicyCore::belief_deadline`] passes or says "decide now".
pub async fn await_belief<M, S>(
    core: &mut PolicyCore,
    beliefs: &mut S,
    (episode, step): (u32, u32),
    received: Instant,
    origin: Instant,
    bad_input: &mut LogBudget,
) where
    M: BeliefInput,
    S: Stream<Item = ReadResult<(M, MessageInfo)>> + FusedStream + Unpin,
{
    while let Some(Some(r)) = beliefs.next().now_or_never() {
        take_belief(core, r, origin, bad_input);
    }
    let since_origin = received.duration_since(origin);
    while let Some(until) = core.belief_deadline(M::FOR, episode, step, since_origin) {
        let mut timer = FutureExt::fuse(smol::Timer::at(origin + until));
        futures::select_biased! {
            r = beliefs.select_next_some() => take_belief(core, r, origin, bad_input),
            _ = timer => break,
        }
    }
}

/// Logs what the core reported: a fallback to the prior and its recovery,
/// the first override of each kind per episode (the envelope braking for
/// a pedestrian is the shield doing its job: info; broken bounds: warn;
/// bad input: error, rate-limited).
pub fn log_policy_events(core: &mut PolicyCore, bad_input: &mut LogBudget) {
    for event in core.drain_events() {
        match event {
            PolicyEvent::FallbackStarted { episode, step, why } => tracing::warn!(
                "episode {episode} step {step}: {why}; falling back to the uniform prior \
                 (said once per episode), still commanding"
            ),
            PolicyEvent::BeliefRecovered { episode, step } => {
                tracing::info!("episode {episode} step {step}: fresh belief again")
            }
            PolicyEvent::FirstOverride {
                episode,
                step,
                action,
                reason,
            } => {
                let action = action.car_command_name();
                let line = format!(
                    "episode {episode} step {step}: {action} (safety override): {reason} \
                     (later ones of this kind this episode are counted, not logged)"
                );
                match reason {
                    Override::Shield(ShieldReason::Envelope { .. }) => tracing::info!("{line}"),
                    Override::Shield(_) => tracing::warn!("{line}"),
                    _ => {
                        if let Some(more) = bad_input.allow(Instant::now()) {
                            tracing::error!("{line}{more}")
                        }
                    }
                }
            }
        }
    }
}

/// The `markers` publisher (parameters `markers.*`): on a decided scene, at
/// most one array per period, after the command went out.
pub struct MarkerPublisher {
    publisher: ros2_client::Publisher<MarkerArray>,
    period: Duration,
    last: Option<Instant>,
    array: MarkerArray,
}

impl MarkerPublisher {
    pub fn new(publisher: ros2_client::Publisher<MarkerArray>, period: Duration) -> Self {
        Self {
            publisher,
            period,
            last: None,
            array: MarkerArray::default(),
        }
    }

    /// The markers of `scene` as the core decided it, with `command` when
    /// it answers that very step.
    pub async fn publish(
        &mut self,
        core: &PolicyCore,
        scene: &Scene,
        command: Option<&ControlCommand>,
    ) {
        let now = Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < self.period)
        {
            return;
        }
        self.last = Some(now);
        let command = command.filter(|c| c.episode_id == scene.episode_id && c.step == scene.step);
        let mut reach = lkmrl_sim::ReachSet::new();
        let shield = core.controller().shield();
        // An assumption violation leaves no reach to draw (the command says why).
        let drawn = shield.is_some_and(|s| s.reach(core.scene_view(), &mut reach).is_ok());
        let picture = shield.filter(|_| drawn).map(|shield| ShieldPicture {
            shield,
            reach: &reach,
        });
        markers::scene_markers(
            scene,
            picture.as_ref(),
            |track| {
                core.track_label(track)
                    .map(|(most_likely, probability)| TrackLabel {
                        most_likely,
                        probability,
                    })
            },
            command,
            &mut self.array,
        );
        ros::publish_to(&self.publisher, "markers", std::mem::take(&mut self.array)).await;
    }
}
