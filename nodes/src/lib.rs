//! The LK-MRL ROS 2 node suite on ros2-client/rustdds, and the plumbing its
//! nodes (and the bags tools) share.
//!
//! - [`ros`]: DDS participant (`ROS_DOMAIN_ID`, loopback-only), nodes, the
//!   four topics and their QoS, publishing; [`security`]: DDS Security from
//!   `ROS_SECURITY_*` and the enclave (SROS2 keystore);
//! - [`params`]: ROS 2 parameter files (`--params-file`) and `-p` overrides
//!   into serde structs; [`config`]: the nodes' parameter structs;
//! - [`cli`]: the options every node takes (and `--ros-args` translation);
//!   [`remap`]: topic remapping (`-r from:=to`);
//! - [`logging`]: tracing to stdout and `/rosout`; [`shutdown`]: SIGINT/SIGTERM;
//! - [`runtime`]: start-up of a node binary;
//! - [`sim_core`], [`inference_core`], [`policy_core`]: the node logic
//!   without DDS; [`scene_msg`]: the `Scene` message to and from the sim
//!   crate's snapshot, checked; [`step_order`]: duplicate / out-of-order messages;
//!   [`newest_first`]: the newest observation per episode under load;
//!   [`policy_io`], [`sim_io`]: the policy's and the simulator's I/O around their cores;
//!   [`report`]: the simulator's episode lines and summary;
//! - [`lifecycle`]: the managed-node state machine without DDS, and
//!   [`managed`]: its lifecycle services and `transition_event` topic;
//! - [`diagnostics`]: what each node reports on `/diagnostics`, without DDS;
//! - [`bridge_core`]: the vehicle bridge (Odometry and object lists in,
//!   Control / AckermannDriveStamped out) without DDS.
//! - [`markers`]: the scene and the decision as a MarkerArray (RViz, Foxglove).
//!
//! The binaries `lkmrl-simulator`, `lkmrl-inference`, `lkmrl-policy` and
//! `lkmrl-vehicle-bridge` are thin async loops over these; see
//! `docs/nodes.md` and `docs/vehicle.md`.

pub mod bridge_core;
pub mod cli;
pub mod config;
pub mod diagnostics;
pub mod inference_core;
pub mod lifecycle;
pub mod logging;
pub mod managed;
pub mod markers;
pub mod models;
pub mod newest_first;
pub mod params;
pub mod policy_core;
pub mod policy_io;
pub mod remap;
pub mod report;
pub mod ros;
pub mod runtime;
pub mod scene_msg;
pub mod security;
pub mod shutdown;
pub mod sim_core;
pub mod sim_io;
pub mod step_order;

pub use ros::{LkTopic, DEFAULT_NAMESPACE};
