//! Safety helpers for commanding joints: limit clamping and per-step caps.

use crate::error::{Error, Result};
use crate::model::JointLimits;

fn check_pair(prev: &[f64], next: &[f64]) -> Result<()> {
    if prev.len() != next.len() {
        return Err(Error::DimensionMismatch {
            what: "next joint command (vs previous)".to_owned(),
            expected: prev.len(),
            got: next.len(),
        });
    }
    for (i, &v) in prev.iter().chain(next).enumerate() {
        if !v.is_finite() {
            return Err(Error::NonFiniteAngle {
                joint: format!("#{}", i % prev.len().max(1)),
                value: v,
            });
        }
    }
    Ok(())
}

/// Clamps each value into its limits, in place. Returns how many values were
/// changed. Lengths must match.
pub fn clamp_to_limits(q: &mut [f64], limits: &[JointLimits]) -> Result<usize> {
    if q.len() != limits.len() {
        return Err(Error::DimensionMismatch {
            what: "joint vector (vs limits)".to_owned(),
            expected: limits.len(),
            got: q.len(),
        });
    }
    let mut changed = 0;
    for (v, l) in q.iter_mut().zip(limits) {
        if v.is_nan() {
            return Err(Error::NonFiniteAngle {
                joint: "(clamp)".to_owned(),
                value: *v,
            });
        }
        let c = l.clamp(*v);
        if c != *v {
            changed += 1;
            *v = c;
        }
    }
    Ok(changed)
}

/// Caps the change from `prev` to `next` so that no joint moves more than
/// `max_delta` (rad or m). The whole step is scaled by one factor, so the
/// direction of motion in joint space is kept. Returns the capped command.
pub fn cap_step(prev: &[f64], next: &[f64], max_delta: f64) -> Result<Vec<f64>> {
    if !(max_delta.is_finite() && max_delta > 0.0) {
        return Err(Error::InvalidParameter {
            name: "max_delta",
            value: max_delta,
            reason: "must be finite and > 0",
        });
    }
    let caps = vec![max_delta; prev.len()];
    cap_step_per_joint(prev, next, &caps)
}

/// Like [`cap_step`] with one cap per joint (for example velocity limit times
/// the control period). The step is scaled by the single factor that brings
/// every joint within its cap.
pub fn cap_step_per_joint(prev: &[f64], next: &[f64], max_delta: &[f64]) -> Result<Vec<f64>> {
    check_pair(prev, next)?;
    if max_delta.len() != prev.len() {
        return Err(Error::DimensionMismatch {
            what: "per-joint step caps".to_owned(),
            expected: prev.len(),
            got: max_delta.len(),
        });
    }
    let mut scale = 1.0f64;
    for ((&a, &b), &cap) in prev.iter().zip(next).zip(max_delta) {
        if !(cap.is_finite() && cap > 0.0) && cap != f64::INFINITY {
            return Err(Error::InvalidParameter {
                name: "max_delta",
                value: cap,
                reason: "must be > 0",
            });
        }
        let d = (b - a).abs();
        if d > cap {
            scale = scale.min(cap / d);
        }
    }
    Ok(prev
        .iter()
        .zip(next)
        .map(|(&a, &b)| a + (b - a) * scale)
        .collect())
}
