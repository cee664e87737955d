//! The command line of `examples/fold_shirt.rs`.

use std::ffi::OsString;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use foldsim::ShirtPosition;

use super::{Experiment, ExperimentConfig, Report, RunOptions};

/// Command-line options of the folding experiment.
#[derive(Parser, Debug)]
#[command(
    name = "fold_shirt",
    about = "The folding experiment end to end: demonstrations, CAE, MTRNN, closed-loop trials, report"
)]
pub struct Args {
    /// Run directory (datasets, weights, report, figures).
    #[arg(long, default_value = "runs/fold_shirt")]
    pub out: PathBuf,
    /// The smoke configuration (small images, few epochs and trials) for CI.
    #[arg(long)]
    pub quick: bool,
    /// Retrain every stage even if the run directory has it.
    #[arg(long)]
    pub retrain: bool,
    /// Settings as JSON (the form of `config.json` in a run directory);
    /// the flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// A training shirt position, `label:x,y` or `x,y` (m); repeatable.
    #[arg(long = "train-position", value_parser = parse_position)]
    pub train_positions: Vec<ShirtPosition>,
    /// A test shirt position, `label:x,y` or `x,y` (m); repeatable.
    #[arg(long = "test-position", value_parser = parse_position)]
    pub test_positions: Vec<ShirtPosition>,
    /// Scale the shirt's size (1: the default 0.16 x 0.15 m body).
    #[arg(long)]
    pub shirt_scale: Option<f64>,
    /// Camera image size in pixels (square, a multiple of 8).
    #[arg(long)]
    pub image_size: Option<u32>,
    /// Seed of the demonstrations.
    #[arg(long)]
    pub data_seed: Option<u64>,
    /// Seed of the CAE.
    #[arg(long)]
    pub cae_seed: Option<u64>,
    /// Seed of the MTRNN.
    #[arg(long)]
    pub mtrnn_seed: Option<u64>,
    /// Seed of the trials' jitter.
    #[arg(long)]
    pub trial_seed: Option<u64>,
    /// Test-pattern trials.
    #[arg(long)]
    pub trials: Option<usize>,
    /// Trials of each training pattern at each training position.
    #[arg(long)]
    pub train_trials: Option<usize>,
    /// Trials with an injected grasp slip (each also run without recovery).
    #[arg(long)]
    pub recovery_trials: Option<usize>,
    /// Fast-context neurons.
    #[arg(long)]
    pub cf: Option<usize>,
    /// Slow-context neurons.
    #[arg(long)]
    pub cs: Option<usize>,
    /// MTRNN training epochs.
    #[arg(long)]
    pub mtrnn_epochs: Option<usize>,
    /// CAE epochs (at most; early stopping may end sooner).
    #[arg(long)]
    pub cae_epochs: Option<usize>,
    /// CAE mini-batches per epoch.
    #[arg(long)]
    pub cae_steps: Option<usize>,
    /// Extra shirt positions demonstrated for the CAE alone (0: the
    /// paper's set-up, the CAE sees the MTRNN's training frames only).
    #[arg(long)]
    pub cae_positions: Option<usize>,
    /// Skip the figures and the GIF.
    #[arg(long)]
    pub no_figures: bool,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
    /// After training, let a person steer: at each instruction phase type
    /// R, L or U (or q to stop). Writes `interactive.gif`.
    #[arg(long)]
    pub interactive: bool,
    /// Shirt position of the interactive run (default: the first test
    /// position).
    #[arg(long, value_parser = parse_position)]
    pub position: Option<ShirtPosition>,
    /// Most cycles of the interactive run.
    #[arg(long, default_value_t = 8)]
    pub cycles: usize,
}

/// Parses `label:x,y` or `x,y` (metres).
///
/// # Errors
/// A message naming the text and what was expected.
pub fn parse_position(s: &str) -> std::result::Result<ShirtPosition, String> {
    let (label, xy) = match s.split_once(':') {
        Some((l, r)) => (l.trim().to_owned(), r),
        None => (String::new(), s),
    };
    let v: Vec<f64> = xy
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| format!("'{s}': {e} (expected label:x,y or x,y in metres)"))?;
    if v.len() != 2 || v.iter().any(|x| !x.is_finite()) {
        return Err(format!("'{s}': expected two finite numbers x,y (m)"));
    }
    let label = if label.is_empty() {
        format!("({:.3},{:.3})", v[0], v[1])
    } else {
        label
    };
    Ok(ShirtPosition::new(label, v[0], v[1]))
}

impl Args {
    /// The settings these options describe.
    ///
    /// # Errors
    /// When the config file cannot be read or a value is out of range.
    pub fn config(&self) -> Result<ExperimentConfig> {
        let mut c = match &self.config {
            Some(p) => serde_json::from_str(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("parsing the settings in {}", p.display()))?,
            None if self.quick => ExperimentConfig::quick(),
            None => ExperimentConfig::default(),
        };
        if !self.train_positions.is_empty() {
            c.data.train_positions = self.train_positions.clone();
        }
        if !self.test_positions.is_empty() {
            c.data.test_positions = self.test_positions.clone();
        }
        if let Some(s) = self.shirt_scale {
            if !(s.is_finite() && (0.5..=1.5).contains(&s)) {
                bail!("--shirt-scale {s} is outside 0.5..1.5");
            }
            let sh = &mut c.data.world.shirt;
            sh.body_width *= s;
            sh.body_length *= s;
            sh.sleeve_length *= s;
            sh.sleeve_width *= s;
            sh.neck_width *= s;
            sh.neck_depth *= s;
        }
        if let Some(s) = self.image_size {
            if s == 0 || s % 8 != 0 {
                bail!("--image-size {s} must be a positive multiple of 8");
            }
            c.data.world.camera.width = s;
            c.data.world.camera.height = s;
        }
        macro_rules! set {
            ($($field:expr => $value:expr),* $(,)?) => {
                $(if let Some(v) = $value { $field = v; })*
            };
        }
        set! {
            c.data.seed => self.data_seed,
            c.cae.seed => self.cae_seed,
            c.mtrnn.seed => self.mtrnn_seed,
            c.trials.seed => self.trial_seed,
            c.trials.test_trials => self.trials,
            c.trials.train_trials_per_sequence => self.train_trials,
            c.trials.recovery_trials => self.recovery_trials,
            c.mtrnn.cf => self.cf,
            c.mtrnn.cs => self.cs,
            c.mtrnn.epochs => self.mtrnn_epochs,
            c.cae.epochs => self.cae_epochs,
            c.cae.steps_per_epoch => self.cae_steps,
            c.cae.extra_positions => self.cae_positions,
        }
        if c.data.train_positions.is_empty() || c.data.test_positions.is_empty() {
            bail!("give at least one training and one test position");
        }
        if c.mtrnn.cf == 0 || c.mtrnn.cs == 0 {
            bail!("--cf and --cs must be at least 1");
        }
        c.data.world.validate()?;
        Ok(c)
    }
}

/// Parses `args` (the first is the program name) and runs the experiment;
/// the report, or `None` after an interactive run.
///
/// # Errors
/// Bad options, and as [`Experiment::run`].
pub fn main_with_args<I, T>(args: I) -> Result<Option<Report>>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let args = Args::try_parse_from(args)?;
    let config = args.config()?;
    let options = RunOptions {
        out: args.out.clone(),
        retrain: args.retrain,
        progress: !args.quiet,
        figures: !args.no_figures,
    };
    let experiment = Experiment::new(config, options);
    if args.interactive {
        interactive(&experiment, &args)?;
        return Ok(None);
    }
    let report = experiment.run()?;
    println!(
        "\n{} of {} test trials succeeded (paper: 24/24); MSE per joint per step {:.5} (paper 0.00331); tool-point error {:.2} cm (paper 1.63)",
        report.successes, report.trials, report.mse_per_joint_step, report.tip_error_cm
    );
    println!(
        "Cf by instruction {:.3}, Cs by subtask {:.3} (nearest-centroid accuracy); attractor radius {:.4}; control step p99 {:.2} ms; recovery {}/{} slipped trials; {:.0} s in all",
        report.cf_instruction_accuracy,
        report.cs_subtask_accuracy,
        report.attractor_radius,
        report.step_p99_ms,
        report.recovery.recovered,
        report.recovery.slipped,
        report.wall_s
    );
    println!("wrote {}", args.out.join("report.md").display());
    Ok(Some(report))
}

/// The interactive run: prompts on standard error, reads standard input.
fn interactive(experiment: &Experiment, args: &Args) -> Result<()> {
    use std::io::BufRead;
    let prepared = experiment.prepare()?;
    let runner = experiment.runner(&prepared)?;
    let position = match &args.position {
        Some(p) => p.clone(),
        None => experiment.config().data.test_positions[0].clone(),
    };
    let vocabulary = sequencer::Vocabulary::right_left_up();
    let stdin = std::io::stdin();
    let mut lines = stdin.lock().lines();
    eprintln!(
        "Interactive run at {} ({:.3}, {:.3}): at each instruction phase type R (Right), L (Left) or U (Up); q stops.",
        position.label, position.x, position.y
    );
    let run = runner.run_interactive(&position, args.cycles, |cycle, stage| loop {
        let seen = stage.map_or("unknown".to_string(), |s| {
            super::trial::STAGE_NAMES
                .get(s)
                .copied()
                .unwrap_or("?")
                .to_string()
        });
        eprint!(
            "cycle {}: the camera sees the shirt {seen}. Instruction? ",
            cycle + 1
        );
        let Some(line) = lines.next() else {
            return Ok(None);
        };
        let line = line?;
        if line.trim().eq_ignore_ascii_case("q") {
            return Ok(None);
        }
        match vocabulary.parse(&line) {
            Ok(i) => return Ok(Some(i)),
            Err(e) => eprintln!("{e}"),
        }
    })?;
    let out = &args.out;
    let (h, w) = {
        let c = &experiment.config().data.world.camera;
        (c.height, c.width)
    };
    super::report::gif_frames(
        &run.frames,
        &run.segments,
        w,
        h,
        &out.join("interactive.gif"),
    )?;
    for (c, i, s) in &run.cycles {
        println!(
            "cycle {}: {} (before it: {})",
            c + 1,
            i,
            s.and_then(|s| super::trial::STAGE_NAMES.get(s).copied())
                .unwrap_or("unknown")
        );
    }
    println!("wrote {}", out.join("interactive.gif").display());
    Ok(())
}
