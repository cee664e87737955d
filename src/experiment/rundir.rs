//! The run directory's stage cache: which files a stage made, from which
//! settings and inputs, and whether they are still those files.
//!
//! Each cached stage `S` (data, CAE, MTRNN) and the report have a key,
//! `S.key.json`, written **last**, after every file of the stage:
//!
//! - `settings`: the stage's own settings;
//! - `inputs`: the digest (SHA-256) of the key of every stage it was made
//!   from, so a stage is reused only on the very files it was made from;
//! - `files`: the SHA-256 and size of every file the stage wrote.
//!
//! Remaking a stage starts by deleting its key, so a stage that is killed
//! half way leaves no key and is remade on the next run, never reused with
//! a mix of old and new files. A stage is reused only when its key exists,
//! its settings and inputs are the ones asked for, and every file it lists
//! hashes to the value in the key; otherwise the reason is printed and the
//! stage is remade. Outputs are written atomically (temporary file, then
//! rename), so a file is either the old one or the new one.
//!
//! For tests, the environment variable [`KILL_AFTER`] names a file (or the
//! event `trials`): the process kills itself with `SIGKILL` right after
//! writing it, as a user's `kill -9` would, with no unwinding and no
//! destructor run.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::plot::atomic_write;

/// The environment variable of the fault-injection hook: the name of a
/// run-directory file (or `trials`) after which the process kills itself.
pub const KILL_AFTER: &str = "MOTION_SWITCHING_KILL_AFTER";

/// The format tag of a stage key.
const KEY_FORMAT: &str = "motion-switching/stage-key/2";

/// One file a stage wrote.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileHash {
    /// SHA-256 of the contents, lower-case hex.
    pub sha256: String,
    /// Size in bytes.
    pub bytes: u64,
}

/// A stage's key, as `S.key.json` holds it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageKey {
    /// The key format, `motion-switching/stage-key/2`.
    pub format: String,
    /// The stage's settings.
    pub settings: serde_json::Value,
    /// Digest of the key of each stage this one was made from.
    pub inputs: BTreeMap<String, String>,
    /// Every file the stage wrote, by name in the run directory.
    pub files: BTreeMap<String, FileHash>,
}

/// Whether a cached stage can be reused.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Reuse {
    /// Every file is the one the key describes.
    Valid,
    /// Why not: the stage has to be remade.
    Stale(String),
}

/// A run directory.
#[derive(Clone, Debug)]
pub struct RunDir {
    root: PathBuf,
}

/// SHA-256 of a file and its size.
///
/// # Errors
/// When the file cannot be read.
pub fn hash_file(path: &Path) -> Result<FileHash> {
    let mut f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("reading {}", path.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok(FileHash {
        sha256: hex(&h.finalize()),
        bytes,
    })
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The fault-injection hook: kills the process (`SIGKILL`) when
/// [`KILL_AFTER`] names `event`.
pub fn fault_point(event: &str) {
    if std::env::var_os(KILL_AFTER).is_some_and(|v| v == event) {
        eprintln!("{KILL_AFTER}={event}: killing the process");
        let pid = std::process::id().to_string();
        let _ = std::process::Command::new("kill")
            .args(["-s", "KILL", &pid])
            .status();
        // Where no `kill` command exists: die as abruptly.
        std::process::abort();
    }
}

impl RunDir {
    /// The run directory at `root`, created if missing.
    ///
    /// # Errors
    /// When it cannot be created.
    pub fn create(root: impl Into<PathBuf>) -> Result<RunDir> {
        let root = root.into();
        std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
        Ok(RunDir { root })
    }

    /// Its path.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The path of a file in it.
    pub fn path(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }

    fn key_path(&self, stage: &str) -> PathBuf {
        self.path(&format!("{stage}.key.json"))
    }

    /// The key of `stage`, if it has a readable one.
    pub fn key(&self, stage: &str) -> Option<StageKey> {
        let text = std::fs::read_to_string(self.key_path(stage)).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// The digest of `stage`'s key file (what a later stage records as its
    /// input), if it has one.
    pub fn digest(&self, stage: &str) -> Option<String> {
        let bytes = std::fs::read(self.key_path(stage)).ok()?;
        Some(hex(&Sha256::digest(&bytes)))
    }

    /// Whether `stage` can be reused with `settings`, made from `inputs`
    /// (stage names whose current keys it must have been made from).
    ///
    /// # Errors
    /// When the settings cannot be serialised.
    pub fn check<T: Serialize>(&self, stage: &str, settings: &T, inputs: &[&str]) -> Result<Reuse> {
        let path = self.key_path(stage);
        let Ok(text) = std::fs::read_to_string(&path) else {
            return Ok(Reuse::Stale(format!("no {}", file_name(&path))));
        };
        let key: StageKey = match serde_json::from_str(&text) {
            Ok(k) => k,
            Err(e) => {
                return Ok(Reuse::Stale(format!(
                    "{} is unreadable or from an older version ({e})",
                    file_name(&path)
                )))
            }
        };
        if key.format != KEY_FORMAT {
            return Ok(Reuse::Stale(format!(
                "{} has format '{}', not '{KEY_FORMAT}'",
                file_name(&path),
                key.format
            )));
        }
        if key.settings != serde_json::to_value(settings)? {
            return Ok(Reuse::Stale("its settings changed".into()));
        }
        let want = self.inputs(inputs);
        if key.inputs != want {
            let changed: Vec<&str> = inputs
                .iter()
                .copied()
                .filter(|s| key.inputs.get(*s) != want.get(*s))
                .collect();
            return Ok(Reuse::Stale(format!(
                "it was made from another {}",
                changed.join(" and ")
            )));
        }
        for (name, want) in &key.files {
            let p = self.path(name);
            if !p.is_file() {
                return Ok(Reuse::Stale(format!("{name} is missing")));
            }
            let got = hash_file(&p)?;
            if got.bytes != want.bytes {
                return Ok(Reuse::Stale(format!(
                    "{name} has {} bytes, its key says {}",
                    got.bytes, want.bytes
                )));
            }
            if got.sha256 != want.sha256 {
                return Ok(Reuse::Stale(format!(
                    "{name} changed since the stage wrote it (SHA-256 differs from its key)"
                )));
            }
        }
        Ok(Reuse::Valid)
    }

    fn inputs(&self, inputs: &[&str]) -> BTreeMap<String, String> {
        inputs
            .iter()
            .map(|s| (s.to_string(), self.digest(s).unwrap_or_default()))
            .collect()
    }

    /// Starts (re)making `stage`: deletes its key first, so that until
    /// [`RunDir::finish`] nothing of it is reused.
    ///
    /// # Errors
    /// When the key exists and cannot be deleted.
    pub fn begin(&self, stage: &str) -> Result<()> {
        remove_if_present(&self.key_path(stage))
    }

    /// Writes a file of a stage atomically, then passes the fault point.
    ///
    /// # Errors
    /// When it cannot be written.
    pub fn write(&self, name: &str, bytes: &[u8]) -> Result<()> {
        atomic_write(&self.path(name), bytes)?;
        fault_point(name);
        Ok(())
    }

    /// Marks a file written by other code (a model's `save`): passes the
    /// fault point.
    pub fn wrote(&self, name: &str) {
        fault_point(name);
    }

    /// Finishes `stage`: hashes its `files` and writes its key, last.
    ///
    /// # Errors
    /// When a file cannot be read or the key cannot be written.
    pub fn finish<T: Serialize>(
        &self,
        stage: &str,
        settings: &T,
        inputs: &[&str],
        files: &[&str],
    ) -> Result<()> {
        let mut hashed = BTreeMap::new();
        for f in files {
            hashed.insert(f.to_string(), hash_file(&self.path(f))?);
        }
        let key = StageKey {
            format: KEY_FORMAT.into(),
            settings: serde_json::to_value(settings)?,
            inputs: self.inputs(inputs),
            files: hashed,
        };
        let name = format!("{stage}.key.json");
        self.write(&name, serde_json::to_string_pretty(&key)?.as_bytes())
    }

    /// Deletes `stage`'s key and then every file it lists (the outputs of a
    /// stage that is being replaced, such as an earlier run's report).
    ///
    /// # Errors
    /// When a file exists and cannot be deleted.
    pub fn discard(&self, stage: &str, also: &[&str]) -> Result<()> {
        let listed = self.key(stage).map(|k| k.files).unwrap_or_default();
        self.begin(stage)?;
        for name in listed
            .keys()
            .map(String::as_str)
            .chain(also.iter().copied())
        {
            remove_if_present(&self.path(name))?;
        }
        Ok(())
    }
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into())
}

/// Deletes a file; one that is not there is no error.
pub(crate) fn remove_if_present(p: &Path) -> Result<()> {
    match std::fs::remove_file(p) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e).with_context(|| format!("removing {}", p.display())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stage_is_reused_only_on_the_files_its_key_describes() {
        let d = tempfile::tempdir().unwrap();
        let rd = RunDir::create(d.path()).unwrap();
        assert!(matches!(rd.check("a", &1, &[]).unwrap(), Reuse::Stale(_)));
        rd.begin("a").unwrap();
        rd.write("x.bin", b"hello").unwrap();
        rd.finish("a", &1, &[], &["x.bin"]).unwrap();
        assert_eq!(rd.check("a", &1, &[]).unwrap(), Reuse::Valid);
        assert!(matches!(rd.check("a", &2, &[]).unwrap(), Reuse::Stale(_)));
        // A later stage records the first one's key.
        rd.write("y.bin", b"world").unwrap();
        rd.finish("b", &0, &["a"], &["y.bin"]).unwrap();
        assert_eq!(rd.check("b", &0, &["a"]).unwrap(), Reuse::Valid);
        // Remade identically: still valid; remade otherwise: stale.
        rd.begin("a").unwrap();
        assert!(matches!(
            rd.check("b", &0, &["a"]).unwrap(),
            Reuse::Stale(_)
        ));
        rd.write("x.bin", b"hello").unwrap();
        rd.finish("a", &1, &[], &["x.bin"]).unwrap();
        assert_eq!(rd.check("b", &0, &["a"]).unwrap(), Reuse::Valid);
        rd.write("x.bin", b"hellp").unwrap();
        let Reuse::Stale(why) = rd.check("a", &1, &[]).unwrap() else {
            panic!("a changed file was accepted")
        };
        assert!(why.contains("x.bin"), "{why}");
        rd.write("x.bin", b"hello!").unwrap();
        let Reuse::Stale(why) = rd.check("a", &1, &[]).unwrap() else {
            panic!("a longer file was accepted")
        };
        assert!(why.contains("bytes"), "{why}");
        std::fs::remove_file(rd.path("x.bin")).unwrap();
        let Reuse::Stale(why) = rd.check("a", &1, &[]).unwrap() else {
            panic!("a missing file was accepted")
        };
        assert!(why.contains("missing"), "{why}");
    }

    #[test]
    fn discard_removes_the_key_and_the_listed_files() {
        let d = tempfile::tempdir().unwrap();
        let rd = RunDir::create(d.path()).unwrap();
        rd.write("r.json", b"{}").unwrap();
        rd.write("extra.txt", b"-").unwrap();
        rd.finish("report", &0, &[], &["r.json"]).unwrap();
        rd.discard("report", &["extra.txt", "never-there"]).unwrap();
        for f in ["report.key.json", "r.json", "extra.txt"] {
            assert!(!rd.path(f).exists(), "{f}");
        }
    }
}
