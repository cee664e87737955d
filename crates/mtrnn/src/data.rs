//! Sequences and the input-mix schedule.

use serde::{Deserialize, Serialize};

use crate::config::MtrnnConfig;
use crate::error::{check_finite, MtrnnError, Result};
use crate::float::Float;

/// One observed sequence: `len` steps of `width` channels, row-major
/// (`data[t * width + c]`). Values should lie in (0, 1), the sigmoid's
/// range; normalising them is the caller's job (see the `sequencer` crate).
#[derive(Clone, Debug, PartialEq)]
pub struct Sequence<T> {
    data: Vec<T>,
    width: usize,
    /// Per-step loss weights ([`Sequence::with_step_weights`]); `None`: 1.
    step_weights: Option<Vec<T>>,
    /// Per-channel loss weights of this sequence alone
    /// ([`Sequence::with_channel_weights`]); `None`: 1.
    channel_weights: Option<Vec<T>>,
}

impl<T: Float> Sequence<T> {
    /// Wraps row-major data. Fails on a length that is not a multiple of
    /// `width`, on an empty sequence, or on NaN/Inf (naming the step and
    /// channel).
    pub fn new(data: Vec<T>, width: usize) -> Result<Self> {
        if width == 0 || data.is_empty() || !data.len().is_multiple_of(width) {
            return Err(MtrnnError::Shape {
                what: "sequence data".into(),
                expected: format!("a non-empty multiple of the width {width}"),
                got: format!("{} values", data.len()),
            });
        }
        if let Some(i) = data.iter().position(|x| !x.is_finite()) {
            return Err(MtrnnError::NonFinite {
                what: format!("sequence (step {}, channel {})", i / width, i % width),
                index: i,
                value: format!("{:?}", data[i]),
            });
        }
        Ok(Self {
            data,
            width,
            step_weights: None,
            channel_weights: None,
        })
    }

    /// The sequence with a loss weight per step: the trainer weighs step
    /// `t`'s squared prediction errors by `weights[t]` (times the channel
    /// group's weight), for example more at the moments where precision
    /// matters. One finite, non-negative weight per step.
    ///
    /// ```
    /// use mtrnn::Sequence;
    /// let s = Sequence::from_rows(&[[0.2f32], [0.5], [0.8]])?;
    /// let s = s.with_step_weights(vec![1.0, 4.0, 1.0])?;
    /// assert_eq!(s.step_weight(1), 4.0);
    /// assert!(Sequence::from_rows(&[[0.2f32]])?.with_step_weights(vec![-1.0]).is_err());
    /// # Ok::<(), mtrnn::MtrnnError>(())
    /// ```
    ///
    /// # Errors
    /// When there is not one weight per step, or one is negative or not
    /// finite.
    pub fn with_step_weights(mut self, weights: Vec<T>) -> Result<Self> {
        check_weights(&weights, self.len(), "step")?;
        self.step_weights = Some(weights);
        Ok(self)
    }

    /// The sequence with a loss weight per channel, for this sequence
    /// alone: the trainer weighs its squared prediction errors on channel
    /// `k` by `weights[k]` (times the step's and the channel group's
    /// weights). A weight of 0 leaves the channel an input only, with no
    /// target: for example the observations of a rollout whose labels say
    /// what to do, not what will be seen. One finite, non-negative weight
    /// per channel.
    ///
    /// ```
    /// use mtrnn::Sequence;
    /// let s = Sequence::from_rows(&[[0.2f32, 0.4], [0.5, 0.1]])?;
    /// let s = s.with_channel_weights(vec![1.0, 0.0])?;
    /// assert_eq!((s.channel_weight(0), s.channel_weight(1)), (1.0, 0.0));
    /// assert!(s.clone().with_channel_weights(vec![1.0]).is_err());
    /// # Ok::<(), mtrnn::MtrnnError>(())
    /// ```
    ///
    /// # Errors
    /// When there is not one weight per channel, or one is negative or
    /// not finite.
    pub fn with_channel_weights(mut self, weights: Vec<T>) -> Result<Self> {
        check_weights(&weights, self.width, "channel")?;
        self.channel_weights = Some(weights);
        Ok(self)
    }

    /// The loss weight of channel `k` in this sequence (1 without channel
    /// weights).
    pub fn channel_weight(&self, k: usize) -> T {
        self.channel_weights
            .as_ref()
            .and_then(|w| w.get(k).copied())
            .unwrap_or(T::ONE)
    }

    /// The per-channel loss weights, if any.
    pub fn channel_weights(&self) -> Option<&[T]> {
        self.channel_weights.as_deref()
    }

    /// The loss weight of step `t` (1 without step weights).
    pub fn step_weight(&self, t: usize) -> T {
        self.step_weights
            .as_ref()
            .and_then(|w| w.get(t).copied())
            .unwrap_or(T::ONE)
    }

    /// The per-step loss weights, if any.
    pub fn step_weights(&self) -> Option<&[T]> {
        self.step_weights.as_deref()
    }

    /// Builds a sequence from rows; every row must have the same width.
    pub fn from_rows<R: AsRef<[T]>>(rows: &[R]) -> Result<Self> {
        let width = rows.first().map_or(0, |r| r.as_ref().len());
        let mut data = Vec::with_capacity(width * rows.len());
        for (t, r) in rows.iter().enumerate() {
            if r.as_ref().len() != width {
                return Err(MtrnnError::Shape {
                    what: format!("sequence row {t}"),
                    expected: format!("{width} channels"),
                    got: format!("{} channels", r.as_ref().len()),
                });
            }
            data.extend_from_slice(r.as_ref());
        }
        Self::new(data, width)
    }

    /// Converts from a sequence of another float type.
    pub fn convert<U: Float>(other: &Sequence<U>) -> Self {
        Self {
            data: other.data.iter().map(|x| T::from_f64(x.to_f64())).collect(),
            width: other.width,
            step_weights: other
                .step_weights
                .as_ref()
                .map(|w| w.iter().map(|x| T::from_f64(x.to_f64())).collect()),
            channel_weights: other
                .channel_weights
                .as_ref()
                .map(|w| w.iter().map(|x| T::from_f64(x.to_f64())).collect()),
        }
    }

    /// Number of steps.
    pub fn len(&self) -> usize {
        self.data.len() / self.width
    }

    /// Always false: empty sequences cannot be built.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Channels per step.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Row `t`.
    ///
    /// # Panics
    /// Panics if `t >= len()`.
    pub fn row(&self, t: usize) -> &[T] {
        &self.data[t * self.width..(t + 1) * self.width]
    }

    /// The whole row-major buffer.
    pub fn as_slice(&self) -> &[T] {
        &self.data
    }

    /// The first `len` steps as a new sequence, with their step weights and
    /// the channel weights (`len` is clamped to at least 1 and at most
    /// `self.len()`).
    pub fn prefix(&self, len: usize) -> Self {
        let len = len.clamp(1, self.len());
        Self {
            data: self.data[..len * self.width].to_vec(),
            width: self.width,
            step_weights: self.step_weights.as_ref().map(|w| w[..len].to_vec()),
            channel_weights: self.channel_weights.clone(),
        }
    }

    /// The steps from `start` on as a new sequence, with their step weights
    /// and the channel weights (`start` is clamped to at most
    /// `self.len() - 1`).
    ///
    /// ```
    /// use mtrnn::Sequence;
    /// let s = Sequence::from_rows(&[[0.2f32], [0.5], [0.8]])?.with_step_weights(vec![1.0, 2.0, 3.0])?;
    /// let tail = s.suffix(1);
    /// assert_eq!((tail.len(), tail.row(0), tail.step_weight(1)), (2, &[0.5f32][..], 3.0));
    /// # Ok::<(), mtrnn::MtrnnError>(())
    /// ```
    pub fn suffix(&self, start: usize) -> Self {
        let start = start.min(self.len() - 1);
        Self {
            data: self.data[start * self.width..].to_vec(),
            width: self.width,
            step_weights: self.step_weights.as_ref().map(|w| w[start..].to_vec()),
            channel_weights: self.channel_weights.clone(),
        }
    }
}

/// Checks loss weights of a sequence: one per `per` (`"step"` or
/// `"channel"`), `expected` of them, each finite and non-negative.
fn check_weights<T: Float>(weights: &[T], expected: usize, per: &str) -> Result<()> {
    if weights.len() != expected {
        return Err(MtrnnError::Shape {
            what: format!("{per} weights"),
            expected: format!("one per {per} ({expected})"),
            got: format!("{}", weights.len()),
        });
    }
    if let Some(i) = weights
        .iter()
        .position(|w| !(w.is_finite() && *w >= T::ZERO))
    {
        return Err(MtrnnError::NonFinite {
            what: format!("{per} weight {i} (weights must be finite and >= 0)"),
            index: i,
            value: format!("{:?}", weights[i]),
        });
    }
    Ok(())
}

/// One piece of a [`MixSchedule`]: from step `from_step` on, channel group
/// `name` is fed `r * prediction + (1 - r) * observation`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MixSegment {
    /// First step this segment applies to.
    pub from_step: usize,
    /// Ratio for channel groups not listed in `ratios`.
    pub default: f64,
    /// Per-channel-group ratios.
    pub ratios: Vec<(String, f64)>,
}

/// The input-mix schedule: for every step and IO channel, the ratio `r` of
/// the network's own previous prediction in its input,
/// `x = r * y_pred(t-1) + (1 - r) * observed(t-1)`. `r = 0` is teacher
/// forcing and `r = 1` is closed loop. Channel groups listed in `external`
/// always take the observation (instructions, for example). At step 0 there
/// is no prediction yet, so the input is the observation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct MixSchedule {
    /// Piecewise-constant segments; at step t the last segment with
    /// `from_step <= t` applies. No segment means teacher forcing.
    pub segments: Vec<MixSegment>,
    /// Channel groups that are always external (r forced to 0).
    pub external: Vec<String>,
}

impl MixSchedule {
    /// Teacher forcing everywhere.
    pub fn teacher_forcing() -> Self {
        Self::default()
    }

    /// Closed loop on every channel group except the `external` ones.
    pub fn closed_loop(external: &[&str]) -> Self {
        Self::constant(1.0, &[]).with_external(external)
    }

    /// The same ratios at every step: `default` for groups not listed.
    pub fn constant(default: f64, ratios: &[(&str, f64)]) -> Self {
        Self {
            segments: vec![MixSegment {
                from_step: 0,
                default,
                ratios: ratios.iter().map(|(n, r)| (n.to_string(), *r)).collect(),
            }],
            external: Vec::new(),
        }
    }

    /// Adds a segment starting at `from_step` (builder style).
    pub fn then(mut self, from_step: usize, default: f64, ratios: &[(&str, f64)]) -> Self {
        self.segments.push(MixSegment {
            from_step,
            default,
            ratios: ratios.iter().map(|(n, r)| (n.to_string(), *r)).collect(),
        });
        self
    }

    /// Marks channel groups as always external (builder style).
    pub fn with_external(mut self, groups: &[&str]) -> Self {
        self.external.extend(groups.iter().map(|s| s.to_string()));
        self
    }

    /// Resolves names against a configuration into per-channel ratios.
    pub fn resolve<T: Float>(&self, config: &MtrnnConfig) -> Result<ResolvedMix<T>> {
        let width = config.io_size();
        let mut external = vec![false; width];
        for g in &self.external {
            for c in config.channel_range(g)? {
                external[c] = true;
            }
        }
        let mut segs: Vec<&MixSegment> = self.segments.iter().collect();
        segs.sort_by_key(|s| s.from_step);
        let mut out = Vec::with_capacity(segs.len());
        for s in segs {
            let check = |r: f64, what: &str| {
                if (0.0..=1.0).contains(&r) {
                    Ok(())
                } else {
                    Err(MtrnnError::Invalid(format!(
                        "mix ratio {r} for {what} at step {} is outside [0, 1]",
                        s.from_step
                    )))
                }
            };
            check(s.default, "the default")?;
            let mut r = vec![s.default; width];
            for (name, ratio) in &s.ratios {
                check(*ratio, name)?;
                for c in config.channel_range(name)? {
                    r[c] = *ratio;
                }
            }
            let r: Vec<T> = r
                .iter()
                .zip(&external)
                .map(|(&v, &e)| T::from_f64(if e { 0.0 } else { v }))
                .collect();
            out.push((s.from_step, r));
        }
        Ok(ResolvedMix {
            segments: out,
            zeros: vec![T::ZERO; width],
        })
    }
}

/// A [`MixSchedule`] resolved to per-channel ratios.
#[derive(Clone, Debug)]
pub struct ResolvedMix<T> {
    segments: Vec<(usize, Vec<T>)>,
    zeros: Vec<T>,
}

impl<T: Float> ResolvedMix<T> {
    /// The ratios at step `t` (zeros at step 0 and before the first segment).
    pub fn at(&self, t: usize) -> &[T] {
        if t == 0 {
            return &self.zeros;
        }
        match self.segments.iter().rposition(|(from, _)| *from <= t) {
            Some(i) => &self.segments[i].1,
            None => &self.zeros,
        }
    }

    /// Whether every ratio is zero at every step.
    pub fn is_teacher_forcing(&self) -> bool {
        self.segments
            .iter()
            .all(|(_, r)| r.iter().all(|&v| v == T::ZERO))
    }
}

/// Checks that a flat vector holds `expected` finite values.
pub(crate) fn check_vec<T: Float>(xs: &[T], expected: usize, what: &str) -> Result<()> {
    if xs.len() != expected {
        return Err(MtrnnError::Shape {
            what: what.to_string(),
            expected: format!("{expected} values"),
            got: format!("{} values", xs.len()),
        });
    }
    check_finite(xs, what)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ChannelGroup;

    #[test]
    fn sequence_rejects_nan_and_bad_shapes() {
        let e = Sequence::new(vec![0.1f32, 0.2, f32::NAN, 0.4], 2).unwrap_err();
        assert!(e.to_string().contains("step 1, channel 0"), "{e}");
        assert!(Sequence::new(vec![0.1f32; 5], 2).is_err());
        assert!(Sequence::<f32>::from_rows(&[vec![0.1, 0.2], vec![0.3]]).is_err());
    }

    #[test]
    fn mix_resolves_groups_segments_and_externals() {
        let cfg = MtrnnConfig::three_level(5, 4, 2, 1.0, 2.0, 8.0).with_io_channels(vec![
            ChannelGroup::new("motor", 3),
            ChannelGroup::new("instr", 2),
        ]);
        let mix = MixSchedule::constant(0.0, &[("motor", 0.5)])
            .then(10, 1.0, &[])
            .with_external(&["instr"]);
        let r = mix.resolve::<f64>(&cfg).unwrap();
        assert_eq!(r.at(0), &[0.0; 5]);
        assert_eq!(r.at(3), &[0.5, 0.5, 0.5, 0.0, 0.0]);
        assert_eq!(r.at(10), &[1.0, 1.0, 1.0, 0.0, 0.0]);
        assert!(MixSchedule::constant(1.5, &[])
            .resolve::<f64>(&cfg)
            .is_err());
        assert!(MixSchedule::closed_loop(&["nope"])
            .resolve::<f64>(&cfg)
            .is_err());
    }
}
