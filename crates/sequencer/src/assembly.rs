//! Joining per-subtask recordings into whole sequences by pattern.

use std::collections::BTreeMap;
use std::ops::Range;

use crate::dataset::{Dataset, DatasetMeta, Frames, SequenceMeta};
use crate::error::{Error, Result};
use crate::layout::ChannelLayout;
use crate::schedule::{Schedule, Segment};

/// What was recorded during one subtask: channel groups by name (row-major
/// `[steps, width]`) and optional RGB camera frames.
///
/// A recording holds either the behaviour phase only (e.g. 132 steps, the
/// first being the home pose) or the whole subtask (instruction phase plus
/// behaviour phase, e.g. 152 steps). In the first case assembly fills the
/// instruction phase by holding the first step, as the robot stays at the
/// home pose while it is instructed.
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    subtask: String,
    steps: usize,
    groups: BTreeMap<String, (usize, Vec<f32>)>,
    frames: Option<Frames>,
}

impl Recording {
    /// An empty recording of `steps` steps of subtask `subtask`.
    pub fn new(subtask: impl Into<String>, steps: usize) -> Self {
        Recording {
            subtask: subtask.into(),
            steps,
            groups: BTreeMap::new(),
            frames: None,
        }
    }

    /// Adds (or replaces) group `name` of `width` channels.
    ///
    /// # Errors
    /// [`Error::Shape`] when `values` is not `steps * width` long or
    /// `width` is 0.
    pub fn with_group(
        mut self,
        name: impl Into<String>,
        width: usize,
        values: Vec<f32>,
    ) -> Result<Self> {
        let name = name.into();
        if width == 0 || values.len() != self.steps * width {
            return Err(Error::shape(
                format!(
                    "group '{name}' of the recording of subtask '{}'",
                    self.subtask
                ),
                format!(
                    "[{}, {width}] = {} values (width > 0)",
                    self.steps,
                    self.steps * width
                ),
                format!("{} values", values.len()),
            ));
        }
        self.groups.insert(name, (width, values));
        Ok(self)
    }

    /// Adds camera frames, one per step.
    ///
    /// # Errors
    /// [`Error::Shape`] when there is not one frame per step.
    pub fn with_frames(mut self, frames: Frames) -> Result<Self> {
        if frames.count() != self.steps {
            return Err(Error::shape(
                format!("frames of the recording of subtask '{}'", self.subtask),
                format!("{} frames (one per step)", self.steps),
                format!("{} frames", frames.count()),
            ));
        }
        self.frames = Some(frames);
        Ok(self)
    }

    /// The subtask recorded.
    pub fn subtask(&self) -> &str {
        &self.subtask
    }

    /// Number of steps.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Width and values of group `name`, if recorded.
    pub fn group(&self, name: &str) -> Option<(usize, &[f32])> {
        self.groups.get(name).map(|(w, v)| (*w, v.as_slice()))
    }

    /// Names of the recorded groups.
    pub fn group_names(&self) -> Vec<&str> {
        self.groups.keys().map(String::as_str).collect()
    }

    /// The camera frames, if any.
    pub fn frames(&self) -> Option<&Frames> {
        self.frames.as_ref()
    }
}

/// One assembled sequence: row-major values `[steps, layout width]` and
/// optional frames (one per step).
#[derive(Clone, Debug, PartialEq)]
pub struct Sequence {
    /// Values, row-major `[steps, width]`.
    pub values: Vec<f32>,
    /// Camera frames, one per step.
    pub frames: Option<Frames>,
}

/// Joins per-subtask [`Recording`]s into one sequence by the order of a
/// [`Schedule`], filling the instruction group from the schedule.
///
/// Every layout group except the instruction group must be present in
/// every recording with the layout's width; groups a recording has beyond
/// the layout are ignored. A recording may not carry the instruction group:
/// the schedule generates it.
#[derive(Clone, Debug, PartialEq)]
pub struct Assembler {
    layout: ChannelLayout,
    instruction_group: Option<String>,
}

impl Assembler {
    /// An assembler for `layout`; its instruction group is the one called
    /// [`ChannelLayout::INSTRUCTION`] if the layout has it.
    pub fn new(layout: ChannelLayout) -> Self {
        let instruction_group = layout
            .contains(ChannelLayout::INSTRUCTION)
            .then(|| ChannelLayout::INSTRUCTION.to_string());
        Assembler {
            layout,
            instruction_group,
        }
    }

    /// The same assembler with another instruction group (`None`: the
    /// layout has none and the schedule's instructions are not written).
    ///
    /// # Errors
    /// [`Error::UnknownGroup`] when the layout lacks the group.
    pub fn with_instruction_group(mut self, group: Option<&str>) -> Result<Self> {
        if let Some(g) = group {
            self.layout.range(g)?;
        }
        self.instruction_group = group.map(str::to_string);
        Ok(self)
    }

    /// The output layout.
    pub fn layout(&self) -> &ChannelLayout {
        &self.layout
    }

    /// The group filled from the schedule, if any.
    pub fn instruction_group(&self) -> Option<&str> {
        self.instruction_group.as_deref()
    }

    /// Joins `recordings`, one per subtask of `schedule` in order.
    ///
    /// # Errors
    /// * [`Error::Shape`] for a wrong number of recordings;
    /// * [`Error::Recording`] for a recording of another subtask, a length
    ///   that is neither the behaviour phase nor the whole subtask, a missing
    ///   group, an instruction group in a recording, or frames in some
    ///   recordings only or of differing sizes;
    /// * [`Error::ChannelCount`] when a group's width, or the vocabulary
    ///   size, does not match the layout;
    /// * [`Error::NonFinite`] naming the step and channel of a NaN.
    pub fn assemble(&self, schedule: &Schedule, recordings: &[Recording]) -> Result<Sequence> {
        let pattern = schedule.pattern();
        let segs = schedule.segments();
        if recordings.len() != segs.len() {
            return Err(Error::shape(
                format!("recordings for pattern '{pattern}'"),
                format!(
                    "{} recordings, one per subtask ({})",
                    segs.len(),
                    segs.iter()
                        .map(|s| s.subtask.as_str())
                        .collect::<Vec<_>>()
                        .join("-")
                ),
                format!("{} recordings", recordings.len()),
            ));
        }
        let d = self.layout.width();
        let t_total = schedule.len();
        let instr_range = self.instruction_range(schedule)?;
        let frame_size = frame_size(pattern, recordings)?;
        let mut values = vec![0.0f32; t_total * d];
        let mut pixels = frame_size.map(|(h, w)| Vec::with_capacity(t_total * h * w * 3));
        for (i, (seg, rec)) in segs.iter().zip(recordings).enumerate() {
            let hold = self.hold(pattern, i, seg, rec)?;
            let start = schedule.subtask_starts()[i];
            let place = Placement {
                pattern,
                index: i,
                steps: seg.steps(),
                hold,
                start,
            };
            self.copy_groups(&place, rec, &mut values)?;
            if let (Some(px), Some((h, w))) = (pixels.as_mut(), frame_size) {
                let f = rec.frames.as_ref().expect("checked by frame_size");
                if (f.height(), f.width()) != (h, w) {
                    return Err(recording_error(
                        pattern,
                        i,
                        format!(
                            "frames are {}x{} but the first recording's are {h}x{w}",
                            f.height(),
                            f.width()
                        ),
                    ));
                }
                for row in 0..seg.steps() {
                    px.extend_from_slice(f.frame(row.saturating_sub(hold)).expect("counted"));
                }
            }
        }
        if let Some(r) = instr_range {
            let v = schedule.vocabulary().len();
            let m = schedule.instruction_matrix();
            for t in 0..t_total {
                values[t * d + r.start..t * d + r.end].copy_from_slice(&m[t * v..(t + 1) * v]);
            }
        }
        let frames = match (pixels, frame_size) {
            (Some(px), Some((h, w))) => Some(Frames::new(t_total, h, w, px)?),
            _ => None,
        };
        Ok(Sequence { values, frames })
    }

    /// The instruction group's channels, checked against the schedule's
    /// vocabulary; `None` without an instruction group.
    fn instruction_range(&self, schedule: &Schedule) -> Result<Option<Range<usize>>> {
        let Some(g) = &self.instruction_group else {
            return Ok(None);
        };
        let r = self.layout.range(g)?;
        if r.len() != schedule.vocabulary().len() {
            return Err(Error::ChannelCount {
                context: format!(
                    "instruction group '{g}' for vocabulary {:?}",
                    schedule.vocabulary().names()
                ),
                expected: r.len(),
                got: schedule.vocabulary().len(),
            });
        }
        Ok(Some(r))
    }

    /// How many steps of the instruction phase recording `i` (for `seg`)
    /// leaves to be held at its first row: the whole phase for a behaviour
    /// phase, none for a whole subtask. Checks that it is of `seg`'s
    /// subtask, of one of those lengths, and without the instruction group.
    fn hold(&self, pattern: &str, i: usize, seg: &Segment, rec: &Recording) -> Result<usize> {
        if rec.subtask != seg.subtask {
            return Err(recording_error(
                pattern,
                i,
                format!(
                    "is of subtask '{}' but the pattern has '{}' there",
                    rec.subtask, seg.subtask
                ),
            ));
        }
        let hold = if rec.steps == seg.behaviour_steps {
            seg.instruction_steps
        } else if rec.steps == seg.steps() {
            0
        } else {
            return Err(recording_error(
                pattern,
                i,
                format!(
                    "subtask '{}' has {} steps; expected {} (behaviour phase) or {} (whole subtask)",
                    rec.subtask,
                    rec.steps,
                    seg.behaviour_steps,
                    seg.steps()
                ),
            ));
        };
        if let Some(g) = &self.instruction_group {
            if rec.groups.contains_key(g) {
                return Err(recording_error(
                    pattern,
                    i,
                    format!("supplies group '{g}', which the schedule generates"),
                ));
            }
        }
        Ok(hold)
    }

    /// Copies a recording's data groups into `values` (the sequence's
    /// rows) where `place` puts them; checks each group's presence, width
    /// and finiteness.
    fn copy_groups(
        &self,
        place: &Placement<'_>,
        rec: &Recording,
        values: &mut [f32],
    ) -> Result<()> {
        let Placement {
            pattern,
            index: i,
            steps,
            hold,
            start,
        } = *place;
        let d = self.layout.width();
        let data_groups = self
            .layout
            .groups()
            .iter()
            .filter(|g| Some(&g.name) != self.instruction_group.as_ref());
        for g in data_groups {
            let range = self.layout.range(&g.name)?;
            let (w, src) = rec.group(&g.name).ok_or_else(|| {
                recording_error(
                    pattern,
                    i,
                    format!(
                        "subtask '{}' lacks group '{}' (width {}) that the layout needs; it has {:?}",
                        rec.subtask,
                        g.name,
                        g.width,
                        rec.group_names()
                    ),
                )
            })?;
            if w != g.width {
                return Err(Error::ChannelCount {
                    context: format!(
                        "recording {i} (subtask '{}') of pattern '{pattern}', group '{}'",
                        rec.subtask, g.name
                    ),
                    expected: g.width,
                    got: w,
                });
            }
            for row in 0..steps {
                let src_row = row.saturating_sub(hold);
                let t = start + row;
                let s = &src[src_row * w..(src_row + 1) * w];
                if let Some(k) = s.iter().position(|v| !v.is_finite()) {
                    return Err(Error::NonFinite {
                        sequence: None,
                        step: t,
                        channel: range.start + k,
                        label: self.layout.label(range.start + k).unwrap_or_default(),
                        value: s[k],
                    });
                }
                values[t * d + range.start..t * d + range.end].copy_from_slice(s);
            }
        }
        Ok(())
    }
}

/// Where one recording goes in an assembled sequence.
#[derive(Clone, Copy)]
struct Placement<'a> {
    /// The schedule's pattern, for errors.
    pattern: &'a str,
    /// The recording's index in the pattern.
    index: usize,
    /// The subtask's steps in the sequence.
    steps: usize,
    /// Steps the recording's first row is held for (the instruction phase
    /// of a behaviour-phase recording).
    hold: usize,
    /// The subtask's first step in the sequence.
    start: usize,
}

/// [`Error::Recording`] for recording `index` of `pattern`.
fn recording_error(pattern: &str, index: usize, reason: String) -> Error {
    Error::Recording {
        pattern: pattern.to_string(),
        index,
        reason,
    }
}

/// The frames' size when every recording has frames, `None` when none
/// has; an error naming the first without when only some have.
fn frame_size(pattern: &str, recordings: &[Recording]) -> Result<Option<(usize, usize)>> {
    let with_frames = recordings.iter().filter(|r| r.frames.is_some()).count();
    if with_frames != 0 && with_frames != recordings.len() {
        let i = recordings
            .iter()
            .position(|r| r.frames.is_none())
            .unwrap_or(0);
        return Err(recording_error(
            pattern,
            i,
            "has no frames while other recordings of the pattern do".into(),
        ));
    }
    Ok(recordings
        .first()
        .and_then(|r| r.frames.as_ref())
        .map(|f| (f.height(), f.width())))
}

/// Collects assembled sequences into a [`Dataset`].
#[derive(Clone, Debug)]
pub struct DatasetBuilder {
    assembler: Assembler,
    steps: Option<usize>,
    frame_size: Option<Option<(usize, usize)>>,
    values: Vec<f32>,
    pixels: Vec<u8>,
    sequences: Vec<SequenceMeta>,
    attributes: BTreeMap<String, serde_json::Value>,
}

impl DatasetBuilder {
    /// A builder for sequences of `layout`.
    pub fn new(layout: ChannelLayout) -> Self {
        DatasetBuilder::with_assembler(Assembler::new(layout))
    }

    /// A builder using a configured assembler.
    pub fn with_assembler(assembler: Assembler) -> Self {
        DatasetBuilder {
            assembler,
            steps: None,
            frame_size: None,
            values: Vec::new(),
            pixels: Vec::new(),
            sequences: Vec::new(),
            attributes: BTreeMap::new(),
        }
    }

    /// Sets a free-form dataset attribute (stored in the JSON metadata).
    pub fn attribute(&mut self, key: impl Into<String>, value: serde_json::Value) -> &mut Self {
        self.attributes.insert(key.into(), value);
        self
    }

    /// Number of sequences so far.
    pub fn len(&self) -> usize {
        self.sequences.len()
    }

    /// Whether no sequence was added yet.
    pub fn is_empty(&self) -> bool {
        self.sequences.is_empty()
    }

    /// Reserves room for `bytes` more bytes of frames (for example the
    /// total of the recordings about to be pushed), so that pushing them
    /// copies each frame once instead of regrowing the frame buffer. A hint
    /// only: pushing more or less is fine.
    pub fn reserve_frames(&mut self, bytes: usize) {
        self.pixels.reserve(bytes);
    }

    /// Assembles `recordings` by `meta.schedule` and adds the sequence.
    ///
    /// # Errors
    /// As [`Assembler::assemble`], and [`Error::Shape`] when the sequence's
    /// length or frame size differs from those already added, or frames are
    /// present in some sequences only.
    pub fn push(&mut self, meta: SequenceMeta, recordings: &[Recording]) -> Result<()> {
        let seq = self.assembler.assemble(&meta.schedule, recordings)?;
        self.push_sequence(meta, seq)
    }

    /// Adds an already assembled sequence.
    ///
    /// # Errors
    /// [`Error::Shape`] when it does not match the layout, its schedule or
    /// the sequences already added.
    pub fn push_sequence(&mut self, meta: SequenceMeta, sequence: Sequence) -> Result<()> {
        let t = meta.schedule.len();
        let d = self.assembler.layout.width();
        let n = self.sequences.len();
        if sequence.values.len() != t * d {
            return Err(Error::shape(
                format!("sequence {n} (pattern '{}')", meta.schedule.pattern()),
                format!("[{t}, {d}] values"),
                format!("{} values", sequence.values.len()),
            ));
        }
        if let Some(t0) = self.steps {
            if t0 != t {
                return Err(Error::shape(
                    format!("sequence {n} (pattern '{}')", meta.schedule.pattern()),
                    format!("{t0} steps like the sequences before it"),
                    format!("{t} steps"),
                ));
            }
        }
        let size = sequence.frames.as_ref().map(|f| (f.height(), f.width()));
        if let Some(f) = &sequence.frames {
            if f.count() != t {
                return Err(Error::shape(
                    format!("frames of sequence {n}"),
                    format!("{t} frames"),
                    format!("{} frames", f.count()),
                ));
            }
        }
        if let Some(s0) = self.frame_size {
            if s0 != size {
                let txt = |s: Option<(usize, usize)>| {
                    s.map_or("no frames".to_string(), |(h, w)| format!("{h}x{w} frames"))
                };
                return Err(Error::shape(
                    format!("sequence {n} (pattern '{}')", meta.schedule.pattern()),
                    txt(s0),
                    txt(size),
                ));
            }
        }
        self.steps = Some(t);
        self.frame_size = Some(size);
        self.values.extend_from_slice(&sequence.values);
        if let Some(f) = sequence.frames {
            self.pixels.extend_from_slice(f.data());
        }
        self.sequences.push(meta);
        Ok(())
    }

    /// The dataset.
    ///
    /// # Errors
    /// [`Error::Invalid`] when no sequence was added.
    pub fn build(self) -> Result<Dataset> {
        let steps = self
            .steps
            .ok_or_else(|| Error::invalid("dataset", "no sequences were added"))?;
        let n = self.sequences.len();
        let images = match self.frame_size.flatten() {
            Some((h, w)) => Some(Frames::new(n * steps, h, w, self.pixels)?),
            None => None,
        };
        let meta = DatasetMeta {
            layout: self.assembler.layout,
            sequences: self.sequences,
            attributes: self.attributes,
        };
        Dataset::new(meta, self.values, images)
    }
}
