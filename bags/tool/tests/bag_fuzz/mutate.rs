//! The corpus: real bags (our writer's MCAP output of synthesized episodes,
//! and the same content in rosbag2's sqlite3 storage) and the mutations
//! that turn them into fuzz cases.
//!
//! MCAP mutations know the record layout (`McapLayout`): every record's
//! opcode and length field, and the fields inside the records a rosbag2
//! file holds (string, map and data lengths, ids, counts, CRCs, times,
//! chunk sizes and offsets), also inside uncompressed chunks. sqlite3
//! mutations work on the file's bytes (page boundaries, header fields) or
//! through SQL on the tables rosbag2 reads.

use rand::Rng;
use std::path::{Path, PathBuf};

/// A storage format of the seed bags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Mcap,
    Sqlite3,
}

/// The kinds of mutation, in report order.
pub const KINDS: [&str; 10] = [
    "flip",
    "truncate",
    "truncate-at-boundary",
    "crc",
    "length",
    "id",
    "count",
    "time",
    "sqlite-values",
    "metadata",
];

/// Cases per kind for each seed bag of a format (MCAP has three seeds).
pub fn plan(format: Format) -> &'static [(&'static str, u32)] {
    match format {
        Format::Mcap => &[
            ("flip", 400),
            ("truncate", 200),
            ("truncate-at-boundary", 250),
            ("crc", 150),
            ("length", 400),
            ("id", 250),
            ("count", 200),
            ("time", 150),
            ("metadata", 300),
        ],
        Format::Sqlite3 => &[
            ("flip", 1100),
            ("truncate", 300),
            ("truncate-at-boundary", 300),
            ("length", 300),
            ("id", 450),
            ("sqlite-values", 450),
            ("metadata", 300),
        ],
    }
}

/// The entry point an expectation is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Entry {
    Info,
    Play,
}

/// A spot check of one case: what an entry point must answer.
#[derive(Debug, Clone, Copy)]
pub enum Expect {
    /// An error whose text contains this (case-insensitive).
    ErrorMentions(Entry, &'static str),
    /// Any error.
    Error(Entry),
    /// Success with every message of the seed.
    AllMessages(Entry),
    /// An error, or success with every message of the seed.
    ErrorOrAllMessages(Entry),
}

/// A seed bag: a bag directory with its storage file.
pub struct Seed {
    pub name: &'static str,
    pub format: Format,
    pub file_name: String,
    pub bytes: Vec<u8>,
    pub yaml: String,
    pub messages: u64,
    /// MCAP: the record layout; sqlite3: empty.
    pub layout: McapLayout,
}

impl Seed {
    pub fn load(name: &'static str, format: Format, dir: &Path, messages: u64) -> Seed {
        let storage = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|x| x == "mcap" || x == "db3"))
            .expect("a storage file");
        let bytes = std::fs::read(&storage).unwrap();
        let layout = match format {
            Format::Mcap => McapLayout::of(&bytes),
            Format::Sqlite3 => McapLayout::default(),
        };
        Seed {
            name,
            format,
            file_name: storage.file_name().unwrap().to_string_lossy().into_owned(),
            yaml: std::fs::read_to_string(dir.join("metadata.yaml")).unwrap(),
            bytes,
            messages,
            layout,
        }
    }
}

/// A materialised case.
pub struct Case {
    /// What the entry points open: the bag directory or its storage file.
    pub target: PathBuf,
    /// Where in the file the mutation is (bytes; metadata: the line).
    pub offset: u64,
    /// What was done, for failure messages.
    pub note: String,
    pub expect: Vec<Expect>,
}

// ------------------------------------------------------------ MCAP layout

/// What a field of an MCAP record holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    /// A record's length (u64 after the opcode).
    RecordLen,
    /// A string's or byte array's u32 length prefix.
    StrLen,
    /// A map's or array's u32 byte-length prefix.
    MapLen,
    /// A size or file offset (chunk sizes, summary offsets, index offsets).
    Size,
    /// A schema or channel id (or a summary group opcode).
    Id,
    /// A count or sequence number.
    Count,
    Crc,
    Time,
}

/// A field in the file.
#[derive(Debug, Clone, Copy)]
pub struct Loc {
    pub at: usize,
    pub width: usize,
    pub field: Field,
    /// Opcode of the record holding it.
    pub opcode: u8,
}

/// Records and fields of an MCAP file.
#[derive(Debug, Clone, Default)]
pub struct McapLayout {
    /// Offsets where a record starts or ends (top level and inside
    /// uncompressed chunks), the magic's end and the file's end.
    pub boundaries: Vec<usize>,
    pub fields: Vec<Loc>,
    /// The records region of every chunk (compressed or not).
    pub chunk_data: Vec<(usize, usize)>,
}

const OP_FOOTER: u8 = 0x02;
const OP_CHUNK: u8 = 0x06;

/// Reads fields of one record body.
struct Cursor<'a> {
    b: &'a [u8],
    pos: usize,
    end: usize,
    opcode: u8,
    fields: &'a mut Vec<Loc>,
}

impl Cursor<'_> {
    fn fixed(&mut self, width: usize, field: Field) -> Option<u64> {
        let end = self.pos.checked_add(width).filter(|&e| e <= self.end)?;
        let mut v = [0u8; 8];
        v[..width].copy_from_slice(&self.b[self.pos..end]);
        self.fields.push(Loc {
            at: self.pos,
            width,
            field,
            opcode: self.opcode,
        });
        self.pos = end;
        Some(u64::from_le_bytes(v))
    }

    /// Skips `n` bytes; the position after them.
    fn skip(&mut self, n: u64) -> Option<usize> {
        self.pos = usize::try_from(n)
            .ok()
            .and_then(|n| self.pos.checked_add(n))
            .filter(|&e| e <= self.end)?;
        Some(self.pos)
    }

    /// A u32-length-prefixed string (or byte array); its bytes.
    fn string(&mut self) -> Option<&[u8]> {
        let n = self.fixed(4, Field::StrLen)?;
        let start = self.pos;
        let end = self.skip(n)?;
        Some(&self.b[start..end])
    }

    /// A u32-byte-length-prefixed map or array whose entries `entry` reads.
    fn map(&mut self, mut entry: impl FnMut(&mut Self) -> Option<()>) -> Option<()> {
        let n = self.fixed(4, Field::MapLen)?;
        let start = self.pos;
        let map_end = usize::try_from(n)
            .ok()
            .and_then(|n| start.checked_add(n))
            .filter(|&e| e <= self.end)?;
        let outer_end = std::mem::replace(&mut self.end, map_end);
        while self.pos < map_end {
            if entry(self).is_none() {
                break;
            }
        }
        self.end = outer_end;
        self.pos = map_end;
        Some(())
    }
}

impl McapLayout {
    pub fn of(bytes: &[u8]) -> McapLayout {
        let mut l = McapLayout {
            boundaries: vec![0, 8],
            ..Default::default()
        };
        l.walk(bytes, 8, bytes.len().saturating_sub(8));
        l.boundaries.push(bytes.len());
        l.boundaries.sort_unstable();
        l.boundaries.dedup();
        l
    }

    fn walk(&mut self, b: &[u8], mut pos: usize, end: usize) {
        while pos + 9 <= end {
            self.boundaries.push(pos);
            let opcode = b[pos];
            let len = u64::from_le_bytes(b[pos + 1..pos + 9].try_into().unwrap());
            self.fields.push(Loc {
                at: pos + 1,
                width: 8,
                field: Field::RecordLen,
                opcode,
            });
            let body = pos + 9;
            let Some(body_end) = usize::try_from(len)
                .ok()
                .and_then(|l| body.checked_add(l))
                .filter(|&e| e <= end)
            else {
                return;
            };
            self.record(b, opcode, body, body_end);
            pos = body_end;
            self.boundaries.push(pos);
            if opcode == OP_FOOTER {
                return;
            }
        }
    }

    fn record(&mut self, b: &[u8], opcode: u8, pos: usize, end: usize) {
        use Field::*;
        let mut fields = Vec::new();
        let mut c = Cursor {
            b,
            pos,
            end,
            opcode,
            fields: &mut fields,
        };
        let mut inner: Option<(usize, usize, bool)> = None;
        let _ = (|| -> Option<()> {
            match opcode {
                0x01 => {
                    c.string()?;
                    c.string()?;
                }
                OP_FOOTER => {
                    c.fixed(8, Size)?;
                    c.fixed(8, Size)?;
                    c.fixed(4, Crc)?;
                }
                0x03 => {
                    c.fixed(2, Id)?;
                    c.string()?;
                    c.string()?;
                    c.string()?;
                }
                0x04 => {
                    c.fixed(2, Id)?;
                    c.fixed(2, Id)?;
                    c.string()?;
                    c.string()?;
                    c.map(|c| {
                        c.string()?;
                        c.string().map(|_| ())
                    })?;
                }
                0x05 => {
                    c.fixed(2, Id)?;
                    c.fixed(4, Count)?;
                    c.fixed(8, Time)?;
                    c.fixed(8, Time)?;
                }
                OP_CHUNK => {
                    c.fixed(8, Time)?;
                    c.fixed(8, Time)?;
                    c.fixed(8, Size)?;
                    c.fixed(4, Crc)?;
                    let uncompressed = c.string()?.is_empty();
                    let n = c.fixed(8, Size)?;
                    let start = c.pos;
                    let stop = c.skip(n)?;
                    inner = Some((start, stop, uncompressed));
                }
                0x07 => {
                    c.fixed(2, Id)?;
                    c.map(|c| {
                        c.fixed(8, Time)?;
                        c.fixed(8, Size).map(|_| ())
                    })?;
                }
                0x08 => {
                    c.fixed(8, Time)?;
                    c.fixed(8, Time)?;
                    c.fixed(8, Size)?;
                    c.fixed(8, Size)?;
                    c.map(|c| {
                        c.fixed(2, Id)?;
                        c.fixed(8, Size).map(|_| ())
                    })?;
                    c.fixed(8, Size)?;
                    c.string()?;
                    c.fixed(8, Size)?;
                    c.fixed(8, Size)?;
                }
                0x0B => {
                    c.fixed(8, Count)?;
                    c.fixed(2, Count)?;
                    for _ in 0..4 {
                        c.fixed(4, Count)?;
                    }
                    c.fixed(8, Time)?;
                    c.fixed(8, Time)?;
                    c.map(|c| {
                        c.fixed(2, Id)?;
                        c.fixed(8, Count).map(|_| ())
                    })?;
                }
                0x0C => {
                    c.string()?;
                    c.map(|c| {
                        c.string()?;
                        c.string().map(|_| ())
                    })?;
                }
                0x0D => {
                    c.fixed(8, Size)?;
                    c.fixed(8, Size)?;
                    c.string()?;
                }
                0x0E => {
                    c.fixed(1, Id)?;
                    c.fixed(8, Size)?;
                    c.fixed(8, Size)?;
                }
                0x0F => {
                    c.fixed(4, Crc)?;
                }
                _ => {}
            }
            Some(())
        })();
        self.fields.extend(fields);
        if let Some((start, stop, uncompressed)) = inner {
            self.chunk_data.push((start, stop));
            if uncompressed {
                self.walk(b, start, stop);
            }
        }
    }

    fn pick(&self, rng: &mut impl Rng, keep: impl Fn(&Loc) -> bool) -> Option<Loc> {
        let candidates: Vec<&Loc> = self.fields.iter().filter(|l| keep(l)).collect();
        (!candidates.is_empty()).then(|| *candidates[rng.random_range(0..candidates.len())])
    }
}

fn read_field(b: &[u8], l: &Loc) -> u64 {
    let mut v = [0u8; 8];
    v[..l.width].copy_from_slice(&b[l.at..l.at + l.width]);
    u64::from_le_bytes(v)
}

fn write_field(b: &mut [u8], l: &Loc, value: u64) {
    b[l.at..l.at + l.width].copy_from_slice(&value.to_le_bytes()[..l.width]);
}

/// A value for a length or size field: huge, off by one, zero, the file size.
fn length_value(rng: &mut impl Rng, orig: u64, width: usize, file_len: usize) -> u64 {
    let max = if width == 8 {
        u64::MAX
    } else {
        (1u64 << (8 * width)) - 1
    };
    let choices = [
        max,
        max - 8,
        max / 2 + 1,
        1 << 40,
        1 << 32,
        1 << 31,
        1 << 30,
        file_len as u64,
        file_len as u64 + 1,
        orig.wrapping_add(1),
        orig.wrapping_sub(1),
        orig.wrapping_mul(2).wrapping_add(1),
        orig.wrapping_add(1 << 30),
        0,
        rng.random::<u64>(),
    ];
    choices[rng.random_range(0..choices.len())] & max
}

fn some_value(rng: &mut impl Rng, orig: u64, width: usize) -> u64 {
    let max = if width == 8 {
        u64::MAX
    } else {
        (1u64 << (8 * width)) - 1
    };
    let choices = [
        0,
        max,
        1 << 40,
        i64::MAX as u64,
        orig.wrapping_add(1),
        orig.wrapping_sub(1),
        orig ^ (1 << rng.random_range(0..8 * width as u32)),
        orig.wrapping_sub(1_000_000_000_000_000_000),
        orig.wrapping_add(1_000_000_000_000_000),
        rng.random::<u64>(),
    ];
    choices[rng.random_range(0..choices.len())] & max
}

// ------------------------------------------------------------ cases

/// Writes the case for `seed` mutated by `kind` into `dir` (a new bag
/// directory) and returns what to open.
pub fn make_case(seed: &Seed, kind: &'static str, rng: &mut impl Rng, dir: &Path) -> Case {
    std::fs::create_dir_all(dir).unwrap();
    let storage = dir.join(&seed.file_name);
    let mut yaml = seed.yaml.clone();
    let mut bytes = seed.bytes.clone();
    // Storage mutations open the bare file half of the time (no
    // metadata.yaml to cross-check it against).
    let mut bare = rng.random_bool(0.5);
    let mut expect = Vec::new();
    let (offset, note) = match (seed.format, kind) {
        (_, "none") => (0, "unmutated".into()),
        (_, "flip") => flip(&mut bytes, rng),
        (_, "truncate") => {
            let cut = rng.random_range(0..bytes.len());
            bytes.truncate(cut);
            if seed.format == Format::Mcap {
                expect.push(Expect::ErrorMentions(Entry::Info, "truncated"));
            }
            (cut as u64, format!("cut at {cut}"))
        }
        (Format::Mcap, "truncate-at-boundary") => {
            let b = seed.layout.boundaries[rng.random_range(0..seed.layout.boundaries.len())];
            let delta: i64 = [-1, 0, 0, 1, 9, 17][rng.random_range(0..6)];
            let cut = (b as i64 + delta).clamp(0, bytes.len() as i64 - 1) as usize;
            bytes.truncate(cut);
            expect.push(Expect::ErrorMentions(Entry::Info, "truncated"));
            (
                cut as u64,
                format!("cut at {cut} (record boundary {b} {delta:+})"),
            )
        }
        (Format::Sqlite3, "truncate-at-boundary") => {
            let page = sqlite_page_size(&seed.bytes);
            let pages = bytes.len() / page;
            let k = rng.random_range(0..pages.max(1));
            let cut = (k * page + [0, 0, 1, 100][rng.random_range(0..4)]).min(bytes.len() - 1);
            bytes.truncate(cut);
            (
                cut as u64,
                format!("cut at {cut} (page {k} of {page} bytes)"),
            )
        }
        (Format::Mcap, "crc") => mcap_crc(seed, &mut bytes, rng, &mut expect),
        (Format::Mcap, "length") => mcap_field(seed, &mut bytes, rng, kind, |l| {
            matches!(
                l.field,
                Field::RecordLen | Field::StrLen | Field::MapLen | Field::Size
            )
        }),
        (Format::Mcap, "id") => mcap_field(seed, &mut bytes, rng, kind, |l| l.field == Field::Id),
        (Format::Mcap, "count") => {
            mcap_field(seed, &mut bytes, rng, kind, |l| l.field == Field::Count)
        }
        (Format::Mcap, "time") => {
            mcap_field(seed, &mut bytes, rng, kind, |l| l.field == Field::Time)
        }
        (Format::Sqlite3, "length") => sqlite_length(&mut bytes, rng),
        (Format::Sqlite3, "id" | "sqlite-values") => {
            std::fs::write(&storage, &bytes).unwrap();
            let (offset, note, e) = if kind == "id" {
                sqlite_ids(&storage, seed.messages, rng)
            } else {
                sqlite_values(&storage, seed.messages, rng)
            };
            expect.extend(e);
            bytes = std::fs::read(&storage).unwrap();
            (offset, note)
        }
        (_, "metadata") => {
            bare = false;
            let (offset, note, keep_storage) = metadata(seed, &mut yaml, rng, &mut expect);
            if !keep_storage {
                bytes.clear();
            }
            (offset, note)
        }
        other => panic!("no mutation {other:?}"),
    };
    if kind == "metadata" && bytes.is_empty() {
        let _ = std::fs::remove_file(&storage);
    } else {
        std::fs::write(&storage, &bytes).unwrap();
    }
    std::fs::write(dir.join("metadata.yaml"), &yaml).unwrap();
    Case {
        target: if bare { storage } else { dir.to_path_buf() },
        offset,
        note,
        expect,
    }
}

/// 1–8 random bytes changed, or a burst of up to 16 consecutive ones.
fn flip(bytes: &mut [u8], rng: &mut impl Rng) -> (u64, String) {
    let first = rng.random_range(0..bytes.len());
    if rng.random_bool(0.25) {
        let n = rng.random_range(1..=16).min(bytes.len() - first);
        rng.fill_bytes(&mut bytes[first..first + n]);
        return (first as u64, format!("{n} random bytes at {first}"));
    }
    let n = rng.random_range(1..=8);
    let mut at = vec![first];
    at.extend((1..n).map(|_| rng.random_range(0..bytes.len())));
    for &i in &at {
        bytes[i] ^= rng.random_range(1..=255u8);
    }
    (first as u64, format!("bytes changed at {at:?}"))
}

fn mcap_field(
    seed: &Seed,
    bytes: &mut [u8],
    rng: &mut impl Rng,
    kind: &str,
    keep: impl Fn(&Loc) -> bool,
) -> (u64, String) {
    let Some(l) = seed.layout.pick(rng, keep) else {
        return flip(bytes, rng);
    };
    let orig = read_field(bytes, &l);
    let value = match l.field {
        Field::RecordLen | Field::StrLen | Field::MapLen | Field::Size => {
            length_value(rng, orig, l.width, bytes.len())
        }
        Field::Id => {
            let ids: Vec<u64> = seed
                .layout
                .fields
                .iter()
                .filter(|f| f.field == Field::Id && f.width == 2)
                .map(|f| read_field(&seed.bytes, f))
                .collect();
            match rng.random_range(0..4) {
                0 => ids[rng.random_range(0..ids.len())],
                1 => [0, 0xFFFF, 1, 2, 3, 4, 5][rng.random_range(0..7)],
                _ => some_value(rng, orig, l.width),
            }
        }
        _ => some_value(rng, orig, l.width),
    };
    write_field(bytes, &l, value);
    (
        l.at as u64,
        format!(
            "{kind}: {:?} field of record 0x{:02x} at {}: {orig} -> {value}",
            l.field, l.opcode, l.at
        ),
    )
}

fn mcap_crc(
    seed: &Seed,
    bytes: &mut [u8],
    rng: &mut impl Rng,
    expect: &mut Vec<Expect>,
) -> (u64, String) {
    let crc = seed.layout.pick(rng, |l| {
        l.field == Field::Crc && read_field(&seed.bytes, l) != 0
    });
    match crc {
        Some(l) if rng.random_bool(0.5) || seed.layout.chunk_data.is_empty() => {
            let orig = read_field(bytes, &l);
            let value = orig ^ (1 << rng.random_range(0..32));
            write_field(bytes, &l, value);
            if l.opcode == OP_CHUNK {
                expect.push(Expect::ErrorMentions(Entry::Play, "crc"));
            }
            (
                l.at as u64,
                format!(
                    "CRC of record 0x{:02x} at {}: {orig:08x} -> {value:08x}",
                    l.opcode, l.at
                ),
            )
        }
        _ => {
            // A chunk's data changed, its CRC kept.
            let (start, stop) =
                seed.layout.chunk_data[rng.random_range(0..seed.layout.chunk_data.len())];
            let at = rng.random_range(start..stop);
            bytes[at] ^= rng.random_range(1..=255u8);
            // The last bytes of a compressed chunk can be the frame's
            // trailer (lz4 end mark and checksum, zstd checksum), which the
            // reader skips once the chunk's uncompressed size is reached: the
            // records are then intact, as their CRC proves, and reading them
            // all is correct. Anywhere else the change must be an error.
            let compressed = seed.name != "mcap-none";
            expect.push(if compressed && at + 8 >= stop {
                Expect::ErrorOrAllMessages(Entry::Play)
            } else {
                Expect::Error(Entry::Play)
            });
            (
                at as u64,
                format!("chunk data byte at {at} (chunk data {start}..{stop}), CRC kept"),
            )
        }
    }
}

// ------------------------------------------------------------ sqlite3

fn sqlite_page_size(bytes: &[u8]) -> usize {
    match u16::from_be_bytes([bytes[16], bytes[17]]) {
        1 => 65536,
        n => usize::from(n).max(512),
    }
}

/// Header fields that size the database (page size, page count, free
/// lists, reserved space, schema format, encoding) set to odd values.
fn sqlite_length(bytes: &mut [u8], rng: &mut impl Rng) -> (u64, String) {
    // (offset, width) of big-endian header fields.
    const FIELDS: [(usize, usize); 9] = [
        (16, 2),
        (20, 1),
        (21, 1),
        (28, 4),
        (32, 4),
        (36, 4),
        (44, 4),
        (52, 4),
        (56, 4),
    ];
    let (at, width) = FIELDS[rng.random_range(0..FIELDS.len())];
    let value: u64 = match rng.random_range(0..4) {
        0 => 0,
        1 => (1u64 << (8 * width)) - 1,
        2 => 1,
        _ => rng.random::<u64>() & ((1u64 << (8 * width)) - 1),
    };
    bytes[at..at + width].copy_from_slice(&value.to_be_bytes()[8 - width..]);
    (
        at as u64,
        format!("header field at {at} ({width} B) = {value}"),
    )
}

fn sql(path: &Path, statements: &str) {
    let db = rusqlite::Connection::open(path).unwrap();
    db.execute_batch(statements)
        .unwrap_or_else(|e| panic!("mutating {}: {e}: {statements}", path.display()));
}

/// Ids of topics and messages: huge, negative, zero, unknown, duplicated.
fn sqlite_ids(path: &Path, messages: u64, rng: &mut impl Rng) -> (u64, String, Vec<Expect>) {
    const IDS: [i64; 9] = [
        1 << 40,
        i64::MAX,
        i64::MIN,
        -1,
        0,
        1023,
        1024,
        65_536,
        1 << 32,
    ];
    let id = IDS[rng.random_range(0..IDS.len())];
    let topic = rng.random_range(1..=4);
    let (statements, expect) = match rng.random_range(0..5) {
        // The topic and its messages renumbered: a correct bag.
        0 | 1 => (
            format!(
                "UPDATE topics SET id = {id} WHERE id = {topic}; UPDATE messages SET topic_id = {id} WHERE topic_id = {topic};"
            ),
            if id >= 0 {
                vec![
                    Expect::AllMessages(Entry::Info),
                    Expect::AllMessages(Entry::Play),
                ]
            } else {
                vec![Expect::ErrorMentions(Entry::Info, "negative id")]
            },
        ),
        // The topic renumbered, its messages not.
        2 => (
            format!("UPDATE topics SET id = {id} WHERE id = {topic};"),
            vec![Expect::ErrorMentions(
                Entry::Info,
                if id < 0 { "negative id" } else { "not in the topics table" },
            )],
        ),
        // One message pointing elsewhere.
        3 => (
            format!(
                "UPDATE messages SET topic_id = {id} WHERE id = {};",
                rng.random_range(1..=messages)
            ),
            vec![Expect::Error(Entry::Info)],
        ),
        // Two topics with one id (a table without the primary key).
        _ => (
            format!(
                "CREATE TABLE t AS SELECT * FROM topics; DROP TABLE topics; ALTER TABLE t RENAME TO topics;
                 INSERT INTO topics SELECT id, name || '_twin', type, serialization_format, offered_qos_profiles, type_description_hash FROM topics WHERE id = {topic};"
            ),
            vec![Expect::ErrorMentions(Entry::Info, "listed for two topics")],
        ),
    };
    sql(path, &statements);
    (topic as u64, statements, expect)
}

/// Values of the tables' other columns: timestamps, payloads, names,
/// types, formats, QoS text, missing tables and columns, large values.
fn sqlite_values(path: &Path, messages: u64, rng: &mut impl Rng) -> (u64, String, Vec<Expect>) {
    let any = rng.random_range(1..=messages);
    // Copies a table without its NOT NULL constraints.
    let loose = |t: &str| {
        format!("CREATE TABLE loose AS SELECT * FROM {t}; DROP TABLE {t}; ALTER TABLE loose RENAME TO {t};")
    };
    let topic = rng.random_range(1..=4);
    let choices: [(String, Vec<Expect>); 22] = [
        (
            format!(
                "UPDATE messages SET timestamp = {} WHERE id = {any};",
                i64::MIN
            ),
            vec![],
        ),
        (
            format!("UPDATE messages SET timestamp = {};", i64::MAX),
            vec![],
        ),
        ("UPDATE messages SET timestamp = -timestamp;".into(), vec![]),
        (
            format!(
                "{} UPDATE messages SET data = NULL WHERE id = {any};",
                loose("messages")
            ),
            vec![Expect::Error(Entry::Play)],
        ),
        (
            format!("UPDATE messages SET data = 'text' WHERE id = {any};"),
            vec![Expect::Error(Entry::Play)],
        ),
        (
            format!("UPDATE messages SET data = 42 WHERE id = {any};"),
            vec![Expect::Error(Entry::Play)],
        ),
        (
            format!("UPDATE messages SET data = x'' WHERE id = {any};"),
            vec![],
        ),
        (
            format!("UPDATE messages SET data = zeroblob(8388608) WHERE id = {any};"),
            vec![],
        ),
        (
            format!(
                "{} UPDATE topics SET name = NULL WHERE id = {topic};",
                loose("topics")
            ),
            vec![Expect::Error(Entry::Info)],
        ),
        // TEXT affinity stores it as '42': a bag that lists an invalid topic
        // name, which play refuses.
        (
            format!("UPDATE topics SET name = 42 WHERE id = {topic};"),
            vec![Expect::Error(Entry::Play)],
        ),
        (
            format!("UPDATE topics SET name = printf('/%.1000000c', 'x') WHERE id = {topic};"),
            vec![],
        ),
        (
            format!("UPDATE topics SET type = '' WHERE id = {topic};"),
            vec![],
        ),
        (
            format!("UPDATE topics SET serialization_format = 'json' WHERE id = {topic};"),
            vec![Expect::ErrorMentions(Entry::Info, "json")],
        ),
        (
            format!("UPDATE topics SET offered_qos_profiles = '[{{' WHERE id = {topic};"),
            vec![Expect::ErrorMentions(Entry::Info, "offered_qos_profiles")],
        ),
        (
            format!("UPDATE topics SET offered_qos_profiles = '- history: 99' WHERE id = {topic};"),
            vec![Expect::Error(Entry::Info)],
        ),
        ("DROP TABLE message_definitions;".into(), vec![]),
        (
            "DROP TABLE topics;".into(),
            vec![Expect::ErrorMentions(Entry::Info, "no `topics` table")],
        ),
        (
            "DROP TABLE messages;".into(),
            vec![Expect::ErrorMentions(Entry::Info, "no `messages` table")],
        ),
        (
            format!(
                "{} UPDATE message_definitions SET encoded_message_definition = NULL;",
                loose("message_definitions")
            ),
            vec![Expect::Error(Entry::Info)],
        ),
        (
            "ALTER TABLE topics RENAME COLUMN name TO nom;".into(),
            vec![Expect::Error(Entry::Info)],
        ),
        (
            format!("DELETE FROM messages WHERE topic_id = {topic};"),
            vec![],
        ),
        (
            "ALTER TABLE topics DROP COLUMN offered_qos_profiles;".into(),
            vec![],
        ),
    ];
    let i = rng.random_range(0..choices.len());
    let (statements, expect) = choices[i].clone();
    sql(path, &statements);
    (i as u64, statements, expect)
}

// ------------------------------------------------------------ metadata.yaml

/// `text` with the value of every `key:` line set to `value`.
fn replace_value(text: &str, key: &str, value: &str) -> String {
    text.lines()
        .map(|l| match l.split_once(':') {
            Some((k, _)) if k.trim().trim_start_matches("- ") == key => format!("{k}: {value}"),
            _ => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// metadata.yaml broken: invalid YAML, wrong types, huge counts, missing
/// keys, wrong storage identifier, a listed file missing, deep nesting,
/// alias bombs, duplicate keys. Returns (line, what, keep the storage file).
fn metadata(
    seed: &Seed,
    yaml: &mut String,
    rng: &mut impl Rng,
    expect: &mut Vec<Expect>,
) -> (u64, String, bool) {
    let lines: Vec<String> = yaml.lines().map(String::from).collect();
    let line = rng.random_range(0..lines.len());
    let mut keep_storage = true;
    let other_storage = match seed.format {
        Format::Mcap => "sqlite3",
        Format::Sqlite3 => "mcap",
    };
    let (text, note) = match rng.random_range(0..16) {
        0 => {
            let cut = rng.random_range(0..yaml.len());
            (yaml[..cut].to_string(), format!("text cut at byte {cut}"))
        }
        1 => {
            let at = rng.random_range(0..yaml.len());
            let junk = [
                "[",
                "{",
                ": :",
                "\t",
                "&",
                "*x",
                "- ",
                "'",
                "\"",
                "%YAML 9\n",
                "!!binary ",
                "\0",
            ][rng.random_range(0..12)];
            (
                format!("{}{junk}{}", &yaml[..at], &yaml[at..]),
                format!("{junk:?} inserted at byte {at}"),
            )
        }
        2 => {
            let mut l = lines.clone();
            l.remove(line);
            (
                l.join("\n"),
                format!("line {line} removed: {:?}", lines[line]),
            )
        }
        3 => {
            let value = [
                "[1, 2]", "{a: b}", "'text'", "-1", "1.5e300", "~", "true", "0x10",
            ][rng.random_range(0..8)];
            let mut l = lines.clone();
            if let Some((k, _)) = l[line].split_once(':') {
                l[line] = format!("{k}: {value}");
            }
            (l.join("\n"), format!("line {line} value -> {value}"))
        }
        4 => {
            let value = [
                "18446744073709551615",
                "18446744073709551616",
                "99999999999999999999999",
                "0",
                "1",
            ][rng.random_range(0..5)];
            expect.push(Expect::Error(Entry::Info));
            (
                replace_value(yaml, "message_count", value),
                format!("every message_count -> {value}"),
            )
        }
        5 => {
            let value = ["hdf5", "''", other_storage, "MCAP", "[mcap]"][rng.random_range(0..5)];
            expect.push(Expect::ErrorMentions(Entry::Info, "storage_identifier"));
            (
                replace_value(yaml, "storage_identifier", value),
                format!("storage_identifier -> {value}"),
            )
        }
        6 => {
            expect.push(Expect::ErrorMentions(Entry::Info, "does not exist"));
            keep_storage = false;
            (
                yaml.clone(),
                format!("listed file missing: {} removed", seed.file_name),
            )
        }
        7 => {
            let name =
                ["gone_0.mcap", "../../etc/passwd", "", "/", "x/y/z.db3"][rng.random_range(0..5)];
            (
                yaml.replace(&seed.file_name, name),
                format!("relative_file_paths -> {name:?}"),
            )
        }
        8 => {
            // The same file listed twice: the counts double.
            let listed = format!("  - {}", seed.file_name);
            let text = yaml.replacen(&listed, &format!("{listed}\n{listed}"), 1);
            expect.push(Expect::Error(Entry::Info));
            (text, "storage file listed twice".into())
        }
        9 => {
            let value = ["0", "10", "999", "-1", "nine", "4294967296"][rng.random_range(0..6)];
            expect.push(Expect::Error(Entry::Info));
            (
                replace_value(yaml, "version", value),
                format!("version -> {value}"),
            )
        }
        10 => {
            expect.push(Expect::ErrorMentions(Entry::Info, "compression"));
            (
                replace_value(
                    &replace_value(yaml, "compression_mode", "file"),
                    "compression_format",
                    "zstd",
                ),
                "compression_mode file, compression_format zstd".into(),
            )
        }
        11 => {
            // An alias bomb under custom_data (a billion laughs if expanded).
            let mut bomb =
                String::from("\nbomb0: &b0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol]\n");
            for i in 1..10 {
                let prev = format!("*b{}", i - 1);
                bomb.push_str(&format!(
                    "bomb{i}: &b{i} [{}]\n",
                    [prev.as_str(); 10].join(", ")
                ));
            }
            (format!("{yaml}{bomb}"), "alias bomb appended".into())
        }
        12 => {
            let depth = rng.random_range(100..20_000);
            (
                format!(
                    "{yaml}\nnested: {}{}\n",
                    "[".repeat(depth),
                    "]".repeat(depth)
                ),
                format!("nesting {depth} deep appended"),
            )
        }
        13 => {
            let l = &lines[line];
            (
                format!("{yaml}\n{l}\n"),
                format!("line {line} repeated at the end: {l:?}"),
            )
        }
        14 => {
            let value = [
                "depth: 18446744073709551615",
                "reliability: 99",
                "history: bogus",
                "depth: -5",
                "deadline: {sec: 1e300, nsec: x}",
            ][rng.random_range(0..5)];
            let (k, v) = value.split_once(": ").unwrap();
            (replace_value(yaml, k, v), format!("every {k} -> {v}"))
        }
        _ => {
            let value = ["lkmrl_msgs/msg/Other", "''", "a/b/c/d", "[x]"][rng.random_range(0..4)];
            let mut l = lines.clone();
            let types: Vec<usize> = (0..l.len())
                .filter(|&i| l[i].trim_start().starts_with("type:"))
                .collect();
            let i = types[rng.random_range(0..types.len())];
            let (k, _) = l[i].split_once(':').unwrap();
            l[i] = format!("{k}: {value}");
            (l.join("\n"), format!("line {i} type -> {value}"))
        }
    };
    *yaml = text;
    (line as u64, note, keep_storage)
}
