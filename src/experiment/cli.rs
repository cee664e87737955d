//! The command line of `examples/fold_shirt.rs`.

use std::ffi::OsString;
use std::path::PathBuf;

use std::io::BufRead;

use anyhow::{bail, Context, Result};
use clap::error::ErrorKind;
use clap::Parser;
use foldsim::ShirtPosition;

use super::config::DEFAULT_MASK;
use super::{sweep, Budget, Experiment, ExperimentConfig, Layout, Report, RunOptions, TrialRobot};

/// `--robot`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RobotArg {
    /// The simulated cell in this process.
    Sim,
    /// A cell served over ROS 1.
    Ros,
}

/// `--arm-mask`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ArmMaskArg {
    /// The frames as the camera gives them.
    Off,
    /// The arms masked out; an episode's first frame fills what they cover
    /// with its median colour.
    On,
    /// The arms masked out; an episode starts from the scene without them
    /// (the default).
    Background,
}

/// Command-line options of the folding experiment.
#[derive(Parser, Debug)]
#[command(
    name = "fold_shirt",
    version,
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
    /// the flags below override it. Not with `--quick`.
    #[arg(long, conflicts_with = "quick")]
    pub config: Option<PathBuf>,
    /// Where the shirt lies: `default` (the paper's 6 x 2 cm spread) or
    /// `wide` (9 x 4 cm, where the camera must tell the position). Sets the
    /// training and test positions and the reach box; `--train-position`
    /// and `--test-position` override it.
    #[arg(long, value_enum)]
    pub layout: Option<Layout>,
    /// How many demonstrations the MTRNN learns from: `paper` (each
    /// training pattern once at each training position, 12 sequences) or
    /// `double` (each twice, the second with the shirt shifted by 3-4 mm)
    /// or `scattered` (each once at the four positions and once at each of
    /// 12 positions drawn over the rectangle they span, 48 sequences).
    /// Not with `--train-position`.
    #[arg(long, value_enum, conflicts_with = "train_positions")]
    pub budget: Option<Budget>,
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
    /// A second MTRNN round on the trained ensemble's own camera features,
    /// relabelled by the demonstrator (`mtrnn.aggregate`, DAgger-like), of
    /// this many epochs (the other settings of the round as a settings
    /// file gives them, else their defaults). 0: no second round.
    #[arg(long, value_name = "EPOCHS")]
    pub aggregate: Option<usize>,
    /// Most sequences per MTRNN optimizer step (mini-batch; 0: all of them,
    /// one step per epoch).
    #[arg(long)]
    pub mtrnn_batch: Option<usize>,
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
    /// Fresh starts of the CAE from another seed when a training run
    /// stalls (its held-out demonstrations' loss above `cae.stall_fraction`
    /// of their variance); 0 keeps the first run whatever it reaches.
    #[arg(long)]
    pub cae_restarts: Option<usize>,
    /// Trials run side by side (default: one per core). The results do
    /// not depend on it; the control-step times do: 1 gives the timing of a
    /// loop that has the machine to itself.
    #[arg(long)]
    pub trial_threads: Option<usize>,
    /// MTRNNs in the ensemble (1: a single MTRNN, as in the paper), trained
    /// from seeds 1000 apart and averaged in the trials.
    #[arg(long)]
    pub ensemble: Option<usize>,
    /// Share of the network's own prediction in the image channels in the
    /// trials (0: the camera alone; 1: blind).
    #[arg(long)]
    pub image_mix: Option<f32>,
    /// The same share during the instruction phases only (0: the camera
    /// alone while the next subtask is chosen); the image mix elsewhere.
    #[arg(long)]
    pub image_mix_instructed: Option<f32>,
    /// Learn and run the folds in the shirt's frame (`mtrnn.shirt_frame`):
    /// the network's joints are those of a shirt at the mean training
    /// position, moved by inverse kinematics to where the camera shows the
    /// shirt (needs the arm mask's `background`, the default).
    #[arg(long, conflicts_with = "no_shirt_frame")]
    pub shirt_frame: bool,
    /// The robot's own joints, as in the paper, also on the wide layout
    /// (which runs in the shirt's frame by default).
    #[arg(long)]
    pub no_shirt_frame: bool,
    /// Mask the robot's arms out of the camera frames or not (`off`): from
    /// the joint angles, the kinematic model and the head camera's
    /// calibration, every pixel an arm may cover shows what the camera
    /// last saw there (`controller::ArmMask`), in the demonstrations'
    /// frames and in the trials alike. `background` (the default): each
    /// episode's mask starts from a view of the scene without the arms
    /// (over ROS taken by moving the arms to the OffPose, out of the
    /// camera's view, and back; the simulator renders the same frame);
    /// `on`: from the first frame, covered pixels taking the median colour
    /// of the others.
    #[arg(long, value_enum)]
    pub arm_mask: Option<ArmMaskArg>,
    /// The arm mask's margin around the projected arm (px; default 1).
    #[arg(long, value_name = "PX")]
    pub arm_mask_margin: Option<f64>,
    /// Where the trials' robot and camera are: `sim` (the simulated cell in
    /// this process) or `ros` (a cell served over ROS 1 by
    /// `examples/sim_ros_node.rs`, driven through `nextage-ros` as the real
    /// Nextage would be; the master from `ROS_MASTER_URI`).
    #[arg(long, value_enum, default_value_t = RobotArg::Sim)]
    pub robot: RobotArg,
    /// With `--robot ros`: the `nextage-ros` settings (JSON); default: the
    /// `sim` preset, which is `sim_ros_node`'s default.
    #[arg(long)]
    pub ros_config: Option<PathBuf>,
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
    /// position). Only with `--interactive`.
    #[arg(long, value_parser = parse_position, requires = "interactive")]
    pub position: Option<ShirtPosition>,
    /// Most cycles of the interactive run (default 8). Only with
    /// `--interactive`.
    #[arg(long, requires = "interactive")]
    pub cycles: Option<usize>,
    /// Run a seed sweep instead of one run: every MTRNN seed with every CAE
    /// seed (default 5 x 2: the settings' MTRNN seed and the next 4, its CAE
    /// seed and the next), one run after another, each an ordinary run
    /// directory OUT/cae{C}/mtrnn{M}/, and OUT/sweep.json, sweep.md and
    /// sweep_successes.png. The other options give the settings every run
    /// starts from. The data are made once and each CAE once, and shared by
    /// hard links. A restarted sweep skips the runs already finished;
    /// --retrain redoes them all. Not with --interactive.
    #[arg(long, conflicts_with = "interactive")]
    pub sweep: bool,
    /// The sweep's MTRNN seeds, comma-separated (e.g. 7,8,9,10,11), in
    /// place of --mtrnn-seed and --sweep-mtrnn. Only with --sweep.
    #[arg(
        long,
        value_delimiter = ',',
        value_name = "SEEDS",
        requires = "sweep",
        conflicts_with_all = ["mtrnn_seed", "sweep_mtrnn"]
    )]
    pub sweep_mtrnn_seeds: Vec<u64>,
    /// How many MTRNN seeds the sweep runs: the MTRNN seed of the settings
    /// (--mtrnn-seed, else the config's, 7 by default) and the next N-1
    /// (default 5). Only with --sweep.
    #[arg(long, value_name = "N", requires = "sweep")]
    pub sweep_mtrnn: Option<usize>,
    /// The sweep's CAE seeds, comma-separated (e.g. 1,2), in place of
    /// --cae-seed and --sweep-cae. Only with --sweep.
    #[arg(
        long,
        value_delimiter = ',',
        value_name = "SEEDS",
        requires = "sweep",
        conflicts_with_all = ["cae_seed", "sweep_cae"]
    )]
    pub sweep_cae_seeds: Vec<u64>,
    /// How many CAE seeds the sweep runs: the CAE seed of the settings
    /// (--cae-seed, else the config's, 1 by default) and the next M-1
    /// (default 2). Only with --sweep.
    #[arg(long, value_name = "M", requires = "sweep")]
    pub sweep_cae: Option<usize>,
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
        let mut c = self.base_config()?;
        if let (Some(layout), false) = (self.layout, self.quick) {
            layout.apply(&mut c);
        }
        self.apply_budget(&mut c)?;
        self.apply_cell(&mut c)?;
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
            c.cae.restarts => self.cae_restarts,
            c.mtrnn.ensemble => self.ensemble,
            c.trials.mix_image => self.image_mix,
        }
        match self.aggregate {
            Some(0) => c.mtrnn.aggregate = None,
            Some(epochs) => {
                c.mtrnn
                    .aggregate
                    .get_or_insert_with(Default::default)
                    .epochs = epochs
            }
            None => {}
        }
        match self.arm_mask {
            Some(ArmMaskArg::Off) if self.arm_mask_margin.is_some() => {
                bail!("--arm-mask-margin needs the arm mask on")
            }
            Some(ArmMaskArg::Off) => c.data.arm_mask = None,
            Some(arg) => {
                let m = c.data.arm_mask.get_or_insert(DEFAULT_MASK);
                m.background = arg == ArmMaskArg::Background;
            }
            None => {}
        }
        if let Some(margin_px) = self.arm_mask_margin {
            // A margin alone turns a mask that a config left off on as the
            // default is.
            c.data.arm_mask.get_or_insert(DEFAULT_MASK).margin_px = margin_px;
        }
        c.trials.mix_image_instructed = self.image_mix_instructed.or(c.trials.mix_image_instructed);
        c.mtrnn.shirt_frame = (c.mtrnn.shirt_frame || self.shirt_frame) && !self.no_shirt_frame;
        if let Some(b) = self.mtrnn_batch {
            c.mtrnn.batch_size = (b > 0).then_some(b);
        }
        c.validate()?;
        if let Some(p) = &self.position {
            c.check_positions(&[("--position", p)])?;
        }
        Ok(c)
    }

    /// The settings the options start from: `--config`, the smoke
    /// configuration (`--quick`) or the defaults.
    fn base_config(&self) -> Result<ExperimentConfig> {
        Ok(match &self.config {
            Some(p) => serde_json::from_str(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| {
                format!(
                    "parsing the settings in {} (the form of a run directory's config.json)",
                    p.display()
                )
            })?,
            None if self.quick => {
                ExperimentConfig::quick_on(self.layout.unwrap_or(Layout::Default))
            }
            None => ExperimentConfig::default(),
        })
    }

    /// `--budget`: the data budget on the layout's positions (in the smoke
    /// configuration, on its first two only).
    fn apply_budget(&self, c: &mut ExperimentConfig) -> Result<()> {
        if let Some(budget) = self.budget {
            let Some(layout) = Layout::of(c) else {
                bail!("--budget needs a layout's positions, not positions of one's own");
            };
            let test = c.data.test_positions.clone();
            budget.apply(layout, c);
            if self.quick {
                // The smoke configuration's subset: its first two positions
                // (and their second demonstrations).
                let keep: Vec<String> = layout
                    .training_positions()
                    .into_iter()
                    .take(2)
                    .map(|p| p.label)
                    .collect();
                c.keep_training_positions(|p| {
                    keep.iter()
                        .any(|k| p.label == *k || p.label == format!("{k}b"))
                });
                c.data.test_positions = test;
            }
        }
        Ok(())
    }

    /// The positions, the shirt's size and the image size of the options.
    fn apply_cell(&self, c: &mut ExperimentConfig) -> Result<()> {
        if !self.train_positions.is_empty() {
            c.data.train_positions = self.train_positions.clone();
            c.trials.train_trial_positions = None;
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
        Ok(())
    }
}

/// Parses `args` (the first is the program name) and runs the experiment;
/// the report, or `None` after `--help`, `--version`, an interactive run
/// (which reads standard input) or a sweep (`--sweep`, see
/// [`super::sweep`]).
///
/// # Errors
/// Bad options (a [`clap::Error`] for those the parser rejects), and as
/// [`Experiment::run`].
pub fn main_with_args<I, T>(args: I) -> Result<Option<Report>>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    main_with_input(args, &mut std::io::stdin().lock())
}

/// [`main_with_args`] with the interactive mode reading `input`.
///
/// # Errors
/// As [`main_with_args`].
pub fn main_with_input<I, T>(args: I, input: &mut dyn BufRead) -> Result<Option<Report>>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let args = match Args::try_parse_from(args) {
        Ok(a) => a,
        Err(e) if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) => {
            // Written, not printed: a closed pipe (`--help | head`) is not
            // worth a panic.
            use std::io::Write as _;
            let _ = write!(std::io::stdout(), "{e}");
            return Ok(None);
        }
        Err(e) => return Err(e.into()),
    };
    let config = args.config()?;
    let options = RunOptions {
        out: args.out.clone(),
        retrain: args.retrain,
        progress: !args.quiet,
        figures: !args.no_figures,
        trial_threads: match args.trial_threads {
            Some(0) => bail!("--trial-threads must be at least 1"),
            Some(n) => n,
            None => RunOptions::default().trial_threads,
        },
        robot: match (args.robot, &args.ros_config) {
            (RobotArg::Sim, None) => TrialRobot::InProcess,
            (RobotArg::Sim, Some(_)) => bail!("--ros-config needs --robot ros"),
            (RobotArg::Ros, None) => TrialRobot::Ros(Box::new(nextage_ros::RosConfig::sim())),
            (RobotArg::Ros, Some(p)) => TrialRobot::Ros(Box::new(nextage_ros::RosConfig::load(p)?)),
        },
    };
    if matches!(options.robot, TrialRobot::Ros(_)) && args.sweep {
        bail!("--robot ros runs one experiment, not a sweep");
    }
    if args.sweep {
        let cae = sweep::seeds(
            ("--sweep-cae-seeds", "--sweep-cae"),
            config.cae.seed,
            &args.sweep_cae_seeds,
            args.sweep_cae,
            sweep::DEFAULT_CAE_SEEDS,
        )?;
        let mtrnn = sweep::seeds(
            ("--sweep-mtrnn-seeds", "--sweep-mtrnn"),
            config.mtrnn.seed,
            &args.sweep_mtrnn_seeds,
            args.sweep_mtrnn,
            sweep::DEFAULT_MTRNN_SEEDS,
        )?;
        let plan = sweep::SweepPlan::new(config, cae, mtrnn)?;
        sweep::run(&plan, &options)?;
        return Ok(None);
    }
    let experiment = Experiment::new(config, options);
    if args.interactive {
        interactive(&experiment, &args, input)?;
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

/// The program's exit status for `args`: 0 after a run, `--help` or
/// `--version`; 2 for options the parser rejects (with its message); 1 for
/// every other error, printed with its causes.
pub fn run_cli<I, T>(args: I) -> u8
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    match main_with_args(args) {
        Ok(_) => 0,
        Err(e) => match e.downcast_ref::<clap::Error>() {
            Some(c) => {
                let _ = c.print();
                2
            }
            None => {
                eprintln!("Error: {e:#}");
                1
            }
        },
    }
}

/// The interactive run: prompts on standard error, reads `input`.
fn interactive(experiment: &Experiment, args: &Args, input: &mut dyn BufRead) -> Result<()> {
    let cycles = args.cycles.unwrap_or(8);
    if cycles == 0 {
        println!("--cycles 0: nothing to run");
        return Ok(());
    }
    let prepared = experiment.prepare()?;
    let runner = experiment.runner(&prepared)?;
    let position = match &args.position {
        Some(p) => p.clone(),
        None => experiment.config().data.test_positions[0].clone(),
    };
    let vocabulary = sequencer::Vocabulary::right_left_up();
    eprintln!(
        "Interactive run at {} ({:.3}, {:.3}): at each instruction phase type R (Right), L (Left) or U (Up); q stops.",
        position.label, position.x, position.y
    );
    let run = runner.run_interactive(&position, cycles, |cycle, stage| loop {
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
        let mut bytes = Vec::new();
        if input.read_until(b'\n', &mut bytes)? == 0 {
            eprintln!();
            return Ok(None);
        }
        let Ok(line) = std::str::from_utf8(&bytes) else {
            eprintln!("that is not text (invalid UTF-8): type R, L, U or q");
            continue;
        };
        if line.trim().eq_ignore_ascii_case("q") {
            return Ok(None);
        }
        match vocabulary.parse(line.trim()) {
            Ok(i) => return Ok(Some(i)),
            Err(e) => eprintln!("{e}"),
        }
    })?;
    if run.cycles.is_empty() {
        println!("stopped before the first cycle: nothing run, nothing written");
        return Ok(());
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(args: &[&str]) -> Option<usize> {
        let args = std::iter::once("fold_shirt").chain(args.iter().copied());
        Args::try_parse_from(args)
            .unwrap()
            .config()
            .unwrap()
            .mtrnn
            .batch_size
    }

    #[test]
    fn the_mtrnn_batch_flag_sets_a_mini_batch_and_zero_means_full_batch() {
        let default = ExperimentConfig::default().mtrnn.batch_size;
        assert_eq!(batch(&[]), default);
        assert_eq!(batch(&["--mtrnn-batch", "12"]), Some(12));
        assert_eq!(batch(&["--mtrnn-batch", "0"]), None);
    }
}
