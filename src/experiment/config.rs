//! The experiment's settings: every stage's knobs, with the paper's set-up
//! as the default and a small smoke configuration for CI.

use foldsim::{test_positions, training_positions, ShirtPosition, WorldConfig};
use serde::{Deserialize, Serialize};

/// Settings of the whole experiment. Serialised into the run directory as
/// `config.json`; each stage's part decides whether a cached result of that
/// stage can be reused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// The data stage.
    pub data: DataConfig,
    /// The CAE stage.
    pub cae: CaeStage,
    /// The MTRNN stage.
    pub mtrnn: MtrnnStage,
    /// The closed-loop trials.
    pub trials: TrialConfig,
}

/// Simulated cell and demonstrations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// The cell: shirt, table, camera, demonstrator.
    pub world: WorldConfig,
    /// Where the shirt lies in the training demonstrations.
    pub train_positions: Vec<ShirtPosition>,
    /// Where it lies in the test trials.
    pub test_positions: Vec<ShirtPosition>,
    /// Base seed of the demonstrations' variation.
    pub seed: u64,
    /// Mask the arms out of the camera frames (`controller::ArmMask`),
    /// from the joint angles, the kinematic model and the head camera's
    /// calibration: the demonstrations' frames before anything trains on
    /// them, and the live frames in every trial. The default
    /// ([`default_arm_mask`]): a 1 px margin, each episode's mask starting
    /// from the view without the arms (`background`). `None` (`null`)
    /// leaves the frames as the camera gives them.
    #[serde(default = "default_arm_mask")]
    pub arm_mask: Option<controller::ArmMaskConfig>,
}

/// The experiment's arm mask (session 14's default, `docs/experiment.md`,
/// *The arm mask from the view without the arms*): a 1 px margin, and each
/// episode's mask started from the view without the arms.
pub fn default_arm_mask() -> Option<controller::ArmMaskConfig> {
    Some(DEFAULT_MASK)
}

/// [`default_arm_mask`]'s settings.
pub const DEFAULT_MASK: controller::ArmMaskConfig = controller::ArmMaskConfig {
    margin_px: 1.0,
    background: true,
};

/// CAE training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaeStage {
    /// Largest number of epochs.
    pub epochs: usize,
    /// Mini-batches per epoch.
    pub steps_per_epoch: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Early-stopping patience (epochs).
    pub patience: usize,
    /// Batch norm on (Table II) or off.
    pub batch_norm: bool,
    /// Image features (the paper: 10).
    pub features: usize,
    /// Seed of weights, shuffling and augmentation.
    pub seed: u64,
    /// Extra shirt positions, drawn at random (seeded by the data seed)
    /// in the rectangle the training positions span, at which the training
    /// patterns are demonstrated once more for the CAE alone: their camera
    /// frames join the CAE's training frames; the MTRNN never sees them.
    /// 0 trains the CAE on the MTRNN's training frames only, as the paper
    /// does. With only the four training positions the features encode the
    /// shirt's position as four separate codes as far apart as the fold
    /// stages (see `docs/experiment.md`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub extra_positions: usize,
    /// Fresh starts allowed when a training run stalls: a run that leaves
    /// more than [`CaeStage::stall_fraction`] of its held-out frames'
    /// variance unexplained is trained again from the next seed of
    /// [`CaeStage::attempt_seed`], up to this many times, and the first run
    /// that does not stall is kept (the one with the lowest held-out loss
    /// when all stall). The held-out frames are of demonstrations of the
    /// training patterns at the training positions, so nothing is chosen on
    /// the test pattern or the test positions. 0 keeps the first run
    /// whatever it reaches.
    #[serde(default = "default_cae_restarts")]
    pub restarts: usize,
    /// A run has stalled when its best held-out loss is above this fraction
    /// of the held-out frames' loss about their own mean frame
    /// ([`cae::Frames::mean_frame_mse`]). A CAE that trains leaves about a
    /// fifth (0.16 to 0.23 in the runs measured, `docs/experiment.md`, *A
    /// CAE that stalls, started afresh*); the one that stalled left 0.78. Above 1, only runs worse than the mean frame
    /// count as stalled.
    #[serde(default = "default_stall_fraction")]
    pub stall_fraction: f64,
}

/// [`CaeStage::restarts`]' default (settings written before it existed read
/// with it; their stages' keys differ, so those stages are made again).
fn default_cae_restarts() -> usize {
    2
}

/// [`CaeStage::stall_fraction`]'s default.
fn default_stall_fraction() -> f64 {
    0.5
}

/// Whether `n` is 0 (settings written without a field that is 0 read the
/// same, and cached stages of runs made before the field existed stay
/// valid).
fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// MTRNN training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MtrnnStage {
    /// Fast-context neurons (the paper: 80).
    pub cf: usize,
    /// Slow-context neurons (the paper: 20).
    pub cs: usize,
    /// Time constants of IO, Cf and Cs (the paper: 1, 5, 70).
    pub tau: [f64; 3],
    /// Training epochs (passes over the training sequences).
    pub epochs: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Gradient-norm clipping.
    pub clip_grad_norm: f64,
    /// Gaussian noise added to the motor and image inputs in training.
    pub input_noise_std: f64,
    /// Share of the network's own prediction in the motor inputs during
    /// training (the rest is the teacher signal).
    pub train_mix_motor: f64,
    /// Same for the image features.
    pub train_mix_image: f64,
    /// Seed of weights and noise (of the first ensemble member; member `k`
    /// has [`MtrnnStage::member_seed`]).
    pub seed: u64,
    /// Ensemble members: this many MTRNNs trained alike from different
    /// seeds, run side by side in the trials on the same input, their
    /// outputs averaged ([`controller::Ensemble`]). 1: a single MTRNN, as
    /// in the paper. None of them is chosen over another. Default 5.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub ensemble: usize,
    /// Also train on suffixes of the training sequences: for each `k`
    /// here (0 = the first subtask), every sequence from the instruction
    /// phase of its `k`-th subtask on, started from the initial state
    /// ([`crate::experiment::models::training_sequences`]). Empty: the
    /// whole sequences only, as in the paper. Default `[3]`: the last
    /// subtask (D or E) is also learnt from the initial state, so that the
    /// instruction, not the order of the folds before it, decides it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub suffixes: Vec<usize>,
    /// How the learning rate changes over the epochs
    /// ([`mtrnn::LrSchedule`]; absent: constant, as before it existed, so
    /// older run directories keep their keys).
    #[serde(default, skip_serializing_if = "mtrnn::LrSchedule::is_constant")]
    pub lr_schedule: mtrnn::LrSchedule,
    /// Each member ends with the average of its parameters over the last
    /// epochs, from this fraction of them on ([`mtrnn::WeightAverage`]).
    /// Absent: the last epoch's parameters, as before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weight_average: Option<f64>,
    /// Loss weight of the joint and gripper channels against the image
    /// features' 1 (the instructions, given from outside, weigh 0).
    /// Absent: 1, as before it existed.
    #[serde(default = "unit", skip_serializing_if = "is_unit")]
    pub motor_loss_weight: f64,
    /// Most sequences per optimizer step ([`mtrnn::TrainConfig::batch_size`]:
    /// each epoch deals its shuffled sequences into batches of near-equal
    /// size with an even share of whole sequences and suffixes). Default 6
    /// (8 steps per epoch on the 48 sequences of the double budget), with
    /// 2500 epochs (5000 at the paper's budget, [`Budget::apply`]): the
    /// full batch's 8000-epoch training loss in a third of the time
    /// (`docs/experiment.md`, *Mini-batches*). Absent from a
    /// settings file: full batch, one step per epoch, as before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batch_size: Option<usize>,
    /// Loss weight of the steps around the contacts: every step within
    /// [`MtrnnStage::contact_window`] steps of one where a recorded gripper
    /// value changes (the close and release phases of every fold) weighs
    /// this much, the others 1 ([`mtrnn::Sequence::with_step_weights`]).
    /// Default and absent: 1, no step weights, as before it existed.
    #[serde(default = "unit", skip_serializing_if = "is_unit")]
    pub contact_weight: f64,
    /// How many steps before and after a gripper change
    /// [`MtrnnStage::contact_weight`] covers. Default 3 (left out of
    /// `config.json` then).
    #[serde(
        default = "default_contact_window",
        skip_serializing_if = "is_default_contact_window"
    )]
    pub contact_window: usize,
    /// How far the joint channels' loss weights follow their reach on the
    /// tool point: each joint channel weighs `(1 - k) + k * r`, where `r`
    /// is the channel's mean squared tool-point displacement per unit of
    /// its normalised value over the training demonstrations (the
    /// `nextage` model's forward kinematics), scaled to a mean of 1 over
    /// the joint channels ([`crate::experiment::models::kinematic_loss_weights`]).
    /// 0 (the default, left out of `config.json`): every joint channel
    /// weighs the same, as before it existed; 1: the weights follow the
    /// reach alone.
    #[serde(default, skip_serializing_if = "is_zero_f64")]
    pub kinematic_weight: f64,
    /// Also connect the IO neurons to themselves (IO->IO), beside the
    /// paper's mask (IO<->Cf, Cf<->Cf, Cf<->Cs, Cs<->Cs;
    /// [`mtrnn::MtrnnConfig::yamashita_tani`]). Without it an input
    /// reaches the IO outputs only through Cf, two steps later and through
    /// Cf's leak. False (the default, left out of `config.json`): the
    /// paper's mask.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub io_to_io: bool,
    /// Give the MTRNN the image features through their logit
    /// (`sequencer::NormaliserConfig::logit`): the CAE's sigmoid features
    /// saturate (in the default run eight of ten come within 0.06 of both
    /// 0 and 1 over the demonstrations, and the shirt's place switches
    /// them between the ends), and the logit
    /// spreads a saturated code out again, closer to linear in what the
    /// encoder saw. False (the default, left out of `config.json`): the
    /// features min-max scaled as they are.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub image_logit: bool,
    /// Learn and generate the folds in the shirt's frame
    /// ([`crate::experiment::frame`]): the training sequences' joints
    /// moved (by the arms' inverse kinematics) to the folds of a shirt at
    /// the mean training position, and in the trials the network's folds
    /// moved to where the camera shows the shirt (located in the frame
    /// without the arms the arm mask starts from; the blind ablation
    /// locates nothing and folds at the reference place). Needs
    /// `data.arm_mask` with `background`. False (the default, left out of
    /// `config.json`): the robot's own joints, as in the paper.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub shirt_frame: bool,
    /// A second round of training on the trained ensemble's own camera
    /// features, relabelled by the demonstrator (in the spirit of DAgger,
    /// [`AggregateConfig`]). Default: [`AggregateConfig::default`]. Absent
    /// from a settings file: one round, as before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aggregate: Option<AggregateConfig>,
}

/// [`MtrnnStage::aggregate`]: after the members are trained, the ensemble
/// runs every training sequence's pattern at that sequence's shirt
/// position in closed loop (as in the trials, no slip, the shirt exactly
/// there); each rollout becomes a new training sequence, its image
/// channels the features the camera gave the network, its joints and
/// grippers the demonstrator's: by default the nominal demonstration of
/// the same pattern from the same position (what the rollout should have
/// done, step for step), or each subtask planned from the cloth the
/// rollout left ([`AggregateConfig::relabel`]); the
/// members then go on from their weights on the recorded and the
/// relabelled sequences together (the relabelled ones with the same
/// suffixes). Only training patterns at training positions are rolled out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AggregateConfig {
    /// Epochs of the second round.
    pub epochs: usize,
    /// Adam learning rate of the second round.
    pub lr: f64,
    /// The rollouts' share of the network's own prediction in the image
    /// inputs (as [`TrialConfig::mix_image`]).
    pub mix_image: f32,
    /// The rollouts' largest joint change per step (rad, as
    /// [`TrialConfig::max_joint_step`]).
    pub max_joint_step: f64,
    /// Each rollout's shirt shifted from its sequence's position by up to
    /// this much in x and in y (m, at most 0.005), drawn per sequence
    /// from the MTRNN seed, and the relabelled motion the demonstrator's
    /// from the shifted place, as the trials shift the shirt
    /// ([`TrialConfig::position_jitter`]). 0, the default and left out of
    /// `config.json`: exactly at the sequence's position.
    #[serde(default, skip_serializing_if = "is_zero_f64")]
    pub shift: f64,
    /// What each rollout's joints and grippers are relabelled with:
    /// [`Relabel::Nominal`] (the default, left out of `config.json`) or
    /// [`Relabel::Actual`].
    #[serde(default, skip_serializing_if = "Relabel::is_nominal")]
    pub relabel: Relabel,
    /// The weight of the relabelled rollouts' image channels in the
    /// second round's loss (in [0, 1]). The rollout's features are what
    /// the camera gave while the network moved, so they are the inputs a
    /// DAgger expert is asked about; as targets they say what the
    /// network's own motion made the camera see next, which the relabelled
    /// motion does not make. 0: inputs only (the image channels are always
    /// observed in training, `train_mix_image` 0 by default). 1, the
    /// default and left out of `config.json`: targets like every channel.
    /// The recorded sequences keep theirs.
    #[serde(default = "unit", skip_serializing_if = "is_unit")]
    pub image_loss: f64,
}

/// The demonstrator's motion that a rollout of the second round is
/// relabelled with ([`AggregateConfig::relabel`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Relabel {
    /// The nominal demonstration from the rollout's start: every subtask
    /// planned from the cloth as the demonstrator's own earlier folds
    /// would have left it.
    #[default]
    Nominal,
    /// Every subtask planned from the cloth as the rollout left it before
    /// that subtask (the start the success judge plans its reference
    /// from), the arms at home: once a fold goes astray, the later labels
    /// fold the cloth the camera shows, not the one the demonstration
    /// would have left. A rollout the demonstrator cannot plan a subtask
    /// for is left out of the round.
    Actual,
}

impl Relabel {
    /// Whether it is the default, [`Relabel::Nominal`].
    pub fn is_nominal(&self) -> bool {
        *self == Relabel::Nominal
    }
}

impl Default for AggregateConfig {
    /// 500 epochs at 0.0005 (a quarter of the first round's rate), the
    /// rollouts as the default trials run (image mix 0.5, 0.1 rad).
    fn default() -> Self {
        AggregateConfig {
            epochs: 500,
            lr: 5e-4,
            mix_image: 0.5,
            max_joint_step: 0.1,
            shift: 0.0,
            relabel: Relabel::Nominal,
            image_loss: 1.0,
        }
    }
}

/// The default [`MtrnnStage::contact_window`].
fn default_contact_window() -> usize {
    3
}

/// Whether `n` is the default contact window.
fn is_default_contact_window(n: &usize) -> bool {
    *n == default_contact_window()
}

impl MtrnnStage {
    /// The seed of ensemble member `k` (member 0: [`MtrnnStage::seed`]);
    /// members lie 1000 apart, so that the seeds of a sweep's runs (which
    /// are consecutive) never share a member.
    pub fn member_seed(&self, k: usize) -> u64 {
        self.seed.wrapping_add(1000 * k as u64)
    }
}

/// 1.0 (the serde default of [`MtrnnStage::motor_loss_weight`]).
fn unit() -> f64 {
    1.0
}

/// Whether `v` is 1.0 (then `config.json` leaves it out).
fn is_unit(v: &f64) -> bool {
    *v == 1.0
}

/// Whether `v` is 0 (left out of `config.json`).
fn is_zero_f64(v: &f64) -> bool {
    *v == 0.0
}

/// 1 (the serde default of [`MtrnnStage::ensemble`]).
fn one() -> usize {
    1
}

/// Whether `n` is 1 (settings of a single MTRNN are written as before the
/// field existed, and their cached stages stay valid).
fn is_one(n: &usize) -> bool {
    *n == 1
}

/// Closed-loop trials.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrialConfig {
    /// Trials of the test pattern (spread evenly over the test positions).
    pub test_trials: usize,
    /// Trials of each training pattern at each training position.
    pub train_trials_per_sequence: usize,
    /// Random shift of the shirt in each trial, up to this much in x and y
    /// (m), so repeated trials at one position differ.
    pub position_jitter: f64,
    /// Share of the policy's own prediction in the joint and gripper inputs
    /// at run time (1: closed loop, the robot driven by the MTRNN alone).
    pub mix_motor: f32,
    /// Same for the image features (0: the camera's).
    pub mix_image: f32,
    /// The image features' share during the instruction phases only (the
    /// arm at its home pose, the next subtask being chosen); `None`:
    /// [`TrialConfig::mix_image`] at every step. Not used by the blind
    /// trials (the camera stays cut off) nor by the second round's
    /// rollouts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mix_image_instructed: Option<f32>,
    /// Cap on each joint's change per control step (rad).
    pub max_joint_step: f64,
    /// Trials with an injected grasp slip for the error-recovery study.
    pub recovery_trials: usize,
    /// Also run every test-pattern trial once more blind (image mix 1: the
    /// camera's features never reach the network), at the same positions
    /// and shirt shifts, to show what the camera contributes.
    #[serde(default)]
    pub blind_ablation: bool,
    /// Labels of the training positions at which the training patterns are
    /// tried; `None`: at every training position. [`Budget::Double`] names
    /// the layout's four, leaving out the second demonstrations' shifted
    /// copies (`p1b`..`p4b`): the trials shift the shirt as much themselves.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_trial_positions: Option<Vec<String>>,
    /// Seed of the trials' jitter and slips.
    pub seed: u64,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        let mut c = ExperimentConfig::paper_budget();
        Budget::DEFAULT.apply(Layout::Default, &mut c);
        c
    }
}

impl ExperimentConfig {
    /// The defaults with the paper's data budget on the default layout.
    fn paper_budget() -> Self {
        ExperimentConfig {
            data: DataConfig {
                world: WorldConfig::default(),
                train_positions: training_positions(),
                test_positions: test_positions(),
                seed: 2024,
                arm_mask: default_arm_mask(),
            },
            cae: CaeStage {
                epochs: 12,
                steps_per_epoch: 60,
                batch_size: 32,
                lr: 1e-3,
                patience: 4,
                batch_norm: true,
                features: 10,
                seed: 1,
                extra_positions: 12,
                restarts: default_cae_restarts(),
                stall_fraction: default_stall_fraction(),
            },
            mtrnn: MtrnnStage {
                cf: 80,
                cs: 20,
                tau: [1.0, 5.0, 70.0],
                // 20,000 optimizer steps on mini-batches of 6: the paper
                // budget's 24 sequences make 4 batches per epoch; the
                // double budget (the default) halves the epochs to 2500
                // ([`Budget::apply`]).
                epochs: 5000,
                lr: 2e-3,
                clip_grad_norm: 1.0,
                input_noise_std: 0.01,
                train_mix_motor: 0.9,
                train_mix_image: 0.0,
                seed: 7,
                ensemble: 5,
                suffixes: vec![3],
                lr_schedule: mtrnn::LrSchedule::Constant,
                weight_average: None,
                motor_loss_weight: 1.0,
                batch_size: Some(6),
                contact_weight: 1.0,
                contact_window: default_contact_window(),
                kinematic_weight: 0.0,
                io_to_io: false,
                image_logit: false,
                shirt_frame: false,
                // A second round on the ensemble's own camera features
                // (docs/experiment.md, *The policy's own frames in the
                // data*): 1000 epochs at the paper's budget, which the
                // double budget (the default) halves to 500 like the
                // first round's.
                aggregate: Some(AggregateConfig {
                    epochs: 1000,
                    ..AggregateConfig::default()
                }),
            },
            trials: TrialConfig {
                test_trials: 24,
                train_trials_per_sequence: 1,
                position_jitter: 0.004,
                mix_motor: 1.0,
                mix_image: 0.5,
                mix_image_instructed: None,
                max_joint_step: 0.1,
                recovery_trials: 12,
                blind_ablation: true,
                train_trial_positions: None,
                seed: 11,
            },
        }
    }
}

/// How many demonstrations the MTRNN learns from: the paper's budget (each
/// training pattern once at each training position, 12 sequences) or
/// twice that, the second demonstration at each position with the shirt
/// shifted by 3 to 4 mm (as the trials shift it). Demonstrations are cheap
/// in simulation; see docs/experiment.md for what each budget reaches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Budget {
    /// One demonstration of each training pattern per training position.
    Paper,
    /// Two: the second at the position shifted by
    /// [`Budget::SECOND_OFFSETS`] (`p1b`..`p4b`).
    Double,
    /// Four: one at each training position and the rest at
    /// [`Budget::SCATTERED`] positions drawn uniformly (seeded by
    /// [`Budget::SCATTER_SEED`], whatever the data seed) from the rectangle
    /// the training positions span (`s1`, `s2`, ...), so that the shirt's
    /// place is a continuous factor the network must read from the camera
    /// rather than four places it can remember. The test-only positions
    /// play no part in the draw.
    Scattered,
    /// Four: the named position and three copies shifted by three of
    /// [`Budget::SECOND_OFFSETS`]' four directions (`p1b`, `p1c`, `p1d`;
    /// `b` is the double budget's), so that every position's neighbourhood
    /// is demonstrated in both axes, 3 to 4 mm around it and never nearer
    /// the test-only positions.
    Quad,
}

impl Budget {
    /// The default budget.
    pub const DEFAULT: Budget = Budget::Double;

    /// Where the second demonstration at the `i`-th training position lies
    /// relative to it (m, cycling): 3 to 4 mm, in four directions.
    pub const SECOND_OFFSETS: [[f64; 2]; 4] = [
        [0.003, -0.002],
        [-0.003, 0.002],
        [0.002, 0.003],
        [-0.002, -0.003],
    ];

    /// How many scattered positions [`Budget::Scattered`] adds to the
    /// four named ones (three demonstrations per named position).
    pub const SCATTERED: usize = 12;

    /// The seed of [`Budget::Scattered`]'s positions.
    pub const SCATTER_SEED: u64 = 0x5ca7_7e2d;

    /// Every budget, the smallest first.
    pub const ALL: [Budget; 4] = [
        Budget::Paper,
        Budget::Double,
        Budget::Scattered,
        Budget::Quad,
    ];

    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Budget::Paper => "paper",
            Budget::Double => "double",
            Budget::Scattered => "scattered",
            Budget::Quad => "quad",
        }
    }

    /// The positions demonstrated for the MTRNN on `layout`: its training
    /// positions, then for [`Budget::Double`] each once more, shifted,
    /// labelled with a `b`, or for [`Budget::Scattered`] the scattered
    /// positions (coordinates rounded to the micrometre, so that
    /// `0.27 + 0.003` is written `0.273`).
    pub fn positions(self, layout: Layout) -> Vec<ShirtPosition> {
        let named = layout.training_positions();
        let um = |v: f64| (v * 1e6).round() / 1e6;
        let mut all = named.clone();
        match self {
            Budget::Paper => {}
            Budget::Double => {
                all.extend(named.iter().enumerate().map(|(i, p)| {
                    let d = Budget::SECOND_OFFSETS[i % Budget::SECOND_OFFSETS.len()];
                    ShirtPosition::new(format!("{}b", p.label), um(p.x + d[0]), um(p.y + d[1]))
                }));
            }
            Budget::Quad => {
                for (j, suffix) in ["b", "c", "d"].into_iter().enumerate() {
                    all.extend(named.iter().enumerate().map(|(i, p)| {
                        let n = Budget::SECOND_OFFSETS.len();
                        let d = Budget::SECOND_OFFSETS[(i + j) % n];
                        let label = format!("{}{suffix}", p.label);
                        ShirtPosition::new(label, um(p.x + d[0]), um(p.y + d[1]))
                    }));
                }
            }
            Budget::Scattered => {
                let (x, y) = super::data::span(&named);
                let drawn = super::data::scatter(Budget::SCATTERED, x, y, Budget::SCATTER_SEED);
                all.extend(drawn.into_iter().enumerate().map(|(i, [px, py])| {
                    ShirtPosition::new(format!("s{}", i + 1), um(px), um(py))
                }));
            }
        }
        all
    }

    /// Demonstrations per named training position (for
    /// [`Budget::Scattered`], on average: the scattered ones shared out).
    pub fn per_position(self) -> usize {
        match self {
            Budget::Paper => 1,
            Budget::Double => 2,
            Budget::Scattered => 1 + Budget::SCATTERED / 4,
            Budget::Quad => 4,
        }
    }

    /// Sets `c`'s training positions to this budget's on `layout`, and the
    /// training-pattern trials to the layout's own positions. Switching
    /// from the other budget on mini-batches (`mtrnn.batch_size`) also
    /// scales `mtrnn.epochs` by the ratio of demonstrations, so that the
    /// MTRNN takes as many optimizer steps, and does as much work, on
    /// either budget (the double budget's epochs hold twice the batches);
    /// the same for the epochs of [`MtrnnStage::aggregate`]'s second round.
    /// A full batch takes one step per epoch whatever the budget, and its
    /// epochs stay.
    pub fn apply(self, layout: Layout, c: &mut ExperimentConfig) {
        if let Some(from) = Budget::of(c, layout) {
            if from != self && c.mtrnn.batch_size.is_some() {
                let (num, den) = (from.per_position(), self.per_position());
                c.mtrnn.epochs = (c.mtrnn.epochs * num).div_ceil(den);
                if let Some(a) = c.mtrnn.aggregate.as_mut() {
                    a.epochs = (a.epochs * num).div_ceil(den);
                }
            }
        }
        c.data.train_positions = self.positions(layout);
        c.trials.train_trial_positions = match self {
            Budget::Paper => None,
            Budget::Double | Budget::Scattered | Budget::Quad => Some(
                layout
                    .training_positions()
                    .into_iter()
                    .map(|p| p.label)
                    .collect(),
            ),
        };
    }

    /// The budget `c`'s training positions make on `layout`, if they are
    /// one of [`Budget::ALL`] (or a subset, as in the smoke
    /// configuration): the smallest whose positions hold them all.
    pub fn of(c: &ExperimentConfig, layout: Layout) -> Option<Budget> {
        Budget::ALL.into_iter().find(|b| {
            let all = b.positions(layout);
            c.data.train_positions.iter().all(|p| all.contains(p))
        })
    }
}

/// Where the shirt lies: a preset of training and test positions (and the
/// reach box they need). The test positions are always the four training
/// positions and the two between them (`p12`, `p34`), in depth order, as
/// in the paper's Fig. 3.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// The paper's set-up as simulated here ([`training_positions`]):
    /// 6 cm in depth (x 0.27 to 0.33 m) and 2 cm sideways (y +-0.01 m).
    /// So close that the task can nearly be done from memory.
    Default,
    /// 1.5x the depth and 2x the sideways spread: x 0.255 to 0.345 m (9 cm)
    /// and y +-0.02 m (4 cm), so that where the shirt lies has to be seen.
    /// The folds then need the reach box to span x 0.17 to 0.43 m instead
    /// of 0.20 to 0.40 (the Nextage reaches x 0.15 to 0.45 m pointing down
    /// near the table's height; every waypoint is still solved by IK).
    Wide,
}

impl Layout {
    /// The name used on the command line and in `report.json`.
    pub fn name(self) -> &'static str {
        match self {
            Layout::Default => "default",
            Layout::Wide => "wide",
        }
    }

    /// The training positions `p1`..`p4`.
    pub fn training_positions(self) -> Vec<ShirtPosition> {
        match self {
            Layout::Default => training_positions(),
            Layout::Wide => vec![
                ShirtPosition::new("p1", 0.255, -0.02),
                ShirtPosition::new("p2", 0.285, 0.02),
                ShirtPosition::new("p3", 0.315, -0.02),
                ShirtPosition::new("p4", 0.345, 0.02),
            ],
        }
    }

    /// The test positions: the training ones and `p12`, `p34` halfway
    /// between p1 and p2, and p3 and p4.
    pub fn test_positions(self) -> Vec<ShirtPosition> {
        match self {
            Layout::Default => test_positions(),
            Layout::Wide => {
                let t = self.training_positions();
                let mid = |label: &str, a: &ShirtPosition, b: &ShirtPosition| {
                    ShirtPosition::new(label, (a.x + b.x) / 2.0, (a.y + b.y) / 2.0)
                };
                vec![
                    t[0].clone(),
                    mid("p12", &t[0], &t[1]),
                    t[1].clone(),
                    t[2].clone(),
                    mid("p34", &t[2], &t[3]),
                    t[3].clone(),
                ]
            }
        }
    }

    /// The reach box's depth range this layout needs (m).
    pub fn reach_x(self) -> [f64; 2] {
        match self {
            Layout::Default => foldsim::CellConfig::default().reach_x,
            Layout::Wide => [0.17, 0.43],
        }
    }

    /// Sets the positions and the reach box of `c` to this layout, keeping
    /// the data budget `c` has ([`Budget::of`]; the paper's if its
    /// positions are one's own). [`Layout::Wide`] also runs the network in
    /// the shirt's frame ([`MtrnnStage::shirt_frame`], adopted for it by
    /// look S of session 29 on the training patterns; `docs/experiment.md`,
    /// *The fold in the shirt's frame*); the default layout leaves it as
    /// `c` has it.
    pub fn apply(self, c: &mut ExperimentConfig) {
        let budget = Layout::of(c)
            .and_then(|l| Budget::of(c, l))
            .unwrap_or(Budget::Paper);
        budget.apply(self, c);
        c.data.test_positions = self.test_positions();
        c.data.world.cell.reach_x = self.reach_x();
        if self == Layout::Wide {
            c.mtrnn.shirt_frame = true;
        }
    }

    /// The layout whose positions `c` uses (every training position one of
    /// the layout's training positions, every test position one of its test
    /// positions, as in the smoke configuration's subset), or `None` for
    /// positions of one's own.
    pub fn of(c: &ExperimentConfig) -> Option<Layout> {
        [Layout::Default, Layout::Wide].into_iter().find(|l| {
            let test = l.test_positions();
            Budget::of(c, *l).is_some() && c.data.test_positions.iter().all(|p| test.contains(p))
        })
    }
}

impl ExperimentConfig {
    /// The default settings on another layout.
    pub fn with_layout(layout: Layout) -> Self {
        let mut c = ExperimentConfig::default();
        layout.apply(&mut c);
        c
    }

    /// Keeps the training positions `keep` accepts, and the training-pattern
    /// trials at those of them they named.
    pub fn keep_training_positions(&mut self, keep: impl Fn(&ShirtPosition) -> bool) {
        self.data.train_positions.retain(|p| keep(p));
        let kept: Vec<&str> = self
            .data
            .train_positions
            .iter()
            .map(|p| p.label.as_str())
            .collect();
        if let Some(labels) = &mut self.trials.train_trial_positions {
            labels.retain(|l| kept.contains(&l.as_str()));
        }
    }

    /// A smoke configuration for CI: every stage runs, on small images,
    /// two training positions, few epochs and few trials. Its numbers mean
    /// nothing; it shows the pipeline holds together.
    pub fn quick() -> Self {
        ExperimentConfig::quick_on(Layout::Default)
    }

    /// The smoke configuration on `layout`'s first two training positions.
    pub fn quick_on(layout: Layout) -> Self {
        let mut c = ExperimentConfig::with_layout(layout);
        c.data.world.camera.width = 32;
        c.data.world.camera.height = 32;
        let first: Vec<ShirtPosition> = c.data.train_positions[..2].to_vec();
        c.keep_training_positions(|p| first.contains(p));
        c.data.test_positions = vec![c.data.train_positions[0].clone()];
        c.cae.epochs = 1;
        c.cae.steps_per_epoch = 4;
        c.cae.batch_size = 16;
        c.cae.extra_positions = 1;
        // One epoch of four batches explains too little to judge a stall
        // by: no fresh starts in the smoke run.
        c.cae.restarts = 0;
        c.mtrnn.cf = 20;
        c.mtrnn.cs = 6;
        c.mtrnn.epochs = 20;
        if let Some(a) = c.mtrnn.aggregate.as_mut() {
            a.epochs = 5;
        }
        c.trials.test_trials = 1;
        c.trials.train_trials_per_sequence = 1;
        c.trials.recovery_trials = 1;
        c
    }
}

/// Most trials of any kind, and most CAE-only positions: far above any
/// sensible run, low enough that a typo cannot start a run without end.
pub const MAX_TRIALS: usize = 10_000;

impl ExperimentConfig {
    /// Checks every setting, naming the first that is out of range, so that
    /// a bad value stops the run before any stage does work. Shirt positions
    /// are checked against the demonstrator's reach.
    ///
    /// # Errors
    /// A message naming the setting, its value and the range it must be in.
    pub fn validate(&self) -> anyhow::Result<()> {
        self.validate_data()?;
        self.cae.validate()?;
        self.mtrnn.validate()?;
        self.trials.validate()
    }

    /// The data settings' part of [`ExperimentConfig::validate`].
    fn validate_data(&self) -> anyhow::Result<()> {
        use anyhow::bail;
        let d = &self.data;
        d.world.validate()?;
        if d.train_positions.is_empty() || d.test_positions.is_empty() {
            bail!("give at least one training and one test position");
        }
        let mut positions = Vec::new();
        for (what, list) in [
            ("data.train_positions", &d.train_positions),
            ("data.test_positions", &d.test_positions),
        ] {
            positions.extend(list.iter().map(|p| (what, p)));
        }
        self.check_positions(&positions)?;
        if let Some(labels) = &self.trials.train_trial_positions {
            if let Some(l) = labels
                .iter()
                .find(|l| !d.train_positions.iter().any(|p| &p.label == *l))
            {
                bail!("trials.train_trial_positions names '{l}', which is no training position");
            }
        }
        if let Some(m) = &d.arm_mask {
            check_real("data.arm_mask.margin_px", m.margin_px, 0.0, 50.0, true)?;
        }
        if self.mtrnn.shirt_frame && !d.arm_mask.is_some_and(|m| m.background) {
            bail!("mtrnn.shirt_frame locates the shirt in the frame without the arms: it needs data.arm_mask with background true");
        }
        Ok(())
    }
}

impl CaeStage {
    /// The CAE settings' part of [`ExperimentConfig::validate`].
    fn validate(&self) -> anyhow::Result<()> {
        let c = self;
        check_count("cae.epochs", c.epochs, 0, 100_000)?;
        check_count("cae.steps_per_epoch", c.steps_per_epoch, 1, 1_000_000)?;
        check_count("cae.batch_size", c.batch_size, 1, 4096)?;
        check_real("cae.lr", c.lr, 0.0, 1.0, false)?;
        check_count("cae.patience", c.patience, 1, 100_000)?;
        check_count("cae.features", c.features, 1, 4096)?;
        check_count("cae.extra_positions", c.extra_positions, 0, MAX_TRIALS)?;
        check_count("cae.restarts", c.restarts, 0, 100)?;
        check_real("cae.stall_fraction", c.stall_fraction, 0.0, 100.0, false)?;
        Ok(())
    }

    /// The seed of training run `k` (0 the first, then each restart):
    /// [`CaeStage::seed`], then that plus 1000, 2000, ... (apart from the
    /// neighbouring seeds a sweep names).
    pub fn attempt_seed(&self, k: usize) -> u64 {
        self.seed.wrapping_add(1000 * k as u64)
    }
}

impl MtrnnStage {
    /// The MTRNN settings' part of [`ExperimentConfig::validate`].
    fn validate(&self) -> anyhow::Result<()> {
        use anyhow::bail;
        let m = self;
        check_count("mtrnn.cf", m.cf, 1, 4096)?;
        check_count("mtrnn.cs", m.cs, 1, 4096)?;
        for (k, &tau) in m.tau.iter().enumerate() {
            if !(tau.is_finite() && (1.0..=1e6).contains(&tau)) {
                bail!("mtrnn.tau[{k}] = {tau}: a time constant must be between 1 and 1e6");
            }
        }
        check_count("mtrnn.epochs", m.epochs, 0, 10_000_000)?;
        check_real("mtrnn.lr", m.lr, 0.0, 1.0, false)?;
        check_real("mtrnn.clip_grad_norm", m.clip_grad_norm, 0.0, 1e9, false)?;
        check_real("mtrnn.input_noise_std", m.input_noise_std, 0.0, 1.0, true)?;
        check_real("mtrnn.train_mix_motor", m.train_mix_motor, 0.0, 1.0, true)?;
        check_real("mtrnn.train_mix_image", m.train_mix_image, 0.0, 1.0, true)?;
        check_count("mtrnn.ensemble", m.ensemble, 1, 64)?;
        if let Some(b) = m.batch_size {
            check_count("mtrnn.batch_size", b, 1, 1_000_000)?;
        }
        check_real(
            "mtrnn.motor_loss_weight",
            m.motor_loss_weight,
            0.0,
            1e3,
            false,
        )?;
        check_real("mtrnn.contact_weight", m.contact_weight, 0.0, 1e3, true)?;
        check_count("mtrnn.contact_window", m.contact_window, 0, 1000)?;
        check_real("mtrnn.kinematic_weight", m.kinematic_weight, 0.0, 1.0, true)?;
        if let Some(a) = &m.aggregate {
            check_count("mtrnn.aggregate.epochs", a.epochs, 1, 10_000_000)?;
            check_real("mtrnn.aggregate.lr", a.lr, 0.0, 1.0, false)?;
            check_real(
                "mtrnn.aggregate.mix_image",
                a.mix_image.into(),
                0.0,
                1.0,
                true,
            )?;
            check_real(
                "mtrnn.aggregate.max_joint_step",
                a.max_joint_step,
                0.0,
                10.0,
                false,
            )?;
            check_real("mtrnn.aggregate.shift", a.shift, 0.0, 0.005, true)?;
            check_real("mtrnn.aggregate.image_loss", a.image_loss, 0.0, 1.0, true)?;
        }
        if let Some(start) = m.weight_average {
            if !(start.is_finite() && (0.0..1.0).contains(&start)) {
                anyhow::bail!("mtrnn.weight_average = {start} is outside [0, 1)");
            }
        }
        if let mtrnn::LrSchedule::CosineTail { start, min_factor } = m.lr_schedule {
            check_real("mtrnn.lr_schedule.start", start, 0.0, 1.0, true)?;
            check_real("mtrnn.lr_schedule.min_factor", min_factor, 0.0, 1.0, true)?;
        }
        Ok(())
    }
}

impl TrialConfig {
    /// The trial settings' part of [`ExperimentConfig::validate`].
    fn validate(&self) -> anyhow::Result<()> {
        let t = self;
        check_count("trials.test_trials", t.test_trials, 1, MAX_TRIALS)?;
        check_count(
            "trials.train_trials_per_sequence",
            t.train_trials_per_sequence,
            0,
            100,
        )?;
        check_count("trials.recovery_trials", t.recovery_trials, 0, MAX_TRIALS)?;
        check_real("trials.position_jitter", t.position_jitter, 0.0, 0.05, true)?;
        check_real("trials.mix_motor", t.mix_motor.into(), 0.0, 1.0, true)?;
        check_real("trials.mix_image", t.mix_image.into(), 0.0, 1.0, true)?;
        if let Some(m) = t.mix_image_instructed {
            check_real("trials.mix_image_instructed", m.into(), 0.0, 1.0, true)?;
        }
        check_real("trials.max_joint_step", t.max_joint_step, 0.0, 1.0, false)?;
        Ok(())
    }
}

impl ExperimentConfig {
    /// Checks that the demonstrator can fold the shirt at each position
    /// (on the table, every nominal fold within reach); `what` names the
    /// setting in the error.
    ///
    /// # Errors
    /// A message naming the setting, the position and what is wrong.
    pub fn check_positions(&self, positions: &[(&str, &ShirtPosition)]) -> anyhow::Result<()> {
        use anyhow::Context;
        let robot = std::sync::Arc::new(foldsim::nextage::Nextage::bundled()?);
        let demo = foldsim::Demonstrator::new(robot, &self.data.world)?;
        for (what, p) in positions {
            p.validate()
                .and_then(|()| demo.check_position(p))
                .with_context(|| format!("{what}: shirt position '{}'", p.label))?;
        }
        Ok(())
    }
}

/// `name = v` must lie in `lo..=hi`.
fn check_count(name: &str, v: usize, lo: usize, hi: usize) -> anyhow::Result<()> {
    if !(lo..=hi).contains(&v) {
        anyhow::bail!("{name} = {v} is outside {lo}..={hi}");
    }
    Ok(())
}

/// `name = v` must be finite and lie in `lo..=hi`, or in `lo<..=hi` when
/// `lo` is not allowed.
fn check_real(name: &str, v: f64, lo: f64, hi: f64, lo_allowed: bool) -> anyhow::Result<()> {
    let above = if lo_allowed { v >= lo } else { v > lo };
    if !(v.is_finite() && above && v <= hi) {
        let open = if lo_allowed { "[" } else { "(" };
        anyhow::bail!("{name} = {v} is outside {open}{lo}, {hi}]");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_double_budget_demonstrates_each_position_twice_a_few_millimetres_apart() {
        let p = Budget::Double.positions(Layout::Default);
        let at = |l: &str| {
            let q = p.iter().find(|q| q.label == l).unwrap();
            (q.x, q.y)
        };
        assert_eq!(p.len(), 8);
        // Written as the screened configuration wrote them (its data, CAE
        // and MTRNN stages stay valid).
        assert_eq!(at("p1b"), (0.273, -0.012));
        assert_eq!(at("p2b"), (0.287, 0.012));
        assert_eq!(at("p3b"), (0.312, -0.007));
        assert_eq!(at("p4b"), (0.328, 0.007));
        for (a, b) in p[..4].iter().zip(&p[4..]) {
            let d = (a.x - b.x).hypot(a.y - b.y);
            assert!(
                (0.0035..0.0037).contains(&d),
                "{} to {}: {d}",
                a.label,
                b.label
            );
        }
        assert_eq!(
            Budget::Paper.positions(Layout::Wide),
            Layout::Wide.training_positions()
        );
    }

    #[test]
    fn the_quad_budget_shifts_each_position_three_ways_and_holds_the_double() {
        for layout in [Layout::Default, Layout::Wide] {
            let p = Budget::Quad.positions(layout);
            let named = layout.training_positions();
            assert_eq!(p.len(), 16);
            assert_eq!(p[..4], named[..]);
            // The double budget's second demonstrations are among them.
            for q in Budget::Double.positions(layout) {
                assert!(p.contains(&q), "{} is missing", q.label);
            }
            for n in &named {
                let copies: Vec<&ShirtPosition> = p
                    .iter()
                    .filter(|q| q.label.len() == 3 && q.label.starts_with(&n.label))
                    .collect();
                assert_eq!(copies.len(), 3, "{}", n.label);
                let mut dirs = Vec::new();
                for q in copies {
                    let (dx, dy) = (q.x - n.x, q.y - n.y);
                    assert!((0.0035..0.0037).contains(&dx.hypot(dy)), "{}", q.label);
                    dirs.push(((dx * 1e4).round() as i64, (dy * 1e4).round() as i64));
                }
                dirs.sort();
                dirs.dedup();
                assert_eq!(dirs.len(), 3, "{}: {dirs:?}", n.label);
            }
            let mut c = ExperimentConfig::with_layout(layout);
            Budget::Quad.apply(layout, &mut c);
            assert_eq!(Budget::of(&c, layout), Some(Budget::Quad));
            // Half the double budget's epochs: the same optimizer steps.
            assert_eq!(c.mtrnn.epochs, 1250);
            assert_eq!(c.mtrnn.aggregate.as_ref().unwrap().epochs, 250);
            let labels: Vec<String> = named.iter().map(|n| n.label.clone()).collect();
            assert_eq!(c.trials.train_trial_positions, Some(labels));
        }
    }

    #[test]
    fn the_scattered_budget_draws_its_positions_within_the_named_ones_rectangle() {
        for layout in [Layout::Default, Layout::Wide] {
            let p = Budget::Scattered.positions(layout);
            let named = layout.training_positions();
            assert_eq!(p.len(), 4 + Budget::SCATTERED);
            assert_eq!(p[..4], named[..]);
            let (x, y) = super::super::data::span(&named);
            for (i, q) in p[4..].iter().enumerate() {
                assert_eq!(q.label, format!("s{}", i + 1));
                assert!((x[0]..=x[1]).contains(&q.x) && (y[0]..=y[1]).contains(&q.y));
            }
            // Drawn the same whatever the settings' seeds.
            assert_eq!(p, Budget::Scattered.positions(layout));
            let mut c = ExperimentConfig::with_layout(layout);
            Budget::Scattered.apply(layout, &mut c);
            c.data.seed += 1;
            assert_eq!(c.data.train_positions, p);
            assert_eq!(Budget::of(&c, layout), Some(Budget::Scattered));
        }
    }

    #[test]
    fn budgets_are_told_from_the_positions_and_keep_the_trials_at_the_named_ones() {
        for layout in [Layout::Default, Layout::Wide] {
            for budget in Budget::ALL {
                let mut c = ExperimentConfig::with_layout(layout);
                budget.apply(layout, &mut c);
                assert_eq!(Layout::of(&c), Some(layout));
                assert_eq!(Budget::of(&c, layout), Some(budget));
                c.validate().unwrap();
                // A layout switch keeps the budget.
                let other = [Layout::Default, Layout::Wide]
                    .into_iter()
                    .find(|l| *l != layout)
                    .unwrap();
                other.apply(&mut c);
                assert_eq!(Budget::of(&c, other), Some(budget));
            }
        }
        let mut c = ExperimentConfig::default();
        Budget::Double.apply(Layout::Default, &mut c);
        assert_eq!(
            c.trials.train_trial_positions.as_deref(),
            Some(&["p1", "p2", "p3", "p4"].map(String::from)[..])
        );
        c.trials.train_trial_positions = Some(vec!["p9".into()]);
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("'p9'"), "{e}");
    }

    #[test]
    fn a_kinematic_weight_is_kept_out_of_the_default_settings_and_checked() {
        let c = ExperimentConfig::default();
        let json = serde_json::to_string(&c).unwrap();
        assert!(!json.contains("kinematic_weight"), "absent by default");
        let mut k = c.clone();
        k.mtrnn.kinematic_weight = 0.75;
        k.validate().unwrap();
        let back: ExperimentConfig =
            serde_json::from_str(&serde_json::to_string(&k).unwrap()).unwrap();
        assert_eq!(back.mtrnn.kinematic_weight, 0.75);
        for bad in [1.5, -0.1, f64::NAN] {
            k.mtrnn.kinematic_weight = bad;
            let e = k.validate().unwrap_err().to_string();
            assert!(e.contains("mtrnn.kinematic_weight"), "{e}");
        }
    }

    #[test]
    fn io_to_io_is_kept_out_of_the_default_settings_and_adds_one_connection() {
        let c = ExperimentConfig::default();
        assert!(!serde_json::to_string(&c).unwrap().contains("io_to_io"));
        let layout = sequencer::ChannelLayout::default();
        let paper = crate::experiment::models::mtrnn_config(&c.mtrnn, &layout);
        let mut with = c.clone();
        with.mtrnn.io_to_io = true;
        let back: ExperimentConfig =
            serde_json::from_str(&serde_json::to_string(&with).unwrap()).unwrap();
        assert!(back.mtrnn.io_to_io);
        let io = crate::experiment::models::mtrnn_config(&with.mtrnn, &layout);
        assert_eq!(io.connections.len(), paper.connections.len() + 1);
        assert!(io.connections.contains(&mtrnn::Connection::new("IO", "IO")));
        assert!(!paper
            .connections
            .contains(&mtrnn::Connection::new("IO", "IO")));
    }

    #[test]
    fn image_logit_is_kept_out_of_the_default_settings_and_round_trips() {
        let c = ExperimentConfig::default();
        assert!(!serde_json::to_string(&c).unwrap().contains("image_logit"));
        let mut with = c.clone();
        with.mtrnn.image_logit = true;
        let back: ExperimentConfig =
            serde_json::from_str(&serde_json::to_string(&with).unwrap()).unwrap();
        assert!(back.mtrnn.image_logit);
    }

    #[test]
    fn a_weight_average_is_kept_out_of_the_default_settings_and_checked() {
        let c = ExperimentConfig::default();
        let json = serde_json::to_string(&c).unwrap();
        assert!(!json.contains("weight_average"), "absent by default");
        let mut avg = c.clone();
        avg.mtrnn.weight_average = Some(0.8);
        avg.validate().unwrap();
        let back: ExperimentConfig =
            serde_json::from_str(&serde_json::to_string(&avg).unwrap()).unwrap();
        assert_eq!(back.mtrnn.weight_average, Some(0.8));
        let stage = crate::experiment::models::mtrnn_trainer(
            &avg.mtrnn,
            &sequencer::ChannelLayout::default(),
            None,
            None,
            false,
            1,
        );
        assert_eq!(
            stage.unwrap().config().average,
            Some(mtrnn::WeightAverage { start: 0.8 })
        );
        for bad in [1.0, -0.1, f64::NAN] {
            avg.mtrnn.weight_average = Some(bad);
            let e = avg.validate().unwrap_err().to_string();
            assert!(e.contains("mtrnn.weight_average"), "{e}");
        }
    }

    #[test]
    fn on_mini_batches_a_budget_switch_keeps_the_optimizer_steps() {
        let double = ExperimentConfig::default();
        assert_eq!(double.mtrnn.epochs, 2500);
        // The second round: 500 epochs on the default double budget, as
        // docs/experiment.md's look ran it.
        assert_eq!(double.mtrnn.aggregate, Some(AggregateConfig::default()));
        assert_eq!(AggregateConfig::default().epochs, 500);
        for layout in [Layout::Default, Layout::Wide] {
            let mut c = ExperimentConfig::with_layout(layout);
            assert_eq!(c.mtrnn.epochs, 2500);
            Budget::Paper.apply(layout, &mut c);
            assert_eq!(c.mtrnn.epochs, 5000);
            // Applying the budget it has changes nothing; back again halves.
            Budget::Paper.apply(layout, &mut c);
            assert_eq!(c.mtrnn.epochs, 5000);
            Budget::Double.apply(layout, &mut c);
            assert_eq!(c.mtrnn.epochs, 2500);
            // Twice the double budget's sequences: half its epochs.
            Budget::Scattered.apply(layout, &mut c);
            assert_eq!(c.mtrnn.epochs, 1250);
            Budget::Double.apply(layout, &mut c);
            assert_eq!(c.mtrnn.epochs, 2500);
        }
        // The second round's epochs scale alike.
        let mut agg = ExperimentConfig::default();
        Budget::Paper.apply(Layout::Default, &mut agg);
        assert_eq!(agg.mtrnn.aggregate.as_ref().map(|a| a.epochs), Some(1000));
        // A full batch keeps its epochs: one step each on either budget.
        let mut full = ExperimentConfig::default();
        full.mtrnn.batch_size = None;
        full.mtrnn.epochs = 8000;
        Budget::Paper.apply(Layout::Default, &mut full);
        assert_eq!(full.mtrnn.epochs, 8000);
    }

    #[test]
    fn the_second_round_is_left_out_when_off_and_its_bad_values_are_named() {
        let c = ExperimentConfig::default();
        let json = serde_json::to_string(&c.mtrnn).unwrap();
        if c.mtrnn.aggregate.is_none() {
            assert!(!json.contains("aggregate"), "{json}");
        }
        let mut agg = c.clone();
        agg.mtrnn.aggregate = Some(AggregateConfig::default());
        agg.validate().unwrap();
        let back: MtrnnStage =
            serde_json::from_str(&serde_json::to_string(&agg.mtrnn).unwrap()).unwrap();
        assert_eq!(back, agg.mtrnn);
        type Spoil = fn(&mut AggregateConfig);
        let json = serde_json::to_string(&agg.mtrnn).unwrap();
        assert!(!json.contains("shift"), "{json}");
        assert!(!json.contains("relabel"), "{json}");
        assert!(!json.contains("image_loss"), "{json}");
        let mut actual = agg.clone();
        actual.mtrnn.aggregate.as_mut().unwrap().relabel = Relabel::Actual;
        let json = serde_json::to_string(&actual.mtrnn).unwrap();
        assert!(json.contains(r#""relabel":"actual""#), "{json}");
        let back: MtrnnStage = serde_json::from_str(&json).unwrap();
        assert_eq!(back, actual.mtrnn);
        let mut shifted = agg.clone();
        shifted.mtrnn.aggregate.as_mut().unwrap().shift = 0.004;
        shifted.validate().unwrap();
        let back: MtrnnStage =
            serde_json::from_str(&serde_json::to_string(&shifted.mtrnn).unwrap()).unwrap();
        assert_eq!(back, shifted.mtrnn);
        let bad: [(&str, Spoil); 6] = [
            ("mtrnn.aggregate.epochs = 0", |a| a.epochs = 0),
            ("mtrnn.aggregate.image_loss = 2", |a| a.image_loss = 2.0),
            ("mtrnn.aggregate.shift = 0.01", |a| a.shift = 0.01),
            ("mtrnn.aggregate.lr = 0", |a| a.lr = 0.0),
            ("mtrnn.aggregate.mix_image = 1.5", |a| a.mix_image = 1.5),
            ("mtrnn.aggregate.max_joint_step = NaN", |a| {
                a.max_joint_step = f64::NAN
            }),
        ];
        for (says, spoil) in bad {
            let mut b = agg.clone();
            spoil(b.mtrnn.aggregate.as_mut().unwrap());
            let e = b.validate().unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
        }
    }

    #[test]
    fn the_new_cae_and_trial_settings_are_checked_and_kept_out_of_old_keys() {
        let c = ExperimentConfig::default();
        let json = serde_json::to_value(&c).unwrap();
        // Off by default and left out: the report stage's key is as before.
        assert!(json["trials"].get("mix_image_instructed").is_none());
        // The CAE's fresh starts are on by default, so its key has them.
        assert_eq!(json["cae"]["restarts"], 2);
        assert_eq!(json["cae"]["stall_fraction"], 0.5);
        type Spoil = fn(&mut ExperimentConfig);
        let bad: [(&str, Spoil); 4] = [
            ("trials.mix_image_instructed = 1.5", |c| {
                c.trials.mix_image_instructed = Some(1.5)
            }),
            ("cae.stall_fraction = 0", |c| c.cae.stall_fraction = 0.0),
            ("cae.stall_fraction = NaN", |c| {
                c.cae.stall_fraction = f64::NAN
            }),
            ("cae.restarts = 101", |c| c.cae.restarts = 101),
        ];
        for (says, spoil) in bad {
            let mut b = c.clone();
            spoil(&mut b);
            let e = b.validate().unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
        }
        let mut ok = c.clone();
        ok.trials.mix_image_instructed = Some(0.0);
        ok.validate().unwrap();
        assert_eq!(ok.cae.attempt_seed(2), 2001);
    }

    #[test]
    fn the_paper_budget_writes_no_trial_positions() {
        let mut c = ExperimentConfig::default();
        Budget::Paper.apply(Layout::Default, &mut c);
        let json = serde_json::to_value(&c).unwrap();
        assert!(json["trials"].get("train_trial_positions").is_none());
        assert_eq!(c.data.train_positions, training_positions());
    }
}
