//! The project's main job: a simulated Nextage folds a shirt in an order it
//! was never trained on (B-A-C-E), steered by instructions and camera
//! images.
//!
//! ```text
//! cargo run --release --example fold_shirt                 # the full experiment
//! cargo run --release --example fold_shirt -- --quick      # the CI smoke run
//! cargo run --release --example fold_shirt -- --help       # every option
//! ```
//!
//! Stages: demonstrations in the simulated cell (patterns 1-3 at four
//! positions), the CAE on the head camera's frames, the MTRNN (27/80/20,
//! tau 1/5/70) on joints, grippers, image features and instructions, then
//! closed-loop trials of pattern 4 at six positions (the two between
//! trained positions included), of the training patterns, and of grasp
//! slips with error recovery. Writes `report.json`, `report.md`, the
//! figures and a GIF to the run directory (`--out`, default
//! `runs/fold_shirt`); a rerun reuses the trained models unless
//! `--retrain`. See `docs/experiment.md`.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

extern "C" {
    /// mimalloc's option setter (linked in by the `mimalloc` crate).
    fn mi_option_set(option: i32, value: std::ffi::c_long);
}

/// `mi_option_purge_delay` in mimalloc v3's `mi_option_t`.
const MI_OPTION_PURGE_DELAY: i32 = 15;

fn main() -> std::process::ExitCode {
    // SAFETY: a plain option setter of the global allocator. Keeping freed
    // memory makes the CAE's training steps avoid fresh page faults.
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    motion_switching::experiment::cli::run_cli(std::env::args_os()).into()
}
