//! The paper's internal-dynamics claims, measured instead of only drawn.
//!
//! Input: for each closed-loop trial, the Cf and Cs activations at every
//! step and where each subtask's instruction phase and behaviour phase lie.
//! Output ([`DynamicsReport`]):
//!
//! - **Cf clusters by instruction** (the paper: B and E, both "Left",
//!   together): each (trial, subtask) contributes its mean Cf state over the
//!   subtask; the points are labelled by instruction, and we report the
//!   leave-one-out nearest-centroid accuracy and the silhouette.
//! - **Cs separates the subtasks**: the same with mean Cs states labelled by
//!   subtask.
//! - **Point attractor**: the Cf states at the end of every instruction
//!   phase of the same subtask, across all trials (other shirt positions,
//!   other trajectories before it), lie within `attractor_radius`
//!   (Euclidean, in activation units) of their centroid; the largest such
//!   radius over the subtasks is reported. Different instructions must end
//!   in different states (the network branches on them), so the states of
//!   all phases together are no single point: `attractor_radius_all` gives
//!   that radius for contrast. `attractor_radius_relative` divides
//!   `attractor_radius` by the RMS distance of all Cf states from their
//!   mean, so 0.1 means the end-of-phase states sit in a ball a tenth the
//!   size of the cloud the trajectories fill.

use anyhow::{ensure, Result};
use mtrnn::analysis::{nearest_centroid_accuracy, radius, silhouette};
use mtrnn::Pca;
use serde::Serialize;

/// One subtask of a trial, in steps of the trial.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Segment {
    /// Subtask name (A-E).
    pub subtask: String,
    /// Instruction index (0 Right, 1 Left, 2 Up).
    pub instruction: usize,
    /// First step of the instruction phase.
    pub start: usize,
    /// Step at which the instruction turns on.
    pub onset: usize,
    /// First step of the behaviour phase (end of the instruction phase).
    pub behaviour: usize,
    /// One past the last step.
    pub end: usize,
}

/// The states of one trial.
#[derive(Clone, Debug, PartialEq)]
pub struct TrialStates {
    /// Cf activations per step.
    pub cf: Vec<Vec<f32>>,
    /// Cs activations per step.
    pub cs: Vec<Vec<f32>>,
    /// The subtasks in order.
    pub segments: Vec<Segment>,
}

/// The measured claims.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DynamicsReport {
    /// Leave-one-out nearest-centroid accuracy of per-subtask mean Cf
    /// states labelled by instruction.
    pub cf_instruction_accuracy: f64,
    /// Silhouette of the same points and labels.
    pub cf_instruction_silhouette: f64,
    /// Leave-one-out nearest-centroid accuracy of per-subtask mean Cs
    /// states labelled by subtask.
    pub cs_subtask_accuracy: f64,
    /// Silhouette of the same.
    pub cs_subtask_silhouette: f64,
    /// For contrast: per-subtask mean Cf labelled by subtask.
    pub cf_subtask_accuracy: f64,
    /// Largest, over the subtasks, radius of the Cf states at the end of
    /// that subtask's instruction phase across all trials.
    pub attractor_radius: f64,
    /// Radius of the end-of-phase Cf states of all subtasks together.
    pub attractor_radius_all: f64,
    /// `attractor_radius` over the RMS spread of all Cf states.
    pub attractor_radius_relative: f64,
    /// Number of (trial, subtask) points.
    pub points: usize,
}

fn mean(rows: &[Vec<f32>]) -> Vec<f64> {
    let d = rows.first().map_or(0, |r| r.len());
    let mut m = vec![0.0; d];
    for r in rows {
        for (a, &b) in m.iter_mut().zip(r) {
            *a += b as f64;
        }
    }
    m.iter_mut().for_each(|v| *v /= rows.len().max(1) as f64);
    m
}

/// Per-(trial, subtask) mean states of one group, with labels.
pub struct SubtaskMeans {
    /// Mean Cf per (trial, subtask).
    pub cf: Vec<Vec<f64>>,
    /// Mean Cs per (trial, subtask).
    pub cs: Vec<Vec<f64>>,
    /// Instruction label per point.
    pub instruction: Vec<usize>,
    /// Subtask label per point (index into `names`).
    pub subtask: Vec<usize>,
    /// Subtask names by label.
    pub names: Vec<String>,
}

/// Mean Cf and Cs over each subtask of each trial.
pub fn subtask_means(trials: &[TrialStates]) -> Result<SubtaskMeans> {
    let mut out = SubtaskMeans {
        cf: Vec::new(),
        cs: Vec::new(),
        instruction: Vec::new(),
        subtask: Vec::new(),
        names: Vec::new(),
    };
    for t in trials {
        ensure!(t.cf.len() == t.cs.len(), "Cf and Cs have different lengths");
        for s in &t.segments {
            ensure!(
                s.start < s.behaviour && s.behaviour < s.end && s.end <= t.cf.len(),
                "segment {} ({}..{}..{}) does not fit a trial of {} steps",
                s.subtask,
                s.start,
                s.behaviour,
                s.end,
                t.cf.len()
            );
            out.cf.push(mean(&t.cf[s.start..s.end]));
            out.cs.push(mean(&t.cs[s.start..s.end]));
            out.instruction.push(s.instruction);
            let id = match out.names.iter().position(|n| n == &s.subtask) {
                Some(i) => i,
                None => {
                    out.names.push(s.subtask.clone());
                    out.names.len() - 1
                }
            };
            out.subtask.push(id);
        }
    }
    Ok(out)
}

/// Measures the claims over `trials`.
pub fn measure(trials: &[TrialStates]) -> Result<DynamicsReport> {
    let m = subtask_means(trials)?;
    ensure!(m.cf.len() >= 3, "too few subtasks to measure clustering");
    let mut ends: Vec<(String, Vec<f64>)> = Vec::new();
    for t in trials {
        for s in &t.segments {
            ends.push((
                s.subtask.clone(),
                t.cf[s.behaviour - 1].iter().map(|&v| v as f64).collect(),
            ));
        }
    }
    let all_ends: Vec<Vec<f64>> = ends.iter().map(|(_, p)| p.clone()).collect();
    let mut r = 0.0f64;
    for name in &m.names {
        let group: Vec<Vec<f64>> = ends
            .iter()
            .filter(|(n, _)| n == name)
            .map(|(_, p)| p.clone())
            .collect();
        r = r.max(radius(&group)?);
    }
    let all: Vec<Vec<f64>> = trials
        .iter()
        .flat_map(|t| t.cf.iter().map(|r| r.iter().map(|&v| v as f64).collect()))
        .collect();
    let centre = mtrnn::analysis::centroid(&all)?;
    let rms = (all
        .iter()
        .map(|p| {
            p.iter()
                .zip(&centre)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
        })
        .sum::<f64>()
        / all.len() as f64)
        .sqrt();
    Ok(DynamicsReport {
        cf_instruction_accuracy: nearest_centroid_accuracy(&m.cf, &m.instruction)?,
        cf_instruction_silhouette: silhouette(&m.cf, &m.instruction)?,
        cs_subtask_accuracy: nearest_centroid_accuracy(&m.cs, &m.subtask)?,
        cs_subtask_silhouette: silhouette(&m.cs, &m.subtask)?,
        cf_subtask_accuracy: nearest_centroid_accuracy(&m.cf, &m.subtask)?,
        attractor_radius: r,
        attractor_radius_all: radius(&all_ends)?,
        attractor_radius_relative: if rms > 0.0 { r / rms } else { 0.0 },
        points: m.cf.len(),
    })
}

/// PCA of one group's states over all steps of the given trials.
pub fn group_pca(rows: &[&Vec<f32>], k: usize) -> Result<Pca> {
    let data: Vec<Vec<f64>> = rows
        .iter()
        .map(|r| r.iter().map(|&v| v as f64).collect())
        .collect();
    Ok(Pca::fit(&data, k)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Synthetic trials where Cf encodes the instruction and Cs the subtask.
    fn synthetic() -> Vec<TrialStates> {
        let order = [("B", 1usize), ("A", 0), ("C", 2), ("E", 1)];
        (0..4)
            .map(|trial| {
                let mut cf = Vec::new();
                let mut cs = Vec::new();
                let mut segments = Vec::new();
                for (k, (name, instr)) in order.iter().enumerate() {
                    let start = cf.len();
                    for t in 0..30 {
                        let wobble = 0.01 * ((t + trial) as f32).sin();
                        let mut f = vec![0.5f32; 4];
                        // From the onset (step 2) Cf moves to the
                        // instruction's point, reached exactly by the end of
                        // the phase (step 9) in every trial; the behaviour
                        // phase wobbles.
                        if t >= 2 {
                            f[*instr] = 0.9 + if t >= 10 { wobble } else { 0.0 };
                        }
                        cf.push(f);
                        let mut s = vec![0.5f32; 4];
                        s[k] = 0.8 + wobble;
                        cs.push(s);
                    }
                    segments.push(Segment {
                        subtask: name.to_string(),
                        instruction: *instr,
                        start,
                        onset: start + 2,
                        behaviour: start + 10,
                        end: start + 30,
                    });
                }
                TrialStates { cf, cs, segments }
            })
            .collect()
    }

    #[test]
    fn measures_what_the_synthetic_states_encode() {
        let r = measure(&synthetic()).unwrap();
        assert_eq!(r.points, 16);
        assert_eq!(r.cf_instruction_accuracy, 1.0);
        assert_eq!(r.cs_subtask_accuracy, 1.0);
        assert!(
            r.cf_subtask_accuracy < 1.0,
            "B and E share an instruction, so Cf cannot tell them apart"
        );
        assert!(r.attractor_radius < 1e-6);
        assert!(
            r.attractor_radius_all > 0.1,
            "different instructions end in different states"
        );
        assert!(r.cf_instruction_silhouette > 0.5 && r.cs_subtask_silhouette > 0.5);
    }

    #[test]
    fn bad_segments_are_errors() {
        let mut t = synthetic();
        t[0].segments[3].end = 10_000;
        assert!(measure(&t).is_err());
    }
}
