//! Closed-loop trials: the simulated Nextage driven only by the MTRNN's
//! outputs through the online controller, judged by the simulator's cloth
//! state, and compared with the nominal demonstration from the same start.

use anyhow::{bail, Context, Result};
use controller::adapters::{
    CaeEncoder, ChannelInstructions, MtrnnPolicy, NextageSafety, NormaliserScaling,
    ScriptedInstructions,
};
use controller::monitor::{StageCheck, StageMonitor};
use controller::sim::SimCell;
use controller::{
    ArmMask, Camera, ClearView, Controller, ControllerConfig, Ensemble, Faults, FeatureEncoder,
    InstructionSource, Policy, Robot, RowLayout, Safety, SystemClock, Timing,
};
use foldsim::record::record_subtask;
use foldsim::{
    GraspEvent, Judge, RecordOptions, ShirtPosition, Slip, SlipMode, Snapshot, Subtask,
    SuccessCriteria, World, WorldConfig,
};
use mtrnn::{InitialState, Mtrnn};
use nextage::{DualArmAngles, Nextage, DUAL_ARM_DOF};
use sequencer::{ChannelLayout, Cycle, Normaliser, ScriptedSource, TaskSet};
use serde::Serialize;

use crate::dynamics::Segment;

/// Names of the fold stages [`stage_after`] numbers.
pub const STAGE_NAMES: [&str; 7] = [
    "flat",
    "after A",
    "after B",
    "after A+B",
    "after C",
    "after D",
    "after E",
];

/// The fold stage reached after doing `done` (in any order): 0 flat, 1
/// after A, 2 after B, 3 after A and B, 4 after C, 5 after D, 6 after E
/// ([`STAGE_NAMES`]). D and E, the two last folds, are told apart: they
/// fold opposite halves, mirror images on camera, so one "after D or E"
/// centroid would lie between them, near "after C". `None` for
/// combinations the task never shows.
pub fn stage_after(done: &[Subtask]) -> Option<usize> {
    let has = |s: Subtask| done.contains(&s);
    Some(
        match (
            has(Subtask::A),
            has(Subtask::B),
            has(Subtask::C),
            has(Subtask::D),
            has(Subtask::E),
        ) {
            (false, false, false, false, false) => 0,
            (true, false, false, false, false) => 1,
            (false, true, false, false, false) => 2,
            (true, true, false, false, false) => 3,
            (true, true, true, false, false) => 4,
            (true, true, true, true, false) => 5,
            (true, true, true, false, true) => 6,
            _ => return None,
        },
    )
}

/// The trained parts a trial needs.
#[derive(Clone, Copy)]
pub struct Models<'a> {
    /// The CAE (its encoder).
    pub cae: &'a cae::Cae,
    /// The MTRNN (the first ensemble member).
    pub mtrnn: &'a Mtrnn<f32>,
    /// The other ensemble members (empty for a single MTRNN).
    pub members: &'a [Mtrnn<f32>],
    /// The normaliser of the 27-channel rows.
    pub normaliser: &'a Normaliser,
    /// The fold-stage monitor (for error recovery).
    pub monitor: Option<&'a StageMonitor>,
}

/// An injected grasp slip.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SlipPlan {
    /// The subtask (index in the pattern) whose grasp slips.
    pub subtask: usize,
    /// What goes wrong.
    pub mode: SlipMode,
}

/// One trial to run.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrialSpec {
    /// A name for reports.
    pub label: String,
    /// The pattern (its instructions are given in order).
    pub pattern: String,
    /// Its subtasks.
    pub subtasks: Vec<Subtask>,
    /// Where the shirt lies.
    pub position: ShirtPosition,
    /// A slip to inject.
    pub slip: Option<SlipPlan>,
    /// Watch the fold stage and repeat a subtask that did not happen.
    pub recover: bool,
    /// Keep the head camera's frames (for a GIF).
    pub keep_frames: bool,
}

/// One subtask attempt, as the recovering controller saw it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Attempt {
    /// The subtask.
    pub subtask: Subtask,
    /// First step of its instruction phase.
    pub start: usize,
    /// What the stage monitor saw at the next instruction phase.
    pub check: Option<StageCheck>,
    /// The judge's verdict on this attempt alone (from the cloth before it
    /// to the cloth after it), for the record: the controller never sees it.
    pub success: Option<bool>,
}

/// Where one arm took hold of the cloth and let go of it in one attempt,
/// against the points the nominal demonstrator plans from the same cloth
/// (the cloth the robot left before the attempt, the judge's start).
/// The judge scores the folded cloth; this says where its error came from.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Placement {
    /// Index of the attempt in [`TrialRun::attempts`].
    pub attempt: usize,
    /// The subtask.
    pub subtask: Subtask,
    /// The arm: 0 right, 1 left.
    pub arm: usize,
    /// The tool point where the gripper closed on the cloth, minus the
    /// planned grasp point (cm, WAIST x-y); `None` when this arm never took
    /// hold in the attempt.
    pub grasp_error_cm: Option<[f64; 2]>,
    /// The tool point where it let go, minus the planned release point (cm,
    /// WAIST x-y); `None` when it never let go after taking hold.
    pub release_error_cm: Option<[f64; 2]>,
    /// The step of the attempt (0 at the start of its instruction phase) at
    /// which the gripper took hold.
    pub grasp_step: Option<u64>,
    /// The step of the attempt at which it let go.
    pub release_step: Option<u64>,
}

/// The [`Placement`]s of one attempt: for each arm the demonstrator would
/// move from `before`, its first grasp among `events` and the release after
/// it. Empty when the demonstrator cannot plan the subtask from `before`
/// (an earlier fold left the cloth degenerate).
fn placements(
    demonstrator: &foldsim::Demonstrator,
    attempt: usize,
    subtask: Subtask,
    before: &Snapshot,
    events: &[GraspEvent],
) -> Vec<Placement> {
    // World step `before.step + 1` is the attempt's first command, step 0.
    let local = |e: &GraspEvent| e.step.saturating_sub(before.step + 1);
    let Ok(plan) = demonstrator.fold_plan(subtask, &before.cloth) else {
        return Vec::new();
    };
    let cm = |a: [f64; 2], b: [f64; 2]| [100.0 * (a[0] - b[0]), 100.0 * (a[1] - b[1])];
    plan.grasps
        .iter()
        .map(|g| {
            let mut mine = events.iter().filter(|e| e.arm == g.arm);
            let grasp = mine
                .by_ref()
                .find(|e| matches!(e.kind, foldsim::GraspEventKind::Grasped { .. }));
            // The first release after that grasp (the iterator is past it).
            let release = grasp.and_then(|_| {
                mine.find(|e| {
                    matches!(
                        e.kind,
                        foldsim::GraspEventKind::Released | foldsim::GraspEventKind::Slipped { .. }
                    )
                })
            });
            Placement {
                attempt,
                subtask,
                arm: g.arm.index(),
                grasp_error_cm: grasp.map(|e| cm(e.tool, g.grasp)),
                release_error_cm: release.map(|e| cm(e.tool, g.release)),
                grasp_step: grasp.map(local),
                release_step: release.map(local),
            }
        })
        .collect()
}

/// What a trial did.
#[derive(Clone, Debug, Serialize)]
pub struct TrialRun {
    /// What was asked.
    pub spec: TrialSpec,
    /// Steps run.
    pub steps: usize,
    /// Whether the trial succeeded: every subtask judged successful from
    /// the cloth the robot left before it (for a recovering trial, every
    /// planned subtask's last attempt).
    pub success: bool,
    /// Subtasks judged successful in order before the first failure
    /// (non-recovering trials).
    pub completed: usize,
    /// Per-subtask verdicts (non-recovering trials).
    pub subtask_success: Vec<(Subtask, bool)>,
    /// Why it failed, when it did.
    pub reason: Option<String>,
    /// For a recovering trial, the whole-run verdict: does the end state
    /// match the nominal demonstrator's chain of the planned subtasks from
    /// the same start? Usually stricter than `success` (errors of every
    /// subtask compound), but a last attempt that misses its own reference
    /// can still end near the chain's.
    pub outcome_success: Option<bool>,
    /// The subtask attempts (recovering trials show repeats here).
    pub attempts: Vec<Attempt>,
    /// Whether the injected slip happened.
    pub slipped: bool,
    /// Where each attempt took hold and let go, against the demonstrator's
    /// plan from the same cloth.
    pub placements: Vec<Placement>,
    /// Mean squared error per joint per step against the nominal
    /// demonstration, in the normalised units the network sees.
    pub mse_per_joint_step: f64,
    /// The same as mean tool-point distance (cm, both arms).
    pub tip_error_cm: f64,
    /// Faults the controller handled.
    pub faults: Faults,
    /// Median control-step time (ms).
    pub step_p50_ms: f64,
    /// 99th percentile (ms).
    pub step_p99_ms: f64,
    /// Every step's compute time (ms).
    #[serde(skip)]
    pub step_ms: Vec<f64>,
    /// Commanded joints per step (rad).
    #[serde(skip)]
    pub joints: Vec<DualArmAngles>,
    /// The nominal demonstration's joints per step (rad), row `t + 1`
    /// beside command `t`.
    #[serde(skip)]
    pub reference: Vec<DualArmAngles>,
    /// Cf activations per step.
    #[serde(skip)]
    pub cf: Vec<Vec<f32>>,
    /// Cs activations per step.
    #[serde(skip)]
    pub cs: Vec<Vec<f32>>,
    /// Image features per step.
    #[serde(skip)]
    pub features: Vec<Vec<f32>>,
    /// Subtask segments in steps.
    #[serde(skip)]
    pub segments: Vec<Segment>,
    /// Frames, when kept.
    #[serde(skip)]
    pub frames: Vec<Vec<u8>>,
    /// The cloth as the trial left it before each attempt (the judge's
    /// starts; the first is the laid shirt) and after the last.
    #[serde(skip)]
    pub cloth: Vec<Snapshot>,
    /// Where the camera showed the shirt `[x, y]` (m), when the network
    /// runs in the shirt's frame with the camera on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub located: Option<[f64; 2]>,
}

/// The nominal (jitter-free) demonstration of `subtasks` from a fresh shirt
/// at `position`: joints per step, instruction phases included.
///
/// # Errors
/// When the demonstrator cannot plan a subtask there.
pub fn nominal_reference(
    world: &WorldConfig,
    position: &ShirtPosition,
    subtasks: &[Subtask],
    instruction_steps: usize,
) -> Result<Vec<DualArmAngles>> {
    Ok(nominal_rows(world, position, subtasks, instruction_steps)?.0)
}

/// Joints and grippers per step, instruction phases included: what the
/// demonstrator commands.
pub type Motion = (Vec<DualArmAngles>, Vec<[f64; 2]>);

/// [`nominal_reference`] with the gripper commands: joints and grippers
/// per step.
///
/// # Errors
/// As [`nominal_reference`].
pub fn nominal_rows(
    world: &WorldConfig,
    position: &ShirtPosition,
    subtasks: &[Subtask],
    instruction_steps: usize,
) -> Result<Motion> {
    let mut w = World::new(world.clone(), position)?;
    let options = RecordOptions {
        instruction_steps,
        frames: false,
    };
    let mut motion = Motion::default();
    for &s in subtasks {
        append_motion(&mut motion, &record_subtask(&mut w, s, None, &options)?);
    }
    Ok(motion)
}

/// Appends the commands of `record` to `motion`.
pub(crate) fn append_motion(motion: &mut Motion, record: &foldsim::SubtaskRecord) {
    for q in record.joints.chunks_exact(DUAL_ARM_DOF) {
        let mut a = [0.0; DUAL_ARM_DOF];
        a.copy_from_slice(q);
        motion.0.push(a);
    }
    motion
        .1
        .extend(record.grippers.chunks_exact(2).map(|g| [g[0], g[1]]));
}

/// An interactive run: the instructions a person gave, cycle by cycle.
#[derive(Clone, Debug)]
pub struct InteractiveRun {
    /// `(cycle, instruction, fold stage seen before it)`.
    pub cycles: Vec<(usize, String, Option<usize>)>,
    /// The cycles as segments (named by instruction).
    pub segments: Vec<Segment>,
    /// The head camera's frames, the first before any command.
    pub frames: Vec<Vec<u8>>,
}

/// Where a trial's robot and camera are: the simulated cell in this
/// process ([`SimCell`]) or served over ROS ([`super::ros::RosCell`]). The
/// trial also reads the cloth through it, for the success judge.
pub trait TrialCell {
    /// The robot role.
    type Robot: Robot;
    /// The camera role.
    type Camera: Camera;
    /// A robot handle.
    fn robot(&self) -> Self::Robot;
    /// A camera handle.
    fn camera(&self) -> Self::Camera;
    /// The cloth and grasps now (after every command sent so far).
    ///
    /// # Errors
    /// When the cell cannot be reached.
    fn snapshot(&self) -> Result<Snapshot>;
    /// The head camera's frame now (RGB8), for the trial's GIF.
    ///
    /// # Errors
    /// When the cell cannot be reached.
    fn render(&self) -> Result<Vec<u8>>;
    /// The head camera's view of the scene without the arms (RGB8), for
    /// an arm mask that starts from it. By default it is taken as a real
    /// robot takes it, through the cell's robot and camera: `view` moves
    /// the arms out of the camera's view, keeps a frame, and brings them
    /// back ([`controller::ClearView::take`], every command through
    /// `safety`, the clear pose checked with `mask`).
    ///
    /// # Errors
    /// When the cell cannot be reached or the view cannot be taken.
    fn background(
        &self,
        view: &ClearView,
        mask: &mut ArmMask,
        safety: &mut dyn Safety,
    ) -> Result<Vec<u8>> {
        let frame = view
            .take(
                &mut self.robot(),
                &mut self.camera(),
                &mut SystemClock::default(),
                safety,
                mask,
            )
            .context("taking the view without the arms")?;
        Ok(frame.data)
    }
    /// Makes the next grasp slip.
    ///
    /// # Errors
    /// When the cell cannot be reached.
    fn inject_slip(&self, slip: Slip) -> Result<()>;
    /// The grasp events since the last call.
    ///
    /// # Errors
    /// When the cell cannot be reached.
    fn take_events(&self) -> Result<Vec<GraspEvent>>;
}

impl TrialCell for SimCell {
    type Robot = controller::sim::SimRobot;
    type Camera = controller::sim::SimCamera;
    fn robot(&self) -> Self::Robot {
        SimCell::robot(self)
    }
    fn camera(&self) -> Self::Camera {
        SimCell::camera(self)
    }
    fn snapshot(&self) -> Result<Snapshot> {
        Ok(self.with(|w| w.snapshot())?)
    }
    fn render(&self) -> Result<Vec<u8>> {
        Ok(self.with(|w| w.render().into_data())?)
    }
    /// The scene rendered without the arms: the frame [`ClearView::take`]
    /// gives in the simulator bit for bit (`controller/tests/sim.rs`),
    /// without moving the arms.
    fn background(&self, _: &ClearView, _: &mut ArmMask, _: &mut dyn Safety) -> Result<Vec<u8>> {
        let b = self.with(|w| {
            let mut b = vec![0u8; w.config().camera.frame_len()];
            w.render_without_arms_into(&mut b).map(|()| b)
        })??;
        Ok(b)
    }
    fn inject_slip(&self, slip: Slip) -> Result<()> {
        Ok(self.with(|w| w.inject_slip(slip))?)
    }
    fn take_events(&self) -> Result<Vec<GraspEvent>> {
        Ok(self.with(|w| w.take_events())?)
    }
}

/// Runs trials in one simulated cell.
pub struct TrialRunner<'a> {
    /// The trained parts.
    pub models: Models<'a>,
    /// The task definition.
    pub tasks: &'a TaskSet,
    /// The cell's settings.
    pub world: &'a WorldConfig,
    /// The robot model (safety, tool points).
    pub robot: Nextage,
    /// Share of the policy's own prediction in the motor inputs.
    pub mix_motor: f32,
    /// Same for the image features.
    pub mix_image: f32,
    /// Same during the instruction phases only
    /// ([`controller::ControllerConfig::mix_image_instructed`]).
    pub mix_image_instructed: Option<f32>,
    /// Cap on each joint's change per step (rad).
    pub max_joint_step: f64,
    /// Most repeats of one subtask in a recovering trial.
    pub max_repeats: usize,
    /// Encode each frame on the trial's own thread alone (for trials run
    /// side by side, one per core); the features are the same bit for bit.
    pub single_threaded: bool,
    /// Mask the arms out of every frame before it is encoded (the same
    /// mask as the training frames had), or not.
    pub arm_mask: Option<ArmMaskSetup>,
    /// Run the network in the shirt's frame ([`super::frame`]), or not.
    pub shirt_frame: Option<&'a super::frame::ShirtFrameSetup>,
    /// The camera is cut off ([`TrialRunner::blind`]): nothing locates the
    /// shirt either.
    pub camera_cut: bool,
}

/// What a trial's [`controller::ArmMask`] needs besides the robot model:
/// the head camera's calibration and the mask's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmMaskSetup {
    /// The camera's image size and intrinsics.
    pub camera: controller::PinholeCamera,
    /// Its optical frame in WAIST.
    pub pose: nextage::nalgebra::Isometry3<f64>,
    /// The mask's settings.
    pub config: controller::ArmMaskConfig,
}

impl ArmMaskSetup {
    /// The simulated head camera of `world` with `config`.
    ///
    /// # Errors
    /// When the world cannot be built at its first training position.
    pub fn for_world(
        world: &WorldConfig,
        at: &ShirtPosition,
        config: controller::ArmMaskConfig,
    ) -> Result<ArmMaskSetup> {
        let w = World::new(world.clone(), at)?;
        let (camera, pose) = controller::sim::head_camera(&w);
        Ok(ArmMaskSetup {
            camera,
            pose,
            config,
        })
    }

    /// A fresh mask (nothing remembered).
    ///
    /// # Errors
    /// When the settings are invalid.
    pub fn mask(&self, robot: &Nextage) -> Result<controller::ArmMask> {
        controller::ArmMask::new(
            std::sync::Arc::new(robot.clone()),
            self.camera,
            self.pose,
            self.config,
        )
        .map_err(|e| anyhow::anyhow!("the arm mask: {e}"))
    }
}

enum Source {
    Scripted(ScriptedInstructions),
    Channel(ChannelInstructions),
}

impl InstructionSource for Source {
    fn width(&self) -> usize {
        match self {
            Source::Scripted(s) => s.width(),
            Source::Channel(s) => s.width(),
        }
    }
    fn instruction(&mut self, step: usize) -> Result<Vec<f32>, controller::SourceError> {
        match self {
            Source::Scripted(s) => s.instruction(step),
            Source::Channel(s) => s.instruction(step),
        }
    }
}

type CellController<C> = Controller<
    <C as TrialCell>::Camera,
    CaeEncoder,
    Ensemble<MtrnnPolicy>,
    <C as TrialCell>::Robot,
    Source,
    SystemClock,
>;

impl TrialRunner<'_> {
    /// The same runner with the camera cut off (image mix 1: the
    /// network's own prediction alone on the image channels).
    pub fn blind(&self) -> Self {
        TrialRunner {
            mix_image: 1.0,
            mix_image_instructed: None,
            camera_cut: true,
            robot: self.robot.clone(),
            ..*self
        }
    }

    fn channel(
        &self,
        seg0: &sequencer::Segment,
    ) -> Result<(std::sync::mpsc::Sender<sequencer::Instruction>, Source)> {
        let cycle = Cycle::new(
            seg0.instruction_steps,
            seg0.behaviour_steps,
            *self.tasks.window(),
        )?;
        let (tx, src) = sequencer::ChannelSource::channel(self.tasks.vocabulary().clone(), cycle);
        Ok((tx, Source::Channel(ChannelInstructions(src))))
    }

    /// The trial's controller, and where the camera showed the shirt when
    /// the network runs in the shirt's frame.
    fn controller<C: TrialCell>(
        &self,
        cell: &C,
        source: Source,
    ) -> Result<(CellController<C>, Option<[f64; 2]>)> {
        let members = std::iter::once(self.models.mtrnn)
            .chain(self.models.members)
            .map(|m| MtrnnPolicy::new(m.clone(), InitialState::Learned(0)))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| anyhow::anyhow!(e.0))?;
        let policy = Ensemble::new(members).map_err(|e| anyhow::anyhow!(e.0))?;
        let encoder = if self.single_threaded {
            CaeEncoder::single_threaded(self.models.cae)
        } else {
            CaeEncoder::new(self.models.cae)
        }
        .map_err(|e| anyhow::anyhow!(e.0))?;
        check_encoder(&encoder, self.world)?;
        let config = ControllerConfig {
            layout: self.layout()?,
            mix_joints: self.mix_motor,
            mix_grippers: self.mix_motor,
            mix_image: self.mix_image,
            mix_image_instructed: self.mix_image_instructed,
            timing: Timing::AsFastAsPossible,
            ..ControllerConfig::default()
        };
        let ctl = Controller::new(
            cell.camera(),
            encoder,
            policy,
            cell.robot(),
            source,
            SystemClock::default(),
            Box::new(NormaliserScaling(self.models.normaliser.clone())),
            Box::new(NextageSafety::new(self.robot.clone(), self.max_joint_step)),
            config,
        )?;
        let (mask, view) = self.arm_mask_for(cell)?;
        let ctl = match mask {
            Some(mask) => ctl.with_frame_filter(Box::new(mask)),
            None => ctl,
        };
        let Some((frame, located)) = self.shirt_frame_for(view.as_deref())? else {
            return Ok((ctl, None));
        };
        Ok((ctl.with_motor_frame(Box::new(frame)), located))
    }

    /// With the shirt's frame, the trial's motor frame and where the
    /// camera showed the shirt in `view` (the view without the arms);
    /// with the camera cut off, the frame at the reference place and no
    /// location.
    fn shirt_frame_for(
        &self,
        view: Option<&[u8]>,
    ) -> Result<Option<(controller::MovedFrame, Option<[f64; 2]>)>> {
        let Some(s) = self.shirt_frame else {
            return Ok(None);
        };
        let located = if self.camera_cut {
            None
        } else {
            let view = view.context(
                "the shirt's frame locates the shirt in the view without the arms: data.arm_mask with background",
            )?;
            Some(s.locate(self.world, view)?)
        };
        Ok(Some((s.frame(located), located)))
    }

    /// Where the arms go for the view without them: the Nextage's OffPose
    /// (arms folded up beside the head, out of the head camera's view),
    /// inside the URDF's limits, in steps of at most 0.05 rad.
    pub fn clear_view(&self) -> ClearView {
        let off = self
            .robot
            .clamp_arms(&nextage::NamedPose::Off.joints().arms());
        let mut view = ClearView::new(off.to_vec());
        view.max_joint_step = view.max_joint_step.min(self.max_joint_step);
        view
    }

    /// The trial's arm mask, started from the cell's view without the arms
    /// when its settings say so (that view too); `None` without a mask.
    fn arm_mask_for<C: TrialCell>(&self, cell: &C) -> Result<(Option<ArmMask>, Option<Vec<u8>>)> {
        let Some(m) = &self.arm_mask else {
            return Ok((None, None));
        };
        let mut mask = m.mask(&self.robot)?;
        let mut view = None;
        if m.config.background {
            let mut safety = NextageSafety::new(self.robot.clone(), self.max_joint_step);
            let b = cell.background(&self.clear_view(), &mut mask, &mut safety)?;
            mask.start_from(&b).map_err(|e| anyhow::anyhow!(e.0))?;
            view = Some(b);
        }
        Ok((Some(mask), view))
    }

    /// An open-ended run steered cycle by cycle: before each instruction
    /// phase `ask(cycle, stage)` is told the fold stage the camera shows
    /// (through the stage monitor, when there is one) and returns the
    /// instruction to give, or `None` to stop. At most `max_cycles` cycles.
    /// For a person typing R, L or U.
    ///
    /// # Errors
    /// When a part fails or `ask` does.
    pub fn run_interactive(
        &self,
        position: &ShirtPosition,
        max_cycles: usize,
        mut ask: impl FnMut(usize, Option<usize>) -> Result<Option<sequencer::Instruction>>,
    ) -> Result<InteractiveRun> {
        let seg0 = self
            .tasks
            .patterns()
            .first()
            .map(|p| self.tasks.schedule_for(p))
            .transpose()?
            .context("the task set has no patterns")?
            .segments()[0]
            .clone();
        let period = seg0.instruction_steps + seg0.behaviour_steps;
        let cell = SimCell::new(World::new(self.world.clone(), position)?);
        let (tx, source) = self.channel(&seg0)?;
        let (mut ctl, _) = self.controller(&cell, source)?;
        let vocabulary = self.tasks.vocabulary().clone();
        let mut run = InteractiveRun {
            cycles: Vec::new(),
            segments: Vec::new(),
            frames: vec![cell.with(|w| w.render().into_data())?],
        };
        let mut t = 0usize;
        for cycle in 0..max_cycles {
            let stage = match self.models.monitor {
                Some(m) => {
                    let features = if cycle == 0 {
                        // Nothing encoded yet: look at the first frame.
                        let (w, h) = (
                            self.world.camera.width as usize,
                            self.world.camera.height as usize,
                        );
                        let mut image = controller::Image::new(w, h, run.frames[0].clone())
                            .map_err(|e| anyhow::anyhow!(e.0))?;
                        if let (Some(mut mask), _) = self.arm_mask_for(&cell)? {
                            let state = controller::Robot::read(&mut cell.robot())
                                .map_err(|e| anyhow::anyhow!(e.0))?;
                            mask.apply(&mut image.data, &state)
                                .map_err(|e| anyhow::anyhow!(e.0))?;
                        }
                        let mut f = vec![0.0; m.dim()];
                        CaeEncoder::new(self.models.cae)
                            .and_then(|mut e| e.encode(&image, &mut f))
                            .map_err(|e| anyhow::anyhow!(e.0))?;
                        f
                    } else {
                        ctl.features().to_vec()
                    };
                    Some(m.classify(&features).map_err(|e| anyhow::anyhow!(e.0))?.0)
                }
                None => None,
            };
            let Some(instruction) = ask(cycle, stage)? else {
                break;
            };
            let index = vocabulary.index_of(&instruction)?;
            tx.send(instruction.clone())
                .context("the instruction channel closed")?;
            run.segments
                .push(self.segment(instruction.name(), index, t, &seg0));
            for _ in 0..period {
                ctl.step()?;
                t += 1;
                run.frames.push(cell.with(|w| w.render().into_data())?);
            }
            run.cycles
                .push((cycle, instruction.name().to_string(), stage));
        }
        Ok(run)
    }

    fn layout(&self) -> Result<RowLayout> {
        let l = self.models.normaliser.layout();
        Ok(RowLayout {
            joints: l.range(ChannelLayout::JOINTS)?,
            grippers: l.range(ChannelLayout::GRIPPERS)?,
            image: l.range(ChannelLayout::IMAGE)?,
            instruction: l.range(ChannelLayout::INSTRUCTION)?,
        })
    }

    /// The steps of one subtask (phases as `seg0`) starting at step `t`.
    fn segment(
        &self,
        subtask: &str,
        instruction: usize,
        t: usize,
        seg0: &sequencer::Segment,
    ) -> Segment {
        Segment {
            subtask: subtask.to_string(),
            instruction,
            start: t,
            onset: t + self.tasks.window().start,
            behaviour: t + seg0.instruction_steps,
            end: t + seg0.instruction_steps + seg0.behaviour_steps,
        }
    }

    /// Runs one trial.
    ///
    /// # Errors
    /// When a part fails (not when the robot fails the task: that is a
    /// result).
    pub fn run(&self, spec: &TrialSpec) -> Result<TrialRun> {
        let cell = SimCell::new(World::new(self.world.clone(), &spec.position)?);
        self.run_on(spec, &cell)
    }

    /// Runs one trial in `cell`, which must hold this runner's world with
    /// the shirt at `spec.position`, untouched.
    ///
    /// # Errors
    /// When a part fails (not when the robot fails the task: that is a
    /// result).
    pub fn run_on<C: TrialCell>(&self, spec: &TrialSpec, cell: &C) -> Result<TrialRun> {
        let schedule = self.tasks.schedule(&spec.pattern)?;
        let seg0 = uniform_segment(&schedule, &spec.pattern)?;
        // The judge's world: the same settings and robot model as the cell's.
        let mut judge = Judge::new(
            self.world.clone(),
            std::sync::Arc::new(self.robot.clone()),
            SuccessCriteria::default(),
        )?;
        let (sender, source) = if spec.recover {
            let (tx, src) = self.channel(&seg0)?;
            (Some(tx), src)
        } else {
            let scripted = ScriptedInstructions(ScriptedSource::new(schedule.clone()));
            (None, Source::Scripted(scripted))
        };
        let (mut ctl, located) = self.controller(cell, source)?;
        // After the controller's set-up, which may have moved the arms out
        // of view and back for the arm mask's background.
        let start = cell.snapshot()?;
        let mut driven = self.drive(spec, cell, &mut ctl, sender.as_ref(), &seg0, start)?;
        let verdict = if spec.recover {
            judge_recovering(&mut judge, spec, &mut driven)?
        } else {
            judge_plain(&mut judge, spec, &driven.snapshots)?
        };
        let errors = self.errors(spec, &seg0, ctl.telemetry().records())?;
        let mut run = self.assemble::<C>(spec, driven, verdict, errors, &ctl)?;
        run.located = located;
        Ok(run)
    }

    /// Runs the trial's subtasks one cycle each: decides the subtask (in a
    /// recovering trial, from the stage monitor's look at the cloth), sends
    /// its instruction, injects the planned slip, and steps the controller
    /// through its instruction phase and behaviour.
    fn drive<C: TrialCell>(
        &self,
        spec: &TrialSpec,
        cell: &C,
        ctl: &mut CellController<C>,
        sender: Option<&std::sync::mpsc::Sender<sequencer::Instruction>>,
        seg0: &sequencer::Segment,
        start: Snapshot,
    ) -> Result<Driven> {
        let period = seg0.instruction_steps + seg0.behaviour_steps;
        let vocabulary = self.tasks.vocabulary().clone();
        let mut d = Driven {
            attempts: Vec::new(),
            snapshots: vec![start],
            frames: Vec::new(),
            slipped: false,
            segments: Vec::new(),
            placements: Vec::new(),
        };
        let demonstrator =
            foldsim::Demonstrator::new(std::sync::Arc::new(self.robot.clone()), self.world)?;
        let mut progress = Progress::default();
        let mut t = 0usize;
        while let Some(subtask) =
            self.next_subtask::<C>(spec, &mut progress, &mut d.attempts, ctl)?
        {
            let instruction = self.tasks.subtask(subtask.name())?.instruction.clone();
            if let Some(tx) = sender {
                tx.send(instruction.clone())
                    .context("the instruction channel closed")?;
            }
            progress.policy_at_start = ctl.policy().snapshot();
            if let Some(slip) = &spec.slip {
                let first_try = d.attempts.iter().all(|a| a.subtask != subtask);
                if slip.subtask == progress.next - 1 && first_try {
                    cell.inject_slip(Slip {
                        arm: None,
                        mode: slip.mode,
                    })?;
                }
            }
            d.attempts.push(Attempt {
                subtask,
                start: t,
                check: None,
                success: None,
            });
            let index = vocabulary.index_of(&instruction)?;
            d.segments
                .push(self.segment(subtask.name(), index, t, seg0));
            for _ in 0..period {
                ctl.step()?;
                t += 1;
                if spec.keep_frames {
                    d.frames.push(cell.render()?);
                }
            }
            let events = cell.take_events()?;
            d.slipped |= events
                .iter()
                .any(|e| matches!(e.kind, foldsim::GraspEventKind::Slipped { .. }));
            let before = d.snapshots.last().expect("at least the start");
            let attempt = d.attempts.len() - 1;
            d.placements
                .extend(placements(&demonstrator, attempt, subtask, before, &events));
            d.snapshots.push(cell.snapshot()?);
        }
        Ok(d)
    }

    /// The next subtask to run, or `None` when the trial is over. A
    /// recovering trial first checks the last attempt through the stage
    /// monitor and repeats it (the policy restored to its state at the
    /// attempt's start) while its stage was not reached, up to
    /// `max_repeats` times.
    fn next_subtask<C: TrialCell>(
        &self,
        spec: &TrialSpec,
        progress: &mut Progress,
        attempts: &mut [Attempt],
        ctl: &mut CellController<C>,
    ) -> Result<Option<Subtask>> {
        if let (true, Some(last)) = (spec.recover, attempts.last_mut()) {
            let monitor = self
                .models
                .monitor
                .context("a recovering trial needs a stage monitor")?;
            let before = stage_after(&progress.done).unwrap_or(0);
            let mut expect = progress.done.clone();
            expect.push(last.subtask);
            let expected = stage_after(&expect).unwrap_or(0);
            let check = monitor
                .check(ctl.features(), before, expected)
                .map_err(|e| anyhow::anyhow!(e.0))?;
            let repeat = !check.reached() && progress.repeats < self.max_repeats;
            last.check = Some(check);
            if repeat {
                progress.repeats += 1;
                ctl.policy_mut()
                    .restore(&progress.policy_at_start)
                    .map_err(|e| anyhow::anyhow!(e.0))?;
                return Ok(Some(last.subtask));
            }
            // Reached, or given up on: go on.
            progress.done.push(last.subtask);
            progress.repeats = 0;
        }
        let planned = spec.subtasks.get(progress.next).copied();
        progress.next += usize::from(planned.is_some());
        Ok(planned)
    }

    /// The commanded joints' errors against the nominal demonstration of
    /// the planned subtasks (a recovering trial's repeats make it longer:
    /// the overlap is compared).
    fn errors(
        &self,
        spec: &TrialSpec,
        seg0: &sequencer::Segment,
        records: &[controller::StepRecord],
    ) -> Result<Errors> {
        let reference = nominal_reference(
            self.world,
            &spec.position,
            &spec.subtasks,
            seg0.instruction_steps,
        )?;
        let joints: Vec<DualArmAngles> = records
            .iter()
            .map(|r| {
                let mut a = [0.0; DUAL_ARM_DOF];
                a.copy_from_slice(&r.command.joints);
                a
            })
            .collect();
        let n = joints.len().min(reference.len().saturating_sub(1));
        let normaliser = self.models.normaliser;
        let mut se = 0.0;
        for t in 0..n {
            let g = normalised_joints(normaliser, &joints[t])?;
            let r = normalised_joints(normaliser, &reference[t + 1])?;
            se += g
                .iter()
                .zip(&r)
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum::<f64>();
        }
        let mse = se / (n * DUAL_ARM_DOF).max(1) as f64;
        let tip = self
            .robot
            .tool_error_cm(&reference[1..=n], &joints[..n])?
            .mean_cm();
        Ok(Errors {
            mse,
            tip,
            joints,
            reference,
        })
    }

    /// The trial's record from its parts.
    fn assemble<C: TrialCell>(
        &self,
        spec: &TrialSpec,
        driven: Driven,
        verdict: Verdict,
        errors: Errors,
        ctl: &CellController<C>,
    ) -> Result<TrialRun> {
        let records = ctl.telemetry().records();
        let probe = |name: &str| -> Vec<Vec<f32>> {
            records
                .iter()
                .map(|r| {
                    r.probes
                        .iter()
                        .find(|(g, _)| g == name)
                        .map(|(_, v)| v.clone())
                        .unwrap_or_default()
                })
                .collect()
        };
        let img = self.layout()?.image;
        let report = ctl.report();
        Ok(TrialRun {
            spec: spec.clone(),
            steps: report.steps,
            success: verdict.success,
            completed: verdict.completed,
            subtask_success: verdict.subtask_success,
            reason: verdict.reason,
            outcome_success: verdict.outcome,
            attempts: driven.attempts,
            slipped: driven.slipped,
            placements: driven.placements,
            mse_per_joint_step: errors.mse,
            tip_error_cm: errors.tip,
            faults: report.faults.clone(),
            step_p50_ms: report.step_p50_ms,
            step_p99_ms: report.step_p99_ms,
            step_ms: records.iter().map(|r| r.timings.total * 1e3).collect(),
            joints: errors.joints,
            reference: errors.reference,
            cf: probe("Cf"),
            cs: probe("Cs"),
            features: records
                .iter()
                .map(|r| r.input[img.clone()].to_vec())
                .collect(),
            segments: driven.segments,
            frames: driven.frames,
            cloth: driven.snapshots,
            located: None,
        })
    }
}

/// The first segment of `schedule`, once every segment is checked to be as
/// long as it (the trials run one subtask per cycle of that length).
fn uniform_segment(schedule: &sequencer::Schedule, pattern: &str) -> Result<sequencer::Segment> {
    let seg0 = schedule.segments()[0].clone();
    let period = seg0.instruction_steps + seg0.behaviour_steps;
    if schedule
        .segments()
        .iter()
        .any(|s| s.instruction_steps + s.behaviour_steps != period)
    {
        bail!("pattern '{pattern}' has subtasks of different lengths");
    }
    Ok(seg0)
}

/// What a trial's cycles left: the attempts, the cloth after each, the
/// frames kept, whether a grasp slipped, and the steps of each subtask.
struct Driven {
    attempts: Vec<Attempt>,
    snapshots: Vec<Snapshot>,
    frames: Vec<Vec<u8>>,
    slipped: bool,
    segments: Vec<Segment>,
    placements: Vec<Placement>,
}

/// Where a trial is in its plan: the subtasks done (in a recovering
/// trial), the index of the next planned one, the repeats of the current
/// one, and the policy's state at the current attempt's start.
#[derive(Default)]
struct Progress {
    done: Vec<Subtask>,
    next: usize,
    repeats: usize,
    policy_at_start: Vec<f64>,
}

/// The judge's verdict on a trial.
struct Verdict {
    success: bool,
    completed: usize,
    subtask_success: Vec<(Subtask, bool)>,
    reason: Option<String>,
    outcome: Option<bool>,
}

/// The commanded joints, the nominal reference, and the errors between.
struct Errors {
    mse: f64,
    tip: f64,
    joints: Vec<DualArmAngles>,
    reference: Vec<DualArmAngles>,
}

/// A trial without recovery: each subtask judged from the cloth the robot
/// left before it.
fn judge_plain(judge: &mut Judge, spec: &TrialSpec, snapshots: &[Snapshot]) -> Result<Verdict> {
    let v = judge.trial(&spec.subtasks, snapshots)?;
    let reason = v
        .subtasks
        .iter()
        .find(|s| !s.success)
        .and_then(|s| s.reason.clone().map(|r| format!("{}: {r}", s.subtask)));
    Ok(Verdict {
        success: v.success,
        completed: v.completed,
        subtask_success: v.subtasks.iter().map(|s| (s.subtask, s.success)).collect(),
        reason,
        outcome: None,
    })
}

/// A recovering trial: each attempt judged on its own, for the record; the
/// trial succeeds, as a trial without slips does, when every planned
/// subtask's last attempt succeeded, judged from the cloth the robot left
/// before it. The end state is also judged against the nominal chain.
fn judge_recovering(judge: &mut Judge, spec: &TrialSpec, d: &mut Driven) -> Result<Verdict> {
    for (k, a) in d.attempts.iter_mut().enumerate() {
        let v = judge.subtask(a.subtask, &d.snapshots[k], &d.snapshots[k + 1])?;
        a.success = Some(v.success);
    }
    let mut ok = true;
    let mut reason = None;
    let mut per = Vec::new();
    for s in &spec.subtasks {
        let last = d.attempts.iter().rev().find(|a| a.subtask == *s);
        let done = last.and_then(|a| a.success) == Some(true);
        per.push((*s, done));
        if !done && ok {
            ok = false;
            reason = Some(format!("{s}: its last attempt failed"));
        }
    }
    let start = &d.snapshots[0];
    let end = d.snapshots.last().expect("at least the start");
    let v = judge.outcome(&spec.subtasks, start, end)?;
    if !v.success {
        let why = format!(
            "end state vs the nominal chain: {}",
            v.reason.unwrap_or_default()
        );
        reason = Some(match reason {
            Some(r) => format!("{r}; {why}"),
            None => why,
        });
    }
    Ok(Verdict {
        success: ok,
        completed: 0,
        subtask_success: per,
        reason,
        outcome: Some(v.success),
    })
}

/// The 12 arm joints (rad) in the network's normalised units, through the
/// normaliser of the 27-channel rows.
///
/// # Errors
/// When the normaliser has no joint group of 12 channels.
pub fn normalised_joints(normaliser: &Normaliser, q: &DualArmAngles) -> Result<Vec<f32>> {
    let jr = normaliser.layout().range(ChannelLayout::JOINTS)?;
    anyhow::ensure!(
        jr.len() == DUAL_ARM_DOF,
        "the normaliser has {} joint channels, the Nextage {DUAL_ARM_DOF}",
        jr.len()
    );
    let mut row = vec![0.0f32; normaliser.width()];
    for (d, v) in row[jr.clone()].iter_mut().zip(q) {
        *d = *v as f32;
    }
    normaliser.normalise_row(0, &mut row)?;
    Ok(row[jr].to_vec())
}

/// Checks that an encoder fits the cell's camera.
///
/// # Errors
/// When the sizes differ.
pub fn check_encoder(encoder: &CaeEncoder, world: &WorldConfig) -> Result<()> {
    let (h, w) = encoder.image_size();
    if (h, w) != (world.camera.height as usize, world.camera.width as usize) || encoder.dim() == 0 {
        bail!(
            "the CAE takes {h}x{w} frames but the camera makes {}x{}",
            world.camera.height,
            world.camera.width
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Replays demonstrations of B-A-C-E and places their grasps.
    fn replay(seed: Option<u64>) -> Vec<Placement> {
        let world = WorldConfig::default();
        let mut w = World::new(world.clone(), &ShirtPosition::new("p", 0.29, 0.01)).unwrap();
        let robot = std::sync::Arc::new(Nextage::bundled().unwrap());
        let demonstrator = foldsim::Demonstrator::new(robot, &world).unwrap();
        let mut out = Vec::new();
        for (k, s) in [Subtask::B, Subtask::A, Subtask::C, Subtask::E]
            .into_iter()
            .enumerate()
        {
            let before = w.snapshot();
            let demo = demonstrator.plan(s, &before.cloth, seed).unwrap();
            for (q, g) in demo.joints.iter().zip(&demo.grippers) {
                w.command(q, g).unwrap();
            }
            out.extend(placements(&demonstrator, k, s, &before, &w.take_events()));
        }
        out
    }

    #[test]
    fn the_nominal_demonstrator_places_where_it_plans_and_jitter_stays_within_its_bound() {
        let nominal = replay(None);
        assert_eq!(nominal.len(), 5, "B, A and E one arm, C two");
        let dist = |e: Option<[f64; 2]>| {
            let e = e.expect("every planned grasp taken and released");
            e[0].hypot(e[1])
        };
        for p in &nominal {
            assert!(dist(p.grasp_error_cm) < 1e-6, "{p:?}");
            assert!(dist(p.release_error_cm) < 1e-6, "{p:?}");
            let (g, r) = (p.grasp_step.unwrap(), p.release_step.unwrap());
            assert!(g < r && r < 132, "{p:?}");
        }
        // The demonstrations' jitter moves grasp and release points by up
        // to 3 mm along x and y.
        let bound = 0.3 * 2f64.sqrt() + 1e-6;
        let jittered = replay(Some(5));
        assert_eq!(jittered.len(), 5);
        assert!(jittered.iter().any(|p| dist(p.grasp_error_cm) > 0.01));
        for p in &jittered {
            assert!(dist(p.grasp_error_cm) <= bound, "{p:?}");
            assert!(dist(p.release_error_cm) <= bound, "{p:?}");
        }
    }

    #[test]
    fn stages_follow_the_folds_in_any_order_with_d_and_e_apart() {
        use Subtask::*;
        assert_eq!(stage_after(&[]), Some(0));
        assert_eq!(stage_after(&[A]), Some(1));
        assert_eq!(stage_after(&[B]), Some(2));
        assert_eq!(stage_after(&[A, B]), stage_after(&[B, A]));
        assert_eq!(stage_after(&[B, A]), Some(3));
        assert_eq!(stage_after(&[A, B, C]), Some(4));
        assert_eq!(stage_after(&[A, B, C, D]), Some(5));
        assert_eq!(stage_after(&[B, A, C, E]), Some(6));
        // Orders the task never shows.
        assert_eq!(stage_after(&[C]), None);
        assert_eq!(stage_after(&[A, B, C, D, E]), None);
        assert_eq!(STAGE_NAMES[6], "after E");
    }
}
