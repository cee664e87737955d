//! The benches' shared helpers: the median of timed runs and the numeric
//! `--name value` options.
//!
//! Included by a bench with
//! `#[path = "../../../benches-common/stats.rs"] mod stats;`.

// Each bench uses the part it needs.
#![allow(dead_code)]

/// The median (the mean of the middle two for an even count).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The value after `name` on the command line, `default` when it is absent
/// or not a number.
pub fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}
