//! Writes the simulated shirt-folding datasets: the demonstrator folds the
//! shirt in the simulated Nextage cell (`foldsim`) and the recordings are
//! assembled by pattern (`sequencer`).
//!
//! ```text
//! cargo run --release --example make_dataset -- --out runs/dataset
//! ```
//!
//! Writes to the output directory:
//!
//! * `train.safetensors`: patterns 1-3 of Table I (A-B-C-D, A-B-C-E,
//!   B-A-C-D) at the 4 training positions, 12 sequences of 608 steps
//!   (joints 12, grippers 2, instruction 3; the CAE adds the 10 image
//!   features later) with a 112 x 112 head-camera frame per step;
//! * `test.safetensors`: the test references, pattern 4 (B-A-C-E) at the 6
//!   test positions (the 4 trained and 2 between them);
//! * `contact_sheet.png`: the camera frames at the start and the end of
//!   every subtask, one row per pattern and position;
//! * `demo.gif`: one demonstration as the head camera saw it;
//! * `config.json` (the cell's settings) and `summary.json` (positions,
//!   seeds, files, timings, and each demonstration judged against the
//!   nominal one).
//!
//! `--config FILE` loads the cell's settings (shirt, table, camera,
//! demonstrator) as JSON in the form `config.json` is written;
//! `--train-position` / `--test-position` (`label:x,y` or `x,y`, metres in
//! WAIST, repeatable) replace the standard positions; `--eipl` also exports
//! EIPL-style `.npy` files. `--gif-pattern` / `--gif-position` pick the
//! GIF's demonstration (a pattern and one of the positions of its role).
//! Every option is checked before anything is recorded or written.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Parser;
use foldsim::record::SequenceRecord;
use foldsim::{test_positions, training_positions, ShirtPosition, World, WorldConfig};
use motion_switching::experiment::data::{
    build_dataset, record_sets, FrameRecording, Judged, RecordedSet,
};
use motion_switching::plot;
use plotters::prelude::*;
use sequencer::{Role, TaskSet};
use serde_json::json;

/// Command-line options.
#[derive(Parser, Debug)]
#[command(about = "Generate the simulated shirt-folding datasets, a contact sheet and a GIF")]
struct Args {
    /// Output directory.
    #[arg(long, default_value = "runs/dataset")]
    out: PathBuf,
    /// Base seed of the demonstrations' variation.
    #[arg(long, default_value_t = 2024)]
    seed: u64,
    /// Camera image size in pixels (square), overriding the config.
    #[arg(long)]
    image_size: Option<u32>,
    /// Cell settings as JSON (see `config.json` of a previous run).
    #[arg(long)]
    config: Option<PathBuf>,
    /// A training shirt position, `label:x,y` or `x,y` (m); repeatable.
    #[arg(long = "train-position", value_parser = motion_switching::experiment::cli::parse_position)]
    train_positions: Vec<ShirtPosition>,
    /// A test shirt position, `label:x,y` or `x,y` (m); repeatable.
    #[arg(long = "test-position", value_parser = motion_switching::experiment::cli::parse_position)]
    test_positions: Vec<ShirtPosition>,
    /// Pattern of the demonstration shown in the GIF.
    #[arg(long, default_value = "pattern4")]
    gif_pattern: String,
    /// Label of the shirt position of the GIF.
    #[arg(long, default_value = "p12")]
    gif_position: String,
    /// Keep every n-th frame in the GIF.
    #[arg(long, default_value_t = 2)]
    gif_stride: usize,
    /// Scale factor of the GIF frames.
    #[arg(long, default_value_t = 2)]
    gif_scale: u32,
    /// Also export EIPL-style `.npy` files (`eipl_train/`, `eipl_test/`).
    #[arg(long)]
    eipl: bool,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let t_all = Instant::now();
    let config = world_config(&args)?;
    if args.gif_stride == 0 || args.gif_scale == 0 || args.gif_scale > 8 {
        bail!("--gif-stride must be >= 1 and --gif-scale 1 to 8");
    }
    let (train_positions, test_positions) = positions(&args)?;
    // Everything that can be checked is checked before the (seconds-long)
    // recording starts, so that a bad option writes nothing.
    let tasks = TaskSet::table_one();
    check_gif(&args, &tasks, &train_positions, &test_positions)?;
    if args.out.exists() && !args.out.is_dir() {
        bail!("--out {} exists and is not a directory", args.out.display());
    }

    let mut world = World::new(config.clone(), &train_positions[0])
        .with_context(|| format!("training position '{}'", train_positions[0].label))?;
    let (sets, judged) = record_sets(
        &mut world,
        &tasks,
        &train_positions,
        &test_positions,
        args.seed,
        FrameRecording::AsSeen,
        print_recording,
    )?;

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut files = write_datasets(&args, &sets, &tasks, &config)?;
    write_pictures(&args, &sets, &tasks, &mut files)?;
    let config_path = args.out.join("config.json");
    plot::atomic_write(
        &config_path,
        serde_json::to_string_pretty(&config)?.as_bytes(),
    )?;
    files.push(config_path);
    let summary = summary_json(
        &args,
        &train_positions,
        &test_positions,
        &sets,
        judged,
        &files,
        &t_all,
    );
    let summary_path = args.out.join("summary.json");
    plot::atomic_write(
        &summary_path,
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    println!(
        "{} of {} demonstrated subtasks match the nominal fold; wrote {} in {:.1} s",
        judged.successful,
        judged.total,
        summary_path.display(),
        t_all.elapsed().as_secs_f64()
    );
    if judged.successful != judged.total {
        bail!("some demonstrations do not match the nominal fold (see the warnings)");
    }
    Ok(())
}

/// One line per recorded demonstration.
fn print_recording(role: Role, rec: &SequenceRecord) {
    println!(
        "{:?} {} ({}) at {}: {} steps",
        role,
        rec.name,
        rec.order()
            .iter()
            .map(|s| s.name())
            .collect::<Vec<_>>()
            .join("-"),
        rec.position.label,
        rec.steps(),
    )
}

/// `summary.json`: positions, seeds, what was judged, the files written
/// and the time taken.
fn summary_json(
    args: &Args,
    train_positions: &[ShirtPosition],
    test_positions: &[ShirtPosition],
    sets: &[RecordedSet],
    judged: Judged,
    files: &[PathBuf],
    t_all: &Instant,
) -> serde_json::Value {
    json!({
        "seed": args.seed,
        "train_positions": train_positions,
        "test_positions": test_positions,
        "sequences": sets.iter().flat_map(|s| s.records.iter().map(move |r| json!({
            "role": format!("{:?}", s.role).to_lowercase(),
            "pattern": r.name,
            "order": r.order().iter().map(|s| s.name()).collect::<Vec<_>>(),
            "position": r.position.label,
            "seed": r.seed,
            "steps": r.steps(),
        }))).collect::<Vec<_>>(),
        "demonstrations_judged_successful": judged.successful,
        "demonstrations_judged": judged.total,
        "files": files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "wall_s": t_all.elapsed().as_secs_f64(),
    })
}

/// The cell's settings: `--config` or the defaults, with `--image-size`.
fn world_config(args: &Args) -> Result<WorldConfig> {
    let mut config: WorldConfig = match &args.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing the cell settings in {}", p.display()))?,
        None => WorldConfig::default(),
    };
    if let Some(s) = args.image_size {
        config.camera.width = s;
        config.camera.height = s;
    }
    config.validate()?;
    Ok(config)
}

/// The training and test positions: the options', or Table I's.
fn positions(args: &Args) -> Result<(Vec<ShirtPosition>, Vec<ShirtPosition>)> {
    let train_positions = if args.train_positions.is_empty() {
        training_positions()
    } else {
        args.train_positions.clone()
    };
    let test_positions = if args.test_positions.is_empty() {
        if args.train_positions.is_empty() {
            test_positions()
        } else {
            bail!("with --train-position, give the test positions too (--test-position)");
        }
    } else {
        args.test_positions.clone()
    };
    Ok((train_positions, test_positions))
}

/// Checks that the GIF's pattern exists and is recorded at its position.
fn check_gif(
    args: &Args,
    tasks: &TaskSet,
    train_positions: &[ShirtPosition],
    test_positions: &[ShirtPosition],
) -> Result<()> {
    let gif_role = tasks
        .pattern(&args.gif_pattern)
        .with_context(|| format!("--gif-pattern {}", args.gif_pattern))?
        .role;
    let gif_positions = match gif_role {
        Role::Train => train_positions,
        Role::Test => test_positions,
    };
    if !gif_positions.iter().any(|p| p.label == args.gif_position) {
        bail!(
            "--gif-position {}: {} is a {} pattern, recorded at the {} positions {}",
            args.gif_position,
            args.gif_pattern,
            role_name(gif_role),
            role_name(gif_role),
            gif_positions
                .iter()
                .map(|p| p.label.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}

/// Writes each set's dataset (and, with `--eipl`, its EIPL files); returns
/// the files written.
fn write_datasets(
    args: &Args,
    sets: &[RecordedSet],
    tasks: &TaskSet,
    config: &WorldConfig,
) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for set in sets {
        let dataset = build_dataset(set, tasks, config, "foldsim (examples/make_dataset.rs)")?;
        let name = role_name(set.role);
        let path = args.out.join(format!("{name}.safetensors"));
        dataset.save(&path)?;
        println!(
            "wrote {} ({} sequences x {} steps x {} channels, images {:?})",
            path.display(),
            dataset.len(),
            dataset.steps(),
            dataset.width(),
            dataset.images().map(|f| (f.count(), f.height(), f.width()))
        );
        files.push(path.clone());
        if args.eipl {
            let e = dataset.export_eipl(args.out.join(format!("eipl_{name}")), None)?;
            files.push(e.joints);
            files.extend(e.images);
            files.push(e.meta);
        }
    }
    Ok(files)
}

/// Writes the contact sheet and the GIF, adding them to `files`.
fn write_pictures(
    args: &Args,
    sets: &[RecordedSet],
    tasks: &TaskSet,
    files: &mut Vec<PathBuf>,
) -> Result<()> {
    let sheet = args.out.join("contact_sheet.png");
    contact_sheet(sets, &sheet)?;
    files.push(sheet.clone());
    println!("wrote {}", sheet.display());
    let rec = sets
        .iter()
        .flat_map(|s| &s.records)
        .find(|r| r.name == args.gif_pattern && r.position.label == args.gif_position)
        .with_context(|| {
            format!(
                "no recorded sequence of '{}' at position '{}' for the GIF",
                args.gif_pattern, args.gif_position
            )
        })?;
    let gif = args.out.join("demo.gif");
    write_gif(rec, tasks, args.gif_stride, args.gif_scale, &gif)?;
    files.push(gif.clone());
    println!("wrote {}", gif.display());
    Ok(())
}

/// `train` or `test`: the file name stem of a role's dataset.
fn role_name(role: Role) -> &'static str {
    match role {
        Role::Train => "train",
        Role::Test => "test",
    }
}

/// Camera frames at the start and end of every subtask: one row per
/// recorded sequence, two columns per subtask.
fn contact_sheet(sets: &[RecordedSet], path: &Path) -> Result<()> {
    let records: Vec<&SequenceRecord> = sets.iter().flat_map(|s| &s.records).collect();
    let first = records.first().context("no sequences were recorded")?;
    let (fw, fh) = (first.width as usize, first.height as usize);
    let cols = records.iter().map(|r| r.subtasks.len()).max().unwrap_or(0) * 2;
    let (left, top, gap) = (190usize, 30usize, 4usize);
    let width = left + cols * (fw + gap);
    let height = top + records.len() * (fh + gap);
    let mut buf = vec![255u8; width * height * 3];
    for (row, rec) in records.iter().enumerate() {
        let mut t0 = 0;
        for (k, s) in rec.subtasks.iter().enumerate() {
            for (j, t) in [t0, t0 + s.steps() - 1].into_iter().enumerate() {
                let frame = rec.frame(t).context("frames were recorded")?;
                let ox = left + (2 * k + j) * (fw + gap);
                let oy = top + row * (fh + gap);
                for y in 0..fh {
                    let dst = ((oy + y) * width + ox) * 3;
                    buf[dst..dst + fw * 3].copy_from_slice(&frame[y * fw * 3..(y + 1) * fw * 3]);
                }
            }
            t0 += s.steps();
        }
    }
    plot::init();
    {
        let root =
            BitMapBackend::with_buffer(&mut buf, (width as u32, height as u32)).into_drawing_area();
        let style = (plot::FONT, 15).into_font().color(&BLACK);
        for c in 0..cols {
            let label = format!("{} {}", c / 2 + 1, if c % 2 == 0 { "start" } else { "end" });
            let x = (left + c * (fw + gap) + 4) as i32;
            root.draw(&Text::new(label, (x, 8), style.clone()))
                .map_err(plot::err)?;
        }
        for (row, rec) in records.iter().enumerate() {
            let y = (top + row * (fh + gap) + fh / 2 - 16) as i32;
            let order = rec
                .order()
                .iter()
                .map(|s| s.name())
                .collect::<Vec<_>>()
                .join("-");
            root.draw(&Text::new(rec.name.clone(), (6, y), style.clone()))
                .map_err(plot::err)?;
            root.draw(&Text::new(
                format!("{order} @ {}", rec.position.label),
                (6, y + 18),
                style.clone(),
            ))
            .map_err(plot::err)?;
            for (k, s) in rec.subtasks.iter().enumerate() {
                let x = (left + 2 * k * (fw + gap) + 3) as i32;
                let yy = (top + row * (fh + gap) + 2) as i32;
                root.draw(&Text::new(
                    s.subtask.name().to_string(),
                    (x, yy),
                    (plot::FONT, 14).into_font().color(&WHITE),
                ))
                .map_err(plot::err)?;
            }
        }
        root.present().map_err(plot::err)?;
    }
    plot::write_png(path, width as u32, height as u32, &buf)
}

/// The head camera's view of one demonstrated sequence, every `stride`-th
/// step, scaled up, with the subtask and phase written in a strip below.
fn write_gif(
    rec: &SequenceRecord,
    tasks: &TaskSet,
    stride: usize,
    scale: u32,
    path: &Path,
) -> Result<()> {
    let schedule = tasks.schedule(&rec.name)?;
    let mut frames = Vec::new();
    for t in (0..rec.steps()).step_by(stride) {
        let frame = rec.frame(t).context("frames were recorded")?;
        let at = schedule.at(t)?;
        let phase = match at.cue() {
            Some(c) => format!("instruction: {}", c.instruction),
            None if at.phase == sequencer::Phase::Instruction => "instruction phase".into(),
            None => "behaviour".into(),
        };
        frames.push((frame, format!("{} {} | {phase}", rec.name, at.subtask)));
    }
    // The paper's control period is 0.15 s per step.
    plot::write_gif(
        path,
        rec.width,
        rec.height,
        scale,
        (150 * stride) as u32,
        frames,
    )
}
