//! Writes seeded, randomly initialised (untrained) models — `level1_car`,
//! `level2_car`, `level1_pedestrian`, `cola_buffer.safetensors` — with
//! `lkmrl_agent::test_support::write_test_models`, so the nodes can be
//! tested and demonstrated before the trainer's models exist:
//!
//! ```sh
//! cargo run -p lkmrl-nodes --example make_test_models -- [OUT_DIR] [SEED]
//! ```
//! Default OUT_DIR `target/lkmrl-test-models`, SEED 7. These are NOT
//! trained: figures obtained with them say nothing about LK-MRL.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(
        args.next()
            .unwrap_or_else(|| "target/lkmrl-test-models".into()),
    );
    let seed: u64 = match args.next() {
        Some(s) => s.parse()?,
        None => 7,
    };
    lkmrl_agent::test_support::write_test_models(&out, seed)?;
    println!("wrote test models into {}", out.display());
    Ok(())
}
