//! Atomic file writes: a temporary file in the destination's directory,
//! flushed and synced, then renamed over the destination.

use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::Path;

use tempfile::NamedTempFile;

use crate::error::{Error, Result};

/// Temporary files are created private (0600); give the final file the
/// usual permissions of a newly created file (0644) before it replaces the
/// destination.
fn publishable(file: &std::fs::File) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        file.set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    #[cfg(not(unix))]
    let _ = file;
    Ok(())
}

fn temp_beside(path: &Path) -> Result<NamedTempFile> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let stem = path
        .file_name()
        .map(|n| format!(".{}.", n.to_string_lossy()))
        .unwrap_or_else(|| ".sequencer.".to_string());
    tempfile::Builder::new()
        .prefix(&stem)
        .suffix(".partial")
        .tempfile_in(dir)
        .map_err(|e| Error::io(dir, e))
}

fn finish(tmp: NamedTempFile, path: &Path) -> Result<()> {
    publishable(tmp.as_file()).map_err(|e| Error::io(path, e))?;
    tmp.as_file().sync_all().map_err(|e| Error::io(path, e))?;
    tmp.persist(path).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}

/// Writes `path` atomically: `write` fills a buffered temporary file in the
/// same directory, which then replaces `path` by a rename. On any error the
/// temporary file is removed and `path` is left untouched.
pub(crate) fn write_atomic<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<&File>) -> std::io::Result<()>,
{
    let tmp = temp_beside(path)?;
    {
        let mut w = BufWriter::new(tmp.as_file());
        write(&mut w).map_err(|e| Error::io(path, e))?;
        w.flush().map_err(|e| Error::io(path, e))?;
    }
    finish(tmp, path)
}

/// Writes `bytes` to `path` atomically (see [`write_atomic`]).
pub(crate) fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| w.write_all(bytes))
}

/// Like [`write_atomic`], for writers that want a file path: `write` gets
/// the temporary file's path and must write the whole content there.
pub(crate) fn write_atomic_via_path<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&Path) -> Result<()>,
{
    let tmp = temp_beside(path)?;
    write(tmp.path())?;
    // The writer may have replaced the file at the temporary path (e.g. by
    // its own rename), so publish and sync what the path names now.
    File::open(tmp.path())
        .and_then(|f| {
            publishable(&f)?;
            f.sync_all()
        })
        .map_err(|e| Error::io(path, e))?;
    tmp.persist(path).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}

/// Rewrites the JSON header of the safetensors data in `file` (a buffer in
/// a `Cursor` or an open file) in place with its keys sorted at every level,
/// so that the bytes are a function of the contents (`safetensors` writes
/// `__metadata__` in `HashMap` order). Only the order changes, so the header
/// keeps its padded length and the data and its offsets stay as they are.
pub(crate) fn canonical_header<F: Read + Write + Seek>(file: &mut F) -> std::io::Result<()> {
    let bad = |reason: &str| std::io::Error::new(std::io::ErrorKind::InvalidData, reason);
    let mut n8 = [0u8; 8];
    file.seek(SeekFrom::Start(0))?;
    file.read_exact(&mut n8)?;
    let n = usize::try_from(u64::from_le_bytes(n8))
        .ok()
        .filter(|&n| n <= 100_000_000)
        .ok_or_else(|| bad("implausible header length"))?;
    let mut header = vec![0; n];
    file.read_exact(&mut header)?;
    let mut value: serde_json::Value = serde_json::from_slice(&header)?;
    value.sort_all_objects();
    let mut canonical = serde_json::to_vec(&value)?;
    if canonical.len() > n {
        return Err(bad("the sorted header is longer than the original"));
    }
    canonical.resize(n, b' ');
    file.seek(SeekFrom::Start(8))?;
    file.write_all(&canonical)
}

/// Little-endian bytes of `f32` values.
pub(crate) fn f32_to_le(values: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(values.len() * 4);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// `f32` values from little-endian bytes (a trailing partial value is
/// ignored; callers check sizes first).
pub(crate) fn f32_from_le(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_and_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.bin");
        write_atomic(&p, |w| w.write_all(b"one")).unwrap();
        write_atomic(&p, |w| w.write_all(b"two")).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let e = write_atomic(&p, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("boom"))
        });
        assert!(e.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1, "temporary file left behind");
    }
}
