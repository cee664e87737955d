//! The folding experiment end to end, as `examples/fold_shirt.rs` runs it:
//! demonstrations in the simulated cell, the CAE, the MTRNN, closed-loop
//! trials through the online controller, and the report.
//!
//! Each stage caches its result in the run directory together with the
//! settings it was made from; a rerun reuses a stage whose settings (and
//! those of every stage before it) are unchanged, unless told to retrain.
//!
//! ```no_run
//! use motion_switching::experiment::{Experiment, ExperimentConfig, RunOptions};
//! let options = RunOptions { out: "runs/quick".into(), ..RunOptions::default() };
//! let report = Experiment::new(ExperimentConfig::quick(), options).run()?;
//! println!("{} of {} test trials succeeded", report.successes, report.trials);
//! # Ok::<(), anyhow::Error>(())
//! ```

pub mod aggregate;
pub mod cli;
pub mod config;
pub mod data;
pub mod frame;
pub mod models;
pub mod report;
pub mod ros;
pub mod rundir;
pub mod sweep;
pub mod trial;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use controller::monitor::StageMonitor;
use foldsim::record::mix_seed;
use foldsim::{ShirtPosition, SlipMode, Subtask};
use indicatif::{ProgressBar, ProgressStyle};
use mtrnn::Mtrnn;
use sequencer::{ChannelLayout, Dataset, Normaliser, Pattern, Role, TaskSet};
use serde::Serialize;

pub use config::{
    AggregateConfig, Budget, CaeStage, DataConfig, ExperimentConfig, Layout, MtrnnStage, Relabel,
    TrialConfig,
};
pub use report::Report;
use rundir::{Reuse, RunDir};
use trial::{Models, SlipPlan, TrialRun, TrialRunner, TrialSpec};

/// How to run (not part of the results' settings).
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// The run directory.
    pub out: PathBuf,
    /// Retrain (and regenerate) every stage even if cached.
    pub retrain: bool,
    /// Show progress bars.
    pub progress: bool,
    /// Write figures and the GIF.
    pub figures: bool,
    /// Trials run side by side (default: one per core). Results do not
    /// depend on it; the control-step times do (with several, each frame
    /// is encoded on its trial's thread alone, and the trials share the
    /// memory bus).
    pub trial_threads: usize,
    /// Where the trials' robot and camera are.
    pub robot: TrialRobot,
}

/// Where the trials' robot and camera are.
#[derive(Clone, Debug, Default)]
pub enum TrialRobot {
    /// The simulated cell in this process.
    #[default]
    InProcess,
    /// A cell served over ROS 1 (`examples/sim_ros_node.rs`), driven
    /// through `nextage-ros` with these settings. The trials then run one
    /// at a time.
    Ros(Box<nextage_ros::RosConfig>),
}

impl TrialRobot {
    /// `in-process` or `ros`, as `report.json` names it.
    pub fn name(&self) -> &'static str {
        match self {
            TrialRobot::InProcess => "in-process",
            TrialRobot::Ros(_) => "ros",
        }
    }
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            out: PathBuf::from("runs/fold_shirt"),
            retrain: false,
            progress: true,
            figures: true,
            trial_threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            robot: TrialRobot::InProcess,
        }
    }
}

/// The experiment.
pub struct Experiment {
    config: ExperimentConfig,
    options: RunOptions,
    tasks: TaskSet,
    /// The shirt's frame, calibrated on first use ([`Experiment::shirt_frame`]).
    shirt_frame: std::sync::OnceLock<frame::ShirtFrameSetup>,
}

/// The files of the report stage, besides `config.json`.
pub const REPORT_FILES: [&str; 7] = [
    "report.json",
    "report.md",
    "trials.json",
    "fig4_joints.png",
    "fig5_cf_pca.png",
    "fig6_subtask_means.png",
    "test_trial.gif",
];

/// An error from a cached file, naming it and the way out.
fn cached_file(e: impl Into<anyhow::Error>, path: &Path) -> anyhow::Error {
    e.into().context(format!(
        "the cached {} cannot be used; rerun with --retrain to remake it",
        path.display()
    ))
}

/// Reads a cached JSON file.
fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| cached_file(e, path))?;
    serde_json::from_str(&text).map_err(|e| cached_file(e, path))
}

/// The fold-stage monitor and how well it reads the test frames.
struct StageCheck {
    monitor: StageMonitor,
    accuracy: f64,
    frames: usize,
    start_accuracy: f64,
    start_frames: usize,
    confusion: Vec<Vec<usize>>,
    separation: Vec<(String, f64)>,
}

fn bar(len: u64, what: &str, show: bool) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template("{msg:>14} [{bar:40}] {pos}/{len} {elapsed_precise}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    b.set_message(what.to_string());
    b
}

/// Frames with a known fold stage, for the stage monitor and the CAE's
/// quality check: every instruction-phase frame (the robot at home, the
/// cloth at rest: the start of a subtask), labelled by the stage reached
/// before it, and the last 5 frames of each sequence (the robot home again)
/// labelled by the final stage. Returns `(sequence, step, stage, start)`,
/// `start` true for the start-of-subtask frames.
pub fn stage_frames(dataset: &Dataset) -> Result<Vec<(usize, usize, usize, bool)>> {
    let mut out = Vec::new();
    for n in 0..dataset.len() {
        let meta = dataset.sequence_meta(n)?;
        let segments = meta.schedule.segments();
        let starts = meta.schedule.subtask_starts();
        let names: Vec<Subtask> = segments
            .iter()
            .map(|s| s.subtask.parse::<Subtask>())
            .collect::<std::result::Result<_, _>>()?;
        for (k, (seg, &s0)) in segments.iter().zip(starts).enumerate() {
            if let Some(stage) = trial::stage_after(&names[..k]) {
                for t in s0..s0 + seg.instruction_steps {
                    out.push((n, t, stage, true));
                }
            }
        }
        if let Some(stage) = trial::stage_after(&names) {
            for t in dataset.steps().saturating_sub(5)..dataset.steps() {
                out.push((n, t, stage, false));
            }
        }
    }
    Ok(out)
}

fn pick_features(
    features: &[f32],
    dim: usize,
    steps: usize,
    at: &[(usize, usize, usize, bool)],
) -> (Vec<f32>, Vec<usize>) {
    let mut f = Vec::with_capacity(at.len() * dim);
    let mut l = Vec::with_capacity(at.len());
    for &(n, t, s, _) in at {
        let i = n * steps + t;
        f.extend_from_slice(&features[i * dim..(i + 1) * dim]);
        l.push(s);
    }
    (f, l)
}

/// Timings of the stages (s).
#[derive(Clone, Debug, Default, Serialize)]
pub struct StageTimes {
    /// Data generation (0 when cached).
    pub data_s: f64,
    /// CAE training (0 when cached).
    pub cae_s: f64,
    /// Feature extraction.
    pub features_s: f64,
    /// MTRNN training (0 when cached).
    pub mtrnn_s: f64,
    /// Closed-loop trials.
    pub trials_s: f64,
    /// Report and figures.
    pub report_s: f64,
}

/// The trained models and what they were trained on.
pub struct Prepared {
    /// The 27-channel training set.
    pub train: Dataset,
    /// The 27-channel test references.
    pub test: Dataset,
    /// The CAE.
    pub cae: cae::Cae,
    /// What its training did.
    pub cae_outcome: models::CaeOutcome,
    /// The MTRNN (the first ensemble member).
    pub mtrnn: Mtrnn<f32>,
    /// The other ensemble members (none for a single MTRNN).
    pub mtrnn_members: Vec<Mtrnn<f32>>,
    /// What its training did.
    pub mtrnn_outcome: models::MtrnnOutcome,
    /// The normaliser of the 27-channel rows.
    pub normaliser: Normaliser,
    /// The fold-stage monitor.
    pub monitor: StageMonitor,
    /// Held-out reconstruction MSE of the CAE.
    pub recon_mse: f64,
    /// Fold stage from features on held-out instruction-phase frames.
    pub stage_accuracy: f64,
    /// How many frames that was measured on.
    pub stage_frames: usize,
    /// The same on the start-of-subtask frames alone.
    pub start_stage_accuracy: f64,
    /// How many.
    pub start_stage_frames: usize,
    /// `[true stage][seen stage]` counts of that measurement.
    pub stage_confusion: Vec<Vec<usize>>,
    /// The monitor's separation of each transition of the test pattern.
    pub separation: Vec<(String, f64)>,
    /// Stage times so far.
    pub times: StageTimes,
}

/// Everything the trials produced, for the report.
#[derive(Default)]
pub struct Results {
    /// Test-pattern trials.
    pub test: Vec<TrialRun>,
    /// Training-pattern trials.
    pub train: Vec<TrialRun>,
    /// Trials with an injected slip and recovery on.
    pub recovery: Vec<TrialRun>,
    /// The same slips without recovery (the baseline).
    pub no_recovery: Vec<TrialRun>,
    /// The test pattern with the camera's features cut off (image mix 1).
    pub blind: Vec<TrialRun>,
}

impl Results {
    /// Files a trial of kind `kind` ([`Experiment::trial_specs`]: 0 test,
    /// 1 training, 2 recovery, 3 no recovery, 4 blind).
    fn push(&mut self, kind: usize, run: TrialRun) {
        match kind {
            0 => self.test.push(run),
            1 => self.train.push(run),
            2 => self.recovery.push(run),
            3 => self.no_recovery.push(run),
            BLIND => self.blind.push(run),
            k => unreachable!("no trial kind {k}"),
        }
    }

    /// Every trial: test, training, recovery, no-recovery, blind.
    pub fn all(&self) -> impl Iterator<Item = &TrialRun> {
        self.test
            .iter()
            .chain(&self.train)
            .chain(&self.recovery)
            .chain(&self.no_recovery)
            .chain(&self.blind)
    }
}

/// Epochs an ensemble member trains per turn when the members take turns
/// on fewer cores ([`models::take_turns`]): long enough that moving a
/// member's state between cores costs nothing measurable, short enough
/// that the members end within a turn of each other.
const MEMBER_TURN_EPOCHS: usize = 10;

impl Experiment {
    /// An experiment with the given settings.
    pub fn new(config: ExperimentConfig, options: RunOptions) -> Self {
        Experiment {
            config,
            options,
            tasks: TaskSet::table_one(),
            shirt_frame: std::sync::OnceLock::new(),
        }
    }

    /// With [`MtrnnStage::shirt_frame`], the shirt's frame: the locator
    /// calibrated on the training positions and the reference place;
    /// `None` without it.
    ///
    /// # Errors
    /// When the calibration fails.
    pub fn shirt_frame(&self) -> Result<Option<&frame::ShirtFrameSetup>> {
        if !self.config.mtrnn.shirt_frame {
            return Ok(None);
        }
        if let Some(s) = self.shirt_frame.get() {
            return Ok(Some(s));
        }
        let d = &self.config.data;
        let setup = frame::ShirtFrameSetup::calibrate(&d.world, &d.train_positions)?;
        println!(
            "shirt frame: reference place ({:.4}, {:.4}) m; the locator's calibration error {:.2} mm RMS over the {} training positions",
            setup.reference[0],
            setup.reference[1],
            setup.locator.residual() * 1e3,
            d.train_positions.len()
        );
        Ok(Some(self.shirt_frame.get_or_init(|| setup)))
    }

    /// The settings.
    pub fn config(&self) -> &ExperimentConfig {
        &self.config
    }

    /// Runs the stages up to the trained models (data, CAE, features,
    /// normaliser, stage monitor, MTRNN), reusing cached ones whose key
    /// still describes their files (see [`rundir`]).
    ///
    /// # Errors
    /// When the settings are invalid, a stage fails, or a file cannot be
    /// written.
    pub fn prepare(&self) -> Result<Prepared> {
        self.config.validate()?;
        self.prepare_valid()
    }

    /// [`Experiment::prepare`] on settings already validated.
    fn prepare_valid(&self) -> Result<Prepared> {
        let rd = RunDir::create(&self.options.out)?;
        let mut times = StageTimes::default();
        let (mut train, mut test) = self.data_stage(&rd, &mut times)?;
        let (cae, cae_outcome) = self.cae_stage(&rd, &train, &mut times)?;
        let t = Instant::now();
        let dim = cae.config().features;
        let cae_file = rd.path("cae.safetensors");
        let f_train = models::features(&cae, &train).map_err(|e| cached_file(e, &cae_file))?;
        let f_test = models::features(&cae, &test).map_err(|e| cached_file(e, &cae_file))?;
        if let Some(i) = f_train.iter().chain(&f_test).position(|v| !v.is_finite()) {
            anyhow::bail!(
                "the CAE in {} gives a non-finite image feature (value {i}); rerun with --retrain, or with other CAE settings",
                cae_file.display()
            );
        }
        times.features_s = t.elapsed().as_secs_f64();
        let recon_mse = {
            let img = test.images().context("test frames")?;
            let frames = cae::Frames::new(img.data(), img.height(), img.width(), 3)?;
            let idx: Vec<usize> = (0..frames.len()).step_by(8).collect();
            cae.reconstruction_mse(&frames, Some(&idx), 64)?
        };
        let check = self.stage_check(&train, &test, &f_train, &f_test, dim)?;
        rd.write(
            "monitor.json",
            serde_json::to_string_pretty(&check.monitor)?.as_bytes(),
        )?;
        println!(
            "cae: held-out reconstruction MSE {recon_mse:.5}; fold stage from features (nearest centroid) on held-out start-of-subtask frames {:.1}% ({} frames), with the final frames {:.1}% ({} frames)",
            100.0 * check.start_accuracy,
            check.start_frames,
            100.0 * check.accuracy,
            check.frames
        );
        models::add_features(&mut train, dim, &f_train)?;
        models::add_features(&mut test, dim, &f_test)?;
        if let Some(s) = self.shirt_frame()? {
            frame::to_shirt_frame(&mut train, &s.robot, s.reference)?;
            frame::to_shirt_frame(&mut test, &s.robot, s.reference)?;
        }
        let normaliser = models::fit_normaliser(&train, self.config.mtrnn.image_logit)?;
        normaliser.save(rd.path("normaliser.safetensors"))?;
        rd.wrote("normaliser.safetensors");
        let (mut mtrnns, mtrnn_outcome) =
            self.mtrnn_stage(&rd, &train, &normaliser, &cae, &mut times)?;
        let mtrnn = mtrnns.remove(0);
        Ok(Prepared {
            train,
            test,
            cae,
            cae_outcome,
            mtrnn,
            mtrnn_members: mtrnns,
            mtrnn_outcome,
            normaliser,
            monitor: check.monitor,
            recon_mse,
            stage_accuracy: check.accuracy,
            stage_frames: check.frames,
            start_stage_accuracy: check.start_accuracy,
            start_stage_frames: check.start_frames,
            stage_confusion: check.confusion,
            separation: check.separation,
            times,
        })
    }

    /// Whether a cached stage is reused; prints why not.
    fn reusable<T: Serialize>(
        &self,
        rd: &RunDir,
        stage: &str,
        settings: &T,
        inputs: &[&str],
    ) -> Result<bool> {
        if self.options.retrain {
            return Ok(false);
        }
        Ok(match rd.check(stage, settings, inputs)? {
            Reuse::Valid => true,
            Reuse::Stale(why) => {
                if rd.key(stage).is_some() || !why.starts_with("no ") {
                    println!("{stage}: not reusing the cached stage: {why}");
                }
                false
            }
        })
    }

    /// Stage 1, the demonstrations: `train.safetensors` and
    /// `test.safetensors`.
    fn data_stage(&self, rd: &RunDir, times: &mut StageTimes) -> Result<(Dataset, Dataset)> {
        let c = &self.config;
        if self.reusable(rd, "data", &c.data, &[])? {
            println!("data: reusing {}", rd.path("train.safetensors").display());
            let load = |f: &str| Dataset::load(rd.path(f)).map_err(|e| cached_file(e, &rd.path(f)));
            return Ok((load("train.safetensors")?, load("test.safetensors")?));
        }
        rd.begin("data")?;
        let t = Instant::now();
        let n = (c.data.train_positions.len() * 3 + c.data.test_positions.len()) as u64;
        let b = bar(n, "demonstrations", self.options.progress);
        let ds = data::generate(&c.data, &self.tasks, |_, _| b.inc(1))?;
        b.finish();
        if ds.judged.successful != ds.judged.total {
            anyhow::bail!(
                "{} of {} demonstrated subtasks do not match the nominal fold",
                ds.judged.total - ds.judged.successful,
                ds.judged.total
            );
        }
        for (set, f) in [
            (&ds.train, "train.safetensors"),
            (&ds.test, "test.safetensors"),
        ] {
            set.save(rd.path(f))?;
            rd.wrote(f);
        }
        rd.finish(
            "data",
            &c.data,
            &[],
            &["train.safetensors", "test.safetensors"],
        )?;
        times.data_s = t.elapsed().as_secs_f64();
        println!(
            "data: {} training and {} test sequences of {} steps in {:.1} s ({} of {} demonstrated subtasks judged successful)",
            ds.train.len(),
            ds.test.len(),
            ds.train.steps(),
            times.data_s,
            ds.judged.successful,
            ds.judged.total
        );
        Ok((ds.train, ds.test))
    }

    /// Stage 2, the CAE: `cae.safetensors`, `cae_outcome.json` and
    /// `cae_loss.csv`.
    fn cae_stage(
        &self,
        rd: &RunDir,
        train: &Dataset,
        times: &mut StageTimes,
    ) -> Result<(cae::Cae, models::CaeOutcome)> {
        let c = &self.config;
        let files = ["cae.safetensors", "cae_outcome.json", "cae_loss.csv"];
        if self.reusable(rd, "cae", &c.cae, &["data"])? {
            println!("cae: reusing {}", rd.path(files[0]).display());
            let cae = cae::Cae::load(rd.path(files[0]))
                .map_err(|e| cached_file(e, &rd.path(files[0])))?;
            return Ok((cae, read_json(&rd.path(files[1]))?));
        }
        rd.begin("cae")?;
        println!(
            "cae: training (up to {} epochs x {} batches of {})",
            c.cae.epochs, c.cae.steps_per_epoch, c.cae.batch_size
        );
        let t = Instant::now();
        let extra = self.cae_extra_demonstrations(t)?;
        let b = bar(
            (c.data.train_positions.len() * 3) as u64,
            "CAE validation demonstrations",
            self.options.progress,
        );
        let (val, held_out) =
            data::cae_validation_demonstrations(&c.data, &self.tasks, |_, _| b.inc(1))?;
        b.finish();
        println!(
            "cae: {held_out} held-out demonstrations at the training positions, every {}th frame to validate on ({} frames)",
            data::VAL_STRIDE,
            val.count()
        );
        // A fresh log: the trainer rewrites it from its history each epoch.
        let log = rd.path(files[2]);
        rd.write(files[2], b"")?;
        let (cae, outcome) = models::train_cae(
            &c.cae,
            train,
            extra.as_ref(),
            &val,
            Some(log),
            self.options.progress,
        )?;
        drop((extra, val));
        // The stage's wall time: the CAE-only demonstrations and training.
        times.cae_s = t.elapsed().as_secs_f64();
        cae.save(rd.path(files[0]))?;
        rd.wrote(files[0]);
        rd.write(files[1], serde_json::to_string_pretty(&outcome)?.as_bytes())?;
        rd.finish("cae", &c.cae, &["data"], &files)?;
        println!(
            "cae: {} epochs in {:.1} s, best held-out loss {}{}",
            outcome.epochs_run,
            outcome.seconds,
            outcome
                .best_val_loss
                .map_or_else(|| "- (no epoch ran)".to_string(), |l| format!("{l:.5}")),
            match (outcome.runs.len(), outcome.seed, outcome.stalled) {
                (0 | 1, ..) | (_, None, _) => String::new(),
                (n, Some(seed), false) => format!(" (seed {seed}, after {} stalled)", n - 1),
                (n, Some(seed), true) => format!(" (seed {seed}; all {n} runs stalled)"),
            }
        );
        Ok((cae, outcome))
    }

    /// The training patterns at extra positions, for the CAE alone.
    fn cae_extra_demonstrations(&self, t: Instant) -> Result<Option<Dataset>> {
        let c = &self.config;
        if c.cae.extra_positions == 0 {
            return Ok(None);
        }
        let n = (c.cae.extra_positions * self.tasks.patterns_with_role(Role::Train).count()) as u64;
        let b = bar(n, "CAE-only demonstrations", self.options.progress);
        let (ds, judged) =
            data::cae_demonstrations(&c.data, c.cae.extra_positions, &self.tasks, |_, _| b.inc(1))?;
        b.finish();
        println!(
            "cae: {} extra demonstrations at {} positions around the training ones, for the CAE alone, in {:.1} s ({} of {} subtasks judged successful)",
            ds.len(),
            c.cae.extra_positions,
            t.elapsed().as_secs_f64(),
            judged.successful,
            judged.total
        );
        Ok(Some(ds))
    }

    /// Stage 4, the MTRNN: `mtrnn.safetensors`, `mtrnn_outcome.json` and
    /// `mtrnn_loss.csv`; for an ensemble also `mtrnn_m{k}.safetensors` and
    /// `mtrnn_m{k}_loss.csv` for members k = 1, 2, ... The MTRNNs come
    /// back member 0 first. With [`MtrnnStage::aggregate`], the members
    /// then train a second round ([`aggregate`]), logged to
    /// `mtrnn_aggregate_loss.csv` (`mtrnn_m{k}_aggregate_loss.csv`), the
    /// rollouts recorded in `aggregate.json`, and the weights are the
    /// second round's.
    fn mtrnn_stage(
        &self,
        rd: &RunDir,
        train: &Dataset,
        normaliser: &Normaliser,
        cae: &cae::Cae,
        times: &mut StageTimes,
    ) -> Result<(Vec<Mtrnn<f32>>, models::MtrnnOutcome)> {
        let c = &self.config;
        let members = c.mtrnn.ensemble;
        let weights: Vec<String> = (0..members).map(member_weights).collect();
        let logs: Vec<String> = (0..members).map(member_log).collect();
        let round_logs: Vec<String> = match c.mtrnn.aggregate {
            Some(_) => (0..members).map(aggregate::member_log).collect(),
            None => Vec::new(),
        };
        let outcome_file = "mtrnn_outcome.json";
        let mut files: Vec<&str> = vec![&weights[0], outcome_file, &logs[0]];
        for k in 1..members {
            files.extend([weights[k].as_str(), logs[k].as_str()]);
        }
        if !round_logs.is_empty() {
            files.extend(round_logs.iter().map(String::as_str));
            files.push(aggregate::ROLLOUTS_FILE);
        }
        if self.reusable(rd, "mtrnn", &c.mtrnn, &["cae"])? {
            println!("mtrnn: reusing {}", rd.path(&weights[0]).display());
            let models = weights
                .iter()
                .map(|w| Mtrnn::<f32>::load(rd.path(w)).map_err(|e| cached_file(e, &rd.path(w))))
                .collect::<Result<Vec<_>>>()?;
            return Ok((models, read_json(&rd.path(outcome_file))?));
        }
        rd.begin("mtrnn")?;
        let (mut trained, mut outcome) =
            self.train_members(rd, train, normaliser, &weights, &logs)?;
        if c.mtrnn.aggregate.is_some() {
            let inputs = aggregate::RoundInputs {
                rd,
                train,
                normaliser,
                cae,
                weights: &weights,
            };
            let (second, round) = self.aggregate_round(&inputs, trained)?;
            trained = second;
            outcome.seconds += round.seconds;
            outcome.aggregate = Some(round);
        }
        rd.write(
            outcome_file,
            serde_json::to_string_pretty(&outcome)?.as_bytes(),
        )?;
        rd.finish("mtrnn", &c.mtrnn, &["cae"], &files)?;
        times.mtrnn_s = outcome.seconds;
        println!(
            "mtrnn: {} epochs in {:.1} s, final loss {}",
            outcome.epochs,
            outcome.seconds,
            outcome
                .final_loss
                .map_or_else(|| "- (no epoch ran)".to_string(), |l| format!("{l:.2e}"))
        );
        Ok((trained, outcome))
    }

    /// Trains the MTRNN stage's members (on the training sequences and
    /// their suffixes, with the settings' step and channel weights), each
    /// logging to its `logs` entry, saves member `k` as `weights[k]`, and
    /// returns them with the stage's outcome (its time from the start of
    /// training to the last save).
    fn train_members(
        &self,
        rd: &RunDir,
        train: &Dataset,
        normaliser: &Normaliser,
        weights: &[String],
        logs: &[String],
    ) -> Result<(Vec<Mtrnn<f32>>, models::MtrnnOutcome)> {
        let c = &self.config;
        let members = c.mtrnn.ensemble;
        let (seqs, channel_weights) = self.member_data(train, normaliser)?;
        let started = Instant::now();
        let stages: Vec<MtrnnStage> = (0..members)
            .map(|k| MtrnnStage {
                seed: c.mtrnn.member_seed(k),
                ..c.mtrnn.clone()
            })
            .collect();
        let workers = member_workers(members);
        self.announce_members(train, seqs.len(), &stages, workers);
        // Fresh logs (an earlier run's rows never mix with this one's).
        for log in logs {
            rd.write(log, b"")?;
        }
        // One member: the trainer's own threads and progress bar. Several:
        // the members take turns on one thread per core, one thread each at
        // a time (the trainer's results do not depend on its thread count or
        // on which thread runs an epoch; whole members in parallel waste no
        // time on the per-step hand-offs between threads, and no more
        // members run at once than there are cores).
        let (threads, progress) = if members == 1 {
            (0, self.options.progress)
        } else {
            (1, false)
        };
        let trainers = stages
            .iter()
            .zip(logs)
            .map(|(stage, log)| {
                models::mtrnn_trainer(
                    stage,
                    train.layout(),
                    channel_weights.clone(),
                    Some(rd.path(log)),
                    progress,
                    threads,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let (trained, reports) = fit_and_save(rd, trainers, &seqs, weights)?;
        let outcomes: Vec<models::MtrnnOutcome> =
            reports.iter().map(models::mtrnn_outcome).collect();
        let outcome = models::MtrnnOutcome::of_members(&outcomes, started.elapsed().as_secs_f64());
        Ok((trained, outcome))
    }

    /// What the members train on: the training sequences and their
    /// suffixes, normalised, with the settings' step weights, and the
    /// channel weights (`None`: every channel alike).
    fn member_data(&self, train: &Dataset, normaliser: &Normaliser) -> Result<MemberData> {
        let m = &self.config.mtrnn;
        let contact = (m.contact_weight != 1.0).then_some((m.contact_weight, m.contact_window));
        let seqs = models::training_sequences_weighted(train, normaliser, &m.suffixes, contact)?;
        let k = m.kinematic_weight;
        let channel_weights = if k == 0.0 {
            None
        } else {
            models::kinematic_loss_weights(train, normaliser, &nextage::Nextage::bundled()?, k)?
        };
        Ok((seqs, channel_weights))
    }

    /// Says what the MTRNN stage trains: sizes, sequences, epochs and the
    /// members' seeds.
    fn announce_members(
        &self,
        train: &Dataset,
        sequences: usize,
        stages: &[MtrnnStage],
        workers: usize,
    ) {
        let c = &self.config.mtrnn;
        let members = stages.len();
        println!(
            "mtrnn: training {}/{}/{} on {} sequences for {} epochs{}",
            train.width(),
            c.cf,
            c.cs,
            sequences,
            c.epochs,
            if members > 1 {
                let seeds: Vec<String> = stages.iter().map(|s| s.seed.to_string()).collect();
                format!(
                    ", an ensemble of {members} (seeds {}) taking turns on {workers} threads",
                    seeds.join(", ")
                )
            } else {
                String::new()
            }
        );
    }

    /// Stage 3's check: the fold-stage monitor, fitted on the training
    /// frames' features and checked on the test frames'.
    fn stage_check(
        &self,
        train: &Dataset,
        test: &Dataset,
        f_train: &[f32],
        f_test: &[f32],
        dim: usize,
    ) -> Result<StageCheck> {
        let at_train = stage_frames(train)?;
        let at_test = stage_frames(test)?;
        let (ff, fl) = pick_features(f_train, dim, train.steps(), &at_train);
        let monitor = StageMonitor::fit(&ff, dim, &fl).map_err(|e| anyhow::anyhow!(e.0))?;
        let (ef, el) = pick_features(f_test, dim, test.steps(), &at_test);
        let stages = trial::STAGE_NAMES.len();
        let mut confusion = vec![vec![0usize; stages]; stages];
        let (mut start_ok, mut start_n) = (0usize, 0usize);
        for ((row, &l), at) in ef.chunks_exact(dim).zip(&el).zip(&at_test) {
            let seen = monitor.classify(row).map_err(|e| anyhow::anyhow!(e.0))?.0;
            confusion[l.min(stages - 1)][seen.min(stages - 1)] += 1;
            if at.3 {
                start_ok += (seen == l) as usize;
                start_n += 1;
            }
        }
        let accuracy =
            (0..stages).map(|k| confusion[k][k]).sum::<usize>() as f64 / el.len().max(1) as f64;
        let mut separation = Vec::new();
        if let Some(pat) = self.tasks.patterns_with_role(Role::Test).next() {
            let subtasks = data::subtasks_of(pat)?;
            for k in 0..subtasks.len() {
                if let (Some(a), Some(b)) = (
                    trial::stage_after(&subtasks[..k]),
                    trial::stage_after(&subtasks[..=k]),
                ) {
                    let x = monitor.separation(a, b).map_err(|e| anyhow::anyhow!(e.0))?;
                    separation.push((subtasks[k].name().to_string(), x as f64));
                }
            }
        }
        Ok(StageCheck {
            monitor,
            accuracy,
            frames: el.len(),
            start_accuracy: start_ok as f64 / start_n.max(1) as f64,
            start_frames: start_n,
            confusion,
            separation,
        })
    }

    /// The trial runner over prepared models.
    ///
    /// # Errors
    /// When the robot model cannot be loaded.
    pub fn runner<'a>(&'a self, p: &'a Prepared) -> Result<TrialRunner<'a>> {
        let c = &self.config;
        let models = Models {
            cae: &p.cae,
            mtrnn: &p.mtrnn,
            members: &p.mtrnn_members,
            normaliser: &p.normaliser,
            monitor: Some(&p.monitor),
        };
        let t = &c.trials;
        let mut runner = self.runner_of(models, t.mix_motor, t.mix_image, t.max_joint_step)?;
        runner.mix_image_instructed = t.mix_image_instructed;
        Ok(runner)
    }

    /// A trial runner of `models` in the settings' cell, with these mixes
    /// and joint step cap.
    ///
    /// # Errors
    /// When the robot model cannot be loaded.
    fn runner_of<'a>(
        &'a self,
        models: Models<'a>,
        mix_motor: f32,
        mix_image: f32,
        max_joint_step: f64,
    ) -> Result<TrialRunner<'a>> {
        let c = &self.config;
        Ok(TrialRunner {
            models,
            tasks: &self.tasks,
            world: &c.data.world,
            robot: nextage::Nextage::bundled()?,
            mix_motor,
            mix_image,
            mix_image_instructed: None,
            max_joint_step,
            max_repeats: 2,
            single_threaded: false,
            shirt_frame: self.shirt_frame()?,
            camera_cut: false,
            arm_mask: c
                .data
                .arm_mask
                .map(|m| {
                    let at = c
                        .data
                        .train_positions
                        .first()
                        .context("no training positions")?;
                    trial::ArmMaskSetup::for_world(&c.data.world, at, m)
                })
                .transpose()?,
        })
    }

    /// Runs every stage and writes the run directory.
    ///
    /// # Errors
    /// When a stage fails or a file cannot be written.
    pub fn run(&self) -> Result<Report> {
        let t_all = Instant::now();
        self.config.validate()?;
        let out = &self.options.out;
        let c = &self.config;
        // The report of an earlier run goes first, then `config.json`
        // describes this run: a kill leaves no report beside settings it
        // does not come from.
        let rd = RunDir::create(out)?;
        rd.discard("report", &REPORT_FILES)?;
        rd.write("config.json", serde_json::to_string_pretty(c)?.as_bytes())?;
        let p = self.prepare_valid()?;
        let mut times = p.times.clone();
        // 5. Trials.
        let t = Instant::now();
        let runner = self.runner(&p)?;
        rundir::fault_point("trials");
        let results = self.trials(&runner)?;
        times.trials_s = t.elapsed().as_secs_f64();

        // 6. Report.
        let t = Instant::now();
        let inputs = report::Inputs {
            config: c,
            results: &results,
            normaliser: &p.normaliser,
            test: &p.test,
            cae: &p.cae_outcome,
            mtrnn: &p.mtrnn_outcome,
            recon_mse: p.recon_mse,
            stage_accuracy: p.stage_accuracy,
            stage_frames: p.stage_frames,
            stage_confusion: &p.stage_confusion,
            start_stage_accuracy: p.start_stage_accuracy,
            start_stage_frames: p.start_stage_frames,
            separation: &p.separation,
        };
        let mut report = report::build(&inputs)?;
        if self.options.figures {
            report::figures(&inputs, out)?;
        }
        times.report_s = t.elapsed().as_secs_f64();
        report.stage_times = times;
        report.robot = self.options.robot.name().into();
        report.wall_s = t_all.elapsed().as_secs_f64();
        report::write(&report, &inputs, out)?;
        let written: Vec<&str> = std::iter::once("config.json")
            .chain(REPORT_FILES)
            .filter(|f| rd.path(f).is_file())
            .collect();
        rd.finish("report", c, &["mtrnn"], &written)?;
        Ok(report)
    }

    /// Jittered copies of `p`: trial `i` shifted by up to `jitter` in x and y.
    fn jittered(&self, p: &ShirtPosition, i: usize, salt: u64) -> ShirtPosition {
        let j = self.config.trials.position_jitter;
        let mut q = p.clone();
        if i > 0 && j > 0.0 {
            let [dx, dy] = shirt_shift(j, self.config.trials.seed, salt, i);
            q.x += dx;
            q.y += dy;
        }
        q.label = format!("{}#{}", p.label, i);
        q
    }

    /// Every trial of the run, with its kind: 0 test, 1 training pattern,
    /// 2 recovery, 3 the same slip without recovery, 4 blind.
    fn trial_specs(&self) -> Result<Vec<(usize, TrialSpec)>> {
        let test_patterns: Vec<_> = self.tasks.patterns_with_role(Role::Test).collect();
        let mut specs = self.test_specs(&test_patterns)?;
        specs.extend(self.train_specs()?);
        if let Some(pat) = test_patterns.first() {
            specs.extend(self.recovery_specs(pat)?);
        }
        if self.config.trials.blind_ablation {
            // The same trials as the test pattern's (same positions, same
            // shirt shifts, same count), with the camera cut off.
            let blind: Vec<_> = specs
                .iter()
                .filter(|(kind, _)| *kind == 0)
                .map(|(_, spec)| TrialSpec {
                    label: spec.label.replacen("test", "blind", 1),
                    keep_frames: false,
                    ..spec.clone()
                })
                .collect();
            specs.extend(blind.into_iter().map(|spec| (BLIND, spec)));
        }
        Ok(specs)
    }

    /// The test trials, spread over the test positions and patterns (kind 0).
    fn test_specs(&self, test_patterns: &[&Pattern]) -> Result<Vec<(usize, TrialSpec)>> {
        let c = &self.config;
        let pos = &c.data.test_positions;
        (0..c.trials.test_trials)
            .map(|i| {
                let p = &pos[i % pos.len()];
                let pat = test_patterns[i % test_patterns.len()];
                Ok((
                    0,
                    TrialSpec {
                        label: format!("test {} at {}", pat.name, p.label),
                        pattern: pat.name.clone(),
                        subtasks: data::subtasks_of(pat)?,
                        position: self.jittered(p, i / pos.len(), 1),
                        slip: None,
                        recover: false,
                        keep_frames: i == 1 % c.trials.test_trials.max(1) && self.options.figures,
                    },
                ))
            })
            .collect()
    }

    /// The training patterns' trials at the training positions tried
    /// (kind 1).
    fn train_specs(&self) -> Result<Vec<(usize, TrialSpec)>> {
        let c = &self.config;
        let tried = |p: &&ShirtPosition| {
            c.trials
                .train_trial_positions
                .as_ref()
                .is_none_or(|l| l.contains(&p.label))
        };
        let mut specs = Vec::new();
        for pat in self.tasks.patterns_with_role(Role::Train) {
            for p in c.data.train_positions.iter().filter(tried) {
                for i in 0..c.trials.train_trials_per_sequence {
                    specs.push((
                        1,
                        TrialSpec {
                            label: format!("train {} at {}", pat.name, p.label),
                            pattern: pat.name.clone(),
                            subtasks: data::subtasks_of(pat)?,
                            position: self.jittered(p, i, 2),
                            slip: None,
                            recover: false,
                            keep_frames: false,
                        },
                    ));
                }
            }
        }
        Ok(specs)
    }

    /// A slip in one single-arm subtask of the test pattern `pat`, with
    /// recovery (kind 2) and, as a baseline, without (kind 3).
    fn recovery_specs(&self, pat: &Pattern) -> Result<Vec<(usize, TrialSpec)>> {
        let c = &self.config;
        let pos = &c.data.test_positions;
        let subtasks = data::subtasks_of(pat)?;
        let single: Vec<usize> = (0..subtasks.len())
            .filter(|&k| subtasks[k].arms().len() == 1)
            .collect();
        let mut specs = Vec::new();
        for i in 0..c.trials.recovery_trials {
            let p = &pos[i % pos.len()];
            let k = single[i % single.len()];
            for (kind, recover) in [(2, true), (3, false)] {
                specs.push((
                    kind,
                    TrialSpec {
                        label: format!(
                            "slip in {} ({}) at {}{}",
                            subtasks[k],
                            pat.name,
                            p.label,
                            if recover { ", recovering" } else { "" }
                        ),
                        pattern: pat.name.clone(),
                        subtasks: subtasks.clone(),
                        position: self.jittered(p, i / pos.len() + 1, 3),
                        slip: Some(SlipPlan {
                            subtask: k,
                            mode: SlipMode::HoldNothing,
                        }),
                        recover,
                        keep_frames: false,
                    },
                ));
            }
        }
        Ok(specs)
    }

    /// Runs every trial, [`RunOptions::trial_threads`] side by side (each
    /// trial is independent and deterministic, so the results do not depend
    /// on the thread count or the order they finish in).
    fn trials(&self, runner: &TrialRunner<'_>) -> Result<Results> {
        if let TrialRobot::Ros(config) = &self.options.robot {
            return self.trials_over_ros(runner, config);
        }
        let specs = self.trial_specs()?;
        let runs = self.run_specs(runner, &specs, "trials")?;
        let mut r = Results::default();
        for ((kind, _), run) in specs.iter().zip(runs) {
            r.push(*kind, run);
        }
        Ok(r)
    }

    /// Runs `specs` (with their kinds: [`BLIND`] cuts the camera off),
    /// [`RunOptions::trial_threads`] side by side; the runs in the specs'
    /// order.
    fn run_specs(
        &self,
        runner: &TrialRunner<'_>,
        specs: &[(usize, TrialSpec)],
        what: &str,
    ) -> Result<Vec<TrialRun>> {
        let show = self.options.progress;
        let threads = self.options.trial_threads.clamp(1, specs.len().max(1));
        let runner = TrialRunner {
            single_threaded: threads > 1,
            robot: runner.robot.clone(),
            ..*runner
        };
        let blind_runner = runner.blind();
        let b = bar(specs.len() as u64, what, show);
        let next = std::sync::atomic::AtomicUsize::new(0);
        let done: std::sync::Mutex<Vec<Option<Result<TrialRun>>>> =
            std::sync::Mutex::new((0..specs.len()).map(|_| None).collect());
        std::thread::scope(|scope| {
            for _ in 0..threads {
                scope.spawn(|| loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some((kind, spec)) = specs.get(i) else {
                        break;
                    };
                    let run = if *kind == BLIND {
                        &blind_runner
                    } else {
                        &runner
                    }
                    .run(spec)
                    .with_context(|| format!("trial '{}'", spec.label));
                    if let Ok(run) = &run {
                        log_trial(&b, show, spec, run);
                    }
                    let failed = run.is_err();
                    done.lock()
                        .expect("no trial thread panics holding the lock")[i] = Some(run);
                    if failed {
                        // Stop handing out trials; the first error is returned.
                        next.store(specs.len(), std::sync::atomic::Ordering::Relaxed);
                    }
                });
            }
        });
        let done = done
            .into_inner()
            .expect("no trial thread panics holding the lock");
        // In order: every trial handed out before a failing one has
        // finished, so the first error comes before any trial not run.
        let runs = specs
            .iter()
            .zip(done)
            .map(|((_, spec), run)| {
                run.ok_or_else(|| anyhow::anyhow!("trial '{}' was not run", spec.label))?
            })
            .collect::<Result<Vec<_>>>()?;
        b.finish();
        Ok(runs)
    }
}

impl Experiment {
    /// Every trial, one at a time, in the cell `sim_ros_node` serves,
    /// through `nextage-ros`.
    fn trials_over_ros(
        &self,
        runner: &TrialRunner<'_>,
        config: &nextage_ros::RosConfig,
    ) -> Result<Results> {
        let specs = self.trial_specs()?;
        let bridge = ros::connect(config, &self.config.data.world)?;
        let blind_runner = runner.blind();
        let show = self.options.progress;
        let b = bar(specs.len() as u64, "trials (ROS)", show);
        let mut r = Results::default();
        for (kind, spec) in &specs {
            let cell = ros::RosCell::reset(&bridge, &self.config.data.world, &spec.position)?;
            let run = if *kind == BLIND {
                &blind_runner
            } else {
                runner
            }
            .run_on(spec, &cell)
            .with_context(|| format!("trial '{}' over ROS", spec.label))?;
            log_trial(&b, show, spec, &run);
            r.push(*kind, run);
        }
        b.finish();
        Ok(r)
    }
}

/// The kind ([`Experiment::trial_specs`]) of the blind trials.
const BLIND: usize = 4;

/// Writes a trial's line above the progress bar (or to stdout without one)
/// and counts it.
fn log_trial(b: &indicatif::ProgressBar, show: bool, spec: &TrialSpec, run: &TrialRun) {
    let line = trial_line(spec, run);
    if show {
        b.println(line);
    } else {
        println!("{line}");
    }
    b.inc(1);
}

/// A trial's line in the log.
fn trial_line(spec: &TrialSpec, run: &TrialRun) -> String {
    format!(
        "{:<48} {} (MSE {:.5}, tip {:.2} cm){}",
        spec.label,
        if run.success { "success" } else { "FAILED " },
        run.mse_per_joint_step,
        run.tip_error_cm,
        run.reason
            .as_ref()
            .map(|s| format!(" - {s}"))
            .unwrap_or_default()
    )
}

/// What the MTRNN stage's members train on: the sequences (with their
/// suffixes) and the channel loss weights (`None`: all alike).
type MemberData = (Vec<mtrnn::Sequence<f32>>, Option<Vec<f64>>);

/// A shift of the shirt by up to `bound` (m) in x and in y, each uniform
/// in `[-bound, bound]`, drawn from `seed`, `salt` and `i` alone: the
/// trials' jitter ([`TrialConfig::position_jitter`]) and the second
/// round's shifted rollouts ([`AggregateConfig::shift`]).
pub(crate) fn shirt_shift(bound: f64, seed: u64, salt: u64, i: usize) -> [f64; 2] {
    let h = mix_seed(mix_seed(seed, salt), i as u64);
    let u = |k: u64| ((mix_seed(h, k) >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0;
    [bound * u(1), bound * u(2)]
}

/// How many ensemble members train at once: one per core, and no more than
/// there are members.
fn member_workers(members: usize) -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(members)
}

/// Fits `trainers` on `seqs`, taking turns of [`MEMBER_TURN_EPOCHS`] on
/// [`member_workers`] threads, then saves trainer `k`'s model as
/// `weights[k]` in `rd`; returns the models and their reports. Both MTRNN
/// rounds end here.
///
/// # Errors
/// When training fails or a weights file cannot be written.
fn fit_and_save(
    rd: &RunDir,
    mut trainers: Vec<mtrnn::Trainer<f32>>,
    seqs: &[mtrnn::Sequence<f32>],
    weights: &[String],
) -> Result<(Vec<Mtrnn<f32>>, Vec<mtrnn::TrainReport>)> {
    let workers = member_workers(trainers.len());
    let reports = models::fit_in_turns(&mut trainers, seqs, workers, MEMBER_TURN_EPOCHS)?;
    let mut trained = Vec::with_capacity(trainers.len());
    for (t, w) in trainers.into_iter().zip(weights) {
        let model = t.into_model();
        model.save(rd.path(w))?;
        rd.wrote(w);
        trained.push(model);
    }
    Ok((trained, reports))
}

/// The weights file of MTRNN ensemble member `k` (member 0: the single
/// MTRNN's `mtrnn.safetensors`).
pub fn member_weights(k: usize) -> String {
    if k == 0 {
        "mtrnn.safetensors".into()
    } else {
        format!("mtrnn_m{k}.safetensors")
    }
}

/// The loss log of ensemble member `k` (member 0: `mtrnn_loss.csv`).
pub fn member_log(k: usize) -> String {
    if k == 0 {
        "mtrnn_loss.csv".into()
    } else {
        format!("mtrnn_m{k}_loss.csv")
    }
}

/// The joint names of a 27-channel layout, for figures.
pub fn joint_names(layout: &ChannelLayout) -> Result<Vec<String>> {
    let r = layout.range(ChannelLayout::JOINTS)?;
    Ok(r.filter_map(|k| layout.label(k)).collect())
}
