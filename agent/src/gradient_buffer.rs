//! The COLA gradient buffer (SPEC §3): per pedestrian hypothesis, the
//! actor-loss gradients the trainer stored every L steps, indexed
//! (episode, window), in the flat actor layout of [`crate::layout`].
//!
//! File: one safetensors file with `<hyp>.gradients [episodes, max_windows,
//! 3011]` (F16 or F32; windows past an episode's count are zero padding) and
//! `<hyp>.window_counts [episodes]` (I32) per hypothesis, plus
//! `__metadata__`; see `agent/MODEL_FORMAT.md`.

use crate::layout::ACTOR_PARAMS;
use crate::tensor_file::{
    decode_f16, decode_f32, decode_i32, write_tensors, OwnedTensor, TensorFile, TensorFileError,
    TensorReader,
};
use half::f16;
use half::slice::HalfFloatSliceExt;
use safetensors::Dtype;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// `format` in the buffer file's metadata.
pub const GRADIENT_BUFFER_FORMAT: &str = "lkmrl-cola-gradients";
/// Buffer file layout version this library reads and writes.
pub const GRADIENT_BUFFER_VERSION: u32 = 1;

mod key {
    pub const FORMAT: &str = "format";
    pub const VERSION: &str = "format_version";
    pub const LIBRARY: &str = "library_version";
    pub const WINDOW_LENGTH: &str = "window_length";
    pub const HYPOTHESES: &str = "hypotheses";
    pub const DTYPE: &str = "dtype";
    pub const SOURCE_MODEL: &str = "source_model";
    pub const PARAMETERS: &str = "parameters";
}

/// Storage precision of the gradients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GradientDtype {
    /// Half precision: half the size, enough for an averaged step direction.
    F16,
    F32,
}

impl GradientDtype {
    fn name(self) -> &'static str {
        match self {
            GradientDtype::F16 => "f16",
            GradientDtype::F32 => "f32",
        }
    }

    fn safetensors(self) -> Dtype {
        match self {
            GradientDtype::F16 => Dtype::F16,
            GradientDtype::F32 => Dtype::F32,
        }
    }
}

/// Why a buffer could not be built, loaded or saved.
#[derive(Debug, thiserror::Error)]
pub enum GradientBufferError {
    #[error(transparent)]
    Tensor(#[from] TensorFileError),
    #[error("window length must be at least 1")]
    WindowLength,
    #[error("hypothesis {hypothesis}: gradient of window {window} has {found} values, expected {ACTOR_PARAMS}")]
    GradientLength {
        hypothesis: String,
        window: usize,
        found: usize,
    },
    #[error("hypothesis {hypothesis}: window {window} element {index} is {value}, not finite in {dtype}", dtype = dtype.name())]
    NonFinite {
        hypothesis: String,
        window: usize,
        index: usize,
        value: f32,
        dtype: GradientDtype,
    },
    #[error("{}: hypothesis {hypothesis} has no episodes", path.display())]
    EmptyHypothesis { path: PathBuf, hypothesis: String },
    #[error("a gradient buffer needs at least one episode")]
    NoEpisodes,
    #[error("{}: {tensor} episode {episode} has window count {count}, outside [0, {max}]", path.display())]
    WindowCount {
        path: PathBuf,
        tensor: String,
        episode: usize,
        count: i32,
        max: usize,
    },
}

/// Gradients in their stored precision, windows of [`ACTOR_PARAMS`] values
/// back to back.
#[derive(Debug, Clone, PartialEq)]
enum Storage {
    F16(Vec<f16>),
    F32(Vec<f32>),
}

impl Storage {
    fn new(dtype: GradientDtype) -> Self {
        match dtype {
            GradientDtype::F16 => Storage::F16(Vec::new()),
            GradientDtype::F32 => Storage::F32(Vec::new()),
        }
    }

    fn push(&mut self, values: &[f32]) {
        match self {
            Storage::F16(v) => v.extend(values.iter().map(|&x| f16::from_f32(x))),
            Storage::F32(v) => v.extend_from_slice(values),
        }
    }

    fn push_zeros(&mut self, count: usize) {
        match self {
            Storage::F16(v) => v.resize(v.len() + count, f16::ZERO),
            Storage::F32(v) => v.resize(v.len() + count, 0.0),
        }
    }

    /// Copies `out.len()` values from `start` into `out` as f32 (the f16
    /// path uses the CPU's F16C conversion when present).
    #[inline]
    fn read_into(&self, start: usize, out: &mut [f32]) {
        let range = start..start + out.len();
        match self {
            Storage::F16(v) => v[range].convert_to_f32_slice(out),
            Storage::F32(v) => out.copy_from_slice(&v[range]),
        }
    }

    /// `acc += weight · values[start..start + acc.len()]`. The f16 path
    /// converts through a small stack buffer (F16C when present).
    #[inline]
    fn accumulate(&self, start: usize, weight: f32, acc: &mut [f32]) {
        match self {
            Storage::F32(v) => add_scaled(acc, weight, &v[start..start + acc.len()]),
            Storage::F16(v) => {
                const CHUNK: usize = 256;
                let mut converted = [0.0f32; CHUNK];
                let source = v[start..start + acc.len()].chunks(CHUNK);
                for (acc, src) in acc.chunks_mut(CHUNK).zip(source) {
                    let converted = &mut converted[..src.len()];
                    src.convert_to_f32_slice(converted);
                    add_scaled(acc, weight, converted);
                }
            }
        }
    }

    fn le_bytes(&self) -> Vec<u8> {
        match self {
            Storage::F16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Storage::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

#[inline]
fn add_scaled(acc: &mut [f32], weight: f32, values: &[f32]) {
    acc.iter_mut()
        .zip(values)
        .for_each(|(a, v)| *a += weight * v);
}

/// The stored gradients of one hypothesis.
#[derive(Debug, Clone, PartialEq)]
pub struct HypothesisGradients {
    name: String,
    window_counts: Vec<u32>,
    max_windows: usize,
    /// `[episodes, max_windows, ACTOR_PARAMS]`, zero-padded.
    storage: Storage,
}

impl HypothesisGradients {
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn episodes(&self) -> usize {
        self.window_counts.len()
    }

    /// Windows stored for each episode.
    pub fn window_counts(&self) -> &[u32] {
        &self.window_counts
    }

    /// Writes the gradient of `(episode, window)` into `out` as f32.
    /// Panics outside the stored windows.
    #[inline]
    pub fn gradient_into(&self, episode: usize, window: usize, out: &mut [f32; ACTOR_PARAMS]) {
        assert!(
            window < self.window_counts[episode] as usize,
            "episode {episode} of {} has no window {window}",
            self.name
        );
        self.storage.read_into(self.start(episode, window), out);
    }

    /// `acc += weight · g(episode, window)`, without a temporary copy.
    #[inline]
    pub(crate) fn accumulate(
        &self,
        episode: usize,
        window: usize,
        weight: f32,
        acc: &mut [f32; ACTOR_PARAMS],
    ) {
        debug_assert!(window < self.window_counts[episode] as usize);
        self.storage
            .accumulate(self.start(episode, window), weight, acc);
    }

    fn start(&self, episode: usize, window: usize) -> usize {
        (episode * self.max_windows + window) * ACTOR_PARAMS
    }
}

/// A whole buffer in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct GradientBuffer {
    window_length: u32,
    dtype: GradientDtype,
    source_model: String,
    hypotheses: Vec<HypothesisGradients>,
}

impl GradientBuffer {
    /// The L of the windows.
    pub fn window_length(&self) -> u32 {
        self.window_length
    }

    pub fn dtype(&self) -> GradientDtype {
        self.dtype
    }

    /// Name of the base model whose gradients these are.
    pub fn source_model(&self) -> &str {
        &self.source_model
    }

    pub fn hypotheses(&self) -> &[HypothesisGradients] {
        &self.hypotheses
    }

    pub fn hypothesis(&self, name: &str) -> Option<&HypothesisGradients> {
        self.hypotheses.iter().find(|h| h.name == name)
    }

    /// Writes the buffer file (atomically).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), GradientBufferError> {
        let mut tensors = Vec::with_capacity(2 * self.hypotheses.len());
        for h in &self.hypotheses {
            tensors.push(OwnedTensor {
                name: gradients_tensor(&h.name),
                dtype: self.dtype.safetensors(),
                shape: vec![h.episodes(), h.max_windows, ACTOR_PARAMS],
                bytes: h.storage.le_bytes(),
            });
            tensors.push(OwnedTensor {
                name: counts_tensor(&h.name),
                dtype: Dtype::I32,
                shape: vec![h.episodes()],
                bytes: h
                    .window_counts
                    .iter()
                    .flat_map(|&c| (c as i32).to_le_bytes())
                    .collect(),
            });
        }
        let names: Vec<&str> = self.hypotheses.iter().map(|h| h.name.as_str()).collect();
        let metadata = HashMap::from([
            (key::FORMAT, GRADIENT_BUFFER_FORMAT.to_owned()),
            (key::VERSION, GRADIENT_BUFFER_VERSION.to_string()),
            (key::LIBRARY, env!("CARGO_PKG_VERSION").to_owned()),
            (key::WINDOW_LENGTH, self.window_length.to_string()),
            (
                key::HYPOTHESES,
                serde_json::to_string(&names).expect("names serialise"),
            ),
            (key::DTYPE, self.dtype.name().to_owned()),
            (key::SOURCE_MODEL, self.source_model.clone()),
            (key::PARAMETERS, ACTOR_PARAMS.to_string()),
        ])
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect();
        write_tensors(path.as_ref(), &tensors, Some(metadata))?;
        Ok(())
    }

    /// Reads a buffer file, refusing anything that does not match the
    /// format exactly (metadata, tensor set, dtypes, shapes, window counts,
    /// finiteness).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, GradientBufferError> {
        let file = TensorFile::read(path.as_ref())?;
        let reader = file.parse()?;
        let header = BufferHeader::read(&reader)?;
        let expected: Vec<String> = header
            .hypotheses
            .iter()
            .flat_map(|h| [gradients_tensor(h), counts_tensor(h)])
            .collect();
        reader.expect_exactly(&expected)?;
        let hypotheses = header
            .hypotheses
            .iter()
            .map(|name| read_hypothesis(&reader, name, header.dtype))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            window_length: header.window_length,
            dtype: header.dtype,
            source_model: header.source_model,
            hypotheses,
        })
    }
}

fn gradients_tensor(hypothesis: &str) -> String {
    format!("{hypothesis}.gradients")
}

fn counts_tensor(hypothesis: &str) -> String {
    format!("{hypothesis}.window_counts")
}

/// The checked `__metadata__` of a buffer file.
struct BufferHeader {
    window_length: u32,
    dtype: GradientDtype,
    source_model: String,
    hypotheses: Vec<String>,
}

impl BufferHeader {
    fn read(reader: &TensorReader<'_>) -> Result<Self, TensorFileError> {
        let expect = |k: &str, want: &str| -> Result<(), TensorFileError> {
            let found = reader.metadata(k)?;
            if found == want {
                Ok(())
            } else {
                Err(reader.metadata_error(k, format!("is {found:?}, expected {want:?}")))
            }
        };
        expect(key::FORMAT, GRADIENT_BUFFER_FORMAT)?;
        expect(key::VERSION, &GRADIENT_BUFFER_VERSION.to_string())?;
        expect(key::PARAMETERS, &ACTOR_PARAMS.to_string())?;
        let window_length = reader
            .metadata(key::WINDOW_LENGTH)?
            .parse::<u32>()
            .ok()
            .filter(|&l| l >= 1)
            .ok_or_else(|| {
                reader.metadata_error(key::WINDOW_LENGTH, "is not an integer ≥ 1".to_owned())
            })?;
        let dtype = match reader.metadata(key::DTYPE)? {
            "f16" => GradientDtype::F16,
            "f32" => GradientDtype::F32,
            other => {
                return Err(
                    reader.metadata_error(key::DTYPE, format!("is {other:?}, expected f16 or f32"))
                )
            }
        };
        let hypotheses: Vec<String> = serde_json::from_str(reader.metadata(key::HYPOTHESES)?)
            .map_err(|e| {
                reader.metadata_error(key::HYPOTHESES, format!("is not a JSON list of names: {e}"))
            })?;
        let duplicate = (1..hypotheses.len()).any(|i| hypotheses[..i].contains(&hypotheses[i]));
        if hypotheses.is_empty() || duplicate {
            return Err(reader.metadata_error(
                key::HYPOTHESES,
                "must list at least one hypothesis, each once".to_owned(),
            ));
        }
        Ok(Self {
            window_length,
            dtype,
            source_model: reader.metadata(key::SOURCE_MODEL)?.to_owned(),
            hypotheses,
        })
    }
}

fn read_hypothesis(
    reader: &TensorReader<'_>,
    name: &str,
    dtype: GradientDtype,
) -> Result<HypothesisGradients, GradientBufferError> {
    let grads_name = gradients_tensor(name);
    let grads = reader.view(&grads_name, &[dtype.safetensors()])?;
    let [episodes, max_windows] = match *grads.shape() {
        [e, w, p] if p == ACTOR_PARAMS => [e, w],
        _ => {
            return Err(reader
                .shape_error(
                    &grads_name,
                    grads.shape(),
                    format!("[episodes, max_windows, {ACTOR_PARAMS}]"),
                )
                .into())
        }
    };
    if episodes == 0 {
        return Err(GradientBufferError::EmptyHypothesis {
            path: reader.path().to_owned(),
            hypothesis: name.to_owned(),
        });
    }
    let counts_name = counts_tensor(name);
    let counts = reader.view(&counts_name, &[Dtype::I32])?;
    reader.check_shape(&counts_name, &counts, &[episodes], || {
        format!("[{episodes}] (one per episode of {grads_name})")
    })?;
    let window_counts = decode_i32(counts.data())
        .into_iter()
        .enumerate()
        .map(|(episode, count)| {
            u32::try_from(count)
                .ok()
                .filter(|&c| c as usize <= max_windows)
                .ok_or_else(|| GradientBufferError::WindowCount {
                    path: reader.path().to_owned(),
                    tensor: counts_name.clone(),
                    episode,
                    count,
                    max: max_windows,
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let storage = match dtype {
        GradientDtype::F16 => {
            let values = decode_f16(grads.data());
            reader.check_finite(&grads_name, values.iter().map(|v| v.to_f32()))?;
            Storage::F16(values)
        }
        GradientDtype::F32 => {
            let values = decode_f32(grads.data());
            reader.check_finite(&grads_name, values.iter().copied())?;
            Storage::F32(values)
        }
    };
    Ok(HypothesisGradients {
        name: name.to_owned(),
        window_counts,
        max_windows,
        storage,
    })
}

/// Collects episodes of window gradients per hypothesis (the trainer's
/// side); [`finish`](GradientBufferWriter::finish) pads them into a buffer.
#[derive(Debug, Clone)]
pub struct GradientBufferWriter {
    window_length: u32,
    dtype: GradientDtype,
    source_model: String,
    /// Per hypothesis, in first-seen order: window counts and the windows
    /// back to back (unpadded).
    pending: Vec<(String, Vec<u32>, Storage)>,
}

impl GradientBufferWriter {
    pub fn new(
        window_length: u32,
        dtype: GradientDtype,
        source_model: impl Into<String>,
    ) -> Result<Self, GradientBufferError> {
        if window_length == 0 {
            return Err(GradientBufferError::WindowLength);
        }
        Ok(Self {
            window_length,
            dtype,
            source_model: source_model.into(),
            pending: Vec::new(),
        })
    }

    /// Adds one episode: `windows[w]` is the actor-loss gradient of window
    /// `w` (steps `[wL, (w+1)L)`), [`ACTOR_PARAMS`] values in layout order.
    /// Values must be finite in the storage precision.
    pub fn add_episode(
        &mut self,
        hypothesis: &str,
        windows: &[Vec<f32>],
    ) -> Result<(), GradientBufferError> {
        for (window, g) in windows.iter().enumerate() {
            let error = |index: usize, value: f32| GradientBufferError::NonFinite {
                hypothesis: hypothesis.to_owned(),
                window,
                index,
                value,
                dtype: self.dtype,
            };
            if g.len() != ACTOR_PARAMS {
                return Err(GradientBufferError::GradientLength {
                    hypothesis: hypothesis.to_owned(),
                    window,
                    found: g.len(),
                });
            }
            let representable = |v: f32| match self.dtype {
                GradientDtype::F16 => f16::from_f32(v).is_finite(),
                GradientDtype::F32 => v.is_finite(),
            };
            if let Some(index) = g.iter().position(|&v| !representable(v)) {
                return Err(error(index, g[index]));
            }
        }
        let slot = match self.pending.iter().position(|(n, _, _)| n == hypothesis) {
            Some(i) => i,
            None => {
                self.pending
                    .push((hypothesis.to_owned(), Vec::new(), Storage::new(self.dtype)));
                self.pending.len() - 1
            }
        };
        let (_, counts, storage) = &mut self.pending[slot];
        counts.push(windows.len() as u32);
        windows.iter().for_each(|g| storage.push(g));
        Ok(())
    }

    /// Pads every episode to its hypothesis's longest and returns the buffer.
    pub fn finish(self) -> Result<GradientBuffer, GradientBufferError> {
        if self.pending.is_empty() {
            return Err(GradientBufferError::NoEpisodes);
        }
        let hypotheses = self
            .pending
            .into_iter()
            .map(|(name, window_counts, ragged)| {
                let max_windows = window_counts.iter().copied().max().unwrap_or(0) as usize;
                let mut storage = Storage::new(self.dtype);
                let mut start = 0;
                let mut window = vec![0.0f32; ACTOR_PARAMS];
                for &count in &window_counts {
                    for _ in 0..count {
                        ragged.read_into(start, &mut window);
                        storage.push(&window);
                        start += ACTOR_PARAMS;
                    }
                    storage.push_zeros((max_windows - count as usize) * ACTOR_PARAMS);
                }
                HypothesisGradients {
                    name,
                    window_counts,
                    max_windows,
                    storage,
                }
            })
            .collect();
        Ok(GradientBuffer {
            window_length: self.window_length,
            dtype: self.dtype,
            source_model: self.source_model,
            hypotheses,
        })
    }

    /// [`finish`](GradientBufferWriter::finish), then
    /// [`GradientBuffer::save`].
    pub fn save(self, path: impl AsRef<Path>) -> Result<GradientBuffer, GradientBufferError> {
        let buffer = self.finish()?;
        buffer.save(path)?;
        Ok(buffer)
    }
}
