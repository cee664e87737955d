//! Thin adapters: the workspace's crates in the controller's roles.

use mtrnn::{InitialState, Mtrnn, State};
use nextage::{Nextage, DUAL_ARM_DOF};
use sequencer::{ChannelSource, Normaliser, ScriptedSource};

use crate::control::{Filtered, Safety, Scaling};
use crate::error::DeviceError;
use crate::traits::{Command, FeatureEncoder, Image, InstructionSource, Policy, SourceError};

/// The MTRNN as the policy: `step` is `Mtrnn::step_mixed`; the probes are
/// the activations of the chosen context groups (default `Cf` and `Cs`).
#[derive(Clone, Debug)]
pub struct MtrnnPolicy {
    model: Mtrnn<f32>,
    init: InitialState<f32>,
    state: State<f32>,
    probes: Vec<String>,
}

impl MtrnnPolicy {
    /// A policy starting from `init`, recording the groups `Cf` and `Cs`
    /// when the model has them.
    pub fn new(model: Mtrnn<f32>, init: InitialState<f32>) -> Result<Self, DeviceError> {
        let state = model
            .initial_state(&init)
            .map_err(|e| DeviceError::new(e.to_string()))?;
        let probes = ["Cf", "Cs"]
            .iter()
            .filter(|g| model.layout().range(g).is_ok())
            .map(|g| g.to_string())
            .collect();
        Ok(Self {
            model,
            init,
            state,
            probes,
        })
    }

    /// Records these groups instead.
    pub fn with_probes(mut self, groups: &[&str]) -> Result<Self, DeviceError> {
        for g in groups {
            self.model
                .layout()
                .range(g)
                .map_err(|e| DeviceError::new(e.to_string()))?;
        }
        self.probes = groups.iter().map(|s| s.to_string()).collect();
        Ok(self)
    }

    /// The model.
    pub fn model(&self) -> &Mtrnn<f32> {
        &self.model
    }

    /// The running state.
    pub fn state(&self) -> &State<f32> {
        &self.state
    }
}

impl Policy for MtrnnPolicy {
    fn width(&self) -> usize {
        self.model.io_size()
    }
    fn reset(&mut self) -> Result<(), DeviceError> {
        self.state = self
            .model
            .initial_state(&self.init)
            .map_err(|e| DeviceError::new(e.to_string()))?;
        Ok(())
    }
    fn step(&mut self, observed: &[f32], mix: &[f32]) -> Result<Vec<f32>, DeviceError> {
        self.model
            .step_mixed(&mut self.state, observed, mix)
            .map(|y| y.to_vec())
            .map_err(|e| DeviceError::new(e.to_string()))
    }
    fn snapshot(&self) -> Vec<f64> {
        self.state.snapshot()
    }
    fn restore(&mut self, snapshot: &[f64]) -> Result<(), DeviceError> {
        self.state
            .restore(snapshot)
            .map_err(|e| DeviceError::new(e.to_string()))
    }
    fn probes(&self) -> Vec<(String, Vec<f32>)> {
        self.probes
            .iter()
            .filter_map(|g| {
                self.state
                    .group(g)
                    .ok()
                    .map(|s| (g.clone(), s.activation.to_vec()))
            })
            .collect()
    }
}

/// The sequencer's min-max normaliser as the controller's scaling.
#[derive(Clone, Debug)]
pub struct NormaliserScaling(pub Normaliser);

impl Scaling for NormaliserScaling {
    fn normalise(&self, step: usize, row: &mut [f32]) -> Result<(), String> {
        self.0.normalise_row(step, row).map_err(|e| e.to_string())
    }
    fn denormalise(&self, step: usize, row: &mut [f32]) -> Result<(), String> {
        self.0.denormalise_row(step, row).map_err(|e| e.to_string())
    }
}

fn source_error(step: usize, e: sequencer::Error) -> SourceError {
    match e {
        sequencer::Error::SourceEnded { reason, .. } => SourceError::Ended {
            step,
            reason: reason.to_string(),
        },
        other => SourceError::Failed(other.to_string()),
    }
}

/// A scripted pattern (the sequencer's [`ScriptedSource`]) as the
/// instruction source.
#[derive(Debug)]
pub struct ScriptedInstructions(pub ScriptedSource);

impl InstructionSource for ScriptedInstructions {
    fn width(&self) -> usize {
        self.0.vocabulary().len()
    }
    fn instruction(&mut self, step: usize) -> Result<Vec<f32>, SourceError> {
        self.0.vector(step).map_err(|e| source_error(step, e))
    }
}

/// Instructions typed at run time (the sequencer's [`ChannelSource`]).
#[derive(Debug)]
pub struct ChannelInstructions(pub ChannelSource);

impl InstructionSource for ChannelInstructions {
    fn width(&self) -> usize {
        self.0.vocabulary().len()
    }
    fn instruction(&mut self, step: usize) -> Result<Vec<f32>, SourceError> {
        self.0.vector(step).map_err(|e| source_error(step, e))
    }
}

/// The Nextage's safety rules through the `nextage` crate: reject NaN/Inf,
/// clamp the 12 arm joints into their limits, cap each joint's change per
/// step, and clamp grippers to [0, 1].
#[derive(Clone, Debug)]
pub struct NextageSafety {
    robot: Nextage,
    max_step: f64,
}

impl NextageSafety {
    /// Caps every joint's change at `max_step` rad per control step.
    pub fn new(robot: Nextage, max_step: f64) -> Self {
        Self { robot, max_step }
    }
}

impl Safety for NextageSafety {
    fn filter(&mut self, last: &Command, proposed: &Command) -> Result<Filtered, String> {
        if proposed.joints.len() != DUAL_ARM_DOF || last.joints.len() != DUAL_ARM_DOF {
            return Err(format!(
                "the Nextage has {DUAL_ARM_DOF} arm joints; the command has {}",
                proposed.joints.len()
            ));
        }
        if let Some(g) = proposed.grippers.iter().find(|g| !g.is_finite()) {
            return Err(format!("non-finite gripper command {g}"));
        }
        let mut prev = [0.0; DUAL_ARM_DOF];
        let mut next = [0.0; DUAL_ARM_DOF];
        prev.copy_from_slice(&last.joints);
        next.copy_from_slice(&proposed.joints);
        let clamped_only = self.robot.clamp_arms(&next);
        let safe = self
            .robot
            .safe_command(&prev, &next, self.max_step)
            .map_err(|e| e.to_string())?;
        let clamped = clamped_only
            .iter()
            .zip(&next)
            .filter(|(a, b)| a != b)
            .count();
        let capped = safe
            .iter()
            .zip(&clamped_only)
            .filter(|(a, b)| a != b)
            .count();
        Ok(Filtered {
            command: Command {
                joints: safe.to_vec(),
                grippers: proposed
                    .grippers
                    .iter()
                    .map(|g| g.clamp(0.0, 1.0))
                    .collect(),
            },
            clamped,
            capped,
        })
    }
}

/// The CAE as the feature encoder: one frame in, its image features out,
/// through [`cae::FrameEncoder`] (weights prepacked, batch norm folded, no
/// allocation per frame; the same numbers as [`cae::Cae::features`] to
/// 1e-5).
pub struct CaeEncoder {
    encoder: cae::FrameEncoder,
    dim: usize,
    size: (usize, usize),
}

impl std::fmt::Debug for CaeEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CaeEncoder")
            .field("dim", &self.dim)
            .field("size", &self.size)
            .finish()
    }
}

impl CaeEncoder {
    /// Encodes with a snapshot of `cae`'s weights.
    ///
    /// # Errors
    /// When the encoder cannot be prepared from the model.
    pub fn new(cae: &cae::Cae) -> Result<Self, DeviceError> {
        Self::from_encoder(cae::FrameEncoder::new(cae))
    }

    /// Like [`CaeEncoder::new`], on the calling thread alone
    /// ([`cae::FrameEncoder::single_threaded`]), for loops that run side
    /// by side, one per core. The same features bit for bit.
    ///
    /// # Errors
    /// When the encoder cannot be prepared from the model.
    pub fn single_threaded(cae: &cae::Cae) -> Result<Self, DeviceError> {
        Self::from_encoder(cae::FrameEncoder::single_threaded(cae))
    }

    fn from_encoder(encoder: cae::Result<cae::FrameEncoder>) -> Result<Self, DeviceError> {
        let encoder = encoder.map_err(|e| DeviceError::new(e.to_string()))?;
        Ok(Self {
            dim: encoder.dim(),
            size: encoder.image_size(),
            encoder,
        })
    }

    /// The frame size it takes, `(height, width)`.
    pub fn image_size(&self) -> (usize, usize) {
        self.size
    }
}

impl FeatureEncoder for CaeEncoder {
    fn dim(&self) -> usize {
        self.dim
    }
    fn encode(&mut self, image: &Image, out: &mut [f32]) -> Result<(), DeviceError> {
        if (image.height, image.width) != self.size {
            return Err(DeviceError::new(format!(
                "the CAE takes {}x{} frames, the camera gave {}x{}",
                self.size.0, self.size.1, image.height, image.width
            )));
        }
        self.encoder
            .encode_rgb8(&image.data, out)
            .map_err(|e| DeviceError::new(e.to_string()))
    }
}
