//! One training epoch of the paper-sized MTRNN (27/80/20, tau 1/5/70,
//! 12 sequences x 608 steps, full BPTT and one Adam step), hand-written
//! trainer against the candle-autograd reference, in the same run.
//!
//! Last line: `hand_ms=<median> candle_ms=<median> ratio=<candle/hand>`.
//! candle is timed with 1 and with the default number of threads, and the
//! faster of the two is its headline figure.

#[path = "../tests/oracle/mod.rs"]
mod oracle;

use std::time::Instant;

use mtrnn::{MixSchedule, Mtrnn, MtrnnConfig, Optimizer, Sequence, TrainConfig, Trainer};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn data() -> Vec<Sequence<f32>> {
    (0..12)
        .map(|s| {
            let v: Vec<f32> = (0..608)
                .flat_map(|t| {
                    (0..27).map(move |c| {
                        let p = t as f32 * (0.01 + 0.002 * c as f32) + s as f32 * 0.7 + c as f32;
                        0.5 + 0.35 * p.sin()
                    })
                })
                .collect();
            Sequence::new(v, 27).unwrap()
        })
        .collect()
}

fn time_hand(data: &[Sequence<f32>], threads: usize, reps: usize) -> Vec<f64> {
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
    (0..reps)
        .map(|_| {
            let s = Instant::now();
            std::hint::black_box(t.train_epoch(data).unwrap());
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect()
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

fn main() {
    let data = data();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("mtrnn train_epoch: 27/80/20, 12 x 608 steps, BPTT + Adam; {cores} cores; f32 kernels: {:?}", mtrnn::kernel_kind());
    let rounds = 5;
    let (mut hand, mut hand1, mut c1, mut cd) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    // Interleave the variants so that machine noise hits them alike.
    let prev = std::env::var("RAYON_NUM_THREADS").ok();
    for _ in 0..rounds {
        hand.extend(time_hand(&data, 0, 30));
        hand1.extend(time_hand(&data, 1, 10));
        std::env::set_var("RAYON_NUM_THREADS", "1");
        c1.extend(time_candle(&data, 3));
        match &prev {
            Some(v) => std::env::set_var("RAYON_NUM_THREADS", v),
            None => std::env::remove_var("RAYON_NUM_THREADS"),
        }
        cd.extend(time_candle(&data, 3));
    }
    let (h, h1, m1, md) = (median(hand), median(hand1), median(c1), median(cd));
    println!("hand-written, all cores : median {h:.2} ms");
    println!("hand-written, 1 thread  : median {h1:.2} ms");
    println!("candle autograd, 1 thread       : median {m1:.1} ms");
    println!("candle autograd, default threads: median {md:.1} ms");
    let candle = m1.min(md);
    println!(
        "hand_ms={h:.2} candle_ms={candle:.1} ratio={:.1}",
        candle / h
    );
}
