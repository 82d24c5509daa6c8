//! Strict safetensors reading and writing shared by model files and COLA
//! gradient buffers: every error names the file and the tensor, and a file
//! must hold exactly the tensors its format lists.

use half::f16;
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensorError, SafeTensors};
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

/// A safetensors file that could not be read, written, or does not hold
/// what its format requires.
#[derive(Debug, thiserror::Error)]
pub enum TensorFileError {
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: cannot write: {source}", path.display())]
    Write {
        path: PathBuf,
        source: SafeTensorError,
    },
    #[error("{}: not a valid safetensors file (truncated or corrupt?): {source}", path.display())]
    Parse {
        path: PathBuf,
        source: SafeTensorError,
    },
    #[error("{}: tensor {tensor} is missing", path.display())]
    MissingTensor { path: PathBuf, tensor: String },
    #[error("{}: unexpected tensor {tensor} (not part of this format)", path.display())]
    UnexpectedTensor { path: PathBuf, tensor: String },
    #[error("{}: tensor {tensor} has dtype {found}, expected {expected}", path.display())]
    Dtype {
        path: PathBuf,
        tensor: String,
        found: String,
        expected: String,
    },
    #[error("{}: tensor {tensor} has shape {found:?}, expected {expected}", path.display())]
    Shape {
        path: PathBuf,
        tensor: String,
        found: Vec<usize>,
        expected: String,
    },
    #[error("{}: tensor {tensor} element {index} is {value}, not finite", path.display())]
    NonFinite {
        path: PathBuf,
        tensor: String,
        index: usize,
        value: f32,
    },
    #[error("{}: metadata `{key}` {reason}", path.display())]
    Metadata {
        path: PathBuf,
        key: String,
        reason: String,
    },
}

/// The bytes of one safetensors file, read whole (model files and shipped
/// buffers are a few MB).
pub(crate) struct TensorFile {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl TensorFile {
    pub(crate) fn read(path: &Path) -> Result<Self, TensorFileError> {
        let bytes = std::fs::read(path).map_err(|source| TensorFileError::Read {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self {
            path: path.to_owned(),
            bytes,
        })
    }

    pub(crate) fn parse(&self) -> Result<TensorReader<'_>, TensorFileError> {
        let parse_error = |source| TensorFileError::Parse {
            path: self.path.clone(),
            source,
        };
        let (_, header) = SafeTensors::read_metadata(&self.bytes).map_err(parse_error)?;
        let tensors = SafeTensors::deserialize(&self.bytes).map_err(parse_error)?;
        Ok(TensorReader {
            path: &self.path,
            tensors,
            metadata: header.metadata().clone().unwrap_or_default(),
        })
    }
}

/// Checked access to the tensors of a parsed file.
pub(crate) struct TensorReader<'a> {
    path: &'a Path,
    tensors: SafeTensors<'a>,
    metadata: HashMap<String, String>,
}

impl<'a> TensorReader<'a> {
    pub(crate) fn path(&self) -> &Path {
        self.path
    }

    /// Every name in `expected` is present and nothing else is. Missing
    /// tensors are reported first, in `expected` order; unexpected ones in
    /// name order, so the message is deterministic.
    pub(crate) fn expect_exactly<S: AsRef<str>>(
        &self,
        expected: &[S],
    ) -> Result<(), TensorFileError> {
        let present: BTreeSet<&str> = self.tensors.names().into_iter().collect();
        if let Some(missing) = expected.iter().find(|n| !present.contains(n.as_ref())) {
            return Err(TensorFileError::MissingTensor {
                path: self.path.to_owned(),
                tensor: missing.as_ref().to_owned(),
            });
        }
        let wanted: BTreeSet<&str> = expected.iter().map(AsRef::as_ref).collect();
        match present.iter().find(|n| !wanted.contains(*n)) {
            Some(extra) => Err(TensorFileError::UnexpectedTensor {
                path: self.path.to_owned(),
                tensor: (*extra).to_owned(),
            }),
            None => Ok(()),
        }
    }

    /// A tensor that must exist with one of `dtypes`.
    pub(crate) fn view(
        &self,
        name: &str,
        dtypes: &[Dtype],
    ) -> Result<TensorView<'a>, TensorFileError> {
        let view = self
            .tensors
            .tensor(name)
            .map_err(|_| TensorFileError::MissingTensor {
                path: self.path.to_owned(),
                tensor: name.to_owned(),
            })?;
        if !dtypes.contains(&view.dtype()) {
            return Err(TensorFileError::Dtype {
                path: self.path.to_owned(),
                tensor: name.to_owned(),
                found: view.dtype().to_string(),
                expected: dtypes
                    .iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join(" or "),
            });
        }
        Ok(view)
    }

    /// Fails unless `view` has the shape `expected` (`described` is how the
    /// message writes it).
    pub(crate) fn check_shape(
        &self,
        name: &str,
        view: &TensorView<'_>,
        expected: &[usize],
        described: impl FnOnce() -> String,
    ) -> Result<(), TensorFileError> {
        if view.shape() == expected {
            Ok(())
        } else {
            Err(self.shape_error(name, view.shape(), described()))
        }
    }

    /// `expected` is written as the message should show it, e.g.
    /// `[episodes, max_windows, 3011]`.
    pub(crate) fn shape_error(
        &self,
        name: &str,
        found: &[usize],
        expected: String,
    ) -> TensorFileError {
        TensorFileError::Shape {
            path: self.path.to_owned(),
            tensor: name.to_owned(),
            found: found.to_vec(),
            expected,
        }
    }

    /// An F32 tensor of exactly `shape` with only finite values.
    pub(crate) fn finite_f32(
        &self,
        name: &str,
        shape: &[usize],
    ) -> Result<Vec<f32>, TensorFileError> {
        let view = self.view(name, &[Dtype::F32])?;
        self.check_shape(name, &view, shape, || format!("{shape:?}"))?;
        let values = decode_f32(view.data());
        self.check_finite(name, values.iter().copied())?;
        Ok(values)
    }

    /// Fails on the first NaN or infinity in `values`.
    pub(crate) fn check_finite(
        &self,
        name: &str,
        values: impl Iterator<Item = f32>,
    ) -> Result<(), TensorFileError> {
        match values.enumerate().find(|(_, v)| !v.is_finite()) {
            Some((index, value)) => Err(TensorFileError::NonFinite {
                path: self.path.to_owned(),
                tensor: name.to_owned(),
                index,
                value,
            }),
            None => Ok(()),
        }
    }

    /// A `__metadata__` entry that must be present.
    pub(crate) fn metadata(&self, key: &str) -> Result<&str, TensorFileError> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| self.metadata_error(key, "is missing".to_owned()))
    }

    pub(crate) fn metadata_error(&self, key: &str, reason: String) -> TensorFileError {
        TensorFileError::Metadata {
            path: self.path.to_owned(),
            key: key.to_owned(),
            reason,
        }
    }
}

fn decode<T, const N: usize>(bytes: &[u8], from_le: fn([u8; N]) -> T) -> Vec<T> {
    bytes
        .chunks_exact(N)
        .map(|c| from_le(c.try_into().expect("chunks_exact yields N bytes")))
        .collect()
}

pub(crate) fn decode_f32(bytes: &[u8]) -> Vec<f32> {
    decode(bytes, f32::from_le_bytes)
}

pub(crate) fn decode_f16(bytes: &[u8]) -> Vec<f16> {
    decode(bytes, f16::from_le_bytes)
}

pub(crate) fn decode_i32(bytes: &[u8]) -> Vec<i32> {
    decode(bytes, i32::from_le_bytes)
}

/// One tensor to write: its bytes are already little-endian.
pub(crate) struct OwnedTensor {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

impl OwnedTensor {
    pub(crate) fn f32(name: impl Into<String>, shape: &[usize], values: &[f32]) -> Self {
        Self {
            name: name.into(),
            dtype: Dtype::F32,
            shape: shape.to_vec(),
            bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }
}

/// Writes the tensors (and optional `__metadata__`) atomically: the
/// safetensors crate writes a sibling temporary file and renames it.
pub(crate) fn write_tensors(
    path: &Path,
    tensors: &[OwnedTensor],
    metadata: Option<HashMap<String, String>>,
) -> Result<(), TensorFileError> {
    let write_error = |source| TensorFileError::Write {
        path: path.to_owned(),
        source,
    };
    let views = tensors
        .iter()
        .map(|t| {
            TensorView::new(t.dtype, t.shape.clone(), &t.bytes).map(|view| (t.name.as_str(), view))
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(write_error)?;
    safetensors::serialize_to_file(views, metadata, path).map_err(write_error)
}
