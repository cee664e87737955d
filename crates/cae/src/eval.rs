//! How well features separate visual states: a nearest-centroid classifier.

use crate::error::{Error, Result};

/// A nearest-centroid classifier on feature vectors: one mean feature vector
/// per label, prediction by the smallest Euclidean distance.
#[derive(Clone, Debug, PartialEq)]
pub struct NearestCentroid {
    dim: usize,
    labels: Vec<usize>,
    centroids: Vec<Vec<f32>>,
}

/// The result of [`NearestCentroid::evaluate`].
#[derive(Clone, Debug, PartialEq)]
pub struct Separation {
    /// Fraction of samples classified correctly.
    pub accuracy: f64,
    /// Samples classified correctly.
    pub correct: usize,
    /// Samples evaluated.
    pub total: usize,
    /// The labels, in the order of the confusion matrix.
    pub labels: Vec<usize>,
    /// `confusion[i][j]`: samples of `labels[i]` predicted as `labels[j]`.
    pub confusion: Vec<Vec<usize>>,
}

impl Separation {
    /// Accuracy per label, in `labels` order (NaN for a label with no samples).
    pub fn per_label_accuracy(&self) -> Vec<f64> {
        self.confusion
            .iter()
            .enumerate()
            .map(|(i, row)| row[i] as f64 / row.iter().sum::<usize>() as f64)
            .collect()
    }
}

fn check(features: &[f32], dim: usize, labels: &[usize]) -> Result<()> {
    if dim == 0 || features.len() != dim * labels.len() {
        return Err(Error::Labels(format!(
            "{} feature values do not make {} vectors of dimension {dim}",
            features.len(),
            labels.len()
        )));
    }
    Ok(())
}

impl NearestCentroid {
    /// Fits one centroid per distinct label. `features` is `[n, dim]`
    /// row-major and `labels` has `n` entries.
    pub fn fit(features: &[f32], dim: usize, labels: &[usize]) -> Result<Self> {
        check(features, dim, labels)?;
        if labels.is_empty() {
            return Err(Error::Empty("no samples to fit centroids to".into()));
        }
        let mut distinct: Vec<usize> = labels.to_vec();
        distinct.sort_unstable();
        distinct.dedup();
        let mut sums = vec![vec![0f64; dim]; distinct.len()];
        let mut counts = vec![0usize; distinct.len()];
        for (f, l) in features.chunks_exact(dim).zip(labels) {
            let k = distinct.binary_search(l).unwrap_or(0);
            counts[k] += 1;
            for (s, v) in sums[k].iter_mut().zip(f) {
                *s += *v as f64;
            }
        }
        let centroids = sums
            .into_iter()
            .zip(&counts)
            .map(|(s, &c)| s.into_iter().map(|v| (v / c as f64) as f32).collect())
            .collect();
        Ok(NearestCentroid {
            dim,
            labels: distinct,
            centroids,
        })
    }

    /// The labels, sorted.
    pub fn labels(&self) -> &[usize] {
        &self.labels
    }

    /// The centroid of `label`.
    pub fn centroid(&self, label: usize) -> Option<&[f32]> {
        self.labels
            .binary_search(&label)
            .ok()
            .map(|k| self.centroids[k].as_slice())
    }

    /// The label whose centroid is nearest to one feature vector.
    pub fn predict(&self, feature: &[f32]) -> Result<usize> {
        if feature.len() != self.dim {
            return Err(Error::Labels(format!(
                "feature vector of length {}, the classifier expects {}",
                feature.len(),
                self.dim
            )));
        }
        let mut best = (f32::INFINITY, self.labels[0]);
        for (c, &l) in self.centroids.iter().zip(&self.labels) {
            let d: f32 = c.iter().zip(feature).map(|(a, b)| (a - b) * (a - b)).sum();
            if d < best.0 {
                best = (d, l);
            }
        }
        Ok(best.1)
    }

    /// Predictions for `[n, dim]` features.
    pub fn predict_all(&self, features: &[f32]) -> Result<Vec<usize>> {
        if !features.len().is_multiple_of(self.dim) {
            return Err(Error::Labels(format!(
                "{} feature values are not a whole number of {}-vectors",
                features.len(),
                self.dim
            )));
        }
        features
            .chunks_exact(self.dim)
            .map(|f| self.predict(f))
            .collect()
    }

    /// Accuracy and confusion matrix on labelled features. A label the
    /// classifier was not fitted on is an error.
    pub fn evaluate(&self, features: &[f32], labels: &[usize]) -> Result<Separation> {
        check(features, self.dim, labels)?;
        let n = self.labels.len();
        let mut confusion = vec![vec![0usize; n]; n];
        let mut correct = 0;
        for (f, &l) in features.chunks_exact(self.dim).zip(labels) {
            let i = self.labels.binary_search(&l).map_err(|_| {
                Error::Labels(format!(
                    "label {l} was not among the fitted labels {:?}",
                    self.labels
                ))
            })?;
            let p = self.predict(f)?;
            let j = self.labels.binary_search(&p).unwrap_or(0);
            confusion[i][j] += 1;
            correct += usize::from(i == j);
        }
        Ok(Separation {
            accuracy: if labels.is_empty() {
                f64::NAN
            } else {
                correct as f64 / labels.len() as f64
            },
            correct,
            total: labels.len(),
            labels: self.labels.clone(),
            confusion,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn separates_clusters_and_reports_confusion() {
        let feats = [0.0, 0.0, 0.1, 0.0, 1.0, 1.0, 0.9, 1.0, 0.2, 0.1];
        let labels = [3, 3, 7, 7, 3];
        let nc = NearestCentroid::fit(&feats, 2, &labels).unwrap();
        assert_eq!(nc.labels(), &[3, 7]);
        assert_eq!(nc.predict(&[0.95, 0.9]).unwrap(), 7);
        let s = nc.evaluate(&feats, &labels).unwrap();
        assert_eq!((s.correct, s.total), (5, 5));
        assert_eq!(s.confusion, vec![vec![3, 0], vec![0, 2]]);
        let s = nc.evaluate(&[0.0, 0.0, 0.0, 0.0], &[3, 7]).unwrap();
        assert_eq!(s.accuracy, 0.5);
        assert_eq!(s.per_label_accuracy(), vec![1.0, 0.0]);
        assert!(nc.evaluate(&[0.0, 0.0], &[5]).is_err());
        assert!(NearestCentroid::fit(&feats, 3, &labels).is_err());
        assert!(nc.predict(&[0.0]).is_err());
    }
}
