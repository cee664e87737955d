//! The experiment's figures (after the paper's Figs. 4-6), drawn with
//! [`crate::plot`].

use std::path::Path;

use anyhow::Result;
use plotters::prelude::*;

use crate::dynamics::Segment;
use crate::plot::{self, color, err, FONT};

const NAMES: [&str; 3] = ["Right", "Left", "Up"];

fn range(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let pad = ((hi - lo) * 0.08).max(1e-6);
    (lo - pad)..(hi + pad)
}

/// Generated against reference channels over one trial, one panel per
/// channel (normalised units), with instruction phases shaded.
pub fn channels(
    path: &Path,
    title: &str,
    names: &[String],
    generated: &[Vec<f32>],
    reference: &[Vec<f32>],
    segments: &[Segment],
) -> Result<()> {
    let n = names.len();
    let cols = 4;
    let rows = n.div_ceil(cols);
    plot::png(path, 1600, 260 * rows as u32 + 60, |root| {
        let (head, body) = root.split_vertically(50);
        head.draw(&Text::new(title.to_string(), (20, 12), (FONT, 26)))
            .map_err(err)?;
        let panels = body.split_evenly((rows, cols));
        let len = reference.len().max(generated.len());
        for (c, panel) in panels.iter().enumerate().take(n) {
            let mut chart = ChartBuilder::on(panel)
                .caption(&names[c], (FONT, 16))
                .margin(6)
                .x_label_area_size(22)
                .y_label_area_size(36)
                .build_cartesian_2d(0..len, 0.0..1.0)
                .map_err(err)?;
            chart
                .configure_mesh()
                .disable_mesh()
                .label_style((FONT, 11))
                .draw()
                .map_err(err)?;
            for s in segments {
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(s.start, 0.0), (s.behaviour, 1.0)],
                        RGBColor(235, 235, 235).filled(),
                    )))
                    .map_err(err)?;
            }
            let r: Vec<(usize, f64)> = reference
                .iter()
                .enumerate()
                .map(|(t, v)| (t, v[c] as f64))
                .collect();
            let g: Vec<(usize, f64)> = generated
                .iter()
                .enumerate()
                .map(|(t, v)| (t, v[c] as f64))
                .collect();
            chart
                .draw_series(LineSeries::new(r, color(7).stroke_width(3)))
                .map_err(err)?;
            chart
                .draw_series(LineSeries::new(g, color(3).stroke_width(1)))
                .map_err(err)?;
        }
        Ok(())
    })
}

/// The Cf (or Cs) trajectory of one trial in PCA space: PC1-PC3 against
/// time with instruction phases shaded and onsets marked, and the PC1-PC2
/// plane coloured by subtask.
pub fn pca_trajectory(
    path: &Path,
    group: &str,
    traj: &[Vec<f64>],
    ratio: &[f64],
    segments: &[Segment],
) -> Result<()> {
    plot::png(path, 1600, 700, |root| {
        let (left, right) = root.split_horizontally(1000);
        let k = traj.first().map_or(0, |p| p.len()).min(3);
        pca_over_time(&left, group, traj, ratio, segments, k)?;
        if k >= 2 {
            pca_plane(&right, group, traj, ratio, segments)?;
        }
        Ok(())
    })
}

/// The first `k` principal components against the step, the instruction
/// phases shaded and the onsets dashed.
fn pca_over_time(
    left: &Area<'_>,
    group: &str,
    traj: &[Vec<f64>],
    ratio: &[f64],
    segments: &[Segment],
    k: usize,
) -> Result<()> {
    let yr = range(traj.iter().flat_map(|p| p.iter().take(k).copied()));
    let mut chart = ChartBuilder::on(left)
        .caption(
            format!(
                "{group} in PCA space over a test trial (grey: instruction phases, dashed: onsets)"
            ),
            (FONT, 20),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(0..traj.len(), yr.clone())
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("step")
        .label_style((FONT, 13))
        .draw()
        .map_err(err)?;
    for s in segments {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(s.start, yr.start), (s.behaviour, yr.end)],
                RGBColor(230, 230, 230).filled(),
            )))
            .map_err(err)?;
        chart
            .draw_series(DashedLineSeries::new(
                vec![(s.onset, yr.start), (s.onset, yr.end)],
                6,
                4,
                BLACK.stroke_width(1),
            ))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Text::new(
                format!(
                    "{} ({})",
                    s.subtask,
                    NAMES.get(s.instruction).unwrap_or(&"?")
                ),
                (s.behaviour + 4, yr.end - (yr.end - yr.start) * 0.06),
                (FONT, 16),
            )))
            .map_err(err)?;
    }
    for c in 0..k {
        let line: Vec<(usize, f64)> = traj.iter().enumerate().map(|(t, p)| (t, p[c])).collect();
        chart
            .draw_series(LineSeries::new(line, color(c).stroke_width(2)))
            .map_err(err)?
            .label(format!(
                "PC{} ({:.0}%)",
                c + 1,
                100.0 * ratio.get(c).copied().unwrap_or(0.0)
            ))
            .legend(move |(x, y)| {
                PathElement::new([(x, y), (x + 20, y)], color(c).stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    Ok(())
}

/// The trajectory in the PC1-PC2 plane, by subtask, each instruction
/// phase's end marked.
fn pca_plane(
    right: &Area<'_>,
    group: &str,
    traj: &[Vec<f64>],
    ratio: &[f64],
    segments: &[Segment],
) -> Result<()> {
    let mut plane = ChartBuilder::on(right)
        .caption(format!("{group}: PC1-PC2"), (FONT, 20))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(
            range(traj.iter().map(|p| p[0])),
            range(traj.iter().map(|p| p[1])),
        )
        .map_err(err)?;
    plane
        .configure_mesh()
        .disable_mesh()
        .x_desc(format!("PC1 ({:.0}%)", 100.0 * ratio[0]))
        .y_desc(format!("PC2 ({:.0}%)", 100.0 * ratio[1]))
        .label_style((FONT, 13))
        .draw()
        .map_err(err)?;
    for (i, s) in segments.iter().enumerate() {
        let seg: Vec<(f64, f64)> = traj[s.start..s.end.min(traj.len())]
            .iter()
            .map(|p| (p[0], p[1]))
            .collect();
        plane
            .draw_series(LineSeries::new(seg, color(i).stroke_width(2)))
            .map_err(err)?
            .label(format!("{} ({})", s.subtask, i + 1))
            .legend(move |(x, y)| {
                PathElement::new([(x, y), (x + 20, y)], color(i).stroke_width(2))
            });
        if let Some(p) = traj.get(s.behaviour - 1) {
            plane
                .draw_series(std::iter::once(Circle::new(
                    (p[0], p[1]),
                    5,
                    BLACK.filled(),
                )))
                .map_err(err)?;
        }
    }
    plane
        .configure_series_labels()
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    Ok(())
}

/// A drawing area of a figure.
type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// One scatter panel of labelled points in PCA space.
pub struct Scatter<'a> {
    /// Panel title.
    pub title: String,
    /// 2-D points.
    pub points: &'a [Vec<f64>],
    /// Label per point.
    pub labels: &'a [usize],
    /// Label names.
    pub names: &'a [String],
    /// Explained-variance ratios of the two axes.
    pub ratio: [f64; 2],
}

/// Side-by-side scatter plots (the paper's Fig. 6: per-subtask mean Cf and
/// Cs in PCA space).
pub fn scatters(path: &Path, panels: &[Scatter<'_>]) -> Result<()> {
    plot::png(path, 700 * panels.len() as u32, 650, |root| {
        let areas = root.split_evenly((1, panels.len()));
        for (area, p) in areas.iter().zip(panels) {
            let mut chart = ChartBuilder::on(area)
                .caption(&p.title, (FONT, 20))
                .margin(12)
                .x_label_area_size(30)
                .y_label_area_size(50)
                .build_cartesian_2d(
                    range(p.points.iter().map(|q| q[0])),
                    range(p.points.iter().map(|q| q[1])),
                )
                .map_err(err)?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_desc(format!("PC1 ({:.0}%)", 100.0 * p.ratio[0]))
                .y_desc(format!("PC2 ({:.0}%)", 100.0 * p.ratio[1]))
                .label_style((FONT, 13))
                .draw()
                .map_err(err)?;
            for (l, name) in p.names.iter().enumerate() {
                let pts: Vec<(f64, f64)> = p
                    .points
                    .iter()
                    .zip(p.labels)
                    .filter(|(_, &m)| m == l)
                    .map(|(q, _)| (q[0], q[1]))
                    .collect();
                chart
                    .draw_series(
                        pts.into_iter()
                            .map(|q| Circle::new(q, 6, color(l).filled())),
                    )
                    .map_err(err)?
                    .label(name.clone())
                    .legend(move |(x, y)| Circle::new((x + 10, y), 6, color(l).filled()));
            }
            chart
                .configure_series_labels()
                .label_font((FONT, 14))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(err)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let segs = vec![
            Segment {
                subtask: "B".into(),
                instruction: 1,
                start: 0,
                onset: 3,
                behaviour: 10,
                end: 40,
            },
            Segment {
                subtask: "A".into(),
                instruction: 0,
                start: 40,
                onset: 43,
                behaviour: 50,
                end: 80,
            },
        ];
        let traj: Vec<Vec<f64>> = (0..80)
            .map(|t| vec![(t as f64 * 0.1).sin(), (t as f64 * 0.07).cos(), 0.1])
            .collect();
        pca_trajectory(
            &dir.path().join("a.png"),
            "Cf",
            &traj,
            &[0.6, 0.3, 0.1],
            &segs,
        )
        .unwrap();
        let g: Vec<Vec<f32>> = (0..80)
            .map(|t| vec![0.5 + 0.3 * (t as f32 * 0.1).sin(); 2])
            .collect();
        channels(
            &dir.path().join("b.png"),
            "joints",
            &["j0".into(), "j1".into()],
            &g,
            &g,
            &segs,
        )
        .unwrap();
        let pts = vec![vec![0.0, 1.0], vec![1.0, 0.0], vec![0.5, 0.5]];
        let names = vec!["x".to_string(), "y".to_string()];
        scatters(
            &dir.path().join("c.png"),
            &[Scatter {
                title: "t".into(),
                points: &pts,
                labels: &[0, 1, 1],
                names: &names,
                ratio: [0.7, 0.2],
            }],
        )
        .unwrap();
        for f in ["a.png", "b.png", "c.png"] {
            assert!(std::fs::metadata(dir.path().join(f)).unwrap().len() > 1000);
        }
    }
}
