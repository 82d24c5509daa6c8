//! File helpers shared by the test binaries (models and buffers come from
//! `lkmrl_agent::test_support`). Each binary uses a subset, hence the
//! dead-code allowance.
#![allow(dead_code)]

use lkmrl_agent::{GradientBuffer, GradientDtype};

/// [`lkmrl_agent::test_support::random_buffer`] with gradients in [-1, 1).
pub fn random_buffer(
    names: &[&str],
    episodes: usize,
    windows: usize,
    dtype: GradientDtype,
    seed: u64,
) -> GradientBuffer {
    lkmrl_agent::test_support::random_buffer(names, episodes, windows, dtype, 1.0, seed)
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
