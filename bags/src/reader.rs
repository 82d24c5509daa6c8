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
//! borrows the row's blob).

use crate::error::{BagError, Result};
use crate::metadata::BagMetadata;
use crate::qos::{qos_from_yaml_string, QosProfile};
use crate::sqlite::SqliteStorage;
use lkmrl_msgs::RosMessage;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
use serde::de::DeserializeOwned;
use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::{Path, PathBuf};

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
    /// Position in [`BagReader::connections`].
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

/// An owned copy of a message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OwnedMessage {
    pub connection: usize,
    pub log_time: u64,
    pub publish_time: u64,
    pub sequence: u32,
    pub data: Vec<u8>,
}

#[derive(Debug)]
pub(crate) struct StorageFile {
    pub(crate) path: PathBuf,
    pub(crate) kind: StorageKind,
    /// storage channel/topic id → connection index.
    pub(crate) map: Vec<Option<usize>>,
    pub(crate) size: u64,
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

/// A connection found in one storage file, before merging.
#[derive(Debug, Clone)]
pub(crate) struct FileConnection {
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

const MCAP_MAGIC: &[u8] = mcap::MAGIC;
const SQLITE_MAGIC: &[u8] = b"SQLite format 3\0";

fn sniff(path: &Path) -> Result<Option<StorageKind>> {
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
                    self.connections[i].message_count += c.count;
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
            let id = c.storage_id as usize;
            if file.map.len() <= id {
                file.map.resize(id + 1, None);
            }
            file.map[id] = Some(index);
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

    /// Total messages.
    pub fn message_count(&self) -> u64 {
        self.connections.iter().map(|c| c.message_count).sum()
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
            match file.kind {
                StorageKind::Mcap => {
                    stream_mcap(file, &self.connections, &wanted, &mut n, &mut f)?;
                }
                StorageKind::Sqlite3 => {
                    let storage = SqliteStorage::open(&file.path)?;
                    storage.stream(&file.map, &self.connections, &wanted, &mut n, &mut f)?;
                }
            }
        }
        Ok(n)
    }

    /// All messages of the selected topics, copied, in file order.
    pub fn read_all(&self, topics: Option<&[String]>) -> Result<Vec<OwnedMessage>> {
        let mut out = Vec::with_capacity(self.message_count() as usize);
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
        StorageKind::Mcap => mcap_summary(path)?,
        StorageKind::Sqlite3 => SqliteStorage::open(path)?.summary()?,
    };
    Ok((
        StorageFile {
            path: path.to_path_buf(),
            kind,
            map: Vec::new(),
            size,
        },
        summary,
    ))
}

/// Reads the MCAP header record: returns the profile.
fn mcap_profile(path: &Path) -> Result<String> {
    let mut f = File::open(path).map_err(|e| BagError::io(path, "cannot open", e))?;
    let mut buf = [0u8; 8 + 1 + 8 + 4];
    f.read_exact(&mut buf).map_err(|_| BagError::Truncated {
        path: path.to_path_buf(),
        detail: "the file ends inside the MCAP header".into(),
    })?;
    if buf[8] != 0x01 {
        return Err(BagError::other(
            path,
            "the first MCAP record is not a Header record",
        ));
    }
    let len = u32::from_le_bytes([buf[17], buf[18], buf[19], buf[20]]) as usize;
    if len > 4096 {
        return Err(BagError::other(
            path,
            "MCAP header profile is implausibly long",
        ));
    }
    let mut profile = vec![0u8; len];
    f.read_exact(&mut profile)
        .map_err(|_| BagError::Truncated {
            path: path.to_path_buf(),
            detail: "the file ends inside the MCAP header".into(),
        })?;
    Ok(String::from_utf8_lossy(&profile).into_owned())
}

fn mcap_summary(path: &Path) -> Result<FileSummary> {
    let profile = mcap_profile(path)?;
    if profile != "ros2" {
        return Err(BagError::Profile {
            path: path.to_path_buf(),
            profile,
        });
    }
    let mut file = File::open(path).map_err(|e| BagError::io(path, "cannot open", e))?;
    let size = file
        .metadata()
        .map_err(|e| BagError::io(path, "cannot stat", e))?
        .len();
    let mut reader = SummaryReader::new_with_options(
        SummaryReaderOptions::default()
            .with_file_size(size)
            .with_record_length_limit(size as usize),
    );
    while let Some(event) = reader.next_event() {
        let event = event.map_err(|e| summary_error(path, e))?;
        match event {
            SummaryReadEvent::ReadRequest(n) => {
                let got = file
                    .read(reader.insert(n))
                    .map_err(|e| BagError::io(path, "cannot read", e))?;
                reader.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file
                    .seek(to)
                    .map_err(|e| BagError::io(path, "cannot seek", e))?;
                reader.notify_seeked(pos);
            }
        }
    }
    let summary = reader.finish();
    let needs_scan = summary.as_ref().is_none_or(|s| {
        s.stats.is_none()
            || (s.channels.is_empty() && s.stats.as_ref().is_some_and(|st| st.message_count > 0))
    });
    if needs_scan {
        return scan_mcap(path);
    }
    let summary = summary.expect("checked above");
    let stats = summary.stats.clone().expect("checked above");
    let mut channels: Vec<_> = summary.channels.values().cloned().collect();
    channels.sort_by_key(|c| c.id);
    let mut out = FileSummary::default();
    for ch in channels {
        out.connections.push(file_connection(
            path,
            &ch,
            stats
                .channel_message_counts
                .get(&ch.id)
                .copied()
                .unwrap_or(0),
        )?);
    }
    if stats.message_count > 0 {
        out.start = Some(stats.message_start_time);
        out.end = Some(stats.message_end_time);
    }
    Ok(out)
}

fn summary_error(path: &Path, e: mcap::McapError) -> BagError {
    match e {
        mcap::McapError::BadMagic | mcap::McapError::BadFooter | mcap::McapError::UnexpectedEof => {
            BagError::Truncated {
                path: path.to_path_buf(),
                detail: format!(
                    "no valid footer/end magic ({e}); the recorder was probably killed"
                ),
            }
        }
        e => BagError::mcap(path, "summary section", e),
    }
}

fn file_connection(path: &Path, ch: &mcap::Channel<'_>, count: u64) -> Result<FileConnection> {
    let Some(schema) = ch.schema.as_ref() else {
        return Err(BagError::SchemaLess {
            path: path.to_path_buf(),
            topic: ch.topic.clone(),
            channel_id: ch.id,
        });
    };
    let qos = match ch.metadata.get("offered_qos_profiles") {
        Some(text) => qos_from_yaml_string(text).map_err(|reason| BagError::Other {
            path: path.to_path_buf(),
            reason: format!("channel {} ({}): {reason}", ch.id, ch.topic),
        })?,
        None => Vec::new(),
    };
    Ok(FileConnection {
        storage_id: ch.id as u64,
        topic: ch.topic.clone(),
        type_name: schema.name.clone(),
        encoding: ch.message_encoding.clone(),
        qos,
        type_description_hash: ch
            .metadata
            .get("type_description_hash")
            .cloned()
            .unwrap_or_default(),
        schema: Some(SchemaInfo {
            name: schema.name.clone(),
            encoding: schema.encoding.clone(),
            text: String::from_utf8_lossy(&schema.data).into_owned(),
        }),
        count,
    })
}

/// Collects channels and counts by reading the whole file (a file without
/// a usable summary section).
fn scan_mcap(path: &Path) -> Result<FileSummary> {
    let file = File::open(path).map_err(|e| BagError::io(path, "cannot open", e))?;
    let mut out = FileSummary::default();
    let mut counts: std::collections::BTreeMap<u16, u64> = Default::default();
    let reader = mcap::io::MessageReader::new(BufReader::with_capacity(1 << 20, file));
    let mut seen: std::collections::BTreeMap<u16, FileConnection> = Default::default();
    for m in reader {
        let m = m.map_err(|e| summary_error(path, e))?;
        *counts.entry(m.channel.id).or_default() += 1;
        if let std::collections::btree_map::Entry::Vacant(e) = seen.entry(m.channel.id) {
            e.insert(file_connection(path, &m.channel, 0)?);
        }
        out.start = Some(out.start.map_or(m.log_time, |s| s.min(m.log_time)));
        out.end = Some(out.end.map_or(m.log_time, |s| s.max(m.log_time)));
    }
    for (id, mut c) in seen {
        c.count = counts.get(&id).copied().unwrap_or(0);
        out.connections.push(c);
    }
    Ok(out)
}

const OP_MESSAGE: u8 = 0x05;
const OP_DATA_END: u8 = 0x0F;
const MESSAGE_HEADER_LEN: usize = 2 + 4 + 8 + 8;

fn stream_mcap<E, F>(
    file: &StorageFile,
    connections: &[Connection],
    wanted: &[bool],
    n: &mut u64,
    f: &mut F,
) -> Result<(), E>
where
    E: From<BagError>,
    F: FnMut(MessageRef<'_>) -> Result<(), E>,
{
    let path = &file.path;
    let raw = File::open(path).map_err(|e| BagError::io(path, "cannot open", e))?;
    let mut src = BufReader::with_capacity(1 << 20, raw);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default().with_record_length_limit(file.size as usize),
    );
    while let Some(event) = reader.next_event() {
        let event = event.map_err(|e| BagError::mcap(path, format!("after {n} messages"), e))?;
        match event {
            LinearReadEvent::ReadRequest(want) => {
                let got = src
                    .read(reader.insert(want))
                    .map_err(|e| BagError::io(path, "cannot read", e))?;
                reader.notify_read(got);
            }
            LinearReadEvent::Record { opcode, data } => match opcode {
                OP_MESSAGE => {
                    if data.len() < MESSAGE_HEADER_LEN {
                        return Err(BagError::mcap(
                            path,
                            format!("message record after {n} messages is too short"),
                            mcap::McapError::UnexpectedEoc,
                        )
                        .into());
                    }
                    let channel_id = u16::from_le_bytes([data[0], data[1]]);
                    let Some(&Some(ci)) = file.map.get(channel_id as usize) else {
                        return Err(BagError::mcap(
                            path,
                            "message stream",
                            mcap::McapError::UnknownChannel(0, channel_id),
                        )
                        .into());
                    };
                    if !wanted[ci] {
                        continue;
                    }
                    let sequence = u32::from_le_bytes(data[2..6].try_into().expect("4 bytes"));
                    let log_time = u64::from_le_bytes(data[6..14].try_into().expect("8 bytes"));
                    let publish_time =
                        u64::from_le_bytes(data[14..22].try_into().expect("8 bytes"));
                    *n += 1;
                    f(MessageRef {
                        connection: &connections[ci],
                        log_time,
                        publish_time,
                        sequence,
                        data: &data[MESSAGE_HEADER_LEN..],
                    })?;
                }
                OP_DATA_END => break,
                _ => {}
            },
        }
    }
    Ok(())
}
