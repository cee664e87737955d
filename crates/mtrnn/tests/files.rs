//! Model files: round trips, extras, and every kind of bad file is an
//! error that says what is wrong.

mod common;

use common::*;
use mtrnn::{ExtraTensor, Extras, Mtrnn, MtrnnConfig, MtrnnError};

fn saved(dir: &std::path::Path) -> (Mtrnn<f32>, std::path::PathBuf) {
    let mut m = Mtrnn::<f32>::new(small_config(2), 3).unwrap();
    randomise(&mut m, 3);
    let p = dir.join("model.safetensors");
    m.save(&p).unwrap();
    (m, p)
}

fn format_reason(e: MtrnnError) -> String {
    match e {
        MtrnnError::Format { reason, .. } => reason,
        other => panic!("expected a Format error, got {other}"),
    }
}

#[test]
fn truncated_and_corrupted_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (_, p) = saved(dir.path());
    let bytes = std::fs::read(&p).unwrap();
    for cut in [0, 4, 8, 40, bytes.len() / 2, bytes.len() - 1] {
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let r = format_reason(Mtrnn::<f32>::load(&p).unwrap_err());
        assert!(r.contains("truncated or corrupted"), "cut {cut}: {r}");
    }
    let mut garbled = bytes.clone();
    garbled[10] = b'{';
    garbled[11] = b'!';
    std::fs::write(&p, &garbled).unwrap();
    assert!(Mtrnn::<f32>::load(&p).is_err());
    assert!(matches!(
        Mtrnn::<f32>::load(dir.path().join("missing")),
        Err(MtrnnError::Io { .. })
    ));
}

/// Rewrites one tensor of a saved file through the safetensors API.
fn rewrite(p: &std::path::Path, name: &str, f: impl Fn(&mut Vec<f32>)) {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut owned: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (n, v) in st.tensors() {
        let mut data = v.data().to_vec();
        if n == name {
            let mut vals: Vec<f32> = data
                .chunks(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            f(&mut vals);
            data = vals.iter().flat_map(|x| x.to_le_bytes()).collect();
        }
        owned.push((n.clone(), v.dtype(), v.shape().to_vec(), data));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = owned
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    let out = safetensors::serialize(views, meta.metadata().clone()).unwrap();
    std::fs::write(p, out).unwrap();
}

#[test]
fn a_nan_weight_is_an_error_naming_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let (_, p) = saved(dir.path());
    rewrite(&p, "bias", |v| v[3] = f32::NAN);
    let r = format_reason(Mtrnn::<f32>::load(&p).unwrap_err());
    assert!(
        r.contains("bias") && r.contains("non-finite") && r.contains("index 3"),
        "{r}"
    );
}

#[test]
fn a_weight_outside_the_mask_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let (m, p) = saved(dir.path());
    // IO -> IO is not connected in the default topology.
    assert!(!m.mask()[1]);
    rewrite(&p, "weights", |v| v[1] = 0.5);
    let r = format_reason(Mtrnn::<f32>::load(&p).unwrap_err());
    assert!(r.contains("weight [0][1]") && r.contains("mask"), "{r}");
}

#[test]
fn a_config_that_does_not_match_the_tensors_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let (m, p) = saved(dir.path());
    let bytes = std::fs::read(&p).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut md = meta.metadata().clone().unwrap();
    let mut bigger = m.config().clone();
    bigger.groups[1].size += 1;
    md.insert("config".into(), serde_json::to_string(&bigger).unwrap());
    let out = safetensors::serialize(st.tensors(), Some(md)).unwrap();
    std::fs::write(&p, out).unwrap();
    let r = format_reason(Mtrnn::<f32>::load(&p).unwrap_err());
    assert!(r.contains("weights") && r.contains("shape"), "{r}");
}

#[test]
fn extras_travel_with_the_model_and_precision_converts() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = Mtrnn::<f64>::new(MtrnnConfig::default(), 1).unwrap();
    randomise(&mut m, 1);
    let mut ex = Extras::default();
    ex.metadata
        .insert("normaliser".into(), "minmax [0.1, 0.9]".into());
    ex.tensors.insert(
        "lo".into(),
        ExtraTensor {
            shape: vec![27],
            data: (0..27).map(|i| i as f32).collect(),
        },
    );
    let p = dir.path().join("m64.safetensors");
    m.save_with_extras(&p, &ex).unwrap();
    let (back, ex2) = Mtrnn::<f64>::load_with_extras(&p).unwrap();
    assert_eq!(ex, ex2);
    assert_eq!(back.weights(), m.weights());
    let as32 = Mtrnn::<f32>::load(&p).unwrap();
    assert_eq!(as32.weights()[3000], m.weights()[3000] as f32);
    let bad = Extras {
        tensors: [(
            "x".to_string(),
            ExtraTensor {
                shape: vec![2, 2],
                data: vec![1.0],
            },
        )]
        .into(),
        ..Default::default()
    };
    assert!(m.save_with_extras(&p, &bad).is_err());
    // The failed save did not damage the existing file.
    assert!(Mtrnn::<f64>::load(&p).is_ok());
}
