//! The dataset and normaliser loaders under random damage (truncations,
//! byte flips anywhere, the header included, runs of 0xff): every damaged
//! file is an error naming it, or loads with every value finite, and never
//! panics. Also: NaNs in a file are an error naming the file and the
//! tensor, saved files are byte for byte the same from save to save, and
//! they get mode 0644.

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use proptest::sample::Index;
use sequencer::{
    ChannelGroup, ChannelLayout, Dataset, DatasetMeta, Frames, Instruction, InstructionWindow,
    Normaliser, NormaliserConfig, Pattern, Role, SequenceMeta, Subtask, TaskSet, Vocabulary,
};

fn layout() -> ChannelLayout {
    ChannelLayout::new(vec![
        ChannelGroup::new("joints", 2),
        ChannelGroup::new("instruction", 3),
    ])
    .unwrap()
}

/// Two sequences of two 2 + 3-step subtasks, five channels, 2 x 3 frames.
fn dataset() -> Dataset {
    let (i, b) = (2, 3);
    let tasks = TaskSet::new(
        Vocabulary::right_left_up(),
        InstructionWindow::full(i),
        vec![
            Subtask::new("A", Instruction::RIGHT).with_steps(i, b),
            Subtask::new("B", Instruction::LEFT).with_steps(i, b),
        ],
        vec![Pattern::new(
            "p",
            Role::Train,
            [("A", Instruction::RIGHT), ("B", Instruction::LEFT)],
        )],
    )
    .unwrap();
    let s = tasks.schedule("p").unwrap();
    let t = s.len();
    let mut meta = DatasetMeta {
        layout: layout(),
        sequences: (0..2)
            .map(|k| SequenceMeta::new(s.clone()).with_seed(k))
            .collect(),
        attributes: Default::default(),
    };
    for k in ["a", "b", "c"] {
        meta.attributes.insert(k.into(), k.into());
    }
    let values = (0..2 * t * 5).map(|k| (k as f32 * 0.37).sin()).collect();
    let frames = Frames::new(2 * t, 2, 3, (0..2 * t * 18).map(|k| k as u8).collect()).unwrap();
    Dataset::new(meta, values, Some(frames)).unwrap()
}

fn normaliser() -> Normaliser {
    dataset()
        .fit_normaliser(&NormaliserConfig::default())
        .unwrap()
}

/// One kind of damage to a file.
#[derive(Clone, Debug)]
enum Damage {
    /// Keep this many bytes (an index into `0..len`).
    Truncate(Index),
    /// XOR these bytes with these non-zero masks; `true` puts the byte in
    /// the 8-byte length and JSON header, `false` anywhere.
    Flip(Vec<(bool, Index, u8)>),
    /// Overwrite this many bytes (1 to 16) from here with 0xff: in float
    /// data that makes NaNs.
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

/// Either an error whose message names `path`, or `finite` holds.
fn check<T>(
    path: &Path,
    loaded: sequencer::Result<T>,
    finite: impl Fn(&T) -> bool,
) -> Result<(), TestCaseError> {
    match loaded {
        Err(e) => prop_assert!(
            e.to_string().contains(&path.display().to_string()),
            "error does not name the file: {e}"
        ),
        Ok(v) => prop_assert!(finite(&v), "a loaded file holds a non-finite value"),
    }
    Ok(())
}

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    /// `Dataset::load` on a damaged dataset file.
    #[test]
    fn damaged_datasets_are_errors_naming_the_file(d in damage()) {
        let bytes = dataset().to_bytes().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = damaged(dir.path(), "dataset.safetensors", &bytes, &d);
        check(&p, Dataset::load(&p), |d| finite(d.values()))?;
    }

    /// `Normaliser::load` on a damaged normaliser file.
    #[test]
    fn damaged_normalisers_are_errors_naming_the_file(d in damage()) {
        let bytes = normaliser().to_bytes();
        let dir = tempfile::tempdir().unwrap();
        let p = damaged(dir.path(), "normaliser.safetensors", &bytes, &d);
        check(&p, Normaliser::load(&p), |n| {
            finite(n.min()) && finite(n.max()) && finite(&n.target())
        })?;
    }
}

/// The byte range of tensor `name`'s data in a safetensors buffer.
fn data_range(bytes: &[u8], name: &str) -> std::ops::Range<usize> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let data = st.tensor(name).unwrap().data();
    let start = data.as_ptr() as usize - bytes.as_ptr() as usize;
    start..start + data.len()
}

/// A NaN or an infinity stored in a file is an error naming the file and
/// the tensor.
#[test]
fn non_finite_values_are_an_error_naming_file_and_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let spoil = |bytes: &[u8], tensor: &str, at: usize, v: f32, file: &str| {
        let r = data_range(bytes, tensor);
        let mut out = bytes.to_vec();
        out[r.start + 4 * at..r.start + 4 * at + 4].copy_from_slice(&v.to_le_bytes());
        let p = dir.path().join(file);
        std::fs::write(&p, out).unwrap();
        p
    };
    let named = |msg: String, p: &Path, tensor: &str| {
        assert!(
            msg.contains(&p.display().to_string()) && msg.contains(tensor),
            "{msg}"
        );
        assert!(msg.contains("non-finite"), "{msg}");
    };
    let d = dataset().to_bytes().unwrap();
    // Sequence 1, step 3, channel 4.
    let steps = dataset().steps();
    let p = spoil(&d, "values", (steps + 3) * 5 + 4, f32::NAN, "d.safetensors");
    let msg = Dataset::load(&p).unwrap_err().to_string();
    named(msg.clone(), &p, "'values'");
    assert!(
        msg.contains("sequence 1, step 3, channel 4"),
        "the error locates the value: {msg}"
    );
    let n = normaliser().to_bytes();
    for (tensor, v) in [("min", f32::NAN), ("max", f32::INFINITY)] {
        let p = spoil(&n, tensor, 1, v, "n.safetensors");
        named(
            Normaliser::load(&p).unwrap_err().to_string(),
            &p,
            &format!("'{tensor}'"),
        );
    }
}

/// Saving the same dataset and normaliser again and again gives the same
/// bytes (the metadata map is a fresh `HashMap` each time, in a random
/// order), in files and buffers alike, and they still load, here and in the
/// `safetensors` crate's own reader.
#[test]
fn saves_are_byte_for_byte_identical() {
    let dir = tempfile::tempdir().unwrap();
    let (d, n) = (dataset(), normaliser());
    let read = |name: &str| std::fs::read(dir.path().join(name)).unwrap();
    for i in 0..8 {
        d.save(dir.path().join(format!("d{i}"))).unwrap();
        n.save(dir.path().join(format!("n{i}"))).unwrap();
        assert_eq!(
            read(&format!("d{i}")),
            read("d0"),
            "dataset save {i} differs"
        );
        assert_eq!(
            read(&format!("n{i}")),
            read("n0"),
            "normaliser save {i} differs"
        );
        assert_eq!(d.to_bytes().unwrap(), read("d0"), "to_bytes {i} differs");
        assert_eq!(n.to_bytes(), read("n0"), "to_bytes {i} differs");
    }
    for (name, tensor) in [("d0", "values"), ("n0", "min")] {
        let bytes = read(name);
        assert_eq!(u64::from_le_bytes(bytes[..8].try_into().unwrap()) % 8, 0);
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        assert!(st.tensor(tensor).is_ok());
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert!(meta.metadata().as_ref().unwrap().contains_key("format"));
    }
    assert_eq!(Dataset::load(dir.path().join("d0")).unwrap(), d);
    assert_eq!(Normaliser::load(dir.path().join("n0")).unwrap(), n);
}

/// Datasets, normalisers and `.npy` exports are 0644, like the project's
/// other outputs (temporary files start as 0600).
#[cfg(unix)]
#[test]
fn saved_files_are_mode_0644() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let (dp, np) = (dir.path().join("d"), dir.path().join("n"));
    dataset().save(&dp).unwrap();
    normaliser().save(&np).unwrap();
    let eipl = dataset()
        .export_eipl(dir.path().join("eipl"), None)
        .unwrap();
    let mut files = vec![dp, np, eipl.joints, eipl.meta];
    files.extend(eipl.images);
    for p in files {
        let mode = std::fs::metadata(&p).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o644, "{}: {mode:o}", p.display());
    }
}
