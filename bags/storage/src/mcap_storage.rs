//! rosbag2's MCAP storage (`.mcap`, profile `ros2`), read through the mcap
//! crate: the Header record is parsed by the crate's record parser
//! ([`mcap::parse_record`]), the summary section by its sans-io summary
//! reader, and messages stream out of its sans-io linear reader, which
//! reuses its read and decompression buffers: a message's payload is
//! borrowed from them, nothing is copied or allocated per message. Message
//! records (channel id, sequence, times, payload) are split here, which is
//! faster than the crate's parser (figures at [`message_record`]).

use crate::error::{BagError, Result};
use crate::qos::qos_from_yaml_string;
use crate::storage::{
    FileConnection, FileSummary, MessageRef, Route, Routing, SchemaInfo, Storage,
};
use mcap::records::{op, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
use std::collections::btree_map::{BTreeMap, Entry};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;
use std::sync::Arc;

/// An open `.mcap` storage file.
pub(crate) struct McapStorage<'p> {
    path: &'p Path,
    file: File,
    size: u64,
}

impl<'p> Storage<'p> for McapStorage<'p> {
    fn open(path: &'p Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| BagError::io(path, "cannot open", e))?;
        let size = file
            .metadata()
            .map_err(|e| BagError::io(path, "cannot stat", e))?
            .len();
        Ok(McapStorage { path, file, size })
    }

    fn summary(&mut self) -> Result<FileSummary> {
        let header = self.header()?;
        if header.profile != "ros2" {
            return Err(BagError::Profile {
                path: self.path.to_path_buf(),
                profile: header.profile,
            });
        }
        let path = self.path;
        self.check_summary()?;
        let mut reader = SummaryReader::new_with_options(
            SummaryReaderOptions::default()
                .with_file_size(self.size)
                .with_record_length_limit(record_length_limit(self.size)),
        );
        while let Some(event) = reader.next_event() {
            let event = event.map_err(|e| summary_error(path, e))?;
            match event {
                SummaryReadEvent::ReadRequest(n) => feed(path, &mut self.file, &mut reader, n)?,
                SummaryReadEvent::SeekRequest(to) => {
                    let pos = self
                        .file
                        .seek(to)
                        .map_err(|e| BagError::io(path, "cannot seek", e))?;
                    reader.notify_seeked(pos);
                }
            }
        }
        let summary = reader.finish();
        let needs_scan = summary.as_ref().is_none_or(|s| {
            s.stats.is_none()
                || (s.channels.is_empty()
                    && s.stats.as_ref().is_some_and(|st| st.message_count > 0))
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

    fn stream<E, F>(self, routing: &Routing<'_>, n: &mut u64, f: &mut F) -> Result<(), E>
    where
        E: From<BagError>,
        F: FnMut(MessageRef<'_>) -> Result<(), E>,
    {
        let path = self.path;
        let stop = linear_pass(path, self.file, self.size, |_, header, data| {
            let connection = match routing.route(u64::from(header.channel_id)) {
                Route::Deliver(c) => c,
                Route::Skip => return Ok(()),
                // Defined in the data section but not in the summary.
                Route::Unknown => {
                    return Err(BagError::mcap(
                        path,
                        format!(
                        "message stream, after {n} messages, a channel the summary does not list"
                    ),
                        mcap::McapError::UnknownChannel(header.sequence, header.channel_id),
                    )
                    .into())
                }
            };
            *n += 1;
            f(MessageRef {
                connection,
                log_time: header.log_time,
                publish_time: header.publish_time,
                sequence: header.sequence,
                data,
            })
        })?;
        match stop {
            None => Ok(()),
            Some(LinearStop::Mcap(e)) => {
                Err(BagError::mcap(path, format!("after {n} messages"), e).into())
            }
            Some(LinearStop::Record(reason)) => {
                Err(BagError::other(path, format!("after {n} messages: {reason}")).into())
            }
        }
    }
}

impl McapStorage<'_> {
    /// The Header record (the first record of every MCAP file), parsed by
    /// the mcap crate.
    fn header(&mut self) -> Result<mcap::records::Header> {
        let path = self.path;
        let truncated = || BagError::Truncated {
            path: path.to_path_buf(),
            detail: "the file ends inside the MCAP header".into(),
        };
        self.file
            .rewind()
            .map_err(|e| BagError::io(path, "cannot seek", e))?;
        // Chunks are yielded as records (not entered), so whatever comes
        // first is the first record of the file.
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_emit_chunks(true)
                .with_skip_end_magic(true)
                .with_record_length_limit(record_length_limit(self.size)),
        );
        loop {
            match reader.next_event() {
                None | Some(Err(mcap::McapError::UnexpectedEof)) => return Err(truncated()),
                // Longer than the file: cut inside the header, or a corrupt length.
                Some(Err(mcap::McapError::RecordTooLarge { len, .. })) => {
                    return Err(BagError::Truncated {
                        path: path.to_path_buf(),
                        detail: format!(
                            "the header record announces {len} bytes, more than the {} of the file; or its length field is corrupt",
                            self.size
                        ),
                    })
                }
                Some(Err(e)) => return Err(BagError::mcap(path, "header record", e)),
                Some(Ok(LinearReadEvent::ReadRequest(want))) => {
                    feed(path, &mut self.file, &mut reader, want)?
                }
                Some(Ok(LinearReadEvent::Record {
                    opcode: op::HEADER,
                    data,
                })) => {
                    check_record(op::HEADER, data).map_err(|reason| {
                        BagError::other(path, format!("the MCAP header record: {reason}"))
                    })?;
                    return match mcap::parse_record(op::HEADER, data) {
                        Ok(Record::Header(h)) => Ok(h),
                        Ok(_) => unreachable!("a header opcode parses as a Header record"),
                        Err(e) => Err(BagError::mcap(path, "header record", e)),
                    };
                }
                Some(Ok(LinearReadEvent::Record { .. })) => {
                    return Err(BagError::other(
                        path,
                        "the first MCAP record is not a Header record",
                    ))
                }
            }
        }
    }

    /// Checks the length fields of the summary section's records (found
    /// through the footer) with [`check_record`] before the mcap crate's
    /// summary reader parses them. Whatever else is wrong with the footer
    /// or the summary (a bad offset, a record running past the end) is
    /// left to the summary reader to report.
    fn check_summary(&mut self) -> Result<()> {
        /// Footer record (opcode, length, 20-byte body) and end magic.
        const TAIL: u64 = 1 + 8 + 20 + 8;
        let path = self.path;
        let Some(tail_at) = self.size.checked_sub(TAIL).filter(|&t| t >= 8) else {
            return Ok(());
        };
        let read_err = |e| BagError::io(path, "cannot read", e);
        let mut tail = [0u8; TAIL as usize];
        self.file
            .seek(SeekFrom::Start(tail_at))
            .map_err(|e| BagError::io(path, "cannot seek", e))?;
        self.file.read_exact(&mut tail).map_err(read_err)?;
        if tail[0] != op::FOOTER || &tail[29..] != mcap::MAGIC {
            return Ok(());
        }
        let summary_start = u64::from_le_bytes(tail[9..17].try_into().expect("8 bytes"));
        let end = self.size - mcap::MAGIC.len() as u64;
        if summary_start < 8 || summary_start >= end {
            return Ok(());
        }
        let mut src = BufReader::with_capacity(1 << 16, &mut self.file);
        src.seek(SeekFrom::Start(summary_start))
            .map_err(|e| BagError::io(path, "cannot seek", e))?;
        let (mut pos, mut body) = (summary_start, Vec::new());
        while pos + 9 <= end {
            let mut head = [0u8; 9];
            src.read_exact(&mut head).map_err(read_err)?;
            let (opcode, len) = (
                head[0],
                u64::from_le_bytes(head[1..].try_into().expect("8 bytes")),
            );
            let Some(next) = (pos + 9).checked_add(len).filter(|&n| n <= end) else {
                return Ok(());
            };
            if has_length_fields(opcode) {
                body.resize(len as usize, 0);
                src.read_exact(&mut body).map_err(read_err)?;
                check_record(opcode, &body).map_err(|reason| {
                    BagError::other(
                        path,
                        format!(
                            "MCAP summary section: record 0x{opcode:02x} at offset {pos}: {reason}"
                        ),
                    )
                })?;
            } else {
                src.seek_relative(len as i64)
                    .map_err(|e| BagError::io(path, "cannot seek", e))?;
            }
            pos = next;
        }
        Ok(())
    }
}

/// Whether records of `opcode` hold strings, byte arrays or maps whose
/// length prefixes [`check_record`] checks.
fn has_length_fields(opcode: u8) -> bool {
    matches!(
        opcode,
        op::HEADER
            | op::SCHEMA
            | op::CHANNEL
            | op::CHUNK_INDEX
            | op::ATTACHMENT
            | op::ATTACHMENT_INDEX
            | op::METADATA
            | op::METADATA_INDEX
    )
}

/// Checks that every string, byte array and map in a record's body fits
/// in the body, before the mcap crate parses it: its parser allocates what
/// a length prefix says (up to 4 GiB for a string) before it finds the
/// record too short. `Err` names the field that does not fit.
pub(crate) fn check_record(opcode: u8, body: &[u8]) -> std::result::Result<(), String> {
    let mut f = Fields { body, pos: 0 };
    match opcode {
        op::HEADER => {
            f.string("profile")?;
            f.string("library")?;
        }
        op::SCHEMA => {
            f.skip(2, "schema id")?;
            f.string("schema name")?;
            f.string("schema encoding")?;
        }
        op::CHANNEL => {
            f.skip(4, "channel and schema ids")?;
            f.string("topic")?;
            f.string("message encoding")?;
            f.string_map("channel metadata")?;
        }
        op::CHUNK_INDEX => {
            f.skip(32, "chunk times and offsets")?;
            let n = f.len32("message index offsets")?;
            f.skip(n, "message index offsets")?;
            f.skip(8, "message index length")?;
            f.string("compression")?;
        }
        op::ATTACHMENT => {
            f.skip(16, "attachment times")?;
            f.string("attachment name")?;
            f.string("media type")?;
            let n = f.u64("attachment data length")?;
            f.skip(n, "attachment data")?;
            f.skip(4, "attachment CRC")?;
        }
        op::ATTACHMENT_INDEX => {
            f.skip(40, "attachment offsets, times and size")?;
            f.string("attachment name")?;
            f.string("media type")?;
        }
        op::METADATA => {
            f.string("metadata name")?;
            f.string_map("metadata")?;
        }
        op::METADATA_INDEX => {
            f.skip(16, "metadata offset and length")?;
            f.string("metadata name")?;
        }
        _ => {}
    }
    Ok(())
}

/// Walks a record body field by field for [`check_record`].
struct Fields<'a> {
    body: &'a [u8],
    pos: usize,
}

impl Fields<'_> {
    fn skip(&mut self, n: u64, what: &str) -> std::result::Result<(), String> {
        let left = self.body.len() - self.pos;
        match usize::try_from(n) {
            Ok(n) if n <= left => {
                self.pos += n;
                Ok(())
            }
            _ => Err(format!(
                "the {what} ({n} bytes) run past the end of the record ({left} bytes left)"
            )),
        }
    }

    fn bytes<const N: usize>(&mut self, what: &str) -> std::result::Result<[u8; N], String> {
        let at = self.pos;
        self.skip(N as u64, what)?;
        Ok(self.body[at..at + N].try_into().expect("N bytes"))
    }

    fn len32(&mut self, what: &str) -> std::result::Result<u64, String> {
        Ok(u32::from_le_bytes(self.bytes(what)?).into())
    }

    fn u64(&mut self, what: &str) -> std::result::Result<u64, String> {
        Ok(u64::from_le_bytes(self.bytes(what)?))
    }

    fn string(&mut self, what: &str) -> std::result::Result<(), String> {
        let n = self.len32(what)?;
        self.skip(n, what)
    }

    fn string_map(&mut self, what: &str) -> std::result::Result<(), String> {
        let n = self.len32(what)?;
        let start = self.pos;
        self.skip(n, what)?;
        let mut entries = Fields {
            body: &self.body[..self.pos],
            pos: start,
        };
        while entries.pos < entries.body.len() {
            entries.string(what)?;
            entries.string(what)?;
        }
        Ok(())
    }
}

/// The mcap crate's two sans-io readers ask for bytes the same way.
trait SansIoRead {
    fn insert(&mut self, n: usize) -> &mut [u8];
    fn notify_read(&mut self, n: usize);
}

impl SansIoRead for LinearReader {
    fn insert(&mut self, n: usize) -> &mut [u8] {
        LinearReader::insert(self, n)
    }
    fn notify_read(&mut self, n: usize) {
        LinearReader::notify_read(self, n)
    }
}

impl SansIoRead for SummaryReader {
    fn insert(&mut self, n: usize) -> &mut [u8] {
        SummaryReader::insert(self, n)
    }
    fn notify_read(&mut self, n: usize) {
        SummaryReader::notify_read(self, n)
    }
}

/// The read pump of every reader here: answers one read request of
/// `reader` (`want` bytes) from `src`.
#[inline]
fn feed(path: &Path, src: &mut impl Read, reader: &mut impl SansIoRead, want: usize) -> Result<()> {
    let got = src
        .read(reader.insert(want))
        .map_err(|e| BagError::io(path, "cannot read", e))?;
    reader.notify_read(got);
    Ok(())
}

/// Why [`linear_pass`] stopped before the end of the data section.
#[derive(Debug)]
pub(crate) enum LinearStop {
    /// What the mcap crate found wrong (a chunk CRC mismatch, a cut file,
    /// a message of a channel not defined before it, ...).
    Mcap(mcap::McapError),
    /// A record whose length fields do not fit ([`check_record`]), or a
    /// message record shorter than its header.
    Record(String),
}

impl std::fmt::Display for LinearStop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LinearStop::Mcap(e) => e.fmt(f),
            LinearStop::Record(r) => f.write_str(r),
        }
    }
}

/// The channels (and their schemas) defined so far in a linear pass.
struct Channels {
    records: mcap::read::ChannelAccumulator<'static>,
    /// By channel id: the per-message lookup.
    by_id: Vec<Option<Arc<mcap::Channel<'static>>>>,
}

impl Channels {
    fn new() -> Self {
        Self {
            records: mcap::read::ChannelAccumulator::default(),
            by_id: vec![None; usize::from(u16::MAX) + 1],
        }
    }

    /// Parses a Schema or Channel record (checked already) into the table.
    fn add(&mut self, opcode: u8, data: &[u8]) -> std::result::Result<(), mcap::McapError> {
        match mcap::parse_record(opcode, data)? {
            Record::Schema { header, data } => self.records.add_schema_from_slice(header, &data),
            Record::Channel(c) => {
                let id = c.id;
                self.records.add_channel(c)?;
                self.by_id[usize::from(id)] = self.records.get(id);
                Ok(())
            }
            _ => Ok(()),
        }
    }
}

/// The one linear read of an MCAP file, for the reader's message stream,
/// for a file without a usable summary and for `recover`: every message in
/// file order up to the data end record, passed to `f` with its channel,
/// its header and the borrowed payload — the mcap
/// crate's `MessageReader` without its copies. The checks, the same for
/// all three:
///
/// - chunk CRCs are verified where the file has them (rosbag2 writes
///   them): a corrupted chunk is an error at its end;
/// - every other record is checked with [`check_record`] before the mcap
///   crate parses it, and Schema and Channel records are parsed;
/// - a message's channel must be defined before it; a message record must
///   hold its header;
/// - no record may be longer than the file ([`record_length_limit`]).
///
/// The end magic is not required (`recover` reads files that lack it; the
/// reader has checked the footer when it read the summary). `Ok(Some(stop))`:
/// the file's content stopped the read there (the messages before it were
/// passed); `Err`: reading the file or `f` failed.
pub(crate) fn linear_pass<E, F>(
    path: &Path,
    mut file: File,
    size: u64,
    mut f: F,
) -> Result<Option<LinearStop>, E>
where
    E: From<BagError>,
    F: FnMut(&mcap::Channel<'static>, &mcap::records::MessageHeader, &[u8]) -> Result<(), E>,
{
    file.rewind()
        .map_err(|e| BagError::io(path, "cannot seek", e))?;
    let mut src = BufReader::with_capacity(1 << 20, file);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_validate_chunk_crcs(true)
            .with_record_length_limit(record_length_limit(size)),
    );
    let mut channels = Channels::new();
    while let Some(event) = reader.next_event() {
        let (opcode, data) = match event {
            Err(e) => return Ok(Some(LinearStop::Mcap(e))),
            Ok(LinearReadEvent::ReadRequest(want)) => {
                feed(path, &mut src, &mut reader, want)?;
                continue;
            }
            Ok(LinearReadEvent::Record { opcode, data }) => (opcode, data),
        };
        match opcode {
            op::MESSAGE => {
                let Some((header, payload)) = message_record(data) else {
                    return Ok(Some(LinearStop::Record(
                        "a message record is shorter than its header".into(),
                    )));
                };
                let Some(channel) = &channels.by_id[usize::from(header.channel_id)] else {
                    return Ok(Some(LinearStop::Mcap(mcap::McapError::UnknownChannel(
                        header.sequence,
                        header.channel_id,
                    ))));
                };
                f(channel, &header, payload)?;
            }
            // The summary after it repeats what was read.
            op::DATA_END => break,
            _ => {
                if let Err(reason) = check_record(opcode, data) {
                    return Ok(Some(LinearStop::Record(format!(
                        "record 0x{opcode:02x}: {reason}"
                    ))));
                }
                if let Err(e) = channels.add(opcode, data) {
                    return Ok(Some(LinearStop::Mcap(e)));
                }
            }
        }
    }
    Ok(None)
}

/// Every message of the MCAP file at `path` with its channel
/// ([`linear_pass`] of the file).
pub(crate) fn linear_messages<E, F>(path: &Path, f: F) -> Result<Option<LinearStop>, E>
where
    E: From<BagError>,
    F: FnMut(&mcap::Channel<'static>, &mcap::records::MessageHeader, &[u8]) -> Result<(), E>,
{
    let file = File::open(path).map_err(|e| BagError::io(path, "cannot open", e))?;
    let size = file
        .metadata()
        .map_err(|e| BagError::io(path, "cannot stat", e))?
        .len();
    linear_pass(path, file, size, f)
}

/// The longest record the mcap crate's readers may buffer for a file of
/// `size` bytes. The crate allocates what a record's (or chunk's) length
/// field says once it is below this limit, so every reader here sets it to
/// the file's size: a corrupt length is an error, not an allocation. (A
/// record inside a compressed chunk can in principle be longer than the
/// whole file; no rosbag2 recording of our topics comes near.)
pub(crate) fn record_length_limit(size: u64) -> usize {
    usize::try_from(size).unwrap_or(usize::MAX)
}

/// Length of a Message record's fixed part: channel id, sequence, log
/// time, publish time.
const MESSAGE_HEADER_LEN: usize = 2 + 4 + 8 + 8;

/// A Message record's body split into its header (the mcap crate's
/// [`MessageHeader`](mcap::records::MessageHeader) type) and the payload,
/// borrowed: `None` when the body is shorter than the header.
///
/// Decoded here rather than by [`mcap::parse_record`], which returns the
/// same borrowed payload but costs more per message (binrw cursor reads,
/// then the whole `Record` enum moved out through a `Result`). Measured
/// with `cargo bench -p lkmrl-bags --bench bag_throughput -- --runs 10`
/// (1 000 000 observations of 80 B; the two builds run alternately, 5
/// times each, in one job on the shared 2-core machine, load average 4–6;
/// best of the 5 best-of-10 figures), read throughput in msg/s:
///
/// | chunks | this decoder | `parse_record` |
/// |---|---|---|
/// | uncompressed | 19.4 M | 14.4 M (−26 %) |
/// | uncompressed, no CRC | 18.3 M | 14.6 M (−20 %) |
/// | zstd | 7.43 M | 6.99 M (−6 %) |
/// | zstd, no CRC | 7.32 M | 6.84 M (−7 %) |
///
/// (The hand decoder before the split measured 19.0 M / 19.6 M / 7.52 M /
/// 7.27 M in the same job.) The Header record, read once per file, does go
/// through `parse_record` ([`McapStorage::header`]).
#[inline]
fn message_record(body: &[u8]) -> Option<(mcap::records::MessageHeader, &[u8])> {
    let (head, payload) = body.split_first_chunk::<MESSAGE_HEADER_LEN>()?;
    let header = mcap::records::MessageHeader {
        channel_id: u16::from_le_bytes([head[0], head[1]]),
        sequence: u32::from_le_bytes([head[2], head[3], head[4], head[5]]),
        log_time: u64::from_le_bytes(head[6..14].try_into().expect("8 bytes")),
        publish_time: u64::from_le_bytes(head[14..22].try_into().expect("8 bytes")),
    };
    Some((header, payload))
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
    let mut out = FileSummary::default();
    let mut seen: BTreeMap<u16, FileConnection> = BTreeMap::new();
    let stop = linear_messages::<BagError, _>(path, |channel, m, _| {
        let c = match seen.entry(channel.id) {
            Entry::Vacant(e) => e.insert(file_connection(path, channel, 0)?),
            Entry::Occupied(e) => e.into_mut(),
        };
        c.count += 1;
        out.start = Some(out.start.map_or(m.log_time, |s| s.min(m.log_time)));
        out.end = Some(out.end.map_or(m.log_time, |s| s.max(m.log_time)));
        Ok(())
    })?;
    match stop {
        None => {}
        Some(LinearStop::Mcap(e)) => return Err(summary_error(path, e)),
        Some(LinearStop::Record(reason)) => return Err(BagError::other(path, reason)),
    }
    out.connections.extend(seen.into_values());
    Ok(out)
}
