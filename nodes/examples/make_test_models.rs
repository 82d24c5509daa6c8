//! Writes seeded, randomly initialised (untrained) models through the agent
//! crate's own save functions, so the nodes can be tested and demonstrated
//! before the trainer's models exist:
//!
//! - `level1_car`, `level2_car` (car policies biased towards accelerating,
//!   so episodes end in reasonable time),
//! - `level1_pedestrian` (biased towards walking on),
//! - `cola_buffer.safetensors` (small random gradients for the four
//!   hypotheses, window length 10, f16).
//!
//! ```sh
//! cargo run -p lkmrl-nodes --example make_test_models -- [OUT_DIR] [SEED]
//! ```
//! Default OUT_DIR `target/lkmrl-test-models`, SEED 7. These are NOT
//! trained: figures obtained with them say nothing about LK-MRL.

use lkmrl_agent::layout::{slot, ACTOR_LAYOUT, ACTOR_PARAMS, CRITIC_LAYOUT, CRITIC_PARAMS};
use lkmrl_agent::{
    save_model, GradientBufferWriter, GradientDtype, ModelMeta, Normalization, PolicyNet, Role,
};
use lkmrl_sim::{derive_seed, SimRng};
use rand::{Rng, SeedableRng};
use serde_json::{json, Map};
use std::path::PathBuf;

/// Uniform(-b, b) with b = sqrt(6 / (fan_in + fan_out)) for weights, zero biases.
fn init(layout: &[lkmrl_agent::layout::ParamTensor; 6], len: usize, rng: &mut SimRng) -> Vec<f32> {
    let mut params = vec![0.0f32; len];
    for t in layout {
        if t.shape().len() == 2 {
            let (out, inp) = (t.shape()[0], t.shape()[1]);
            let bound = (6.0 / (out + inp) as f32).sqrt();
            for v in t.of_mut(&mut params) {
                *v = rng.random_range(-bound..bound);
            }
        }
    }
    params
}

/// Input normalisation roughly matching the scenario's ranges.
fn normalization() -> Normalization {
    let six_mean = [30.0, 5.0, 8.0, 0.5, 0.0, 0.0];
    let six_std = [17.0, 3.0, 4.0, 1.0, 0.8, 0.8];
    Normalization::new(
        std::array::from_fn(|i| six_mean[i % 6]),
        std::array::from_fn(|i| six_std[i % 6]),
    )
    .expect("valid normalisation")
}

/// A random actor whose output bias prefers `bias` (BRAKE, CRUISE, ACCELERATE).
fn net(seed: u64, bias: [f32; 3]) -> PolicyNet {
    let mut rng = SimRng::seed_from_u64(seed);
    let mut actor = init(&ACTOR_LAYOUT, ACTOR_PARAMS, &mut rng);
    // Small output weights: the bias dominates, the observation still matters.
    for v in ACTOR_LAYOUT[slot::OUT_WEIGHT].of_mut(&mut actor) {
        *v *= 0.3;
    }
    ACTOR_LAYOUT[slot::OUT_BIAS]
        .of_mut(&mut actor)
        .copy_from_slice(&bias);
    let critic = init(&CRITIC_LAYOUT, CRITIC_PARAMS, &mut rng);
    PolicyNet::new(actor, critic, normalization()).expect("layout sizes")
}

fn meta(name: &str, role: Role, level: u32, seed: u64) -> ModelMeta {
    let mut training = Map::new();
    training.insert(
        "note".into(),
        json!("randomly initialised TEST model (nodes/examples/make_test_models.rs), not trained"),
    );
    ModelMeta::new(name, role, level, seed, training)
}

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
    std::fs::create_dir_all(&out)?;

    let car_bias = [-1.0, 0.0, 1.6];
    let models = [
        ("level1_car", Role::Car, 1, car_bias),
        ("level2_car", Role::Car, 2, car_bias),
        ("level1_pedestrian", Role::Pedestrian, 1, [-1.5, 0.0, 1.0]),
    ];
    for (i, (name, role, level, bias)) in models.into_iter().enumerate() {
        let s = derive_seed(seed, i as u64);
        let paths = save_model(out.join(name), &net(s, bias), &meta(name, role, level, s))?;
        println!("wrote {}", paths.weights.display());
    }

    let mut rng = SimRng::seed_from_u64(derive_seed(seed, 100));
    let mut writer = GradientBufferWriter::new(10, GradientDtype::F16, "level1_car")?;
    for h in ["level0_type1", "level0_type2", "level0_type3", "level1"] {
        for _ in 0..3 {
            let windows: Vec<Vec<f32>> = (0..rng.random_range(4..12))
                .map(|_| {
                    (0..ACTOR_PARAMS)
                        .map(|_| rng.random_range(-0.01f32..0.01))
                        .collect()
                })
                .collect();
            writer.add_episode(h, &windows)?;
        }
    }
    let path = out.join("cola_buffer.safetensors");
    writer.save(&path)?;
    println!("wrote {}", path.display());
    Ok(())
}
