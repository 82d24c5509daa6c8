//! Bad input: every case is a clear error naming the file and the problem,
//! never a panic.

mod common;

use common::*;
use lkmrl_bags::metadata::QosField;
use lkmrl_bags::qos::QosProfile;
use lkmrl_bags::{BagMetadata, BagReader, BagWriter, WriterOptions};
use std::collections::BTreeMap;
use std::path::Path;

fn good_bag(name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = tmp(name);
    let bag = sample_bag(&dir, "bag", 1, &WriterOptions::default());
    (dir, bag)
}

fn edit_metadata(bag: &Path, f: impl FnOnce(&mut BagMetadata)) {
    let mut m = BagMetadata::read(&bag.join("metadata.yaml")).unwrap();
    f(&mut m);
    m.write(bag).unwrap();
}

fn assert_err(path: &Path, needles: &[&str]) -> String {
    let e = err_text(BagReader::open(path));
    for n in needles {
        assert!(e.contains(n), "error {e:?} should mention {n:?}");
    }
    e
}

#[test]
fn missing_and_unparsable_metadata() {
    let (_d, bag) = good_bag("meta");
    let yaml = bag.join("metadata.yaml");
    let text = std::fs::read_to_string(&yaml).unwrap();
    std::fs::remove_file(&yaml).unwrap();
    assert_err(&bag, &["metadata.yaml is missing", &bag.to_string_lossy()]);
    std::fs::write(&yaml, "rosbag2_bagfile_information: [oops").unwrap();
    assert_err(&bag, &["invalid metadata.yaml", &yaml.to_string_lossy()]);
    std::fs::write(&yaml, text.replace("version: 9", "version: 42")).unwrap();
    assert_err(&bag, &["version 42 is not supported"]);
    std::fs::write(
        &yaml,
        text.replace("storage_identifier: mcap", "storage_identifier: hdf5"),
    )
    .unwrap();
    assert_err(&bag, &["storage_identifier \"hdf5\""]);
    std::fs::write(&yaml, text.replace("  message_count: ", "  msg_count: ")).unwrap();
    assert_err(&bag, &["invalid metadata.yaml", "message_count"]);
}

#[test]
fn inconsistent_metadata() {
    let (_d, bag) = good_bag("inconsistent");
    let yaml = bag.join("metadata.yaml");
    let original = std::fs::read_to_string(&yaml).unwrap();
    let restore = || std::fs::write(&yaml, &original).unwrap();

    edit_metadata(&bag, |m| m.topics_with_message_count[0].message_count += 1);
    assert_err(&bag, &["inconsistent", TOPIC_OBSERVATION, "messages"]);
    restore();
    edit_metadata(&bag, |m| {
        m.topics_with_message_count[0]
            .topic_metadata
            .offered_qos_profiles = QosField::List(vec![QosProfile::best_effort(5)])
    });
    assert_err(
        &bag,
        &[
            "inconsistent",
            "offered_qos_profiles differ",
            "rosbags would read no messages",
        ],
    );
    restore();
    edit_metadata(&bag, |m| {
        m.topics_with_message_count[0].topic_metadata.type_name = "lkmrl_msgs/msg/Other".into()
    });
    assert_err(&bag, &["has type lkmrl_msgs/msg/Other in metadata.yaml"]);
    restore();
    edit_metadata(&bag, |m| {
        m.topics_with_message_count.remove(1);
    });
    assert_err(&bag, &["is in the storage but not in metadata.yaml"]);
    restore();
    edit_metadata(&bag, |m| m.relative_file_paths = vec!["gone_0.mcap".into()]);
    assert_err(&bag, &["gone_0.mcap", "does not exist"]);
    restore();
    edit_metadata(&bag, |m| m.message_count = 3);
    assert_err(&bag, &["message_count is 3"]);
    restore();
    edit_metadata(&bag, |m| {
        m.topics_with_message_count[0]
            .topic_metadata
            .serialization_format = "json".into()
    });
    assert_err(&bag, &["\"json\"", "only \"cdr\""]);
    restore();
    // A v8 metadata.yaml (QoS as a YAML string with integer enums) is fine.
    edit_metadata(&bag, |m| {
        m.version = 8;
        for t in &mut m.topics_with_message_count {
            t.topic_metadata.offered_qos_profiles = QosField::Text(
                "- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n  deadline: {sec: 9223372036, nsec: 854775807}\n  lifespan: {sec: 9223372036, nsec: 854775807}\n  liveliness: 1\n  liveliness_lease_duration: {sec: 9223372036, nsec: 854775807}\n  avoid_ros_namespace_conventions: false".into(),
            );
        }
    });
    BagReader::open(&bag).unwrap();
}

#[test]
fn rosbag2_compression_is_refused() {
    let (_d, bag) = good_bag("compression");
    for (mode, format) in [("file", "zstd"), ("message", "zstd"), ("FILE", "lz4")] {
        edit_metadata(&bag, |m| {
            m.compression_mode = mode.into();
            m.compression_format = format.into();
        });
        assert_err(
            &bag,
            &[
                &mode.to_ascii_lowercase(),
                format,
                "compression",
                "not supported",
                "metadata.yaml",
            ],
        );
    }
    // A zstd-compressed storage file opened directly.
    let z = bag.join("x.mcap.zstd");
    std::fs::write(&z, [0x28, 0xb5, 0x2f, 0xfd, 0, 0, 0, 0]).unwrap();
    assert_err(&z, &["zstd-compressed", "not supported"]);
}

#[test]
fn truncated_and_garbage_files() {
    let (dir, bag) = good_bag("truncated");
    let mcap = mcap_file(&bag);
    let bytes = std::fs::read(&mcap).unwrap();
    for cut in [
        0usize,
        5,
        8,
        30,
        bytes.len() / 2,
        bytes.len() - 9,
        bytes.len() - 1,
    ] {
        let f = dir.join(format!("cut{cut}.mcap"));
        std::fs::write(&f, &bytes[..cut]).unwrap();
        let e = err_text(BagReader::open(&f));
        assert!(e.contains(&*f.to_string_lossy()), "{e}");
        assert!(e.contains("truncated") || e.contains("MCAP"), "{cut}: {e}");
        // recover never panics; it salvages what is there (maybe nothing).
        let out = dir.join(format!("rec{cut}"));
        match lkmrl_bags::recover::recover(&f, Some(&out), true, &WriterOptions::default(), |_| {})
        {
            Ok(r) => assert!(r.messages <= 4 * 200),
            Err(e) => assert!(e.to_string().contains(&*f.to_string_lossy()), "{e}"),
        }
    }
    // The truncated copy inside a bag directory: the metadata is fine but the file is not.
    std::fs::write(&mcap, &bytes[..bytes.len() / 2]).unwrap();
    assert_err(&bag, &["truncated", &mcap.to_string_lossy(), "recover"]);

    let g = dir.join("garbage.mcap");
    std::fs::write(&g, b"this is not an mcap file at all").unwrap();
    assert_err(&g, &["MCAP magic", "garbage.mcap"]);
    let g = dir.join("garbage.db3");
    std::fs::write(&g, b"SQLite format 3\0 but then nothing useful").unwrap();
    assert_err(&g, &["garbage.db3", "sqlite3"]);
    let g = dir.join("notes.txt");
    std::fs::write(&g, b"hello").unwrap();
    assert_err(&g, &["not a rosbag2 bag", "notes.txt"]);
    assert_err(&dir.join("nonexistent"), &["nonexistent", "cannot open"]);
    // An SQLite database that is not a rosbag2 one.
    let db = dir.join("other.db3");
    rusqlite::Connection::open(&db)
        .unwrap()
        .execute_batch("CREATE TABLE t(x INTEGER);")
        .unwrap();
    assert_err(&db, &["no `topics` table", "other.db3"]);
}

/// Writes an MCAP file with the mcap crate directly (profile, schema-less
/// channels, encodings a rosbag2 writer never produces).
fn raw_mcap(path: &Path, profile: &str, schema: bool, encoding: &str, type_name: &str) {
    let f = std::fs::File::create(path).unwrap();
    let mut w = mcap::WriteOptions::new()
        .profile(profile)
        .create(std::io::BufWriter::new(f))
        .unwrap();
    let sid = if schema {
        w.add_schema(type_name, "ros2msg", b"int32 x\n").unwrap()
    } else {
        0
    };
    let mut meta = BTreeMap::new();
    meta.insert("offered_qos_profiles".to_string(), "[]".to_string());
    let cid = w.add_channel(sid, "/x", encoding, &meta).unwrap();
    w.write_to_known_channel(
        &mcap::records::MessageHeader {
            channel_id: cid,
            sequence: 0,
            log_time: 1,
            publish_time: 1,
        },
        &[0, 1, 0, 0, 7, 0, 0, 0],
    )
    .unwrap();
    w.finish().unwrap();
}

#[test]
fn schemaless_foreign_and_unknown_channels() {
    let dir = tmp("channels");
    let f = dir.join("noschema.mcap");
    raw_mcap(&f, "ros2", false, "cdr", "pkg/msg/X");
    assert_err(&f, &["has no schema", "/x", "noschema.mcap"]);

    let f = dir.join("profile.mcap");
    raw_mcap(&f, "", true, "cdr", "pkg/msg/X");
    assert_err(&f, &["profile is \"\"", "expected \"ros2\""]);

    let f = dir.join("json.mcap");
    raw_mcap(&f, "ros2", true, "json", "pkg/msg/X");
    assert_err(&f, &["\"json\"", "only \"cdr\""]);

    // An unknown type opens and streams (info/play work) but does not decode.
    let f = dir.join("unknown.mcap");
    raw_mcap(&f, "ros2", true, "cdr", "other_msgs/msg/Thing");
    let r = BagReader::open(&f).unwrap();
    assert_eq!(r.message_count(), 1);
    let e = err_text(r.require_known_types());
    assert!(
        e.contains("other_msgs/msg/Thing") && e.contains("cannot decode"),
        "{e}"
    );
    let c = r.connections()[0].clone();
    let e = err_text(r.decode::<lkmrl_msgs::Observation>(&c, &[0, 1, 0, 0], 0));
    assert!(
        e.contains("is not the expected lkmrl_msgs/msg/Observation"),
        "{e}"
    );
}

#[test]
fn undecodable_payload_and_writer_misuse() {
    let dir = tmp("payload");
    let bag = dir.join("b");
    let mut w = BagWriter::create(&bag, &WriterOptions::default()).unwrap();
    let t = w
        .add_typed_topic::<lkmrl_msgs::Observation>(TOPIC_OBSERVATION, &[])
        .unwrap();
    w.write_raw(t, 5, 5, &[0, 1, 0, 0, 1, 2]).unwrap(); // truncated body
    let e = err_text(w.add_typed_topic::<lkmrl_msgs::ControlCommand>(TOPIC_OBSERVATION, &[]));
    assert!(e.contains("already added with type"), "{e}");
    w.finish().unwrap();
    let e = err_text(BagWriter::create(&bag, &WriterOptions::default()));
    assert!(e.contains("already exists"), "{e}");

    let r = BagReader::open(&bag).unwrap();
    // Empty QoS list: "[]" in the channel, [] in metadata.yaml, consistent.
    assert!(r.connections()[0].offered_qos_profiles.is_empty());
    let m = &r.read_all(None).unwrap()[0];
    let e = err_text(r.decode::<lkmrl_msgs::Observation>(&r.connections()[0], &m.data, 0));
    assert!(
        e.contains("does not decode") && e.contains(TOPIC_OBSERVATION),
        "{e}"
    );
}
