//! What every step did, for analysis and replay.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ControlError;
use crate::traits::Command;

/// Seconds spent in each phase of a step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    /// Capture.
    pub capture: f64,
    /// Encode.
    pub encode: f64,
    /// Read, assemble and policy step.
    pub policy: f64,
    /// Denormalise and safety.
    pub safety: f64,
    /// Command.
    pub command: f64,
    /// The whole step (capture to command, without the real-time wait).
    pub total: f64,
}

/// One step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Step index.
    pub step: usize,
    /// The policy's input row (normalised, instruction included).
    pub input: Vec<f32>,
    /// The policy's output row (normalised prediction of the next row).
    pub output: Vec<f32>,
    /// The command sent (after safety).
    pub command: Command,
    /// Named internal states (Cf, Cs activations for an MTRNN).
    pub probes: Vec<(String, Vec<f32>)>,
    /// Timings.
    pub timings: Timings,
    /// The previous frame was reused.
    pub frame_reused: bool,
    /// The robot rejected the command.
    pub command_rejected: bool,
    /// The step overran its real-time deadline.
    pub overran: bool,
}

/// The recorded steps of a run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Telemetry {
    records: Vec<StepRecord>,
    totals: Vec<f64>,
}

impl Telemetry {
    pub(crate) fn push(&mut self, r: StepRecord) {
        self.totals.push(r.timings.total);
        self.records.push(r);
    }

    pub(crate) fn push_timing(&mut self, total: f64) {
        self.totals.push(total);
    }

    /// The recorded steps (empty when recording was off).
    pub fn records(&self) -> &[StepRecord] {
        &self.records
    }

    /// Median and 99th percentile of the step time, in ms.
    pub fn step_percentiles_ms(&self) -> (f64, f64) {
        if self.totals.is_empty() {
            return (0.0, 0.0);
        }
        let mut v = self.totals.clone();
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize] * 1e3;
        (q(0.5), q(0.99))
    }

    /// One probe's trajectory, one row per recorded step.
    pub fn probe(&self, name: &str) -> Vec<Vec<f32>> {
        self.records
            .iter()
            .filter_map(|r| {
                r.probes
                    .iter()
                    .find(|(n, _)| n == name)
                    .map(|(_, v)| v.clone())
            })
            .collect()
    }

    /// Writes the telemetry as safetensors, atomically: `input` and
    /// `output` `[T, W]`, `command.joints` `[T, J]`, `command.grippers`
    /// `[T, G]`, `probe.<name>` `[T, n]`, `timings` `[T, 6]` (capture,
    /// encode, policy, safety, command, total, in seconds) and `flags`
    /// `[T, 3]` (frame reused, command rejected, overran) as F32; the
    /// metadata holds `format = controller-telemetry/1` and `extra` (caller
    /// JSON).
    pub fn save(
        &self,
        path: impl AsRef<Path>,
        extra: &serde_json::Value,
    ) -> Result<(), ControlError> {
        let path = path.as_ref();
        let t = self.records.len();
        let err = |m: String| ControlError::Telemetry(format!("{}: {m}", path.display()));
        if t == 0 {
            return Err(err("nothing was recorded".into()));
        }
        let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
        let flat = |f: &dyn Fn(&StepRecord) -> Vec<f32>| -> (usize, Vec<f32>) {
            let rows: Vec<Vec<f32>> = self.records.iter().map(f).collect();
            let w = rows[0].len();
            (w, rows.into_iter().flatten().collect())
        };
        for (name, f) in [
            (
                "input",
                &(|r: &StepRecord| r.input.clone()) as &dyn Fn(&StepRecord) -> Vec<f32>,
            ),
            ("output", &|r: &StepRecord| r.output.clone()),
            ("command.joints", &|r: &StepRecord| {
                r.command.joints.iter().map(|&v| v as f32).collect()
            }),
            ("command.grippers", &|r: &StepRecord| {
                r.command.grippers.iter().map(|&v| v as f32).collect()
            }),
            ("timings", &|r: &StepRecord| {
                let m = &r.timings;
                [m.capture, m.encode, m.policy, m.safety, m.command, m.total]
                    .iter()
                    .map(|&v| v as f32)
                    .collect()
            }),
            ("flags", &|r: &StepRecord| {
                [r.frame_reused, r.command_rejected, r.overran]
                    .iter()
                    .map(|&b| b as u8 as f32)
                    .collect()
            }),
        ] {
            let (w, data) = flat(f);
            if data.len() != w * t {
                return Err(err(format!("`{name}` rows have different widths")));
            }
            tensors.push((name.to_string(), vec![t, w], data));
        }
        for (name, _) in &self.records[0].probes {
            let rows = self.probe(name);
            if rows.len() != t {
                return Err(err(format!("probe `{name}` is missing on some steps")));
            }
            let w = rows[0].len();
            tensors.push((
                format!("probe.{name}"),
                vec![t, w],
                rows.into_iter().flatten().collect(),
            ));
        }
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
            .into_iter()
            .map(|(n, s, d)| (n, s, d.iter().flat_map(|v| v.to_le_bytes()).collect()))
            .collect();
        let views = bytes
            .iter()
            .map(|(n, s, b)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .map(|v| (n.clone(), v))
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| err(e.to_string()))?;
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), "controller-telemetry/1".to_string());
        meta.insert("extra".to_string(), extra.to_string());
        let out = safetensors::serialize(views, Some(meta)).map_err(|e| err(e.to_string()))?;
        crate::io::atomic_write(path, &out).map_err(|e| err(e.to_string()))
    }
}
