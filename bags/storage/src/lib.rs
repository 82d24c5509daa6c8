//! rosbag2 bags for the lkmrl node suite (SPEC §6): the storage library.
//! No DDS and no ROS node code: it depends on the mcap crate, rusqlite and
//! `lkmrl-msgs` (without its ros2-client feature), so anything that only
//! reads or writes bags links nothing of ROS 2.
//!
//! - [`BagWriter`]: rosbag2 MCAP bag directories (profile `ros2`, `ros2msg`
//!   schemas with dependencies, `cdr` channels with `offered_qos_profiles`,
//!   zstd chunks, indexes + summary, `metadata.yaml` version 9);
//! - [`BagReader`]: bag directories, bare `.mcap` files and rosbag2 sqlite3
//!   (`.db3`) storage through one streaming API, each storage file read
//!   through the [`storage`] trait (MCAP: `mcap_storage`, sqlite3:
//!   `sqlite_storage`);
//! - [`recover`](recover::recover): salvages a recording killed mid-write;
//! - [`info`]: the summary `lkmrl-bag info` prints;
//! - `test_support` (feature `test-support`): sqlite3 bags for tests.
//!
//! Recording and playback over DDS, bag playback evaluation and synthetic
//! bags are the tool's (`lkmrl-bag-tool`, binary `lkmrl-bag`, in
//! `bags/tool/`). Format notes and what the interop tests check:
//! `docs/bags.md`.

pub mod error;
pub mod info;
mod mcap_storage;
pub mod metadata;
pub mod qos;
pub mod reader;
pub mod recover;
mod sqlite_storage;
pub mod storage;
#[cfg(feature = "test-support")]
pub mod test_support;
pub mod types;
pub mod writer;
mod yaml;

pub use error::{BagError, Result};
pub use metadata::BagMetadata;
pub use qos::QosProfile;
pub use reader::{BagReader, OwnedMessage};
pub use storage::{Connection, MessageRef, SchemaInfo, StorageKind};
pub use writer::{BagWriter, ChunkCompression, TopicId, WriterOptions};
