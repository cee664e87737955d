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
//! EIPL-style `.npy` files.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Parser;
use foldsim::record::{record_sequence, SequenceRecord};
use foldsim::{
    test_positions, training_positions, DatasetPlan, Judge, RecordOptions, ShirtPosition, Subtask,
    SuccessCriteria, World, WorldConfig,
};
use motion_switching::plot;
use plotters::prelude::*;
use sequencer::{
    ChannelLayout, DatasetBuilder, Frames, ObjectPosition, Pattern, Recording, Role, SequenceMeta,
    TaskSet,
};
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
    #[arg(long = "train-position", value_parser = parse_position)]
    train_positions: Vec<ShirtPosition>,
    /// A test shirt position, `label:x,y` or `x,y` (m); repeatable.
    #[arg(long = "test-position", value_parser = parse_position)]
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

fn parse_position(s: &str) -> Result<ShirtPosition, String> {
    let (label, xy) = match s.split_once(':') {
        Some((l, r)) => (l.trim().to_owned(), r),
        None => (String::new(), s),
    };
    let v: Vec<f64> = xy
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("'{s}': {e} (expected label:x,y or x,y in metres)"))?;
    if v.len() != 2 {
        return Err(format!(
            "'{s}': expected two numbers x,y (m), got {}",
            v.len()
        ));
    }
    let label = if label.is_empty() {
        format!("({:.3},{:.3})", v[0], v[1])
    } else {
        label
    };
    Ok(ShirtPosition::new(label, v[0], v[1]))
}

/// A pattern's subtask names as foldsim subtasks.
fn subtasks_of(pattern: &Pattern) -> Result<Vec<Subtask>> {
    pattern
        .subtask_names()
        .iter()
        .map(|n| {
            n.parse::<Subtask>()
                .with_context(|| format!("pattern '{}' cannot be simulated", pattern.name))
        })
        .collect()
}

/// One recorded sequence as sequencer recordings (whole subtasks).
fn recordings(rec: &SequenceRecord) -> Result<Vec<Recording>> {
    let (w, h) = (rec.width as usize, rec.height as usize);
    rec.subtasks
        .iter()
        .map(|s| {
            let n = s.steps();
            let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            let mut r = Recording::new(s.subtask.name(), n)
                .with_group(ChannelLayout::JOINTS, 12, f32s(&s.joints))?
                .with_group(ChannelLayout::GRIPPERS, 2, f32s(&s.grippers))?;
            if let Some(px) = &s.frames {
                r = r.with_frames(Frames::new(n, h, w, px.clone())?)?;
            }
            Ok(r)
        })
        .collect()
}

struct Set {
    role: Role,
    records: Vec<SequenceRecord>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let t_all = Instant::now();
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
    if args.gif_stride == 0 || args.gif_scale == 0 || args.gif_scale > 8 {
        bail!("--gif-stride must be >= 1 and --gif-scale 1 to 8");
    }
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

    let tasks = TaskSet::table_one();
    let mut world = World::new(config.clone(), &train_positions[0])
        .with_context(|| format!("training position '{}'", train_positions[0].label))?;
    for p in train_positions.iter().chain(&test_positions) {
        world
            .demonstrator()
            .check_position(p)
            .with_context(|| format!("shirt position '{}'", p.label))?;
    }
    let mut judge = Judge::for_world(&world, SuccessCriteria::default())?;

    let mut sets = Vec::new();
    let mut judged = (0usize, 0usize);
    let layout = ChannelLayout::nextage().without(&[ChannelLayout::IMAGE])?;
    for (role, positions, seed) in [
        (Role::Train, &train_positions, args.seed),
        (
            Role::Test,
            &test_positions,
            foldsim::record::mix_seed(args.seed, 0x7e57),
        ),
    ] {
        let patterns: Vec<(String, Vec<Subtask>)> = tasks
            .patterns_with_role(role)
            .map(|p| Ok((p.name.clone(), subtasks_of(p)?)))
            .collect::<Result<_>>()?;
        let plan = DatasetPlan::cross(&patterns, positions, seed);
        let mut records = Vec::new();
        for spec in &plan.sequences {
            let schedule = tasks.schedule(&spec.name)?;
            let seg = &schedule.segments()[0];
            if seg.behaviour_steps != config.demo.behaviour_steps {
                bail!(
                    "pattern '{}' has {}-step behaviour phases but the demonstrator makes {}",
                    spec.name,
                    seg.behaviour_steps,
                    config.demo.behaviour_steps
                );
            }
            let options = RecordOptions {
                instruction_steps: seg.instruction_steps,
                frames: true,
            };
            let t = Instant::now();
            let rec = record_sequence(
                &mut world,
                &spec.name,
                &spec.subtasks,
                &spec.position,
                spec.seed,
                &options,
            )?;
            for s in &rec.subtasks {
                let v = judge.subtask(s.subtask, &s.start, &s.end)?;
                judged.0 += v.success as usize;
                judged.1 += 1;
                if !v.success {
                    eprintln!(
                        "warning: {} at {} subtask {}: {}",
                        spec.name,
                        spec.position.label,
                        s.subtask,
                        v.reason.unwrap_or_default()
                    );
                }
            }
            println!(
                "{:?} {} ({}) at {}: {} steps in {:.2} s",
                role,
                spec.name,
                rec.order()
                    .iter()
                    .map(|s| s.name())
                    .collect::<Vec<_>>()
                    .join("-"),
                spec.position.label,
                rec.steps(),
                t.elapsed().as_secs_f64()
            );
            records.push(rec);
        }
        sets.push(Set { role, records });
    }

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut files = Vec::new();
    for set in &sets {
        let mut builder = DatasetBuilder::new(layout.clone());
        builder
            .attribute("generator", json!("foldsim (examples/make_dataset.rs)"))
            .attribute("world_config", serde_json::to_value(&config)?)
            .attribute(
                "image_size",
                json!([config.camera.height, config.camera.width]),
            );
        for rec in &set.records {
            let meta = SequenceMeta::new(tasks.schedule(&rec.name)?)
                .with_role(set.role)
                .with_position(ObjectPosition {
                    label: rec.position.label.clone(),
                    x: rec.position.x,
                    y: rec.position.y,
                    yaw: rec.position.yaw,
                })
                .with_seed(rec.seed);
            builder.push(meta, &recordings(rec)?)?;
        }
        let dataset = builder.build()?;
        let name = match set.role {
            Role::Train => "train",
            Role::Test => "test",
        };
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

    let sheet = args.out.join("contact_sheet.png");
    contact_sheet(&sets, &sheet)?;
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
    write_gif(rec, &tasks, args.gif_stride, args.gif_scale, &gif)?;
    files.push(gif.clone());
    println!("wrote {}", gif.display());

    let config_path = args.out.join("config.json");
    plot::atomic_write(
        &config_path,
        serde_json::to_string_pretty(&config)?.as_bytes(),
    )?;
    files.push(config_path);
    let summary = json!({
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
        "demonstrations_judged_successful": judged.0,
        "demonstrations_judged": judged.1,
        "files": files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "wall_s": t_all.elapsed().as_secs_f64(),
    });
    let summary_path = args.out.join("summary.json");
    plot::atomic_write(
        &summary_path,
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    println!(
        "{} of {} demonstrated subtasks match the nominal fold; wrote {} in {:.1} s",
        judged.0,
        judged.1,
        summary_path.display(),
        t_all.elapsed().as_secs_f64()
    );
    if judged.0 != judged.1 {
        bail!("some demonstrations do not match the nominal fold (see the warnings)");
    }
    Ok(())
}

/// Camera frames at the start and end of every subtask: one row per
/// recorded sequence, two columns per subtask.
fn contact_sheet(sets: &[Set], path: &Path) -> Result<()> {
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
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame, RgbaImage};
    let schedule = tasks.schedule(&rec.name)?;
    let (fw, fh) = (rec.width, rec.height);
    let (w, h) = (fw * scale, fh * scale);
    let strip = 22u32;
    let mut bytes = Vec::new();
    {
        let mut enc = GifEncoder::new_with_speed(&mut bytes, 10);
        enc.set_repeat(Repeat::Infinite)?;
        plot::init();
        for t in (0..rec.steps()).step_by(stride) {
            let frame = rec.frame(t).context("frames were recorded")?;
            let mut rgb = vec![255u8; (w * (h + strip) * 3) as usize];
            for y in 0..h {
                for x in 0..w {
                    let s = ((y / scale * fw + x / scale) * 3) as usize;
                    let d = ((y * w + x) * 3) as usize;
                    rgb[d..d + 3].copy_from_slice(&frame[s..s + 3]);
                }
            }
            let at = schedule.at(t)?;
            let phase = match at.cue() {
                Some(c) => format!("instruction: {}", c.instruction),
                None if at.phase == sequencer::Phase::Instruction => "instruction phase".into(),
                None => "behaviour".into(),
            };
            {
                let root = BitMapBackend::with_buffer(&mut rgb, (w, h + strip)).into_drawing_area();
                root.draw(&Text::new(
                    format!("{} {} | {phase}", rec.name, at.subtask),
                    (4, h as i32 + 3),
                    (plot::FONT, 14).into_font().color(&BLACK),
                ))
                .map_err(plot::err)?;
                root.present().map_err(plot::err)?;
            }
            let mut rgba = RgbaImage::new(w, h + strip);
            for (p, c) in rgba.pixels_mut().zip(rgb.chunks_exact(3)) {
                *p = image::Rgba([c[0], c[1], c[2], 255]);
            }
            // The paper's control period is 0.15 s per step.
            let ms = (150 * stride) as u32;
            enc.encode_frame(Frame::from_parts(
                rgba,
                0,
                0,
                Delay::from_numer_denom_ms(ms, 1),
            ))?;
        }
    }
    plot::atomic_write(path, &bytes)
}
