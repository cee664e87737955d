//! The paper's idea in miniature, in under a minute: an MTRNN learns three
//! drawing motions ("subtasks" A, B, C: Lissajous petals that start and end
//! at a home point), each started by a one-hot instruction given during an
//! instruction phase at home. It is trained on three two-subtask orders and
//! then, in closed loop, asked for an order it never saw (B-A-C).
//!
//! ```text
//! cargo run --release --example lissajous -- --out runs/lissajous
//! ```
//!
//! Writes `lissajous.png` (targets against closed-loop outputs, and the Cs
//! trajectory in PCA space), `model.safetensors`, `loss.csv` and
//! `report.json` to the output directory.

use std::f64::consts::PI;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use motion_switching::plot;
use mtrnn::{
    pca_group, ChannelGroup, InitialState, MixSchedule, Mtrnn, MtrnnConfig, Optimizer, Sequence,
    TrainConfig, Trainer,
};
use plotters::prelude::*;

/// Command-line options.
#[derive(Parser, Debug)]
#[command(about = "Train an MTRNN on instruction-switched Lissajous motions and draw the result")]
struct Args {
    /// Output directory.
    #[arg(long, default_value = "runs/lissajous")]
    out: PathBuf,
    /// Training epochs.
    #[arg(long, default_value_t = 3000)]
    epochs: usize,
    /// Seed for weights, noise and batching.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Fast-context neurons.
    #[arg(long, default_value_t = 40)]
    cf: usize,
    /// Slow-context neurons.
    #[arg(long, default_value_t = 10)]
    cs: usize,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

const BEHAVIOUR: usize = 60;
const PULSE: usize = 5;
const HOLD: usize = 5;
/// Petal frequencies (x, y) of subtasks A, B, C.
const FIGURES: [(f64, f64); 3] = [(1.0, 1.0), (1.0, 2.0), (2.0, 3.0)];
const NAMES: [&str; 3] = ["A", "B", "C"];

/// Appends one subtask: wait `wait` steps at home, instruction `k` for
/// PULSE steps, hold HOLD steps, then BEHAVIOUR steps of petal `k`.
fn subtask(k: usize, wait: usize, rows: &mut Vec<[f64; 5]>) {
    let phase = wait + PULSE + HOLD;
    for t in 0..phase + BEHAVIOUR {
        let mut row = [0.5, 0.5, 0.0, 0.0, 0.0];
        if (wait..wait + PULSE).contains(&t) {
            row[2 + k] = 1.0;
        }
        if t >= phase {
            let s = (t - phase) as f64 / BEHAVIOUR as f64;
            let (a, b) = FIGURES[k];
            let env = 0.35 * (PI * s).sin();
            row[0] += env * (2.0 * PI * a * s).cos() * (PI * s).sin();
            row[1] += env * (2.0 * PI * b * s).sin();
        }
        rows.push(row);
    }
}

/// Behaviour-phase spans `(start, end)` of a sequence's subtasks.
type Spans = Vec<(usize, usize)>;

/// A sequence of (subtask, wait) pairs, with its behaviour-phase spans.
fn pattern(steps: &[(usize, usize)]) -> Result<(Sequence<f64>, Spans)> {
    let mut rows = Vec::new();
    let mut spans = Vec::new();
    for &(k, wait) in steps {
        let start = rows.len() + wait + PULSE + HOLD;
        subtask(k, wait, &mut rows);
        spans.push((start, rows.len()));
    }
    Ok((Sequence::from_rows(&rows)?, spans))
}

fn main() -> Result<()> {
    let args = Args::parse();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let started = Instant::now();

    let train_orders: [&[(usize, usize)]; 3] =
        [&[(0, 8), (1, 20)], &[(1, 14), (2, 8)], &[(2, 20), (0, 14)]];
    let train: Vec<Sequence<f64>> = train_orders
        .iter()
        .map(|o| pattern(o).map(|p| p.0))
        .collect::<Result<_>>()?;
    let test_order = [(1, 14), (0, 8), (2, 20)];
    let (test, test_spans) = pattern(&test_order)?;

    let (model, report) = train_model(&args, &train)?;
    let final_loss = report.history.last().map_or(f64::NAN, |s| s.train_loss);
    println!(
        "trained {} epochs in {:.1} s, final loss {final_loss:.2e}",
        report.epochs_completed, report.seconds
    );
    model.save(args.out.join("model.safetensors"))?;

    // Closed loop: xy fed back, instructions from the script.
    let mix = MixSchedule::closed_loop(&["instruction"]);
    let mut results = Vec::new();
    for (i, seq) in train.iter().enumerate() {
        let g = model.generate(&InitialState::Learned(0), seq, &mix)?;
        let mse = g.mse(seq, 0..2)?;
        println!("training order {i}: closed-loop xy MSE {mse:.2e}");
        results.push((format!("train{i}"), mse));
    }
    let gen = model.generate(&InitialState::Learned(0), &test, &mix)?;
    let test_mse = gen.mse(&test, 0..2)?;
    println!("untrained order B-A-C: closed-loop xy MSE {test_mse:.2e}");
    results.push(("test B-A-C".into(), test_mse));

    // Cs in PCA space over the test run.
    let pca = pca_group(std::slice::from_ref(&gen), "Cs", 2)?;
    draw(&args, &test, &gen, &test_spans, &test_order, &pca)?;

    let json = serde_json::json!({
        "epochs": report.epochs_completed,
        "train_seconds": report.seconds,
        "final_train_loss": final_loss,
        "closed_loop_xy_mse": results.iter().map(|(n, m)| (n.clone(), *m)).collect::<std::collections::BTreeMap<_, _>>(),
        "cs_pca_explained_variance_ratio": pca.pca.explained_variance_ratio,
        "wall_s": started.elapsed().as_secs_f64(),
    });
    plot::atomic_write(
        &args.out.join("report.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    println!(
        "wrote {} in {:.1} s",
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The MTRNN (5 IO: x, y and three instruction channels) trained on the
/// three training orders, logging its loss to `loss.csv`.
fn train_model(args: &Args, train: &[Sequence<f64>]) -> Result<(Mtrnn<f64>, mtrnn::TrainReport)> {
    let config =
        MtrnnConfig::three_level(5, args.cf, args.cs, 1.0, 4.0, 30.0).with_io_channels(vec![
            ChannelGroup::new("xy", 2),
            ChannelGroup::new("instruction", 3),
        ]);
    let model = Mtrnn::<f64>::new(config, args.seed)?;
    let train_cfg = TrainConfig {
        epochs: args.epochs,
        optimizer: Optimizer::adam(0.01),
        clip_grad_norm: Some(1.0),
        input_noise_std: 0.01,
        noise_groups: vec!["xy".into()],
        // Instructions are external: predicting when they come would make
        // the network keep time instead of resting in the instruction phase.
        loss_weights: vec![("instruction".into(), 0.0)],
        mix: MixSchedule::constant(0.9, &[]).with_external(&["instruction"]),
        seed: args.seed,
        progress: !args.quiet,
        log_csv: Some(args.out.join("loss.csv")),
        ..Default::default()
    };
    // A fresh log for a fresh run.
    let _ = std::fs::remove_file(args.out.join("loss.csv"));
    let mut trainer = Trainer::new(model, train_cfg)?;
    let report = trainer.fit(train, None)?;
    Ok((trainer.into_model(), report))
}

fn draw(
    args: &Args,
    test: &Sequence<f64>,
    gen: &mtrnn::Generation<f64>,
    spans: &[(usize, usize)],
    order: &[(usize, usize)],
    pca: &mtrnn::GroupPca,
) -> Result<()> {
    let path = args.out.join("lissajous.png");
    plot::png(&path, 1500, 900, |root| {
        let (top, bottom) = root.split_vertically(450);
        let panels = top.split_evenly((1, 3));
        for (p, (&span, &(k, _))) in panels.iter().zip(spans.iter().zip(order)) {
            draw_subtask(p, test, gen, span, k)?;
        }
        let (left, right) = bottom.split_horizontally(1000);
        draw_sequence(&left, test, gen, spans)?;
        draw_cs(&right, spans, order, pca)
    })?;
    println!("wrote {}", path.display());
    Ok(())
}

/// A drawing area of the figure.
type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// One subtask's closed-loop (x, y) against its target.
fn draw_subtask(
    p: &Area<'_>,
    test: &Sequence<f64>,
    gen: &mtrnn::Generation<f64>,
    (start, end): (usize, usize),
    k: usize,
) -> Result<()> {
    let mut chart = ChartBuilder::on(p)
        .caption(
            format!("subtask {} (closed loop)", NAMES[k]),
            (plot::FONT, 22),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(0.0..1.0, 0.0..1.0)
        .map_err(plot::err)?;
    chart
        .configure_mesh()
        .x_desc("x")
        .y_desc("y")
        .label_style((plot::FONT, 14))
        .draw()
        .map_err(plot::err)?;
    let target: Vec<(f64, f64)> = (start..end)
        .map(|t| (test.row(t)[0], test.row(t)[1]))
        .collect();
    let out: Vec<(f64, f64)> = (start..end)
        .filter_map(|t| gen.prediction(t).map(|p| (p[0], p[1])))
        .collect();
    chart
        .draw_series(LineSeries::new(target, plot::color(7).stroke_width(3)))
        .map_err(plot::err)?
        .label("target")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], plot::color(7).stroke_width(3)));
    chart
        .draw_series(LineSeries::new(out, plot::color(k).stroke_width(2)))
        .map_err(plot::err)?
        .label("generated")
        .legend(move |(x, y)| {
            PathElement::new([(x, y), (x + 20, y)], plot::color(k).stroke_width(2))
        });
    chart
        .configure_series_labels()
        .label_font((plot::FONT, 14))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(plot::err)?;
    Ok(())
}

/// The whole untrained sequence: targets in grey, outputs in colour, the
/// subtasks shaded.
fn draw_sequence(
    left: &Area<'_>,
    test: &Sequence<f64>,
    gen: &mtrnn::Generation<f64>,
    spans: &[(usize, usize)],
) -> Result<()> {
    let len = test.len();
    let mut chart = ChartBuilder::on(left)
        .caption(
            "untrained order B-A-C: target (grey) and closed-loop output",
            (plot::FONT, 22),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(0..len, 0.0..1.0)
        .map_err(plot::err)?;
    chart
        .configure_mesh()
        .x_desc("step")
        .label_style((plot::FONT, 14))
        .draw()
        .map_err(plot::err)?;
    for &(s, e) in spans {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(s, 0.0), (e, 1.0)],
                RGBColor(240, 240, 240).filled(),
            )))
            .map_err(plot::err)?;
    }
    for c in 0..5 {
        let target: Vec<(usize, f64)> = (0..len).map(|t| (t, test.row(t)[c])).collect();
        chart
            .draw_series(LineSeries::new(target, plot::color(7).mix(0.6)))
            .map_err(plot::err)?;
    }
    for c in 0..2 {
        let out: Vec<(usize, f64)> = (1..len)
            .filter_map(|t| gen.prediction(t).map(|p| (t, p[c])))
            .collect();
        chart
            .draw_series(LineSeries::new(out, plot::color(c).stroke_width(2)))
            .map_err(plot::err)?;
    }
    Ok(())
}

/// The Cs trajectory in its first two principal components, by subtask.
fn draw_cs(
    right: &Area<'_>,
    spans: &[(usize, usize)],
    order: &[(usize, usize)],
    pca: &mtrnn::GroupPca,
) -> Result<()> {
    let traj = &pca.trajectories[0];
    let (mut lo0, mut hi0, mut lo1, mut hi1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in traj {
        lo0 = lo0.min(p[0]);
        hi0 = hi0.max(p[0]);
        lo1 = lo1.min(p[1]);
        hi1 = hi1.max(p[1]);
    }
    let pad = |lo: f64, hi: f64| {
        let d = (hi - lo).max(1e-6) * 0.08;
        (lo - d)..(hi + d)
    };
    let r = &pca.pca.explained_variance_ratio;
    let mut chart = ChartBuilder::on(right)
        .caption("Cs, PCA", (plot::FONT, 22))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(pad(lo0, hi0), pad(lo1, hi1))
        .map_err(plot::err)?;
    chart
        .configure_mesh()
        .x_desc(format!("PC1 ({:.0}%)", 100.0 * r[0]))
        .y_desc(format!("PC2 ({:.0}%)", 100.0 * r[1]))
        .label_style((plot::FONT, 12))
        .draw()
        .map_err(plot::err)?;
    let mut prev = 0;
    for (i, (&(_, end), &(k, _))) in spans.iter().zip(order).enumerate() {
        let seg: Vec<(f64, f64)> = traj[prev..end.min(traj.len())]
            .iter()
            .map(|p| (p[0], p[1]))
            .collect();
        chart
            .draw_series(LineSeries::new(seg, plot::color(k).stroke_width(2)))
            .map_err(plot::err)?
            .label(format!("{} ({})", NAMES[k], i + 1))
            .legend(move |(x, y)| {
                PathElement::new([(x, y), (x + 20, y)], plot::color(k).stroke_width(2))
            });
        prev = end;
    }
    chart
        .configure_series_labels()
        .label_font((plot::FONT, 14))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(plot::err)?;
    Ok(())
}
