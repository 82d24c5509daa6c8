//! The `lkmrl-bag` tool over the bag storage library (`lkmrl-bags`):
//!
//! - [`record`] and [`play`]: raw-CDR recording and playback over ROS 2,
//!   on the nodes' plumbing (`lkmrl_nodes::ros`: context, node, topic
//!   table; `lkmrl_nodes::shutdown`: SIGINT/SIGTERM), with what both share
//!   in [`dds`];
//! - [`topics`]: the node suite's topics (from `lkmrl_nodes::ros::LkTopic`);
//! - [`eval`]: bag playback evaluation through the nodes' decision cores
//!   (`lkmrl_nodes::policy_core`, `inference_core`);
//! - [`render`]: an episode drawn top-down as an animated GIF;
//! - [`synth`]: simulator episodes written as a bag, without DDS;
//! - [`args`]: the command line's value parsers (numbers checked before use).
//!
//! Reading and writing bags without DDS needs only `lkmrl-bags`.

pub mod args;
pub mod dds;
pub mod eval;
pub mod play;
pub mod record;
pub mod render;
pub mod synth;
pub mod topics;
