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
use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::Path;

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
        let mut reader = SummaryReader::new_with_options(
            SummaryReaderOptions::default()
                .with_file_size(self.size)
                .with_record_length_limit(self.size as usize),
        );
        while let Some(event) = reader.next_event() {
            let event = event.map_err(|e| summary_error(path, e))?;
            match event {
                SummaryReadEvent::ReadRequest(n) => {
                    let got = self
                        .file
                        .read(reader.insert(n))
                        .map_err(|e| BagError::io(path, "cannot read", e))?;
                    reader.notify_read(got);
                }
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

    fn stream<E, F>(mut self, routing: &Routing<'_>, n: &mut u64, f: &mut F) -> Result<(), E>
    where
        E: From<BagError>,
        F: FnMut(MessageRef<'_>) -> Result<(), E>,
    {
        let path = self.path;
        self.file
            .rewind()
            .map_err(|e| BagError::io(path, "cannot seek", e))?;
        let mut src = BufReader::with_capacity(1 << 20, self.file);
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default().with_record_length_limit(self.size as usize),
        );
        while let Some(event) = reader.next_event() {
            let event =
                event.map_err(|e| BagError::mcap(path, format!("after {n} messages"), e))?;
            match event {
                LinearReadEvent::ReadRequest(want) => {
                    let got = src
                        .read(reader.insert(want))
                        .map_err(|e| BagError::io(path, "cannot read", e))?;
                    reader.notify_read(got);
                }
                LinearReadEvent::Record {
                    opcode: op::MESSAGE,
                    data,
                } => {
                    let Some((header, data)) = message_record(data) else {
                        return Err(BagError::mcap(
                            path,
                            format!("message record after {n} messages is too short"),
                            mcap::McapError::UnexpectedEoc,
                        )
                        .into());
                    };
                    let connection = match routing.route(header.channel_id as usize) {
                        Route::Deliver(c) => c,
                        Route::Skip => continue,
                        Route::Unknown => {
                            return Err(BagError::mcap(
                                path,
                                "message stream",
                                mcap::McapError::UnknownChannel(0, header.channel_id),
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
                    })?;
                }
                LinearReadEvent::Record {
                    opcode: op::DATA_END,
                    ..
                } => break,
                LinearReadEvent::Record { .. } => {}
            }
        }
        Ok(())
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
                .with_record_length_limit(self.size as usize),
        );
        loop {
            match reader.next_event() {
                None | Some(Err(mcap::McapError::UnexpectedEof)) => return Err(truncated()),
                Some(Err(mcap::McapError::RecordTooLarge { len, .. })) => {
                    return Err(BagError::other(
                        path,
                        format!("the MCAP header record is implausibly long ({len} bytes)"),
                    ))
                }
                Some(Err(e)) => return Err(BagError::mcap(path, "header record", e)),
                Some(Ok(LinearReadEvent::ReadRequest(want))) => {
                    let got = self
                        .file
                        .read(reader.insert(want))
                        .map_err(|e| BagError::io(path, "cannot read", e))?;
                    reader.notify_read(got);
                }
                Some(Ok(LinearReadEvent::Record {
                    opcode: op::HEADER,
                    data,
                })) => {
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
