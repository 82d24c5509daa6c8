//! Errors of the bag library. Every variant names the file it is about and
//! says what is wrong with it in words a user can act on.

use std::path::PathBuf;

/// Result alias of this crate.
pub type Result<T, E = BagError> = std::result::Result<T, E>;

/// Why a bag could not be written, read or evaluated.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    /// An operating-system level failure on a file or folder.
    #[error("{path}: {what}: {source}")]
    Io {
        path: PathBuf,
        what: &'static str,
        source: std::io::Error,
    },
    /// The path is neither a bag directory, an `.mcap` file nor a `.db3` file.
    #[error("{path}: not a rosbag2 bag: {reason}")]
    NotABag { path: PathBuf, reason: String },
    /// A bag directory without `metadata.yaml`.
    #[error("{path}: metadata.yaml is missing (a rosbag2 bag directory needs it; `lkmrl-bag recover {path}` can regenerate it)")]
    MissingMetadata { path: PathBuf },
    /// `metadata.yaml` does not parse or lacks a required key.
    #[error("{path}: invalid metadata.yaml: {reason}")]
    Metadata { path: PathBuf, reason: String },
    /// `metadata.yaml` disagrees with the storage file(s).
    #[error("{path}: metadata.yaml is inconsistent with the storage: {reason}")]
    Inconsistent { path: PathBuf, reason: String },
    /// rosbag2 `file` or `message` compression (only MCAP chunk compression is supported).
    #[error("{path}: rosbag2 {mode} compression ({format}) is not supported; only uncompressed bags or MCAP chunk compression (zstd/lz4) can be read (decompress with `ros2 bag convert` first)")]
    UnsupportedCompression {
        path: PathBuf,
        mode: String,
        format: String,
    },
    /// An MCAP-level failure (bad magic, truncated record, bad chunk, ...).
    #[error("{path}: MCAP {what}: {source}")]
    Mcap {
        path: PathBuf,
        what: String,
        source: mcap::McapError,
    },
    /// The file ends before its footer: recorded by a process that was killed.
    #[error("{path}: the MCAP file is truncated ({detail}); `lkmrl-bag recover` salvages the messages that were written")]
    Truncated { path: PathBuf, detail: String },
    /// The MCAP header profile is not `ros2`.
    #[error("{path}: MCAP profile is {profile:?}, expected \"ros2\" (not a rosbag2 MCAP file)")]
    Profile { path: PathBuf, profile: String },
    /// A channel without a schema record (rosbags silently drops such messages).
    #[error("{path}: channel {channel_id} (topic {topic}) has no schema; a rosbag2 bag needs the ros2msg definition of every type")]
    SchemaLess {
        path: PathBuf,
        topic: String,
        channel_id: u16,
    },
    /// A channel or topic that is not CDR.
    #[error("{path}: topic {topic} has serialization/message encoding {encoding:?}; only \"cdr\" is supported")]
    Encoding {
        path: PathBuf,
        topic: String,
        encoding: String,
    },
    /// A message type this crate cannot decode (or not the expected one).
    #[error("{path}: topic {topic} has type {type_name}, which {reason}")]
    UnknownType {
        path: PathBuf,
        topic: String,
        type_name: String,
        reason: String,
    },
    /// A message's CDR payload did not decode.
    #[error("{path}: message {index} on {topic} ({type_name}) does not decode: {source}")]
    Decode {
        path: PathBuf,
        topic: String,
        type_name: String,
        index: u64,
        source: lkmrl_msgs::CdrError,
    },
    /// A sqlite3 (`.db3`) storage failure.
    #[error("{path}: sqlite3 storage: {what}: {source}")]
    Sqlite {
        path: PathBuf,
        what: String,
        source: rusqlite::Error,
    },
    /// Writing to a bag failed or was misused.
    #[error("{path}: {reason}")]
    Write { path: PathBuf, reason: String },
    /// Anything else about a file (e.g. a missing topic asked for).
    #[error("{path}: {reason}")]
    Other { path: PathBuf, reason: String },
}

impl BagError {
    pub(crate) fn io(path: impl Into<PathBuf>, what: &'static str, source: std::io::Error) -> Self {
        BagError::Io {
            path: path.into(),
            what,
            source,
        }
    }

    pub(crate) fn mcap(
        path: impl Into<PathBuf>,
        what: impl Into<String>,
        source: mcap::McapError,
    ) -> Self {
        let path = path.into();
        match source {
            mcap::McapError::UnexpectedEof => BagError::Truncated {
                path,
                detail: format!("{}: file ended in the middle of a record", what.into()),
            },
            source => BagError::Mcap {
                path,
                what: what.into(),
                source,
            },
        }
    }

    pub(crate) fn other(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        BagError::Other {
            path: path.into(),
            reason: reason.into(),
        }
    }
}
