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

pub mod cli;
pub mod config;
pub mod data;
pub mod models;
pub mod report;
pub mod trial;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use controller::monitor::StageMonitor;
use foldsim::record::mix_seed;
use foldsim::{ShirtPosition, SlipMode, Subtask};
use indicatif::{ProgressBar, ProgressStyle};
use mtrnn::Mtrnn;
use sequencer::{ChannelLayout, Dataset, Normaliser, Role, TaskSet};
use serde::Serialize;

pub use config::{CaeStage, DataConfig, ExperimentConfig, MtrnnStage, TrialConfig};
pub use report::Report;
use trial::{Models, SlipPlan, TrialRun, TrialRunner, TrialSpec};

use crate::plot::atomic_write;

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
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            out: PathBuf::from("runs/fold_shirt"),
            retrain: false,
            progress: true,
            figures: true,
        }
    }
}

/// The experiment.
pub struct Experiment {
    config: ExperimentConfig,
    options: RunOptions,
    tasks: TaskSet,
}

/// A cached stage's key: the settings it was made from.
fn stage_key<T: Serialize>(settings: &T) -> Result<String> {
    Ok(serde_json::to_string_pretty(settings)?)
}

fn cached(dir: &Path, name: &str, key: &str, files: &[&str]) -> bool {
    std::fs::read_to_string(dir.join(format!("{name}.key.json"))).is_ok_and(|k| k == key)
        && files.iter().all(|f| dir.join(f).is_file())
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
    /// The MTRNN.
    pub mtrnn: Mtrnn<f32>,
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

impl Experiment {
    /// An experiment with the given settings.
    pub fn new(config: ExperimentConfig, options: RunOptions) -> Self {
        Experiment {
            config,
            options,
            tasks: TaskSet::table_one(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &ExperimentConfig {
        &self.config
    }

    /// Runs the stages up to the trained models (data, CAE, features,
    /// normaliser, stage monitor, MTRNN), reusing cached ones.
    ///
    /// # Errors
    /// When a stage fails or a file cannot be written.
    pub fn prepare(&self) -> Result<Prepared> {
        let out = &self.options.out;
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let c = &self.config;
        atomic_write(
            &out.join("config.json"),
            serde_json::to_string_pretty(c)?.as_bytes(),
        )?;
        let mut times = StageTimes::default();
        let show = self.options.progress;

        // 1. Data.
        let key = stage_key(&c.data)?;
        let (mut train, mut test) = if !self.options.retrain
            && cached(
                out,
                "data",
                &key,
                &["train.safetensors", "test.safetensors"],
            ) {
            println!("data: reusing {}", out.join("train.safetensors").display());
            (
                Dataset::load(out.join("train.safetensors"))?,
                Dataset::load(out.join("test.safetensors"))?,
            )
        } else {
            let t = Instant::now();
            let n = (c.data.train_positions.len() * 3 + c.data.test_positions.len()) as u64;
            let b = bar(n, "demonstrations", show);
            let ds = data::generate(&c.data, &self.tasks, |_, _| b.inc(1))?;
            b.finish();
            if ds.judged.successful != ds.judged.total {
                anyhow::bail!(
                    "{} of {} demonstrated subtasks do not match the nominal fold",
                    ds.judged.total - ds.judged.successful,
                    ds.judged.total
                );
            }
            ds.train.save(out.join("train.safetensors"))?;
            ds.test.save(out.join("test.safetensors"))?;
            atomic_write(&out.join("data.key.json"), key.as_bytes())?;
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
            (ds.train, ds.test)
        };

        // 2. CAE.
        let key = stage_key(&(&c.data, &c.cae))?;
        let cae_path = out.join("cae.safetensors");
        let (cae, cae_outcome) = if !self.options.retrain
            && cached(out, "cae", &key, &["cae.safetensors", "cae_outcome.json"])
        {
            println!("cae: reusing {}", cae_path.display());
            let outcome: models::CaeOutcome =
                serde_json::from_str(&std::fs::read_to_string(out.join("cae_outcome.json"))?)?;
            (cae::Cae::load(&cae_path)?, outcome)
        } else {
            println!(
                "cae: training (up to {} epochs x {} batches of {})",
                c.cae.epochs, c.cae.steps_per_epoch, c.cae.batch_size
            );
            let t = Instant::now();
            let extra = if c.cae.extra_positions > 0 {
                let n = (c.cae.extra_positions * self.tasks.patterns_with_role(Role::Train).count())
                    as u64;
                let b = bar(n, "CAE-only demonstrations", show);
                let (ds, judged) = data::cae_demonstrations(
                    &c.data,
                    c.cae.extra_positions,
                    &self.tasks,
                    |_, _| b.inc(1),
                )?;
                b.finish();
                println!(
                    "cae: {} extra demonstrations at {} positions around the training ones, for the CAE alone, in {:.1} s ({} of {} subtasks judged successful)",
                    ds.len(),
                    c.cae.extra_positions,
                    t.elapsed().as_secs_f64(),
                    judged.successful,
                    judged.total
                );
                Some(ds)
            } else {
                None
            };
            let (cae, outcome) = models::train_cae(
                &c.cae,
                &train,
                extra.as_ref(),
                &test,
                Some(out.join("cae_loss.csv")),
                show,
            )?;
            drop(extra);
            // The stage's wall time: the CAE-only demonstrations and training.
            times.cae_s = t.elapsed().as_secs_f64();
            cae.save(&cae_path)?;
            atomic_write(
                &out.join("cae_outcome.json"),
                serde_json::to_string_pretty(&outcome)?.as_bytes(),
            )?;
            atomic_write(&out.join("cae.key.json"), key.as_bytes())?;
            println!(
                "cae: {} epochs in {:.1} s, best held-out loss {:.5}",
                outcome.epochs_run, outcome.seconds, outcome.best_val_loss
            );
            (cae, outcome)
        };

        // 3. Features, the 27-channel datasets, the normaliser, the monitor.
        let t = Instant::now();
        let dim = cae.config().features;
        let f_train = models::features(&cae, &train)?;
        let f_test = models::features(&cae, &test)?;
        times.features_s = t.elapsed().as_secs_f64();
        let recon_mse = {
            let img = test.images().context("test frames")?;
            let frames = cae::Frames::new(img.data(), img.height(), img.width(), 3)?;
            let idx: Vec<usize> = (0..frames.len()).step_by(8).collect();
            cae.reconstruction_mse(&frames, Some(&idx), 64)?
        };
        let at_train = stage_frames(&train)?;
        let at_test = stage_frames(&test)?;
        let (ff, fl) = pick_features(&f_train, dim, train.steps(), &at_train);
        let monitor = StageMonitor::fit(&ff, dim, &fl).map_err(|e| anyhow::anyhow!(e.0))?;
        let (ef, el) = pick_features(&f_test, dim, test.steps(), &at_test);
        let stages = trial::STAGE_NAMES.len();
        let mut stage_confusion = vec![vec![0usize; stages]; stages];
        let (mut start_ok, mut start_n) = (0usize, 0usize);
        for ((row, &l), at) in ef.chunks_exact(dim).zip(&el).zip(&at_test) {
            let seen = monitor.classify(row).map_err(|e| anyhow::anyhow!(e.0))?.0;
            stage_confusion[l.min(stages - 1)][seen.min(stages - 1)] += 1;
            if at.3 {
                start_ok += (seen == l) as usize;
                start_n += 1;
            }
        }
        let stage_accuracy = (0..stages).map(|k| stage_confusion[k][k]).sum::<usize>() as f64
            / el.len().max(1) as f64;
        let start_stage_accuracy = start_ok as f64 / start_n.max(1) as f64;
        atomic_write(
            &out.join("monitor.json"),
            serde_json::to_string_pretty(&monitor)?.as_bytes(),
        )?;
        println!(
            "cae: held-out reconstruction MSE {recon_mse:.5}; fold stage from features (nearest centroid) on held-out start-of-subtask frames {:.1}% ({start_n} frames), with the final frames {:.1}% ({} frames)",
            100.0 * start_stage_accuracy,
            100.0 * stage_accuracy,
            el.len()
        );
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
        models::add_features(&mut train, dim, &f_train)?;
        models::add_features(&mut test, dim, &f_test)?;
        let normaliser = models::fit_normaliser(&train)?;
        normaliser.save(out.join("normaliser.safetensors"))?;

        // 4. MTRNN.
        let key = stage_key(&(&c.data, &c.cae, &c.mtrnn))?;
        let mtrnn_path = out.join("mtrnn.safetensors");
        let (mtrnn, mtrnn_outcome) = if !self.options.retrain
            && cached(
                out,
                "mtrnn",
                &key,
                &["mtrnn.safetensors", "mtrnn_outcome.json"],
            ) {
            println!("mtrnn: reusing {}", mtrnn_path.display());
            let outcome: models::MtrnnOutcome =
                serde_json::from_str(&std::fs::read_to_string(out.join("mtrnn_outcome.json"))?)?;
            (Mtrnn::<f32>::load(&mtrnn_path)?, outcome)
        } else {
            let seqs = models::sequences(&train, &normaliser)?;
            println!(
                "mtrnn: training {}/{}/{} on {} sequences for {} epochs",
                train.width(),
                c.mtrnn.cf,
                c.mtrnn.cs,
                seqs.len(),
                c.mtrnn.epochs
            );
            let (m, outcome) = models::train_mtrnn(
                &c.mtrnn,
                train.layout(),
                &seqs,
                Some(out.join("mtrnn_loss.csv")),
                show,
            )?;
            m.save(&mtrnn_path)?;
            atomic_write(
                &out.join("mtrnn_outcome.json"),
                serde_json::to_string_pretty(&outcome)?.as_bytes(),
            )?;
            atomic_write(&out.join("mtrnn.key.json"), key.as_bytes())?;
            times.mtrnn_s = outcome.seconds;
            println!(
                "mtrnn: {} epochs in {:.1} s, final loss {:.2e}",
                outcome.epochs, outcome.seconds, outcome.final_loss
            );
            (m, outcome)
        };

        Ok(Prepared {
            train,
            test,
            cae,
            cae_outcome,
            mtrnn,
            mtrnn_outcome,
            normaliser,
            monitor,
            recon_mse,
            stage_accuracy,
            stage_frames: el.len(),
            start_stage_accuracy,
            start_stage_frames: start_n,
            stage_confusion,
            separation,
            times,
        })
    }

    /// The trial runner over prepared models.
    ///
    /// # Errors
    /// When the robot model cannot be loaded.
    pub fn runner<'a>(&'a self, p: &'a Prepared) -> Result<TrialRunner<'a>> {
        let c = &self.config;
        Ok(TrialRunner {
            models: Models {
                cae: &p.cae,
                mtrnn: &p.mtrnn,
                normaliser: &p.normaliser,
                monitor: Some(&p.monitor),
            },
            tasks: &self.tasks,
            world: &c.data.world,
            robot: nextage::Nextage::bundled()?,
            mix_motor: c.trials.mix_motor,
            mix_image: c.trials.mix_image,
            max_joint_step: c.trials.max_joint_step,
            max_repeats: 2,
        })
    }

    /// Runs every stage and writes the run directory.
    ///
    /// # Errors
    /// When a stage fails or a file cannot be written.
    pub fn run(&self) -> Result<Report> {
        let t_all = Instant::now();
        let out = &self.options.out;
        let c = &self.config;
        let p = self.prepare()?;
        let mut times = p.times.clone();
        // 5. Trials.
        let t = Instant::now();
        let runner = self.runner(&p)?;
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
        report.wall_s = t_all.elapsed().as_secs_f64();
        report::write(&report, &inputs, out)?;
        Ok(report)
    }

    /// Jittered copies of `p`: trial `i` shifted by up to `jitter` in x and y.
    fn jittered(&self, p: &ShirtPosition, i: usize, salt: u64) -> ShirtPosition {
        let j = self.config.trials.position_jitter;
        let h = mix_seed(mix_seed(self.config.trials.seed, salt), i as u64);
        let u = |k: u64| ((mix_seed(h, k) >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0;
        let mut q = p.clone();
        if i > 0 && j > 0.0 {
            q.x += j * u(1);
            q.y += j * u(2);
        }
        q.label = format!("{}#{}", p.label, i);
        q
    }

    fn trials(&self, runner: &TrialRunner<'_>) -> Result<Results> {
        let c = &self.config;
        let show = self.options.progress;
        let test_patterns: Vec<_> = self.tasks.patterns_with_role(Role::Test).collect();
        let train_patterns: Vec<_> = self.tasks.patterns_with_role(Role::Train).collect();
        let mut specs = Vec::new();
        // Test trials: spread over the test positions.
        let pos = &c.data.test_positions;
        for i in 0..c.trials.test_trials {
            let p = &pos[i % pos.len()];
            let pat = test_patterns[i % test_patterns.len()];
            specs.push((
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
            ));
        }
        for pat in &train_patterns {
            for p in &c.data.train_positions {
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
        // Recovery: a slip in one single-arm subtask of the test pattern,
        // with recovery and, as a baseline, without.
        if let Some(pat) = test_patterns.first() {
            let subtasks = data::subtasks_of(pat)?;
            let single: Vec<usize> = (0..subtasks.len())
                .filter(|&k| subtasks[k].arms().len() == 1)
                .collect();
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
        }
        if c.trials.blind_ablation {
            if let Some(pat) = test_patterns.first() {
                for p in pos {
                    specs.push((
                        4,
                        TrialSpec {
                            label: format!("blind {} at {}", pat.name, p.label),
                            pattern: pat.name.clone(),
                            subtasks: data::subtasks_of(pat)?,
                            position: self.jittered(p, 0, 4),
                            slip: None,
                            recover: false,
                            keep_frames: false,
                        },
                    ));
                }
            }
        }
        let blind_runner = TrialRunner {
            models: runner.models,
            tasks: runner.tasks,
            world: runner.world,
            robot: runner.robot.clone(),
            mix_image: 1.0,
            ..*runner
        };
        let b = bar(specs.len() as u64, "trials", show);
        let mut r = Results {
            test: Vec::new(),
            train: Vec::new(),
            recovery: Vec::new(),
            no_recovery: Vec::new(),
            blind: Vec::new(),
        };
        for (kind, spec) in specs {
            let run = if kind == 4 { &blind_runner } else { runner }
                .run(&spec)
                .with_context(|| format!("trial '{}'", spec.label))?;
            b.inc(1);
            let line = format!(
                "{:<48} {} (MSE {:.5}, tip {:.2} cm){}",
                spec.label,
                if run.success { "success" } else { "FAILED " },
                run.mse_per_joint_step,
                run.tip_error_cm,
                run.reason
                    .as_ref()
                    .map(|s| format!(" - {s}"))
                    .unwrap_or_default()
            );
            if show {
                b.println(line);
            } else {
                println!("{line}");
            }
            match kind {
                0 => r.test.push(run),
                1 => r.train.push(run),
                2 => r.recovery.push(run),
                3 => r.no_recovery.push(run),
                _ => r.blind.push(run),
            }
        }
        b.finish();
        Ok(r)
    }
}

/// The joint names of a 27-channel layout, for figures.
pub fn joint_names(layout: &ChannelLayout) -> Result<Vec<String>> {
    let r = layout.range(ChannelLayout::JOINTS)?;
    Ok(r.filter_map(|k| layout.label(k)).collect())
}
