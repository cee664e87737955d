//! Principal component analysis of context-state trajectories, as used for
//! the paper's figures 5 and 6 (and for debugging attractors).
//!
//! The covariance matrix is diagonalised with the cyclic Jacobi method,
//! which is exact to rounding for the symmetric, small (<= a few hundred)
//! matrices context groups give.

use crate::error::{MtrnnError, Result};
use crate::float::Float;
use crate::model::Generation;

/// A fitted PCA.
#[derive(Clone, Debug, PartialEq)]
pub struct Pca {
    /// Per-dimension mean of the fitted data.
    pub mean: Vec<f64>,
    /// Principal axes, one unit vector per row, by decreasing variance. The
    /// sign is fixed so that each axis's largest-magnitude entry is positive.
    pub components: Vec<Vec<f64>>,
    /// Variance along each component.
    pub explained_variance: Vec<f64>,
    /// Fraction of the total variance along each component.
    pub explained_variance_ratio: Vec<f64>,
}

impl Pca {
    /// Fits `k` components to `rows` (each of equal dimension).
    pub fn fit<R: AsRef<[f64]>>(rows: &[R], k: usize) -> Result<Self> {
        let n = rows.len();
        if n < 2 {
            return Err(MtrnnError::Invalid(format!(
                "PCA needs at least 2 rows, got {n}"
            )));
        }
        let d = rows[0].as_ref().len();
        if d == 0 || k == 0 || k > d {
            return Err(MtrnnError::Invalid(format!(
                "PCA of {d}-dimensional rows cannot have {k} components"
            )));
        }
        let mut mean = vec![0.0; d];
        for (i, r) in rows.iter().enumerate() {
            let r = r.as_ref();
            if r.len() != d {
                return Err(MtrnnError::Shape {
                    what: format!("PCA row {i}"),
                    expected: d.to_string(),
                    got: r.len().to_string(),
                });
            }
            crate::error::check_finite(r, &format!("PCA row {i}"))?;
            for (m, &x) in mean.iter_mut().zip(r) {
                *m += x;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut cov = vec![0.0; d * d];
        let mut c = vec![0.0; d];
        for r in rows {
            for (ci, (&x, &m)) in c.iter_mut().zip(r.as_ref().iter().zip(&mean)) {
                *ci = x - m;
            }
            for i in 0..d {
                let ci = c[i];
                for j in i..d {
                    cov[i * d + j] += ci * c[j];
                }
            }
        }
        for i in 0..d {
            for j in i..d {
                let v = cov[i * d + j] / (n - 1) as f64;
                cov[i * d + j] = v;
                cov[j * d + i] = v;
            }
        }
        let (vals, vecs) = jacobi_eigen(cov, d);
        let mut order: Vec<usize> = (0..d).collect();
        order.sort_by(|&a, &b| vals[b].total_cmp(&vals[a]));
        let total: f64 = vals.iter().map(|v| v.max(0.0)).sum();
        let mut components = Vec::with_capacity(k);
        let mut ev = Vec::with_capacity(k);
        for &o in order.iter().take(k) {
            let mut v: Vec<f64> = (0..d).map(|i| vecs[i * d + o]).collect();
            let big = v
                .iter()
                .copied()
                .fold(0.0f64, |a, x| if x.abs() > a.abs() { x } else { a });
            if big < 0.0 {
                v.iter_mut().for_each(|x| *x = -*x);
            }
            components.push(v);
            ev.push(vals[o].max(0.0));
        }
        let ratio = ev
            .iter()
            .map(|v| if total > 0.0 { v / total } else { 0.0 })
            .collect();
        Ok(Self {
            mean,
            components,
            explained_variance: ev,
            explained_variance_ratio: ratio,
        })
    }

    /// Projects one row onto the components.
    pub fn transform(&self, row: &[f64]) -> Vec<f64> {
        self.components
            .iter()
            .map(|c| {
                c.iter()
                    .zip(row.iter().zip(&self.mean))
                    .map(|(a, (x, m))| a * (x - m))
                    .sum()
            })
            .collect()
    }

    /// Projects many rows.
    pub fn transform_all<R: AsRef<[f64]>>(&self, rows: &[R]) -> Vec<Vec<f64>> {
        rows.iter().map(|r| self.transform(r.as_ref())).collect()
    }
}

/// A PCA fitted jointly on one group's activations over several
/// generations, with each generation's projected trajectory.
#[derive(Clone, Debug, PartialEq)]
pub struct GroupPca {
    /// The fitted PCA.
    pub pca: Pca,
    /// Projected trajectories, one per generation, one row per step.
    pub trajectories: Vec<Vec<Vec<f64>>>,
}

/// Fits `k` principal components to the activations of `group` across all
/// steps of all `generations`, and projects each trajectory.
pub fn pca_group<T: Float>(
    generations: &[Generation<T>],
    group: &str,
    k: usize,
) -> Result<GroupPca> {
    let trajs: Vec<Vec<Vec<f64>>> = generations
        .iter()
        .map(|g| {
            g.group_trajectory(group).map(|t| {
                t.into_iter()
                    .map(|r| r.into_iter().map(|x| x.to_f64()).collect())
                    .collect()
            })
        })
        .collect::<Result<_>>()?;
    let all: Vec<&Vec<f64>> = trajs.iter().flatten().collect();
    let pca = Pca::fit(&all, k)?;
    let trajectories = trajs.iter().map(|t| pca.transform_all(t)).collect();
    Ok(GroupPca { pca, trajectories })
}

/// Eigen-decomposition of a symmetric `d x d` matrix by cyclic Jacobi
/// rotations. Returns eigenvalues and eigenvectors (column `k` of the
/// row-major `d x d` matrix is the vector of eigenvalue `k`).
fn jacobi_eigen(mut a: Vec<f64>, d: usize) -> (Vec<f64>, Vec<f64>) {
    let mut v = vec![0.0; d * d];
    for i in 0..d {
        v[i * d + i] = 1.0;
    }
    let scale: f64 = a
        .iter()
        .map(|x| x * x)
        .sum::<f64>()
        .sqrt()
        .max(f64::MIN_POSITIVE);
    for _sweep in 0..100 {
        let off: f64 = (0..d)
            .flat_map(|i| (0..d).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * d + j] * a[i * d + j])
            .sum::<f64>()
            .sqrt();
        if off <= 1e-14 * scale {
            break;
        }
        for p in 0..d {
            for q in p + 1..d {
                let apq = a[p * d + q];
                if apq.abs() <= 1e-300 {
                    continue;
                }
                let app = a[p * d + p];
                let aqq = a[q * d + q];
                let theta = (aqq - app) / (2.0 * apq);
                let sign = if theta >= 0.0 { 1.0 } else { -1.0 };
                let t = sign / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..d {
                    let akp = a[k * d + p];
                    let akq = a[k * d + q];
                    a[k * d + p] = c * akp - s * akq;
                    a[k * d + q] = s * akp + c * akq;
                }
                for k in 0..d {
                    let apk = a[p * d + k];
                    let aqk = a[q * d + k];
                    a[p * d + k] = c * apk - s * aqk;
                    a[q * d + k] = s * apk + c * aqk;
                }
                for k in 0..d {
                    let vkp = v[k * d + p];
                    let vkq = v[k * d + q];
                    v[k * d + p] = c * vkp - s * vkq;
                    v[k * d + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..d).map(|i| a[i * d + i]).collect(), v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_known_axis_and_ratios() {
        // Points along (1, 2, 0)/sqrt5 with small noise on the third axis.
        let rows: Vec<Vec<f64>> = (0..200)
            .map(|i| {
                let t = i as f64 / 20.0 - 5.0;
                let e = ((i * 7919) % 13) as f64 / 13.0 - 0.5;
                vec![t, 2.0 * t, 0.01 * e]
            })
            .collect();
        let p = Pca::fit(&rows, 2).unwrap();
        let c = &p.components[0];
        let s5 = 5f64.sqrt();
        assert!(
            (c[0] - 1.0 / s5).abs() < 1e-6 && (c[1] - 2.0 / s5).abs() < 1e-6,
            "{c:?}"
        );
        assert!(p.explained_variance_ratio[0] > 0.9999);
        let proj = p.transform(&rows[0]);
        let want = ((-5.0 - p.mean[0]) + 2.0 * (-10.0 - p.mean[1])) / s5;
        assert!((proj[0] - want).abs() < 1e-6, "{proj:?} vs {want}");
    }

    #[test]
    fn jacobi_diagonalises() {
        let a = vec![4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 1.0];
        let (vals, vecs) = jacobi_eigen(a.clone(), 3);
        for k in 0..3 {
            for i in 0..3 {
                let av: f64 = (0..3).map(|j| a[i * 3 + j] * vecs[j * 3 + k]).sum();
                assert!((av - vals[k] * vecs[i * 3 + k]).abs() < 1e-12);
            }
        }
    }
}
