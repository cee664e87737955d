//! The online loop: capture, encode, assemble, policy step, denormalise,
//! safety, command; with telemetry, timing modes and fault handling.

use std::ops::Range;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::error::{ControlError, DeviceError};
use crate::frame::MotorFrame;
use crate::mask::FrameFilter;
use crate::telemetry::{StepRecord, Telemetry, Timings};
use crate::traits::{
    Camera, Clock, Command, CommandError, FeatureEncoder, Image, InstructionSource, Policy, Robot,
    RobotState, SourceError,
};

/// Where each part of the policy's row lives.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RowLayout {
    /// Joint channels.
    pub joints: Range<usize>,
    /// Gripper channels.
    pub grippers: Range<usize>,
    /// Image-feature channels.
    pub image: Range<usize>,
    /// Instruction channels (always external).
    pub instruction: Range<usize>,
}

impl RowLayout {
    /// The paper's 27-channel row: joints 0..12, grippers 12..14, image
    /// 14..24, instruction 24..27.
    pub fn nextage() -> Self {
        Self {
            joints: 0..12,
            grippers: 12..14,
            image: 14..24,
            instruction: 24..27,
        }
    }

    /// Total width.
    pub fn width(&self) -> usize {
        [&self.joints, &self.grippers, &self.image, &self.instruction]
            .iter()
            .map(|r| r.end)
            .max()
            .unwrap_or(0)
    }
}

/// Maps raw values to the policy's units and back (per channel of the
/// row). The sequencer's `Normaliser` is adapted to it.
pub trait Scaling {
    /// Raw to normalised, in place (the whole row, instruction included).
    fn normalise(&self, step: usize, row: &mut [f32]) -> Result<(), String>;
    /// Normalised to raw, in place.
    fn denormalise(&self, step: usize, row: &mut [f32]) -> Result<(), String>;
}

/// No scaling.
#[derive(Clone, Copy, Debug, Default)]
pub struct Identity;

impl Scaling for Identity {
    fn normalise(&self, _: usize, _: &mut [f32]) -> Result<(), String> {
        Ok(())
    }
    fn denormalise(&self, _: usize, _: &mut [f32]) -> Result<(), String> {
        Ok(())
    }
}

/// The result of a safety check on a proposed command.
#[derive(Clone, Debug, PartialEq)]
pub struct Filtered {
    /// The command to send.
    pub command: Command,
    /// Joints clamped into their limits.
    pub clamped: usize,
    /// Joints whose step was capped.
    pub capped: usize,
}

/// Turns a proposed command into a safe one, or refuses it.
pub trait Safety {
    /// Checks `proposed` against the last command sent.
    fn filter(&mut self, last: &Command, proposed: &Command) -> Result<Filtered, String>;
}

/// Timing of the loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Timing {
    /// Fixed period (the paper: 0.15 s), sleeping to each deadline and
    /// counting the steps that overran it.
    RealTime {
        /// The period.
        period: Duration,
    },
    /// No waiting (simulation).
    AsFastAsPossible,
}

/// What to do when the instruction source ends before the run does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum OnSourceEnd {
    /// Stop the run (it reports `ended_early`).
    Stop,
    /// Carry on with a zero instruction.
    ContinueWithZero,
}

/// Controller settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControllerConfig {
    /// Row layout.
    pub layout: RowLayout,
    /// Share of the policy's own prediction in the joint inputs (1: closed
    /// loop).
    pub mix_joints: f32,
    /// Same for the grippers.
    pub mix_grippers: f32,
    /// Same for the image features (0: the camera's features).
    pub mix_image: f32,
    /// The image features' share while an instruction is given (any
    /// instruction value above 0.5: the instruction phases, where the arm
    /// holds its home pose and the network chooses the next subtask);
    /// `None`: [`ControllerConfig::mix_image`] at every step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mix_image_instructed: Option<f32>,
    /// Timing mode.
    pub timing: Timing,
    /// Frames that may be missing in a row before the run stops; the last
    /// frame is reused meanwhile.
    pub max_frame_reuse: usize,
    /// What an early end of the instruction source does.
    pub on_source_end: OnSourceEnd,
    /// Record every step.
    pub telemetry: bool,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            layout: RowLayout::nextage(),
            mix_joints: 1.0,
            mix_grippers: 1.0,
            mix_image: 0.0,
            mix_image_instructed: None,
            timing: Timing::AsFastAsPossible,
            max_frame_reuse: 3,
            on_source_end: OnSourceEnd::Stop,
            telemetry: true,
        }
    }
}

/// Faults met and handled during a run.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Faults {
    /// Steps that reused the previous frame.
    pub frames_reused: usize,
    /// Commands the robot rejected (the previous one stayed in force).
    pub commands_rejected: usize,
    /// Steps that overran their real-time deadline.
    pub overruns: usize,
    /// Whether the instruction source ended early.
    pub source_ended: bool,
    /// Joint values clamped into limits.
    pub joints_clamped: usize,
    /// Joint steps capped.
    pub steps_capped: usize,
}

/// What a run did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// Steps completed.
    pub steps: usize,
    /// Whether the run stopped before the requested number of steps (an
    /// instruction source that ended).
    pub ended_early: bool,
    /// Faults.
    pub faults: Faults,
    /// Median and 99th percentile of the step's compute time (capture to
    /// command), in ms.
    pub step_p50_ms: f64,
    /// 99th percentile, ms.
    pub step_p99_ms: f64,
}

/// The online controller, generic over its parts.
pub struct Controller<C, E, P, R, I, K> {
    camera: C,
    encoder: E,
    policy: P,
    robot: R,
    source: I,
    clock: K,
    scaling: Box<dyn Scaling>,
    safety: Box<dyn Safety>,
    config: ControllerConfig,
    step: usize,
    start: Option<Duration>,
    last_frame: Option<Image>,
    missing: usize,
    last_command: Option<Command>,
    mix: Vec<f32>,
    /// Whether the last assembled row carried an instruction.
    instructed: bool,
    features: Vec<f32>,
    faults: Faults,
    telemetry: Telemetry,
    ended: bool,
    frame_filter: Option<Box<dyn FrameFilter>>,
    motor_frame: Option<Box<dyn MotorFrame>>,
}

impl<C, E, P, R, I, K> Controller<C, E, P, R, I, K>
where
    C: Camera,
    E: FeatureEncoder,
    P: Policy,
    R: Robot,
    I: InstructionSource,
    K: Clock,
{
    /// Assembles a controller and checks that the parts fit the layout.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        camera: C,
        encoder: E,
        policy: P,
        robot: R,
        source: I,
        clock: K,
        scaling: Box<dyn Scaling>,
        safety: Box<dyn Safety>,
        config: ControllerConfig,
    ) -> Result<Self, ControlError> {
        let l = &config.layout;
        let width = l.width();
        let setup = |m: String| Err(ControlError::Setup(m));
        if policy.width() != width {
            return setup(format!(
                "the policy takes {} channels but the layout has {width}",
                policy.width()
            ));
        }
        if encoder.dim() != l.image.len() {
            return setup(format!(
                "the encoder gives {} features but the layout has {} image channels",
                encoder.dim(),
                l.image.len()
            ));
        }
        if source.width() != l.instruction.len() {
            return setup(format!(
                "the instruction source gives {} channels but the layout has {}",
                source.width(),
                l.instruction.len()
            ));
        }
        for (name, m) in [
            ("joints", config.mix_joints),
            ("grippers", config.mix_grippers),
            ("image", config.mix_image),
            (
                "image while instructed",
                config.mix_image_instructed.unwrap_or(0.0),
            ),
        ] {
            if !(0.0..=1.0).contains(&m) {
                return setup(format!("mix ratio for {name} is {m}, outside [0, 1]"));
            }
        }
        let mut mix = vec![0.0; width];
        mix[l.joints.clone()]
            .iter_mut()
            .for_each(|v| *v = config.mix_joints);
        mix[l.grippers.clone()]
            .iter_mut()
            .for_each(|v| *v = config.mix_grippers);
        mix[l.image.clone()]
            .iter_mut()
            .for_each(|v| *v = config.mix_image);
        let features = vec![0.0; l.image.len()];
        Ok(Self {
            camera,
            encoder,
            policy,
            robot,
            source,
            clock,
            scaling,
            safety,
            config,
            step: 0,
            start: None,
            last_frame: None,
            missing: 0,
            last_command: None,
            mix,
            instructed: false,
            features,
            faults: Faults::default(),
            telemetry: Telemetry::default(),
            ended: false,
            frame_filter: None,
            motor_frame: None,
        })
    }

    /// Filters every newly captured frame before it is encoded, with the
    /// robot's state read right after the capture (for example an
    /// [`crate::ArmMask`], which masks the arms out). The filter is taken
    /// as it is: whatever it remembers (a fresh mask nothing, a mask given
    /// a background with [`crate::ArmMask::start_from`] that) carries
    /// into the first frame.
    pub fn with_frame_filter(mut self, filter: Box<dyn FrameFilter>) -> Self {
        self.frame_filter = Some(filter);
        self
    }

    /// Runs the policy in another frame ([`MotorFrame`], for example the
    /// shirt's: [`crate::MovedFrame`]): every measured state's joints go
    /// through [`MotorFrame::to_policy`] before they enter the row, and
    /// every proposed command's through [`MotorFrame::to_robot`] before the
    /// safety filter. The telemetry's commands are the robot's.
    pub fn with_motor_frame(mut self, frame: Box<dyn MotorFrame>) -> Self {
        self.motor_frame = Some(frame);
        self
    }

    fn device(part: &'static str, step: usize) -> impl FnOnce(DeviceError) -> ControlError {
        move |e| ControlError::Device {
            part,
            step,
            message: e.0,
        }
    }

    /// Runs one control step.
    pub fn step(&mut self) -> Result<(), ControlError> {
        let t = self.step;
        let t0 = self.clock.now();
        let origin = *self.start.get_or_insert(t0);

        // 1. capture (reusing the last frame when one is missing), then
        //    read the robot at once, so that its state is the frame's.
        let (state, reused) = self.capture(t)?;
        let t1 = self.clock.now();
        // 2. encode
        let frame = self.last_frame.as_ref().expect("a frame is present");
        self.encoder
            .encode(frame, &mut self.features)
            .map_err(Self::device("encoder", t))?;
        let t2 = self.clock.now();

        // 3. assemble: measured joints and grippers, features and the
        //    (always external) instruction, then normalise the row.
        let last = self
            .last_command
            .get_or_insert_with(|| Command {
                joints: state.joints.clone(),
                grippers: state.grippers.clone(),
            })
            .clone();
        let row = self.assemble(t, &state)?;

        // 4. policy step
        if let Some(m) = self.config.mix_image_instructed {
            let share = if self.instructed {
                m
            } else {
                self.config.mix_image
            };
            let image = self.config.layout.image.clone();
            self.mix[image].iter_mut().for_each(|v| *v = share);
        }
        let output = self
            .policy
            .step(&row, &self.mix)
            .map_err(Self::device("policy", t))?;
        let t3 = self.clock.now();

        // 5. denormalise; 6. safety
        let filtered = self.make_safe(t, &output, &last)?;
        let t4 = self.clock.now();

        // 7. command
        let rejected = self.send(t, &filtered.command)?;
        let t5 = self.clock.now();

        let overran = self.keep_time(origin, t);
        if self.config.telemetry {
            self.telemetry.push(StepRecord {
                step: t,
                input: row,
                output,
                command: filtered.command,
                probes: self.policy.probes(),
                timings: Timings {
                    capture: (t1 - t0).as_secs_f64(),
                    encode: (t2 - t1).as_secs_f64(),
                    policy: (t3 - t2).as_secs_f64(),
                    safety: (t4 - t3).as_secs_f64(),
                    command: (t5 - t4).as_secs_f64(),
                    total: (t5 - t0).as_secs_f64(),
                },
                frame_reused: reused,
                command_rejected: rejected,
                overran,
            });
        } else {
            self.telemetry.push_timing((t5 - t0).as_secs_f64());
        }
        self.step += 1;
        Ok(())
    }

    /// Step 1: a new frame (filtered) or the last one reused, and the
    /// robot's state read right after; whether the frame was reused.
    fn capture(&mut self, t: usize) -> Result<(RobotState, bool), ControlError> {
        let l = &self.config.layout;
        let captured = self.camera.capture().map_err(Self::device("camera", t))?;
        let state = self.robot.read().map_err(Self::device("robot", t))?;
        if state.joints.len() != l.joints.len() || state.grippers.len() != l.grippers.len() {
            return Err(ControlError::Device {
                part: "robot",
                step: t,
                message: format!(
                    "reported {} joints and {} grippers; the layout has {} and {}",
                    state.joints.len(),
                    state.grippers.len(),
                    l.joints.len(),
                    l.grippers.len()
                ),
            });
        }
        match captured {
            Some(mut frame) => {
                if let Some(f) = &mut self.frame_filter {
                    f.filter(&mut frame, &state)
                        .map_err(Self::device("frame filter", t))?;
                }
                self.last_frame = Some(frame);
                self.missing = 0;
                Ok((state, false))
            }
            None => {
                self.missing += 1;
                if self.last_frame.is_none() || self.missing > self.config.max_frame_reuse {
                    return Err(ControlError::NoFrame {
                        step: t,
                        missing: self.missing,
                        limit: self.config.max_frame_reuse,
                    });
                }
                self.faults.frames_reused += 1;
                Ok((state, true))
            }
        }
    }

    /// Step 3: the normalised input row from `state`, the features and the
    /// instruction source.
    fn assemble(&mut self, t: usize, state: &RobotState) -> Result<Vec<f32>, ControlError> {
        let l = self.config.layout.clone();
        let mut row = vec![0.0f32; l.width()];
        let mapped;
        let joints = match &mut self.motor_frame {
            Some(f) => {
                let mut j = state.joints.clone();
                f.to_policy(&mut j)
                    .map_err(Self::device("motor frame", t))?;
                mapped = j;
                &mapped
            }
            None => &state.joints,
        };
        for (d, s) in row[l.joints.clone()].iter_mut().zip(joints) {
            *d = *s as f32;
        }
        for (d, s) in row[l.grippers.clone()].iter_mut().zip(&state.grippers) {
            *d = *s as f32;
        }
        row[l.image.clone()].copy_from_slice(&self.features);
        let instruction = self.instruction(t)?;
        if instruction.len() != l.instruction.len() {
            return Err(ControlError::Device {
                part: "instruction source",
                step: t,
                message: format!(
                    "gave {} values, expected {}",
                    instruction.len(),
                    l.instruction.len()
                ),
            });
        }
        row[l.instruction.clone()].copy_from_slice(&instruction);
        self.instructed = instruction.iter().any(|&v| v > 0.5);
        self.scaling
            .normalise(t, &mut row)
            .map_err(|message| ControlError::Device {
                part: "normaliser",
                step: t,
                message,
            })?;
        Ok(row)
    }

    /// The instruction at step `t`, or what an ended source means.
    fn instruction(&mut self, t: usize) -> Result<Vec<f32>, ControlError> {
        match self.source.instruction(t) {
            Ok(v) => Ok(v),
            Err(SourceError::Ended { .. }) => {
                self.faults.source_ended = true;
                match self.config.on_source_end {
                    OnSourceEnd::Stop => {
                        self.ended = true;
                        Err(ControlError::SourceEnded { step: t })
                    }
                    OnSourceEnd::ContinueWithZero => {
                        Ok(vec![0.0; self.config.layout.instruction.len()])
                    }
                }
            }
            Err(SourceError::Failed(m)) => Err(ControlError::Device {
                part: "instruction source",
                step: t,
                message: m,
            }),
        }
    }

    /// Steps 5 and 6: the policy's output denormalised into a command and
    /// passed through the safety filter; a non-finite output or a refusal
    /// holds `last` and stops.
    fn make_safe(
        &mut self,
        t: usize,
        output: &[f32],
        last: &Command,
    ) -> Result<Filtered, ControlError> {
        if let Some((channel, &value)) = output.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            // Hold the last safe command, then stop.
            let _ = self.robot.command(last);
            return Err(ControlError::NonFinite {
                step: t,
                channel,
                value,
            });
        }
        let l = &self.config.layout;
        let mut raw = output.to_vec();
        self.scaling
            .denormalise(t, &mut raw)
            .map_err(|message| ControlError::Device {
                part: "normaliser",
                step: t,
                message,
            })?;
        let mut proposed = Command {
            joints: raw[l.joints.clone()].iter().map(|&v| v as f64).collect(),
            grippers: raw[l.grippers.clone()].iter().map(|&v| v as f64).collect(),
        };
        if let Some(f) = &mut self.motor_frame {
            if let Err(e) = f.to_robot(&mut proposed.joints) {
                let _ = self.robot.command(last);
                return Err(Self::device("motor frame", t)(e));
            }
        }
        let filtered = match self.safety.filter(last, &proposed) {
            Ok(f) => f,
            Err(message) => {
                let _ = self.robot.command(last);
                return Err(ControlError::Device {
                    part: "safety",
                    step: t,
                    message,
                });
            }
        };
        self.faults.joints_clamped += filtered.clamped;
        self.faults.steps_capped += filtered.capped;
        Ok(filtered)
    }

    /// Step 7: sends `command`; whether the robot rejected it (the last
    /// accepted command then stays in force).
    fn send(&mut self, t: usize, command: &Command) -> Result<bool, ControlError> {
        match self.robot.command(command) {
            Ok(()) => {
                self.last_command = Some(command.clone());
                Ok(false)
            }
            Err(CommandError::Rejected(_)) => {
                self.faults.commands_rejected += 1;
                Ok(true)
            }
            Err(CommandError::Failed(m)) => Err(ControlError::Device {
                part: "robot",
                step: t,
                message: m,
            }),
        }
    }

    /// In real time, sleeps to step `t`'s deadline; whether it was missed.
    fn keep_time(&mut self, origin: Duration, t: usize) -> bool {
        if let Timing::RealTime { period } = self.config.timing {
            let deadline = origin + period * (t as u32 + 1);
            if self.clock.now() > deadline {
                self.faults.overruns += 1;
                return true;
            }
            self.clock.sleep_until(deadline);
        }
        false
    }

    /// Runs `steps` steps (fewer if the instruction source ends and the
    /// configuration says to stop there).
    pub fn run(&mut self, steps: usize) -> Result<RunReport, ControlError> {
        for _ in 0..steps {
            match self.step() {
                Ok(()) => {}
                Err(ControlError::SourceEnded { .. }) => break,
                Err(e) => return Err(e),
            }
        }
        Ok(self.report())
    }

    /// The report so far.
    pub fn report(&self) -> RunReport {
        let (p50, p99) = self.telemetry.step_percentiles_ms();
        RunReport {
            steps: self.step,
            ended_early: self.ended,
            faults: self.faults.clone(),
            step_p50_ms: p50,
            step_p99_ms: p99,
        }
    }

    /// Steps completed.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// Faults so far.
    pub fn faults(&self) -> &Faults {
        &self.faults
    }

    /// The recorded telemetry.
    pub fn telemetry(&self) -> &Telemetry {
        &self.telemetry
    }

    /// The policy (for its state).
    pub fn policy(&self) -> &P {
        &self.policy
    }

    /// The policy, mutably (to restore a saved state).
    pub fn policy_mut(&mut self) -> &mut P {
        &mut self.policy
    }

    /// The robot.
    pub fn robot(&self) -> &R {
        &self.robot
    }

    /// The robot, mutably.
    pub fn robot_mut(&mut self) -> &mut R {
        &mut self.robot
    }

    /// The camera.
    pub fn camera(&self) -> &C {
        &self.camera
    }

    /// The instruction source, mutably (to re-issue instructions).
    pub fn source_mut(&mut self) -> &mut I {
        &mut self.source
    }

    /// The last features the encoder produced.
    pub fn features(&self) -> &[f32] {
        &self.features
    }

    /// The configuration.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    /// Takes the parts back: camera, encoder, policy, robot, source,
    /// telemetry.
    pub fn into_parts(self) -> (C, E, P, R, I, Telemetry) {
        (
            self.camera,
            self.encoder,
            self.policy,
            self.robot,
            self.source,
            self.telemetry,
        )
    }
}
