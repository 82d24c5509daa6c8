//! The simulator node's per-step bookkeeping of received beliefs allocates
//! nothing once an episode's first belief has been tallied (a counting
//! global allocator in this test binary proves it).

use lkmrl_msgs::{PedestrianBelief, PedestrianBeliefArray, TrackBelief};
use lkmrl_nodes::report::EpisodeRecord;
use lkmrl_nodes::sim_core::BeliefTally;
use lkmrl_sim::alloc_count::{allocations_in, CountingAllocator};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn tallying_beliefs_allocates_nothing_after_the_first_message() {
    let truth: Vec<String> = ["level0_type1", "adversary_greedy", "level1"]
        .map(String::from)
        .to_vec();
    let message = |step: u32, names: [&str; 3]| PedestrianBeliefArray {
        step,
        beliefs: names
            .iter()
            .enumerate()
            .map(|(k, n)| TrackBelief {
                track_id: k as u32,
                most_likely: n.to_string(),
                seen: true,
                ..TrackBelief::default()
            })
            .collect(),
        ..PedestrianBeliefArray::default()
    };
    let messages: Vec<PedestrianBeliefArray> = (1..=500)
        .map(|step| {
            let wrong = if step % 2 == 0 {
                "level0_type2"
            } else {
                "level1"
            };
            message(step, ["level0_type1", "adversary_greedy", wrong])
        })
        .collect();
    let mut tally = BeliefTally::default();
    tally.add_tracks(&message(0, ["level0_type3", "-", "level1"]), &truth);
    let allocations = allocations_in(|| {
        for m in &messages {
            tally.add_tracks(m, &truth);
        }
    });
    assert_eq!(allocations, 0, "allocations while tallying 500 messages");
    let mut record = EpisodeRecord::default();
    tally.apply_to(&mut record);
    // 3 + 500 × 3 seen beliefs; right: track 2 of the first and of every
    // odd step, tracks 0 and 1 of every later message.
    assert_eq!(record.beliefs, 3 + 1500);
    assert_eq!(record.beliefs_correct, 1 + 1000 + 250);
    assert_eq!(
        record.final_belief.as_deref(),
        Some("level0_type1,adversary_greedy,level0_type2")
    );

    let single = PedestrianBelief {
        step: 1,
        most_likely: "level1".into(),
        ..PedestrianBelief::default()
    };
    let mut tally = BeliefTally::default();
    tally.add(&single, "level1");
    let allocations = allocations_in(|| tally.add(&single, "level1"));
    assert_eq!(allocations, 0, "allocations while tallying a single belief");
}
