//! Speed of the Table II CAE at 112 x 112, batch 32, without batch norm:
//! one training step (forward, backward, Adam), encoding one frame, and a
//! batched encode of 256 frames; medians over many runs, for this crate's
//! kernels and, for comparison, candle's stock ops in the same run (plus,
//! for reference, a training step with batch norm on).
//!
//! Encoding one frame is measured three ways: with [`cae::FrameEncoder`]
//! (from the `u8` frame to the features; the headline figure), through
//! the model's candle path with this crate's kernels (`Cae::encode` of a
//! ready `[1, 3, 112, 112]` tensor), and that path on stock candle ops.
//!
//! `cargo bench -p cae --bench speed` (optionally `-- --runs N` to scale
//! the run counts, `--no-stock` to skip the stock-candle comparison). The
//! last line is `train_step_s=<median> encode_ms=<median> batch_encode_fps=<median>`,
//! `encode_ms` being the `FrameEncoder` figure.

use std::time::Instant;

use cae::synthetic::Scene;
use cae::{Cae, CaeConfig, FrameEncoder, Frames, Kernels, TrainConfig, Trainer};
use candle_core::Tensor;
use candle_nn::Optimizer;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

extern "C" {
    /// mimalloc's option setter (linked in by the `mimalloc` crate).
    fn mi_option_set(option: i32, value: std::ffi::c_long);
}

/// `mi_option_purge_delay` in mimalloc v3's `mi_option_t`.
const MI_OPTION_PURGE_DELAY: i32 = 15;

/// Keep freed memory instead of returning it to the OS after 10 ms: the
/// training step frees and reallocates tensors of up to 26 MB, and fresh
/// pages cost a page fault and kernel zeroing each time.
fn keep_freed_memory() {
    // SAFETY: plain option setter; any value is valid (-1: never purge).
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

const BATCH: usize = 32;
const BATCH_FRAMES: usize = 256;
/// Frames per forward pass in the batched encode.
const ENCODE_CHUNK: usize = 64;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Runs `f` `warmup` times untimed, then `runs` times timed; seconds each.
fn time(warmup: usize, runs: usize, mut f: impl FnMut()) -> Vec<f64> {
    for _ in 0..warmup {
        f();
    }
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect()
}

fn summary(name: &str, v: &[f64], unit: f64, suffix: &str) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    println!(
        "{name:<34} median {:>9.3}{suffix}  min {:>9.3}{suffix}  max {:>9.3}{suffix}  ({} runs)",
        median(v.to_vec()) * unit,
        s[0] * unit,
        s[s.len() - 1] * unit,
        v.len()
    );
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "n/a".into())
}

struct Numbers {
    train_step_s: f64,
    /// Through the model's candle path.
    encode_ms: f64,
    /// With `FrameEncoder` (fast kernels only).
    frame_encoder_ms: Option<f64>,
    batch_encode_fps: f64,
}

fn measure(cae: &Cae, frames: &Frames<'_>, scale: usize, label: &str) -> Numbers {
    let stock = cae.kernels() == Kernels::Stock;
    let idx: Vec<usize> = (0..BATCH).collect();
    let x = frames.to_tensor(&idx).expect("batch");
    // Train steps change the weights; encode with the initial ones.
    let initial = cae.snapshot().expect("snapshot");
    // Training step.
    let step_runs = if stock { 3 * scale } else { 15 * scale };
    let steps = if stock {
        let mut opt = candle_nn::AdamW::new(
            cae.trainable_vars(),
            candle_nn::ParamsAdamW {
                lr: 1e-3,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .expect("AdamW");
        time(1, step_runs, || {
            let loss = cae.loss(&x, &x, true).expect("loss");
            opt.backward_step(&loss).expect("step");
        })
    } else {
        let mut trainer = Trainer::new(
            cae,
            TrainConfig {
                progress: false,
                ..TrainConfig::default()
            },
        )
        .expect("trainer");
        time(2, step_runs, || {
            trainer.train_step(cae, &x, &x).expect("step");
        })
    };
    summary(&format!("{label} train step (b=32)"), &steps, 1.0, " s ");
    cae.restore(&initial).expect("restore");
    // One frame.
    let one = frames.to_tensor(&[0]).expect("frame");
    let enc_runs = if stock { 30 * scale } else { 200 * scale };
    let enc = time(5, enc_runs, || {
        let z = cae.encode(&one).expect("encode");
        std::hint::black_box(z.to_vec2::<f32>().expect("features"));
    });
    summary(
        &format!("{label} encode 1 frame, candle path"),
        &enc,
        1e3,
        " ms",
    );
    // One frame with FrameEncoder, from the u8 frame.
    let frame_encoder_ms = (!stock).then(|| {
        let mut encoder = FrameEncoder::new(cae).expect("frame encoder");
        let frame = frames.frame(0).expect("frame");
        let mut z = vec![0f32; encoder.dim()];
        let runs = time(20, 1000 * scale, || {
            encoder.encode_rgb8(frame, &mut z).expect("encode");
            std::hint::black_box(&z);
        });
        summary(
            &format!("{label} encode 1 frame, FrameEncoder"),
            &runs,
            1e3,
            " ms",
        );
        median(runs) * 1e3
    });
    // 256 frames, from u8 frames to features.
    let batch_runs = if stock { 3 * scale } else { 15 * scale };
    let view = frames.range(0, BATCH_FRAMES).expect("256 frames");
    let many = time(1, batch_runs, || {
        std::hint::black_box(cae.features(&view, ENCODE_CHUNK).expect("features"));
    });
    let fps: Vec<f64> = many.iter().map(|s| BATCH_FRAMES as f64 / s).collect();
    summary(&format!("{label} encode 256 frames"), &many, 1e3, " ms");
    println!(
        "{:<34} median {:>9.1} frames/s",
        format!("{label} batched encode"),
        median(fps.clone())
    );
    Numbers {
        train_step_s: median(steps),
        encode_ms: median(enc) * 1e3,
        frame_encoder_ms,
        batch_encode_fps: median(fps),
    }
}

fn main() {
    keep_freed_memory();
    let args: Vec<String> = std::env::args().collect();
    let scale = args
        .iter()
        .position(|a| a == "--runs")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse::<usize>().ok())
        .unwrap_or(1)
        .max(1);
    let with_stock = !args.iter().any(|a| a == "--no-stock");
    println!(
        "cae speed: 112x112, batch {BATCH}, no batch norm; rayon threads {}, RAYON_NUM_THREADS={}, load average {}",
        rayon::current_num_threads(),
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into()),
        loadavg()
    );
    let config = CaeConfig {
        batch_norm: false,
        ..CaeConfig::default()
    };
    let scene = Scene::new(112, 112);
    let (pixels, _) = scene.stage_frames(BATCH_FRAMES.div_ceil(6), 1);
    let frames = Frames::new(&pixels, 112, 112, 3).expect("frames");
    let fast_model = Cae::new(config.clone(), 0).expect("model");
    let fast = measure(&fast_model, &frames, scale, "fast");
    {
        // For reference (not a target): the paper's configuration, with batch norm.
        let bn = Cae::new(CaeConfig::default(), 0).expect("model");
        let x = frames
            .to_tensor(&(0..BATCH).collect::<Vec<_>>())
            .expect("batch");
        let mut trainer = Trainer::new(
            &bn,
            TrainConfig {
                progress: false,
                ..TrainConfig::default()
            },
        )
        .expect("trainer");
        let steps = time(2, 10 * scale, || {
            trainer.train_step(&bn, &x, &x).expect("step");
        });
        summary("fast train step, batch norm on", &steps, 1.0, " s ");
    }
    if with_stock {
        let mut stock_model = Cae::new(config, 0).expect("model");
        stock_model.set_kernels(Kernels::Stock);
        let stock = measure(&stock_model, &frames, scale, "stock candle");
        println!(
            "speed-up over stock candle: train step {:.1}x, encode (FrameEncoder) {:.1}x, encode (candle path) {:.1}x, batched encode {:.1}x",
            stock.train_step_s / fast.train_step_s,
            stock.encode_ms / fast.frame_encoder_ms.unwrap_or(f64::NAN),
            stock.encode_ms / fast.encode_ms,
            fast.batch_encode_fps / stock.batch_encode_fps
        );
    }
    // A check that both paths compute the same thing.
    let x: Tensor = frames.to_tensor(&[0, 1, 2, 3]).expect("frames");
    let mut twin = fast_model.clone();
    twin.set_kernels(Kernels::Stock);
    let a = fast_model
        .encode(&x)
        .expect("fast")
        .flatten_all()
        .expect("flat")
        .to_vec1::<f32>()
        .expect("vec");
    let b = twin
        .encode(&x)
        .expect("stock")
        .flatten_all()
        .expect("flat")
        .to_vec1::<f32>()
        .expect("vec");
    let diff = a
        .iter()
        .zip(&b)
        .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
    let mut encoder = FrameEncoder::new(&fast_model).expect("frame encoder");
    let mut z = vec![0f32; encoder.dim()];
    let mut enc_diff = 0f32;
    for i in 0..4 {
        encoder
            .encode_rgb8(frames.frame(i).expect("frame"), &mut z)
            .expect("encode");
        for (p, q) in z.iter().zip(&a[i * z.len()..]) {
            enc_diff = enc_diff.max((p - q).abs());
        }
    }
    println!(
        "max |fast - stock| feature difference on 4 frames: {diff:.2e}, |FrameEncoder - fast|: {enc_diff:.2e}; load average now {}",
        loadavg()
    );
    println!(
        "train_step_s={:.4} encode_ms={:.3} batch_encode_fps={:.1}",
        fast.train_step_s,
        fast.frame_encoder_ms.unwrap_or(f64::NAN),
        fast.batch_encode_fps
    );
}
