//! Shared test fixtures: small configurations and deterministic data.

#![allow(dead_code)]

use mtrnn::{ChannelGroup, Connection, Float, GroupConfig, InitMode, MtrnnConfig, Sequence};

/// A small three-level network with two channel groups, per-sequence
/// initial states and learnable Cf(0) and Cs(0).
pub fn small_config(rows: usize) -> MtrnnConfig {
    MtrnnConfig::three_level(3, 5, 3, 1.0, 2.5, 6.0)
        .with_io_channels(vec![
            ChannelGroup::new("motor", 2),
            ChannelGroup::new("instr", 1),
        ])
        .with_init_mode(InitMode::PerSequence(rows))
        .with_learnable_init(&["Cf", "Cs"])
}

/// A four-group network with every block connected (IO->IO included).
pub fn dense_four_group(rows: usize) -> MtrnnConfig {
    let names = ["IO", "A", "B", "C"];
    let mut connections = Vec::new();
    for f in names {
        for t in names {
            connections.push(Connection::new(f, t));
        }
    }
    MtrnnConfig {
        groups: vec![
            GroupConfig::new("IO", 2, 1.5),
            GroupConfig::new("A", 3, 2.0),
            GroupConfig::new("B", 2, 4.0),
            GroupConfig::new("C", 2, 9.0),
        ],
        connections,
        learnable_init: vec!["A".into(), "C".into()],
        init_mode: InitMode::PerSequence(rows),
        io_channels: vec![ChannelGroup::new("io", 2)],
        weight_scale: 1.5,
    }
}

/// Deterministic pseudo-random numbers in [0, 1).
pub struct Lcg(pub u64);

impl Lcg {
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Smooth sequences in [0.1, 0.9] of the given lengths.
pub fn wave_data<T: Float>(width: usize, lens: &[usize], seed: u64) -> Vec<Sequence<T>> {
    let mut rng = Lcg(seed);
    lens.iter()
        .map(|&len| {
            let phase: Vec<f64> = (0..width).map(|_| rng.next() * 6.0).collect();
            let freq: Vec<f64> = (0..width).map(|_| 0.2 + rng.next() * 0.5).collect();
            let data = (0..len)
                .flat_map(|t| {
                    let phase = &phase;
                    let freq = &freq;
                    (0..width).map(move |c| {
                        T::from_f64(0.5 + 0.35 * (t as f64 * freq[c] + phase[c]).sin())
                    })
                })
                .collect();
            Sequence::new(data, width).unwrap()
        })
        .collect()
}

/// Gives a model random (non-zero) biases and initial states.
pub fn randomise<T: Float>(model: &mut mtrnn::Mtrnn<T>, seed: u64) {
    let mut rng = Lcg(seed);
    let n = model.neurons();
    let w = model.weights().to_vec();
    let bias: Vec<T> = (0..n).map(|_| T::from_f64(rng.next() - 0.5)).collect();
    let u0: Vec<T> = (0..model.initial_states().len())
        .map(|_| T::from_f64(2.0 * rng.next() - 1.0))
        .collect();
    *model = mtrnn::Mtrnn::from_parts(model.config().clone(), w, bias, u0).unwrap();
}
