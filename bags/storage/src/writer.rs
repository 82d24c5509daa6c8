//! Writes rosbag2 MCAP bags: a directory holding `<name>_0.mcap` and
//! `metadata.yaml` (version 9), exactly what `ros2 bag record -s mcap`
//! produces and what rosbags reads:
//!
//! - MCAP header profile `ros2`, library `lkmrl-bags/<version>`;
//! - one schema per message type: name `pkg/msg/Type`, encoding `ros2msg`,
//!   data = the definition plus every dependency (80 `=` separator lines);
//! - one channel per topic: message encoding `cdr`, metadata
//!   `offered_qos_profiles` (YAML text, `[]` when none);
//! - chunks (zstd by default), message indexes, chunk indexes, statistics
//!   and the summary section (rosbags yields nothing without the indexes);
//! - `metadata.yaml` whose per-topic QoS is the same list as the channel's.
//!
//! Messages are raw CDR (encapsulation header + body) and go into the file
//! unchanged. Writing a message allocates nothing: the payload is copied
//! into the mcap crate's chunk buffer, [`BagWriter::write_msg`] serializes
//! into a buffer kept between calls.

use crate::error::{BagError, Result};
use crate::metadata::{BagMetadata, TopicStats};
use crate::qos::{qos_to_yaml_string, QosProfile};
use crate::types::KnownType;
use byteorder::LittleEndian;
use lkmrl_msgs::RosMessage;
use mcap::records::MessageHeader;
use mcap::{Compression, WriteOptions};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Chunk compression of a new bag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum ChunkCompression {
    /// Uncompressed chunks.
    None,
    /// zstd-compressed chunks (rosbag2's default for MCAP when compressing).
    #[default]
    Zstd,
    /// lz4-compressed chunks.
    Lz4,
}

/// Options of a new bag.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    pub compression: ChunkCompression,
    /// zstd level (default 1, what the mcap C++ library behind rosbag2
    /// uses for its default level; 0 = zstd's own default, 3).
    pub compression_level: u32,
    /// zstd worker threads (0 = compress on the writing thread).
    pub compression_threads: u32,
    /// Target uncompressed chunk size, bytes.
    pub chunk_size: u64,
    /// Replace an existing bag directory instead of refusing.
    pub overwrite: bool,
    /// CRC32 of every chunk's uncompressed data (rosbag2's MCAP plugin
    /// writes them; rosbags writes 0 = none). Costs ~30 % of the
    /// uncompressed write throughput.
    pub chunk_crc: bool,
    /// `fsync` the file in [`BagWriter::finish`] (durability; the recorder
    /// wants it, a benchmark against writers that do not sync does not).
    pub sync_on_finish: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            compression: ChunkCompression::Zstd,
            compression_level: 1,
            compression_threads: 0,
            chunk_size: 1024 * 1024,
            overwrite: false,
            chunk_crc: true,
            sync_on_finish: true,
        }
    }
}

/// Handle of a topic added to a [`BagWriter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TopicId(usize);

struct TopicEntry {
    name: String,
    type_name: String,
    qos: Vec<QosProfile>,
    channel_id: u16,
    count: u64,
    sequence: u32,
}

/// An open bag being written. Call [`BagWriter::finish`]; dropping an
/// unfinished writer finishes it too (errors are then only logged).
pub struct BagWriter {
    dir: PathBuf,
    file_name: String,
    mcap_path: PathBuf,
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    sync_on_finish: bool,
    topics: Vec<TopicEntry>,
    schemas: BTreeMap<String, u16>,
    start: Option<u64>,
    end: Option<u64>,
    scratch: Vec<u8>,
}

fn write_options(opts: &WriterOptions) -> WriteOptions {
    let compression = match opts.compression {
        ChunkCompression::None => None,
        ChunkCompression::Zstd => Some(Compression::Zstd),
        ChunkCompression::Lz4 => Some(Compression::Lz4),
    };
    WriteOptions::new()
        .profile("ros2")
        .library(concat!("lkmrl-bags/", env!("CARGO_PKG_VERSION")))
        .compression(compression)
        .compression_level(opts.compression_level)
        // Default 0: compressing on the writing thread was the fastest on
        // this class of machine (2 cores) and leaves a core to the rest.
        .compression_threads(opts.compression_threads)
        .chunk_size(Some(opts.chunk_size))
        // As rosbag2's MCAP plugin (mcap C++ defaults): chunk CRCs, a
        // CRC over the whole data section no (it costs a second pass over
        // every byte and no reader needs it).
        .calculate_chunk_crcs(opts.chunk_crc)
        .calculate_data_section_crc(false)
        .emit_message_indexes(true)
        .emit_chunk_indexes(true)
        .emit_statistics(true)
        .emit_summary_offsets(true)
}

impl BagWriter {
    /// Creates the bag directory `dir` (its parent must exist) with
    /// `<dirname>_0.mcap` inside. Refuses an existing path unless
    /// `opts.overwrite`.
    pub fn create(dir: impl AsRef<Path>, opts: &WriterOptions) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        if dir.exists() {
            if !opts.overwrite {
                return Err(BagError::Write {
                    path: dir,
                    reason: "output bag already exists (choose another name or pass --overwrite)"
                        .into(),
                });
            }
            std::fs::remove_dir_all(&dir)
                .map_err(|e| BagError::io(&dir, "cannot remove the existing bag", e))?;
        }
        std::fs::create_dir(&dir)
            .map_err(|e| BagError::io(&dir, "cannot create the bag directory", e))?;
        let stem = dir
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "bag".into());
        Self::create_in(dir, &format!("{stem}_0.mcap"), opts)
    }

    /// Writes `file_name` into the existing directory `dir` (and
    /// `dir/metadata.yaml` at the end).
    pub fn create_in(dir: PathBuf, file_name: &str, opts: &WriterOptions) -> Result<Self> {
        let file_name = file_name.to_string();
        let mcap_path = dir.join(&file_name);
        Self::create_file(&mcap_path, opts).map(|mcap| BagWriter {
            dir,
            file_name,
            mcap_path,
            mcap: Some(mcap),
            sync_on_finish: opts.sync_on_finish,
            topics: Vec::new(),
            schemas: BTreeMap::new(),
            start: None,
            end: None,
            scratch: Vec::with_capacity(256),
        })
    }

    fn create_file(path: &Path, opts: &WriterOptions) -> Result<mcap::Writer<BufWriter<File>>> {
        let file = File::create(path).map_err(|e| BagError::io(path, "cannot create", e))?;
        write_options(opts)
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| BagError::mcap(path, "cannot start the file", e))
    }

    /// The bag directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The `.mcap` file inside it.
    pub fn mcap_path(&self) -> &Path {
        &self.mcap_path
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>> {
        let path = &self.mcap_path;
        self.mcap.as_mut().ok_or_else(|| BagError::Write {
            path: path.clone(),
            reason: "the bag is already finished".into(),
        })
    }

    /// Adds a topic of any type with its full `ros2msg` schema text.
    pub fn add_topic(
        &mut self,
        topic: &str,
        type_name: &str,
        schema_text: &str,
        qos: &[QosProfile],
    ) -> Result<TopicId> {
        if let Some(i) = self.topics.iter().position(|t| t.name == topic) {
            if self.topics[i].type_name != type_name {
                return Err(BagError::Write {
                    path: self.mcap_path.clone(),
                    reason: format!(
                        "topic {topic} already added with type {}, not {type_name}",
                        self.topics[i].type_name
                    ),
                });
            }
            return Ok(TopicId(i));
        }
        let path = self.mcap_path.clone();
        let schema_id = match self.schemas.get(type_name) {
            Some(&id) => id,
            None => {
                let id = self
                    .writer()?
                    .add_schema(type_name, "ros2msg", schema_text.as_bytes())
                    .map_err(|e| {
                        BagError::mcap(&path, format!("cannot add schema {type_name}"), e)
                    })?;
                self.schemas.insert(type_name.to_string(), id);
                id
            }
        };
        let mut meta = BTreeMap::new();
        meta.insert("offered_qos_profiles".to_string(), qos_to_yaml_string(qos));
        let channel_id = self
            .writer()?
            .add_channel(schema_id, topic, "cdr", &meta)
            .map_err(|e| BagError::mcap(&path, format!("cannot add channel {topic}"), e))?;
        self.topics.push(TopicEntry {
            name: topic.to_string(),
            type_name: type_name.to_string(),
            qos: qos.to_vec(),
            channel_id,
            count: 0,
            sequence: 0,
        });
        Ok(TopicId(self.topics.len() - 1))
    }

    /// Adds a topic of a known (lkmrl_msgs) type.
    pub fn add_known_topic(
        &mut self,
        topic: &str,
        ty: KnownType,
        qos: &[QosProfile],
    ) -> Result<TopicId> {
        self.add_topic(topic, ty.ros_type, ty.schema, qos)
    }

    /// Adds a topic of message type `T`.
    pub fn add_typed_topic<T: RosMessage>(
        &mut self,
        topic: &str,
        qos: &[QosProfile],
    ) -> Result<TopicId> {
        self.add_topic(topic, T::ROS_TYPE, T::SCHEMA, qos)
    }

    /// Writes one serialized message (CDR with its 4-byte encapsulation
    /// header) received at `log_time_ns` (ns since the epoch) and published
    /// at `publish_time_ns`.
    #[inline]
    pub fn write_raw(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        let Some(entry) = self.topics.get_mut(topic.0) else {
            return Err(BagError::Write {
                path: self.mcap_path.clone(),
                reason: format!("unknown topic handle {}", topic.0),
            });
        };
        entry.count += 1;
        let header = MessageHeader {
            channel_id: entry.channel_id,
            sequence: entry.sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        entry.sequence = entry.sequence.wrapping_add(1);
        self.start = Some(self.start.map_or(log_time_ns, |s| s.min(log_time_ns)));
        self.end = Some(self.end.map_or(log_time_ns, |e| e.max(log_time_ns)));
        let path = &self.mcap_path;
        let Some(w) = self.mcap.as_mut() else {
            return Err(BagError::Write {
                path: path.clone(),
                reason: "the bag is already finished".into(),
            });
        };
        w.write_to_known_channel(&header, data)
            .map_err(|e| BagError::mcap(path, "cannot write a message", e))
    }

    /// Serializes `msg` (CDR little endian) into a reused buffer and writes it.
    pub fn write_msg<T: Serialize>(
        &mut self,
        topic: TopicId,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<()> {
        let mut buf = std::mem::take(&mut self.scratch);
        buf.clear();
        buf.extend_from_slice(&lkmrl_msgs::CDR_LE);
        let ser = cdr_encoding::to_writer::<T, LittleEndian, _>(&mut buf, msg);
        let result = match ser {
            Ok(()) => self.write_raw(topic, log_time_ns, log_time_ns, &buf),
            Err(e) => Err(BagError::Write {
                path: self.mcap_path.clone(),
                reason: format!("cannot serialize a message: {e}"),
            }),
        };
        self.scratch = buf;
        result
    }

    /// Ends the current chunk and pushes everything written so far to the
    /// operating system, so a recorder killed later loses nothing before
    /// this point (`recover` salvages it).
    pub fn flush(&mut self) -> Result<()> {
        let path = self.mcap_path.clone();
        self.writer()?
            .flush()
            .map_err(|e| BagError::mcap(&path, "cannot flush", e))
    }

    /// Messages written per topic so far.
    pub fn topic_stats(&self) -> Vec<TopicStats> {
        self.topics
            .iter()
            .map(|t| TopicStats {
                name: t.name.clone(),
                type_name: t.type_name.clone(),
                offered_qos_profiles: t.qos.clone(),
                type_description_hash: String::new(),
                message_count: t.count,
            })
            .collect()
    }

    /// Total messages written so far.
    pub fn message_count(&self) -> u64 {
        self.topics.iter().map(|t| t.count).sum()
    }

    /// Writes the summary section and the end magic, then `metadata.yaml`.
    pub fn finish(mut self) -> Result<BagMetadata> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<BagMetadata> {
        let Some(mut w) = self.mcap.take() else {
            return Err(BagError::Write {
                path: self.mcap_path.clone(),
                reason: "the bag is already finished".into(),
            });
        };
        w.finish()
            .map_err(|e| BagError::mcap(&self.mcap_path, "cannot write the summary", e))?;
        let mut inner = w.into_inner();
        use std::io::Write;
        inner
            .flush()
            .map_err(|e| BagError::io(&self.mcap_path, "cannot flush", e))?;
        let file = inner
            .into_inner()
            .map_err(|e| BagError::io(&self.mcap_path, "cannot flush", e.into_error()))?;
        if self.sync_on_finish {
            file.sync_all()
                .map_err(|e| BagError::io(&self.mcap_path, "cannot sync", e))?;
        }
        let meta =
            BagMetadata::for_mcap(&self.file_name, &self.topic_stats(), self.start, self.end);
        meta.write(&self.dir)?;
        Ok(meta)
    }
}

impl std::fmt::Debug for BagWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BagWriter")
            .field("mcap_path", &self.mcap_path)
            .field("topics", &self.topics.len())
            .field("messages", &self.message_count())
            .finish_non_exhaustive()
    }
}

impl Drop for BagWriter {
    fn drop(&mut self) {
        if self.mcap.is_some() {
            if let Err(e) = self.finish_inner() {
                tracing::error!("finishing bag on drop: {e}");
            }
        }
    }
}
