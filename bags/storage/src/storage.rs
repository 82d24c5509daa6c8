//! One storage file of a bag, whatever its format: the `Storage` trait
//! the reader streams through, implemented by the MCAP storage
//! (`mcap_storage.rs`) and rosbag2's sqlite3 storage (`sqlite_storage.rs`),
//! and the types they share with the reader
//! (schemas, connections, per-file summaries, borrowed messages).
//!
//! This module depends on neither implementation nor on the reader: they
//! depend on it.

use crate::error::{BagError, Result};
use crate::qos::QosProfile;
use std::collections::btree_map::{BTreeMap, Entry};
use std::path::Path;

/// Storage plugin of a bag file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StorageKind {
    Mcap,
    Sqlite3,
}

impl StorageKind {
    /// rosbag2 storage identifier.
    pub fn identifier(self) -> &'static str {
        match self {
            StorageKind::Mcap => "mcap",
            StorageKind::Sqlite3 => "sqlite3",
        }
    }
}

/// A message definition embedded in the bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaInfo {
    /// `pkg/msg/Type`.
    pub name: String,
    /// `ros2msg`, `ros2idl`, or empty when unknown.
    pub encoding: String,
    /// The definition text.
    pub text: String,
}

/// One topic of the bag (rosbags calls it a connection).
#[derive(Debug, Clone, PartialEq)]
pub struct Connection {
    /// Position in `BagReader::connections()`.
    pub index: usize,
    pub topic: String,
    /// `pkg/msg/Type`.
    pub type_name: String,
    /// `cdr`.
    pub serialization_format: String,
    pub offered_qos_profiles: Vec<QosProfile>,
    pub type_description_hash: String,
    pub schema: Option<SchemaInfo>,
    /// Messages on this topic (all files).
    pub message_count: u64,
}

/// A message as it is streamed: borrowed payload, valid during the callback.
#[derive(Debug, Clone, Copy)]
pub struct MessageRef<'a> {
    pub connection: &'a Connection,
    /// Receive time, ns since the epoch (rosbag2's timestamp).
    pub log_time: u64,
    /// Publish time, ns (equals `log_time` in sqlite3 storage).
    pub publish_time: u64,
    /// Per-channel sequence number (0 in sqlite3 storage).
    pub sequence: u32,
    /// CDR payload including the 4-byte encapsulation header.
    pub data: &'a [u8],
}

/// A connection found in one storage file, before merging.
#[derive(Debug, Clone)]
pub(crate) struct FileConnection {
    /// The file's own id of the topic (MCAP channel id, sqlite topic id).
    pub(crate) storage_id: u64,
    pub(crate) topic: String,
    pub(crate) type_name: String,
    pub(crate) encoding: String,
    pub(crate) qos: Vec<QosProfile>,
    pub(crate) type_description_hash: String,
    pub(crate) schema: Option<SchemaInfo>,
    pub(crate) count: u64,
}

/// What one storage file holds.
#[derive(Debug, Clone, Default)]
pub(crate) struct FileSummary {
    pub(crate) connections: Vec<FileConnection>,
    pub(crate) start: Option<u64>,
    pub(crate) end: Option<u64>,
}

/// A storage file's topic ids (MCAP channel ids, sqlite3 topic ids: numbers
/// read from the file, so anything up to `u64::MAX`) → index into the bag's
/// connections. Its size follows the number of topics, never the ids: ids
/// below [`IdMap::DENSE`] (what writers assign: 0, 1, 2, ... or 1, 2, 3, ...)
/// index a table (the streaming hot path), larger ones go into a map.
#[derive(Debug, Clone, Default)]
pub(crate) struct IdMap {
    /// `dense[id]` for ids below [`IdMap::DENSE`].
    dense: Vec<Option<usize>>,
    /// Larger ids.
    sparse: BTreeMap<u64, usize>,
}

impl IdMap {
    /// Ids below this are looked up in a table (at most this many entries).
    const DENSE: u64 = 1024;

    /// Maps `id` to connection `index`. A file that lists one id for two
    /// different connections gets `Err` with the connection it had first.
    pub(crate) fn insert(&mut self, id: u64, index: usize) -> std::result::Result<(), usize> {
        let slot = if id < Self::DENSE {
            let i = id as usize;
            if self.dense.len() <= i {
                self.dense.resize(i + 1, None);
            }
            &mut self.dense[i]
        } else {
            match self.sparse.entry(id) {
                Entry::Vacant(e) => {
                    e.insert(index);
                    return Ok(());
                }
                Entry::Occupied(e) => {
                    return if *e.get() == index {
                        Ok(())
                    } else {
                        Err(*e.get())
                    }
                }
            }
        };
        match *slot {
            Some(old) if old != index => Err(old),
            _ => {
                *slot = Some(index);
                Ok(())
            }
        }
    }

    /// The connection index of `id`, `None` for an id the file did not list.
    #[inline]
    pub(crate) fn get(&self, id: u64) -> Option<usize> {
        if id < Self::DENSE {
            self.dense.get(id as usize).copied().flatten()
        } else {
            self.sparse.get(&id).copied()
        }
    }
}

/// Where the messages of one storage file go while streaming.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Routing<'a> {
    /// The file's storage ids → index into `connections`.
    pub(crate) map: &'a IdMap,
    /// The bag's merged connections.
    pub(crate) connections: &'a [Connection],
    /// Per connection: passed to the callback or skipped.
    pub(crate) wanted: &'a [bool],
}

/// What to do with a message of a given storage id.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Route<'a> {
    /// Pass it to the callback with this connection.
    Deliver(&'a Connection),
    /// A topic that was not asked for.
    Skip,
    /// An id the file's summary did not list.
    Unknown,
}

impl<'a> Routing<'a> {
    /// What to do with a message of storage id `id`.
    #[inline]
    pub(crate) fn route(&self, id: u64) -> Route<'a> {
        match self.map.get(id) {
            Some(ci) if self.wanted[ci] => Route::Deliver(&self.connections[ci]),
            Some(_) => Route::Skip,
            None => Route::Unknown,
        }
    }
}

/// A storage file format (a rosbag2 storage plugin), as the reader uses it:
/// open a file, summarise it, stream its messages. An open storage borrows
/// its path (`'p`): opening one to stream allocates nothing for it.
pub(crate) trait Storage<'p>: Sized {
    /// Opens the storage file at `path` for reading.
    fn open(path: &'p Path) -> Result<Self>;

    /// The file's topics (with counts and schemas) and time range.
    fn summary(&mut self) -> Result<FileSummary>;

    /// Passes every message of a wanted connection, in the file's order, to
    /// `f` with a borrowed payload, counting them in `n`. Consumes the open
    /// storage (the reader opens a file afresh for every pass).
    fn stream<E, F>(self, routing: &Routing<'_>, n: &mut u64, f: &mut F) -> Result<(), E>
    where
        E: From<BagError>,
        F: FnMut(MessageRef<'_>) -> Result<(), E>;
}
