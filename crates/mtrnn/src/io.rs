//! Safetensors files: atomic writes and checked reads.
//!
//! # Model file layout (`format = "mtrnn/1"`)
//!
//! | tensor     | dtype       | shape    | meaning                                                      |
//! |------------|-------------|----------|--------------------------------------------------------------|
//! | `weights`  | F32 or F64  | `[N, N]` | `W[i][j]`: row = target neuron i, column = source neuron j; zero outside the mask |
//! | `bias`     | same        | `[N]`    | `b_i`                                                        |
//! | `tau`      | same        | `[N]`    | time constant of each neuron                                 |
//! | `mask`     | U8          | `[N, N]` | 1 where `j -> i` is connected                                |
//! | `init_u`   | same        | `[R, N]` | learned initial internal states u(0), one row per sequence (R = 1 when shared) |
//! | `extra.*`  | F32         | any      | caller tensors (normalisation bounds, for example)           |
//!
//! Neurons are ordered group by group as in the config (IO first). The
//! header metadata holds `format`, `dtype` and `config` (the
//! [`crate::MtrnnConfig`] as JSON), plus caller entries under `extra.*`.
//! Checkpoints (`format = "mtrnn-checkpoint/1"`) add `opt.m.*`, `opt.v.*`
//! (optimizer moments for `weights`, `bias`, `init_u`), optionally `best.*`
//! (best parameters so far), and metadata `train_config` and
//! `trainer_state` (JSON).

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

use crate::error::{MtrnnError, Result};
use crate::float::Float;

/// Writes `bytes` to `path` atomically: a temporary file in the same
/// directory, flushed and synced, then renamed over the target. A crash
/// leaves either the old file or the new one, never half of one.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |source| MtrnnError::Io {
        path: path.to_path_buf(),
        source,
    };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        // The usual mode of a published file, whatever the umask.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            f.set_permissions(std::fs::Permissions::from_mode(0o644))?;
        }
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

/// One tensor to write.
pub(crate) struct OutTensor {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

impl OutTensor {
    pub(crate) fn float<T: Float>(name: impl Into<String>, shape: Vec<usize>, data: &[T]) -> Self {
        Self {
            name: name.into(),
            dtype: T::DTYPE,
            shape,
            bytes: T::slice_to_le_bytes(data),
        }
    }
}

/// Serialises tensors and metadata and writes them atomically.
pub(crate) fn write_tensors(
    path: &Path,
    tensors: &[OutTensor],
    metadata: HashMap<String, String>,
) -> Result<()> {
    let views = tensors
        .iter()
        .map(|t| {
            safetensors::tensor::TensorView::new(t.dtype, t.shape.clone(), &t.bytes)
                .map(|v| (t.name.clone(), v))
        })
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| MtrnnError::Format {
            path: path.to_path_buf(),
            reason: format!("cannot build tensor: {e}"),
        })?;
    let bytes = safetensors::serialize(views, Some(metadata))
        .map_err(|e| e.to_string())
        .and_then(|mut b| canonical_header(&mut b).map(|()| b))
        .map_err(|e| MtrnnError::Format {
            path: path.to_path_buf(),
            reason: format!("cannot serialise: {e}"),
        })?;
    atomic_write(path, &bytes)
}

/// Rewrites the JSON header of the safetensors buffer `bytes` in place with
/// its keys sorted at every level, so that a file's bytes are a function of
/// its contents (`safetensors::serialize` writes `__metadata__` in
/// `HashMap` order). Only the order changes, so the header keeps its padded
/// length and the data section and its offsets stay as they are.
fn canonical_header(bytes: &mut [u8]) -> std::result::Result<(), String> {
    let n = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
        .ok_or("no header length")?;
    let header = usize::try_from(n)
        .ok()
        .and_then(|n| bytes.get_mut(8..n.checked_add(8)?))
        .ok_or("header length past the end")?;
    let mut value: serde_json::Value =
        serde_json::from_slice(header).map_err(|e| format!("header: {e}"))?;
    value.sort_all_objects();
    let mut canonical = serde_json::to_vec(&value).map_err(|e| format!("header: {e}"))?;
    if canonical.len() > header.len() {
        return Err("the sorted header is longer than the original".into());
    }
    canonical.resize(header.len(), b' ');
    header.copy_from_slice(&canonical);
    Ok(())
}

/// Reads a whole file.
pub(crate) fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| MtrnnError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// A parsed safetensors file with checked accessors.
pub(crate) struct Loaded<'a> {
    pub path: PathBuf,
    pub st: SafeTensors<'a>,
    pub metadata: HashMap<String, String>,
}

impl<'a> Loaded<'a> {
    pub(crate) fn parse(path: &Path, bytes: &'a [u8]) -> Result<Self> {
        let fmt = |reason: String| MtrnnError::Format {
            path: path.to_path_buf(),
            reason,
        };
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| {
            fmt(format!(
                "not a readable safetensors file (truncated or corrupted?): {e}"
            ))
        })?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| {
            fmt(format!(
                "not a readable safetensors file (truncated or corrupted?): {e}"
            ))
        })?;
        Ok(Self {
            path: path.to_path_buf(),
            st,
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }

    pub(crate) fn err(&self, reason: impl Into<String>) -> MtrnnError {
        MtrnnError::Format {
            path: self.path.clone(),
            reason: reason.into(),
        }
    }

    pub(crate) fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(|s| s.as_str())
            .ok_or_else(|| self.err(format!("metadata entry `{key}` is missing")))
    }

    pub(crate) fn has(&self, name: &str) -> bool {
        self.st.tensor(name).is_ok()
    }

    /// A float tensor of exactly `shape`, converted to `T`, all finite.
    pub(crate) fn float<T: Float>(&self, name: &str, shape: &[usize]) -> Result<Vec<T>> {
        let view = self
            .st
            .tensor(name)
            .map_err(|_| self.err(format!("tensor `{name}` is missing")))?;
        if view.shape() != shape {
            return Err(self.err(format!(
                "tensor `{name}` has shape {:?}, but the config implies {:?}",
                view.shape(),
                shape
            )));
        }
        let data: Vec<T> = match view.dtype() {
            Dtype::F32 => f32::slice_from_le_bytes(view.data())
                .map(|v| v.into_iter().map(|x| T::from_f64(x as f64)).collect()),
            Dtype::F64 => f64::slice_from_le_bytes(view.data())
                .map(|v| v.into_iter().map(T::from_f64).collect()),
            other => {
                return Err(self.err(format!(
                    "tensor `{name}` has dtype {other:?}; expected F32 or F64"
                )))
            }
        }
        .ok_or_else(|| self.err(format!("tensor `{name}` has a partial element")))?;
        if let Some(i) = data.iter().position(|x| !x.is_finite()) {
            return Err(self.err(format!(
                "tensor `{name}` holds a non-finite value ({:?}) at flat index {i}",
                data[i]
            )));
        }
        Ok(data)
    }

    /// A U8 tensor of exactly `shape`.
    pub(crate) fn bytes(&self, name: &str, shape: &[usize]) -> Result<Vec<u8>> {
        let view = self
            .st
            .tensor(name)
            .map_err(|_| self.err(format!("tensor `{name}` is missing")))?;
        if view.shape() != shape || view.dtype() != Dtype::U8 {
            return Err(self.err(format!(
                "tensor `{name}` is {:?} {:?}; expected U8 {:?}",
                view.dtype(),
                view.shape(),
                shape
            )));
        }
        Ok(view.data().to_vec())
    }

    /// Caller tensors and metadata stored under `extra.`.
    pub(crate) fn extras(&self) -> Result<Extras> {
        let mut ex = Extras::default();
        for (k, v) in &self.metadata {
            if let Some(key) = k.strip_prefix("extra.") {
                ex.metadata.insert(key.to_string(), v.clone());
            }
        }
        for (name, view) in self.st.tensors() {
            if let Some(key) = name.strip_prefix("extra.") {
                let shape = view.shape().to_vec();
                let data = self.float::<f32>(&name, &shape)?;
                ex.tensors
                    .insert(key.to_string(), ExtraTensor { shape, data });
            }
        }
        Ok(ex)
    }
}

/// A caller tensor stored beside a model (as F32).
#[derive(Clone, Debug, PartialEq, Default)]
pub struct ExtraTensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Row-major data; its length is the product of `shape`.
    pub data: Vec<f32>,
}

/// Caller data saved with a model, such as the normalisation bounds the
/// model was trained under: string metadata and f32 tensors.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Extras {
    /// String entries (stored as metadata `extra.<key>`).
    pub metadata: BTreeMap<String, String>,
    /// Tensors (stored as `extra.<name>`).
    pub tensors: BTreeMap<String, ExtraTensor>,
}

impl Extras {
    pub(crate) fn append_to(
        &self,
        tensors: &mut Vec<OutTensor>,
        meta: &mut HashMap<String, String>,
    ) -> Result<()> {
        for (k, v) in &self.metadata {
            meta.insert(format!("extra.{k}"), v.clone());
        }
        for (k, t) in &self.tensors {
            let expected: usize = t.shape.iter().product();
            if expected != t.data.len() {
                return Err(MtrnnError::Shape {
                    what: format!("extra tensor `{k}`"),
                    expected: format!("{expected} values for shape {:?}", t.shape),
                    got: format!("{} values", t.data.len()),
                });
            }
            crate::error::check_finite(&t.data, &format!("extra tensor `{k}`"))?;
            tensors.push(OutTensor::float(
                format!("extra.{k}"),
                t.shape.clone(),
                &t.data,
            ));
        }
        Ok(())
    }
}
