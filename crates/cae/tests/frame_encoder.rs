//! `FrameEncoder` against `Cae::features` on its candle path (`Cae::encode`
//! of the `[n, c, h, w]` tensor of `Frames::to_tensor`, the same
//! preprocessing): Table II at 112 x 112 and small configurations, batch
//! norm on and off (with non-trivial statistics, so the folding is
//! exercised), random configurations with proptest, `Cae::features` on its
//! frame-encoder path, and the errors.

use cae::synthetic::Scene;
use cae::{Cae, CaeConfig, Error, FrameEncoder, Frames, Kernels, ParamKind, FRAME_ENCODER_MIN};
use candle_core::{Device, Tensor};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The tolerance of the task: FrameEncoder equals Cae::features to 1e-5.
const TOL: f32 = 1e-5;

/// Gives every batch-norm tensor random values (scale, shift, running
/// mean, positive running variance), as a trained model has.
fn randomise_batch_norm(cae: &Cae, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for p in cae.params() {
        let n: usize = p.spec.shape.iter().product();
        let range = match p.spec.kind {
            ParamKind::BnWeight => 0.5f32..1.5,
            ParamKind::BnBias => -0.3..0.3,
            ParamKind::RunningMean => -0.2..0.2,
            ParamKind::RunningVar => 0.2..2.0,
            _ => continue,
        };
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(range.clone())).collect();
        p.var
            .set(&Tensor::from_vec(v, n, &Device::Cpu).unwrap())
            .unwrap();
    }
}

fn random_frames(n: usize, h: usize, w: usize, c: usize, seed: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n * h * w * c).map(|_| rng.random()).collect()
}

/// `Cae::features` computed on its candle path (what it does for fewer
/// than `FRAME_ENCODER_MIN` frames), whatever the number of frames.
fn reference(cae: &Cae, frames: &Frames<'_>) -> Vec<f32> {
    let idx: Vec<usize> = (0..frames.len()).collect();
    let x = frames.to_tensor(&idx).unwrap();
    cae.encode(&x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

/// Max |FrameEncoder - Cae::features| over every frame of `pixels`,
/// encoding the frames one after another with one encoder.
fn max_difference(cae: &Cae, pixels: &[u8]) -> f32 {
    let c = cae.config();
    let frames = Frames::new(pixels, c.height, c.width, c.channels).unwrap();
    let want = reference(cae, &frames);
    if frames.len() < FRAME_ENCODER_MIN {
        let batched = cae.features(&frames, 2).unwrap();
        assert!(close(&batched, &want, 1e-6), "features in batches of 2");
    }
    let mut enc = FrameEncoder::new(cae).unwrap();
    let d = enc.dim();
    let mut z = vec![f32::NAN; d];
    let mut worst = 0f32;
    for i in 0..frames.len() {
        enc.encode_rgb8(frames.frame(i).unwrap(), &mut z).unwrap();
        for (a, b) in z.iter().zip(&want[i * d..(i + 1) * d]) {
            assert!(a.is_finite() && *a >= 0.0 && *a <= 1.0, "feature {a}");
            worst = worst.max((a - b).abs());
        }
    }
    worst
}

#[test]
fn table_two_matches_features_with_and_without_batch_norm() {
    let scene = Scene::new(112, 112);
    let (mut pixels, _) = scene.stage_frames(1, 3);
    pixels.extend(random_frames(2, 112, 112, 3, 7));
    pixels.extend(vec![0u8; 112 * 112 * 3]);
    pixels.extend(vec![255u8; 112 * 112 * 3]);
    for bn in [false, true] {
        let config = CaeConfig {
            batch_norm: bn,
            ..CaeConfig::paper()
        };
        let cae = Cae::new(config, 21).unwrap();
        if bn {
            randomise_batch_norm(&cae, 5);
        }
        let enc = FrameEncoder::new(&cae).unwrap();
        assert_eq!(enc.dim(), 10);
        assert_eq!(enc.image_size(), (112, 112));
        let d = max_difference(&cae, &pixels);
        assert!(d <= TOL, "Table II (batch norm {bn}): differs by {d}");
    }
}

#[test]
fn small_config_matches_features() {
    for bn in [false, true] {
        let config = CaeConfig {
            height: 32,
            width: 32,
            conv_channels: vec![8, 12, 5],
            hidden: 40,
            features: 6,
            batch_norm: bn,
            ..CaeConfig::default()
        };
        let cae = Cae::new(config, 3).unwrap();
        if bn {
            randomise_batch_norm(&cae, 9);
        }
        let d = max_difference(&cae, &random_frames(5, 32, 32, 3, 1));
        assert!(d <= TOL, "32 x 32 (batch norm {bn}): differs by {d}");
        assert_eq!(FrameEncoder::new(&cae).unwrap().dim(), 6);
    }
    // Non-square, one channel, four layers with wide channel counts.
    let config = CaeConfig {
        height: 16,
        width: 48,
        channels: 1,
        conv_channels: vec![70, 33, 17, 2],
        hidden: 9,
        features: 17,
        ..CaeConfig::default()
    };
    let cae = Cae::new(config, 8).unwrap();
    randomise_batch_norm(&cae, 2);
    let d = max_difference(&cae, &random_frames(3, 16, 48, 1, 4));
    assert!(d <= TOL, "16 x 48 grey: differs by {d}");
    assert_eq!(FrameEncoder::new(&cae).unwrap().image_size(), (16, 48));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40))]

    /// Random small configurations and frames.
    #[test]
    fn random_configs_match_features(
        layers in 1usize..=3,
        hm in 1usize..=4,
        wm in 1usize..=4,
        channels in 1usize..=4,
        conv in proptest::collection::vec(1usize..=40, 3),
        hidden in 1usize..=48,
        features in 1usize..=12,
        bn in any::<bool>(),
        frames in 1usize..=3,
        seed in any::<u64>(),
    ) {
        let m = 1 << layers;
        let config = CaeConfig {
            height: hm * m,
            width: wm * m,
            channels,
            conv_channels: conv[..layers].to_vec(),
            hidden,
            features,
            batch_norm: bn,
            ..CaeConfig::default()
        };
        let cae = Cae::new(config.clone(), seed).unwrap();
        if bn {
            randomise_batch_norm(&cae, seed ^ 1);
        }
        let pixels = random_frames(frames, config.height, config.width, channels, seed ^ 2);
        let d = max_difference(&cae, &pixels);
        prop_assert!(d <= TOL, "{:?}: differs by {}", config, d);
    }
}

/// From `FRAME_ENCODER_MIN` frames on, `Cae::features` (fast kernels)
/// runs the frame encoder's conv stacks on rayon's threads and fc1 as one
/// matrix product (more than one chunk of 64 frames here); the
/// stock-kernel model keeps the candle path. All agree.
#[test]
fn features_of_many_frames_use_frame_encoders() {
    let config = CaeConfig {
        height: 32,
        width: 24,
        conv_channels: vec![16, 8, 4],
        hidden: 30,
        features: 5,
        ..CaeConfig::default()
    };
    let mut cae = Cae::new(config, 6).unwrap();
    randomise_batch_norm(&cae, 3);
    let n = 64 + FRAME_ENCODER_MIN + 9;
    let pixels = random_frames(n, 32, 24, 3, 5);
    let frames = Frames::new(&pixels, 32, 24, 3).unwrap();
    let want = reference(&cae, &frames);
    let got = cae.features(&frames, 4).unwrap();
    assert_eq!(got.len(), n * 5);
    let d = got
        .iter()
        .zip(&want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(d <= TOL, "features of {n} frames differ by {d}");
    // What one FrameEncoder gives, frame by frame (to rounding: there fc1
    // is a matrix-vector product, here one matrix product for all frames).
    let mut enc = FrameEncoder::new(&cae).unwrap();
    let mut z = [0f32; 5];
    for i in 0..n {
        enc.encode_rgb8(frames.frame(i).unwrap(), &mut z).unwrap();
        assert!(close(&z, &got[i * 5..(i + 1) * 5], 1e-6), "frame {i}");
    }
    // The part below the threshold takes the candle path.
    let few = frames.range(0, FRAME_ENCODER_MIN - 1).unwrap();
    assert!(close(
        &cae.features(&few, 8).unwrap(),
        &reference(&cae, &few),
        1e-6
    ));
    // Stock kernels: the candle path, the same features.
    cae.set_kernels(Kernels::Stock);
    let stock = cae.features(&frames, 16).unwrap();
    let d = stock
        .iter()
        .zip(&want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(d <= TOL, "stock features differ by {d}");
}

#[test]
fn wrong_lengths_are_errors_that_name_the_buffer() {
    let config = CaeConfig {
        height: 16,
        width: 24,
        conv_channels: vec![4, 4],
        hidden: 8,
        features: 3,
        ..CaeConfig::default()
    };
    let cae = Cae::new(config, 0).unwrap();
    let mut enc = FrameEncoder::new(&cae).unwrap();
    let frame = vec![100u8; 16 * 24 * 3];
    let mut z = [7f32; 3];
    for len in [
        0,
        16 * 24 * 3 - 1,
        16 * 24 * 3 + 1,
        2 * 16 * 24 * 3,
        16 * 24,
    ] {
        let bytes = vec![1u8; len];
        match enc.encode_rgb8(&bytes, &mut z) {
            Err(Error::BufferLength { expected, got, .. }) => {
                assert_eq!((expected, got), (16 * 24 * 3, len));
            }
            other => panic!("frame of {len} bytes: {other:?}"),
        }
        let msg = enc.encode_rgb8(&bytes, &mut z).unwrap_err().to_string();
        assert!(
            msg.contains("frame") && msg.contains("16x24x3") && msg.contains("1152"),
            "{msg}"
        );
        assert_eq!(z, [7.0; 3], "nothing is written on error");
    }
    for len in [0, 2, 4, 10] {
        let mut out = vec![7f32; len];
        match enc.encode_rgb8(&frame, &mut out) {
            Err(Error::BufferLength { expected, got, .. }) => assert_eq!((expected, got), (3, len)),
            other => panic!("output of {len}: {other:?}"),
        }
        let msg = enc.encode_rgb8(&frame, &mut out).unwrap_err().to_string();
        assert!(msg.contains("feature output") && msg.contains('3'), "{msg}");
        assert!(out.iter().all(|&v| v == 7.0));
    }
    // Still fine afterwards.
    enc.encode_rgb8(&frame, &mut z).unwrap();
    let want = reference(&cae, &Frames::new(&frame, 16, 24, 3).unwrap());
    assert!(z.iter().zip(&want).all(|(a, b)| (a - b).abs() <= TOL));
}

#[test]
fn encoder_is_a_snapshot_and_send() {
    fn assert_send<T: Send>(_: &T) {}
    let config = CaeConfig {
        height: 8,
        width: 8,
        conv_channels: vec![3],
        hidden: 5,
        features: 2,
        batch_norm: false,
        ..CaeConfig::default()
    };
    let cae = Cae::new(config, 1).unwrap();
    let frame = random_frames(1, 8, 8, 3, 3);
    let frames = Frames::new(&frame, 8, 8, 3).unwrap();
    let before = cae.features(&frames, 1).unwrap();
    let mut enc = FrameEncoder::new(&cae).unwrap();
    assert_send(&enc);
    // Change the model after the snapshot.
    let other = Cae::new(cae.config().clone(), 2).unwrap();
    cae.restore(&other.snapshot().unwrap()).unwrap();
    let after = cae.features(&frames, 1).unwrap();
    assert_ne!(before, after);
    // The encoder works on another thread and keeps the old weights.
    let z = std::thread::spawn(move || {
        let mut z = [0f32; 2];
        enc.encode_rgb8(&frame, &mut z).unwrap();
        z
    })
    .join()
    .unwrap();
    assert!(z.iter().zip(&before).all(|(a, b)| (a - b).abs() <= TOL));
}

#[test]
fn many_encoders_start_and_stop() {
    // Table II has layers large enough for the helper thread (on a
    // machine with two threads); dropping must stop it, also right after
    // a frame and without any frame.
    let cae = Cae::new(
        CaeConfig {
            batch_norm: false,
            ..CaeConfig::paper()
        },
        0,
    )
    .unwrap();
    let frame = random_frames(1, 112, 112, 3, 0);
    let mut z = [0f32; 10];
    let mut first = None;
    for i in 0..20 {
        let mut enc = FrameEncoder::new(&cae).unwrap();
        if i % 2 == 0 {
            for _ in 0..3 {
                enc.encode_rgb8(&frame, &mut z).unwrap();
            }
            // Bit-identical from run to run and encoder to encoder.
            assert_eq!(*first.get_or_insert(z), z);
        }
    }
}
