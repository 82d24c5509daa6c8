//! ROS 2 plumbing on ros2-client/rustdds shared by the nodes and the bags
//! tools: the DDS participant (domain from `ROS_DOMAIN_ID`, optional
//! loopback-only, DDS Security from `ROS_SECURITY_*` and the enclave),
//! node creation, the six topics with their QoS, and publishing helpers.
//!
//! Facts this relies on (see `docs/nodes.md`):
//! - ros2-client's `Context::new()` ignores `ROS_DOMAIN_ID`: we build the
//!   participant ourselves;
//! - the node's spinner must run (spawn [`Spinner::spin`]) or discovery,
//!   graph events and parameter services do nothing;
//! - ros2-client's own defaults (publisher KEEP_LAST 1, subscription
//!   BEST_EFFORT) are not rclpy's: every topic here uses [`topic_qos`]
//!   (RELIABLE, VOLATILE, KEEP_LAST depth), the rclpy default profile.

use crate::security::{SecurityPlan, SecurityRequest};
use lkmrl_msgs::RosMessage;
use ros2_client::{
    dds::rustdds::{DomainParticipant, DomainParticipantBuilder},
    Context, MessageTypeName, Name, Node, NodeName, NodeOptions, Parameter, Publisher, QosProfile,
    Subscription,
};
use serde::{de::DeserializeOwned, Serialize};
use std::net::{IpAddr, Ipv4Addr};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

pub use ros2_client::qos::{Durability, History, Reliability, WhenFull};

/// Namespace of the node suite.
pub const DEFAULT_NAMESPACE: &str = "/lkmrl";
/// Default history depth of every topic (rclpy's default profile: 10).
pub const DEFAULT_QOS_DEPTH: usize = 10;
/// Highest domain id with well-defined RTPS ports (ROS 2 allows 0..=232).
pub const MAX_DOMAIN_ID: u16 = 232;

/// The node suite's topics (names relative to the node namespace).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LkTopic {
    /// `lkmrl_msgs/msg/Observation`, simulator → inference, policy.
    Observation,
    /// `lkmrl_msgs/msg/PedestrianBelief`, inference → policy (and simulator).
    PedestrianBelief,
    /// `lkmrl_msgs/msg/ControlCommand`, policy → simulator.
    ControlCommand,
    /// `lkmrl_msgs/msg/EpisodeStatus`, simulator → anyone.
    EpisodeStatus,
    /// `lkmrl_msgs/msg/Scene`, simulator (or a vehicle's object list) →
    /// inference, policy.
    Scene,
    /// `lkmrl_msgs/msg/PedestrianBeliefArray`, inference → policy (and simulator).
    PedestrianBeliefs,
}

impl LkTopic {
    pub const ALL: [LkTopic; 6] = [
        LkTopic::Observation,
        LkTopic::PedestrianBelief,
        LkTopic::ControlCommand,
        LkTopic::EpisodeStatus,
        LkTopic::Scene,
        LkTopic::PedestrianBeliefs,
    ];

    /// Relative topic name.
    pub fn name(self) -> &'static str {
        match self {
            LkTopic::Observation => "observation",
            LkTopic::PedestrianBelief => "pedestrian_belief",
            LkTopic::ControlCommand => "control_command",
            LkTopic::EpisodeStatus => "episode_status",
            LkTopic::Scene => "scene",
            LkTopic::PedestrianBeliefs => "pedestrian_beliefs",
        }
    }

    /// ROS type name, e.g. `lkmrl_msgs/msg/Observation`.
    pub fn ros_type(self) -> &'static str {
        match self {
            LkTopic::Observation => lkmrl_msgs::Observation::ROS_TYPE,
            LkTopic::PedestrianBelief => lkmrl_msgs::PedestrianBelief::ROS_TYPE,
            LkTopic::ControlCommand => lkmrl_msgs::ControlCommand::ROS_TYPE,
            LkTopic::EpisodeStatus => lkmrl_msgs::EpisodeStatus::ROS_TYPE,
            LkTopic::Scene => lkmrl_msgs::Scene::ROS_TYPE,
            LkTopic::PedestrianBeliefs => lkmrl_msgs::PedestrianBeliefArray::ROS_TYPE,
        }
    }

    /// DDS type name, e.g. `lkmrl_msgs::msg::dds_::Observation_`.
    pub fn dds_type(self) -> &'static str {
        match self {
            LkTopic::Observation => lkmrl_msgs::Observation::DDS_TYPE,
            LkTopic::PedestrianBelief => lkmrl_msgs::PedestrianBelief::DDS_TYPE,
            LkTopic::ControlCommand => lkmrl_msgs::ControlCommand::DDS_TYPE,
            LkTopic::EpisodeStatus => lkmrl_msgs::EpisodeStatus::DDS_TYPE,
            LkTopic::Scene => lkmrl_msgs::Scene::DDS_TYPE,
            LkTopic::PedestrianBeliefs => lkmrl_msgs::PedestrianBeliefArray::DDS_TYPE,
        }
    }

    /// Fully qualified topic name in `namespace`, e.g. `/lkmrl/observation`.
    pub fn full_name(self, namespace: &str) -> String {
        fully_qualified(namespace, self.name())
    }

    /// DDS topic name in `namespace`, e.g. `rt/lkmrl/observation`.
    pub fn dds_name(self, namespace: &str) -> String {
        format!("rt{}", self.full_name(namespace))
    }

    pub fn from_name(name: &str) -> Option<LkTopic> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }
}

/// `lkmrl` → `/lkmrl`, `/a/b/` → `/a/b`, `` → `/`.
pub fn normalize_namespace(ns: &str) -> String {
    let trimmed = ns.trim().trim_matches('/');
    format!("/{trimmed}")
}

/// `/lkmrl` + `policy` → `/lkmrl/policy`; `/` + `policy` → `/policy`.
pub fn fully_qualified(namespace: &str, name: &str) -> String {
    let ns = normalize_namespace(namespace);
    if ns == "/" {
        format!("/{name}")
    } else {
        format!("{ns}/{name}")
    }
}

/// The QoS of every lkmrl topic, writers and readers alike: RELIABLE,
/// VOLATILE, KEEP_LAST `depth` — exactly rclpy's default profile
/// (`qos_profile_default`, depth 10), so `ros2 topic echo`, rclpy nodes and
/// `ros2 bag record` match in both directions.
///
/// - RELIABLE: the lock-step simulator waits for the command of each step
///   and the final `episode_status` must arrive; a BEST_EFFORT writer would
///   not match rclpy's default RELIABLE readers at all.
/// - VOLATILE: a late joiner has no use for old observations or commands;
///   a TRANSIENT_LOCAL reader does not match a VOLATILE writer, whereas a
///   VOLATILE reader matches either.
/// - KEEP_LAST 10: a consumer that stalls for half a second (10 steps at
///   20 Hz) still gets every sample; beyond that the newest win: the writer
///   replaces its oldest sample instead of waiting for a reader that lags or
///   has stopped acknowledging (vendor/rustdds/LKMRL_PATCH.md), so one slow
///   subscriber never silences a node.
pub fn topic_qos(_topic: LkTopic, depth: usize) -> QosProfile {
    default_qos(depth)
}

/// rclpy's default profile (RELIABLE, VOLATILE, KEEP_LAST `depth`): also
/// the QoS of `/diagnostics`, `<node>/transition_event` and the lifecycle
/// services, which rclpy/rclcpp clients use with their defaults.
pub fn default_qos(depth: usize) -> QosProfile {
    QosProfile::publisher_default()
        .reliability(Reliability::Reliable {
            when_full: WhenFull::Wait(Duration::from_millis(100)),
        })
        .durability(Durability::Volatile)
        .history(History::KeepLast {
            depth: depth.max(1),
        })
}

/// How to build the DDS participant.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DdsOptions {
    pub domain_id: u16,
    /// Only the loopback interface is used for multicast and advertised as
    /// a locator: nothing leaves this machine.
    pub loopback_only: bool,
    /// DDS Security as `ROS_SECURITY_*` and the enclave ask (see
    /// [`crate::security`]).
    pub security: SecurityRequest,
}

impl DdsOptions {
    /// The options of a node or tool: domain as [`resolve_domain_id`],
    /// security from the process environment and the `--enclave` option.
    pub fn resolve(
        domain_id: Option<u16>,
        loopback_only: bool,
        enclave: Option<&str>,
    ) -> anyhow::Result<DdsOptions> {
        Ok(DdsOptions {
            domain_id: resolve_domain_id(domain_id)?,
            loopback_only,
            security: SecurityRequest::from_env(enclave)?,
        })
    }
}

/// Domain id: the explicit one, else `$ROS_DOMAIN_ID`, else 0.
pub fn resolve_domain_id(explicit: Option<u16>) -> anyhow::Result<u16> {
    let id = match explicit {
        Some(id) => id,
        None => match std::env::var("ROS_DOMAIN_ID") {
            Ok(v) if !v.trim().is_empty() => v.trim().parse::<u16>().map_err(|_| {
                anyhow::anyhow!("ROS_DOMAIN_ID={v:?} is not a domain id (0..={MAX_DOMAIN_ID})")
            })?,
            _ => 0,
        },
    };
    anyhow::ensure!(
        id <= MAX_DOMAIN_ID,
        "domain id {id} is out of range 0..={MAX_DOMAIN_ID}"
    );
    Ok(id)
}

/// The DDS participant for `opts`: the one place every node and tool
/// creates its participant, so DDS Security applies to all of them. With
/// security on, a missing or invalid security file is an error naming it
/// (Permissive: a missing one only warns and joins without security).
pub fn domain_participant(opts: &DdsOptions) -> anyhow::Result<DomainParticipant> {
    let mut builder = DomainParticipantBuilder::new(opts.domain_id);
    if opts.loopback_only {
        builder = builder.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]);
    }
    let plan = opts.security.plan()?;
    match &plan {
        SecurityPlan::Off => {}
        SecurityPlan::Fallback { reason } => tracing::warn!(
            "{}=true but Permissive: joining WITHOUT DDS Security, as {reason}",
            crate::security::ENV_ENABLE
        ),
        SecurityPlan::Enclave { .. } => tracing::info!("{}", plan.describe()),
    }
    if let Some(files) = plan.config_files() {
        builder = builder.builtin_security(files);
    }
    builder.build().map_err(|e| match &plan {
        SecurityPlan::Enclave { enclave, dir, .. } => anyhow::anyhow!(
            "cannot create the DDS participant (domain {}) with the security files of enclave \
             {enclave} ({}): {e}",
            opts.domain_id,
            dir.display()
        ),
        _ => anyhow::anyhow!(
            "cannot create the DDS participant (domain {}): {e:?}",
            opts.domain_id
        ),
    })
}

/// Sets `ROS_DISTRO=kilted` when unset (silences ros2-client's start-up
/// warning). Call first thing in `main`, before any thread exists: setting
/// the environment while another thread may read it is undefined behaviour
/// on glibc. The node binaries do (`runtime::main`), so does `lkmrl-bag`.
pub fn prepare_environment() {
    if std::env::var_os("ROS_DISTRO").is_none() {
        std::env::set_var("ROS_DISTRO", "kilted");
    }
}

/// A ros2-client context on our own participant (domain and loopback
/// option honoured). Run [`prepare_environment`] at start-up first.
pub fn create_context(opts: &DdsOptions) -> anyhow::Result<Context> {
    let participant = domain_participant(opts)?;
    Context::from_domain_participant(participant)
        .map_err(|e| anyhow::anyhow!("cannot create the ROS 2 context: {e:?}"))
}

/// A node `name` in `namespace` with rosout logging and read-only ROS 2
/// parameters `params` (visible through the parameter services;
/// `set_parameters` is refused: they are read at start-up).
pub fn create_node(
    context: &Context,
    namespace: &str,
    name: &str,
    params: Vec<Parameter>,
    rosout: bool,
) -> anyhow::Result<Node> {
    let ns = normalize_namespace(namespace);
    let node_name = NodeName::new(&ns, name)
        .map_err(|e| anyhow::anyhow!("bad node name {ns:?} / {name:?}: {e}"))?;
    // The validator also sees the declared values at creation: accept
    // those, refuse every later change.
    let created = Arc::new(AtomicBool::new(false));
    let gate = Arc::clone(&created);
    let mut options = NodeOptions::new()
        .enable_rosout(rosout)
        .start_parameter_services(true)
        .parameter_validator(Box::new(move |name, _| {
            if gate.load(Ordering::SeqCst) {
                Err(format!(
                    "parameter `{name}` is read at start-up; restart the node with -p {name}:=VALUE"
                ))
            } else {
                Ok(())
            }
        }));
    for p in params {
        options = options.declare_parameter(&p.name, p.value);
    }
    let node = context
        .new_node(node_name, options)
        .map_err(|e| anyhow::anyhow!("cannot create node {ns}/{name}: {e:?}"))?;
    created.store(true, Ordering::SeqCst);
    Ok(node)
}

fn topic_of<M: RosMessage>(
    node: &mut Node,
    topic: LkTopic,
    depth: usize,
) -> anyhow::Result<ros2_client::dds::rustdds::Topic> {
    debug_assert_eq!(M::ROS_TYPE, topic.ros_type());
    let name = remapped_name(node, topic.name())?;
    node.create_topic(
        &name,
        MessageTypeName::new(M::PACKAGE, M::NAME),
        &topic_qos(topic, depth),
    )
    .map_err(|e| anyhow::anyhow!("cannot create topic {}: {e:?}", topic.name()))
}

/// The topic name `name` (relative to the node's namespace, or absolute)
/// after the process's remapping rules (`-r from:=to`), fully qualified.
fn remapped_name(node: &Node, name: &str) -> anyhow::Result<Name> {
    let fqn = node.fully_qualified_name();
    let node_name = fqn.rsplit('/').next().unwrap_or_default();
    let full = crate::remap::global().resolve(node.namespace(), node_name, name);
    if full != crate::remap::expand(node.namespace(), node_name, name) {
        tracing::info!("topic {name} of node {fqn} remapped to {full}");
    }
    Name::parse(&full).map_err(|e| anyhow::anyhow!("bad topic name {full:?}: {e:?}"))
}

/// A publisher of `M` on `topic` (relative to the node's namespace).
pub fn create_publisher<M: RosMessage + Serialize>(
    node: &mut Node,
    topic: LkTopic,
    depth: usize,
) -> anyhow::Result<Publisher<M>> {
    let t = topic_of::<M>(node, topic, depth)?;
    node.create_publisher(&t, Some(topic_qos(topic, depth)))
        .map_err(|e| anyhow::anyhow!("cannot create publisher on {}: {e:?}", topic.name()))
}

/// A subscription to `M` on `topic` (relative to the node's namespace).
pub fn create_subscription<M: RosMessage + DeserializeOwned>(
    node: &mut Node,
    topic: LkTopic,
    depth: usize,
) -> anyhow::Result<Subscription<M>> {
    let t = topic_of::<M>(node, topic, depth)?;
    node.create_subscription(&t, Some(topic_qos(topic, depth)))
        .map_err(|e| anyhow::anyhow!("cannot create subscription to {}: {e:?}", topic.name()))
}

fn named_topic<M: RosMessage>(
    node: &mut Node,
    namespace: &str,
    name: &str,
    qos: &QosProfile,
) -> anyhow::Result<ros2_client::dds::rustdds::Topic> {
    let topic_name = remapped_name(node, &fully_qualified(namespace, name))?;
    node.create_topic(&topic_name, MessageTypeName::new(M::PACKAGE, M::NAME), qos)
        .map_err(|e| anyhow::anyhow!("cannot create topic {namespace}/{name}: {e:?}"))
}

/// A topic name given as a parameter, as (namespace, name) for
/// [`create_named_publisher`] / [`create_named_subscription`]: absolute
/// (`/a/b` → `/`, `a/b`) or relative to the node's `namespace`.
pub fn split_topic<'a>(namespace: &'a str, topic: &'a str) -> (&'a str, &'a str) {
    match topic.strip_prefix('/') {
        Some(name) => ("/", name),
        None => (namespace, topic),
    }
}

/// A subscription to a topic given as a parameter (see [`split_topic`]).
pub fn create_topic_subscription<M: RosMessage + DeserializeOwned>(
    node: &mut Node,
    namespace: &str,
    topic: &str,
    depth: usize,
) -> anyhow::Result<Subscription<M>> {
    let (namespace, name) = split_topic(namespace, topic);
    create_named_subscription(node, namespace, name, depth)
}

/// A publisher on a topic given as a parameter (see [`split_topic`]).
pub fn create_topic_publisher<M: RosMessage + Serialize>(
    node: &mut Node,
    namespace: &str,
    topic: &str,
    depth: usize,
) -> anyhow::Result<Publisher<M>> {
    let (namespace, name) = split_topic(namespace, topic);
    create_named_publisher(node, namespace, name, depth)
}

/// A publisher of `M` on a topic outside the four lkmrl ones, by absolute
/// namespace and name (`/` + `diagnostics`, `/lkmrl/policy` +
/// `transition_event`), with [`default_qos`].
pub fn create_named_publisher<M: RosMessage + Serialize>(
    node: &mut Node,
    namespace: &str,
    name: &str,
    depth: usize,
) -> anyhow::Result<Publisher<M>> {
    let qos = default_qos(depth);
    let t = named_topic::<M>(node, namespace, name, &qos)?;
    node.create_publisher(&t, Some(qos))
        .map_err(|e| anyhow::anyhow!("cannot create publisher on {namespace}/{name}: {e:?}"))
}

/// A subscription to `M` on a topic outside the four lkmrl ones (see
/// [`create_named_publisher`]).
pub fn create_named_subscription<M: RosMessage + DeserializeOwned>(
    node: &mut Node,
    namespace: &str,
    name: &str,
    depth: usize,
) -> anyhow::Result<Subscription<M>> {
    let qos = default_qos(depth);
    let t = named_topic::<M>(node, namespace, name, &qos)?;
    node.create_subscription(&t, Some(qos))
        .map_err(|e| anyhow::anyhow!("cannot create subscription to {namespace}/{name}: {e:?}"))
}

/// The longest a node waits for one publish, a small part of a 50 ms step.
/// A KEEP_LAST writer (every topic here) never waits: it replaces its oldest
/// sample when a reader lags (vendor/rustdds/LKMRL_PATCH.md). The bound is
/// for a writer that still cannot take a sample; rustdds's async write
/// enforces its own `max_blocking_time` only when something else wakes it.
pub const PUBLISH_WAIT_LIMIT: Duration = Duration::from_millis(10);

/// Publishes without blocking the executor for longer than
/// [`PUBLISH_WAIT_LIMIT`]. `false` when the message was not published (the
/// reason is logged); never fatal.
pub async fn publish<M: Serialize>(publisher: &Publisher<M>, topic: LkTopic, message: M) -> bool {
    publish_to(publisher, topic.name(), message).await
}

/// [`publish`], counting the message in `load` when it could not be
/// published; true when it was.
pub async fn publish_counted<M: Serialize>(
    publisher: &Publisher<M>,
    topic: LkTopic,
    message: M,
    load: &mut crate::diagnostics::LoadCounter,
) -> bool {
    let sent = publish(publisher, topic, message).await;
    if !sent {
        load.record_unpublished();
    }
    sent
}

/// [`publish`] on any topic (`topic` names it in the log).
pub async fn publish_to<M: Serialize>(publisher: &Publisher<M>, topic: &str, message: M) -> bool {
    use futures::future::{select, Either};
    // The write is polled first: when it completes at once, as it does but
    // for a full writer, the timer is never armed.
    let write = std::pin::pin!(publisher.async_publish(message));
    match select(write, smol::Timer::after(PUBLISH_WAIT_LIMIT)).await {
        Either::Left((Ok(()), _)) => true,
        Either::Left((Err(e), _)) => {
            tracing::warn!(topic, "publish failed: {e}");
            false
        }
        Either::Right(_) => {
            tracing::warn!(
                topic,
                "publish failed: the writer took no sample within {PUBLISH_WAIT_LIMIT:?}"
            );
            false
        }
    }
}

/// A header stamped now.
pub fn header_now(frame_id: &str) -> lkmrl_msgs::Header {
    lkmrl_msgs::Header::new(lkmrl_msgs::Time::now(), frame_id)
}

/// rclpy-style logger name of a node: `/lkmrl/policy` → `lkmrl.policy`.
pub fn logger_name(fqn: &str) -> String {
    fqn.trim_start_matches('/').replace('/', ".")
}
