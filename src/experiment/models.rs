//! The learning stages: the CAE on the camera frames, then the MTRNN on
//! joints, grippers, image features and instructions.

use anyhow::{Context, Result};
use cae::{Cae, CaeConfig, Frames, Split};
use mtrnn::{ChannelGroup, MixSchedule, Mtrnn, MtrnnConfig, Optimizer, Sequence, Trainer};
use sequencer::{ChannelLayout, Dataset, Normaliser, NormaliserConfig};

use super::config::{CaeStage, MtrnnStage};

/// What the CAE stage did.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct CaeOutcome {
    /// Frames trained on (the MTRNN's training frames and any CAE-only
    /// ones).
    #[serde(default)]
    pub train_frames: usize,
    /// Epochs run (by the training run kept).
    pub epochs_run: usize,
    /// Whether early stopping ended it.
    pub stopped_early: bool,
    /// Best validation loss (MSE on the held-out demonstrations' frames at
    /// the training positions) of the run kept; `None` when no epoch ran.
    #[serde(default)]
    pub best_val_loss: Option<f64>,
    /// Training wall time (s), of every run together.
    pub seconds: f64,
    /// The seed of the run kept ([`CaeStage::attempt_seed`]).
    #[serde(default)]
    pub seed: Option<u64>,
    /// The held-out frames' loss about their own mean frame, the yardstick
    /// of a stall ([`cae::Frames::mean_frame_mse`]).
    #[serde(default)]
    pub val_baseline: Option<f64>,
    /// Every training run, in order: one when the first did not stall,
    /// each fresh start after it (the kept one is that of [`CaeOutcome::seed`]).
    #[serde(default)]
    pub runs: Vec<CaeRun>,
    /// True when every run stalled (the kept one has the lowest held-out
    /// loss of them).
    #[serde(default)]
    pub stalled: bool,
}

/// One training run of the CAE stage.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CaeRun {
    /// Its seed.
    pub seed: u64,
    /// Epochs run.
    pub epochs_run: usize,
    /// Whether early stopping ended it.
    pub stopped_early: bool,
    /// Best held-out loss (`None` when no epoch ran).
    pub best_val_loss: Option<f64>,
    /// That loss over [`CaeOutcome::val_baseline`]: the share of the
    /// held-out frames' variance left unexplained.
    pub unexplained: Option<f64>,
    /// Wall time (s).
    pub seconds: f64,
}

impl CaeRun {
    /// Whether the run stalled: it left more than `fraction` of the
    /// held-out variance unexplained (a run without an epoch cannot tell).
    pub fn stalled(&self, fraction: f64) -> bool {
        self.unexplained.is_some_and(|u| u > fraction)
    }
}

/// Trains the CAE on the training frames (and those of `extra`, the
/// CAE-only demonstrations, if any), validating (early stopping, best
/// epoch kept) on the frames `vi`, from held-out demonstrations of the
/// training patterns at the training positions
/// ([`super::data::cae_validation_demonstrations`]): nothing is chosen on
/// the test pattern or the test positions. A run that stalls is started
/// afresh from the next seed, up to [`CaeStage::restarts`] times
/// ([`CaeStage::stall_fraction`]); the loss log `log_csv` is the kept
/// run's.
///
/// # Errors
/// When the datasets have no frames, their frame sizes differ, or training
/// fails.
pub fn train_cae(
    stage: &CaeStage,
    train: &Dataset,
    extra: Option<&Dataset>,
    vi: &sequencer::Frames,
    log_csv: Option<std::path::PathBuf>,
    progress: bool,
) -> Result<(Cae, CaeOutcome)> {
    let ti = train.images().context("the training set has no frames")?;
    let (h, w) = (ti.height(), ti.width());
    if (vi.height(), vi.width()) != (h, w) {
        anyhow::bail!(
            "the CAE's validation frames are {}x{}, the training frames {h}x{w}",
            vi.height(),
            vi.width()
        );
    }
    // The three sets' frames as one view, not copied into one buffer (the
    // fresh pages of a GB-sized copy cost seconds on a VM): the training
    // frames, then the CAE-only ones, then the held-out ones.
    let mut parts = vec![ti.data()];
    if let Some(extra) = extra {
        let xi = extra
            .images()
            .context("the CAE's extra set has no frames")?;
        if (xi.height(), xi.width()) != (h, w) {
            anyhow::bail!(
                "the CAE's extra frames are {}x{}, the training frames {h}x{w}",
                xi.height(),
                xi.width()
            );
        }
        parts.push(xi.data());
    }
    let n_train = parts.iter().map(|p| p.len()).sum::<usize>() / ti.frame_len();
    parts.push(vi.data());
    let val: Vec<usize> = (n_train..n_train + vi.count()).collect();
    let frames = Frames::from_parts(&parts, h, w, 3)?;
    let split = Split::new((0..n_train).collect(), val);
    let baseline = (!split.val().is_empty())
        .then(|| frames.mean_frame_mse(Some(split.val())))
        .transpose()?
        .filter(|b| *b > 0.0);
    let t = std::time::Instant::now();
    let (cae, runs, keep, stalled) = fit_until_trained(
        stage,
        &frames,
        &split,
        baseline,
        log_csv.as_deref(),
        progress,
    )?;
    let run = &runs[keep];
    Ok((
        cae,
        CaeOutcome {
            train_frames: n_train,
            epochs_run: run.epochs_run,
            stopped_early: run.stopped_early,
            best_val_loss: run.best_val_loss,
            seconds: t.elapsed().as_secs_f64(),
            seed: Some(run.seed),
            val_baseline: baseline,
            stalled,
            runs,
        },
    ))
}

/// Trains the CAE from [`CaeStage::attempt_seed`] 0, 1, ... until a run
/// does not stall against `baseline` or the restarts are spent. Returns
/// the model kept, every run, the kept run's index (the first that did not
/// stall, or the lowest held-out loss when all did) and whether all
/// stalled; `log` ends as the kept run's loss log.
fn fit_until_trained(
    stage: &CaeStage,
    frames: &Frames<'_>,
    split: &Split,
    baseline: Option<f64>,
    log: Option<&std::path::Path>,
    progress: bool,
) -> Result<(Cae, Vec<CaeRun>, usize, bool)> {
    let mut runs: Vec<(Cae, CaeRun)> = Vec::new();
    for k in 0..=stage.restarts {
        let seed = stage.attempt_seed(k);
        let (cae, run) = train_cae_once(
            stage,
            seed,
            frames,
            split,
            log.map(|p| run_log(p, k)),
            progress,
        )?;
        let run = CaeRun {
            unexplained: run.best_val_loss.zip(baseline).map(|(l, b)| l / b),
            ..run
        };
        let stalled = run.stalled(stage.stall_fraction);
        if stalled && k < stage.restarts {
            println!(
                "cae: seed {seed} stalled (best held-out loss {:.5}, {:.0}% of the held-out frames' variance left, more than {:.0}%): starting afresh from seed {}",
                run.best_val_loss.unwrap_or(f64::NAN),
                100.0 * run.unexplained.unwrap_or(f64::NAN),
                100.0 * stage.stall_fraction,
                stage.attempt_seed(k + 1)
            );
        }
        runs.push((cae, run));
        if !stalled {
            break;
        }
    }
    let stalled = runs.iter().all(|(_, r)| r.stalled(stage.stall_fraction));
    let keep = if stalled {
        let loss = |r: &CaeRun| r.best_val_loss.unwrap_or(f64::INFINITY);
        (0..runs.len())
            .min_by(|&a, &b| loss(&runs[a].1).total_cmp(&loss(&runs[b].1)))
            .unwrap_or(0)
    } else {
        runs.len() - 1
    };
    if let Some(p) = log {
        keep_run_log(p, keep)?;
    }
    let all: Vec<CaeRun> = runs.iter().map(|r| r.1.clone()).collect();
    let (cae, run) = runs.swap_remove(keep);
    if stalled && stage.restarts > 0 {
        eprintln!(
            "cae: warning: all {} runs stalled; keeping seed {}, best held-out loss {:.5}",
            all.len(),
            run.seed,
            run.best_val_loss.unwrap_or(f64::NAN)
        );
    }
    Ok((cae, all, keep, stalled))
}

/// One training run of the CAE from `seed`, logging to `log`.
fn train_cae_once(
    stage: &CaeStage,
    seed: u64,
    frames: &Frames<'_>,
    split: &Split,
    log: Option<std::path::PathBuf>,
    progress: bool,
) -> Result<(Cae, CaeRun)> {
    let config = CaeConfig {
        height: frames.height(),
        width: frames.width(),
        batch_norm: stage.batch_norm,
        features: stage.features,
        ..CaeConfig::default()
    };
    let cae = Cae::new(config, seed)?;
    let tc = cae::TrainConfig {
        epochs: stage.epochs,
        batch_size: stage.batch_size,
        adam: cae::AdamConfig {
            lr: stage.lr,
            ..Default::default()
        },
        patience: Some(stage.patience),
        seed,
        progress,
        log_csv: log,
        steps_per_epoch: Some(stage.steps_per_epoch),
        ..cae::TrainConfig::default()
    };
    let mut trainer = cae::Trainer::new(&cae, tc)?;
    let t = std::time::Instant::now();
    let report = trainer.fit(&cae, frames, split)?;
    let run = CaeRun {
        seed,
        epochs_run: report.epochs_run,
        stopped_early: report.stopped_early,
        best_val_loss: Some(report.best_loss).filter(|l| l.is_finite()),
        unexplained: None,
        seconds: t.elapsed().as_secs_f64(),
    };
    Ok((cae, run))
}

/// The loss log of training run `k`: `log` itself for the first, a
/// sibling `{stem}.run{k}.csv` for each restart until [`keep_run_log`]
/// settles which one stays.
fn run_log(log: &std::path::Path, k: usize) -> std::path::PathBuf {
    if k == 0 {
        return log.to_path_buf();
    }
    log.with_file_name(format!("{}{k}.csv", run_log_prefix(log)))
}

/// The file-name prefix of the restarts' logs beside `log`: `{stem}.run`.
fn run_log_prefix(log: &std::path::Path) -> String {
    let stem = log.file_stem().and_then(|s| s.to_str());
    format!("{}.run", stem.unwrap_or("cae_loss"))
}

/// Leaves the kept run's log at `log` (renamed over it, atomically) and
/// removes every other run's log, also those a killed run left.
fn keep_run_log(log: &std::path::Path, keep: usize) -> Result<()> {
    if keep > 0 {
        let from = run_log(log, keep);
        std::fs::rename(&from, log)
            .with_context(|| format!("moving {} to {}", from.display(), log.display()))?;
    }
    let prefix = run_log_prefix(log);
    let dir = log.parent().filter(|d| !d.as_os_str().is_empty());
    let dir = dir.unwrap_or(std::path::Path::new("."));
    for entry in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let path = entry?.path();
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default();
        let is_run_log = name
            .strip_prefix(prefix.as_str())
            .and_then(|rest| rest.strip_suffix(".csv"))
            .is_some_and(|k| !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit()));
        if is_run_log {
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    Ok(())
}

/// The CAE's features of every frame of `dataset`, `[N, T, features]`.
///
/// # Errors
/// When the dataset has no frames or they do not fit the CAE.
pub fn features(cae: &Cae, dataset: &Dataset) -> Result<Vec<f32>> {
    let img = dataset.images().context("the dataset has no frames")?;
    let frames = Frames::new(img.data(), img.height(), img.width(), 3)?;
    Ok(cae.features(&frames, 64)?)
}

/// Adds the image features as group `image` after the grippers, making the
/// paper's 27-channel layout.
///
/// # Errors
/// When the values do not fit the dataset.
pub fn add_features(dataset: &mut Dataset, dim: usize, values: &[f32]) -> Result<()> {
    let at = dataset
        .layout()
        .group_names()
        .iter()
        .position(|g| g == ChannelLayout::INSTRUCTION)
        .context("the dataset has no instruction group")?;
    dataset.insert_group(
        at,
        sequencer::ChannelGroup::labelled(ChannelLayout::IMAGE, (0..dim).map(|i| format!("f{i}"))),
        values,
    )?;
    Ok(())
}

/// The normaliser of the MTRNN's inputs: joints and image features fitted
/// to the training data, grippers and instructions fixed to `[0, 1]`; the
/// image features through their logit first when `image_logit`
/// ([`crate::experiment::MtrnnStage::image_logit`]).
///
/// # Errors
/// As [`Dataset::fit_normaliser`].
pub fn fit_normaliser(train: &Dataset, image_logit: bool) -> Result<Normaliser> {
    let mut config = NormaliserConfig::default()
        .with_fixed(ChannelLayout::GRIPPERS, 0.0, 1.0)
        .with_fixed(ChannelLayout::INSTRUCTION, 0.0, 1.0);
    if image_logit {
        config = config.with_logit(ChannelLayout::IMAGE);
    }
    Ok(train.fit_normaliser(&config)?)
}

/// The normalised sequences of `dataset`, one per demonstration.
///
/// # Errors
/// When the normaliser does not fit the dataset.
pub fn sequences(dataset: &Dataset, normaliser: &Normaliser) -> Result<Vec<Sequence<f32>>> {
    let values = dataset.normalised(normaliser)?;
    let per = dataset.steps() * dataset.width();
    values
        .chunks_exact(per)
        .map(|c| Ok(Sequence::new(c.to_vec(), dataset.width())?))
        .collect()
}

/// The training sequences and, after them, for each subtask index `k` of
/// `from` (0 = the first subtask), every sequence's suffix that starts at
/// the instruction phase of its `k`-th subtask. Each suffix is a stretch of
/// a training demonstration, so no new data comes in; the network learns
/// to start that subtask from its initial state, where no history tells it
/// which subtask comes next and only the instruction and the camera do.
///
/// # Errors
/// When `k` is not a subtask of some sequence, or as [`sequences`].
pub fn training_sequences(
    dataset: &Dataset,
    normaliser: &Normaliser,
    from: &[usize],
) -> Result<Vec<Sequence<f32>>> {
    training_sequences_weighted(dataset, normaliser, from, None)
}

/// [`training_sequences`] with, when `contact` is `Some((weight, window))`,
/// every step within `window` steps of a change in a recorded gripper value
/// weighing `weight` in the loss (the others 1), in the whole sequences and
/// their suffixes alike.
///
/// # Errors
/// As [`training_sequences`], or when the dataset has no gripper channels.
pub fn training_sequences_weighted(
    dataset: &Dataset,
    normaliser: &Normaliser,
    from: &[usize],
    contact: Option<(f64, usize)>,
) -> Result<Vec<Sequence<f32>>> {
    with_suffixes(dataset, sequences(dataset, normaliser)?, from, contact)
}

/// [`training_sequences_weighted`] of `full`, normalised sequences laid out
/// like `dataset`'s, sequence `n` on the schedule of `dataset`'s `n`-th
/// (the recorded ones, or [`MtrnnStage::aggregate`]'s relabelled copies of
/// them).
///
/// # Errors
/// As [`training_sequences_weighted`], or when `full` and `dataset` hold
/// different numbers of sequences.
pub fn with_suffixes(
    dataset: &Dataset,
    mut full: Vec<Sequence<f32>>,
    from: &[usize],
    contact: Option<(f64, usize)>,
) -> Result<Vec<Sequence<f32>>> {
    anyhow::ensure!(
        full.len() == dataset.len(),
        "{} sequences on the schedules of a dataset of {}",
        full.len(),
        dataset.len()
    );
    if let Some((weight, window)) = contact {
        let grippers = dataset.layout().range(ChannelLayout::GRIPPERS)?;
        full = full
            .into_iter()
            .map(|seq| {
                let weights = contact_weights(&seq, grippers.clone(), weight as f32, window);
                seq.with_step_weights(weights)
            })
            .collect::<mtrnn::Result<_>>()?;
    }
    let mut out = full.clone();
    for &k in from {
        for (n, seq) in full.iter().enumerate() {
            let starts = dataset.sequence_meta(n)?.schedule.subtask_starts();
            let Some(&s0) = starts.get(k) else {
                anyhow::bail!(
                    "mtrnn.suffixes: sequence {n} has {} subtasks, no subtask {k}",
                    starts.len()
                );
            };
            out.push(seq.suffix(s0));
        }
    }
    Ok(out)
}

/// Step weights of `seq`: `weight` within `window` steps of a step whose
/// channels `grippers` differ from the step before, 1 elsewhere.
fn contact_weights(
    seq: &Sequence<f32>,
    grippers: std::ops::Range<usize>,
    weight: f32,
    window: usize,
) -> Vec<f32> {
    let n = seq.len();
    let mut w = vec![1.0f32; n];
    for t in 1..n {
        let (a, b) = (
            &seq.row(t - 1)[grippers.clone()],
            &seq.row(t)[grippers.clone()],
        );
        if a.iter().zip(b).any(|(x, y)| x != y) {
            for v in &mut w[t.saturating_sub(window)..(t + window + 1).min(n)] {
                *v = weight;
            }
        }
    }
    w
}

/// The MTRNN's configuration for a dataset layout: IO = the layout's width
/// with its groups as channel groups, `Cf` and `Cs` from the stage.
pub fn mtrnn_config(stage: &MtrnnStage, layout: &ChannelLayout) -> MtrnnConfig {
    let mut config = MtrnnConfig::three_level(
        layout.width(),
        stage.cf,
        stage.cs,
        stage.tau[0],
        stage.tau[1],
        stage.tau[2],
    )
    .with_io_channels(
        layout
            .groups()
            .iter()
            .map(|g| ChannelGroup::new(g.name.clone(), g.width))
            .collect(),
    );
    if stage.io_to_io {
        config.connections.push(mtrnn::Connection::new("IO", "IO"));
    }
    config
}

/// The IO channels' loss weights of [`MtrnnStage::kinematic_weight`] `k`:
/// each joint channel weighs `(1 - k) + k * r`, where `r` is its mean
/// squared tool-point displacement (m², both arms' tool points, from
/// [`nextage::Nextage::arm_jacobian`] with the chest at 0) per unit of its normalised
/// value, over every step of `train`, scaled to a mean of 1 over the joint
/// channels; every other channel weighs 1 (its group weight applies as
/// before). `None` when `k` is 0. A joint whose whole range moves the hand
/// by centimetres weighs more than one whose range is a wrist roll of a
/// few degrees, though the normaliser gives both the same span. Sums run
/// in one fixed order, so the weights are the same on every machine.
///
/// # Errors
/// When `train` lacks the joint group, its joints are not 12 (the two arms
/// in dataset order), or the forward kinematics fail on a recorded pose.
pub fn kinematic_loss_weights(
    train: &Dataset,
    normaliser: &Normaliser,
    robot: &nextage::Nextage,
    k: f64,
) -> Result<Option<Vec<f64>>> {
    use nextage::{Arm, ARM_DOF};
    if k == 0.0 {
        return Ok(None);
    }
    let joints = train.layout().range(ChannelLayout::JOINTS)?;
    anyhow::ensure!(
        joints.len() == 2 * ARM_DOF,
        "kinematic loss weights need {} joint channels, not {}",
        2 * ARM_DOF,
        joints.len()
    );
    let [t0, t1] = normaliser.target();
    let span = |c: usize| f64::from(normaliser.max()[c] - normaliser.min()[c]) / f64::from(t1 - t0);
    let width = train.width();
    let mut reach = vec![0.0f64; joints.len()];
    let mut rows = 0usize;
    for s in 0..train.len() {
        for row in train.sequence(s)?.chunks_exact(width) {
            for arm in Arm::BOTH {
                let off = arm.index() * ARM_DOF;
                let mut q = [0.0f64; ARM_DOF];
                for (q, &v) in q.iter_mut().zip(&row[joints.start + off..]) {
                    *q = f64::from(v);
                }
                // The tool frame's geometric Jacobian: rows 0-2 are the
                // tool point's velocity per unit of each joint.
                let jac = robot.arm_jacobian(arm, &q, 0.0)?;
                for (j, col) in jac.column_iter().enumerate() {
                    let moved = col.fixed_rows::<3>(0).norm_squared();
                    reach[off + j] += moved * span(joints.start + off + j).powi(2);
                }
            }
            rows += 1;
        }
    }
    let mean = reach.iter().sum::<f64>() / reach.len() as f64;
    anyhow::ensure!(
        rows > 0 && mean.is_finite() && mean > 0.0,
        "kinematic loss weights: the training joints do not move the tool points"
    );
    let mut w = vec![1.0f64; train.width()];
    for (c, r) in joints.zip(&reach) {
        w[c] = (1.0 - k) + k * r / mean;
    }
    Ok(Some(w))
}

/// What the MTRNN stage did.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct MtrnnOutcome {
    /// Epochs run.
    pub epochs: usize,
    /// Final training loss; `None` when no epoch ran.
    #[serde(default)]
    pub final_loss: Option<f64>,
    /// Training wall time (s), all members.
    pub seconds: f64,
    /// Final training loss of each ensemble member (empty for a single
    /// MTRNN, whose loss is `final_loss`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub member_final_losses: Vec<Option<f64>>,
    /// The second round's, with [`MtrnnStage::aggregate`] (`seconds`
    /// then includes it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aggregate: Option<super::aggregate::AggregateOutcome>,
}

impl MtrnnOutcome {
    /// The outcome of an ensemble from its members' (one member: that
    /// member's). The loss is the members' mean; `seconds` is the wall time
    /// of the whole stage (the members may have run side by side).
    pub fn of_members(members: &[MtrnnOutcome], seconds: f64) -> MtrnnOutcome {
        if let [one] = members {
            return one.clone();
        }
        let losses: Vec<Option<f64>> = members.iter().map(|m| m.final_loss).collect();
        let final_loss = losses
            .iter()
            .copied()
            .collect::<Option<Vec<f64>>>()
            .filter(|l| !l.is_empty())
            .map(|l| l.iter().sum::<f64>() / l.len() as f64);
        MtrnnOutcome {
            epochs: members.first().map_or(0, |m| m.epochs),
            final_loss,
            seconds,
            member_final_losses: losses,
            aggregate: None,
        }
    }
}

/// The trainer of one MTRNN on the normalised training sequences
/// ([`Trainer::fit`] it, or take its epochs in turns with
/// [`Trainer::begin_fit`] and [`take_turns`]). The instruction channels are
/// inputs only (loss weight 0): predicting when instructions come would make
/// the network keep time instead of resting in the instruction phase's point
/// attractor.
///
/// `channel_loss_weights` multiply the group weights channel by channel
/// ([`kinematic_loss_weights`]; `None`: all 1). `threads` is the trainer's
/// worker count (0: one per core); the result does not depend on it.
///
/// # Errors
/// When the configuration is invalid.
pub fn mtrnn_trainer(
    stage: &MtrnnStage,
    layout: &ChannelLayout,
    channel_loss_weights: Option<Vec<f64>>,
    log_csv: Option<std::path::PathBuf>,
    progress: bool,
    threads: usize,
) -> Result<Trainer<f32>> {
    let config = mtrnn_config(stage, layout);
    let model = Mtrnn::<f32>::new(config, stage.seed)?;
    let tc = train_config(stage, channel_loss_weights, log_csv, progress, threads);
    Ok(Trainer::new(model, tc)?)
}

/// The trainer of the second round of [`MtrnnStage::aggregate`]: `model`
/// (a member after the first round) goes on for `aggregate.epochs` at
/// `aggregate.lr`, with the stage's other settings and a seed of its own
/// (the stage's seed mixed with 1, so its batches and noise are not the
/// first round's again).
///
/// # Errors
/// When the configuration is invalid or the stage has no `aggregate`.
pub fn aggregate_trainer(
    model: Mtrnn<f32>,
    stage: &MtrnnStage,
    channel_loss_weights: Option<Vec<f64>>,
    log_csv: Option<std::path::PathBuf>,
    threads: usize,
) -> Result<Trainer<f32>> {
    let a = stage
        .aggregate
        .as_ref()
        .context("mtrnn.aggregate is not set")?;
    let round = MtrnnStage {
        epochs: a.epochs,
        lr: a.lr,
        seed: foldsim::record::mix_seed(stage.seed, 1),
        ..stage.clone()
    };
    let tc = train_config(&round, channel_loss_weights, log_csv, false, threads);
    Ok(Trainer::new(model, tc)?)
}

/// The training settings of [`mtrnn_trainer`].
fn train_config(
    stage: &MtrnnStage,
    channel_loss_weights: Option<Vec<f64>>,
    log_csv: Option<std::path::PathBuf>,
    progress: bool,
    threads: usize,
) -> mtrnn::TrainConfig {
    let motor = [ChannelLayout::JOINTS, ChannelLayout::GRIPPERS];
    mtrnn::TrainConfig {
        epochs: stage.epochs,
        batch_size: stage.batch_size,
        optimizer: Optimizer::adam(stage.lr),
        lr_schedule: stage.lr_schedule,
        average: stage
            .weight_average
            .map(|start| mtrnn::WeightAverage { start }),
        clip_grad_norm: Some(stage.clip_grad_norm),
        input_noise_std: stage.input_noise_std,
        noise_groups: motor
            .iter()
            .chain(&[ChannelLayout::IMAGE])
            .map(|s| s.to_string())
            .collect(),
        loss_weights: motor
            .iter()
            .map(|g| (g.to_string(), stage.motor_loss_weight))
            .chain([(ChannelLayout::INSTRUCTION.into(), 0.0)])
            .collect(),
        channel_loss_weights,
        mix: MixSchedule::constant(
            stage.train_mix_motor,
            &[(ChannelLayout::IMAGE, stage.train_mix_image)],
        )
        .with_external(&[ChannelLayout::INSTRUCTION]),
        seed: stage.seed,
        progress,
        log_csv,
        threads,
        ..Default::default()
    }
}

/// What a trainer's run did, as the MTRNN stage reports it.
pub fn mtrnn_outcome(report: &mtrnn::TrainReport) -> MtrnnOutcome {
    MtrnnOutcome {
        epochs: report.epochs_completed,
        final_loss: report.history.last().map(|s| s.train_loss),
        seconds: report.seconds,
        member_final_losses: Vec::new(),
        aggregate: None,
    }
}

/// Fits `trainers` on `seqs` side by side: each a [`Trainer::begin_fit`],
/// the fits taking turns of `turn_epochs` epochs on `workers` threads
/// ([`take_turns`]); their reports in the trainers' order. The weights are
/// those of one [`Trainer::fit`] each, whatever the workers.
///
/// # Errors
/// The first trainer's error.
pub fn fit_in_turns(
    trainers: &mut [Trainer<f32>],
    seqs: &[Sequence<f32>],
    workers: usize,
    turn_epochs: usize,
) -> Result<Vec<mtrnn::TrainReport>> {
    let mut runs = trainers
        .iter_mut()
        .map(|t| t.begin_fit(seqs, None))
        .collect::<mtrnn::Result<Vec<_>>>()?;
    take_turns(&mut runs, workers, |run| {
        for _ in 0..turn_epochs {
            if !run.epoch()? {
                return Ok(false);
            }
        }
        Ok(!run.done())
    })?;
    Ok(runs
        .into_iter()
        .map(|r| r.finish())
        .collect::<mtrnn::Result<Vec<_>>>()?)
}

/// Drives `jobs` to their ends on `workers` threads: a worker takes the job
/// that has waited longest, gives it one `turn` and puts it back unless the
/// turn returned `Ok(false)` (done). A job's turns never overlap and come
/// in order; every worker is busy while at least as many jobs are left as
/// there are workers, whatever the job count. The first error stops every
/// worker at its next turn and is returned.
///
/// # Errors
/// The first turn's error, or a worker's panic.
pub fn take_turns<J: Send>(
    jobs: &mut [J],
    workers: usize,
    turn: impl Fn(&mut J) -> Result<bool> + Sync,
) -> Result<()> {
    use std::collections::VecDeque;
    use std::sync::{Mutex, MutexGuard};
    fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
        m.lock().unwrap_or_else(|e| e.into_inner())
    }
    let queue: Mutex<VecDeque<&mut J>> = Mutex::new(jobs.iter_mut().collect());
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    let work = || loop {
        if lock(&first_error).is_some() {
            return;
        }
        let Some(job) = lock(&queue).pop_front() else {
            return;
        };
        match turn(&mut *job) {
            Ok(true) => lock(&queue).push_back(job),
            Ok(false) => {}
            Err(e) => {
                lock(&first_error).get_or_insert(e);
                return;
            }
        }
    };
    let panicked = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers.max(1)).map(|_| s.spawn(work)).collect();
        handles.into_iter().any(|h| h.join().is_err())
    });
    if let Some(e) = first_error.into_inner().unwrap_or_else(|e| e.into_inner()) {
        return Err(e);
    }
    if panicked {
        anyhow::bail!("a training worker panicked");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{contact_weights, fit_normaliser, kinematic_loss_weights, take_turns};

    /// One sequence of 2 + 30 steps in the default layout: the joints swing
    /// about the initial pose, each by the same amplitude.
    fn swinging_joints() -> sequencer::Dataset {
        use sequencer::{
            ChannelLayout, Dataset, DatasetMeta, Instruction, InstructionWindow, Pattern, Role,
            SequenceMeta, Subtask, TaskSet, Vocabulary,
        };
        let tasks = TaskSet::new(
            Vocabulary::right_left_up(),
            InstructionWindow::full(2),
            vec![Subtask::new("A", Instruction::RIGHT).with_steps(2, 30)],
            vec![Pattern::new("p", Role::Train, [("A", Instruction::RIGHT)])],
        )
        .unwrap();
        let s = tasks.schedule("p").unwrap();
        let layout = ChannelLayout::default();
        let (steps, width) = (s.len(), layout.width());
        let home = nextage::NamedPose::Initial.joints().arms();
        let mut values = vec![0.5f32; steps * width];
        for (t, row) in values.chunks_exact_mut(width).enumerate() {
            for (j, v) in row[..12].iter_mut().enumerate() {
                *v = (home[j] + 0.2 * (0.3 * t as f64 + j as f64).sin()) as f32;
            }
        }
        let meta = DatasetMeta {
            layout,
            sequences: vec![SequenceMeta::new(s)],
            attributes: Default::default(),
        };
        Dataset::new(meta, values, None).unwrap()
    }

    #[test]
    fn kinematic_loss_weights_follow_each_joints_reach_on_the_tool_point() {
        let train = swinging_joints();
        let norm = fit_normaliser(&train, false).unwrap();
        let robot = nextage::Nextage::bundled().unwrap();
        let weights = |k| kinematic_loss_weights(&train, &norm, &robot, k).unwrap();
        assert_eq!(weights(0.0), None, "0: no channel weights");
        let full = weights(1.0).unwrap();
        assert_eq!(full.len(), 27);
        let mean = full[..12].iter().sum::<f64>() / 12.0;
        assert!((mean - 1.0).abs() < 1e-12, "mean {mean}");
        assert!(full[12..].iter().all(|&w| w == 1.0), "{full:?}");
        // Each arm: the shoulder pitch (JOINT1) swings the hand at arm's
        // length, the wrist roll (JOINT5) turns it about the tool axis.
        for arm in [0, 6] {
            assert!(full[arm + 1] > 10.0 * full[arm + 5], "{full:?}");
            assert!(full[arm + 5] < 0.1, "{full:?}");
        }
        let half = weights(0.5).unwrap();
        for (h, f) in half.iter().zip(&full) {
            assert!((h - (0.5 + 0.5 * f)).abs() < 1e-12);
        }
        assert_eq!(weights(0.5).unwrap(), half, "the same weights every time");
    }

    #[test]
    fn image_logit_puts_the_image_group_through_the_logit() {
        let train = swinging_joints();
        let (plain, logit) = (
            fit_normaliser(&train, false).unwrap(),
            fit_normaliser(&train, true).unwrap(),
        );
        assert!(plain.logit_groups().is_empty());
        assert_eq!(
            logit.logit_groups(),
            [sequencer::ChannelLayout::IMAGE.to_string()]
        );
        let image = train
            .layout()
            .range(sequencer::ChannelLayout::IMAGE)
            .unwrap();
        let mut row = train.sequence(0).unwrap()[..27].to_vec();
        row[image.start] = 0.9;
        let (mut a, mut b) = (row.clone(), row);
        plain.normalise_row(0, &mut a).unwrap();
        logit.normalise_row(0, &mut b).unwrap();
        assert_eq!(
            a[..image.start],
            b[..image.start],
            "joints and grippers alike"
        );
        assert_ne!(a[image.start], b[image.start]);
    }

    #[test]
    fn contact_weights_cover_the_window_around_each_gripper_change() {
        // Channel 1 is the gripper: it ramps at steps 5 and 6, and opens at 12.
        let g = [
            0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0,
        ];
        let rows: Vec<[f32; 2]> = g.iter().map(|&v| [0.3, v]).collect();
        let seq = mtrnn::Sequence::from_rows(&rows).unwrap();
        let w = contact_weights(&seq, 1..2, 4.0, 2);
        let want: Vec<f32> = (0..15)
            .map(|t| {
                if (3..=8).contains(&t) || (10..=14).contains(&t) {
                    4.0
                } else {
                    1.0
                }
            })
            .collect();
        assert_eq!(w, want);
        assert!(contact_weights(&seq, 0..1, 4.0, 2)
            .iter()
            .all(|&v| v == 1.0));
    }

    #[test]
    fn take_turns_runs_every_job_to_its_end_in_order() {
        // Jobs of different lengths on fewer workers than jobs: each job's
        // turns come one after another (its log counts up), every job ends.
        for workers in [1, 2, 3, 8] {
            let mut jobs: Vec<(usize, Vec<usize>)> = (0..5).map(|k| (3 + 2 * k, vec![])).collect();
            take_turns(&mut jobs, workers, |(len, log)| {
                log.push(log.len());
                Ok(log.len() < *len)
            })
            .unwrap();
            for (k, (len, log)) in jobs.iter().enumerate() {
                assert_eq!(
                    log,
                    &(0..*len).collect::<Vec<_>>(),
                    "job {k}, {workers} workers"
                );
            }
        }
    }

    #[test]
    fn take_turns_stops_at_the_first_error_and_returns_it() {
        let mut jobs: Vec<usize> = vec![0; 4];
        let err = take_turns(&mut jobs, 2, |n| {
            *n += 1;
            if *n == 3 {
                anyhow::bail!("turn {n} failed");
            }
            Ok(*n < 100)
        })
        .unwrap_err();
        assert!(err.to_string().contains("turn 3 failed"), "{err}");
        assert!(jobs.iter().all(|&n| n <= 4), "{jobs:?}: the others stopped");
    }
}
