//! Reads rosbag2 bags through one API, whatever the storage:
//!
//! - a bag directory (`metadata.yaml` + one or more `.mcap` or `.db3` files),
//! - a bare `.mcap` file (rosbag2 MCAP, profile `ros2`),
//! - a bare `.db3` file (rosbag2 sqlite3 storage, schema versions 1–4).
//!
//! Opening checks what rosbags would otherwise get silently wrong (QoS of
//! metadata.yaml vs the channels, schema-less channels, counts) and refuses
//! rosbag2 file/message compression, each with an error naming the file.
//!
//! Messages stream in file order through [`BagReader::for_each_message`]
//! with a borrowed payload: nothing is allocated per message (the MCAP side
//! reuses the mcap crate's read and decompression buffers, the sqlite side
//! borrows the row's blob). Each storage file is read through the
//! [`Storage`](crate::storage) trait, implemented by the MCAP storage
//! (`mcap_storage`) and the sqlite3 storage (`sqlite_storage`).

use crate::error::{BagError, Result};
use crate::mcap_storage::McapStorage;
use crate::metadata::BagMetadata;
use crate::sqlite_storage::SqliteStorage;
use crate::storage::{FileSummary, IdMap, Routing, Storage};
use lkmrl_msgs::RosMessage;
use serde::de::DeserializeOwned;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

pub use crate::storage::{Connection, MessageRef, SchemaInfo, StorageKind};

/// An owned copy of a message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OwnedMessage {
    pub connection: usize,
    pub log_time: u64,
    pub publish_time: u64,
    pub sequence: u32,
    pub data: Vec<u8>,
}

/// One storage file of an open bag.
#[derive(Debug)]
struct StorageFile {
    path: PathBuf,
    kind: StorageKind,
    /// storage channel/topic id → connection index.
    map: IdMap,
    size: u64,
}

/// An open bag.
#[derive(Debug)]
pub struct BagReader {
    path: PathBuf,
    files: Vec<StorageFile>,
    connections: Vec<Connection>,
    metadata: Option<BagMetadata>,
    start: Option<u64>,
    end: Option<u64>,
    ros_distro: Option<String>,
}

const MCAP_MAGIC: &[u8] = mcap::MAGIC;
const SQLITE_MAGIC: &[u8] = b"SQLite format 3\0";

/// The storage kind a file's first bytes show (`None`: neither MCAP nor SQLite).
pub(crate) fn sniff(path: &Path) -> Result<Option<StorageKind>> {
    let mut f = File::open(path).map_err(|e| BagError::io(path, "cannot open", e))?;
    let mut head = [0u8; 16];
    let mut n = 0;
    while n < head.len() {
        match f.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) => return Err(BagError::io(path, "cannot read", e)),
        }
    }
    let head = &head[..n];
    if head.starts_with(MCAP_MAGIC) {
        Ok(Some(StorageKind::Mcap))
    } else if head.starts_with(SQLITE_MAGIC) {
        Ok(Some(StorageKind::Sqlite3))
    } else {
        Ok(None)
    }
}

fn file_kind(path: &Path) -> Result<StorageKind> {
    if let Some(kind) = sniff(path)? {
        return Ok(kind);
    }
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let reason = match ext.as_str() {
        "zstd" | "zst" => "the file is zstd-compressed (rosbag2 file compression), which is not supported; decompress it first".to_string(),
        "mcap" => {
            let len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
            if len < MCAP_MAGIC.len() as u64 {
                return Err(BagError::Truncated {
                    path: path.to_path_buf(),
                    detail: format!("only {len} bytes, not even the MCAP magic"),
                });
            }
            "the file does not start with the MCAP magic bytes".to_string()
        }
        "db3" => "the file is not an SQLite database".to_string(),
        _ => "neither an MCAP file (.mcap) nor a sqlite3 storage file (.db3)".to_string(),
    };
    Err(BagError::NotABag {
        path: path.to_path_buf(),
        reason,
    })
}

impl BagReader {
    /// Opens a bag directory, `.mcap` file or `.db3` file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let meta = std::fs::metadata(path).map_err(|e| BagError::io(path, "cannot open", e))?;
        if meta.is_dir() {
            Self::open_dir(path)
        } else {
            Self::open_file(path)
        }
    }

    fn open_file(path: &Path) -> Result<Self> {
        let kind = file_kind(path)?;
        let (file, summary) = open_storage(path, kind)?;
        let mut reader = BagReader {
            path: path.to_path_buf(),
            files: Vec::new(),
            connections: Vec::new(),
            metadata: None,
            start: None,
            end: None,
            ros_distro: None,
        };
        reader.add_file(file, summary)?;
        Ok(reader)
    }

    fn open_dir(dir: &Path) -> Result<Self> {
        let yaml = dir.join("metadata.yaml");
        if !yaml.exists() {
            return Err(BagError::MissingMetadata {
                path: dir.to_path_buf(),
            });
        }
        let meta = BagMetadata::read(&yaml)?;
        if let Some((mode, format)) = meta.compression() {
            return Err(BagError::UnsupportedCompression {
                path: yaml,
                mode,
                format: if format.is_empty() {
                    "unspecified format".into()
                } else {
                    format
                },
            });
        }
        let kind = match meta.storage_identifier.as_str() {
            "mcap" => StorageKind::Mcap,
            "sqlite3" => StorageKind::Sqlite3,
            other => {
                return Err(BagError::Metadata {
                    path: yaml,
                    reason: format!(
                        "storage_identifier {other:?} is not supported (mcap and sqlite3 are)"
                    ),
                })
            }
        };
        if meta.relative_file_paths.is_empty() {
            return Err(BagError::Metadata {
                path: yaml,
                reason: "relative_file_paths is empty".into(),
            });
        }
        let mut reader = BagReader {
            path: dir.to_path_buf(),
            files: Vec::new(),
            connections: Vec::new(),
            metadata: None,
            start: None,
            end: None,
            ros_distro: (!meta.ros_distro.is_empty()).then(|| meta.ros_distro.clone()),
        };
        for rel in &meta.relative_file_paths {
            // rosbag2 ≥ Foxy writes names relative to the bag; older ones
            // prefixed the bag's own name: use the file name only.
            let name = Path::new(rel)
                .file_name()
                .map(PathBuf::from)
                .unwrap_or_default();
            let file_path = dir.join(&name);
            if !file_path.exists() {
                return Err(BagError::Inconsistent {
                    path: yaml,
                    reason: format!(
                        "relative_file_paths lists {rel}, but {} does not exist",
                        file_path.display()
                    ),
                });
            }
            let actual = file_kind(&file_path)?;
            if actual != kind {
                return Err(BagError::Inconsistent {
                    path: yaml,
                    reason: format!(
                        "storage_identifier is {} but {} is a {} file",
                        kind.identifier(),
                        file_path.display(),
                        actual.identifier()
                    ),
                });
            }
            let (file, summary) = open_storage(&file_path, kind)?;
            reader.add_file(file, summary)?;
        }
        reader.check_against_metadata(&meta, &yaml)?;
        reader.metadata = Some(meta);
        Ok(reader)
    }

    fn add_file(&mut self, mut file: StorageFile, summary: FileSummary) -> Result<()> {
        for c in summary.connections {
            if c.encoding != "cdr" {
                return Err(BagError::Encoding {
                    path: file.path.clone(),
                    topic: c.topic,
                    encoding: c.encoding,
                });
            }
            let index = match self
                .connections
                .iter()
                .position(|k| k.topic == c.topic && k.type_name == c.type_name)
            {
                Some(i) => {
                    // Counts are read from the file: added without overflow.
                    let k = &mut self.connections[i];
                    k.message_count = k.message_count.saturating_add(c.count);
                    if self.connections[i].schema.is_none() {
                        self.connections[i].schema = c.schema.clone();
                    }
                    i
                }
                None => {
                    self.connections.push(Connection {
                        index: self.connections.len(),
                        topic: c.topic.clone(),
                        type_name: c.type_name.clone(),
                        serialization_format: c.encoding.clone(),
                        offered_qos_profiles: c.qos.clone(),
                        type_description_hash: c.type_description_hash.clone(),
                        schema: c.schema.clone(),
                        message_count: c.count,
                    });
                    self.connections.len() - 1
                }
            };
            if let Err(first) = file.map.insert(c.storage_id, index) {
                return Err(BagError::other(
                    &file.path,
                    format!(
                        "topic id {} is listed for two topics ({} and {})",
                        c.storage_id, self.connections[first].topic, self.connections[index].topic
                    ),
                ));
            }
        }
        if let Some(s) = summary.start {
            self.start = Some(self.start.map_or(s, |x| x.min(s)));
        }
        if let Some(e) = summary.end {
            self.end = Some(self.end.map_or(e, |x| x.max(e)));
        }
        self.files.push(file);
        Ok(())
    }

    fn check_against_metadata(&self, meta: &BagMetadata, yaml: &Path) -> Result<()> {
        let inconsistent = |reason: String| BagError::Inconsistent {
            path: yaml.to_path_buf(),
            reason,
        };
        for t in &meta.topics_with_message_count {
            let tm = &t.topic_metadata;
            if tm.serialization_format != "cdr" {
                return Err(BagError::Encoding {
                    path: yaml.to_path_buf(),
                    topic: tm.name.clone(),
                    encoding: tm.serialization_format.clone(),
                });
            }
            let Some(c) = self.connections.iter().find(|c| c.topic == tm.name) else {
                if t.message_count == 0 {
                    continue; // rosbag2 lists subscribed topics that got nothing
                }
                return Err(inconsistent(format!(
                    "topic {} ({} messages) is not in the storage file(s)",
                    tm.name, t.message_count
                )));
            };
            if c.type_name != tm.type_name {
                return Err(inconsistent(format!(
                    "topic {} has type {} in metadata.yaml but {} in the storage",
                    tm.name, tm.type_name, c.type_name
                )));
            }
            let qos = tm
                .offered_qos_profiles
                .profiles()
                .map_err(|e| BagError::Metadata {
                    path: yaml.to_path_buf(),
                    reason: format!("topic {}: {e}", tm.name),
                })?;
            if qos != c.offered_qos_profiles {
                return Err(inconsistent(format!(
                    "topic {}: offered_qos_profiles differ between metadata.yaml ({} profiles) and the storage ({} profiles); rosbags would read no messages of it",
                    tm.name,
                    qos.len(),
                    c.offered_qos_profiles.len()
                )));
            }
            if t.message_count != c.message_count {
                return Err(inconsistent(format!(
                    "topic {}: metadata.yaml says {} messages, the storage holds {}",
                    tm.name, t.message_count, c.message_count
                )));
            }
        }
        for c in &self.connections {
            if !meta
                .topics_with_message_count
                .iter()
                .any(|t| t.topic_metadata.name == c.topic)
            {
                return Err(inconsistent(format!(
                    "topic {} ({} messages) is in the storage but not in metadata.yaml",
                    c.topic, c.message_count
                )));
            }
        }
        let total = self.message_count();
        if meta.message_count != total {
            return Err(inconsistent(format!(
                "message_count is {} but the storage holds {total} messages",
                meta.message_count
            )));
        }
        Ok(())
    }

    /// The path that was opened.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// All topics.
    pub fn connections(&self) -> &[Connection] {
        &self.connections
    }

    /// The topic of this name.
    pub fn connection(&self, topic: &str) -> Option<&Connection> {
        self.connections.iter().find(|c| c.topic == topic)
    }

    /// metadata.yaml when a directory was opened.
    pub fn metadata(&self) -> Option<&BagMetadata> {
        self.metadata.as_ref()
    }

    /// Storage plugin of the (first) file.
    pub fn storage(&self) -> StorageKind {
        self.files[0].kind
    }

    /// Storage files with their sizes in bytes.
    pub fn files(&self) -> Vec<(PathBuf, u64)> {
        self.files
            .iter()
            .map(|f| (f.path.clone(), f.size))
            .collect()
    }

    /// `ros_distro` from metadata.yaml, if any.
    pub fn ros_distro(&self) -> Option<&str> {
        self.ros_distro.as_deref()
    }

    /// Total messages (as the storage's summary counts them; saturating).
    pub fn message_count(&self) -> u64 {
        self.connections
            .iter()
            .fold(0u64, |n, c| n.saturating_add(c.message_count))
    }

    /// Earliest and latest log time (ns), `None` for an empty bag.
    pub fn time_range(&self) -> Option<(u64, u64)> {
        self.start.zip(self.end)
    }

    /// Streams every message (file order) of the selected topics (`None` =
    /// all) to `f`. Returns the number of messages passed to `f`.
    pub fn for_each_message<E, F>(&self, topics: Option<&[String]>, mut f: F) -> Result<u64, E>
    where
        E: From<BagError>,
        F: FnMut(MessageRef<'_>) -> Result<(), E>,
    {
        let wanted: Vec<bool> = self
            .connections
            .iter()
            .map(|c| topics.is_none_or(|t| t.contains(&c.topic)))
            .collect();
        if let Some(topics) = topics {
            for t in topics {
                if !self.connections.iter().any(|c| &c.topic == t) {
                    return Err(BagError::other(
                        &self.path,
                        format!(
                            "topic {t} is not in the bag (topics: {})",
                            self.connections
                                .iter()
                                .map(|c| c.topic.as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    )
                    .into());
                }
            }
        }
        let mut n = 0u64;
        for file in &self.files {
            let routing = Routing {
                map: &file.map,
                connections: &self.connections,
                wanted: &wanted,
            };
            match file.kind {
                StorageKind::Mcap => {
                    McapStorage::open(&file.path)?.stream(&routing, &mut n, &mut f)?;
                }
                StorageKind::Sqlite3 => {
                    SqliteStorage::open(&file.path)?.stream(&routing, &mut n, &mut f)?;
                }
            }
        }
        Ok(n)
    }

    /// All messages of the selected topics, copied, in file order.
    pub fn read_all(&self, topics: Option<&[String]>) -> Result<Vec<OwnedMessage>> {
        // The count comes from the file: a hint for the first allocation,
        // never trusted for its size.
        const MAX_RESERVE: u64 = 1 << 16;
        let mut out = Vec::with_capacity(self.message_count().min(MAX_RESERVE) as usize);
        self.for_each_message::<BagError, _>(topics, |m| {
            out.push(OwnedMessage {
                connection: m.connection.index,
                log_time: m.log_time,
                publish_time: m.publish_time,
                sequence: m.sequence,
                data: m.data.to_vec(),
            });
            Ok(())
        })?;
        Ok(out)
    }

    /// Like [`BagReader::read_all`] but ordered by log time (stable).
    pub fn read_all_sorted(&self, topics: Option<&[String]>) -> Result<Vec<OwnedMessage>> {
        let mut v = self.read_all(topics)?;
        v.sort_by_key(|m| m.log_time);
        Ok(v)
    }

    /// Checks that `connection` carries `T` and decodes `data` as `T`.
    pub fn decode<T: RosMessage + DeserializeOwned>(
        &self,
        connection: &Connection,
        data: &[u8],
        index: u64,
    ) -> Result<T> {
        if crate::types::normalize_type_name(&connection.type_name) != T::ROS_TYPE {
            return Err(BagError::UnknownType {
                path: self.path.clone(),
                topic: connection.topic.clone(),
                type_name: connection.type_name.clone(),
                reason: format!("is not the expected {}", T::ROS_TYPE),
            });
        }
        lkmrl_msgs::from_cdr(data).map_err(|source| BagError::Decode {
            path: self.path.clone(),
            topic: connection.topic.clone(),
            type_name: connection.type_name.clone(),
            index,
            source,
        })
    }

    /// Errors unless every topic has a type this crate can decode.
    pub fn require_known_types(&self) -> Result<()> {
        for c in &self.connections {
            if crate::types::known_type(&c.type_name).is_none() {
                return Err(BagError::UnknownType {
                    path: self.path.clone(),
                    topic: c.topic.clone(),
                    type_name: c.type_name.clone(),
                    reason: format!(
                        "lkmrl-bag cannot decode (known: {})",
                        crate::types::KNOWN_TYPES
                            .iter()
                            .map(|t| t.ros_type)
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                });
            }
        }
        Ok(())
    }
}

fn open_storage(path: &Path, kind: StorageKind) -> Result<(StorageFile, FileSummary)> {
    let size = std::fs::metadata(path)
        .map_err(|e| BagError::io(path, "cannot stat", e))?
        .len();
    let summary = match kind {
        StorageKind::Mcap => McapStorage::open(path)?.summary()?,
        StorageKind::Sqlite3 => SqliteStorage::open(path)?.summary()?,
    };
    Ok((
        StorageFile {
            path: path.to_path_buf(),
            kind,
            map: IdMap::default(),
            size,
        },
        summary,
    ))
}
