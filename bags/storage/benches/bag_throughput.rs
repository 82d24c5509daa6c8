//! Write and read throughput of rosbag2 MCAP bags: N observation messages
//! (default 1,000,000), uncompressed and zstd chunks.
//!
//! ```sh
//! cargo bench -p lkmrl-bags --bench bag_throughput -- [--messages N] [--runs R] [--dir DIR] [--json FILE]
//! ```
//!
//! The serialized messages are made once, before timing, and also written
//! to `DIR/payloads.bin` (N × L bytes, fixed length L) so that
//! `bags/storage/benches/compare_rosbags.py` times the Python rosbags library on
//! exactly the same data in the same job. Timed: `BagWriter::create` to
//! `finish` (file synced, metadata.yaml written); `BagReader::open` and a
//! full `for_each_message` pass touching every payload. Best of R runs.

use lkmrl_bags::{BagReader, BagWriter, ChunkCompression, QosProfile, WriterOptions};
use lkmrl_msgs::{Header, Observation, Time};
use std::path::PathBuf;
use std::time::Instant;

const T0: u64 = 1_700_000_000_000_000_000;
/// The simulator's observation topic (the node suite's table is
/// `lkmrl_nodes::ros::LkTopic`; this library knows no topic names).
const TOPIC_OBSERVATION: &str = "/lkmrl/observation";
const DT: u64 = 50_000_000;

fn main() {
    let mut messages = 1_000_000usize;
    let mut runs = 3usize;
    let mut dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("bag-bench");
    let mut json: Option<PathBuf> = None;
    let mut level = WriterOptions::default().compression_level;
    let mut threads = 0u32;
    let mut chunk_size = WriterOptions::default().chunk_size;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--messages" => {
                messages = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--messages N")
            }
            "--runs" => runs = args.next().and_then(|v| v.parse().ok()).expect("--runs R"),
            "--dir" => dir = PathBuf::from(args.next().expect("--dir DIR")),
            "--json" => json = Some(PathBuf::from(args.next().expect("--json FILE"))),
            "--zstd-threads" => {
                threads = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--zstd-threads T")
            }
            "--zstd-level" => {
                level = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--zstd-level L")
            }
            "--chunk-size" => {
                chunk_size = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--chunk-size B")
            }
            "--bench" => {} // passed by cargo bench
            other => panic!("unknown argument {other}"),
        }
    }
    std::fs::create_dir_all(&dir).unwrap();

    // The data: what the simulator publishes, 20 Hz.
    let mut payloads: Vec<Vec<u8>> = Vec::with_capacity(messages);
    for i in 0..messages {
        let t = T0 + i as u64 * DT;
        let v: [f32; 12] = std::array::from_fn(|k| (i % 600) as f32 * 0.1 + k as f32);
        let o = Observation::from_values(
            Header::new(Time::from_nanos(t as i64), "road"),
            (i / 600) as u32,
            (i % 600) as u32,
            &v,
        );
        payloads.push(lkmrl_msgs::to_cdr(&o).unwrap());
    }
    let len = payloads[0].len();
    assert!(payloads.iter().all(|p| p.len() == len));
    let flat: Vec<u8> = payloads.iter().flatten().copied().collect();
    std::fs::write(dir.join("payloads.bin"), &flat).unwrap();

    let mut results = Vec::new();
    // `-nocrc`: without chunk CRCs, like rosbags' writer (which stores 0).
    for (name, compression, chunk_crc) in [
        ("none", ChunkCompression::None, true),
        ("none-nocrc", ChunkCompression::None, false),
        ("zstd", ChunkCompression::Zstd, true),
        ("zstd-nocrc", ChunkCompression::Zstd, false),
    ] {
        let bag = dir.join(format!("rust_{name}"));
        let mut best_w = f64::INFINITY;
        for _ in 0..runs {
            let t = Instant::now();
            let mut w = BagWriter::create(
                &bag,
                &WriterOptions {
                    compression,
                    compression_level: level,
                    compression_threads: threads,
                    chunk_size,
                    overwrite: true,
                    chunk_crc,
                    // rosbags does not fsync either: compare like with like.
                    sync_on_finish: false,
                },
            )
            .unwrap();
            let id = w
                .add_typed_topic::<Observation>(TOPIC_OBSERVATION, &[QosProfile::reliable(10)])
                .unwrap();
            for (i, p) in payloads.iter().enumerate() {
                let ts = T0 + i as u64 * DT;
                w.write_raw(id, ts, ts, p).unwrap();
            }
            w.finish().unwrap();
            best_w = best_w.min(t.elapsed().as_secs_f64());
        }
        let size = std::fs::metadata(bag.join(format!("rust_{name}_0.mcap")))
            .unwrap()
            .len();
        let mut best_r = f64::INFINITY;
        for _ in 0..runs {
            let t = Instant::now();
            let r = BagReader::open(&bag).unwrap();
            let mut bytes = 0u64;
            let n = r
                .for_each_message::<lkmrl_bags::BagError, _>(None, |m| {
                    bytes += m.data.len() as u64 + m.data[m.data.len() - 1] as u64;
                    Ok(())
                })
                .unwrap();
            assert_eq!(n as usize, messages);
            std::hint::black_box(bytes);
            best_r = best_r.min(t.elapsed().as_secs_f64());
        }
        println!(
            "lkmrl-bags {name:>10}: write {:8.0} msg/s ({:.3} s), read {:8.0} msg/s ({:.3} s), file {:.1} MB, {messages} messages of {len} B",
            messages as f64 / best_w,
            best_w,
            messages as f64 / best_r,
            best_r,
            size as f64 / 1e6
        );
        results.push(format!(
            "{{\"library\":\"lkmrl-bags\",\"compression\":\"{name}\",\"messages\":{messages},\"message_bytes\":{len},\"write_s\":{best_w},\"read_s\":{best_r},\"file_bytes\":{size}}}"
        ));
    }
    if let Some(j) = json {
        std::fs::write(j, results.join("\n") + "\n").unwrap();
    }
}
