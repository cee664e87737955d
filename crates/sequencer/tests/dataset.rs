//! Dataset assembly, storage (safetensors + JSON), EIPL export/import, and
//! their error cases.

use sequencer::npy::NpyArray;
use sequencer::{
    Assembler, ChannelGroup, ChannelLayout, Dataset, DatasetBuilder, DatasetMeta, Error, Frames,
    Instruction, NormaliserConfig, ObjectPosition, Pattern, Recording, Role, Schedule,
    SequenceMeta, TaskSet,
};

const H: usize = 4;
const W: usize = 5;

/// One behaviour-phase recording of `subtask` with recognisable values:
/// joint k at step t is `base + t * 0.01 + k`, grippers alternate, and each
/// frame's pixels encode (base, t).
fn recording(subtask: &str, steps: usize, base: f32, frames: bool) -> Recording {
    let joints = (0..steps)
        .flat_map(|t| (0..12).map(move |k| base + t as f32 * 0.01 + k as f32))
        .collect();
    let grippers = (0..steps)
        .flat_map(|t| [((t / 10) % 2) as f32, 1.0 - ((t / 10) % 2) as f32])
        .collect();
    let r = Recording::new(subtask, steps)
        .with_group("joints", 12, joints)
        .unwrap()
        .with_group("grippers", 2, grippers)
        .unwrap();
    if frames {
        let px = (0..steps)
            .flat_map(|t| std::iter::repeat_n((base as usize * 7 + t) as u8, H * W * 3))
            .collect();
        r.with_frames(Frames::new(steps, H, W, px).unwrap())
            .unwrap()
    } else {
        r
    }
}

fn recordings(schedule: &Schedule, frames: bool) -> Vec<Recording> {
    schedule
        .segments()
        .iter()
        .enumerate()
        .map(|(i, s)| recording(&s.subtask, s.behaviour_steps, i as f32 * 10.0, frames))
        .collect()
}

fn raw_layout() -> ChannelLayout {
    ChannelLayout::nextage()
        .without(&[ChannelLayout::IMAGE])
        .unwrap()
}

fn table_one_dataset(frames: bool) -> Dataset {
    let tasks = TaskSet::table_one();
    let mut b = DatasetBuilder::new(raw_layout());
    b.attribute("generator", "tests".into());
    for (i, p) in tasks.patterns_with_role(Role::Train).enumerate() {
        for pos in 0..2 {
            let s = tasks.schedule(&p.name).unwrap();
            let meta = SequenceMeta::new(s.clone())
                .with_role(Role::Train)
                .with_position(ObjectPosition::new(
                    format!("p{pos}"),
                    0.3,
                    -0.05 + 0.1 * pos as f64,
                ))
                .with_seed((i * 10 + pos) as u64);
            b.push(meta, &recordings(&s, frames)).unwrap();
        }
    }
    b.build().unwrap()
}

#[test]
fn assembly_joins_recordings_by_pattern() {
    let d = table_one_dataset(true);
    assert_eq!((d.len(), d.steps(), d.width()), (6, 608, 17));
    let jr = d.layout().range("joints").unwrap();
    let ir = d.layout().range("instruction").unwrap();
    let seq = d.sequence(0).unwrap(); // pattern1, A-B-C-D
    let row = |t: usize| &seq[t * 17..(t + 1) * 17];
    // Instruction phase holds the first behaviour step (home pose).
    for t in 0..20 {
        assert_eq!(&row(t)[jr.clone()], &row(20)[jr.clone()], "step {t}");
        assert_eq!(&row(t)[ir.clone()], &[1.0, 0.0, 0.0]);
    }
    assert_eq!(row(20)[0], 0.0);
    assert!((row(21)[0] - 0.01).abs() < 1e-6);
    assert_eq!(&row(20)[ir.clone()], &[0.0; 3]);
    // Subtask B starts at 152 with its own recording (base 10) and Left.
    assert_eq!(row(152)[0], 10.0);
    assert_eq!(&row(160)[ir.clone()], &[0.0, 1.0, 0.0]);
    assert_eq!(&row(310)[ir.clone()], &[0.0, 0.0, 1.0]);
    assert!((row(607)[11] - (30.0 + 1.31 + 11.0)).abs() < 1e-4);
    // Frames follow the same timeline.
    assert_eq!(d.frame(0, 0).unwrap()[0], 0);
    assert_eq!(d.frame(0, 19).unwrap()[0], 0);
    assert_eq!(d.frame(0, 21).unwrap()[0], 1);
    assert_eq!(d.frame(0, 152).unwrap()[0], 70);
    assert!(d.frame(6, 0).is_none());
    assert_eq!(d.sequence_meta(2).unwrap().pattern(), "pattern2");
    assert_eq!(d.indices_with_role(Role::Train).len(), 6);
    assert!(d.indices_with_role(Role::Test).is_empty());
}

#[test]
fn whole_subtask_recordings_are_taken_as_is() {
    let tasks = TaskSet::table_one();
    let s = tasks.schedule("pattern4").unwrap();
    let recs: Vec<Recording> = s
        .segments()
        .iter()
        .map(|seg| recording(&seg.subtask, seg.steps(), 1.0, false))
        .collect();
    let seq = Assembler::new(raw_layout()).assemble(&s, &recs).unwrap();
    assert!((seq.values[17] - 1.01).abs() < 1e-6); // step 1 differs from step 0
    assert_eq!(&seq.values[14..17], &[0.0, 1.0, 0.0]); // B: Left
}

#[test]
fn save_load_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    for frames in [false, true] {
        let d = table_one_dataset(frames);
        let p = dir.path().join(format!("train-{frames}.safetensors"));
        d.save(&p).unwrap();
        let back = Dataset::load(&p).unwrap();
        assert_eq!(back, d);
        assert_eq!(back.meta().attributes["generator"], "tests");
        assert_eq!(back.sequence_meta(5).unwrap().seed, Some(21));
        assert_eq!(Dataset::from_bytes(&d.to_bytes().unwrap()).unwrap(), d);
    }
    // Only the two datasets are left: no temporary files.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
}

#[test]
fn truncated_and_corrupt_files_are_reported() {
    let d = table_one_dataset(true);
    let bytes = d.to_bytes().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cut.safetensors");
    std::fs::write(&p, &bytes[..bytes.len() - 100]).unwrap();
    let e = Dataset::load(&p).unwrap_err();
    assert!(matches!(e, Error::Corrupt { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("cut.safetensors") && msg.contains("not a complete safetensors"),
        "{msg}"
    );

    for cut in [0, 4, 8, 50] {
        assert!(matches!(
            Dataset::from_bytes(&bytes[..cut]),
            Err(Error::Corrupt { .. })
        ));
    }
    // A valid safetensors file that is not a dataset.
    let other = sequencer::Normaliser::fit(
        &[0.0, 1.0],
        &ChannelLayout::single("x", 1).unwrap(),
        &NormaliserConfig::default(),
    )
    .unwrap()
    .to_bytes();
    let e = Dataset::from_bytes(&other).unwrap_err().to_string();
    assert!(e.contains("format tag"), "{e}");
    // Metadata that disagrees with the tensors.
    let hdr_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = String::from_utf8(bytes[8..8 + hdr_len].to_vec()).unwrap();
    assert!(header.contains("\"format\":\"sequencer.dataset\""));
    let w = header
        .find("\\\"behaviour_steps\\\":132")
        .expect("phase length in metadata");
    let mut tampered = bytes.clone();
    tampered[8 + w + 22] = b'3'; // 133 steps: the schedule no longer matches the values
    let e = Dataset::from_bytes(&tampered).unwrap_err().to_string();
    assert!(
        e.contains("tensor 'values'") && e.contains("[6, 609, 17]"),
        "{e}"
    );
    // A layout made invalid is named too.
    let w = header
        .find("\\\"width\\\":12")
        .expect("joints width in metadata");
    let mut tampered = bytes.clone();
    tampered[8 + w + 11] = b'3';
    let e = Dataset::from_bytes(&tampered).unwrap_err().to_string();
    assert!(e.contains("width 13 but 12 labels"), "{e}");
}

#[test]
fn nan_in_a_file_names_sequence_step_and_channel() {
    let d = table_one_dataset(false);
    let mut v = d.values().to_vec();
    v[(3 * 608 + 42) * 17 + 13] = f32::NAN;
    let e = Dataset::new(d.meta().clone(), v, None).unwrap_err();
    assert!(matches!(
        e,
        Error::NonFinite {
            sequence: Some(3),
            step: 42,
            channel: 13,
            ..
        }
    ));
    assert!(e.to_string().contains("grippers/LARM_GRIPPER"), "{e}");
}

#[test]
fn assembly_errors_name_the_problem() {
    let tasks = TaskSet::table_one();
    let s = tasks.schedule("pattern1").unwrap();
    let a = Assembler::new(raw_layout());
    let good = recordings(&s, false);

    let e = a.assemble(&s, &good[..3]).unwrap_err().to_string();
    assert!(
        e.contains("4 recordings, one per subtask (A-B-C-D), got 3 recordings"),
        "{e}"
    );

    let mut swapped = good.clone();
    swapped.swap(0, 1);
    let e = a.assemble(&s, &swapped).unwrap_err().to_string();
    assert!(e.contains("subtask 'B'") && e.contains("'A' there"), "{e}");

    let mut short = good.clone();
    short[2] = recording("C", 100, 0.0, false);
    let e = a.assemble(&s, &short).unwrap_err().to_string();
    assert!(
        e.contains("100 steps") && e.contains("132") && e.contains("152"),
        "{e}"
    );

    let mut narrow = good.clone();
    narrow[1] = Recording::new("B", 132)
        .with_group("joints", 7, vec![0.0; 132 * 7])
        .unwrap()
        .with_group("grippers", 2, vec![0.0; 264])
        .unwrap();
    let e = a.assemble(&s, &narrow).unwrap_err();
    assert!(
        matches!(
            e,
            Error::ChannelCount {
                expected: 12,
                got: 7,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("group 'joints'"));

    let mut missing = good.clone();
    missing[3] = Recording::new("D", 132)
        .with_group("joints", 12, vec![0.0; 132 * 12])
        .unwrap();
    let e = a.assemble(&s, &missing).unwrap_err().to_string();
    assert!(e.contains("lacks group 'grippers'"), "{e}");

    let mut instr = good.clone();
    instr[0] = instr[0]
        .clone()
        .with_group("instruction", 3, vec![0.0; 132 * 3])
        .unwrap();
    let e = a.assemble(&s, &instr).unwrap_err().to_string();
    assert!(e.contains("which the schedule generates"), "{e}");

    let mut nan = good.clone();
    let mut j = vec![0.0; 132 * 12];
    j[5 * 12 + 2] = f32::NAN;
    nan[1] = Recording::new("B", 132)
        .with_group("joints", 12, j)
        .unwrap()
        .with_group("grippers", 2, vec![0.0; 264])
        .unwrap();
    let e = a.assemble(&s, &nan).unwrap_err();
    // Step 152 + 20 (held phase) + 5.
    assert!(
        matches!(
            e,
            Error::NonFinite {
                step: 177,
                channel: 2,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("joints/RARM_JOINT2"));

    let mut mixed = recordings(&s, true);
    mixed[2] = recording("C", 132, 0.0, false);
    let e = a.assemble(&s, &mixed).unwrap_err().to_string();
    assert!(e.contains("has no frames"), "{e}");

    // The full 27-channel layout needs image features the recordings lack.
    let e = Assembler::new(ChannelLayout::nextage())
        .assemble(&s, &good)
        .unwrap_err()
        .to_string();
    assert!(e.contains("lacks group 'image' (width 10)"), "{e}");

    // An instruction group of the wrong width for the vocabulary.
    let l = ChannelLayout::new(vec![
        ChannelGroup::new("joints", 12),
        ChannelGroup::new("grippers", 2),
        ChannelGroup::new("instruction", 4),
    ])
    .unwrap();
    let e = Assembler::new(l).assemble(&s, &good).unwrap_err();
    assert!(
        matches!(
            e,
            Error::ChannelCount {
                expected: 4,
                got: 3,
                ..
            }
        ),
        "{e}"
    );

    // Recording construction checks its own sizes.
    assert!(Recording::new("A", 10)
        .with_group("joints", 12, vec![0.0; 119])
        .is_err());
    assert!(Recording::new("A", 10)
        .with_frames(Frames::new(9, 2, 2, vec![0; 108]).unwrap())
        .is_err());
    assert!(Frames::new(1, 2, 2, vec![0; 11]).is_err());
}

#[test]
fn a_pattern_naming_an_unknown_subtask_cannot_be_scheduled() {
    let tasks = TaskSet::table_one();
    let p = Pattern::new(
        "p9",
        Role::Test,
        [("A", Instruction::RIGHT), ("G", Instruction::LEFT)],
    );
    let e = tasks.schedule_for(&p).unwrap_err();
    assert!(matches!(&e, Error::UnknownSubtask { subtask, .. } if subtask == "G"));
}

#[test]
fn builder_rejects_mismatched_sequences() {
    let tasks = TaskSet::table_one();
    let s = tasks.schedule("pattern1").unwrap();
    let mut b = DatasetBuilder::new(raw_layout());
    assert!(b.is_empty());
    b.push(SequenceMeta::new(s.clone()), &recordings(&s, true))
        .unwrap();
    let e = b
        .push(SequenceMeta::new(s.clone()), &recordings(&s, false))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no frames"), "{e}");
    // A shorter schedule.
    let short_tasks = TaskSet::new(
        tasks.vocabulary().clone(),
        *tasks.window(),
        vec![sequencer::Subtask::new("A", Instruction::RIGHT).with_steps(20, 10)],
        vec![Pattern::new("p", Role::Train, [("A", Instruction::RIGHT)])],
    )
    .unwrap();
    let ss = short_tasks.schedule("p").unwrap();
    let e = b
        .push(SequenceMeta::new(ss.clone()), &recordings(&ss, true))
        .unwrap_err()
        .to_string();
    assert!(e.contains("608 steps"), "{e}");
    assert_eq!(b.len(), 1);
    assert!(DatasetBuilder::new(raw_layout()).build().is_err());
}

#[test]
fn groups_can_be_added_and_replaced_after_assembly() {
    let mut d = table_one_dataset(true);
    let n = d.len() * d.steps();
    let feats: Vec<f32> = (0..n * 10).map(|i| (i % 13) as f32 / 13.0).collect();
    let image = ChannelLayout::nextage().group("image").unwrap().clone();
    let before = d.group("joints").unwrap();
    d.insert_group(2, image.clone(), &feats).unwrap();
    assert_eq!(d.layout(), &ChannelLayout::nextage());
    assert_eq!(d.width(), 27);
    assert_eq!(d.group("image").unwrap(), feats);
    assert_eq!(d.group("joints").unwrap(), before);
    assert_eq!(&d.sequence(0).unwrap()[24..27], &[1.0, 0.0, 0.0]);
    let zeros = vec![0.5; n * 10];
    d.set_group("image", &zeros).unwrap();
    assert_eq!(d.group("image").unwrap(), zeros);
    assert!(d.set_group("image", &zeros[1..]).is_err());
    assert!(d.insert_group(2, image, &feats).is_err()); // duplicate name
    let mut bad = feats.clone();
    bad[10 * 700 + 4] = f32::INFINITY;
    let e = d.set_group("image", &bad).unwrap_err();
    assert!(
        matches!(
            e,
            Error::NonFinite {
                sequence: Some(1),
                step: 92,
                channel: 4,
                ..
            }
        ),
        "{e}"
    );

    let sub = d.subset(&[4, 1]).unwrap();
    assert_eq!(sub.len(), 2);
    assert_eq!(sub.sequence(0).unwrap(), d.sequence(4).unwrap());
    assert_eq!(sub.frame(1, 300), d.frame(1, 300));
    assert!(d.subset(&[9]).is_err());
    assert!(d.subset(&[]).is_err());
}

#[test]
fn eipl_export_import_round_trip() {
    let d = table_one_dataset(true);
    let dir = tempfile::tempdir().unwrap();
    let files = d.export_eipl(dir.path().join("train"), None).unwrap();
    let joints = NpyArray::read(&files.joints).unwrap();
    assert_eq!(joints.shape(), &[6, 608, 17]);
    assert_eq!(joints.descr(), "<f4");
    let images = NpyArray::read(files.images.as_ref().unwrap()).unwrap();
    assert_eq!(images.shape(), &[6, 608, H, W, 3]);
    assert_eq!(images.descr(), "|u1");
    let back = Dataset::import_eipl(dir.path().join("train"), None).unwrap();
    assert_eq!(back, d);

    // Only some groups; the metadata follows.
    let files = d
        .export_eipl(
            dir.path().join("joints-only"),
            Some(&["joints", "grippers"]),
        )
        .unwrap();
    assert!(files.images.is_some());
    let sub = Dataset::import_eipl(dir.path().join("joints-only"), None).unwrap();
    assert_eq!(sub.width(), 14);
    assert_eq!(sub.group("grippers").unwrap(), d.group("grippers").unwrap());
    assert!(d
        .export_eipl(dir.path().join("x"), Some(&["camera"]))
        .is_err());

    // A user's own arrays with a layout that does not match.
    let meta = DatasetMeta {
        layout: ChannelLayout::nextage(),
        sequences: d.meta().sequences.clone(),
        attributes: Default::default(),
    };
    let e = Dataset::import_eipl(dir.path().join("train"), Some(meta.clone())).unwrap_err();
    assert!(
        matches!(
            e,
            Error::ChannelCount {
                expected: 27,
                got: 17,
                ..
            }
        ),
        "{e}"
    );
    // Wrong number of sequences.
    let mut fewer = d.meta().clone();
    fewer.sequences.truncate(5);
    let e = Dataset::import_eipl(dir.path().join("train"), Some(fewer))
        .unwrap_err()
        .to_string();
    assert!(e.contains("5 sequences of 608 steps"), "{e}");
    // A truncated joints.npy.
    let jp = dir.path().join("train/joints.npy");
    let bytes = std::fs::read(&jp).unwrap();
    std::fs::write(&jp, &bytes[..bytes.len() / 2]).unwrap();
    let e = Dataset::import_eipl(dir.path().join("train"), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("joints.npy") && e.contains("truncated"), "{e}");
}

#[test]
fn real_recordings_in_f64_import() {
    // A user's EIPL arrays in float64 with a layout of their own robot.
    let dir = tempfile::tempdir().unwrap();
    let tasks = TaskSet::table_one();
    let s = tasks.schedule("pattern3").unwrap();
    let layout = ChannelLayout::single("arm", 7).unwrap();
    let vals: Vec<f64> = (0..608 * 7).map(|i| i as f64 * 1e-3).collect();
    NpyArray::from_f64(vec![1, 608, 7], vals.clone())
        .unwrap()
        .write(dir.path().join("joints.npy"))
        .unwrap();
    let meta = DatasetMeta {
        layout,
        sequences: vec![SequenceMeta::new(s)],
        attributes: Default::default(),
    };
    let d = Dataset::import_eipl(dir.path(), Some(meta)).unwrap();
    assert_eq!(d.values()[700], vals[700] as f32);
    assert!(d.images().is_none());
    // Missing metadata file.
    let e = Dataset::import_eipl(dir.path(), None).unwrap_err();
    assert!(matches!(e, Error::Io { .. }));
}
