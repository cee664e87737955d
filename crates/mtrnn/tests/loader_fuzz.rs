//! The model and checkpoint loaders under random damage (truncations, byte
//! flips anywhere, the header included, runs of 0xff): every damaged file
//! is an error naming it, or loads with every value finite, and never
//! panics. Also: saved files are byte for byte the same from save to save,
//! and get mode 0644.

mod common;

use std::path::{Path, PathBuf};

use common::{randomise, small_config};
use mtrnn::{Mtrnn, MtrnnError, TrainConfig, Trainer};
use proptest::prelude::*;
use proptest::sample::Index;

/// A small model with random biases and initial states.
fn model() -> Mtrnn<f32> {
    let mut m = Mtrnn::<f32>::new(small_config(2), 3).unwrap();
    randomise(&mut m, 3);
    m
}

/// The bytes of a valid model file and of a valid checkpoint.
fn valid_files() -> (Vec<u8>, Vec<u8>) {
    let dir = tempfile::tempdir().unwrap();
    let (mp, cp) = (dir.path().join("m"), dir.path().join("c"));
    model().save(&mp).unwrap();
    Trainer::new(model(), TrainConfig::default())
        .unwrap()
        .save_checkpoint(&cp)
        .unwrap();
    (std::fs::read(mp).unwrap(), std::fs::read(cp).unwrap())
}

/// One kind of damage to a file.
#[derive(Clone, Debug)]
enum Damage {
    /// Keep this many bytes (an index into `0..len`).
    Truncate(Index),
    /// XOR these bytes with these non-zero masks; `true` puts the byte in
    /// the 8-byte length and JSON header, `false` anywhere.
    Flip(Vec<(bool, Index, u8)>),
    /// Overwrite this many bytes (1 to 16) from here with 0xff, as in the
    /// issue's example: in float data that makes NaNs.
    Fill(Index, usize),
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        any::<Index>().prop_map(Damage::Truncate),
        prop::collection::vec((any::<bool>(), any::<Index>(), 1u8..=255), 1..=16)
            .prop_map(Damage::Flip),
        (any::<Index>(), 1usize..=16).prop_map(|(at, len)| Damage::Fill(at, len)),
    ]
}

fn apply(bytes: &[u8], damage: &Damage) -> Vec<u8> {
    match damage {
        Damage::Truncate(cut) => bytes[..cut.index(bytes.len())].to_vec(),
        Damage::Flip(flips) => {
            let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
            let mut out = bytes.to_vec();
            for (in_header, at, mask) in flips {
                let k = at.index(if *in_header { header } else { bytes.len() });
                out[k] ^= mask;
            }
            out
        }
        Damage::Fill(at, len) => {
            let mut out = bytes.to_vec();
            let k = at.index(bytes.len());
            let end = (k + len).min(bytes.len());
            out[k..end].fill(0xff);
            out
        }
    }
}

fn all_finite(m: &Mtrnn<f32>) -> bool {
    [m.weights(), m.bias(), m.initial_states(), m.taus()]
        .iter()
        .all(|v| v.iter().all(|x| x.is_finite()))
}

/// Either an error whose message names `path`, or a model of finite values.
fn check(path: &Path, loaded: Result<&Mtrnn<f32>, &MtrnnError>) -> Result<(), TestCaseError> {
    match loaded {
        Err(e) => prop_assert!(
            e.to_string().contains(&path.display().to_string()),
            "error does not name the file: {e}"
        ),
        Ok(m) => prop_assert!(all_finite(m), "a loaded model holds a non-finite value"),
    }
    Ok(())
}

fn damaged(dir: &Path, name: &str, bytes: &[u8], d: &Damage) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, apply(bytes, d)).unwrap();
    p
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    /// `Mtrnn::load` (and `load_with_extras`) on a damaged model file.
    #[test]
    fn damaged_model_files_are_errors_naming_the_file(d in damage()) {
        let (bytes, _) = valid_files();
        let dir = tempfile::tempdir().unwrap();
        let p = damaged(dir.path(), "model.safetensors", &bytes, &d);
        check(&p, Mtrnn::<f32>::load(&p).as_ref())?;
        if let Ok((_, extras)) = Mtrnn::<f32>::load_with_extras(&p) {
            for t in extras.tensors.values() {
                prop_assert!(t.data.iter().all(|x| x.is_finite()));
            }
        }
    }

    /// `Trainer::resume` on a damaged checkpoint.
    #[test]
    fn damaged_checkpoints_are_errors_naming_the_file(d in damage()) {
        let (_, bytes) = valid_files();
        let dir = tempfile::tempdir().unwrap();
        let p = damaged(dir.path(), "checkpoint.safetensors", &bytes, &d);
        check(&p, Trainer::<f32>::resume(&p, None).as_ref().map(|t| t.model()))?;
    }
}

/// Saving the same model again and again gives the same bytes (the
/// metadata map is a fresh `HashMap` each time, in a random order), and the
/// file still loads, here and in the `safetensors` crate's own reader.
#[test]
fn saves_are_byte_for_byte_identical() {
    let dir = tempfile::tempdir().unwrap();
    let m = model();
    let mut extras = mtrnn::Extras::default();
    for k in ["a", "b", "c", "d", "e"] {
        extras.metadata.insert(k.into(), format!("value {k}"));
    }
    let read = |name: &str| std::fs::read(dir.path().join(name)).unwrap();
    for i in 0..8 {
        m.save_with_extras(dir.path().join(format!("m{i}")), &extras)
            .unwrap();
        Trainer::new(m.clone(), TrainConfig::default())
            .unwrap()
            .save_checkpoint(dir.path().join(format!("c{i}")))
            .unwrap();
        assert_eq!(read(&format!("m{i}")), read("m0"), "model save {i} differs");
        assert_eq!(
            read(&format!("c{i}")),
            read("c0"),
            "checkpoint save {i} differs"
        );
    }
    for name in ["m0", "c0"] {
        let bytes = read(name);
        assert_eq!(u64::from_le_bytes(bytes[..8].try_into().unwrap()) % 8, 0);
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(st.tensor("bias").unwrap().shape(), [m.neurons()]);
    }
    let (back, ex) = Mtrnn::<f32>::load_with_extras(dir.path().join("m0")).unwrap();
    assert_eq!(back.weights(), m.weights());
    assert_eq!(ex.metadata, extras.metadata);
    let t = Trainer::<f32>::resume(dir.path().join("c0"), None).unwrap();
    assert_eq!(t.model().bias(), m.bias());
}

/// Model files and checkpoints are 0644, like the project's other outputs.
#[cfg(unix)]
#[test]
fn saved_files_are_mode_0644() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let (mp, cp) = (dir.path().join("m"), dir.path().join("c"));
    model().save(&mp).unwrap();
    Trainer::new(model(), TrainConfig::default())
        .unwrap()
        .save_checkpoint(&cp)
        .unwrap();
    for p in [mp, cp] {
        let mode = std::fs::metadata(&p).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o644, "{}: {mode:o}", p.display());
    }
}
