//! Noticing that a subtask did not happen, from the camera alone.
//!
//! A [`StageMonitor`] knows the task's visual stages (for the shirt: flat,
//! after A, after B, after A and B, after C, folded) as centroids of image
//! features, fitted on demonstration frames taken at instruction phases
//! (the robot at home, the cloth at rest). At the next instruction phase
//! after a subtask the controller asks which of two stages the features it
//! sees are closer to: the one before the subtask or the one the subtask
//! should have reached ([`StageMonitor::check`]). Closer to the stage before
//! means the subtask did not happen, and its instruction can be given again
//! (error recovery, the paper's future work). A two-way decision between
//! known candidates is much more robust than telling all stages apart. It reads only features, never simulator internals,
//! so it works the same on a real robot.
//!
//! "Closer" is the nearer centroid, unless a pair of stages is told apart
//! better on the fitting frames by a linear discriminant of the two
//! (Fisher's, with the features' pooled within-stage variances on the
//! diagonal): a fold that changes few features and leaves the others'
//! spread large is then still seen. Which rule a pair uses is decided on
//! the fitting frames alone.

use crate::error::DeviceError;

/// A nearest-centroid classifier of task stages on image features, with
/// a linear discriminant for pairs of stages it separates better.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageMonitor {
    dim: usize,
    /// `(stage, centroid)` pairs.
    centroids: Vec<(usize, Vec<f32>)>,
    /// `[i][j]`: share of the fitting frames of stages `i` and `j` that
    /// the pair's rule assigns correctly.
    pair_accuracy: Vec<Vec<f32>>,
    /// `[i][j]` for `i < j`: the discriminant of stages `i` and `j` where
    /// it told their fitting frames apart more often than the nearer
    /// centroid (`None`: the nearer centroid decides).
    #[serde(default)]
    discriminants: Vec<Vec<Option<Discriminant>>>,
}

/// A linear rule between two stages: `weights . x - threshold`, positive
/// for the first of the pair.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct Discriminant {
    weights: Vec<f32>,
    threshold: f32,
}

impl Discriminant {
    /// Variances below this (squared feature units) are floored, so that a
    /// feature constant within both stages gets a large weight, not an
    /// infinite one.
    const VARIANCE_FLOOR: f64 = 1e-6;

    /// Fisher's discriminant of the rows of `a` and `b` (`dim` features
    /// each) with a diagonal pooled covariance.
    fn fit(a: &[&[f32]], b: &[&[f32]], dim: usize) -> Discriminant {
        let mean = |rows: &[&[f32]]| -> Vec<f64> {
            let mut m = vec![0.0f64; dim];
            for r in rows {
                m.iter_mut().zip(*r).for_each(|(m, &v)| *m += v as f64);
            }
            m.iter_mut().for_each(|m| *m /= rows.len().max(1) as f64);
            m
        };
        let (ma, mb) = (mean(a), mean(b));
        let mut var = vec![0.0f64; dim];
        for (rows, m) in [(a, &ma), (b, &mb)] {
            for r in rows {
                for k in 0..dim {
                    var[k] += (r[k] as f64 - m[k]).powi(2);
                }
            }
        }
        let n = (a.len() + b.len()).max(1) as f64;
        let weights: Vec<f64> = (0..dim)
            .map(|k| (ma[k] - mb[k]) / (var[k] / n).max(Self::VARIANCE_FLOOR))
            .collect();
        let threshold = (0..dim)
            .map(|k| weights[k] * (ma[k] + mb[k]) / 2.0)
            .sum::<f64>();
        Discriminant {
            weights: weights.iter().map(|&w| w as f32).collect(),
            threshold: threshold as f32,
        }
    }

    /// Positive for the first stage of the pair.
    fn score(&self, x: &[f32]) -> f32 {
        let s: f64 = self
            .weights
            .iter()
            .zip(x)
            .map(|(&w, &v)| w as f64 * v as f64)
            .sum();
        (s - self.threshold as f64) as f32
    }
}

/// What the monitor saw after a subtask.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageCheck {
    /// The stage the features are closest to, among all stages.
    pub seen: usize,
    /// The stage before the subtask.
    pub before: usize,
    /// The stage the subtask should have reached.
    pub expected: usize,
    /// Distance to the stage before.
    pub before_distance: f32,
    /// Distance to the expected stage.
    pub expected_distance: f32,
    /// Whether the monitor can tell the two stages apart at all: on its
    /// fitting frames it told them apart at least
    /// [`StageMonitor::DECISIVE`] of the time (see
    /// [`StageMonitor::separation`]).
    pub decisive: bool,
    /// Where the pair is decided by a linear discriminant: its score
    /// toward the expected stage (0 or more: reached). `None`: the nearer
    /// centroid decides.
    #[serde(default)]
    pub margin: Option<f32>,
}

impl StageCheck {
    /// Whether the features are at least as close to the expected stage
    /// as to the stage before: the subtask happened. When the two stages
    /// cannot be told apart (`decisive` false) the answer is `true`: the
    /// monitor only reports a failure it can see.
    pub fn reached(&self) -> bool {
        !self.decisive
            || self
                .margin
                .map_or(self.expected_distance <= self.before_distance, |m| m >= 0.0)
    }
}

impl StageMonitor {
    /// Fits one centroid per stage label to `features` (`labels.len()` rows
    /// of `dim` values).
    ///
    /// # Errors
    /// When the shapes disagree, there is no data, or a value is not
    /// finite.
    pub fn fit(features: &[f32], dim: usize, labels: &[usize]) -> Result<Self, DeviceError> {
        if dim == 0 || labels.is_empty() || features.len() != dim * labels.len() {
            return Err(DeviceError::new(format!(
                "stage monitor: {} labels of {dim} features need {} values, got {}",
                labels.len(),
                dim * labels.len(),
                features.len()
            )));
        }
        if let Some(i) = features.iter().position(|v| !v.is_finite()) {
            return Err(DeviceError::new(format!(
                "stage monitor: feature {} of row {} is {}",
                i % dim,
                i / dim,
                features[i]
            )));
        }
        let mut stages: Vec<usize> = labels.to_vec();
        stages.sort_unstable();
        stages.dedup();
        let centroids: Vec<(usize, Vec<f32>)> = stages
            .into_iter()
            .map(|s| {
                let mut c = vec![0.0f32; dim];
                let mut n = 0usize;
                for (row, _) in features
                    .chunks_exact(dim)
                    .zip(labels)
                    .filter(|(_, &l)| l == s)
                {
                    c.iter_mut().zip(row).for_each(|(a, b)| *a += b);
                    n += 1;
                }
                c.iter_mut().for_each(|a| *a /= n as f32);
                (s, c)
            })
            .collect();
        let k = centroids.len();
        let mut pair_accuracy = vec![vec![1.0f32; k]; k];
        let mut discriminants = vec![vec![None; k]; k];
        let rows_of = |s: usize| -> Vec<&[f32]> {
            features
                .chunks_exact(dim)
                .zip(labels)
                .filter(|(_, &l)| l == s)
                .map(|(r, _)| r)
                .collect()
        };
        for i in 0..k {
            for j in i + 1..k {
                let (a, b) = (rows_of(centroids[i].0), rows_of(centroids[j].0));
                let n = (a.len() + b.len()).max(1) as f32;
                let (ci, cj) = (&centroids[i].1, &centroids[j].1);
                let nearer = a
                    .iter()
                    .filter(|r| Self::distance(r, ci) <= Self::distance(r, cj))
                    .count()
                    + b.iter()
                        .filter(|r| Self::distance(r, cj) <= Self::distance(r, ci))
                        .count();
                let d = Discriminant::fit(&a, &b, dim);
                let linear = a.iter().filter(|r| d.score(r) >= 0.0).count()
                    + b.iter().filter(|r| d.score(r) < 0.0).count();
                let best = if linear > nearer {
                    discriminants[i][j] = Some(d);
                    linear
                } else {
                    nearer
                };
                pair_accuracy[i][j] = best as f32 / n;
                pair_accuracy[j][i] = best as f32 / n;
            }
        }
        Ok(Self {
            dim,
            centroids,
            pair_accuracy,
            discriminants,
        })
    }

    /// Checks between stages told apart less often than this on the fitting
    /// frames are not decisive.
    pub const DECISIVE: f32 = 0.95;

    /// How well stages `a` and `b` are told apart: the share of their
    /// fitting frames that the pair's rule (the nearer of their two
    /// centroids, or their discriminant where it does better) assigns to
    /// the right one. Checks between stages below [`StageMonitor::DECISIVE`] are
    /// not decisive.
    ///
    /// # Errors
    /// When a stage is unknown.
    pub fn separation(&self, a: usize, b: usize) -> Result<f32, DeviceError> {
        Ok(self.pair_accuracy[self.index(a)?][self.index(b)?])
    }

    fn index(&self, stage: usize) -> Result<usize, DeviceError> {
        self.centroids
            .iter()
            .position(|(s, _)| *s == stage)
            .ok_or_else(|| {
                DeviceError::new(format!(
                    "stage monitor knows stages {:?}, not {stage}",
                    self.stages()
                ))
            })
    }

    /// Feature count.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The stages known.
    pub fn stages(&self) -> Vec<usize> {
        self.centroids.iter().map(|(s, _)| *s).collect()
    }

    fn distance(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y) * (x - y))
            .sum::<f32>()
            .sqrt()
    }

    /// The nearest stage to `features` and its distance.
    ///
    /// # Errors
    /// When `features` has the wrong length or is not finite.
    pub fn classify(&self, features: &[f32]) -> Result<(usize, f32), DeviceError> {
        if features.len() != self.dim || features.iter().any(|v| !v.is_finite()) {
            return Err(DeviceError::new(format!(
                "stage monitor takes {} finite features, got {:?}",
                self.dim, features
            )));
        }
        let mut best = (self.centroids[0].0, f32::INFINITY);
        for (s, c) in &self.centroids {
            let d = Self::distance(features, c);
            if d < best.1 {
                best = (*s, d);
            }
        }
        Ok(best)
    }

    fn centroid(&self, stage: usize) -> Result<&[f32], DeviceError> {
        Ok(&self.centroids[self.index(stage)?].1)
    }

    /// After a subtask that should have taken the task from stage `before`
    /// to stage `expected`: which of the two do `features` show?
    ///
    /// # Errors
    /// As [`StageMonitor::classify`], and when a stage is unknown.
    pub fn check(
        &self,
        features: &[f32],
        before: usize,
        expected: usize,
    ) -> Result<StageCheck, DeviceError> {
        let (seen, _) = self.classify(features)?;
        let (b, e) = (self.index(before)?, self.index(expected)?);
        let margin = match (e < b, self.discriminants.get(e.min(b))) {
            (toward_first, Some(row)) => row.get(e.max(b)).and_then(Option::as_ref).map(|d| {
                if toward_first {
                    d.score(features)
                } else {
                    -d.score(features)
                }
            }),
            (_, None) => None,
        };
        Ok(StageCheck {
            seen,
            before,
            expected,
            before_distance: Self::distance(features, self.centroid(before)?),
            expected_distance: Self::distance(features, self.centroid(expected)?),
            decisive: self.separation(before, expected)? >= Self::DECISIVE,
            margin,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fold_that_moves_one_feature_is_seen_where_the_nearer_centroid_misses_it() {
        // Stage 3 spreads along feature 0; stage 4 differs in feature 1
        // alone, by less than that spread.
        let f = [
            -1.0, 0.0, 1.0, 0.0, -0.5, 0.0, 0.5, 0.0, // stage 3
            0.3, 0.5, 0.3, 0.5, 0.35, 0.5, 0.25, 0.5, // stage 4
        ];
        let labels = [3, 3, 3, 3, 4, 4, 4, 4];
        let m = StageMonitor::fit(&f, 2, &labels).unwrap();
        // The nearer centroid would put (1, 0) with stage 4: 7 of 8.
        let (c3, c4) = ([0.0f32, 0.0], [0.3f32, 0.5]);
        let d = StageMonitor::distance;
        assert!(d(&[1.0, 0.0], &c4) < d(&[1.0, 0.0], &c3));
        assert_eq!(m.separation(3, 4).unwrap(), 1.0);
        assert_eq!(m.separation(4, 3).unwrap(), 1.0);
        let c = m.check(&[1.0, 0.0], 3, 4).unwrap();
        assert!(c.decisive && c.margin.is_some());
        assert!(!c.reached(), "still flat on feature 1: not reached");
        assert!(m.check(&[1.0, 0.45], 3, 4).unwrap().reached());
        // The other way round: from 4 back to 3.
        assert!(m.check(&[1.0, 0.0], 4, 3).unwrap().reached());
        // A monitor written before the discriminants reads back and
        // decides by the nearer centroid.
        let mut json = serde_json::to_value(&m).unwrap();
        json.as_object_mut().unwrap().remove("discriminants");
        let old: StageMonitor = serde_json::from_value(json).unwrap();
        assert_eq!(old.check(&[1.0, 0.0], 3, 4).unwrap().margin, None);
    }

    #[test]
    fn nearest_stage_and_errors() {
        let f = [0.0, 0.0, 0.1, 0.0, 1.0, 1.0, 0.9, 1.0];
        let m = StageMonitor::fit(&f, 2, &[3, 3, 7, 7]).unwrap();
        assert_eq!(m.stages(), [3, 7]);
        assert_eq!(m.classify(&[0.2, 0.1]).unwrap().0, 3);
        // From stage 7 to 3: the features still show 7, so it did not happen.
        let c = m.check(&[0.8, 0.9], 7, 3).unwrap();
        assert!(!c.reached());
        assert_eq!(c.seen, 7);
        assert!(c.expected_distance > c.before_distance);
        assert!(m.check(&[0.8, 0.9], 3, 7).unwrap().reached());
        // A state past half-way counts as reached.
        assert!(m.check(&[0.6, 0.6], 3, 7).unwrap().reached());
        assert!(!m.check(&[0.4, 0.4], 3, 7).unwrap().reached());
        assert!(m.check(&[0.8, 0.9], 3, 5).is_err());
        assert_eq!(m.separation(3, 7).unwrap(), 1.0);
        // Two overlapping stages: no check between them is decisive.
        let f = [0.0, 0.0, 1.0, 0.0, 0.2, 0.0, 1.0, 0.0];
        let m = StageMonitor::fit(&f, 2, &[1, 1, 2, 2]).unwrap();
        assert_eq!(m.separation(1, 2).unwrap(), 0.5);
        let c = m.check(&[0.0, 0.0], 1, 2).unwrap();
        assert!(!c.decisive && c.reached(), "only visible failures count");
        assert!(m.classify(&[0.8]).is_err());
        assert!(m.classify(&[f32::NAN, 0.0]).is_err());
        assert!(StageMonitor::fit(&f[..7], 2, &[3, 3, 7, 7]).is_err());
        assert!(StageMonitor::fit(&[f32::NAN, 0.0], 2, &[1]).is_err());
    }
}
