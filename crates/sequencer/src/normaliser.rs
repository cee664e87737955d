//! Per-channel min-max normalisation into `[0.1, 0.9]`, with its inverse,
//! optionally through a logit first for groups of values in `(0, 1)`.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::io::{canonical_header, f32_from_le, f32_to_le, write_bytes_atomic};
use crate::layout::ChannelLayout;

/// Format tag stored in a normaliser file's metadata.
pub const NORMALISER_FORMAT: &str = "sequencer.normaliser";
const NORMALISER_VERSION: &str = "1";

fn default_target() -> [f32; 2] {
    [0.1, 0.9]
}

fn default_min_span() -> f32 {
    NormaliserConfig::DEFAULT_MIN_SPAN
}

/// How a [`Normaliser`] is fitted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormaliserConfig {
    /// Output range; the MTRNN's sigmoid outputs live in `(0, 1)`, so the
    /// default `[0.1, 0.9]` keeps a margin at both ends.
    #[serde(default = "default_target")]
    pub target: [f32; 2],
    /// Smallest data range a channel is given. A channel whose observed
    /// range is narrower (one that barely moves, or not at all) is widened
    /// symmetrically about its midpoint to this span, so its noise is not
    /// blown up to the full output range and a constant channel maps to the
    /// middle of `target`. In the channel's own units.
    #[serde(default = "default_min_span")]
    pub min_span: f32,
    /// Groups whose bounds are fixed rather than fitted, e.g.
    /// `instruction -> [0, 1]`, or joint limits. Applied to every channel of
    /// the group.
    #[serde(default)]
    pub fixed: BTreeMap<String, [f32; 2]>,
    /// Groups of values in `(0, 1)` (sigmoid image features, say) that are
    /// first mapped through the logit `ln(v / (1 - v))`, `v` clamped to
    /// `[LOGIT_EPS, 1 - LOGIT_EPS]` ([`Normaliser::LOGIT_EPS`]), and then
    /// min-max scaled like every channel; the inverse ends in the sigmoid.
    /// A sigmoid code that saturates toward 0 or 1 is then spread out
    /// again: equal steps of the unit's input are equal steps of the
    /// normalised value. Fixed bounds of such a group are in logit units.
    #[serde(default)]
    pub logit: BTreeSet<String>,
}

impl NormaliserConfig {
    /// Default `min_span`: 0.01 (radians for joints, unit ranges otherwise).
    pub const DEFAULT_MIN_SPAN: f32 = 1e-2;

    /// The same configuration with a group's bounds fixed.
    pub fn with_fixed(mut self, group: impl Into<String>, min: f32, max: f32) -> Self {
        self.fixed.insert(group.into(), [min, max]);
        self
    }

    /// The same configuration with a group mapped through the logit first
    /// ([`NormaliserConfig::logit`]).
    pub fn with_logit(mut self, group: impl Into<String>) -> Self {
        self.logit.insert(group.into());
        self
    }

    /// The same configuration with another minimum span.
    pub fn with_min_span(mut self, min_span: f32) -> Self {
        self.min_span = min_span;
        self
    }

    fn validate(&self) -> Result<()> {
        let [a, b] = self.target;
        if !(a.is_finite() && b.is_finite() && a < b) {
            return Err(Error::invalid(
                "normaliser configuration",
                format!("target range [{a}, {b}] must be finite and increasing"),
            ));
        }
        if !(self.min_span.is_finite() && self.min_span > 0.0) {
            return Err(Error::invalid(
                "normaliser configuration",
                format!("min_span {} must be finite and positive", self.min_span),
            ));
        }
        for (g, [lo, hi]) in &self.fixed {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(Error::invalid(
                    "normaliser configuration",
                    format!(
                        "fixed bounds [{lo}, {hi}] of group '{g}' must be finite and increasing"
                    ),
                ));
            }
        }
        Ok(())
    }
}

impl Default for NormaliserConfig {
    fn default() -> Self {
        NormaliserConfig {
            target: default_target(),
            min_span: default_min_span(),
            fixed: BTreeMap::new(),
            logit: BTreeSet::new(),
        }
    }
}

/// Maps each channel linearly from its `[min, max]` to the target range
/// (default `[0.1, 0.9]`) and back. Values outside the fitted range map
/// outside the target range; nothing is clamped, except the values of a
/// logit group ([`NormaliserConfig::logit`]), which are clamped into
/// `(0, 1)` before their logit (the bounds of such a channel are then in
/// logit units, and the inverse ends in the sigmoid).
///
/// The bounds travel with a trained model: serialise with serde (JSON), or
/// as a safetensors file (tensors `min` and `max`, F32 `[D]`, with the
/// layout, the target range and any logit groups in the metadata) via
/// [`Normaliser::save`] / [`Normaliser::to_bytes`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "NormaliserSpec", into = "NormaliserSpec")]
pub struct Normaliser {
    layout: ChannelLayout,
    min: Vec<f32>,
    max: Vec<f32>,
    target: [f32; 2],
    logit_groups: Vec<String>,
    logit: Vec<bool>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct NormaliserSpec {
    layout: ChannelLayout,
    min: Vec<f32>,
    max: Vec<f32>,
    target: [f32; 2],
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    logit: Vec<String>,
}

impl TryFrom<NormaliserSpec> for Normaliser {
    type Error = Error;
    fn try_from(s: NormaliserSpec) -> Result<Self> {
        Normaliser::from_bounds(s.layout, s.min, s.max, s.target)?.with_logit(&s.logit)
    }
}

impl From<Normaliser> for NormaliserSpec {
    fn from(n: Normaliser) -> Self {
        NormaliserSpec {
            layout: n.layout,
            min: n.min,
            max: n.max,
            target: n.target,
            logit: n.logit_groups,
        }
    }
}

/// `ln(v / (1 - v))` of `v` clamped to `[eps, 1 - eps]`, in `f64`.
fn logit(v: f32) -> f64 {
    let eps = f64::from(Normaliser::LOGIT_EPS);
    let v = f64::from(v).clamp(eps, 1.0 - eps);
    (v / (1.0 - v)).ln()
}

/// Each channel's smallest and largest value over the rows of `values`
/// (whole rows, checked by the caller), through the logit where
/// `is_logit`; an error names the first NaN or infinity.
fn observed_bounds(
    values: &[f32],
    steps_per_sequence: Option<usize>,
    layout: &ChannelLayout,
    is_logit: &[bool],
) -> Result<(Vec<f32>, Vec<f32>)> {
    let d = layout.width();
    let mut min = vec![f32::INFINITY; d];
    let mut max = vec![f32::NEG_INFINITY; d];
    for (r, row) in values.chunks_exact(d).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            if !v.is_finite() {
                let (sequence, step) = match steps_per_sequence {
                    Some(t) if t > 0 => (Some(r / t), r % t),
                    _ => (None, r),
                };
                return Err(Error::NonFinite {
                    sequence,
                    step,
                    channel: c,
                    label: layout.label(c).unwrap_or_default(),
                    value: v,
                });
            }
            let v = if is_logit[c] { logit(v) as f32 } else { v };
            min[c] = min[c].min(v);
            max[c] = max[c].max(v);
        }
    }
    Ok((min, max))
}

/// Widens `[lo, hi]` symmetrically to `min_span` when it is narrower
/// ([`NormaliserConfig::min_span`]), keeping a strictly positive span
/// after rounding.
fn widen(lo: &mut f32, hi: &mut f32, min_span: f32) {
    let span = *hi as f64 - *lo as f64;
    if span < min_span as f64 {
        let mid = (*hi as f64 + *lo as f64) / 2.0;
        let half = min_span as f64 / 2.0;
        *lo = (mid - half) as f32;
        *hi = (mid + half) as f32;
        if *hi <= *lo {
            *hi = lo.next_up();
        }
    }
}

/// Which channels of `layout` belong to `groups`.
fn logit_mask(layout: &ChannelLayout, groups: &[String]) -> Result<Vec<bool>> {
    let mut mask = vec![false; layout.width()];
    for g in groups {
        mask[configured_group(layout, "logit", g)?]
            .iter_mut()
            .for_each(|m| *m = true);
    }
    Ok(mask)
}

/// The channels of group `g`, which the configuration names as a `kind`
/// group (`fixed`, `logit`); an error names it when the layout lacks it.
fn configured_group(layout: &ChannelLayout, kind: &str, g: &str) -> Result<std::ops::Range<usize>> {
    layout.range(g).map_err(|_| {
        Error::invalid(
            "normaliser configuration",
            format!(
                "{kind} group '{g}' is not in the layout {:?}",
                layout.group_names()
            ),
        )
    })
}

impl Normaliser {
    /// How near 0 or 1 a logit group's value may come: values are clamped
    /// to `[LOGIT_EPS, 1 - LOGIT_EPS]` before the logit, so the logit
    /// stays within about +-6.9.
    pub const LOGIT_EPS: f32 = 1e-3;

    /// Fits bounds to row-major data `[rows, layout.width()]`.
    ///
    /// # Errors
    /// [`Error::ChannelCount`] when the data is not a whole number of rows;
    /// [`Error::Invalid`] for no rows, a bad configuration or a fixed group
    /// the layout lacks; [`Error::NonFinite`] naming the channel and step
    /// (row) of the first NaN or infinity.
    pub fn fit(values: &[f32], layout: &ChannelLayout, config: &NormaliserConfig) -> Result<Self> {
        Normaliser::fit_sequences(values, None, layout, config)
    }

    /// Like [`Normaliser::fit`] for data made of sequences of
    /// `steps_per_sequence` rows each, so that errors name the sequence and
    /// the step within it.
    ///
    /// # Errors
    /// As [`Normaliser::fit`].
    pub fn fit_sequences(
        values: &[f32],
        steps_per_sequence: Option<usize>,
        layout: &ChannelLayout,
        config: &NormaliserConfig,
    ) -> Result<Self> {
        config.validate()?;
        let d = layout.width();
        if !values.len().is_multiple_of(d) {
            return Err(Error::ChannelCount {
                context: format!("normaliser data of {} values", values.len()),
                expected: d,
                got: values.len() % d,
            });
        }
        let rows = values.len() / d;
        if rows == 0 {
            return Err(Error::invalid(
                "normaliser data",
                "there are no rows to fit",
            ));
        }
        let groups: Vec<String> = config.logit.iter().cloned().collect();
        let is_logit = logit_mask(layout, &groups)?;
        let (mut min, mut max) = observed_bounds(values, steps_per_sequence, layout, &is_logit)?;
        for (g, &[lo, hi]) in &config.fixed {
            for c in configured_group(layout, "fixed", g)? {
                min[c] = lo;
                max[c] = hi;
            }
        }
        for (lo, hi) in min.iter_mut().zip(&mut max) {
            widen(lo, hi, config.min_span);
        }
        Normaliser::from_bounds(layout.clone(), min, max, config.target)?.with_logit(&groups)
    }

    /// The same normaliser with the channels of `groups` mapped through the
    /// logit before their bounds ([`NormaliserConfig::logit`]); the bounds
    /// are taken to be in logit units already.
    ///
    /// # Errors
    /// [`Error::Invalid`] naming a group the layout lacks.
    pub fn with_logit<S: AsRef<str>>(mut self, groups: &[S]) -> Result<Self> {
        let mut names: Vec<String> = groups.iter().map(|g| g.as_ref().to_string()).collect();
        names.sort();
        names.dedup();
        self.logit = logit_mask(&self.layout, &names)?;
        self.logit_groups = names;
        Ok(self)
    }

    /// The groups mapped through the logit first (sorted; empty for a
    /// plain min-max normaliser).
    pub fn logit_groups(&self) -> &[String] {
        &self.logit_groups
    }

    /// A normaliser with given bounds.
    ///
    /// # Errors
    /// [`Error::ChannelCount`] when the bounds are not as wide as the
    /// layout; [`Error::Invalid`] when a bound is not finite, a channel has
    /// `max <= min`, or the target range is not increasing.
    pub fn from_bounds(
        layout: ChannelLayout,
        min: Vec<f32>,
        max: Vec<f32>,
        target: [f32; 2],
    ) -> Result<Self> {
        let d = layout.width();
        for (what, v) in [("min", &min), ("max", &max)] {
            if v.len() != d {
                return Err(Error::ChannelCount {
                    context: format!("normaliser {what} bounds"),
                    expected: d,
                    got: v.len(),
                });
            }
        }
        let [a, b] = target;
        if !(a.is_finite() && b.is_finite() && a < b) {
            return Err(Error::invalid(
                "normaliser",
                format!("target range [{a}, {b}] must be finite and increasing"),
            ));
        }
        for c in 0..d {
            if !(min[c].is_finite() && max[c].is_finite() && min[c] < max[c]) {
                return Err(Error::invalid(
                    "normaliser",
                    format!(
                        "channel {c} ({}) has bounds [{}, {}]; they must be finite with min < max",
                        layout.label(c).unwrap_or_default(),
                        min[c],
                        max[c]
                    ),
                ));
            }
        }
        Ok(Normaliser {
            logit: vec![false; d],
            logit_groups: Vec::new(),
            layout,
            min,
            max,
            target,
        })
    }

    /// The channel layout the bounds belong to.
    pub fn layout(&self) -> &ChannelLayout {
        &self.layout
    }

    /// Number of channels.
    pub fn width(&self) -> usize {
        self.min.len()
    }

    /// Lower data bound of each channel (after widening).
    pub fn min(&self) -> &[f32] {
        &self.min
    }

    /// Upper data bound of each channel (after widening).
    pub fn max(&self) -> &[f32] {
        &self.max
    }

    /// The output range.
    pub fn target(&self) -> [f32; 2] {
        self.target
    }

    fn check(&self, step: usize, c: usize, v: f32) -> Result<()> {
        if v.is_finite() {
            Ok(())
        } else {
            Err(Error::NonFinite {
                sequence: None,
                step,
                channel: c,
                label: self.layout.label(c).unwrap_or_default(),
                value: v,
            })
        }
    }

    fn rows_of(&self, len: usize) -> Result<()> {
        if !len.is_multiple_of(self.width()) {
            return Err(Error::ChannelCount {
                context: format!("normaliser input of {len} values"),
                expected: self.width(),
                got: len % self.width(),
            });
        }
        Ok(())
    }

    /// Normalises one row (the values of step `step`) in place.
    ///
    /// # Errors
    /// [`Error::ChannelCount`] when the row is not as wide as the layout;
    /// [`Error::NonFinite`] naming channel and step for NaN or infinity (the
    /// row is then left unchanged).
    pub fn normalise_row(&self, step: usize, row: &mut [f32]) -> Result<()> {
        self.row_len(row.len())?;
        for (c, &v) in row.iter().enumerate() {
            self.check(step, c, v)?;
        }
        let [a, b] = self.target;
        for (c, v) in row.iter_mut().enumerate() {
            let (lo, hi) = (self.min[c] as f64, self.max[c] as f64);
            let x = if self.logit[c] { logit(*v) } else { *v as f64 };
            *v = (a as f64 + (x - lo) * (b as f64 - a as f64) / (hi - lo)) as f32;
        }
        Ok(())
    }

    /// Maps one normalised row (step `step`) back to data units, in place.
    ///
    /// # Errors
    /// As [`Normaliser::normalise_row`].
    pub fn denormalise_row(&self, step: usize, row: &mut [f32]) -> Result<()> {
        self.row_len(row.len())?;
        for (c, &v) in row.iter().enumerate() {
            self.check(step, c, v)?;
        }
        let [a, b] = self.target;
        for (c, v) in row.iter_mut().enumerate() {
            let (lo, hi) = (self.min[c] as f64, self.max[c] as f64);
            let x = lo + (*v as f64 - a as f64) * (hi - lo) / (b as f64 - a as f64);
            *v = if self.logit[c] {
                (1.0 / (1.0 + (-x).exp())) as f32
            } else {
                x as f32
            };
        }
        Ok(())
    }

    fn row_len(&self, len: usize) -> Result<()> {
        if len != self.width() {
            return Err(Error::ChannelCount {
                context: "normaliser row".into(),
                expected: self.width(),
                got: len,
            });
        }
        Ok(())
    }

    /// Normalises row-major data `[steps, width]` in place; errors name the
    /// row as the step. Nothing is changed on error.
    ///
    /// # Errors
    /// [`Error::ChannelCount`] for a partial row; [`Error::NonFinite`].
    pub fn normalise_in_place(&self, values: &mut [f32]) -> Result<()> {
        self.rows_of(values.len())?;
        self.scan(values)?;
        for (t, row) in values.chunks_exact_mut(self.width()).enumerate() {
            self.normalise_row(t, row)?;
        }
        Ok(())
    }

    /// Inverse of [`Normaliser::normalise_in_place`].
    ///
    /// # Errors
    /// As [`Normaliser::normalise_in_place`].
    pub fn denormalise_in_place(&self, values: &mut [f32]) -> Result<()> {
        self.rows_of(values.len())?;
        self.scan(values)?;
        for (t, row) in values.chunks_exact_mut(self.width()).enumerate() {
            self.denormalise_row(t, row)?;
        }
        Ok(())
    }

    fn scan(&self, values: &[f32]) -> Result<()> {
        for (t, row) in values.chunks_exact(self.width()).enumerate() {
            for (c, &v) in row.iter().enumerate() {
                self.check(t, c, v)?;
            }
        }
        Ok(())
    }

    /// Normalised copy of row-major data `[steps, width]`.
    ///
    /// # Errors
    /// As [`Normaliser::normalise_in_place`].
    pub fn normalise(&self, values: &[f32]) -> Result<Vec<f32>> {
        let mut v = values.to_vec();
        self.normalise_in_place(&mut v)?;
        Ok(v)
    }

    /// Data-unit copy of normalised row-major data `[steps, width]`.
    ///
    /// # Errors
    /// As [`Normaliser::normalise_in_place`].
    pub fn denormalise(&self, values: &[f32]) -> Result<Vec<f32>> {
        let mut v = values.to_vec();
        self.denormalise_in_place(&mut v)?;
        Ok(v)
    }

    /// The normaliser as JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a normaliser always serialises")
    }

    /// A normaliser from JSON (validated).
    ///
    /// # Errors
    /// [`Error::Json`] for malformed or invalid input.
    pub fn from_json(text: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| Error::json("normaliser", e))
    }

    /// The normaliser as a safetensors buffer, its header in canonical
    /// order: the same normaliser always gives the same bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let (min, max) = (f32_to_le(&self.min), f32_to_le(&self.max));
        let d = self.width();
        let tensors = [
            (
                "min",
                TensorView::new(Dtype::F32, vec![d], &min).expect("sized"),
            ),
            (
                "max",
                TensorView::new(Dtype::F32, vec![d], &max).expect("sized"),
            ),
        ];
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), NORMALISER_FORMAT.to_string());
        meta.insert("version".to_string(), NORMALISER_VERSION.to_string());
        meta.insert(
            "layout".to_string(),
            serde_json::to_string(&self.layout).expect("a layout always serialises"),
        );
        meta.insert(
            "target".to_string(),
            serde_json::to_string(&self.target).expect("an array always serialises"),
        );
        if !self.logit_groups.is_empty() {
            meta.insert(
                "logit".to_string(),
                serde_json::to_string(&self.logit_groups).expect("names always serialise"),
            );
        }
        let mut bytes = safetensors::serialize(tensors, Some(meta))
            .expect("small F32 tensors always serialise");
        canonical_header(&mut std::io::Cursor::new(&mut bytes[..]))
            .expect("a header just written always parses");
        bytes
    }

    /// A normaliser from a safetensors buffer written by
    /// [`Normaliser::to_bytes`].
    ///
    /// # Errors
    /// [`Error::Corrupt`] for anything that is not such a buffer.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        Self::parse(bytes, Path::new("<memory>"))
    }

    fn parse(bytes: &[u8], path: &Path) -> Result<Self> {
        let corrupt = |reason: String| Error::Corrupt {
            what: "normaliser",
            path: PathBuf::from(path),
            reason,
        };
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| corrupt(format!("not a valid safetensors file: {e}")))?;
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
        let meta = meta.metadata().clone().unwrap_or_default();
        match meta.get("format") {
            Some(f) if f == NORMALISER_FORMAT => {}
            other => {
                return Err(corrupt(format!(
                    "format tag is {other:?}, expected '{NORMALISER_FORMAT}'"
                )))
            }
        }
        let get = |k: &str| {
            meta.get(k)
                .ok_or_else(|| corrupt(format!("metadata lacks '{k}'")))
        };
        let layout: ChannelLayout = serde_json::from_str(get("layout")?)
            .map_err(|e| corrupt(format!("bad layout: {e}")))?;
        let target: [f32; 2] = serde_json::from_str(get("target")?)
            .map_err(|e| corrupt(format!("bad target: {e}")))?;
        let read = |name: &str| -> Result<Vec<f32>> {
            let t = st
                .tensor(name)
                .map_err(|e| corrupt(format!("tensor '{name}': {e}")))?;
            if t.dtype() != Dtype::F32 || t.shape() != [layout.width()] {
                return Err(corrupt(format!(
                    "tensor '{name}' is {:?} {:?}, expected F32 [{}]",
                    t.dtype(),
                    t.shape(),
                    layout.width()
                )));
            }
            let v = f32_from_le(t.data());
            match v.iter().position(|x| !x.is_finite()) {
                Some(c) => Err(corrupt(format!(
                    "tensor '{name}' holds a non-finite value {} at channel {c} ({})",
                    v[c],
                    layout.label(c).unwrap_or_default()
                ))),
                None => Ok(v),
            }
        };
        let (min, max) = (read("min")?, read("max")?);
        let groups: Vec<String> = match meta.get("logit") {
            Some(text) => {
                serde_json::from_str(text).map_err(|e| corrupt(format!("bad logit groups: {e}")))?
            }
            None => Vec::new(),
        };
        Normaliser::from_bounds(layout, min, max, target)
            .and_then(|n| n.with_logit(&groups))
            .map_err(|e| corrupt(e.to_string()))
    }

    /// Writes the normaliser as a safetensors file (the bytes of
    /// [`Normaliser::to_bytes`]), atomically, with mode 0644 on unix.
    ///
    /// # Errors
    /// [`Error::Io`] when the file cannot be written.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let bytes = self.to_bytes();
        write_bytes_atomic(path.as_ref(), &bytes)
    }

    /// Reads a normaliser file written by [`Normaliser::save`].
    ///
    /// # Errors
    /// [`Error::Io`] when it cannot be read; [`Error::Corrupt`], naming the
    /// file, when it is not a valid normaliser file (a NaN or infinite
    /// bound included: the error names the tensor and channel).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&bytes, path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two() -> ChannelLayout {
        ChannelLayout::single("x", 2).unwrap()
    }

    #[test]
    fn maps_range_and_widens() {
        let data = [0.0, 5.0, 10.0, 5.0, 5.0, 5.0];
        let n = Normaliser::fit(&data, &two(), &NormaliserConfig::default()).unwrap();
        assert_eq!(n.min(), &[0.0, 4.995]);
        let y = n.normalise(&data).unwrap();
        let want = [0.1, 0.5, 0.9, 0.5, 0.5, 0.5];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
        let back = n.denormalise(&y).unwrap();
        for (a, b) in back.iter().zip(data) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn nan_is_named() {
        let l = ChannelLayout::nextage();
        let mut data = vec![0.0; 27 * 4];
        data[2 * 27 + 13] = f32::NAN;
        let e = Normaliser::fit_sequences(&data, Some(2), &l, &NormaliserConfig::default())
            .unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(
                e,
                Error::NonFinite {
                    sequence: Some(1),
                    step: 0,
                    channel: 13,
                    ..
                }
            ),
            "{msg}"
        );
        assert!(msg.contains("grippers/LARM_GRIPPER"), "{msg}");
        let n = Normaliser::fit(&[0.0; 27], &l, &NormaliserConfig::default()).unwrap();
        let mut row = vec![0.0; 27];
        row[3] = f32::INFINITY;
        let e = n.normalise_row(7, &mut row).unwrap_err().to_string();
        assert!(e.contains("step 7") && e.contains("RARM_JOINT3"), "{e}");
        assert_eq!(row[0], 0.0, "row must be left unchanged");
        assert!(n.normalise(&[0.0; 5]).is_err());
    }

    #[test]
    fn fixed_groups_and_bad_config() {
        let l = ChannelLayout::nextage();
        let data = vec![0.3; 27 * 2];
        let cfg = NormaliserConfig::default().with_fixed("instruction", 0.0, 1.0);
        let n = Normaliser::fit(&data, &l, &cfg).unwrap();
        assert_eq!(n.min()[24..], [0.0; 3]);
        assert_eq!(n.max()[24..], [1.0; 3]);
        let bad = NormaliserConfig::default().with_fixed("nope", 0.0, 1.0);
        assert!(Normaliser::fit(&data, &l, &bad).is_err());
        let bad = NormaliserConfig::default().with_min_span(0.0);
        assert!(Normaliser::fit(&data, &l, &bad).is_err());
        assert!(Normaliser::fit(&[], &l, &cfg).is_err());
        assert!(
            Normaliser::from_bounds(two(), vec![0.0, 1.0], vec![1.0, 1.0], [0.1, 0.9]).is_err()
        );
        assert!(Normaliser::from_bounds(two(), vec![0.0], vec![1.0], [0.1, 0.9]).is_err());
    }

    #[test]
    fn serialises() {
        let n =
            Normaliser::fit(&[0.0, 1.0, 2.0, -3.0], &two(), &NormaliserConfig::default()).unwrap();
        assert_eq!(Normaliser::from_json(&n.to_json()).unwrap(), n);
        let b = n.to_bytes();
        assert_eq!(Normaliser::from_bytes(&b).unwrap(), n);
        assert!(matches!(
            Normaliser::from_bytes(&b[..b.len() - 1]),
            Err(Error::Corrupt { .. })
        ));
        assert!(Normaliser::from_bytes(b"garbage").is_err());
        let bad = n.to_json().replace("\"max\":[2.0", "\"max\":[-9.0");
        assert!(Normaliser::from_json(&bad).is_err());
    }

    #[test]
    fn logit_groups_spread_a_saturated_code_and_invert() {
        let l = ChannelLayout::new(vec![
            crate::layout::ChannelGroup::new("a", 1),
            crate::layout::ChannelGroup::new("f", 1),
        ])
        .unwrap();
        // The second channel is a sigmoid code: its extremes land on the
        // target's ends in logit units, its middle in the middle.
        let data = [0.0, 0.01, 1.0, 0.5, 2.0, 0.99];
        let cfg = NormaliserConfig::default().with_logit("f");
        let n = Normaliser::fit(&data, &l, &cfg).unwrap();
        assert_eq!(n.logit_groups(), ["f".to_string()]);
        let y = n.normalise(&data).unwrap();
        for (a, b) in y.iter().zip([0.1, 0.1, 0.5, 0.5, 0.9, 0.9]) {
            assert!((a - b).abs() < 1e-5, "{y:?}");
        }
        // Plain min-max would put 0.9 at 0.8 of the span; the logit puts it
        // at ln 9 / ln 99 of the half span above the middle.
        let mut row = [1.0, 0.9];
        n.normalise_row(0, &mut row).unwrap();
        let want = 0.5 + 0.4 * (9f64.ln() / 99f64.ln());
        assert!((f64::from(row[1]) - want).abs() < 1e-5, "{row:?}");
        n.denormalise_row(0, &mut row).unwrap();
        assert!((row[1] - 0.9).abs() < 1e-5 && (row[0] - 1.0).abs() < 1e-6);
        // 0 and 1 are clamped, not infinite.
        let mut row = [0.0, 0.0];
        n.normalise_row(0, &mut row).unwrap();
        assert!(row[1].is_finite() && row[1] < 0.1);
        // Carried by JSON and by the file, and named when wrong.
        assert_eq!(Normaliser::from_json(&n.to_json()).unwrap(), n);
        assert_eq!(Normaliser::from_bytes(&n.to_bytes()).unwrap(), n);
        let bad = NormaliserConfig::default().with_logit("image");
        let e = Normaliser::fit(&data, &l, &bad).unwrap_err().to_string();
        assert!(e.contains("logit group 'image'"), "{e}");
    }

    #[test]
    fn a_normaliser_without_logit_groups_writes_no_logit_key() {
        let n =
            Normaliser::fit(&[0.0, 1.0, 2.0, -3.0], &two(), &NormaliserConfig::default()).unwrap();
        let (_, meta) = SafeTensors::read_metadata(&n.to_bytes()).unwrap();
        let meta = meta.metadata().clone().unwrap_or_default();
        assert!(!meta.contains_key("logit"));
        assert!(!n.to_json().contains("logit"));
    }
}
