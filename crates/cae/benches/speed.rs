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
//! The `FrameEncoder` figures (one frame, and the batched encode, whose
//! conv stacks run the same kernels) are measured under every kernel set
//! the CPU has (`cae::set_isa`); the training step is measured once, under
//! the default, as it runs the same code in every setting (its GEMMs
//! follow the `gemm` crate's own CPU detection). The machine's fp32 GEMM
//! peak is measured in the same run (`benches-common/peak.rs`).
//!
//! `cargo bench -p cae --bench speed` (optionally `-- --runs N` to scale
//! the run counts, `--no-stock` to skip the stock-candle comparison). The
//! last lines, one per kernel set, the default (`MOTION_SWITCHING_ISA`,
//! else detected) last, are `train_step_s=<median> encode_ms=<median>
//! batch_encode_fps=<median> isa=<set> peak_gflops=<all cores>
//! train_peak_frac=<train step / all-core peak> encode_peak_frac=<one
//! frame / the peak of the threads it runs on> peak1_gflops=<1 core>
//! encode_over_default=<the set's single-frame encode / the default's,
//! median of rounds taking turns> portable_fp_ratio=<AVX2 + FMA
//! multiply-add / the portable path's, 1 core>` (the last field only
//! where the CPU has AVX2 + FMA),
//! `encode_ms` being the `FrameEncoder` figure.

#[path = "../../../benches-common/peak.rs"]
mod peak;

use std::time::Instant;

use cae::model::{KERNEL, STRIDE};
use cae::synthetic::Scene;
use cae::{Cae, CaeConfig, FrameEncoder, Frames, Isa, Kernels, TrainConfig, Trainer};
use candle_core::Tensor;
use candle_nn::Optimizer;

#[path = "../../../benches-common/stats.rs"]
mod stats;
use stats::{arg, median};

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
        "{name:<44} median {:>9.3}{suffix}  min {:>9.3}{suffix}  max {:>9.3}{suffix}  ({} runs)",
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
    /// With `FrameEncoder` (fast kernels only): median ms, and the threads
    /// the encoder can use.
    frame_encoder: Option<(f64, usize)>,
    batch_encode_fps: f64,
}

/// Multiply-adds of one frame's matrix products, from the conv and fc
/// shapes: `(encoder forward, decoder forward, first conv)`.
///
/// - a `K x K` convolution (stride 2) from `c_in` to `c_out` channels with
///   an `oh x ow` output: each output value sums `K^2 c_in` products,
///   `oh ow c_out c_in K^2`;
/// - a transposed convolution with an `ih x iw` input: each input value
///   scatters into `K^2 c_out` outputs, `ih iw c_in c_out K^2`;
/// - a linear layer: `n_in n_out`.
///
/// Table II: 40.08 M for the encoder (conv 9.63 M + 25.69 M + 1.61 M, fc
/// 3.14 M + 0.01 M), the same for the decoder. Not counted: biases,
/// activations, batch norm, the loss and Adam (element-wise, under 1%),
/// and the kernels' extra work on their wide grids (each row of a conv
/// output computed one or two columns wider, 2 to 7% per layer).
fn macs(c: &CaeConfig) -> (f64, f64, f64) {
    let k2 = (KERNEL * KERNEL) as f64;
    let (mut h, mut w, mut cin) = (c.height, c.width, c.channels);
    let (mut enc, mut first) = (0.0, 0.0);
    for (i, &cout) in c.conv_channels.iter().enumerate() {
        (h, w) = (h / STRIDE, w / STRIDE);
        let m = (h * w * cout * cin) as f64 * k2;
        if i == 0 {
            first = m;
        }
        enc += m;
        cin = cout;
    }
    let (flat, hidden, z) = (c.flat_len(), c.hidden, c.features);
    enc += (flat * hidden + hidden * z) as f64;
    // Decoder: fc z -> hidden -> flat, then the transposed convs from the
    // bottleneck (h x w) up, each doubling the size.
    let mut dec = (z * hidden + hidden * flat) as f64;
    for pair in c.decoder_channels().windows(2) {
        dec += (h * w * pair[0] * pair[1]) as f64 * k2;
        (h, w) = (h * STRIDE, w * STRIDE);
    }
    (enc, dec, first)
}

/// Floating-point operations of one training step on `batch` frames:
/// forward (encoder + decoder), then for every layer the weight gradient
/// and the input gradient, each as many multiply-adds as its forward,
/// except the first conv's input gradient (the frames need none):
/// `2 batch (3 (enc + dec) - first)`, 14.77 GFLOP for Table II at 32.
fn train_step_flops(c: &CaeConfig, batch: usize) -> f64 {
    let (enc, dec, first) = macs(c);
    2.0 * batch as f64 * (3.0 * (enc + dec) - first)
}

/// Floating-point operations of encoding one frame (the encoder forward,
/// dense: the `FrameEncoder` skips fc1's zero inputs, about half of
/// them, so it does up to 4% fewer): 80.15 MFLOP for Table II.
fn encode_flops(c: &CaeConfig) -> f64 {
    2.0 * macs(c).0
}

/// `FrameEncoder` on one `u8` frame: median ms, and the encoder's threads.
fn frame_encoder(cae: &Cae, frames: &Frames<'_>, scale: usize, label: &str) -> (f64, usize) {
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
    (median(runs) * 1e3, encoder.threads())
}

/// 256 frames, from `u8` frames to features: median frames per second.
fn batched(cae: &Cae, frames: &Frames<'_>, runs: usize, label: &str) -> f64 {
    let view = frames.range(0, BATCH_FRAMES).expect("256 frames");
    let many = time(1, runs, || {
        std::hint::black_box(cae.features(&view, ENCODE_CHUNK).expect("features"));
    });
    let fps: Vec<f64> = many.iter().map(|s| BATCH_FRAMES as f64 / s).collect();
    summary(&format!("{label} encode 256 frames"), &many, 1e3, " ms");
    let fps = median(fps);
    println!(
        "{:<44} median {:>9.1} frames/s",
        format!("{label} batched encode"),
        fps
    );
    fps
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
    let frame_encoder = (!stock).then(|| frame_encoder(cae, frames, scale, label));
    let batch_runs = if stock { 3 * scale } else { 15 * scale };
    let batch_encode_fps = batched(cae, frames, batch_runs, label);
    Numbers {
        train_step_s: median(steps),
        encode_ms: median(enc) * 1e3,
        frame_encoder,
        batch_encode_fps,
    }
}

fn main() {
    keep_freed_memory();
    let scale = arg("--runs", 1).max(1);
    let with_stock = !std::env::args().any(|a| a == "--no-stock");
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
    let mut peak = peak::Peak::measure();
    let (train_flops, encode) = (train_step_flops(&config, BATCH), encode_flops(&config));
    let fast_model = Cae::new(config.clone(), 0).expect("model");
    // The FrameEncoder kernels under every other kernel set the CPU has,
    // then everything under the default.
    let default = cae::set_isa(None);
    let others: Vec<(Isa, (f64, usize), f64)> = Isa::available()
        .into_iter()
        .filter(|&l| l != default)
        .map(|level| {
            cae::set_isa(Some(level));
            let label = format!("fast ({level})");
            let one = frame_encoder(&fast_model, &frames, scale, &label);
            let fps = batched(&fast_model, &frames, 15 * scale, &label);
            peak.resample();
            (level, one, fps)
        })
        .collect();
    cae::set_isa(None);
    let fast = measure(&fast_model, &frames, scale, &format!("fast ({default})"));
    peak.resample();
    batch_norm_step(&frames, scale);
    if with_stock {
        let mut stock_model = Cae::new(config, 0).expect("model");
        stock_model.set_kernels(Kernels::Stock);
        let stock = measure(&stock_model, &frames, scale, "stock candle");
        println!(
            "speed-up over stock candle: train step {:.1}x, encode (FrameEncoder) {:.1}x, encode (candle path) {:.1}x, batched encode {:.1}x",
            stock.train_step_s / fast.train_step_s,
            stock.encode_ms / fast.frame_encoder.map_or(f64::NAN, |f| f.0),
            stock.encode_ms / fast.encode_ms,
            fast.batch_encode_fps / stock.batch_encode_fps
        );
    }
    let (diff, enc_diff) = paths_agree(&fast_model, &frames);
    println!(
        "max |fast - stock| feature difference on 4 frames: {diff:.2e}, |FrameEncoder - fast|: {enc_diff:.2e}; load average now {}",
        loadavg()
    );
    let paired = paired_encodes(&fast_model, &frames, scale);
    peak.resample();
    peak.print_final();
    let threads = rayon::current_num_threads();
    let (train_peak, train_name) = peak.for_threads(threads);
    let train_gflops = peak::gflops(train_flops, fast.train_step_s);
    println!(
        "FLOPs (model shapes): train step {:.2} GFLOP ({BATCH} frames), encode {:.2} MFLOP per frame; \
         train step {train_gflops:.1} GFLOP/s; train_peak_frac against the {train_name} peak \
         ({threads} rayon threads); the train step is measured under {default} only \
         (the same code in every kernel set)",
        train_flops / 1e9,
        encode / 1e6
    );
    let default_encoder = fast.frame_encoder.unwrap_or((f64::NAN, 1));
    let all = others.into_iter().chain(std::iter::once((
        default,
        default_encoder,
        fast.batch_encode_fps,
    )));
    let train = (fast.train_step_s, train_gflops / train_peak);
    let lines: Vec<String> = all
        .map(|r| {
            let over = paired.get(&r.0).copied().unwrap_or(f64::NAN);
            last_line(&peak, encode, train, r, over)
        })
        .collect();
    for line in lines {
        println!("{line}");
    }
}

/// Each kernel set's single-frame encode against the default's, taking
/// turns: rounds of 20 encodes with each set's `FrameEncoder`, the ratio
/// of the two rounds' times, the median over 50 rounds (x `scale`). A
/// shared host's slow spells last seconds, so they hit both sides of each
/// ratio alike, as the MTRNN bench's paired epochs do.
fn paired_encodes(
    cae: &Cae,
    frames: &Frames<'_>,
    scale: usize,
) -> std::collections::BTreeMap<Isa, f64> {
    let default = cae::set_isa(None);
    let mut encoders: Vec<(Isa, FrameEncoder)> = Isa::available()
        .into_iter()
        .map(|level| {
            cae::set_isa(Some(level));
            (level, FrameEncoder::new(cae).expect("frame encoder"))
        })
        .collect();
    cae::set_isa(None);
    let frame = frames.frame(0).expect("frame");
    let mut z = vec![0f32; encoders[0].1.dim()];
    let mut round = |encoder: &mut FrameEncoder| {
        let t = Instant::now();
        for _ in 0..20 {
            encoder.encode_rgb8(frame, &mut z).expect("encode");
            std::hint::black_box(&z);
        }
        t.elapsed().as_secs_f64()
    };
    let mut ratios: Vec<Vec<f64>> = vec![Vec::new(); encoders.len()];
    let at = encoders
        .iter()
        .position(|(l, _)| *l == default)
        .expect("the default set is available");
    for r in 0..=50 * scale {
        let times: Vec<f64> = encoders.iter_mut().map(|(_, e)| round(e)).collect();
        if r > 0 {
            for (v, t) in ratios.iter_mut().zip(&times) {
                v.push(t / times[at]);
            }
        }
    }
    let out: std::collections::BTreeMap<Isa, f64> = encoders
        .iter()
        .map(|(l, _)| *l)
        .zip(ratios.into_iter().map(median))
        .collect();
    for (level, over) in &out {
        println!("{level:<8}: single-frame encode {over:.3} x the {default} time (median of the paired rounds)");
    }
    out
}

/// For reference (not a target): the training step of the paper's
/// configuration, with batch norm.
fn batch_norm_step(frames: &Frames<'_>, scale: usize) {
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

/// A check that the paths compute the same thing: the largest feature
/// difference on 4 frames between the fast and the stock candle path, and
/// between `FrameEncoder` and the fast path.
fn paths_agree(fast_model: &Cae, frames: &Frames<'_>) -> (f32, f32) {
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
    let mut encoder = FrameEncoder::new(fast_model).expect("frame encoder");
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
    (diff, enc_diff)
}

/// One kernel set's last line, `(isa, (encode ms, encoder threads),
/// batched frames/s)`, with the training step's `(seconds, fraction of
/// peak)`; prints the encoder's GFLOP/s first.
fn last_line(
    peak: &peak::Peak,
    encode: f64,
    (train_step_s, train_frac): (f64, f64),
    (level, (ms, enc_threads), fps): (Isa, (f64, usize), f64),
    over_default: f64,
) -> String {
    let (enc_peak, enc_name) = peak.for_threads(enc_threads);
    let enc_gflops = peak::gflops(encode, ms / 1e3);
    println!(
        "{level:<8}: encode {enc_gflops:.1} GFLOP/s, encode_peak_frac against the {enc_name} peak \
         (FrameEncoder threads: {enc_threads})"
    );
    format!(
        "train_step_s={train_step_s:.4} encode_ms={ms:.3} batch_encode_fps={fps:.1} isa={level} \
         peak_gflops={:.1} train_peak_frac={train_frac:.3} encode_peak_frac={:.3} peak1_gflops={:.1} \
         encode_over_default={over_default:.3}{}",
        peak.all,
        enc_gflops / enc_peak,
        peak.one,
        peak.fp_ratio_field()
    )
}
