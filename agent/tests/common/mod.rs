//! Helpers shared by the test binaries (and the benchmarks, via `#[path]`).
//! Each binary uses a subset, hence the dead-code allowance.
#![allow(dead_code)]

use lkmrl_agent::layout::{slot, ACTOR_LAYOUT, ACTOR_PARAMS, CRITIC_LAYOUT, CRITIC_PARAMS};
use lkmrl_agent::{GradientBuffer, GradientBufferWriter, GradientDtype, Normalization, PolicyNet};
use lkmrl_sim::{ActionProbs, SimRng};
use rand::{Rng, SeedableRng};

/// A torch-style initialised network (uniform ±1/√fan_in) with a
/// normalisation roughly matching the scenario's ranges.
pub fn random_net(seed: u64) -> PolicyNet {
    let mut rng = SimRng::seed_from_u64(seed);
    let mut init = |layout: &[lkmrl_agent::layout::ParamTensor; 6], len: usize| {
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
    };
    let actor = init(&ACTOR_LAYOUT, ACTOR_PARAMS);
    let critic = init(&CRITIC_LAYOUT, CRITIC_PARAMS);
    let six_mean = [30.0, 5.0, 8.0, 0.8, 0.0, 0.0];
    let six_std = [17.0, 3.0, 4.0, 0.8, 0.8, 0.8];
    let norm = Normalization::new(
        std::array::from_fn(|i| six_mean[i % 6]),
        std::array::from_fn(|i| six_std[i % 6]),
    )
    .unwrap();
    PolicyNet::new(actor, critic, norm).unwrap()
}

/// A network that ignores its input and always gives `probs`: zero
/// weights, output bias `ln p`.
pub fn constant_net(probs: ActionProbs) -> PolicyNet {
    let mut actor = vec![0.0f32; ACTOR_PARAMS];
    let bias = ACTOR_LAYOUT[slot::OUT_BIAS].of_mut(&mut actor);
    for (b, p) in bias.iter_mut().zip(probs) {
        *b = p.ln();
    }
    PolicyNet::new(actor, vec![0.0; CRITIC_PARAMS], Normalization::identity()).unwrap()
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
    let mut writer = GradientBufferWriter::new(10, dtype, "test_car").unwrap();
    for (name, &value) in names.iter().zip(values) {
        for e in 0..episodes {
            let eps = vec![vec![value; ACTOR_PARAMS]; windows(e)];
            writer.add_episode(name, &eps).unwrap();
        }
    }
    writer.finish().unwrap()
}

/// A buffer of random gradients, `episodes × windows` per hypothesis.
pub fn random_buffer(
    names: &[&str],
    episodes: usize,
    windows: usize,
    dtype: GradientDtype,
    seed: u64,
) -> GradientBuffer {
    let mut rng = SimRng::seed_from_u64(seed);
    let mut writer = GradientBufferWriter::new(10, dtype, "test_car").unwrap();
    for name in names {
        for _ in 0..episodes {
            let eps: Vec<Vec<f32>> = (0..windows)
                .map(|_| {
                    (0..ACTOR_PARAMS)
                        .map(|_| rng.random_range(-1.0..1.0))
                        .collect()
                })
                .collect();
            writer.add_episode(name, &eps).unwrap();
        }
    }
    writer.finish().unwrap()
}

/// A fresh, empty directory for one test's files under cargo's per-target
/// temporary directory.
pub fn scratch_dir(test: &str) -> std::path::PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(test);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// One tensor of a safetensors file, owned: (dtype, shape, little-endian bytes).
pub type RawTensor = (safetensors::Dtype, Vec<usize>, Vec<u8>);

/// Reads a safetensors file, lets `edit` change its tensors and
/// `__metadata__`, writes it back: corrupt files made on purpose.
pub fn rewrite_tensors(
    path: &std::path::Path,
    edit: impl FnOnce(
        &mut std::collections::BTreeMap<String, RawTensor>,
        &mut std::collections::HashMap<String, String>,
    ),
) {
    let bytes = std::fs::read(path).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: std::collections::BTreeMap<String, RawTensor> = file
        .iter()
        .map(|(n, v)| {
            (
                n.to_owned(),
                (v.dtype(), v.shape().to_vec(), v.data().to_vec()),
            )
        })
        .collect();
    let mut metadata = header.metadata().clone().unwrap_or_default();
    edit(&mut tensors, &mut metadata);
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(n, (d, s, b))| {
            let view = safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap();
            (n.clone(), view)
        })
        .collect();
    let metadata = (!metadata.is_empty()).then_some(metadata);
    safetensors::serialize_to_file(views, metadata, path).unwrap();
}

/// `values` as little-endian f32 bytes.
pub fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}
