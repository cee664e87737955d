//! The experiment's report: `report.json`, `report.md`, `trials.json`, the
//! figures (after the paper's Figs. 4-6) and a GIF of one test trial.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;
use sequencer::{Dataset, Normaliser};
use serde::Serialize;

use super::config::ExperimentConfig;
use super::models::{CaeOutcome, MtrnnOutcome};
use super::trial::{Placement, TrialRun};
use super::{Results, StageTimes};
use crate::dynamics::{self, DynamicsReport, TrialStates};
use crate::figures::{self, Scatter};
use crate::plot::{self, atomic_write};
use foldsim::ShirtPosition;

/// The paper's figures for the same experiment (Suzuki, Mori and Ogata).
#[derive(Clone, Debug, Serialize)]
pub struct PaperFigures {
    /// Test trials.
    pub trials: usize,
    /// Successful test trials.
    pub successes: usize,
    /// MSE per joint per step (normalised units).
    pub mse_per_joint_step: f64,
    /// Tool-point error (cm).
    pub tip_error_cm: f64,
}

/// The error-recovery study.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RecoveryReport {
    /// Trials with an injected slip.
    pub injected: usize,
    /// Of those, trials where the slip happened (the grasp was attempted).
    pub slipped: usize,
    /// Trials where the controller saw the subtask had not happened and
    /// repeated it.
    pub detected: usize,
    /// Trials that still ended in success (every planned subtask's last
    /// attempt judged successful, as trials without slips are judged).
    pub recovered: usize,
    /// Of the slipped trials, those whose end state matches the nominal
    /// demonstrator's chain from the start: the whole-run verdict. Usually
    /// the stricter one, but not a subset of `recovered`: a last attempt
    /// that misses its own reference can still end near the chain's.
    pub recovered_strict: usize,
    /// `recovered / slipped`.
    pub recovery_rate: f64,
    /// Successes of the same slipped trials without recovery (baseline).
    pub baseline_successes: usize,
    /// Subtask repeats in trials without a slip that happened (false alarms).
    pub false_alarms: usize,
    /// Slipped trials whose slip the monitor could not see (the stages
    /// before and after that subtask are not separable in feature space).
    pub invisible: usize,
    /// How well the stage monitor separates the stages before and after
    /// each subtask of the test pattern: the share of training frames of the
    /// two stages the nearer centroid assigns correctly (see
    /// `StageMonitor::separation`; checks below 0.95 are not decisive).
    pub separation: Vec<(String, f64)>,
}

/// Where a set of trials took hold of the cloth and let go, against the
/// demonstrator's plan from the same cloth ([`super::trial::Placement`]):
/// the judge's pass or fail, resolved into centimetres. The training
/// patterns' figures are a selection signal that never looks at the test
/// pattern.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PlacementSummary {
    /// Planned grasps (one per moving arm per subtask attempt).
    pub planned: usize,
    /// Of those, grasps that took hold.
    pub grasped: usize,
    /// Mean distance of the tool at the grasp from the planned grasp point
    /// (cm).
    pub grasp_error_cm: f64,
    /// Mean distance of the tool where it let go from the planned release
    /// point (cm).
    pub release_error_cm: f64,
    /// The mean of both, over every grasp and release (cm).
    pub mean_error_cm: f64,
    /// How far the folds follow the shirt where a trial shifted it
    /// (`trials.position_jitter`), in x and y: the least-squares slope of
    /// every grasp and release error (which is measured from the plan at
    /// the shifted place) on the shift, over the shifted trials. 0: the
    /// folds follow the shirt; -1: they ignore it and fold where it lay
    /// unshifted. `None` without shifted trials (or with no spread of the
    /// shift along an axis).
    pub follow_slope: Option<[f64; 2]>,
    /// The bootstrap standard error of [`PlacementSummary::follow_slope`]
    /// on each axis: the standard deviation of the slope over
    /// [`FOLLOW_RESAMPLES`] resamples of the shifted trials (drawn with
    /// replacement, each with all its grasps and releases, from a fixed
    /// seed). A difference of slopes well under it says nothing.
    pub follow_slope_se: Option<[f64; 2]>,
}

/// Resamples behind [`PlacementSummary::follow_slope_se`].
pub const FOLLOW_RESAMPLES: usize = 500;

/// Where each trial position's shirt lies unshifted, by label (`p1`, `p12`,
/// `p1b`, ...): a trial at `p1#2` lies at `p1` plus its shift.
pub type NominalPositions = BTreeMap<String, [f64; 2]>;

impl PlacementSummary {
    /// The summary of `trials`' placements; `nominal` gives each trial's
    /// unshifted position for [`PlacementSummary::follow_slope`].
    pub fn of<'a>(
        trials: impl IntoIterator<Item = &'a TrialRun> + Clone,
        nominal: &NominalPositions,
    ) -> PlacementSummary {
        let dist = |e: &[f64; 2]| e[0].hypot(e[1]);
        let (mut planned, mut g, mut r) = (0, Vec::new(), Vec::new());
        for p in trials.clone().into_iter().flat_map(|t| &t.placements) {
            planned += 1;
            g.extend(p.grasp_error_cm.as_ref().map(dist));
            r.extend(p.release_error_cm.as_ref().map(dist));
        }
        let n = (g.len() + r.len()) as f64;
        let shifted = shifted_pairs(
            trials
                .clone()
                .into_iter()
                .map(|t| (&t.spec.position, t.placements.as_slice())),
            nominal,
        );
        PlacementSummary {
            follow_slope: slope_over(shifted.iter()),
            follow_slope_se: bootstrap_se(&shifted),
            planned,
            grasped: g.len(),
            grasp_error_cm: mean(g.iter().copied()),
            release_error_cm: mean(r.iter().copied()),
            mean_error_cm: if n > 0.0 {
                (g.iter().sum::<f64>() + r.iter().sum::<f64>()) / n
            } else {
                f64::NAN
            },
        }
    }
}

/// One shifted trial's (shift, error) pairs on each axis (cm): every
/// grasp and release of the trial against its shirt's shift.
type TrialPairs = [Vec<(f64, f64)>; 2];

/// The [`TrialPairs`] of every trial whose shirt lay off its nominal
/// place, over (where the shirt lay, the placements there).
fn shifted_pairs<'a>(
    trials: impl IntoIterator<Item = (&'a ShirtPosition, &'a [Placement])>,
    nominal: &NominalPositions,
) -> Vec<TrialPairs> {
    let mut out = Vec::new();
    for (at, placements) in trials {
        let base = at.label.split('#').next().unwrap_or(&at.label);
        let Some(n) = nominal.get(base) else {
            continue;
        };
        let shift = [(at.x - n[0]) * 100.0, (at.y - n[1]) * 100.0];
        if shift == [0.0, 0.0] {
            continue;
        }
        let mut pairs = TrialPairs::default();
        let errors = placements
            .iter()
            .flat_map(|p| [p.grasp_error_cm, p.release_error_cm])
            .flatten();
        for e in errors {
            for (axis, v) in pairs.iter_mut().enumerate() {
                v.push((shift[axis], e[axis]));
            }
        }
        out.push(pairs);
    }
    out
}

/// [`PlacementSummary::follow_slope`] of the trials' pairs: on each axis
/// a line fitted to all of them.
fn slope_over<'a>(trials: impl Iterator<Item = &'a TrialPairs> + Clone) -> Option<[f64; 2]> {
    let axis = |a: usize| -> Vec<(f64, f64)> {
        trials.clone().flat_map(|t| t[a].iter().copied()).collect()
    };
    Some([slope(&axis(0))?, slope(&axis(1))?])
}

/// [`PlacementSummary::follow_slope_se`] of the trials' pairs; `None`
/// for fewer than two shifted trials or when too few resamples have a
/// slope.
fn bootstrap_se(trials: &[TrialPairs]) -> Option<[f64; 2]> {
    use rand::{Rng, SeedableRng};
    if trials.len() < 2 {
        return None;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xf011_0e5e);
    let mut slopes: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    for _ in 0..FOLLOW_RESAMPLES {
        let draw: Vec<usize> = (0..trials.len())
            .map(|_| rng.random_range(0..trials.len()))
            .collect();
        if let Some(s) = slope_over(draw.iter().map(|&i| &trials[i])) {
            slopes[0].push(s[0]);
            slopes[1].push(s[1]);
        }
    }
    let sd = |v: &[f64]| -> Option<f64> {
        (v.len() >= FOLLOW_RESAMPLES / 2).then(|| {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
        })
    };
    Some([sd(&slopes[0])?, sd(&slopes[1])?])
}

/// [`PlacementSummary::follow_slope`] over (where the shirt lay, the
/// placements there).
#[cfg(test)]
fn follow_slope_of<'a>(
    trials: impl IntoIterator<Item = (&'a ShirtPosition, &'a [Placement])>,
    nominal: &NominalPositions,
) -> Option<[f64; 2]> {
    slope_over(shifted_pairs(trials, nominal).iter())
}

/// The least-squares slope of `y` on `x` over `(x, y)` pairs; `None` for
/// fewer than two pairs or no spread in `x`.
fn slope(pairs: &[(f64, f64)]) -> Option<f64> {
    let n = pairs.len() as f64;
    if pairs.len() < 2 {
        return None;
    }
    let (mx, my) = pairs
        .iter()
        .fold((0.0, 0.0), |(a, b), &(x, y)| (a + x / n, b + y / n));
    let (sxy, sxx) = pairs.iter().fold((0.0, 0.0), |(a, b), &(x, y)| {
        (a + (x - mx) * (y - my), b + (x - mx) * (x - mx))
    });
    (sxx > 0.0).then(|| sxy / sxx)
}

/// [`PlacementSummary`] of each kind of trial.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PlacementReport {
    /// The test pattern.
    pub test: PlacementSummary,
    /// The training patterns at the training positions.
    pub train: PlacementSummary,
    /// The test pattern blind.
    pub blind: PlacementSummary,
}

/// The headline results.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// The shirt positions' preset (`default`, `wide`), or `custom` for
    /// positions given one by one.
    pub layout: String,
    /// The MTRNN's data budget (`paper`: each training pattern once per
    /// training position; `double`: twice), or `custom`.
    pub budget: String,
    /// Share of the network's own prediction in the image channels at run
    /// time (`trials.mix_image`): the camera has `1 - image_mix` of the say.
    /// An `f32` like the setting, so that it is written as set (0.8, not
    /// 0.800000011920929).
    pub image_mix: f32,
    /// The image mix during the instruction phases, where it differs
    /// (`trials.mix_image_instructed`); absent: `image_mix` throughout.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_mix_instructed: Option<f32>,
    /// Where the trials' robot and camera were: `in-process` (the simulated
    /// cell in this process) or `ros` (a cell served over ROS 1, driven
    /// through `nextage-ros`).
    pub robot: String,
    /// Test-pattern trials run.
    pub trials: usize,
    /// Of those, successes.
    pub successes: usize,
    /// `successes / trials`.
    pub success_rate: f64,
    /// Mean over the test trials of the MSE per joint per step against the
    /// nominal demonstration, normalised units.
    pub mse_per_joint_step: f64,
    /// The same as tool-point error (cm).
    pub tip_error_cm: f64,
    /// Successes per subtask of the test pattern, `(successes, trials)`.
    pub per_subtask_success: BTreeMap<String, (usize, usize)>,
    /// Successes per test position, `(successes, trials)`.
    pub per_position_success: BTreeMap<String, (usize, usize)>,
    /// Training-pattern trials run.
    pub train_trials: usize,
    /// Of those, successes.
    pub train_successes: usize,
    /// Training-pattern MSE per joint per step.
    pub train_mse_per_joint_step: f64,
    /// Blind ablation (image mix 1, the same trials as the test pattern's):
    /// trials.
    pub blind_trials: usize,
    /// Of those, successes.
    pub blind_successes: usize,
    /// Where the trials grasped and released, against the demonstrator's
    /// plan from the same cloth.
    pub placement: PlacementReport,
    /// Leave-one-out nearest-centroid accuracy of per-subtask mean Cf
    /// labelled by instruction (test trials).
    pub cf_instruction_accuracy: f64,
    /// Same for Cs labelled by subtask.
    pub cs_subtask_accuracy: f64,
    /// All dynamics measures.
    pub dynamics: Option<DynamicsReport>,
    /// Radius of the end-of-instruction-phase Cf states (activation units).
    pub attractor_radius: f64,
    /// Median control-step time over every test step (ms).
    pub step_p50_ms: f64,
    /// 99th percentile (ms).
    pub step_p99_ms: f64,
    /// Held-out reconstruction MSE of the CAE (pixels in [0, 1]).
    pub cae_reconstruction_mse: f64,
    /// Fold stage told from the features (nearest centroid fitted on the
    /// training frames) on held-out start-of-subtask frames (the
    /// instruction phases) and the final frames of each test sequence.
    pub cae_stage_accuracy: f64,
    /// The same on the start-of-subtask frames alone (issue 5's measure).
    pub cae_start_stage_accuracy: f64,
    /// `[true stage][seen stage]` counts behind `cae_stage_accuracy`
    /// (stages: [`super::trial::STAGE_NAMES`]; "after D" and "after E" are
    /// separate centroids, and telling them apart counts, which is stricter
    /// than one "after D or E" stage).
    pub cae_stage_confusion: Vec<Vec<usize>>,
    /// The CAE stage.
    pub cae: CaeOutcome,
    /// The MTRNN stage.
    pub mtrnn: MtrnnOutcome,
    /// Error recovery.
    pub recovery: RecoveryReport,
    /// Faults handled over all trials, summed.
    pub faults: controller::Faults,
    /// The paper's figures.
    pub paper: PaperFigures,
    /// Stage wall times.
    pub stage_times: StageTimes,
    /// Wall time of the whole run (s).
    pub wall_s: f64,
    /// With the network in the shirt's frame (`mtrnn.shirt_frame`): the
    /// reference place and how far from the shirt's true place the camera
    /// located it; absent without.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shirt_frame: Option<ShirtFrameReport>,
}

/// [`Report::shirt_frame`].
#[derive(Clone, Debug, Serialize)]
pub struct ShirtFrameReport {
    /// The place the network's folds are learnt at `[x, y]` (m).
    pub reference: [f64; 2],
    /// Trials in which the camera located the shirt (every sighted one).
    pub located_trials: usize,
    /// Mean distance from the located place to the true one (mm).
    pub located_error_mm: f64,
    /// The largest (mm).
    pub located_max_error_mm: f64,
    /// The largest in depth (x, mm).
    pub located_max_error_x_mm: f64,
    /// The largest sideways (y, mm).
    pub located_max_error_y_mm: f64,
}

impl ShirtFrameReport {
    /// From every trial that located the shirt; `None` when the settings
    /// leave the shirt's frame off.
    fn of(config: &super::ExperimentConfig, r: &super::Results) -> Option<ShirtFrameReport> {
        if !config.mtrnn.shirt_frame {
            return None;
        }
        let reference = super::frame::reference_place(&config.data.train_positions).ok()?;
        let errors: Vec<[f64; 2]> = r
            .all()
            .filter_map(|t| {
                let l = t.located?;
                let p = &t.spec.position;
                Some([(l[0] - p.x).abs() * 1e3, (l[1] - p.y).abs() * 1e3])
            })
            .collect();
        let dist = |e: &[f64; 2]| e[0].hypot(e[1]);
        let max = |f: &dyn Fn(&[f64; 2]) -> f64| errors.iter().map(f).fold(0.0, f64::max);
        Some(ShirtFrameReport {
            reference,
            located_trials: errors.len(),
            located_error_mm: mean(errors.iter().map(dist)),
            located_max_error_mm: max(&dist),
            located_max_error_x_mm: max(&|e| e[0]),
            located_max_error_y_mm: max(&|e| e[1]),
        })
    }
}

/// What the report is made from.
pub struct Inputs<'a> {
    /// The settings.
    pub config: &'a ExperimentConfig,
    /// The trials.
    pub results: &'a Results,
    /// The normaliser.
    pub normaliser: &'a Normaliser,
    /// The 27-channel test references.
    pub test: &'a Dataset,
    /// The CAE stage.
    pub cae: &'a CaeOutcome,
    /// The MTRNN stage.
    pub mtrnn: &'a MtrnnOutcome,
    /// Held-out reconstruction MSE.
    pub recon_mse: f64,
    /// Fold-stage accuracy from features.
    pub stage_accuracy: f64,
    /// Frames it was measured on.
    pub stage_frames: usize,
    /// `[true][seen]` counts.
    pub stage_confusion: &'a [Vec<usize>],
    /// Fold-stage accuracy on the start-of-subtask frames alone.
    pub start_stage_accuracy: f64,
    /// How many.
    pub start_stage_frames: usize,
    /// The monitor's separation of each transition of the test pattern.
    pub separation: &'a [(String, f64)],
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn states(r: &TrialRun) -> TrialStates {
    TrialStates {
        cf: r.cf.clone(),
        cs: r.cs.clone(),
        segments: r.segments.clone(),
    }
}

/// Aggregates the trials.
///
/// # Errors
/// When the dynamics cannot be measured (too few subtasks).
pub fn build(i: &Inputs<'_>) -> Result<Report> {
    let r = i.results;
    let test = &r.test;
    let (per_subtask, per_position) = success_tallies(test);
    let dynamics = if test.is_empty() {
        None
    } else {
        let s: Vec<TrialStates> = test.iter().map(states).collect();
        dynamics::measure(&s).ok()
    };
    let mut steps: Vec<f64> = test
        .iter()
        .flat_map(|t| t.step_ms.iter().copied())
        .collect();
    let p50 = percentile(&mut steps, 0.5);
    let p99 = percentile(&mut steps, 0.99);
    let faults = total_faults(r.all());
    let recovery = recovery_report(r, i.separation);
    let successes = test.iter().filter(|t| t.success).count();
    Ok(Report {
        layout: super::Layout::of(i.config)
            .map_or("custom", |l| l.name())
            .to_string(),
        budget: super::Layout::of(i.config)
            .and_then(|l| super::Budget::of(i.config, l))
            .map_or("custom", |b| b.name())
            .to_string(),
        image_mix: i.config.trials.mix_image,
        image_mix_instructed: i.config.trials.mix_image_instructed,
        robot: "in-process".into(),
        trials: test.len(),
        successes,
        success_rate: successes as f64 / test.len().max(1) as f64,
        mse_per_joint_step: mean(test.iter().map(|t| t.mse_per_joint_step)),
        tip_error_cm: mean(test.iter().map(|t| t.tip_error_cm)),
        per_subtask_success: per_subtask,
        per_position_success: per_position,
        train_trials: r.train.len(),
        train_successes: r.train.iter().filter(|t| t.success).count(),
        train_mse_per_joint_step: mean(r.train.iter().map(|t| t.mse_per_joint_step)),
        blind_trials: r.blind.len(),
        blind_successes: r.blind.iter().filter(|t| t.success).count(),
        placement: {
            let nominal: NominalPositions = (i.config.data.train_positions.iter())
                .chain(&i.config.data.test_positions)
                .map(|p| (p.label.clone(), [p.x, p.y]))
                .collect();
            PlacementReport {
                test: PlacementSummary::of(test, &nominal),
                train: PlacementSummary::of(&r.train, &nominal),
                blind: PlacementSummary::of(&r.blind, &nominal),
            }
        },
        cf_instruction_accuracy: dynamics
            .as_ref()
            .map_or(f64::NAN, |d| d.cf_instruction_accuracy),
        cs_subtask_accuracy: dynamics
            .as_ref()
            .map_or(f64::NAN, |d| d.cs_subtask_accuracy),
        attractor_radius: dynamics.as_ref().map_or(f64::NAN, |d| d.attractor_radius),
        dynamics,
        step_p50_ms: p50,
        step_p99_ms: p99,
        cae_reconstruction_mse: i.recon_mse,
        cae_stage_accuracy: i.stage_accuracy,
        cae_start_stage_accuracy: i.start_stage_accuracy,
        cae_stage_confusion: i.stage_confusion.to_vec(),
        cae: i.cae.clone(),
        mtrnn: i.mtrnn.clone(),
        recovery,
        faults,
        paper: PaperFigures {
            trials: 24,
            successes: 24,
            mse_per_joint_step: 0.00331,
            tip_error_cm: 1.63,
        },
        stage_times: StageTimes::default(),
        wall_s: 0.0,
        shirt_frame: ShirtFrameReport::of(i.config, r),
    })
}

fn f(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "n/a".into()
    }
}

/// (successes, trials) by subtask or position name.
type Tally = BTreeMap<String, (usize, usize)>;

/// Successes of the test trials by subtask and by position (the label
/// before its `#`).
fn success_tallies(test: &[TrialRun]) -> (Tally, Tally) {
    let mut per_subtask = Tally::new();
    let mut per_position = Tally::new();
    for t in test {
        for (s, ok) in &t.subtask_success {
            let e = per_subtask.entry(s.name().to_string()).or_default();
            e.0 += *ok as usize;
            e.1 += 1;
        }
        let label = t
            .spec
            .position
            .label
            .split('#')
            .next()
            .unwrap_or_default()
            .to_string();
        let e = per_position.entry(label).or_default();
        e.0 += t.success as usize;
        e.1 += 1;
    }
    (per_subtask, per_position)
}

/// The controller's faults summed over `trials`.
fn total_faults<'a>(trials: impl Iterator<Item = &'a TrialRun>) -> controller::Faults {
    let mut faults = controller::Faults::default();
    for t in trials {
        let f = &t.faults;
        faults.frames_reused += f.frames_reused;
        faults.commands_rejected += f.commands_rejected;
        faults.overruns += f.overruns;
        faults.source_ended |= f.source_ended;
        faults.joints_clamped += f.joints_clamped;
        faults.steps_capped += f.steps_capped;
    }
    faults
}

/// The slip trials' tally: slipped, detected, recovered, false alarms and
/// slips the monitor could not see.
fn recovery_report(r: &Results, separation: &[(String, f64)]) -> RecoveryReport {
    let slipped: Vec<&TrialRun> = r.recovery.iter().filter(|t| t.slipped).collect();
    let repeated = |t: &TrialRun| t.attempts.len() > t.spec.subtasks.len();
    let recovered = slipped.iter().filter(|t| t.success).count();
    RecoveryReport {
        injected: r.recovery.len(),
        slipped: slipped.len(),
        detected: slipped.iter().filter(|t| repeated(t)).count(),
        recovered,
        recovered_strict: slipped
            .iter()
            .filter(|t| t.outcome_success == Some(true))
            .count(),
        recovery_rate: if slipped.is_empty() {
            f64::NAN
        } else {
            recovered as f64 / slipped.len() as f64
        },
        baseline_successes: r.no_recovery.iter().filter(|t| t.success).count(),
        false_alarms: r
            .recovery
            .iter()
            .filter(|t| !t.slipped && repeated(t))
            .count(),
        invisible: slipped
            .iter()
            .filter(|t| {
                let Some(k) = t.spec.slip.as_ref().map(|s| s.subtask) else {
                    return false;
                };
                let s = t.spec.subtasks[k];
                t.attempts
                    .iter()
                    .find(|a| a.subtask == s)
                    .and_then(|a| a.check.as_ref())
                    .is_some_and(|c| !c.decisive)
            })
            .count(),
        separation: separation.to_vec(),
    }
}

/// The report as Markdown.
pub fn markdown(r: &Report, i: &Inputs<'_>) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Folding experiment: report\n");
    let _ = writeln!(
        s,
        "Closed-loop trials of the untrained test pattern (B-A-C-E), the simulated Nextage driven only by the MTRNN's outputs, judged by the simulator's cloth state.\n"
    );
    summary_table(&mut s, r);
    per_subtask_and_position(&mut s, r);
    dynamics_section(&mut s, r);
    recovery_section(&mut s, r);
    cae_section(&mut s, r, i);
    mtrnn_trials_and_time(&mut s, r, i);
    s
}

/// The headline table: this run against the paper.
fn summary_table(s: &mut String, r: &Report) {
    let _ = writeln!(s, "| measure | this run | paper |");
    let _ = writeln!(s, "|---|---|---|");
    let _ = writeln!(
        s,
        "| successful test trials | {}/{} | {}/{} |",
        r.successes, r.trials, r.paper.successes, r.paper.trials
    );
    let _ = writeln!(
        s,
        "| MSE per joint per step (normalised) | {} | {} |",
        f(r.mse_per_joint_step, 5),
        r.paper.mse_per_joint_step
    );
    let _ = writeln!(
        s,
        "| tool-point error (cm) | {} | {} |",
        f(r.tip_error_cm, 2),
        r.paper.tip_error_cm
    );
    let _ = writeln!(
        s,
        "| training-pattern trials | {}/{} (MSE {}) | - |",
        r.train_successes,
        r.train_trials,
        f(r.train_mse_per_joint_step, 5)
    );
    let _ = writeln!(
        s,
        "| test pattern blind (camera features cut off) | {}/{} | - |",
        r.blind_successes, r.blind_trials
    );
    if let Some(sf) = &r.shirt_frame {
        let _ = writeln!(
            s,
            "| shirt's frame: shirt located from the camera, mean / largest error (mm), {} trials | {} / {} (depth {}, sideways {}) | - |",
            sf.located_trials,
            f(sf.located_error_mm, 2),
            f(sf.located_max_error_mm, 2),
            f(sf.located_max_error_x_mm, 2),
            f(sf.located_max_error_y_mm, 2)
        );
    }
    let pl = &r.placement;
    let _ = writeln!(
        s,
        "| grasp / release placement error, test (cm) | {} / {} | - |",
        f(pl.test.grasp_error_cm, 2),
        f(pl.test.release_error_cm, 2)
    );
    let _ = writeln!(
        s,
        "| grasp / release placement error, training patterns (cm) | {} / {} | - |",
        f(pl.train.grasp_error_cm, 2),
        f(pl.train.release_error_cm, 2)
    );
    if let Some([x, y]) = pl.train.follow_slope {
        let se = |a: usize| {
            pl.train
                .follow_slope_se
                .map_or_else(String::new, |e| format!(" ± {}", f(e[a], 2)))
        };
        let _ = writeln!(
            s,
            "| follow slope x / y, training patterns (0: the folds follow the shirt's shift, -1: they ignore it; ± its bootstrap standard error) | {}{} / {}{} | - |",
            f(x, 2),
            se(0),
            f(y, 2),
            se(1)
        );
    }
    let _ = writeln!(
        s,
        "| control step p50 / p99 (ms) | {} / {} | 150 ms cycle |",
        f(r.step_p50_ms, 2),
        f(r.step_p99_ms, 2)
    );
}

/// Successes of the test pattern by subtask and by position.
fn per_subtask_and_position(s: &mut String, r: &Report) {
    let _ = writeln!(s, "\n## Per subtask (test pattern)\n");
    let _ = writeln!(s, "| subtask | successes |");
    let _ = writeln!(s, "|---|---|");
    for (k, (a, b)) in &r.per_subtask_success {
        let _ = writeln!(s, "| {k} | {a}/{b} |");
    }
    let _ = writeln!(s, "\n## Per position (test pattern)\n");
    let _ = writeln!(s, "| position | successes |");
    let _ = writeln!(s, "|---|---|");
    for (k, (a, b)) in &r.per_position_success {
        let _ = writeln!(s, "| {k} | {a}/{b} |");
    }
}

/// The internal-dynamics claims (Figs. 5-6 of the paper).
fn dynamics_section(s: &mut String, r: &Report) {
    let _ = writeln!(s, "\n## Internal dynamics\n");
    if let Some(d) = &r.dynamics {
        let _ = writeln!(
            s,
            "Points: the mean Cf / Cs state over each subtask of each test trial ({} points).\n",
            d.points
        );
        let _ = writeln!(s, "| claim | measure | value |");
        let _ = writeln!(s, "|---|---|---|");
        let _ = writeln!(
            s,
            "| Cf clusters by instruction (B and E together) | leave-one-out nearest-centroid accuracy / silhouette | {} / {} |",
            f(d.cf_instruction_accuracy, 3),
            f(d.cf_instruction_silhouette, 3)
        );
        let _ = writeln!(
            s,
            "| Cs separates the four subtasks | leave-one-out nearest-centroid accuracy / silhouette | {} / {} |",
            f(d.cs_subtask_accuracy, 3),
            f(d.cs_subtask_silhouette, 3)
        );
        let _ = writeln!(
            s,
            "| (for contrast) Cf by subtask | nearest-centroid accuracy | {} |",
            f(d.cf_subtask_accuracy, 3)
        );
        let _ = writeln!(
            s,
            "| point attractor | radius of the end-of-instruction-phase Cf states of one subtask across all trials, largest over subtasks (absolute / relative to the Cf cloud's RMS spread; all subtasks together, for contrast) | {} / {} ({}) |",
            f(d.attractor_radius, 4),
            f(d.attractor_radius_relative, 4),
            f(d.attractor_radius_all, 4)
        );
    } else {
        let _ = writeln!(s, "Too few test subtasks to measure.");
    }
}

/// The slip trials and the stage monitor's separation.
fn recovery_section(s: &mut String, r: &Report) {
    let _ = writeln!(s, "\n## Error recovery\n");
    let v = &r.recovery;
    let _ = writeln!(
        s,
        "Injected grasp slips (the grasp holds nothing) in single-arm subtasks of the test pattern: {} trials, {} slipped, {} detected from the image features and repeated, {} ended in success (recovery rate {}; judged as trials without slips are, every planned subtask's last attempt from the cloth before it), {} by the whole-run verdict (the end state against the nominal chain of B-A-C-E from the start, where the chain's own small errors compound, so it is not a subset); without recovery {} of the same trials succeeded. Slips the monitor could not see: {}. False alarms: {}.",
        v.injected,
        v.slipped,
        v.detected,
        v.recovered,
        f(v.recovery_rate, 3),
        v.recovered_strict,
        v.baseline_successes,
        v.invisible,
        v.false_alarms
    );
    let _ = writeln!(
        s,
        "\nStage separation of each subtask of the test pattern (share of the two stages' training frames the nearer centroid assigns correctly; a check is decisive from 0.95): {}.",
        v.separation
            .iter()
            .map(|(k, x)| format!("{k} {}", f(*x, 2)))
            .collect::<Vec<_>>()
            .join(", ")
    );
}

/// The CAE stage's fresh starts, if it made any: which seeds stalled and
/// which was kept.
fn cae_restarts_line(cae: &CaeOutcome) -> Option<String> {
    if cae.runs.len() < 2 && !cae.stalled {
        return None;
    }
    let pct = |u: Option<f64>| u.map_or_else(|| "-".into(), |u| format!("{:.0}%", 100.0 * u));
    let runs: Vec<String> = cae
        .runs
        .iter()
        .map(|r| format!("seed {} {}", r.seed, pct(r.unexplained)))
        .collect();
    let kept = cae.seed.map_or_else(|| "-".into(), |s| s.to_string());
    Some(format!(
        "{} (the share of the held-out frames' variance each training run left unexplained: {}). Kept: seed {kept}.",
        if cae.stalled {
            "**Every training run of the CAE stalled**: its features may not tell the fold stages or the shirt's place apart"
        } else {
            "The CAE stalled and was started afresh from another seed"
        },
        runs.join(", ")
    ))
}

/// The CAE's training, reconstruction and fold-stage confusion.
fn cae_section(s: &mut String, r: &Report, i: &Inputs<'_>) {
    let _ = writeln!(s, "\n## CAE\n");
    let _ = writeln!(
        s,
        "{} epochs ({:.0} s) on {} frames ({} extra positions demonstrated for the CAE alone), best held-out loss {}; held-out reconstruction MSE {}. Fold stage from the features (nearest centroid fitted on training frames, seven stages with after D and after E apart): {}% of {} held-out start-of-subtask frames; {}% of {} with the final frames of each sequence.",
        r.cae.epochs_run,
        r.cae.seconds,
        r.cae.train_frames,
        i.config.cae.extra_positions,
        r.cae.best_val_loss.map_or_else(|| "- (no epoch ran)".into(), |l| f(l, 5)),
        f(r.cae_reconstruction_mse, 5),
        f(100.0 * r.cae_start_stage_accuracy, 1),
        i.start_stage_frames,
        f(100.0 * r.cae_stage_accuracy, 1),
        i.stage_frames
    );
    if let Some(line) = cae_restarts_line(&r.cae) {
        let _ = writeln!(s, "\n{line}");
    }
    let _ = writeln!(s, "\nConfusion (rows: true stage, columns: seen):\n");
    let names = super::trial::STAGE_NAMES;
    let _ = writeln!(s, "| | {} |", names.join(" | "));
    let _ = writeln!(s, "|---|{}", "---|".repeat(names.len()));
    for (k, row) in r.cae_stage_confusion.iter().enumerate() {
        let cells: Vec<String> = row.iter().map(|v| v.to_string()).collect();
        let _ = writeln!(s, "| {} | {} |", names[k], cells.join(" | "));
    }
}

/// The MTRNN's training, every trial, and the stage times.
fn mtrnn_trials_and_time(s: &mut String, r: &Report, i: &Inputs<'_>) {
    let _ = writeln!(s, "\n## MTRNN\n");
    let _ = writeln!(
        s,
        "{} epochs ({:.0} s), final training loss {}.",
        r.mtrnn.epochs,
        r.mtrnn.seconds,
        r.mtrnn
            .final_loss
            .map_or_else(|| "- (no epoch ran)".into(), |l| format!("{l:.3e}"))
    );
    if let Some(a) = &r.mtrnn.aggregate {
        let _ = writeln!(
            s,
            "\nSecond round (`mtrnn.aggregate`): the first round folded {} of the {} training sequences in closed loop; their rollouts, relabelled, joined the data for {} more epochs on {} sequences ({:.0} s with the rollouts), final training loss {}. The time above includes it.",
            a.rollout_successes,
            a.rollouts,
            a.epochs,
            a.sequences,
            a.seconds,
            a.final_loss
                .map_or_else(|| "-".into(), |l| format!("{l:.3e}"))
        );
    }
    let _ = writeln!(s, "\n## Trials\n");
    let _ = writeln!(s, "| trial | result | MSE | tip (cm) | note |");
    let _ = writeln!(s, "|---|---|---|---|---|");
    for t in i.results.all() {
        let _ = writeln!(
            s,
            "| {} ({}) | {} | {} | {} | {} |",
            t.spec.label,
            t.spec.position.label,
            if t.success { "success" } else { "failure" },
            f(t.mse_per_joint_step, 5),
            f(t.tip_error_cm, 2),
            t.reason.clone().unwrap_or_default()
        );
    }
    let _ = writeln!(s, "\n## Time\n");
    let st = &r.stage_times;
    let _ = writeln!(
        s,
        "data {:.0} s, CAE {:.0} s, features {:.0} s, MTRNN {:.0} s, trials {:.0} s, report {:.0} s; total {:.0} s (cached stages count 0).",
        st.data_s, st.cae_s, st.features_s, st.mtrnn_s, st.trials_s, st.report_s, r.wall_s
    );
}

/// Writes `report.json`, `report.md` and `trials.json`.
///
/// # Errors
/// When a file cannot be written.
pub fn write(r: &Report, i: &Inputs<'_>, out: &Path) -> Result<()> {
    atomic_write(
        &out.join("report.json"),
        serde_json::to_string_pretty(r)?.as_bytes(),
    )?;
    atomic_write(&out.join("report.md"), markdown(r, i).as_bytes())?;
    let all: Vec<&TrialRun> = i.results.all().collect();
    atomic_write(
        &out.join("trials.json"),
        serde_json::to_string_pretty(&all)?.as_bytes(),
    )?;
    Ok(())
}

/// The figures: generated vs reference joints (Fig. 4), the Cf PCA
/// trajectory (Fig. 5), per-subtask mean Cf and Cs (Fig. 6), and the GIF.
///
/// # Errors
/// When drawing or writing fails.
pub fn figures(i: &Inputs<'_>, out: &Path) -> Result<()> {
    let Some(trial) = i
        .results
        .test
        .iter()
        .find(|t| !t.frames.is_empty())
        .or(i.results.test.first())
    else {
        return Ok(());
    };
    joints_figure(i, trial, &out.join("fig4_joints.png"))?;
    cf_figure(trial, &out.join("fig5_cf_pca.png"))?;
    subtask_means_figure(i, &out.join("fig6_subtask_means.png"))?;
    if !trial.frames.is_empty() {
        let (h, w) = (
            i.config.data.world.camera.height,
            i.config.data.world.camera.width,
        );
        gif_frames(
            &trial.frames,
            &trial.segments,
            w,
            h,
            &out.join("test_trial.gif"),
        )?;
    }
    Ok(())
}

/// Fig. 4: `trial`'s generated joints against the demonstrator's
/// reference, normalised, into `path`.
fn joints_figure(i: &Inputs<'_>, trial: &TrialRun, path: &Path) -> Result<()> {
    let names = super::joint_names(i.normaliser.layout())?;
    let norm = |q: &[f64; 12]| super::trial::normalised_joints(i.normaliser, q);
    let n = trial
        .joints
        .len()
        .min(trial.reference.len().saturating_sub(1));
    let generated: Vec<Vec<f32>> = trial.joints[..n].iter().map(norm).collect::<Result<_>>()?;
    let reference: Vec<Vec<f32>> = trial.reference[1..=n]
        .iter()
        .map(norm)
        .collect::<Result<_>>()?;
    figures::channels(
        path,
        &format!(
            "{}: generated (thin) vs demonstrator reference (thick), normalised joints",
            trial.spec.label
        ),
        &names,
        &generated,
        &reference,
        &trial.segments,
    )
}

/// Fig. 5: `trial`'s Cf trajectory on its first three principal
/// components, into `path`.
fn cf_figure(trial: &TrialRun, path: &Path) -> Result<()> {
    let cf: Vec<&Vec<f32>> = trial.cf.iter().collect();
    let pca = dynamics::group_pca(&cf, 3)?;
    let traj: Vec<Vec<f64>> = trial
        .cf
        .iter()
        .map(|r| pca.transform(&r.iter().map(|&v| v as f64).collect::<Vec<_>>()))
        .collect();
    figures::pca_trajectory(
        path,
        "Cf",
        &traj,
        &pca.explained_variance_ratio,
        &trial.segments,
    )
}

/// Fig. 6: the test trials' mean Cf per subtask by instruction and mean
/// Cs by subtask, each on two principal components, into `path`; nothing
/// with fewer than three subtask means.
fn subtask_means_figure(i: &Inputs<'_>, path: &Path) -> Result<()> {
    let s: Vec<TrialStates> = i.results.test.iter().map(states).collect();
    let Ok(m) = dynamics::subtask_means(&s) else {
        return Ok(());
    };
    if m.cf.len() < 3 {
        return Ok(());
    }
    let pf = mtrnn::Pca::fit(&m.cf, 2)?;
    let ps = mtrnn::Pca::fit(&m.cs, 2)?;
    let cfp = pf.transform_all(&m.cf);
    let csp = ps.transform_all(&m.cs);
    let inames: Vec<String> = ["Right", "Left", "Up"].map(String::from).to_vec();
    let r2 = |p: &mtrnn::Pca| {
        [
            p.explained_variance_ratio.first().copied().unwrap_or(0.0),
            p.explained_variance_ratio.get(1).copied().unwrap_or(0.0),
        ]
    };
    figures::scatters(
        path,
        &[
            Scatter {
                title: "mean Cf per subtask, by instruction".into(),
                points: &cfp,
                labels: &m.instruction,
                names: &inames,
                ratio: r2(&pf),
            },
            Scatter {
                title: "mean Cs per subtask, by subtask".into(),
                points: &csp,
                labels: &m.subtask,
                names: &m.names,
                ratio: r2(&ps),
            },
        ],
    )
}

/// The head camera's view of a run (`frames[t]` after step `t`), every
/// other step, scaled up, with the subtask and phase written below.
///
/// # Errors
/// When encoding or writing fails, or there are no segments.
pub fn gif_frames(
    frames: &[Vec<u8>],
    segments: &[crate::dynamics::Segment],
    fw: u32,
    fh: u32,
    path: &Path,
) -> Result<()> {
    let stride = 2usize;
    anyhow::ensure!(!segments.is_empty(), "no segments to label the frames with");
    let captioned = (0..frames.len()).step_by(stride).map(|t| {
        let seg = segments
            .iter()
            .find(|s| s.start <= t && t < s.end)
            .unwrap_or(&segments[segments.len() - 1]);
        let phase = if t < seg.behaviour {
            format!(
                "instruction {}",
                ["Right", "Left", "Up"][seg.instruction.min(2)]
            )
        } else {
            "behaviour".into()
        };
        (frames[t].as_slice(), format!("{} | {phase}", seg.subtask))
    });
    // The paper's control period is 0.15 s per step.
    let scale = (224 / fw.max(1)).max(1);
    plot::write_gif(path, fw, fh, scale, (150 * stride) as u32, captioned)
}

#[cfg(test)]
mod tests {
    use super::*;
    use foldsim::Subtask;

    fn at(label: &str, x: f64, y: f64) -> ShirtPosition {
        ShirtPosition::new(label, x, y)
    }

    fn placed(grasp: [f64; 2], release: [f64; 2]) -> Placement {
        Placement {
            attempt: 0,
            subtask: Subtask::E,
            arm: 0,
            grasp_error_cm: Some(grasp),
            release_error_cm: Some(release),
            grasp_step: Some(60),
            release_step: Some(114),
        }
    }

    /// Trials `p2#1`, `p2#2`, ... at p2 (0.285, 0.02) moved by `shifts` (cm).
    fn shifted_p2(shifts: &[[f64; 2]]) -> Vec<ShirtPosition> {
        shifts
            .iter()
            .enumerate()
            .map(|(i, d)| {
                at(
                    &format!("p2#{}", i + 1),
                    0.285 + d[0] / 100.0,
                    0.02 + d[1] / 100.0,
                )
            })
            .collect()
    }

    #[test]
    fn the_follow_slope_is_0_for_folds_that_follow_and_minus_1_for_folds_that_do_not() {
        let nominal: NominalPositions = [("p2".to_string(), [0.285, 0.02])].into();
        let shifts = [[0.3, -0.1], [-0.2, 0.4], [0.1, 0.25], [-0.35, -0.3]];
        let places = shifted_p2(&shifts);
        // Folds placed where the shirt lay unshifted: the error is minus the shift.
        let ignore: Vec<Vec<Placement>> = shifts
            .iter()
            .map(|d| vec![placed([0.5 - d[0], -1.0 - d[1]], [0.2 - d[0], -d[1]])])
            .collect();
        let s = follow_slope_of(
            places.iter().zip(ignore.iter().map(Vec::as_slice)),
            &nominal,
        )
        .unwrap();
        assert!(
            (s[0] + 1.0).abs() < 1e-9 && (s[1] + 1.0).abs() < 1e-9,
            "{s:?}"
        );
        // Folds that move with the shirt: the error does not depend on it.
        let follow: Vec<Vec<Placement>> = shifts
            .iter()
            .map(|_| vec![placed([0.5, -1.0], [0.5, -1.0])])
            .collect();
        let s = follow_slope_of(
            places.iter().zip(follow.iter().map(Vec::as_slice)),
            &nominal,
        )
        .unwrap();
        assert!(s[0].abs() < 1e-9 && s[1].abs() < 1e-9, "{s:?}");
        // Unshifted trials and unknown positions are left out; with no
        // shifted trial there is no slope.
        let still = [at("p2#0", 0.285, 0.02), at("q9#1", 0.3, 0.0)];
        let one = [placed([1.0, 1.0], [1.0, 1.0])];
        assert_eq!(
            follow_slope_of(still.iter().map(|p| (p, &one[..])), &nominal),
            None
        );
    }

    #[test]
    fn the_follow_slopes_standard_error_is_0_for_exact_folds_and_grows_with_scatter() {
        let nominal: NominalPositions = [("p2".to_string(), [0.285, 0.02])].into();
        let shifts = [
            [0.3, -0.1],
            [-0.2, 0.4],
            [0.1, 0.25],
            [-0.35, -0.3],
            [0.2, 0.1],
        ];
        let places = shifted_p2(&shifts);
        let pairs = |scatter: f64| {
            let placements: Vec<Vec<Placement>> = shifts
                .iter()
                .enumerate()
                .map(|(i, d)| {
                    let n = scatter * [1.0, -1.0, 0.5, -0.5, 0.0][i];
                    vec![placed([-d[0] + n, -d[1] + n], [-d[0], -d[1] + n])]
                })
                .collect();
            shifted_pairs(
                places.iter().zip(placements.iter().map(Vec::as_slice)),
                &nominal,
            )
        };
        // Folds that ignore the shirt exactly: every resample's slope is -1.
        let exact = bootstrap_se(&pairs(0.0)).unwrap();
        assert!(exact[0] < 1e-9 && exact[1] < 1e-9, "{exact:?}");
        // Scatter about the line: an error that grows with it, the same
        // on every call (a fixed seed).
        let some = bootstrap_se(&pairs(0.2)).unwrap();
        let more = bootstrap_se(&pairs(0.6)).unwrap();
        assert!(
            some[1] > 0.01 && more[1] > 2.0 * some[1],
            "{some:?} {more:?}"
        );
        assert_eq!(bootstrap_se(&pairs(0.2)), Some(some));
        // One shifted trial gives no error.
        assert_eq!(bootstrap_se(&pairs(0.2)[..1]), None);
    }

    #[test]
    fn a_slope_needs_two_points_and_a_spread() {
        assert_eq!(slope(&[(1.0, 2.0)]), None);
        assert_eq!(slope(&[(1.0, 2.0), (1.0, 3.0)]), None);
        assert_eq!(slope(&[(0.0, 1.0), (2.0, 0.0)]), Some(-0.5));
    }
}
