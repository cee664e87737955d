//! Measures for the internal dynamics: how well context states cluster by a
//! label (instruction, subtask), and how tight a set of states is (the
//! point-attractor check at the end of instruction phases).
//!
//! Points are rows of equal dimension (activations, or PCA projections).

use crate::error::{MtrnnError, Result};

fn check(points: &[Vec<f64>], labels: Option<&[usize]>) -> Result<usize> {
    let d = points.first().map_or(0, |p| p.len());
    if points.is_empty() || d == 0 {
        return Err(MtrnnError::Invalid("no points to analyse".into()));
    }
    if let Some(l) = labels {
        if l.len() != points.len() {
            return Err(MtrnnError::Shape {
                what: "labels".into(),
                expected: points.len().to_string(),
                got: l.len().to_string(),
            });
        }
    }
    for (i, p) in points.iter().enumerate() {
        if p.len() != d {
            return Err(MtrnnError::Shape {
                what: format!("point {i}"),
                expected: format!("{d} dimensions"),
                got: format!("{} dimensions", p.len()),
            });
        }
        crate::error::check_finite(p, &format!("point {i}"))?;
    }
    Ok(d)
}

fn dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// The mean of a set of points.
pub fn centroid(points: &[Vec<f64>]) -> Result<Vec<f64>> {
    let d = check(points, None)?;
    let mut c = vec![0.0; d];
    for p in points {
        for (ci, x) in c.iter_mut().zip(p) {
            *ci += x;
        }
    }
    c.iter_mut().for_each(|v| *v /= points.len() as f64);
    Ok(c)
}

/// The largest Euclidean distance of any point from the centroid: the
/// radius of the smallest centroid-centred ball holding every point.
pub fn radius(points: &[Vec<f64>]) -> Result<f64> {
    let c = centroid(points)?;
    Ok(points.iter().map(|p| dist(p, &c)).fold(0.0, f64::max))
}

/// Leave-one-out nearest-centroid accuracy: each point is classified by the
/// nearest class centroid computed without it. 1.0 means every point is
/// closer to its own class than to any other. Classes with a single point
/// count as misclassified (no centroid remains without it).
pub fn nearest_centroid_accuracy(points: &[Vec<f64>], labels: &[usize]) -> Result<f64> {
    let d = check(points, Some(labels))?;
    let k = labels.iter().max().map_or(0, |m| m + 1);
    let mut sums = vec![vec![0.0; d]; k];
    let mut counts = vec![0usize; k];
    for (p, &l) in points.iter().zip(labels) {
        for (s, x) in sums[l].iter_mut().zip(p) {
            *s += x;
        }
        counts[l] += 1;
    }
    if counts.iter().filter(|&&c| c > 0).count() < 2 {
        return Err(MtrnnError::Invalid(
            "nearest-centroid accuracy needs at least two classes".into(),
        ));
    }
    let mut correct = 0;
    for (p, &l) in points.iter().zip(labels) {
        let mut best = (f64::INFINITY, usize::MAX);
        for c in 0..k {
            let n = counts[c] - usize::from(c == l);
            if n == 0 {
                continue;
            }
            let cen: Vec<f64> = sums[c]
                .iter()
                .zip(p)
                .map(|(s, x)| {
                    if c == l {
                        (s - x) / n as f64
                    } else {
                        s / n as f64
                    }
                })
                .collect();
            let dd = dist(p, &cen);
            if dd < best.0 {
                best = (dd, c);
            }
        }
        if best.1 == l {
            correct += 1;
        }
    }
    Ok(correct as f64 / points.len() as f64)
}

/// Mean silhouette coefficient (Rousseeuw 1987) with Euclidean distance:
/// for each point, `(b - a) / max(a, b)` where `a` is its mean distance to
/// its own class and `b` the smallest mean distance to another class. In
/// [-1, 1]; near 1 means tight, well-separated classes. Points alone in
/// their class score 0.
pub fn silhouette(points: &[Vec<f64>], labels: &[usize]) -> Result<f64> {
    check(points, Some(labels))?;
    let k = labels.iter().max().map_or(0, |m| m + 1);
    let mut counts = vec![0usize; k];
    labels.iter().for_each(|&l| counts[l] += 1);
    if counts.iter().filter(|&&c| c > 0).count() < 2 {
        return Err(MtrnnError::Invalid(
            "a silhouette needs at least two classes".into(),
        ));
    }
    let mut total = 0.0;
    for (i, (p, &l)) in points.iter().zip(labels).enumerate() {
        let mut sum = vec![0.0; k];
        for (j, (q, &m)) in points.iter().zip(labels).enumerate() {
            if i != j {
                sum[m] += dist(p, q);
            }
        }
        if counts[l] <= 1 {
            continue;
        }
        let a = sum[l] / (counts[l] - 1) as f64;
        let b = (0..k)
            .filter(|&c| c != l && counts[c] > 0)
            .map(|c| sum[c] / counts[c] as f64)
            .fold(f64::INFINITY, f64::min);
        let m = a.max(b);
        total += if m > 0.0 { (b - a) / m } else { 0.0 };
    }
    Ok(total / points.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs(sep: f64) -> (Vec<Vec<f64>>, Vec<usize>) {
        let mut pts = Vec::new();
        let mut lab = Vec::new();
        for c in 0..3 {
            for i in 0..10 {
                let a = i as f64 * 0.7;
                pts.push(vec![c as f64 * sep + 0.1 * a.cos(), 0.1 * a.sin()]);
                lab.push(c);
            }
        }
        (pts, lab)
    }

    #[test]
    fn separated_classes_score_high_and_mixed_ones_low() {
        let (p, l) = blobs(5.0);
        assert_eq!(nearest_centroid_accuracy(&p, &l).unwrap(), 1.0);
        assert!(silhouette(&p, &l).unwrap() > 0.9);
        let (p, l) = blobs(0.0);
        assert!(nearest_centroid_accuracy(&p, &l).unwrap() < 0.7);
        assert!(silhouette(&p, &l).unwrap() < 0.1);
    }

    #[test]
    fn radius_and_centroid() {
        let p = vec![
            vec![0.0, 0.0],
            vec![2.0, 0.0],
            vec![1.0, 1.0],
            vec![1.0, -1.0],
        ];
        assert_eq!(centroid(&p).unwrap(), vec![1.0, 0.0]);
        assert!((radius(&p).unwrap() - 1.0).abs() < 1e-12);
        assert!(radius(&[]).is_err());
        assert!(silhouette(&p, &[0, 0, 0, 0]).is_err());
        assert!(nearest_centroid_accuracy(&p, &[0, 1]).is_err());
    }
}
