//! Trains the convolutional autoencoder (Table II) on camera frames and
//! draws what it learnt.
//!
//! ```text
//! # on sequencer datasets (a .safetensors file, or a directory of them):
//! cargo run --release --example train_cae -- --data runs/dataset --out runs/cae
//! # end to end without a simulator, on synthetic fold-stage demonstrations:
//! cargo run --release --example train_cae -- --synthetic --out runs/cae-synthetic
//! ```
//!
//! Sequences whose role is `test` (or, when there are none, the last
//! `--val-demos` sequences) are held out for the validation loss, early
//! stopping and the evaluation. Writes to the output directory:
//!
//! * `cae.safetensors`: the trained weights (batch-norm statistics included);
//! * `checkpoint.safetensors`: the training state (`--resume` continues it);
//! * `loss.csv`: the loss per epoch;
//! * `grid.png`: held-out frames, their augmented versions and their
//!   reconstructions, one row each;
//! * `features.png`: the image features along the first held-out
//!   demonstration;
//! * `report.json`: settings, losses, timings and, where fold stages are
//!   known, the nearest-centroid accuracy of the features at the start of
//!   the subtasks.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cae::synthetic::{Scene, STAGES};
use cae::{Augment, Cae, CaeConfig, Frames, NearestCentroid, Split, TrainConfig, Trainer};
use clap::Parser;
use motion_switching::plot;
use plotters::prelude::*;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

extern "C" {
    /// mimalloc's option setter (linked in by the `mimalloc` crate).
    fn mi_option_set(option: i32, value: std::ffi::c_long);
}

/// `mi_option_purge_delay` in mimalloc v3's option enum: -1 keeps freed
/// memory, sparing the page faults of re-allocating 26 MB tensors every step.
const MI_OPTION_PURGE_DELAY: i32 = 15;

/// Command-line options.
#[derive(Parser, Debug)]
#[command(about = "Train the CAE on camera frames; draw reconstructions and features")]
struct Args {
    /// A sequencer dataset (.safetensors with images) or a directory of them.
    #[arg(long, required_unless_present = "synthetic")]
    data: Option<PathBuf>,
    /// Generate synthetic fold-stage demonstrations instead of reading data.
    #[arg(long, conflicts_with = "data")]
    synthetic: bool,
    /// Synthetic: number of demonstrations.
    #[arg(long, default_value_t = 8)]
    demos: usize,
    /// Synthetic: frames per demonstration.
    #[arg(long, default_value_t = 80)]
    steps: usize,
    /// Synthetic: image size (a multiple of 8).
    #[arg(long, default_value_t = 112)]
    size: usize,
    /// Output directory.
    #[arg(long, default_value = "runs/cae")]
    out: PathBuf,
    /// Largest number of epochs.
    #[arg(long, default_value_t = 30)]
    epochs: usize,
    /// Mini-batch size.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Early-stopping patience in epochs.
    #[arg(long, default_value_t = 5)]
    patience: usize,
    /// Cap on mini-batches per epoch.
    #[arg(long)]
    steps_per_epoch: Option<usize>,
    /// Held-out sequences when none has the test role.
    #[arg(long, default_value_t = 1)]
    val_demos: usize,
    /// Turn batch norm off (Table II has it on).
    #[arg(long)]
    no_batch_norm: bool,
    /// Seed for weights, shuffling and augmentation.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Continue from `checkpoint.safetensors` in the output directory
    /// (without one, say so and start from scratch).
    #[arg(long)]
    resume: bool,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

/// A frame index and its fold stage.
type Labelled = (usize, usize);

/// Frames of several sequences, concatenated.
struct Data {
    pixels: Vec<u8>,
    height: usize,
    width: usize,
    /// First frame and length of every sequence.
    sequences: Vec<(usize, usize)>,
    /// Whether each sequence is held out.
    held_out: Vec<bool>,
    /// Frames with a known fold stage (frame, stage), for the evaluation.
    labelled: Vec<(usize, usize)>,
    source: String,
}

impl Data {
    fn frames(&self) -> Result<Frames<'_>> {
        Ok(Frames::new(&self.pixels, self.height, self.width, 3)?)
    }
    fn groups(&self) -> Vec<usize> {
        let mut g = Vec::new();
        for (s, &(_, len)) in self.sequences.iter().enumerate() {
            g.extend(std::iter::repeat_n(s, len));
        }
        g
    }
}

fn synthetic(args: &Args) -> Result<Data> {
    let scene = Scene::new(args.size, args.size);
    let mut data = Data {
        pixels: Vec::new(),
        height: args.size,
        width: args.size,
        sequences: Vec::new(),
        held_out: Vec::new(),
        labelled: Vec::new(),
        source: format!(
            "synthetic: {} demonstrations of {} frames",
            args.demos, args.steps
        ),
    };
    for d in 0..args.demos {
        let demo = scene.demonstration(args.steps, d % 2 == 1, args.seed * 1000 + d as u64)?;
        let start = data.pixels.len() / (args.size * args.size * 3);
        for (t, (&stage, &settled)) in demo.stages.iter().zip(&demo.settled).enumerate() {
            if settled {
                data.labelled.push((start + t, stage));
            }
        }
        data.pixels.extend(demo.frames);
        data.sequences.push((start, args.steps));
        data.held_out.push(d + args.val_demos.max(1) >= args.demos);
    }
    Ok(data)
}

/// The fold stage (index into `STAGES`) after the given subtasks.
fn stage_after(done: &[&str]) -> Option<usize> {
    let has = |s: &str| done.contains(&s);
    Some(match (has("A"), has("B"), has("C"), has("D") || has("E")) {
        (false, false, false, false) => 0,
        (true, false, false, false) => 1,
        (false, true, false, false) => 2,
        (true, true, false, false) => 3,
        (true, true, true, false) => 4,
        (true, true, true, true) => 5,
        _ => return None,
    })
}

/// The safetensors files under `path` (sorted), or `path` itself.
fn dataset_files(path: &Path) -> Result<Vec<PathBuf>> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut v: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| format!("reading {}", path.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    v.sort();
    Ok(v)
}

fn load(args: &Args, path: &Path) -> Result<Data> {
    let mut data = Data {
        pixels: Vec::new(),
        height: 0,
        width: 0,
        sequences: Vec::new(),
        held_out: Vec::new(),
        labelled: Vec::new(),
        source: String::new(),
    };
    let mut roles = Vec::new();
    let mut names = Vec::new();
    for file in dataset_files(path)? {
        let ds = match sequencer::Dataset::load(&file) {
            Ok(ds) => ds,
            Err(e) => {
                eprintln!("skipping {}: {e}", file.display());
                continue;
            }
        };
        if add_dataset(&mut data, &ds, &file, &mut roles)? {
            names.push(file.display().to_string());
        }
    }
    if data.sequences.is_empty() {
        bail!("no sequencer dataset with images under {}", path.display());
    }
    let any_test = roles.contains(&Some(sequencer::Role::Test));
    let n = data.sequences.len();
    data.held_out = if any_test {
        roles
            .iter()
            .map(|r| *r == Some(sequencer::Role::Test))
            .collect()
    } else {
        (0..n).map(|i| i + args.val_demos.max(1) >= n).collect()
    };
    data.source = format!("{} sequences from {}", n, names.join(", "));
    Ok(data)
}

/// Appends the frames of every sequence of `ds` (read from `file`) to
/// `data`, with their stage labels, and each sequence's role to `roles`.
/// `Ok(false)`: the file has no frames and was skipped.
fn add_dataset(
    data: &mut Data,
    ds: &sequencer::Dataset,
    file: &Path,
    roles: &mut Vec<Option<sequencer::Role>>,
) -> Result<bool> {
    let Some(images) = ds.images() else {
        eprintln!("skipping {}: no images", file.display());
        return Ok(false);
    };
    if data.height == 0 {
        (data.height, data.width) = (images.height(), images.width());
    } else if (images.height(), images.width()) != (data.height, data.width) {
        bail!(
            "{} has {}x{} frames, earlier files {}x{}",
            file.display(),
            images.height(),
            images.width(),
            data.height,
            data.width
        );
    }
    let steps = ds.steps();
    for n in 0..ds.len() {
        let start = data.pixels.len() / (data.height * data.width * 3);
        for t in 0..steps {
            let frame = ds.frame(n, t).context("frame index")?;
            data.pixels.extend_from_slice(frame);
        }
        data.sequences.push((start, steps));
        let meta = ds.sequence_meta(n)?;
        roles.push(meta.role);
        label_stages(&mut data.labelled, &meta.schedule, start, steps);
    }
    Ok(true)
}

/// The stage labels of one sequence's frames (it starts at frame
/// `start`): the frames of each instruction phase (the robot at home)
/// show the fold stage reached before that subtask, the last 10 frames the
/// final one.
fn label_stages(
    labelled: &mut Vec<(usize, usize)>,
    schedule: &sequencer::Schedule,
    start: usize,
    steps: usize,
) {
    let segments = schedule.segments();
    let starts = schedule.subtask_starts();
    for (k, (seg, &s0)) in segments.iter().zip(starts).enumerate() {
        let done: Vec<&str> = segments[..k].iter().map(|s| s.subtask.as_str()).collect();
        if let Some(stage) = stage_after(&done) {
            for t in s0..(s0 + seg.instruction_steps).min(steps) {
                labelled.push((start + t, stage));
            }
        }
    }
    let all: Vec<&str> = segments.iter().map(|s| s.subtask.as_str()).collect();
    if let Some(stage) = stage_after(&all) {
        for t in steps.saturating_sub(10)..steps {
            labelled.push((start + t, stage));
        }
    }
}

fn main() -> Result<()> {
    // SAFETY: a plain option setter of the global allocator.
    unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    let args = Args::parse();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let data = match &args.data {
        Some(path) => load(&args, path)?,
        None => synthetic(&args)?,
    };
    let frames = data.frames()?;
    println!(
        "{}: {} frames of {}x{}",
        data.source,
        frames.len(),
        data.height,
        data.width
    );
    let groups = data.groups();
    let val_groups: Vec<usize> = (0..data.sequences.len())
        .filter(|&s| data.held_out[s])
        .collect();
    let split = Split::by_group(&groups, &val_groups);
    if split.train().is_empty() {
        bail!("every sequence is held out; lower --val-demos");
    }
    let trained = train(&args, &data, &frames, &split)?;
    let cae = &trained.cae;

    // Evaluation.
    let t1 = Instant::now();
    let features = cae.features(&frames, 64)?;
    let encode_s = t1.elapsed().as_secs_f64();
    let dim = cae.config().features;
    let saturated = saturated_features(&features, dim);
    println!("{saturated} of {dim} features saturated (below 0.001 or above 0.999) on every frame");
    let val_mse = if split.val().is_empty() {
        None
    } else {
        Some(cae.reconstruction_mse(&frames, Some(split.val()), 64)?)
    };
    let separation = stage_separation(&data, &groups, &features, dim)?;
    if let Some(m) = val_mse {
        println!("held-out reconstruction MSE {m:.6}; features of all frames in {encode_s:.2} s");
    }

    draw_grid(
        &args.out.join("grid.png"),
        cae,
        &frames,
        &split,
        &trained.config.augment,
        args.seed,
    )?;
    let demo = val_groups.first().copied().unwrap_or(0);
    let (start, len) = data.sequences[demo];
    draw_features(
        &args.out.join("features.png"),
        &features[start * dim..(start + len) * dim],
        dim,
        demo,
    )?;
    let evaluation = Evaluation {
        encode_s,
        val_mse,
        saturated,
        separation,
    };
    write_report(&args.out, &data, frames.len(), &trained, &evaluation)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

/// A trained CAE, its training settings and report, and the seconds it took.
struct Trained {
    cae: Cae,
    config: TrainConfig,
    report: cae::TrainReport,
    seconds: f64,
}

/// What the evaluation measured.
struct Evaluation {
    encode_s: f64,
    val_mse: Option<f64>,
    saturated: usize,
    separation: Option<cae::Separation>,
}

/// Trains a CAE on `frames` (resuming from the run's checkpoint with
/// `--resume`) and saves it to `cae.safetensors`.
fn train(args: &Args, data: &Data, frames: &Frames<'_>, split: &Split) -> Result<Trained> {
    let config = CaeConfig {
        height: data.height,
        width: data.width,
        batch_norm: !args.no_batch_norm,
        ..CaeConfig::default()
    };
    let checkpoint = args.out.join("checkpoint.safetensors");
    let train_config = TrainConfig {
        epochs: args.epochs,
        batch_size: args.batch,
        adam: cae::AdamConfig {
            lr: args.lr,
            ..Default::default()
        },
        patience: Some(args.patience),
        seed: args.seed,
        progress: !args.quiet,
        log_csv: Some(args.out.join("loss.csv")),
        checkpoint: Some(checkpoint.clone()),
        steps_per_epoch: args.steps_per_epoch,
        ..TrainConfig::default()
    };
    let mut cae = Cae::new(config, args.seed)?;
    let mut trainer = if args.resume && checkpoint.exists() {
        let t = Trainer::resume(&mut cae, &checkpoint, train_config.clone())
            .with_context(|| format!("--resume: loading {}", checkpoint.display()))?;
        println!("resuming after epoch {}", t.epoch());
        t
    } else {
        if args.resume {
            eprintln!(
                "train_cae: --resume: no checkpoint at {}; starting from scratch",
                checkpoint.display()
            );
        }
        Trainer::new(&cae, train_config.clone())?
    };
    let t0 = Instant::now();
    let report = trainer.fit(&cae, frames, split)?;
    let seconds = t0.elapsed().as_secs_f64();
    cae.save(args.out.join("cae.safetensors"))?;
    println!(
        "{} epochs in {seconds:.1} s{}; best epoch {} (loss {:.6})",
        report.epochs_run,
        if report.stopped_early {
            " (stopped early)"
        } else {
            ""
        },
        report.best_epoch,
        report.best_loss
    );
    Ok(Trained {
        cae,
        config: train_config,
        report,
        seconds,
    })
}

/// Features (of `dim` per frame) below 0.001 or above 0.999 on every frame.
fn saturated_features(features: &[f32], dim: usize) -> usize {
    (0..dim)
        .filter(|&d| {
            features
                .iter()
                .skip(d)
                .step_by(dim)
                .all(|&v| !(1e-3..=1.0 - 1e-3).contains(&v))
        })
        .count()
}

/// The fold stage told from the features by a nearest-centroid classifier
/// fitted on the labelled frames of the training sequences and scored on
/// those of the held-out ones; `None` when either side has none.
fn stage_separation(
    data: &Data,
    groups: &[usize],
    features: &[f32],
    dim: usize,
) -> Result<Option<cae::Separation>> {
    let (fit, eval): (Vec<Labelled>, Vec<Labelled>) = data
        .labelled
        .iter()
        .partition(|(f, _)| !data.held_out[groups[*f]]);
    if fit.is_empty() || eval.is_empty() {
        return Ok(None);
    }
    let pick = |v: &[(usize, usize)]| -> (Vec<f32>, Vec<usize>) {
        (
            v.iter()
                .flat_map(|&(f, _)| features[f * dim..(f + 1) * dim].to_vec())
                .collect(),
            v.iter().map(|&(_, s)| s).collect(),
        )
    };
    let (ff, fl) = pick(&fit);
    let (ef, el) = pick(&eval);
    let nc = NearestCentroid::fit(&ff, dim, &fl)?;
    match nc.evaluate(&ef, &el) {
        Ok(sep) => {
            println!(
                "nearest-centroid fold stage on held-out frames: {:.1}% ({}/{})",
                100.0 * sep.accuracy,
                sep.correct,
                sep.total
            );
            Ok(Some(sep))
        }
        Err(e) => {
            println!("no stage evaluation: {e}");
            Ok(None)
        }
    }
}

/// Writes `report.json` (atomically) into `out`.
fn write_report(
    out: &Path,
    data: &Data,
    frames: usize,
    trained: &Trained,
    e: &Evaluation,
) -> Result<()> {
    let report = &trained.report;
    let mut report_json = BTreeMap::new();
    report_json.insert("source", serde_json::json!(data.source));
    report_json.insert("frames", serde_json::json!(frames));
    report_json.insert("config", serde_json::to_value(trained.cae.config())?);
    report_json.insert("train", serde_json::to_value(&trained.config)?);
    report_json.insert("epochs_run", serde_json::json!(report.epochs_run));
    report_json.insert("stopped_early", serde_json::json!(report.stopped_early));
    report_json.insert("best_epoch", serde_json::json!(report.best_epoch));
    report_json.insert("best_loss", serde_json::json!(report.best_loss));
    report_json.insert("train_seconds", serde_json::json!(trained.seconds));
    report_json.insert("encode_all_seconds", serde_json::json!(e.encode_s));
    report_json.insert("val_reconstruction_mse", serde_json::json!(e.val_mse));
    report_json.insert("saturated_features", serde_json::json!(e.saturated));
    if let Some(sep) = &e.separation {
        report_json.insert(
            "stage_separation",
            serde_json::json!({
                "accuracy": sep.accuracy,
                "correct": sep.correct,
                "total": sep.total,
                "labels": sep.labels.iter().map(|&l| STAGES.get(l).copied().unwrap_or("?")).collect::<Vec<_>>(),
                "confusion": sep.confusion,
            }),
        );
    }
    plot::atomic_write(
        &out.join("report.json"),
        serde_json::to_string_pretty(&report_json)?.as_bytes(),
    )?;
    Ok(())
}

/// Rows: held-out inputs, their augmented versions, reconstructions.
fn draw_grid(
    path: &Path,
    cae: &Cae,
    frames: &Frames<'_>,
    split: &Split,
    augment: &Augment,
    seed: u64,
) -> Result<()> {
    let pool = if split.val().is_empty() {
        split.train()
    } else {
        split.val()
    };
    let k = pool.len().min(8);
    let idx: Vec<usize> = (0..k).map(|i| pool[i * pool.len() / k.max(1)]).collect();
    let (h, w) = (frames.height(), frames.width());
    let scale = (224 / h.max(w)).max(1);
    let (ch, cw) = (h * scale, w * scale);
    let seeds: Vec<u64> = (0..k as u64).map(|i| seed ^ ((i + 1) * 0x9E37)).collect();
    let (aug, _) = frames.to_augmented_tensors(&idx, &seeds, augment)?;
    let rows = [
        ("input", frames.to_tensor(&idx)?),
        ("augmented", aug),
        (
            "reconstruction",
            cae.forward_t(&frames.to_tensor(&idx)?, false)?.1,
        ),
    ];
    let label_w = 150u32;
    let pad = 6usize;
    let width = label_w + (k * (cw + pad) + pad) as u32;
    let height = (rows.len() * (ch + pad) + pad) as u32;
    plot::png(path, width, height, |root| {
        for (r, (name, t)) in rows.iter().enumerate() {
            let bytes = cae::frames::to_bytes(t)?;
            let y = (pad + r * (ch + pad)) as i32;
            root.draw(&Text::new(
                name.to_string(),
                (8, y + ch as i32 / 2 - 8),
                (plot::FONT, 18).into_font().color(&BLACK),
            ))
            .map_err(plot::err)?;
            for c in 0..k {
                let mut buf = vec![0u8; ch * cw * 3];
                for yy in 0..ch {
                    for xx in 0..cw {
                        let src = ((c * h + yy / scale) * w + xx / scale) * 3;
                        buf[(yy * cw + xx) * 3..(yy * cw + xx) * 3 + 3]
                            .copy_from_slice(&bytes[src..src + 3]);
                    }
                }
                let x = label_w as i32 + (pad + c * (cw + pad)) as i32;
                let el = BitMapElement::with_owned_buffer((x, y), (cw as u32, ch as u32), buf)
                    .context("image buffer size")?;
                root.draw(&el).map_err(plot::err)?;
            }
        }
        Ok(())
    })
}

/// The image features along one demonstration.
fn draw_features(path: &Path, feats: &[f32], dim: usize, demo: usize) -> Result<()> {
    let steps = feats.len() / dim.max(1);
    plot::png(path, 1200, 600, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!("CAE image features along held-out demonstration {demo}"),
                (plot::FONT, 22),
            )
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0f32..steps.max(1) as f32, 0f32..1f32)
            .map_err(plot::err)?;
        chart
            .configure_mesh()
            .x_desc("time step")
            .y_desc("feature")
            .label_style((plot::FONT, 14))
            .draw()
            .map_err(plot::err)?;
        for d in 0..dim {
            let series = (0..steps).map(|t| (t as f32, feats[t * dim + d]));
            chart
                .draw_series(LineSeries::new(series, plot::color(d).stroke_width(2)))
                .map_err(plot::err)?
                .label(format!("f{d}"))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], plot::color(d).stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .label_font((plot::FONT, 14))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot::err)?;
        Ok(())
    })
}
