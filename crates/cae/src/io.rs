//! File helpers: atomic writes and safetensors parsing that tells a
//! truncated file from a corrupt one.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use candle_core::{Device, Tensor};
use safetensors::tensor::{Dtype, SafeTensorError, TensorView};
use safetensors::SafeTensors;

use crate::error::{Error, Result};

/// Writes `bytes` to `path` atomically: a temporary file in the same
/// directory, synced, then renamed over `path`.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir).map_err(|e| Error::io(dir, e))?;
    tmp.write_all(bytes).map_err(|e| Error::io(path, e))?;
    // Temporary files are created private (0600); a weights file is not.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))
            .map_err(|e| Error::io(path, e))?;
    }
    tmp.as_file().sync_all().map_err(|e| Error::io(path, e))?;
    tmp.persist(path).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}

/// Reads a whole file.
pub(crate) fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Parses safetensors bytes, reporting a file that ends early as
/// [`Error::Truncated`] and anything else malformed as [`Error::Corrupt`].
pub(crate) fn parse<'a>(path: &Path, bytes: &'a [u8]) -> Result<Parsed<'a>> {
    let got = bytes.len() as u64;
    let truncated = |expected: u64| Error::Truncated {
        path: path.to_path_buf(),
        expected,
        got,
    };
    if bytes.len() < 8 {
        return Err(truncated(8));
    }
    let mut n8 = [0u8; 8];
    n8.copy_from_slice(&bytes[..8]);
    let n = u64::from_le_bytes(n8);
    if n > 100_000_000 {
        return Err(Error::Corrupt {
            path: path.to_path_buf(),
            reason: format!("header length {n} is implausible"),
        });
    }
    if 8 + n > got {
        return Err(truncated(8 + n));
    }
    match SafeTensors::deserialize(bytes) {
        Ok(st) => {
            let meta = SafeTensors::read_metadata(bytes)
                .ok()
                .and_then(|(_, m)| m.metadata().clone())
                .unwrap_or_default();
            Ok(Parsed { st, meta })
        }
        Err(SafeTensorError::MetadataIncompleteBuffer) => {
            // Work out how long the header says the file is.
            let header = &bytes[8..8 + n as usize];
            let end = serde_json::from_slice::<serde_json::Value>(header)
                .ok()
                .and_then(|v| {
                    v.as_object().map(|o| {
                        o.iter()
                            .filter(|(k, _)| k.as_str() != "__metadata__")
                            .filter_map(|(_, t)| t.get("data_offsets")?.get(1)?.as_u64())
                            .max()
                            .unwrap_or(0)
                    })
                })
                .unwrap_or(0);
            let expected = 8 + n + end;
            if expected > got {
                Err(truncated(expected))
            } else {
                Err(Error::Corrupt {
                    path: path.to_path_buf(),
                    reason: format!(
                        "{} bytes past the announced end of the data",
                        got - expected
                    ),
                })
            }
        }
        Err(e) => Err(Error::Corrupt {
            path: path.to_path_buf(),
            reason: e.to_string(),
        }),
    }
}

/// A parsed safetensors file and its string metadata.
pub(crate) struct Parsed<'a> {
    pub st: SafeTensors<'a>,
    pub meta: HashMap<String, String>,
}

impl<'a> std::ops::Deref for Parsed<'a> {
    type Target = SafeTensors<'a>;
    fn deref(&self) -> &SafeTensors<'a> {
        &self.st
    }
}

/// A metadata value, or a [`Error::Corrupt`] naming the missing key.
pub(crate) fn meta<'a>(path: &Path, st: &'a Parsed<'_>, key: &str) -> Result<&'a str> {
    st.meta
        .get(key)
        .map(String::as_str)
        .ok_or_else(|| Error::Corrupt {
            path: path.to_path_buf(),
            reason: format!("metadata key `{key}` is missing"),
        })
}

/// The f32 values of a tensor view, all finite: a NaN or an infinity is an
/// [`Error::Corrupt`] naming the file and the tensor.
pub(crate) fn f32s(path: &Path, name: &str, view: &TensorView<'_>) -> Result<Vec<f32>> {
    if view.dtype() != Dtype::F32 {
        return Err(Error::CheckpointMismatch {
            path: path.to_path_buf(),
            reason: format!("tensor `{name}` has dtype {:?}, expected F32", view.dtype()),
        });
    }
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(i) = values.iter().position(|x| !x.is_finite()) {
        return Err(Error::Corrupt {
            path: path.to_path_buf(),
            reason: format!(
                "tensor `{name}` holds a non-finite value ({}) at flat index {i}",
                values[i]
            ),
        });
    }
    Ok(values)
}

/// Little-endian bytes of an f32 tensor.
pub(crate) fn tensor_bytes(t: &Tensor) -> Result<Vec<u8>> {
    let v = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(f32_bytes(&v))
}

/// Little-endian bytes of f32 values.
pub(crate) fn f32_bytes(v: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

/// An owned tensor to be written: name, shape, little-endian f32 bytes.
pub(crate) struct Entry {
    pub name: String,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

/// Serialises entries plus string metadata to safetensors bytes, with the
/// header in canonical order (see [`canonical_header`]): the same contents
/// give the same bytes.
pub(crate) fn serialize(
    path: &Path,
    entries: &[Entry],
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>> {
    let views = entries
        .iter()
        .map(|e| {
            Ok((
                e.name.clone(),
                TensorView::new(Dtype::F32, e.shape.clone(), &e.bytes)?,
            ))
        })
        .collect::<std::result::Result<Vec<_>, SafeTensorError>>()
        .map_err(|e| Error::Corrupt {
            path: path.to_path_buf(),
            reason: format!("cannot serialise: {e}"),
        })?;
    safetensors::serialize(views, Some(metadata))
        .map_err(|e| e.to_string())
        .and_then(|mut b| canonical_header(&mut b).map(|()| b))
        .map_err(|e| Error::Corrupt {
            path: path.to_path_buf(),
            reason: format!("cannot serialise: {e}"),
        })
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

/// A CPU tensor from f32 values.
pub(crate) fn tensor(v: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}
