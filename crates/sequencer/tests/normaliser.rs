//! Normaliser round trips and bounds (proptest), persistence, and errors.

use proptest::prelude::*;
use sequencer::{ChannelLayout, Error, Normaliser, NormaliserConfig};

fn layout(d: usize) -> ChannelLayout {
    ChannelLayout::single("c", d).unwrap()
}

/// Rows of `d` channels; channel k has scale 10^(k % 4 - 2) so spans differ
/// widely, and every third channel is constant.
fn data_strategy() -> impl Strategy<Value = (usize, Vec<f32>)> {
    (1usize..6, 1usize..40).prop_flat_map(|(d, rows)| {
        (Just(d), prop::collection::vec(-1.0f32..1.0, d * rows)).prop_map(move |(d, mut v)| {
            for (i, x) in v.iter_mut().enumerate() {
                let k = i % d;
                *x = if k % 3 == 2 {
                    0.7
                } else {
                    *x * 10f32.powi(k as i32 % 4 - 2) + k as f32
                };
            }
            (d, v)
        })
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn round_trip_and_range((d, x) in data_strategy()) {
        let n = Normaliser::fit(&x, &layout(d), &NormaliserConfig::default()).unwrap();
        let y = n.normalise(&x).unwrap();
        for v in &y {
            prop_assert!((0.1 - 1e-5..=0.9 + 1e-5).contains(v), "{} out of range", v);
        }
        let back = n.denormalise(&y).unwrap();
        for (i, (a, b)) in back.iter().zip(&x).enumerate() {
            let c = i % d;
            let span = n.max()[c] - n.min()[c];
            prop_assert!((a - b).abs() <= 1e-5 * span.max(b.abs()) + 1e-6, "channel {}: {} vs {}", c, a, b);
        }
        // Channel extremes hit the target ends exactly (unless widened).
        for c in 0..d {
            let col: Vec<f32> = y.iter().skip(c).step_by(d).copied().collect();
            let raw: Vec<f32> = x.iter().skip(c).step_by(d).copied().collect();
            let lo = raw.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = raw.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let ylo = col.iter().copied().fold(f32::INFINITY, f32::min);
            let yhi = col.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            if hi - lo >= NormaliserConfig::DEFAULT_MIN_SPAN {
                prop_assert!((ylo - 0.1).abs() < 1e-5 && (yhi - 0.9).abs() < 1e-5);
            } else {
                // Widened: centred, so mid-range maps near 0.5 and the
                // spread stays below the full range.
                prop_assert!(((ylo + yhi) / 2.0 - 0.5).abs() < 1e-3);
                prop_assert!(yhi - ylo <= 0.8 * (hi - lo) / NormaliserConfig::DEFAULT_MIN_SPAN + 1e-4);
            }
        }
    }

    #[test]
    fn inverse_of_normalised_values(y in prop::collection::vec(0.0f32..1.0, 3..30)) {
        // denormalise then normalise is the identity too (for any output).
        let rows = y.len() / 3;
        let y = &y[..rows * 3];
        let x = [0.0f32, -5.0, 100.0, 1.0, 5.0, 300.0];
        let n = Normaliser::fit(&x, &layout(3), &NormaliserConfig::default()).unwrap();
        let again = n.normalise(&n.denormalise(y).unwrap()).unwrap();
        for (a, b) in again.iter().zip(y) {
            prop_assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn persistence_is_exact((d, x) in data_strategy()) {
        let n = Normaliser::fit(&x, &layout(d), &NormaliserConfig::default()).unwrap();
        prop_assert_eq!(&Normaliser::from_bytes(&n.to_bytes()).unwrap(), &n);
        prop_assert_eq!(&Normaliser::from_json(&n.to_json()).unwrap(), &n);
    }
}

#[test]
fn constant_channel_maps_to_the_middle() {
    let x = vec![2.0f32; 10];
    let n = Normaliser::fit(&x, &layout(1), &NormaliserConfig::default()).unwrap();
    // Up to the rounding of the widened bounds to f32.
    assert!(n
        .normalise(&x)
        .unwrap()
        .iter()
        .all(|v| (v - 0.5).abs() < 1e-4));
    let wide = NormaliserConfig::default().with_min_span(4.0);
    let n = Normaliser::fit(&[1.0, 2.0], &layout(1), &wide).unwrap();
    assert_eq!((n.min()[0], n.max()[0]), (-0.5, 3.5));
}

#[test]
fn file_round_trip_and_corruption() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("norm.safetensors");
    let l = ChannelLayout::nextage();
    let x: Vec<f32> = (0..27 * 50)
        .map(|i| ((i * 37) % 101) as f32 / 7.0)
        .collect();
    let cfg = NormaliserConfig::default().with_fixed("instruction", 0.0, 1.0);
    let n = Normaliser::fit(&x, &l, &cfg).unwrap();
    n.save(&p).unwrap();
    let back = Normaliser::load(&p).unwrap();
    assert_eq!(back, n);
    assert_eq!(back.layout(), &l);
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 5]).unwrap();
    let e = Normaliser::load(&p).unwrap_err();
    assert!(
        matches!(
            e,
            Error::Corrupt {
                what: "normaliser",
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("norm.safetensors"));
    assert!(matches!(
        Normaliser::load(dir.path().join("missing")),
        Err(Error::Io { .. })
    ));
}

#[test]
fn nan_rejected_with_channel_and_step() {
    let l = ChannelLayout::nextage();
    let n = Normaliser::fit(&vec![0.0; 27 * 2], &l, &NormaliserConfig::default()).unwrap();
    let mut x = vec![0.0; 27 * 5];
    x[3 * 27 + 20] = f32::NAN;
    let e = n.normalise(&x).unwrap_err();
    assert!(matches!(
        e,
        Error::NonFinite {
            step: 3,
            channel: 20,
            ..
        }
    ));
    let msg = e.to_string();
    assert!(
        msg.contains("step 3") && msg.contains("channel 20 (image/f6)"),
        "{msg}"
    );
    let before = x.clone();
    assert!(n.normalise_in_place(&mut x).is_err());
    assert_eq!(
        x[0].to_bits(),
        before[0].to_bits(),
        "input unchanged on error"
    );
    assert!(n.denormalise(&x).is_err());
    let e = Normaliser::fit(&x, &l, &NormaliserConfig::default()).unwrap_err();
    assert!(matches!(
        e,
        Error::NonFinite {
            step: 3,
            channel: 20,
            ..
        }
    ));
    let mut row = vec![0.0; 26];
    assert!(matches!(
        n.normalise_row(0, &mut row),
        Err(Error::ChannelCount {
            expected: 27,
            got: 26,
            ..
        })
    ));
}
