//! `.npy` reading and writing, checked against files written by NumPy
//! (tests/data, made by tests/data/make_fixtures.py).

use std::path::PathBuf;

use proptest::prelude::*;
use sequencer::npy::{NpyArray, NpyData};
use sequencer::Error;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

#[test]
fn reads_numpy_c_order_f4_and_writes_identical_bytes() {
    let a = NpyArray::read(data("f4_c.npy")).unwrap();
    assert_eq!(a.shape(), &[2, 3, 4]);
    let want: Vec<f32> = (0..24).map(|i| i as f32 * 0.5).collect();
    assert_eq!(a.data(), &NpyData::F32(want.clone()));
    // The writer reproduces np.save byte for byte.
    let ours = NpyArray::from_f32(vec![2, 3, 4], want).unwrap().to_bytes();
    assert_eq!(ours, std::fs::read(data("f4_c.npy")).unwrap());
}

#[test]
fn reads_fortran_order_f8() {
    let a = NpyArray::read(data("f8_fortran.npy")).unwrap();
    assert_eq!(a.shape(), &[2, 3]);
    let want: Vec<f64> = (0..6).map(|i| i as f64 + 0.25).collect();
    assert_eq!(a.data(), &NpyData::F64(want));
    let (shape, f) = a.into_f32().unwrap();
    assert_eq!(shape, [2, 3]);
    assert_eq!(f[5], 5.25);
}

#[test]
fn reads_big_endian_scalar_and_versions() {
    let a = NpyArray::read(data("f4_be.npy")).unwrap();
    assert_eq!(a.data(), &NpyData::F32(vec![-2.0, -1.0, 0.0, 1.0, 2.0]));
    let s = NpyArray::read(data("f4_scalar.npy")).unwrap();
    assert!(s.shape().is_empty());
    assert_eq!(s.data(), &NpyData::F32(vec![3.5]));
    for v in ["f4_v2.npy", "f4_v3.npy"] {
        let a = NpyArray::read(data(v)).unwrap();
        assert_eq!(a.shape(), &[3, 2], "{v}");
        assert_eq!(a.data(), &NpyData::F32((0..6).map(|i| i as f32).collect()));
    }
}

#[test]
fn reads_and_writes_u8_images_identically() {
    let a = NpyArray::read(data("u1_images.npy")).unwrap();
    assert_eq!(a.shape(), &[2, 3, 4, 5, 3]);
    let want: Vec<u8> = (0..360).map(|i| (i % 251) as u8).collect();
    assert_eq!(a.data(), &NpyData::U8(want.clone()));
    let ours = NpyArray::from_u8(vec![2, 3, 4, 5, 3], want)
        .unwrap()
        .to_bytes();
    assert_eq!(ours, std::fs::read(data("u1_images.npy")).unwrap());
    assert!(a.clone().into_f32().is_err());
    assert!(a.into_u8().is_ok());
}

#[test]
fn rejects_bad_files_with_clear_errors() {
    let e = NpyArray::read(data("i4.npy")).unwrap_err().to_string();
    assert!(
        e.contains("unsupported dtype '<i4'") && e.contains("i4.npy"),
        "{e}"
    );

    let good = std::fs::read(data("f4_c.npy")).unwrap();
    let e = NpyArray::from_bytes(&good[..good.len() - 3]).unwrap_err();
    assert!(matches!(e, Error::Npy { .. }));
    assert!(e.to_string().contains("truncated"), "{e}");

    let e = NpyArray::from_bytes(&good[..40]).unwrap_err().to_string();
    assert!(e.contains("truncated header"), "{e}");

    let mut extra = good.clone();
    extra.push(0);
    assert!(NpyArray::from_bytes(&extra)
        .unwrap_err()
        .to_string()
        .contains("unexpected bytes"));

    let mut bad = good.clone();
    bad[0] = b'X';
    assert!(NpyArray::from_bytes(&bad)
        .unwrap_err()
        .to_string()
        .contains("magic"));

    let mut bad = good.clone();
    bad[6] = 9;
    assert!(NpyArray::from_bytes(&bad)
        .unwrap_err()
        .to_string()
        .contains("version 9.0"));

    let mut bad = good;
    let at = bad.windows(5).position(|w| w == b"False").unwrap();
    bad[at..at + 5].copy_from_slice(b"Fxlse");
    assert!(NpyArray::from_bytes(&bad)
        .unwrap_err()
        .to_string()
        .contains("bad header"));

    assert!(NpyArray::from_bytes(b"").is_err());
    let missing = NpyArray::read(data("nope.npy")).unwrap_err();
    assert!(matches!(missing, Error::Io { .. }));
    assert!(NpyArray::from_f32(vec![2, 2], vec![0.0; 3]).is_err());
}

#[test]
fn file_round_trip_is_atomic_and_exact() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.npy");
    let a = NpyArray::from_f64(vec![3, 1, 2], vec![1.0, -2.5, 3.0, f64::MAX, 0.0, -0.0]).unwrap();
    a.write(&p).unwrap();
    assert_eq!(NpyArray::read(&p).unwrap(), a);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn large_headers_use_version_two() {
    // 25,000 dimensions of size 1 make a header longer than 65,535 bytes.
    let shape = vec![1usize; 25_000];
    let a = NpyArray::from_u8(shape, vec![7]).unwrap();
    let b = a.to_bytes();
    assert_eq!(b[6], 2);
    assert_eq!(b.len() % 64, 1); // header padded to 64, then one byte.
    assert_eq!(NpyArray::from_bytes(&b).unwrap(), a);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn f32_round_trip(shape in prop::collection::vec(0usize..5, 0..4), seed in any::<u32>()) {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|i| (i as f32 - seed as f32 * 1e-3).sin() * 1e3).collect();
        let a = NpyArray::from_f32(shape.clone(), v).unwrap();
        let b = a.to_bytes();
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        prop_assert_eq!((10 + hl) % 64, 0);
        prop_assert_eq!(NpyArray::from_bytes(&b).unwrap(), a);
    }

    #[test]
    fn u8_round_trip(v in prop::collection::vec(any::<u8>(), 0..200)) {
        let a = NpyArray::from_u8(vec![v.len()], v).unwrap();
        prop_assert_eq!(NpyArray::from_bytes(&a.to_bytes()).unwrap(), a);
    }
}
