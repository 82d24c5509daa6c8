//! Seeded random and hand-made models for tests, benchmarks and demos
//! (feature `test-support`): the one place that builds untrained networks,
//! gradient buffers and a directory of test models. Figures obtained with
//! them say nothing about LK-MRL's driving quality.

use crate::layout::{slot, ParamTensor, ACTOR_LAYOUT, ACTOR_PARAMS, CRITIC_LAYOUT, CRITIC_PARAMS};
use crate::{
    save_model, GradientBuffer, GradientBufferError, GradientBufferWriter, GradientDtype,
    ModelError, ModelMeta, Normalization, PolicyNet, Role,
};
use lkmrl_sim::{derive_seed, ActionProbs, SimRng};
use rand::{Rng, SeedableRng};
use std::path::Path;

/// Input normalisation roughly matching the scenario's ranges.
pub fn test_normalization() -> Normalization {
    let six_mean = [30.0, 5.0, 8.0, 0.8, 0.0, 0.0];
    let six_std = [17.0, 3.0, 4.0, 0.8, 0.8, 0.8];
    Normalization::new(
        std::array::from_fn(|i| six_mean[i % 6]),
        std::array::from_fn(|i| six_std[i % 6]),
    )
    .expect("finite mean, positive std")
}

/// torch's default `Linear` initialisation `U(±1/√fan_in)` of a network.
fn init(layout: &[ParamTensor; 6], len: usize, rng: &mut SimRng) -> Vec<f32> {
    let mut params = vec![0.0f32; len];
    let mut fan_in = 1.0f32;
    for t in layout {
        // A bias shares its layer's fan-in with the weight before it.
        if let [_, inputs] = t.shape() {
            fan_in = *inputs as f32;
        }
        let bound = 1.0 / fan_in.sqrt();
        for p in t.of_mut(&mut params) {
            *p = rng.random_range(-bound..bound);
        }
    }
    params
}

/// A torch-style initialised network with [`test_normalization`].
pub fn random_net(seed: u64) -> PolicyNet {
    let mut rng = SimRng::seed_from_u64(seed);
    let actor = init(&ACTOR_LAYOUT, ACTOR_PARAMS, &mut rng);
    let critic = init(&CRITIC_LAYOUT, CRITIC_PARAMS, &mut rng);
    PolicyNet::new(actor, critic, test_normalization()).expect("layout sizes")
}

/// A random network whose output bias prefers `bias` (BRAKE, CRUISE,
/// ACCELERATE): the bias dominates, the observation still matters.
pub fn biased_net(seed: u64, bias: [f32; 3]) -> PolicyNet {
    let mut net = random_net(seed);
    let actor = net.actor_params_mut();
    for v in ACTOR_LAYOUT[slot::OUT_WEIGHT].of_mut(actor) {
        *v *= 0.3;
    }
    ACTOR_LAYOUT[slot::OUT_BIAS]
        .of_mut(actor)
        .copy_from_slice(&bias);
    net
}

/// A network that ignores its input and always gives `probs`: zero
/// weights, output bias `ln p`.
pub fn constant_net(probs: ActionProbs) -> PolicyNet {
    let mut actor = vec![0.0f32; ACTOR_PARAMS];
    let bias = ACTOR_LAYOUT[slot::OUT_BIAS].of_mut(&mut actor);
    for (b, p) in bias.iter_mut().zip(probs) {
        *b = p.ln();
    }
    PolicyNet::new(actor, vec![0.0; CRITIC_PARAMS], Normalization::identity())
        .expect("layout sizes")
}

/// A buffer where every gradient of hypothesis `names[i]` is the constant
/// vector `values[i]`, with `episodes` episodes whose window counts are
/// `windows(episode)`.
pub fn constant_buffer(
    names: &[&str],
    values: &[f32],
    episodes: usize,
    windows: impl Fn(usize) -> usize,
    dtype: GradientDtype,
) -> GradientBuffer {
    let mut writer = GradientBufferWriter::new(10, dtype, "test_car").expect("window length 10");
    for (name, &value) in names.iter().zip(values) {
        for e in 0..episodes {
            let eps = vec![vec![value; ACTOR_PARAMS]; windows(e)];
            writer.add_episode(name, &eps).expect("finite gradients");
        }
    }
    writer.finish().expect("at least one episode")
}

/// A buffer of random gradients in `[-scale, scale)`, `episodes × windows`
/// per hypothesis (window length 10).
pub fn random_buffer(
    names: &[&str],
    episodes: usize,
    windows: usize,
    dtype: GradientDtype,
    scale: f32,
    seed: u64,
) -> GradientBuffer {
    let mut rng = SimRng::seed_from_u64(seed);
    let mut writer = GradientBufferWriter::new(10, dtype, "level1_car").expect("window length 10");
    for name in names {
        for _ in 0..episodes {
            let eps: Vec<Vec<f32>> = (0..windows)
                .map(|_| {
                    (0..ACTOR_PARAMS)
                        .map(|_| rng.random_range(-scale..scale))
                        .collect()
                })
                .collect();
            writer.add_episode(name, &eps).expect("finite gradients");
        }
    }
    writer.finish().expect("at least one episode")
}

/// The hypotheses of the node suite's belief.
pub const HYPOTHESES: [&str; 4] = ["level0_type1", "level0_type2", "level0_type3", "level1"];

/// Writes seeded, untrained TEST models into `dir`, as the trainer would:
/// `level1_car`, `level2_car` (biased towards accelerating, so episodes end
/// in reasonable time), `level1_pedestrian` (biased towards walking on) and
/// `cola_buffer.safetensors` (small random gradients for the four
/// hypotheses; `cola_buffer_level2.safetensors` likewise).
pub fn write_test_models(dir: &Path, seed: u64) -> Result<(), TestModelError> {
    std::fs::create_dir_all(dir)?;
    let car_bias = [-1.0, 0.0, 1.6];
    let models = [
        ("level1_car", Role::Car, 1, car_bias),
        ("level2_car", Role::Car, 2, car_bias),
        ("level1_pedestrian", Role::Pedestrian, 1, [-1.5, 0.0, 1.0]),
    ];
    for (i, (name, role, level, bias)) in models.into_iter().enumerate() {
        let s = derive_seed(seed, i as u64);
        let mut training = serde_json::Map::new();
        training.insert(
            "note".into(),
            serde_json::json!(
                "randomly initialised TEST model (lkmrl_agent::test_support), not trained"
            ),
        );
        save_model(
            dir.join(name),
            &biased_net(s, bias),
            &ModelMeta::new(name, role, level, s, training),
        )?;
    }
    for (i, file) in ["cola_buffer.safetensors", "cola_buffer_level2.safetensors"]
        .into_iter()
        .enumerate()
    {
        let s = derive_seed(seed, 100 + i as u64);
        random_buffer(&HYPOTHESES, 3, 8, GradientDtype::F16, 0.01, s).save(dir.join(file))?;
    }
    Ok(())
}

/// Why the test models could not be written.
#[derive(Debug, thiserror::Error)]
pub enum TestModelError {
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Buffer(#[from] GradientBufferError),
}

/// Prints a test's totals (cases tried, failures, …) and, when
/// `LKMRL_TOTALS_DIR` is set, also writes them to `<dir>/<name>.txt`: the
/// README's test command sets it and prints every file at its end, since
/// the test harness shows nothing of a passing test's output.
pub fn report_totals(name: &str, text: &str) {
    println!("{text}");
    if let Some(dir) = std::env::var_os("LKMRL_TOTALS_DIR") {
        let dir = std::path::PathBuf::from(dir);
        let written = std::fs::create_dir_all(&dir)
            .and_then(|()| std::fs::write(dir.join(format!("{name}.txt")), format!("{text}\n")));
        if let Err(e) = written {
            eprintln!(
                "cannot write the totals of {name} into {}: {e}",
                dir.display()
            );
        }
    }
}
