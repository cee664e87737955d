//! Training: Adam on the MSE between the reconstruction of an augmented
//! frame and the clean frame, over shuffled seeded mini-batches, with a
//! held-out validation loss, early stopping, a CSV log, a progress bar and
//! checkpoints that resume.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::Tensor;
use candle_nn::Optimizer;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::augment::Augment;
use crate::error::{Error, Result};
use crate::frames::Frames;
use crate::io;
use crate::model::{check_format, read_config, Cae};
use crate::optim::{Adam, AdamConfig, AdamState};

/// File format tag of checkpoints.
pub const CHECKPOINT_FORMAT: &str = "cae.checkpoint";

/// Training settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Largest number of epochs (counting epochs already run before a resume).
    pub epochs: usize,
    /// Frames per mini-batch.
    pub batch_size: usize,
    /// Adam hyper-parameters.
    pub adam: AdamConfig,
    /// Augmentation of the network input (the target stays clean).
    pub augment: Augment,
    /// Stop after this many epochs without improvement of the monitored
    /// loss (validation loss, or training loss without a validation set);
    /// `None` never stops early.
    pub patience: Option<usize>,
    /// An epoch improves when its loss is below the best so far minus this.
    pub min_delta: f64,
    /// At the end, put the weights of the best epoch back into the model.
    pub restore_best: bool,
    /// Seed of the shuffling and the augmentation.
    pub seed: u64,
    /// Frames per batch when evaluating the validation loss.
    pub eval_batch: usize,
    /// Show a progress bar (on stderr).
    pub progress: bool,
    /// Where to write the loss log (CSV, rewritten atomically from the
    /// trainer's history when [`Trainer::fit`] starts and after every
    /// epoch, so a fresh run starts a fresh log and a resumed one holds
    /// exactly the checkpoint's epochs and its own).
    pub log_csv: Option<PathBuf>,
    /// Where to write a checkpoint after every epoch (atomically).
    pub checkpoint: Option<PathBuf>,
    /// Cap on mini-batches per epoch (`None`: one pass over the training frames).
    pub steps_per_epoch: Option<usize>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 100,
            batch_size: 32,
            adam: AdamConfig::default(),
            augment: Augment::default(),
            patience: Some(10),
            min_delta: 0.0,
            restore_best: true,
            seed: 0,
            eval_batch: 128,
            progress: true,
            log_csv: None,
            checkpoint: None,
            steps_per_epoch: None,
        }
    }
}

impl TrainConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<()> {
        if self.batch_size < 2 {
            return Err(Error::Config(format!(
                "batch size must be at least 2 (batch norm needs it), got {}",
                self.batch_size
            )));
        }
        if self.eval_batch == 0 {
            return Err(Error::Config("eval_batch must be positive".into()));
        }
        let a = &self.adam;
        let adam_ok = a.lr >= 0.0
            && a.lr.is_finite()
            && (0.0..1.0).contains(&a.beta1)
            && (0.0..1.0).contains(&a.beta2)
            && a.eps > 0.0
            && a.eps.is_finite();
        if !adam_ok {
            return Err(Error::Config(format!("Adam settings out of range: {a:?}")));
        }
        if !self.min_delta.is_finite() || self.min_delta < 0.0 {
            return Err(Error::Config(format!(
                "min_delta must be finite and >= 0, got {}",
                self.min_delta
            )));
        }
        self.augment.validate()
    }
}

/// Which frames train and which validate.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Split {
    train: Vec<usize>,
    val: Vec<usize>,
}

impl Split {
    /// Explicit index lists.
    pub fn new(train: Vec<usize>, val: Vec<usize>) -> Self {
        Split { train, val }
    }

    /// Every frame trains; no validation.
    pub fn all(n: usize) -> Self {
        Split {
            train: (0..n).collect(),
            val: Vec::new(),
        }
    }

    /// A random `val_fraction` of `n` frames validates.
    pub fn random(n: usize, val_fraction: f64, seed: u64) -> Result<Self> {
        if !(0.0..1.0).contains(&val_fraction) {
            return Err(Error::Config(format!(
                "val_fraction must be in [0, 1), got {val_fraction}"
            )));
        }
        let mut idx: Vec<usize> = (0..n).collect();
        idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        let nv = ((n as f64) * val_fraction).round() as usize;
        let val = idx.split_off(n - nv.min(n));
        let (mut train, mut val) = (idx, val);
        train.sort_unstable();
        val.sort_unstable();
        Ok(Split { train, val })
    }

    /// Frames whose group (e.g. the demonstration they come from) is in
    /// `val_groups` validate; the rest train. Holding out whole
    /// demonstrations keeps near-identical neighbouring frames out of both sets.
    pub fn by_group(groups: &[usize], val_groups: &[usize]) -> Self {
        let (val, train): (Vec<usize>, Vec<usize>) =
            (0..groups.len()).partition(|&i| val_groups.contains(&groups[i]));
        Split { train, val }
    }

    /// Training frame indices.
    pub fn train(&self) -> &[usize] {
        &self.train
    }

    /// Validation frame indices.
    pub fn val(&self) -> &[usize] {
        &self.val
    }
}

/// One epoch in the log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// Epoch number (1-based).
    pub epoch: usize,
    /// Optimiser steps taken after this epoch.
    pub step: u64,
    /// Mean training loss (augmented input, clean target).
    pub train_loss: f64,
    /// Validation loss (clean input and target, evaluation mode).
    pub val_loss: Option<f64>,
    /// Best monitored loss so far.
    pub best_loss: f64,
    /// Whether this epoch improved the monitored loss.
    pub improved: bool,
    /// Wall-clock seconds of the epoch (training and validation).
    pub seconds: f64,
}

/// What [`Trainer::fit`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainReport {
    /// Every epoch so far (including epochs before a resume).
    pub history: Vec<EpochRecord>,
    /// True when early stopping ended training before `epochs`.
    pub stopped_early: bool,
    /// The epoch with the best monitored loss.
    pub best_epoch: usize,
    /// That loss.
    pub best_loss: f64,
    /// Epochs run in this call.
    pub epochs_run: usize,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
struct Progress {
    epoch: usize,
    best_loss: Option<f64>,
    best_epoch: usize,
    since_best: usize,
    stopped: bool,
    adam_step: u64,
    history: Vec<EpochRecord>,
}

/// Trains a [`Cae`]; holds the optimiser state and the training progress,
/// both saved in checkpoints.
pub struct Trainer {
    config: TrainConfig,
    adam: Adam,
    progress: Progress,
    best: Option<Vec<Tensor>>,
}

/// SplitMix64: independent-looking seeds from structured inputs.
fn mix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The training progress bar over `steps` steps: hidden when `show` is
/// off or there is nothing to do.
fn progress_bar(show: bool, steps: usize) -> ProgressBar {
    if !show || steps == 0 {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(steps as u64);
    if let Ok(style) = ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} steps, eta {eta} {msg}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

impl Trainer {
    /// A fresh trainer for `cae`.
    pub fn new(cae: &Cae, config: TrainConfig) -> Result<Self> {
        config.validate()?;
        let adam = Adam::new(cae.trainable_vars(), config.adam.clone())?;
        Ok(Trainer {
            config,
            adam,
            progress: Progress::default(),
            best: None,
        })
    }

    /// Continues from a checkpoint written by [`Trainer::save_checkpoint`]
    /// (or by `fit` with `checkpoint` set): loads the model weights, the
    /// best weights, the optimiser state and the progress. The checkpoint
    /// must belong to a model with `cae`'s configuration
    /// ([`Error::CheckpointMismatch`] otherwise). `config` may differ from
    /// the original run (e.g. more epochs).
    pub fn resume(cae: &mut Cae, path: impl AsRef<Path>, config: TrainConfig) -> Result<Self> {
        let path = path.as_ref();
        let mut trainer = Trainer::new(cae, config)?;
        let bytes = io::read(path)?;
        let st = io::parse(path, &bytes)?;
        check_format(path, &st, CHECKPOINT_FORMAT)?;
        let stored = read_config(path, &st)?;
        if &stored != cae.config() {
            return Err(Error::CheckpointMismatch {
                path: path.to_path_buf(),
                reason: format!(
                    "it was written for configuration {stored:?}, this model has {:?}",
                    cae.config()
                ),
            });
        }
        cae.load_from(path, &st, "model.", false)?;
        let progress: Progress =
            serde_json::from_str(io::meta(path, &st, "progress")?).map_err(|e| Error::Corrupt {
                path: path.to_path_buf(),
                reason: format!("bad progress JSON: {e}"),
            })?;
        let mismatch = |reason: String| Error::CheckpointMismatch {
            path: path.to_path_buf(),
            reason,
        };
        let get = |name: &str, shape: &[usize]| -> Result<Vec<f32>> {
            let view = st
                .tensor(name)
                .map_err(|_| mismatch(format!("tensor `{name}` is missing")))?;
            if view.shape() != shape {
                return Err(mismatch(format!(
                    "tensor `{name}` has shape {:?}, expected {shape:?}",
                    view.shape()
                )));
            }
            io::f32s(path, name, &view)
        };
        let has_best = st.names().iter().any(|n| n.starts_with("best."));
        trainer.best = if has_best {
            Some(
                cae.params()
                    .iter()
                    .map(|p| {
                        io::tensor(
                            get(&format!("best.{}", p.spec.name), &p.spec.shape)?,
                            &p.spec.shape,
                        )
                    })
                    .collect::<Result<_>>()?,
            )
        } else {
            None
        };
        let (mut m, mut v) = (Vec::new(), Vec::new());
        for p in cae.params().iter().filter(|p| p.spec.kind.trainable()) {
            m.push(get(&format!("adam.m.{}", p.spec.name), &p.spec.shape)?);
            v.push(get(&format!("adam.v.{}", p.spec.name), &p.spec.shape)?);
        }
        trainer.adam.set_state(AdamState {
            step: progress.adam_step,
            m,
            v,
        })?;
        trainer.progress = progress;
        Ok(trainer)
    }

    /// The settings.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The optimiser.
    pub fn optimizer(&self) -> &Adam {
        &self.adam
    }

    /// Epochs completed.
    pub fn epoch(&self) -> usize {
        self.progress.epoch
    }

    /// The loss log so far.
    pub fn history(&self) -> &[EpochRecord] {
        &self.progress.history
    }

    /// One optimiser step on a batch: forward in training mode, MSE between
    /// the reconstruction of `input` and `target`, backward, Adam. Returns
    /// the loss before the step.
    pub fn train_step(&mut self, cae: &Cae, input: &Tensor, target: &Tensor) -> Result<f64> {
        let (loss, grads) = cae.loss_and_grads(input, target)?;
        self.adam.step(&grads)?;
        Ok(loss.to_scalar::<f32>()? as f64)
    }

    /// Trains until `config.epochs` epochs have run (counting those before a
    /// resume) or early stopping stops it. Frames come from `frames`,
    /// indexed by `split`. With `restore_best`, the model ends with the
    /// weights of the best epoch.
    pub fn fit(&mut self, cae: &Cae, frames: &Frames<'_>, split: &Split) -> Result<TrainReport> {
        let per_epoch = self.steps_per_epoch(cae, frames, split)?;
        let first = self.progress.epoch + 1;
        let remaining = if self.progress.stopped {
            0
        } else {
            self.config.epochs.saturating_sub(self.progress.epoch)
        };
        let bar = progress_bar(self.config.progress, remaining * per_epoch);
        // Replace what a previous run left (a retrain's old rows, or rows a
        // killed run wrote after its last checkpoint) before the first
        // epoch, which can take a while.
        if let Some(path) = &self.config.log_csv {
            self.write_csv(path)?;
        }
        let mut run = 0;
        for epoch in first..first + remaining {
            let t0 = Instant::now();
            let train_loss = self
                .train_epoch(cae, frames, split, epoch, per_epoch, &bar)
                .inspect_err(|_| bar.abandon())?;
            let val_loss = if split.val().is_empty() {
                None
            } else {
                Some(cae.reconstruction_mse(frames, Some(split.val()), self.config.eval_batch)?)
            };
            let improved = self.record_epoch(cae, epoch, train_loss, val_loss, t0)?;
            run += 1;
            self.save_epoch(cae)?;
            bar.println(format!(
                "epoch {epoch}: train {train_loss:.6}{}{}",
                val_loss
                    .map(|v| format!(", val {v:.6}"))
                    .unwrap_or_default(),
                if improved { " *" } else { "" }
            ));
            if self.progress.stopped {
                break;
            }
        }
        bar.finish_and_clear();
        if self.config.restore_best {
            if let Some(best) = &self.best {
                cae.restore(best)?;
            }
        }
        let p = &self.progress;
        Ok(TrainReport {
            history: p.history.clone(),
            stopped_early: p.stopped,
            best_epoch: p.best_epoch,
            best_loss: p.best_loss.unwrap_or(f64::NAN),
            epochs_run: run,
        })
    }

    /// Checks `frames` and `split` against `cae` and returns the optimiser
    /// steps an epoch takes (full batches, one short batch of at least 2,
    /// capped by `steps_per_epoch`).
    fn steps_per_epoch(&self, cae: &Cae, frames: &Frames<'_>, split: &Split) -> Result<usize> {
        cae.check_frames(frames)?;
        if split.train().is_empty() {
            return Err(Error::Empty("no training frames".into()));
        }
        for &i in split.train().iter().chain(split.val()) {
            if i >= frames.len() {
                return Err(Error::FrameIndex {
                    index: i,
                    len: frames.len(),
                });
            }
        }
        let bs = self.config.batch_size;
        let mut per_epoch = split.train().len() / bs + usize::from(split.train().len() % bs >= 2);
        if let Some(cap) = self.config.steps_per_epoch {
            per_epoch = per_epoch.min(cap.max(1));
        }
        if per_epoch == 0 {
            return Err(Error::Empty(format!(
                "{} training frame(s) cannot make a batch of at least 2",
                split.train().len()
            )));
        }
        Ok(per_epoch)
    }

    /// One epoch's optimiser steps over the shuffled training frames;
    /// returns the mean training loss (frame-weighted).
    fn train_epoch(
        &mut self,
        cae: &Cae,
        frames: &Frames<'_>,
        split: &Split,
        epoch: usize,
        per_epoch: usize,
        bar: &ProgressBar,
    ) -> Result<f64> {
        let (seed, bs) = (self.config.seed, self.config.batch_size);
        let mut order = split.train().to_vec();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(seed, epoch as u64)));
        let (mut sum, mut count) = (0f64, 0usize);
        for (b, batch) in order.chunks(bs).take(per_epoch).enumerate() {
            if batch.len() < 2 {
                continue;
            }
            let base = mix(mix(seed ^ 0xA5A5_5A5A, epoch as u64), b as u64);
            let seeds: Vec<u64> = (0..batch.len() as u64).map(|j| mix(base, j)).collect();
            let (input, target) =
                frames.to_augmented_tensors(batch, &seeds, &self.config.augment)?;
            let loss = self.train_step(cae, &input, &target)?;
            if !loss.is_finite() {
                return Err(Error::Diverged {
                    epoch,
                    step: self.adam.steps() as usize,
                    loss,
                });
            }
            sum += loss * batch.len() as f64;
            count += batch.len();
            bar.inc(1);
            bar.set_message(format!("epoch {epoch} loss {:.5}", sum / count as f64));
        }
        Ok(sum / count.max(1) as f64)
    }

    /// Books an epoch's losses: the best so far (and its weights, with
    /// `restore_best`), the history row, early stopping. Returns whether the
    /// epoch improved on the best.
    fn record_epoch(
        &mut self,
        cae: &Cae,
        epoch: usize,
        train_loss: f64,
        val_loss: Option<f64>,
        t0: Instant,
    ) -> Result<bool> {
        let cfg = &self.config;
        let monitored = val_loss.unwrap_or(train_loss);
        let p = &mut self.progress;
        let improved = p.best_loss.is_none_or(|b| monitored < b - cfg.min_delta);
        if improved {
            p.best_loss = Some(monitored);
            p.best_epoch = epoch;
            p.since_best = 0;
            if cfg.restore_best {
                self.best = Some(cae.snapshot()?);
            }
        } else {
            p.since_best += 1;
        }
        p.epoch = epoch;
        p.adam_step = self.adam.steps();
        p.history.push(EpochRecord {
            epoch,
            step: p.adam_step,
            train_loss,
            val_loss,
            best_loss: p.best_loss.unwrap_or(monitored),
            improved,
            seconds: t0.elapsed().as_secs_f64(),
        });
        if cfg.patience.is_some_and(|pat| p.since_best >= pat) {
            p.stopped = true;
        }
        Ok(improved)
    }

    /// After an epoch: the CSV log and the checkpoint, where configured.
    fn save_epoch(&self, cae: &Cae) -> Result<()> {
        if let Some(path) = &self.config.log_csv {
            self.write_csv(path)?;
        }
        if let Some(path) = &self.config.checkpoint {
            self.save_checkpoint(cae, path)?;
        }
        Ok(())
    }

    /// The loss log as CSV: `epoch,step,train_loss,val_loss,best_loss,improved,seconds`.
    pub fn csv(&self) -> String {
        let mut s = String::from("epoch,step,train_loss,val_loss,best_loss,improved,seconds\n");
        for r in &self.progress.history {
            let _ = writeln!(
                s,
                "{},{},{:.8},{},{:.8},{},{:.3}",
                r.epoch,
                r.step,
                r.train_loss,
                r.val_loss.map(|v| format!("{v:.8}")).unwrap_or_default(),
                r.best_loss,
                u8::from(r.improved),
                r.seconds
            );
        }
        s
    }

    fn write_csv(&self, path: &Path) -> Result<()> {
        io::write_atomic(path, self.csv().as_bytes())
    }

    /// Writes a checkpoint atomically: the model (`model.*`), the best
    /// weights so far (`best.*`), Adam's moments (`adam.m.*`, `adam.v.*`)
    /// and, in the metadata, the configuration, the training settings and
    /// the progress (epoch, best loss, patience counter, history).
    pub fn save_checkpoint(&self, cae: &Cae, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let mut entries = cae.entries("model.")?;
        if let Some(best) = &self.best {
            for (p, t) in cae.params().iter().zip(best) {
                entries.push(io::Entry {
                    name: format!("best.{}", p.spec.name),
                    shape: p.spec.shape.clone(),
                    bytes: io::tensor_bytes(t)?,
                });
            }
        }
        let state = self.adam.state();
        let trainable: Vec<_> = cae
            .params()
            .iter()
            .filter(|p| p.spec.kind.trainable())
            .collect();
        if trainable.len() != state.m.len() {
            return Err(Error::BadInput(format!(
                "the trainer's optimiser has {} variables, the model {}",
                state.m.len(),
                trainable.len()
            )));
        }
        for ((p, m), v) in trainable.iter().zip(&state.m).zip(&state.v) {
            for (tag, data) in [("m", m), ("v", v)] {
                entries.push(io::Entry {
                    name: format!("adam.{tag}.{}", p.spec.name),
                    shape: p.spec.shape.clone(),
                    bytes: io::f32_bytes(data),
                });
            }
        }
        let mut meta: HashMap<String, String> = cae.metadata(CHECKPOINT_FORMAT)?;
        let mut progress = self.progress.clone();
        progress.adam_step = self.adam.steps();
        let json = |v: &dyn erased::Json| v.json().map_err(|e| Error::Config(e.to_string()));
        meta.insert("progress".into(), json(&progress)?);
        meta.insert("train".into(), json(&self.config)?);
        let bytes = io::serialize(path, &entries, meta)?;
        io::write_atomic(path, &bytes)
    }
}

mod erased {
    /// Object-safe JSON serialisation.
    pub trait Json {
        fn json(&self) -> serde_json::Result<String>;
    }
    impl<T: serde::Serialize> Json for T {
        fn json(&self) -> serde_json::Result<String> {
            serde_json::to_string(self)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::CaeConfig;
    use crate::synthetic::Scene;

    fn epochs_in(path: &Path) -> Vec<usize> {
        let text = std::fs::read_to_string(path).unwrap();
        assert!(text.ends_with('\n'), "{text}");
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some("epoch,step,train_loss,val_loss,best_loss,improved,seconds")
        );
        lines
            .map(|l| {
                assert_eq!(l.split(',').count(), 7, "{text}");
                l.split(',').next().unwrap().parse().unwrap()
            })
            .collect()
    }

    #[test]
    fn the_csv_log_holds_each_epoch_of_this_run_once() {
        let dir = tempfile::tempdir().unwrap();
        let (px, _) = Scene::new(16, 16).stage_frames(2, 1);
        let frames = Frames::new(&px, 16, 16, 3).unwrap();
        let split = Split::all(frames.len());
        let new_cae = || {
            let c = CaeConfig {
                height: 16,
                width: 16,
                conv_channels: vec![4, 4],
                hidden: 8,
                features: 3,
                ..CaeConfig::default()
            };
            Cae::new(c, 0).unwrap()
        };
        let log = dir.path().join("cae_loss.csv");
        let ck = dir.path().join("cae.ck");
        let cfg = |epochs| TrainConfig {
            epochs,
            batch_size: 4,
            patience: None,
            progress: false,
            log_csv: Some(log.clone()),
            checkpoint: Some(ck.clone()),
            steps_per_epoch: Some(1),
            ..TrainConfig::default()
        };
        // A fresh run over an old log (a retrain) starts it afresh.
        for _ in 0..2 {
            let cae = new_cae();
            Trainer::new(&cae, cfg(3))
                .unwrap()
                .fit(&cae, &frames, &split)
                .unwrap();
            assert_eq!(epochs_in(&log), [1, 2, 3]);
        }
        // A kill after the checkpoint of epoch 3 left rows past it and half a
        // line: a resume continues from the checkpoint.
        let mut text = std::fs::read_to_string(&log).unwrap();
        text.push_str("4,4,0.1,,0.1,1,0.1\n5,5,0.0");
        std::fs::write(&log, &text).unwrap();
        let mut cae = new_cae();
        let mut t = Trainer::resume(&mut cae, &ck, cfg(3)).unwrap();
        t.fit(&cae, &frames, &split).unwrap();
        assert_eq!(epochs_in(&log), [1, 2, 3], "nothing left to run");
        std::fs::write(&log, &text).unwrap();
        let mut cae = new_cae();
        let mut t = Trainer::resume(&mut cae, &ck, cfg(5)).unwrap();
        t.fit(&cae, &frames, &split).unwrap();
        assert_eq!(epochs_in(&log), [1, 2, 3, 4, 5]);
    }
}
