//! The hot paths allocate nothing per message: writing a serialized message
//! (`BagWriter::write_raw`, `write_msg` after the first call) and streaming
//! messages out of a bag (`BagReader::for_each_message`). The mcap crate
//! allocates per chunk (index growth, compression buffers), so the check is
//! "far fewer allocations than messages".

mod common;

use common::*;
use lkmrl_bags::{BagReader, BagWriter, ChunkCompression, WriterOptions};
use lkmrl_msgs::{Header, Observation, Time};
use lkmrl_sim::alloc_count::{allocations_in, CountingAllocator};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

const N: u64 = 100_000;

#[test]
fn write_and_read_allocate_per_chunk_not_per_message() {
    let dir = tmp("noalloc");
    for c in [ChunkCompression::None, ChunkCompression::Zstd] {
        let bag = dir.join(format!("{c:?}"));
        let mut w = BagWriter::create(
            &bag,
            &WriterOptions {
                compression: c,
                ..Default::default()
            },
        )
        .unwrap();
        let t = w
            .add_typed_topic::<Observation>(TOPIC_OBSERVATION, &[])
            .unwrap();
        let mut o =
            Observation::from_values(Header::new(Time::from_nanos(0), "road"), 0, 0, &[1.0; 12]);
        w.write_msg(t, 0, &o).unwrap();
        let write_allocs = allocations_in(|| {
            for i in 1..N {
                o.step = i as u32;
                o.car_speed = i as f32;
                w.write_msg(t, i * 1000, &o).unwrap();
            }
        });
        w.finish().unwrap();

        let r = BagReader::open(&bag).unwrap();
        let mut sum = 0u64;
        let mut n = 0;
        let read_allocs = allocations_in(|| {
            n = r
                .for_each_message::<lkmrl_bags::BagError, _>(None, |m| {
                    sum += m.data.len() as u64;
                    Ok(())
                })
                .unwrap();
        });
        assert_eq!(n, N);
        // Every payload handed on whole (observations are all one length).
        assert_eq!(sum, N * lkmrl_msgs::to_cdr(&o).unwrap().len() as u64);
        println!("{c:?}: {write_allocs} allocations writing, {read_allocs} reading {N} messages");
        assert!(
            write_allocs < N / 100,
            "{c:?}: {write_allocs} allocations for {N} writes"
        );
        assert!(
            read_allocs < N / 100,
            "{c:?}: {read_allocs} allocations for {N} reads"
        );
    }
}
