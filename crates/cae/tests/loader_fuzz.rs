//! The weights and checkpoint loaders under random damage (truncations,
//! byte flips anywhere, the header included, runs of 0xff): every damaged
//! file is an error naming it, or loads with every weight finite, and never
//! panics. Also: NaNs in a weights file are an error naming the file and
//! the tensor, saved files are byte for byte the same from save to save,
//! and they get mode 0644.

use std::path::{Path, PathBuf};

use cae::{Cae, CaeConfig, TrainConfig, Trainer};
use proptest::prelude::*;
use proptest::sample::Index;

fn config() -> CaeConfig {
    CaeConfig {
        height: 16,
        width: 24,
        conv_channels: vec![6, 5, 4],
        hidden: 12,
        features: 3,
        batch_norm: true,
        ..CaeConfig::default()
    }
}

fn train_config() -> TrainConfig {
    TrainConfig {
        progress: false,
        ..TrainConfig::default()
    }
}

/// The bytes of a valid weights file and of a valid checkpoint.
fn valid_files() -> (Vec<u8>, Vec<u8>) {
    let dir = tempfile::tempdir().unwrap();
    let (wp, cp) = (dir.path().join("w"), dir.path().join("c"));
    let cae = Cae::new(config(), 1).unwrap();
    cae.save(&wp).unwrap();
    Trainer::new(&cae, train_config())
        .unwrap()
        .save_checkpoint(&cae, &cp)
        .unwrap();
    (std::fs::read(wp).unwrap(), std::fs::read(cp).unwrap())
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

fn damaged(dir: &Path, name: &str, bytes: &[u8], d: &Damage) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, apply(bytes, d)).unwrap();
    p
}

fn all_finite(cae: &Cae) -> bool {
    cae.params().iter().all(|p| {
        p.var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .all(|x| x.is_finite())
    })
}

/// Either an error whose message names `path`, or a model of finite weights.
fn check(path: &Path, loaded: Result<&Cae, &cae::Error>) -> Result<(), TestCaseError> {
    match loaded {
        Err(e) => prop_assert!(
            e.to_string().contains(&path.display().to_string()),
            "error does not name the file: {e}"
        ),
        Ok(cae) => prop_assert!(all_finite(cae), "a loaded model holds a non-finite weight"),
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    /// `Cae::load` and `Cae::load_weights` on a damaged weights file.
    #[test]
    fn damaged_weights_files_are_errors_naming_the_file(d in damage()) {
        let (bytes, _) = valid_files();
        let dir = tempfile::tempdir().unwrap();
        let p = damaged(dir.path(), "cae.safetensors", &bytes, &d);
        check(&p, Cae::load(&p).as_ref())?;
        let mut into = Cae::new(config(), 2).unwrap();
        let r = into.load_weights(&p);
        check(&p, r.as_ref().map(|()| &into))?;
    }

    /// `Trainer::resume` on a damaged checkpoint.
    #[test]
    fn damaged_checkpoints_are_errors_naming_the_file(d in damage()) {
        let (_, bytes) = valid_files();
        let dir = tempfile::tempdir().unwrap();
        let p = damaged(dir.path(), "checkpoint.safetensors", &bytes, &d);
        let mut into = Cae::new(config(), 2).unwrap();
        let r = Trainer::resume(&mut into, &p, train_config());
        check(&p, r.as_ref().map(|_| &into))?;
    }
}

/// The byte range of tensor `name`'s data in a safetensors buffer.
fn data_range(bytes: &[u8], name: &str) -> std::ops::Range<usize> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let data = st.tensor(name).unwrap().data();
    let start = data.as_ptr() as usize - bytes.as_ptr() as usize;
    start..start + data.len()
}

/// 16 bytes of 0xff (four NaNs) in the middle of `decoder.fc2.weight`: an
/// error naming the file and the tensor, from every loader, never a panic.
#[test]
fn nan_weights_are_an_error_naming_file_and_tensor() {
    let (weights, checkpoint) = valid_files();
    let dir = tempfile::tempdir().unwrap();
    let spoil = |bytes: &[u8], name: &str, file: &str| {
        let r = data_range(bytes, name);
        let mid = r.start + (r.len() / 2) / 4 * 4;
        let mut out = bytes.to_vec();
        out[mid..mid + 16].fill(0xff);
        let p = dir.path().join(file);
        std::fs::write(&p, out).unwrap();
        p
    };
    let names = |e: &cae::Error, p: &Path, tensor: &str| {
        let msg = e.to_string();
        assert!(
            msg.contains(&p.display().to_string()) && msg.contains(tensor),
            "{msg}"
        );
        assert!(msg.contains("non-finite"), "{msg}");
    };

    let p = spoil(&weights, "decoder.fc2.weight", "cae.safetensors");
    names(&Cae::load(&p).unwrap_err(), &p, "decoder.fc2.weight");
    let mut into = Cae::new(config(), 2).unwrap();
    let values = |cae: &Cae| -> Vec<Vec<f32>> {
        let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1().unwrap();
        cae.snapshot().unwrap().iter().map(flat).collect()
    };
    let before = values(&into);
    names(
        &into.load_weights(&p).unwrap_err(),
        &p,
        "decoder.fc2.weight",
    );
    assert_eq!(
        values(&into),
        before,
        "a failed load leaves the model as it was"
    );

    for tensor in ["model.decoder.fc2.weight", "adam.v.encoder.fc1.weight"] {
        let p = spoil(&checkpoint, tensor, "checkpoint.safetensors");
        let mut into = Cae::new(config(), 2).unwrap();
        match Trainer::resume(&mut into, &p, train_config()) {
            Err(e) => names(&e, &p, tensor),
            Ok(_) => panic!("a checkpoint with NaNs in {tensor} was accepted"),
        }
    }
}

/// Saving the same model again and again gives the same bytes (the
/// metadata map is a fresh `HashMap` each time, in a random order), and the
/// file still loads, here and in the `safetensors` crate's own reader.
#[test]
fn saves_are_byte_for_byte_identical() {
    let dir = tempfile::tempdir().unwrap();
    let cae = Cae::new(config(), 1).unwrap();
    let trainer = Trainer::new(&cae, train_config()).unwrap();
    let read = |name: &str| std::fs::read(dir.path().join(name)).unwrap();
    for i in 0..8 {
        cae.save(dir.path().join(format!("w{i}"))).unwrap();
        trainer
            .save_checkpoint(&cae, dir.path().join(format!("c{i}")))
            .unwrap();
        assert_eq!(
            read(&format!("w{i}")),
            read("w0"),
            "weights save {i} differs"
        );
        assert_eq!(
            read(&format!("c{i}")),
            read("c0"),
            "checkpoint save {i} differs"
        );
    }
    for name in ["w0", "c0"] {
        let bytes = read(name);
        assert_eq!(u64::from_le_bytes(bytes[..8].try_into().unwrap()) % 8, 0);
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert!(meta.metadata().as_ref().unwrap().contains_key("config"));
        assert!(st.names().iter().any(|n| n.ends_with("decoder.fc2.weight")));
    }
    let back = Cae::load(dir.path().join("w0")).unwrap();
    assert_eq!(back.config(), cae.config());
    let mut into = Cae::new(config(), 2).unwrap();
    Trainer::resume(&mut into, dir.path().join("c0"), train_config()).unwrap();
}

/// Weights files and checkpoints are 0644, like the project's other
/// outputs (temporary files start as 0600).
#[cfg(unix)]
#[test]
fn saved_files_are_mode_0644() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let (wp, cp) = (dir.path().join("w"), dir.path().join("c"));
    let cae = Cae::new(config(), 1).unwrap();
    cae.save(&wp).unwrap();
    Trainer::new(&cae, train_config())
        .unwrap()
        .save_checkpoint(&cae, &cp)
        .unwrap();
    for p in [wp, cp] {
        let mode = std::fs::metadata(&p).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o644, "{}: {mode:o}", p.display());
    }
}
