//! Every kernel set this CPU has against the portable one, and the choice
//! of kernel set through `MOTION_SWITCHING_ISA` and the API.
//!
//! Tolerances are the ones `cae::Isa` documents: the `FrameEncoder`
//! kernels under `avx2` and `avx512` (FMA intrinsics) within 1e-5 of
//! `portable` on the features; a training step does not depend on the setting
//! (its GEMMs follow the `gemm` crate's own detection), so its loss agrees
//! to 1e-6 relative (the order of a parallel `f64` sum).
//!
//! CI reruns this file under each `MOTION_SWITCHING_ISA` the machine has;
//! the comparisons set the level through the API and so do not depend on
//! the variable, the default-choice checks read it.

use std::process::Command;
use std::sync::Mutex;

use cae::synthetic::Scene;
use cae::{set_isa, Augment, Cae, CaeConfig, FrameEncoder, Frames, Isa, TrainConfig, Trainer};
use cae::{FRAME_ENCODER_MIN, ISA_ENV};

/// `set_isa` is process-wide: tests that change it take turns.
static LEVEL: Mutex<()> = Mutex::new(());

fn lock() -> std::sync::MutexGuard<'static, ()> {
    LEVEL.lock().unwrap_or_else(|e| e.into_inner())
}

/// 32 x 32 with batch norm: every kernel shape (4-, 2- and 1-vector
/// channel groups) on frames small enough for many.
fn small() -> Cae {
    let config = CaeConfig {
        height: 32,
        width: 32,
        conv_channels: vec![64, 32, 16],
        hidden: 40,
        features: 5,
        ..CaeConfig::default()
    };
    Cae::new(config, 7).unwrap()
}

fn pixels(h: usize, w: usize, per_stage: usize) -> Vec<u8> {
    Scene::new(h, w).stage_frames(per_stage, 5).0
}

/// `FrameEncoder` features of every frame, prepared under `level`.
fn encode_all(cae: &Cae, frames: &Frames<'_>, level: Isa) -> Vec<f32> {
    assert_eq!(set_isa(Some(level)), level);
    let mut enc = FrameEncoder::new(cae).unwrap();
    assert_eq!(enc.isa(), level, "the encoder follows the setting");
    let mut out = vec![0f32; frames.len() * enc.dim()];
    for (i, z) in out.chunks_exact_mut(enc.dim()).enumerate() {
        enc.encode_rgb8(frames.frame(i).unwrap(), z).unwrap();
    }
    out
}

fn compare(level: Isa, what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len());
    match level {
        Isa::Portable => assert_eq!(got, want, "{level} {what}: bit for bit"),
        Isa::Avx2 | Isa::Avx512 => {
            for (a, b) in got.iter().zip(want) {
                assert!((a - b).abs() <= 1e-5, "{level} {what}: {a} vs {b}");
            }
        }
    }
}

#[test]
fn frame_encoder_agrees_with_portable() {
    let _guard = lock();
    // Table II at 112 x 112 (six frames) and the small model (36 frames).
    let table_two = Cae::new(CaeConfig::default(), 3).unwrap();
    let big = pixels(112, 112, 1);
    let big = Frames::new(&big, 112, 112, 3).unwrap();
    let small_model = small();
    let little = pixels(32, 32, 6);
    let little = Frames::new(&little, 32, 32, 3).unwrap();
    for (name, cae, frames) in [
        ("Table II", &table_two, &big),
        ("32x32", &small_model, &little),
    ] {
        let want = encode_all(cae, frames, Isa::Portable);
        assert!(want.iter().all(|v| *v > 0.0 && *v < 1.0));
        for level in Isa::available() {
            let got = encode_all(cae, frames, level);
            compare(level, name, &got, &want);
        }
    }
    set_isa(None);
}

#[test]
fn batched_features_agree_with_portable() {
    let _guard = lock();
    let cae = small();
    let px = pixels(32, 32, 6);
    let frames = Frames::new(&px, 32, 32, 3).unwrap();
    assert!(frames.len() >= FRAME_ENCODER_MIN, "the FrameEncoder path");
    set_isa(Some(Isa::Portable));
    let want = cae.features(&frames, 16).unwrap();
    for level in Isa::available() {
        assert_eq!(set_isa(Some(level)), level);
        let got = cae.features(&frames, 16).unwrap();
        compare(level, "Cae::features", &got, &want);
    }
    set_isa(None);
}

/// The losses of two training steps from the same start.
fn two_steps(level: Isa) -> [f64; 2] {
    assert_eq!(set_isa(Some(level)), level);
    let cae = small();
    let px = pixels(32, 32, 2);
    let frames = Frames::new(&px, 32, 32, 3).unwrap();
    let x = frames.to_tensor(&(0..8).collect::<Vec<_>>()).unwrap();
    let mut trainer = Trainer::new(
        &cae,
        TrainConfig {
            progress: false,
            augment: Augment::none(),
            ..TrainConfig::default()
        },
    )
    .unwrap();
    let first = trainer.train_step(&cae, &x, &x).unwrap();
    let second = trainer.train_step(&cae, &x, &x).unwrap();
    [first, second]
}

#[test]
fn training_step_does_not_depend_on_the_setting() {
    let _guard = lock();
    let want = two_steps(Isa::Portable);
    assert!(want[0].is_finite() && want[0] > 0.0);
    for level in Isa::available() {
        let got = two_steps(level);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() <= 1e-6 * b.abs(), "{level}: loss {a} vs {b}");
        }
    }
    set_isa(None);
}

#[test]
fn the_api_picks_a_level_clamped_to_the_cpu() {
    let _guard = lock();
    let avail = Isa::available();
    assert_eq!(avail[0], Isa::Portable);
    assert!(avail.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(Isa::detect(), *avail.last().unwrap());
    let cae = small();
    for level in Isa::ALL {
        let got = set_isa(Some(level));
        assert_eq!(got, level.clamp_to_cpu());
        assert!(got <= level && got.is_available());
        assert_eq!(got == level, avail.contains(&level));
        assert_eq!(cae::isa(), got);
        assert_eq!(FrameEncoder::new(&cae).unwrap().isa(), got);
    }
    let default = set_isa(None);
    assert_eq!(
        default,
        expected_default(std::env::var(ISA_ENV).ok().as_deref())
    );
    assert_eq!(cae::isa(), default);
}

#[test]
fn names_round_trip() {
    for level in Isa::ALL {
        assert_eq!(level.to_string().parse::<Isa>().unwrap(), level);
    }
    assert_eq!(Isa::Avx512.to_string(), "avx512");
    assert_eq!(Isa::Avx2.to_string(), "avx2");
    assert_eq!(Isa::Portable.to_string(), "portable");
    assert_eq!("Portable\n".parse::<Isa>().unwrap(), Isa::Portable);
    assert!("generic".parse::<Isa>().is_err());
}

/// The level the variable's value should give.
fn expected_default(value: Option<&str>) -> Isa {
    match value.map(str::trim) {
        None | Some("") => Isa::detect(),
        Some(v) => v.parse::<Isa>().map_or(Isa::detect(), Isa::clamp_to_cpu),
    }
}

/// Set in the child processes of `the_variable_picks_the_default`.
const CHILD: &str = "CAE_ISA_TEST_CHILD";

/// In a child process: reports the default level and an encoder's.
#[test]
fn child_reports_default() {
    if std::env::var_os(CHILD).is_none() {
        return;
    }
    let cae = small();
    let a = FrameEncoder::new(&cae).unwrap().isa();
    let b = FrameEncoder::new(&cae).unwrap().isa();
    assert_eq!(a, b);
    println!("child-isa={} encoder={a}", cae::isa());
}

#[test]
fn the_variable_picks_the_default() {
    let exe = std::env::current_exe().unwrap();
    let values: [Option<&str>; 7] = [
        None,
        Some(" "),
        Some("portable"),
        Some("avx2"),
        Some("avx512"),
        Some("AVX512"),
        Some("neon"),
    ];
    for value in values {
        let mut cmd = Command::new(&exe);
        cmd.args([
            "child_reports_default",
            "--exact",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD, "1");
        match value {
            Some(v) => cmd.env(ISA_ENV, v),
            None => cmd.env_remove(ISA_ENV),
        };
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "child failed for {value:?}");
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        let want = expected_default(value);
        // The harness prints `test child_reports_default ... ` on the
        // same line: look for the words.
        let word = |key: &str| {
            stdout
                .split_whitespace()
                .find_map(|w| w.strip_prefix(key).map(str::to_owned))
                .unwrap_or_else(|| panic!("no {key} for {value:?}: {stdout}"))
        };
        assert_eq!(word("child-isa="), want.to_string(), "{ISA_ENV}={value:?}");
        assert_eq!(word("encoder="), want.to_string(), "{ISA_ENV}={value:?}");
        let warned = match value.map(str::trim) {
            None | Some("") => false,
            Some(v) => match v.parse::<Isa>() {
                Ok(level) => level != want,
                Err(_) => true,
            },
        };
        let warnings = stderr.matches(&format!("cae: {ISA_ENV}=")).count();
        assert_eq!(warnings, usize::from(warned), "{value:?}: {stderr}");
    }
}
