//! One training epoch of the paper-sized MTRNN (27/80/20, tau 1/5/70,
//! 12 sequences x 608 steps, full BPTT and one Adam step), hand-written
//! trainer against the candle-autograd reference, in the same run.
//!
//! candle is timed with 1 and with the default number of threads, and the
//! faster of the two is its headline figure.
//!
//! The hand-written trainer runs under every kernel set the CPU has
//! (`mtrnn::set_isa`), next to the machine's fp32 GEMM peak measured in the
//! same run (`benches-common/peak.rs`). One line per kernel set, the
//! default one (`MOTION_SWITCHING_ISA`, else detected) last:
//! `hand_ms=<median> candle_ms=<median> ratio=<candle/hand> isa=<set>
//! peak_gflops=<all cores> peak_frac=<hand, all cores / all-core peak>
//! peak1_gflops=<1 core> over_default=<time / the default set's>
//! over_default1=<the same, 1 thread> portable_fp_ratio=<AVX2 + FMA
//! multiply-add / the portable path's, 1 core>` (the last field only
//! where the CPU has AVX2 + FMA). The kernel sets take turns epoch
//! by epoch, and `over_default` is the median over those pairs of
//! epochs, so that a shared host's slow spells, which last seconds, hit
//! both sides of each ratio alike.
//!
//! Beside it, each kernel set times the folding experiment's epoch of one
//! ensemble member (`member_data`, `member_trainer`: 24 sequences of 608
//! steps and 24 last-subtask suffixes of 153, mini-batches of 6, input
//! noise, the motor channels mixed 0.9, one thread, as the experiment's
//! members run one per core), printed before `portable_fp_ratio` as
//! `member_ms=<median> member_peak1_frac=<its rate / the 1-core peak>`.

#[path = "../tests/oracle/mod.rs"]
mod oracle;

#[path = "../../../benches-common/peak.rs"]
mod peak;

use std::time::Instant;

use mtrnn::{
    ChannelGroup, Isa, MixSchedule, Mtrnn, MtrnnConfig, Optimizer, Sequence, TrainConfig, Trainer,
};

#[path = "../../../benches-common/stats.rs"]
mod stats;
use stats::median;

fn data() -> Vec<Sequence<f32>> {
    (0..12).map(|s| smooth(s, 608)).collect()
}

/// A sequence of `len` steps of smooth values in (0.15, 0.85), `salt`
/// telling sequences apart.
fn smooth(salt: usize, len: usize) -> Sequence<f32> {
    let v: Vec<f32> = (0..len)
        .flat_map(|t| {
            (0..27).map(move |c| {
                let p = t as f32 * (0.01 + 0.002 * c as f32) + salt as f32 * 0.7 + c as f32;
                0.5 + 0.35 * p.sin()
            })
        })
        .collect();
    Sequence::new(v, 27).unwrap()
}

/// The folding experiment's training set in shape: 24 whole sequences of
/// 608 steps and 24 suffixes of 153 (the last subtask alone).
fn member_data() -> Vec<Sequence<f32>> {
    (0..24)
        .map(|s| smooth(s, 608))
        .chain((0..24).map(|s| smooth(s + 50, 153)))
        .collect()
}

/// One ensemble member as the experiment trains it (`src/experiment`:
/// mini-batches of 6, Adam 2e-3, gradient clip 1, input noise 0.01 on the
/// joints, grippers and image, the motor channels mixed 0.9 and the image
/// 0 in training, the instruction external and weighing 0 in the loss), on
/// one thread, warmed up by three epochs.
fn member_trainer(data: &[Sequence<f32>]) -> Trainer<f32> {
    let groups = [
        ("joints", 12),
        ("grippers", 2),
        ("image", 10),
        ("instruction", 3),
    ];
    let config = MtrnnConfig::default().with_io_channels(
        groups
            .iter()
            .map(|&(name, size)| ChannelGroup::new(name, size))
            .collect(),
    );
    let model = Mtrnn::<f32>::new(config, 7).unwrap();
    let cfg = TrainConfig {
        epochs: usize::MAX,
        batch_size: Some(6),
        optimizer: Optimizer::adam(2e-3),
        clip_grad_norm: Some(1.0),
        input_noise_std: 0.01,
        noise_groups: groups[..3].iter().map(|g| g.0.to_string()).collect(),
        loss_weights: vec![("instruction".into(), 0.0)],
        mix: MixSchedule::constant(0.9, &[("image", 0.0)]).with_external(&["instruction"]),
        seed: 7,
        threads: 1,
        ..Default::default()
    };
    let mut t = Trainer::new(model, cfg).unwrap();
    for _ in 0..3 {
        t.train_epoch(data).unwrap();
    }
    t
}

/// `reps` epochs of each of `trainers` (one per kernel set of `levels`),
/// the sets taking turns epoch by epoch (so that the host's ups and downs
/// hit them alike): `times[level][rep]` in ms.
fn time_turns(
    trainers: &mut [Trainer<f32>],
    data: &[Sequence<f32>],
    levels: &[Isa],
    reps: usize,
) -> Vec<Vec<f64>> {
    let mut times = vec![Vec::with_capacity(reps); levels.len()];
    for _ in 0..reps {
        for ((t, &level), out) in trainers.iter_mut().zip(levels).zip(&mut times) {
            mtrnn::set_isa(Some(level));
            let s = Instant::now();
            std::hint::black_box(t.train_epoch(data).unwrap());
            out.push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    mtrnn::set_isa(None);
    times
}

/// A trainer of the paper-sized model on `threads` threads (0: all),
/// warmed up by five epochs under the kernel set in use.
fn trainer(data: &[Sequence<f32>], threads: usize) -> Trainer<f32> {
    let model = Mtrnn::<f32>::new(MtrnnConfig::default(), 1).unwrap();
    let cfg = TrainConfig {
        epochs: usize::MAX,
        optimizer: Optimizer::adam(1e-3),
        threads,
        ..Default::default()
    };
    let mut t = Trainer::new(model, cfg).unwrap();
    for _ in 0..5 {
        t.train_epoch(data).unwrap();
    }
    t
}

/// `reps` epochs of a fresh trainer per kernel set, taking turns
/// ([`time_turns`]): `times[level][rep]` in ms.
fn time_hand(data: &[Sequence<f32>], levels: &[Isa], threads: usize, reps: usize) -> Vec<Vec<f64>> {
    let mut trainers: Vec<Trainer<f32>> = levels
        .iter()
        .map(|&l| {
            mtrnn::set_isa(Some(l));
            trainer(data, threads)
        })
        .collect();
    time_turns(&mut trainers, data, levels, reps)
}

/// The median over the paired epochs of `times[i] / base[i]`.
fn paired_ratio(times: &[f64], base: &[f64]) -> f64 {
    median(times.iter().zip(base).map(|(a, b)| a / b).collect())
}

fn time_candle(data: &[Sequence<f32>], reps: usize) -> Vec<f64> {
    let model = Mtrnn::<f32>::new(MtrnnConfig::default(), 1).unwrap();
    let params = oracle::OracleParams::new(&model).unwrap();
    let rows = vec![0u32; data.len()];
    let mix = MixSchedule::teacher_forcing();
    let mut state = oracle::AdamState::default();
    for _ in 0..2 {
        params
            .adam_epoch(&model, data, &rows, &mix, &mut state)
            .unwrap();
    }
    (0..reps)
        .map(|_| {
            let s = Instant::now();
            std::hint::black_box(
                params
                    .adam_epoch(&model, data, &rows, &mix, &mut state)
                    .unwrap(),
            );
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect()
}

/// Floating-point operations of one training epoch's matrix products,
/// from the model's weight shape (`N x N`, N = 127 for 27/80/20) and the
/// data: per sequence and time step (S = len - 1 = 607 transitions), three
/// `1 x N` by `N x N` products, each `2 N^2` operations: the forward
/// pre-activation `X(s-1) W^T`, the backward `D(s+1) W`, and the
/// sequence's share of the weight gradient `sum_s D(s)^T X(s-1)` (one GEMM
/// of `N x (S B)` by `(S B) x N`). Total `6 B S N^2` (0.705 GFLOP for 12
/// sequences). Not counted: the padding of the columns to 128 (+0.8%),
/// the sigmoids and element-wise updates, Adam (all O(N) or O(N^2) per
/// step or epoch, well under 1%).
fn epoch_flops(model: &Mtrnn<f32>, data: &[Sequence<f32>]) -> f64 {
    let n = model.neurons() as f64;
    let steps: usize = data.iter().map(|s| s.len() - 1).sum();
    6.0 * steps as f64 * n * n
}

/// Epoch times (ms): `hand[level]` on all cores, `hand1[level]` on one
/// thread, candle on one (`c1`) and on the default threads (`cd`).
struct Times {
    hand: Vec<Vec<f64>>,
    hand1: Vec<Vec<f64>>,
    c1: Vec<f64>,
    cd: Vec<f64>,
    /// The member epochs (`member_trainer`), one thread.
    member: Vec<Vec<f64>>,
}

/// Five rounds, each of 30 all-core and 10 one-thread epochs per kernel
/// set (taking turns) and 3 + 3 candle epochs on one and on the default
/// threads.
fn measure(data: &[Sequence<f32>], levels: &[Isa], peak: &mut peak::Peak) -> Times {
    let rounds = 5;
    let mut hand = vec![Vec::new(); levels.len()];
    let mut hand1 = vec![Vec::new(); levels.len()];
    let members = member_data();
    let mut member_trainers: Vec<Trainer<f32>> = levels
        .iter()
        .map(|&l| {
            mtrnn::set_isa(Some(l));
            member_trainer(&members)
        })
        .collect();
    mtrnn::set_isa(None);
    let mut member = vec![Vec::new(); levels.len()];
    let (mut c1, mut cd) = (Vec::new(), Vec::new());
    // Interleave the variants so that machine noise hits them alike.
    let prev = std::env::var("RAYON_NUM_THREADS").ok();
    for _ in 0..rounds {
        peak.resample();
        for (all, t) in hand.iter_mut().zip(time_hand(data, levels, 0, 30)) {
            all.extend(t);
        }
        for (one, t) in hand1.iter_mut().zip(time_hand(data, levels, 1, 10)) {
            one.extend(t);
        }
        for (m, t) in member
            .iter_mut()
            .zip(time_turns(&mut member_trainers, &members, levels, 8))
        {
            m.extend(t);
        }
        std::env::set_var("RAYON_NUM_THREADS", "1");
        c1.extend(time_candle(data, 3));
        match &prev {
            Some(v) => std::env::set_var("RAYON_NUM_THREADS", v),
            None => std::env::remove_var("RAYON_NUM_THREADS"),
        }
        cd.extend(time_candle(data, 3));
    }
    Times {
        hand,
        hand1,
        c1,
        cd,
        member,
    }
}

fn main() {
    let data = data();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut peak = peak::Peak::measure();
    let flops = epoch_flops(
        &Mtrnn::<f32>::new(MtrnnConfig::default(), 1).unwrap(),
        &data,
    );
    let member_flops = epoch_flops(
        &Mtrnn::<f32>::new(MtrnnConfig::default(), 1).unwrap(),
        &member_data(),
    );
    let default = mtrnn::set_isa(None);
    // Every kernel set the CPU has, the default last.
    let mut levels: Vec<Isa> = Isa::available()
        .into_iter()
        .filter(|&l| l != default)
        .collect();
    levels.push(default);
    println!(
        "mtrnn train_epoch: 27/80/20, 12 x 608 steps, BPTT + Adam; {cores} cores; f32 kernel sets {}, default {default}; {:.3} GFLOP per epoch; member epoch (24 x 608 + 24 x 153 steps, batches of 6, noise, 1 thread) {:.3} GFLOP",
        levels.iter().map(|l| l.to_string()).collect::<Vec<_>>().join(", "),
        flops / 1e9,
        member_flops / 1e9
    );
    let Times {
        hand,
        hand1,
        c1,
        cd,
        member,
    } = measure(&data, &levels, &mut peak);
    peak.print_final();
    let (m1, md) = (median(c1), median(cd));
    println!("candle autograd, 1 thread       : median {m1:.1} ms");
    println!("candle autograd, default threads: median {md:.1} ms");
    let candle = m1.min(md);
    let rate = |ms: f64| peak::gflops(flops, ms / 1e3);
    let ((all, all_name), (one, one_name)) = (peak.for_threads(cores), peak.for_threads(1));
    // Each set against the default (the last), before the times are moved.
    let (base, base1) = (&hand[levels.len() - 1], &hand1[levels.len() - 1]);
    let overs: Vec<(f64, f64)> = hand
        .iter()
        .zip(&hand1)
        .map(|(h, h1)| (paired_ratio(h, base), paired_ratio(h1, base1)))
        .collect();
    let lines: Vec<String> = levels
        .iter()
        .zip(hand.into_iter().zip(hand1))
        .zip(overs.into_iter().zip(member))
        .map(|((level, (h, h1)), ((over, over1), mem))| {
            let (h, h1, mem) = (median(h), median(h1), median(mem));
            let mem_frac = peak::gflops(member_flops, mem / 1e3) / one;
            println!(
                "hand-written, {level:<8} all cores : median {h:.2} ms, {:.1} GFLOP/s = {:.3} of the {all_name} peak",
                rate(h),
                rate(h) / all
            );
            println!(
                "hand-written, {level:<8} 1 thread  : median {h1:.2} ms, {:.1} GFLOP/s = {:.3} of the {one_name} peak",
                rate(h1),
                rate(h1) / one
            );
            println!(
                "hand-written, {level:<8} / {default}: {over:.3} all cores, {over1:.3} 1 thread (median of the paired epochs)"
            );
            println!(
                "member epoch, {level:<8} 1 thread  : median {mem:.2} ms, {:.1} GFLOP/s = {mem_frac:.3} of the {one_name} peak",
                peak::gflops(member_flops, mem / 1e3)
            );
            format!(
                "hand_ms={h:.2} candle_ms={candle:.1} ratio={:.1} isa={level} peak_gflops={:.1} peak_frac={:.3} peak1_gflops={:.1} over_default={over:.3} over_default1={over1:.3} member_ms={mem:.2} member_peak1_frac={mem_frac:.3}{}",
                candle / h,
                all,
                rate(h) / all,
                one,
                peak.fp_ratio_field()
            )
        })
        .collect();
    println!(
        "peak_frac: the all-core epoch (hand_ms) against the {all_name} peak ({cores} cores); peak1_gflops: the 1-core peak"
    );
    for line in lines {
        println!("{line}");
    }
}
