//! Writing and reading back: bag directories, bare .mcap files, sqlite3
//! storage, compression variants, topic filters, recovery of a truncated
//! recording.

mod common;

use common::*;
use lkmrl_bags::qos::QosProfile;
use lkmrl_bags::{BagReader, BagWriter, ChunkCompression, StorageKind, WriterOptions};
use lkmrl_msgs::{Header, Observation, RosMessage, Time};

fn obs(i: u32) -> Observation {
    let v: [f32; 12] = std::array::from_fn(|k| i as f32 * 0.5 + k as f32);
    Observation::from_values(
        Header::new(Time::from_nanos(i as i64 * 50_000_000), "road"),
        1,
        i,
        &v,
    )
}

#[test]
fn typed_messages_roundtrip_every_compression() {
    let dir = tmp("roundtrip");
    for (i, c) in [
        ChunkCompression::None,
        ChunkCompression::Zstd,
        ChunkCompression::Lz4,
    ]
    .into_iter()
    .enumerate()
    {
        let bag = dir.join(format!("bag{i}"));
        let opts = WriterOptions {
            compression: c,
            chunk_size: 4096, // many chunks
            ..Default::default()
        };
        let mut w = BagWriter::create(&bag, &opts).unwrap();
        let t = w
            .add_typed_topic::<Observation>(TOPIC_OBSERVATION, &[QosProfile::reliable(10)])
            .unwrap();
        for k in 0..1000 {
            w.write_msg(t, 1_000 + k as u64 * 10, &obs(k)).unwrap();
        }
        let meta = w.finish().unwrap();
        assert_eq!(meta.message_count, 1000);
        assert_eq!(meta.duration.nanoseconds, 9990);

        for path in [bag.clone(), mcap_file(&bag)] {
            let r = BagReader::open(&path).unwrap();
            assert_eq!(r.storage(), StorageKind::Mcap);
            assert_eq!(r.message_count(), 1000);
            assert_eq!(r.time_range(), Some((1000, 10_990)));
            let c = r.connection(TOPIC_OBSERVATION).unwrap();
            assert_eq!(c.type_name, Observation::ROS_TYPE);
            assert_eq!(c.offered_qos_profiles, vec![QosProfile::reliable(10)]);
            assert_eq!(c.schema.as_ref().unwrap().text, Observation::SCHEMA);
            let msgs = r.read_all(None).unwrap();
            for (k, m) in msgs.iter().enumerate() {
                let o: Observation = r.decode(c, &m.data, k as u64).unwrap();
                assert_eq!(o, obs(k as u32));
                assert_eq!(m.log_time, 1_000 + k as u64 * 10);
                assert_eq!(m.sequence, k as u32);
            }
        }
    }
}

#[test]
fn recording_shaped_bag_and_topic_filter() {
    let dir = tmp("episodes");
    let bag = sample_bag(&dir, "b", 3, &WriterOptions::default());
    let r = BagReader::open(&bag).unwrap();
    lkmrl_bags::test_support::check_recording_shaped(&r, &TOPICS, 3);
}

/// rosbag2 sqlite3 storage, schema version 4 as rosbag2 (and rosbags) write it.
#[test]
fn sqlite3_storage_reads_like_mcap() {
    let dir = tmp("sqlite");
    let src = sample_bag(&dir, "src", 2, &WriterOptions::default());
    let r = BagReader::open(&src).unwrap();
    let msgs = r.read_all_sorted(None).unwrap();

    let bag = dir.join("db");
    let db_path = lkmrl_bags::test_support::write_sqlite3_bag(&r, &bag).unwrap();

    // Bare file.
    let d = BagReader::open(&db_path).unwrap();
    assert_eq!(d.storage(), StorageKind::Sqlite3);
    let back = d.read_all(None).unwrap();
    assert_eq!(back.len(), msgs.len());
    for (a, b) in back.iter().zip(&msgs) {
        assert_eq!(
            d.connections()[a.connection].topic,
            r.connections()[b.connection].topic
        );
        assert_eq!((a.log_time, &a.data), (b.log_time, &b.data));
    }
    assert_eq!(
        d.connections()[0].offered_qos_profiles,
        r.connections()[0].offered_qos_profiles
    );
    assert!(d.connections()[0].schema.is_some());

    // Directory with metadata.yaml.
    let dd = BagReader::open(&bag).unwrap();
    assert_eq!(dd.read_all(None).unwrap(), back);
}

/// A recording cut off mid-file (what SIGKILL leaves: no summary, no
/// footer, no metadata.yaml) is refused with a pointer to `recover`, and
/// `recover` salvages everything up to the last flushed chunk.
#[test]
fn truncated_recording_is_recovered() {
    let dir = tmp("recover");
    let bag = dir.join("rec");
    let opts = WriterOptions::default();
    let mut w = BagWriter::create(&bag, &opts).unwrap();
    let t = w
        .add_typed_topic::<Observation>(TOPIC_OBSERVATION, &[QosProfile::reliable(10)])
        .unwrap();
    for k in 0..500 {
        w.write_msg(t, 10 + k as u64, &obs(k)).unwrap();
        if k % 100 == 99 {
            w.flush().unwrap();
        }
    }
    let mcap = w.mcap_path().to_path_buf();
    let flushed_len = std::fs::metadata(&mcap).unwrap().len();
    // Simulate the kill: keep only the bytes on disk after the 5th flush
    // plus a partial record, drop the writer's finish.
    let bytes = std::fs::read(&mcap).unwrap();
    std::mem::forget(w);
    let cut = (flushed_len as usize + 10).min(bytes.len());
    std::fs::write(&mcap, &bytes[..cut]).unwrap();
    let _ = std::fs::remove_file(bag.join("metadata.yaml"));

    let e = err_text(BagReader::open(&bag));
    assert!(
        e.contains("metadata.yaml is missing") && e.contains("recover"),
        "{e}"
    );
    let e = err_text(BagReader::open(&mcap));
    assert!(
        e.contains("truncated") && e.contains(&*mcap.to_string_lossy()),
        "{e}"
    );

    let report = lkmrl_bags::recover::recover(&bag, None, true, &opts, |_| {}).unwrap();
    assert_eq!(report.messages, 500);
    assert_eq!(report.backups.len(), 1);
    let r = BagReader::open(&bag).unwrap();
    assert_eq!(r.message_count(), 500);
    let c = r.connection(TOPIC_OBSERVATION).unwrap().clone();
    for (k, m) in r.read_all(None).unwrap().iter().enumerate() {
        assert_eq!(
            r.decode::<Observation>(&c, &m.data, 0).unwrap(),
            obs(k as u32)
        );
    }

    // Cut inside the data: only complete chunks survive, nothing panics.
    for frac in [0.3, 0.55, 0.8] {
        let b2 = dir.join(format!("cut{}", (frac * 100.0) as u32));
        std::fs::create_dir(&b2).unwrap();
        let cut = (flushed_len as f64 * frac) as usize;
        std::fs::write(b2.join("cut_0.mcap"), &bytes[..cut]).unwrap();
        let out = dir.join(format!("out{}", (frac * 100.0) as u32));
        let rep = lkmrl_bags::recover::recover(&b2, Some(&out), true, &opts, |_| {}).unwrap();
        assert!(
            rep.messages > 0 && rep.messages < 500,
            "{frac}: {}",
            rep.messages
        );
        assert_eq!(BagReader::open(&out).unwrap().message_count(), rep.messages);
    }
}
