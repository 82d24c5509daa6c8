//! rosbag2 bags for the lkmrl node suite (SPEC §6).
//!
//! - [`BagWriter`]: rosbag2 MCAP bag directories (profile `ros2`, `ros2msg`
//!   schemas with dependencies, `cdr` channels with `offered_qos_profiles`,
//!   zstd chunks, indexes + summary, `metadata.yaml` version 9);
//! - [`BagReader`]: bag directories, bare `.mcap` files and rosbag2 sqlite3
//!   (`.db3`) storage through one streaming API;
//! - [`recover`](recover::recover): salvages a recording killed mid-write;
//! - [`info`], [`synth`], [`eval`]: what the `lkmrl-bag` subcommands do;
//! - [`dds`]: raw-CDR recording and playback over ROS 2 (ros2-client).
//!
//! Format notes and what the interop tests check: `docs/bags.md`.

pub mod dds;
pub mod error;
pub mod eval;
pub mod info;
pub mod metadata;
pub mod qos;
pub mod reader;
pub mod recover;
mod sqlite;
pub mod synth;
pub mod types;
pub mod writer;

pub use error::{BagError, Result};
pub use metadata::BagMetadata;
pub use qos::QosProfile;
pub use reader::{BagReader, Connection, MessageRef, OwnedMessage, StorageKind};
pub use writer::{BagWriter, ChunkCompression, TopicId, WriterOptions};
