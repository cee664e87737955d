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

use crate::error::DeviceError;

/// A nearest-centroid classifier of task stages on image features.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageMonitor {
    dim: usize,
    /// `(stage, centroid)` pairs.
    centroids: Vec<(usize, Vec<f32>)>,
    /// `[i][j]`: share of the fitting frames of stages `i` and `j` that
    /// the nearer of those two centroids assigns correctly.
    pair_accuracy: Vec<Vec<f32>>,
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
}

impl StageCheck {
    /// Whether the features are at least as close to the expected stage
    /// as to the stage before: the subtask happened. When the two stages
    /// cannot be told apart (`decisive` false) the answer is `true`: the
    /// monitor only reports a failure it can see.
    pub fn reached(&self) -> bool {
        !self.decisive || self.expected_distance <= self.before_distance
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
        for i in 0..k {
            for j in 0..k {
                if i == j {
                    continue;
                }
                let (mut ok, mut n) = (0usize, 0usize);
                for (row, &l) in features.chunks_exact(dim).zip(labels) {
                    let own = if l == centroids[i].0 {
                        (i, j)
                    } else if l == centroids[j].0 {
                        (j, i)
                    } else {
                        continue;
                    };
                    n += 1;
                    ok += (Self::distance(row, &centroids[own.0].1)
                        <= Self::distance(row, &centroids[own.1].1))
                        as usize;
                }
                pair_accuracy[i][j] = ok as f32 / n.max(1) as f32;
            }
        }
        Ok(Self {
            dim,
            centroids,
            pair_accuracy,
        })
    }

    /// Checks between stages told apart less often than this on the fitting
    /// frames are not decisive.
    pub const DECISIVE: f32 = 0.95;

    /// How well stages `a` and `b` are told apart: the share of their
    /// fitting frames that the nearer of their two centroids assigns to the
    /// right one. Checks between stages below [`StageMonitor::DECISIVE`] are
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
        Ok(StageCheck {
            seen,
            before,
            expected,
            before_distance: Self::distance(features, self.centroid(before)?),
            expected_distance: Self::distance(features, self.centroid(expected)?),
            decisive: self.separation(before, expected)? >= Self::DECISIVE,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
