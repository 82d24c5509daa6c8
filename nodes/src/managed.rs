//! The managed-node interface on DDS, shared by the inference and policy
//! nodes: the lifecycle services and the `transition_event` topic with the
//! names and types rclcpp_lifecycle uses (so `ros2 lifecycle` and Nav2's
//! lifecycle manager drive our nodes), serving a [`Managed`] state machine,
//! plus the `/diagnostics` publisher.
//!
//! | name (under the node's fully qualified name) | type |
//! |---|---|
//! | `change_state` | `lifecycle_msgs/srv/ChangeState` |
//! | `get_state` | `lifecycle_msgs/srv/GetState` |
//! | `get_available_states` | `lifecycle_msgs/srv/GetAvailableStates` |
//! | `get_available_transitions` | `lifecycle_msgs/srv/GetAvailableTransitions` |
//! | `get_transition_graph` | `lifecycle_msgs/srv/GetAvailableTransitions` |
//! | `transition_event` (topic) | `lifecycle_msgs/msg/TransitionEvent` |
//!
//! Services use ros2-client's `ServiceMapping::Enhanced` (what rmw_fastrtps
//! speaks) and rclpy's default QoS.

use crate::diagnostics::{ManagedView, Reporter};
use crate::lifecycle::{self, ChangeOutcome, Managed, StateId};
use crate::ros;
use futures::stream::{FusedStream, StreamExt};
use lkmrl_msgs::srv::{
    ChangeState, ChangeStateRequest, ChangeStateResponse, EmptyRequest, GetAvailableStates,
    GetAvailableStatesResponse, GetAvailableTransitions, GetAvailableTransitionsResponse, GetState,
    GetStateResponse, RosService,
};
use lkmrl_msgs::{DiagnosticArray, DiagnosticStatus, TransitionEvent};
use ros2_client::{
    Message, Name, Node, Publisher, ReadResult, RmwRequestId, Server, ServiceMapping,
    ServiceTypeName,
};

/// Depth of the lifecycle and diagnostics endpoints (rclpy's default).
const DEPTH: usize = 10;

/// A request to one of the lifecycle services.
#[derive(Debug, Clone)]
pub enum LifecycleRequest {
    ChangeState(RmwRequestId, ChangeStateRequest),
    GetState(RmwRequestId),
    GetAvailableStates(RmwRequestId),
    GetAvailableTransitions(RmwRequestId),
    GetTransitionGraph(RmwRequestId),
}

type ServerOf<S> = Server<<S as RosService>::Request, <S as RosService>::Response>;

/// The lifecycle services and transition events of one node.
pub struct LifecycleServer {
    fqn: String,
    /// What the node stops publishing when not active (for the log).
    output: &'static str,
    change_state: ServerOf<ChangeState>,
    get_state: ServerOf<GetState>,
    get_available_states: ServerOf<GetAvailableStates>,
    get_available_transitions: ServerOf<GetAvailableTransitions>,
    get_transition_graph: ServerOf<GetAvailableTransitions>,
    events: Publisher<TransitionEvent>,
}

fn server<S>(node: &mut Node, fqn: &str, name: &str) -> anyhow::Result<ServerOf<S>>
where
    S: RosService,
    S::Request: Message,
    S::Response: Message,
{
    let service_name =
        Name::new(fqn, name).map_err(|e| anyhow::anyhow!("bad service name {fqn}/{name}: {e}"))?;
    node.create_server::<S::Request, S::Response>(
        ServiceMapping::Enhanced,
        &service_name,
        &ServiceTypeName::new(S::PACKAGE, S::NAME),
        ros::default_qos(DEPTH),
        ros::default_qos(DEPTH),
    )
    .map_err(|e| anyhow::anyhow!("cannot create service {fqn}/{name}: {e:?}"))
}

async fn respond<Req: Message + 'static, Resp: Message + 'static>(
    server: &Server<Req, Resp>,
    service: &str,
    id: RmwRequestId,
    response: Resp,
) {
    if let Err(e) = server.async_send_response(id, response).await {
        tracing::warn!("cannot answer a {service} request: {e:?}");
    }
}

impl LifecycleServer {
    /// The services and the event topic of the node `fqn` (e.g.
    /// `/lkmrl/policy`), which publishes `output` while active.
    pub fn create(node: &mut Node, fqn: &str, output: &'static str) -> anyhow::Result<Self> {
        Ok(Self {
            fqn: fqn.to_string(),
            output,
            change_state: server::<ChangeState>(node, fqn, "change_state")?,
            get_state: server::<GetState>(node, fqn, "get_state")?,
            get_available_states: server::<GetAvailableStates>(node, fqn, "get_available_states")?,
            get_available_transitions: server::<GetAvailableTransitions>(
                node,
                fqn,
                "get_available_transitions",
            )?,
            get_transition_graph: server::<GetAvailableTransitions>(
                node,
                fqn,
                "get_transition_graph",
            )?,
            events: ros::create_named_publisher(node, fqn, "transition_event", DEPTH)?,
        })
    }

    /// Every request to any of the services, as one stream.
    pub fn requests(&self) -> impl FusedStream<Item = ReadResult<LifecycleRequest>> + '_ {
        fn map<Req: Message + 'static, Resp: Message + 'static>(
            s: &Server<Req, Resp>,
            f: fn(RmwRequestId, Req) -> LifecycleRequest,
        ) -> futures::stream::LocalBoxStream<'_, ReadResult<LifecycleRequest>> {
            s.receive_request_stream()
                .map(move |r| r.map(|(id, req)| f(id, req)))
                .boxed_local()
        }
        futures::stream::select_all([
            map(&self.change_state, LifecycleRequest::ChangeState),
            map(&self.get_state, |id, _: EmptyRequest| {
                LifecycleRequest::GetState(id)
            }),
            map(&self.get_available_states, |id, _| {
                LifecycleRequest::GetAvailableStates(id)
            }),
            map(&self.get_available_transitions, |id, _| {
                LifecycleRequest::GetAvailableTransitions(id)
            }),
            map(&self.get_transition_graph, |id, _| {
                LifecycleRequest::GetTransitionGraph(id)
            }),
        ])
    }

    /// Answers one request; a change_state runs the transition (its events
    /// go out before the answer, as rclcpp does). Returns what a transition
    /// did.
    pub async fn serve<C>(
        &self,
        request: ReadResult<LifecycleRequest>,
        managed: &mut Managed<C>,
    ) -> Option<ChangeOutcome> {
        let request = match request {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!("cannot read a lifecycle request: {e:?}");
                return None;
            }
        };
        match request {
            LifecycleRequest::ChangeState(id, req) => {
                let before = managed.state();
                let t = &req.transition;
                let outcome = match managed.change(t.id, &t.label, lifecycle::now_ns()) {
                    Ok(o) => {
                        self.log_outcome(before, &o);
                        Some(o)
                    }
                    Err(e) => {
                        tracing::warn!("{}: change_state refused: {e}", self.fqn);
                        None
                    }
                };
                self.publish_events(managed).await;
                let success = outcome.as_ref().is_some_and(|o| o.success);
                respond(
                    &self.change_state,
                    "change_state",
                    id,
                    ChangeStateResponse { success },
                )
                .await;
                outcome
            }
            LifecycleRequest::GetState(id) => {
                let response = GetStateResponse {
                    current_state: managed.state().msg(),
                };
                respond(&self.get_state, "get_state", id, response).await;
                None
            }
            LifecycleRequest::GetAvailableStates(id) => {
                let response = GetAvailableStatesResponse {
                    available_states: lifecycle::available_states(),
                };
                respond(
                    &self.get_available_states,
                    "get_available_states",
                    id,
                    response,
                )
                .await;
                None
            }
            LifecycleRequest::GetAvailableTransitions(id) => {
                let response = GetAvailableTransitionsResponse {
                    available_transitions: managed.available_transitions(),
                };
                respond(
                    &self.get_available_transitions,
                    "get_available_transitions",
                    id,
                    response,
                )
                .await;
                None
            }
            LifecycleRequest::GetTransitionGraph(id) => {
                let response = GetAvailableTransitionsResponse {
                    available_transitions: lifecycle::transition_graph(),
                };
                respond(
                    &self.get_transition_graph,
                    "get_transition_graph",
                    id,
                    response,
                )
                .await;
                None
            }
        }
    }

    /// Publishes the queued transition events (also those of autostart).
    pub async fn publish_events<C>(&self, managed: &mut Managed<C>) {
        let events: Vec<TransitionEvent> = managed.drain_events().collect();
        for event in events {
            ros::publish_to(&self.events, "transition_event", event).await;
        }
    }

    fn log_outcome(&self, before: StateId, o: &ChangeOutcome) {
        let (fqn, label) = (&self.fqn, o.transition.label);
        match (&o.failure, o.state) {
            (Some(why), _) => {
                tracing::error!("{fqn}: {label} failed, staying {}: {why}", o.state.label())
            }
            (None, StateId::Active) => tracing::info!(
                "{fqn}: {label}: {} -> active, publishing {}",
                before.label(),
                self.output
            ),
            (None, StateId::Finalized) => {
                tracing::info!("{fqn}: {label}: {} -> finalized, exiting", before.label())
            }
            (None, state) => tracing::info!(
                "{fqn}: {label}: {} -> {}, not publishing {} (a vehicle must treat their \
                 absence as stop)",
                before.label(),
                state.label(),
                self.output
            ),
        }
    }
}

/// A managed node's lifecycle, its diagnostics reporter and the
/// `/diagnostics` publisher: what the inference and policy loops share. The
/// loop feeds it the requests of its [`LifecycleServer`] (kept apart: the
/// request stream borrows it while this changes) and diagnostics ticks, and
/// takes the core from `managed` (`active_mut`) for its own topics.
pub struct ManagedNode<C, R> {
    pub managed: Managed<C>,
    pub reporter: R,
    diagnostics: Publisher<DiagnosticArray>,
    autostart: bool,
    output: &'static str,
}

impl<C, R: Reporter<C>> ManagedNode<C, R> {
    /// The diagnostics publisher on `node`, for the node `lifecycle` serves.
    pub fn create(
        node: &mut Node,
        lifecycle: &LifecycleServer,
        managed: Managed<C>,
        reporter: R,
        autostart: bool,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            managed,
            reporter,
            diagnostics: diagnostics_publisher(node)?,
            autostart,
            output: lifecycle.output,
        })
    }

    /// Publishes the events queued before the node existed (autostart).
    pub async fn start(&mut self, lifecycle: &LifecycleServer) {
        lifecycle.publish_events(&mut self.managed).await;
    }

    /// Serves one lifecycle request; true once the node is finalized.
    pub async fn on_request(
        &mut self,
        lifecycle: &LifecycleServer,
        request: ReadResult<LifecycleRequest>,
    ) -> bool {
        let outcome = lifecycle.serve(request, &mut self.managed).await;
        outcome.is_some_and(|o| o.state == StateId::Finalized)
    }

    /// A diagnostics tick: publishes the report of the period ending `now`.
    pub async fn on_tick(&mut self, now: std::time::Duration) {
        let view = ManagedView::of(&self.managed, self.autostart, self.output);
        let status = self.reporter.report(&view, self.managed.core(), now);
        publish_diagnostics(&self.diagnostics, status).await;
    }

    /// Counts an input dropped because the node is not active (the first of
    /// a streak is logged).
    pub fn ignore_input(&mut self, what: &str) {
        if self.managed.ignore_input() {
            tracing::info!(
                "node {}: ignoring {what}, publishing no {} until activated (said once per \
                 transition)",
                self.managed.state().label(),
                self.output
            );
        }
    }

    /// At the end of the loop: after a shutdown transition, one last report
    /// and [`FINALIZED_LINGER`] for reliable readers.
    pub async fn finish(&mut self, now: std::time::Duration) {
        if self.managed.state() == StateId::Finalized {
            self.on_tick(now).await;
            smol::Timer::after(FINALIZED_LINGER).await;
        }
    }
}

/// The `/diagnostics` publisher (absolute name, as diagnostic_updater's).
pub fn diagnostics_publisher(node: &mut Node) -> anyhow::Result<Publisher<DiagnosticArray>> {
    ros::create_named_publisher(node, "/", "diagnostics", DEPTH)
}

/// Publishes one report, stamped now.
pub async fn publish_diagnostics(
    publisher: &Publisher<DiagnosticArray>,
    status: Vec<DiagnosticStatus>,
) {
    let array = DiagnosticArray {
        header: ros::header_now(""),
        status,
    };
    ros::publish_to(publisher, "/diagnostics", array).await;
}

/// After finalized: keep the writers up this long so the change_state
/// answer, the last transition events and diagnostics reach reliable
/// readers before the process exits.
pub const FINALIZED_LINGER: std::time::Duration = std::time::Duration::from_millis(500);
