//! Datasets of whole sequences: in-memory form, safetensors storage with
//! JSON metadata, and EIPL-style `.npy` import and export.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::io::{
    canonical_header, f32_from_le, f32_to_le, write_atomic_via_path, write_bytes_atomic,
};
use crate::layout::{ChannelGroup, ChannelLayout};
use crate::normaliser::{Normaliser, NormaliserConfig};
use crate::npy::NpyArray;
use crate::schedule::Schedule;
use crate::task::Role;

/// Format tag stored in a dataset file's metadata.
pub const DATASET_FORMAT: &str = "sequencer.dataset";
const DATASET_VERSION: &str = "1";

/// RGB camera frames, `uint8` `[count, height, width, 3]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frames {
    count: usize,
    height: usize,
    width: usize,
    data: Vec<u8>,
}

impl Frames {
    /// Colour channels per pixel.
    pub const CHANNELS: usize = 3;

    /// Frames from row-major RGB pixels.
    ///
    /// # Errors
    /// [`Error::Shape`] for a zero height or width or a pixel count that
    /// does not match.
    pub fn new(count: usize, height: usize, width: usize, data: Vec<u8>) -> Result<Self> {
        let need = count
            .checked_mul(height)
            .and_then(|x| x.checked_mul(width))
            .and_then(|x| x.checked_mul(Self::CHANNELS));
        if height == 0 || width == 0 || need != Some(data.len()) {
            return Err(Error::shape(
                "frames",
                format!("[{count}, {height}, {width}, 3] bytes with height, width > 0"),
                format!("{} bytes", data.len()),
            ));
        }
        Ok(Frames {
            count,
            height,
            width,
            data,
        })
    }

    /// Number of frames.
    pub fn count(&self) -> usize {
        self.count
    }

    /// Frame height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Frame width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Bytes per frame.
    pub fn frame_len(&self) -> usize {
        self.height * self.width * Self::CHANNELS
    }

    /// Frame `i`, row-major RGB.
    pub fn frame(&self, i: usize) -> Option<&[u8]> {
        let l = self.frame_len();
        (i < self.count).then(|| &self.data[i * l..(i + 1) * l])
    }

    /// All pixels.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// All pixels, by value.
    pub fn into_data(self) -> Vec<u8> {
        self.data
    }
}

/// Where the manipulated object (the shirt) lay for a sequence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectPosition {
    /// A name for the position, e.g. `"p1"` or `"between p1 and p2"`.
    #[serde(default)]
    pub label: String,
    /// Forward offset in metres, in the robot's base (WAIST) frame.
    pub x: f64,
    /// Lateral offset in metres, in the robot's base (WAIST) frame.
    pub y: f64,
    /// Rotation about the vertical axis in radians.
    #[serde(default)]
    pub yaw: f64,
}

impl ObjectPosition {
    /// A labelled position without rotation.
    pub fn new(label: impl Into<String>, x: f64, y: f64) -> Self {
        ObjectPosition {
            label: label.into(),
            x,
            y,
            yaw: 0.0,
        }
    }
}

/// Metadata of one sequence of a dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceMeta {
    /// The schedule the sequence follows (it names the pattern).
    pub schedule: Schedule,
    /// Training or test, when known.
    #[serde(default)]
    pub role: Option<Role>,
    /// Where the object lay.
    #[serde(default)]
    pub object_position: Option<ObjectPosition>,
    /// Seed of the demonstration's random variation, if generated.
    #[serde(default)]
    pub seed: Option<u64>,
}

impl SequenceMeta {
    /// Metadata with only a schedule.
    pub fn new(schedule: Schedule) -> Self {
        SequenceMeta {
            schedule,
            role: None,
            object_position: None,
            seed: None,
        }
    }

    /// With a role.
    pub fn with_role(mut self, role: Role) -> Self {
        self.role = Some(role);
        self
    }

    /// With an object position.
    pub fn with_position(mut self, position: ObjectPosition) -> Self {
        self.object_position = Some(position);
        self
    }

    /// With a seed.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = Some(seed);
        self
    }

    /// The pattern name (from the schedule).
    pub fn pattern(&self) -> &str {
        self.schedule.pattern()
    }
}

/// Metadata of a dataset: the channel layout, each sequence's metadata and
/// free-form attributes. Stored as JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    /// Layout of each row.
    pub layout: ChannelLayout,
    /// One entry per sequence.
    pub sequences: Vec<SequenceMeta>,
    /// Anything else worth keeping (generator settings, image size...).
    #[serde(default)]
    pub attributes: BTreeMap<String, serde_json::Value>,
}

/// Where [`Dataset::export_eipl`] wrote its files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EiplFiles {
    /// `joints.npy`: float32 `[N, T, D]`.
    pub joints: PathBuf,
    /// `images.npy`: uint8 `[N, T, H, W, 3]`, when the dataset has images.
    pub images: Option<PathBuf>,
    /// `meta.json`: the [`DatasetMeta`] of the exported channels.
    pub meta: PathBuf,
}

/// `N` sequences of `T` steps of `D` channels (row-major `[N, T, D]`
/// `f32`), optional images `[N, T, H, W, 3]` `u8`, and metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    meta: DatasetMeta,
    steps: usize,
    values: Vec<f32>,
    images: Option<Frames>,
}

/// The dataset metadata of safetensors `bytes` (from `path`): the format
/// tag and version checked, the `meta` JSON parsed.
fn parse_meta(bytes: &[u8], path: &Path) -> Result<DatasetMeta> {
    let (_, header) =
        SafeTensors::read_metadata(bytes).map_err(|e| corrupt(path, e.to_string()))?;
    let kv = header.metadata().clone().unwrap_or_default();
    match kv.get("format") {
        Some(f) if f == DATASET_FORMAT => {}
        other => {
            return Err(corrupt(
                path,
                format!("format tag is {other:?}, expected '{DATASET_FORMAT}'"),
            ))
        }
    }
    match kv.get("version") {
        Some(v) if v == DATASET_VERSION => {}
        other => return Err(corrupt(path, format!("unsupported version {other:?}"))),
    }
    serde_json::from_str(
        kv.get("meta")
            .ok_or_else(|| corrupt(path, "metadata lacks 'meta'"))?,
    )
    .map_err(|e| corrupt(path, format!("bad metadata JSON: {e}")))
}

/// The `values` tensor of `st` (from `path`), of the shape `meta` asks
/// for and every value finite (the first that is not named by sequence,
/// step and channel).
fn parse_values(st: &SafeTensors<'_>, meta: &DatasetMeta, path: &Path) -> Result<Vec<f32>> {
    let n = meta.sequences.len();
    let t = meta.sequences.first().map_or(0, |s| s.schedule.len());
    let d = meta.layout.width();
    let v = st
        .tensor("values")
        .map_err(|e| corrupt(path, format!("tensor 'values': {e}")))?;
    if v.dtype() != Dtype::F32 || v.shape() != [n, t, d] {
        return Err(corrupt(
            path,
            format!(
                "tensor 'values' is {:?} {:?}; the metadata asks for F32 [{n}, {t}, {d}]",
                v.dtype(),
                v.shape()
            ),
        ));
    }
    let values = f32_from_le(v.data());
    if let Some(k) = values.iter().position(|x| !x.is_finite()) {
        let (row, c) = (k / d.max(1), k % d.max(1));
        return Err(corrupt(
            path,
            format!(
                "tensor 'values' holds a non-finite value {} at sequence {}, step {}, \
                 channel {c} ({})",
                values[k],
                row / t.max(1),
                row % t.max(1),
                meta.layout.label(c).unwrap_or_default()
            ),
        ));
    }
    Ok(values)
}

fn corrupt(path: &Path, reason: impl Into<String>) -> Error {
    Error::Corrupt {
        what: "dataset",
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

impl Dataset {
    /// A dataset from its parts.
    ///
    /// # Errors
    /// * [`Error::Invalid`] for no sequences or schedules of differing
    ///   lengths;
    /// * [`Error::Shape`] when `values` is not `[N, T, D]` or the images
    ///   not `N * T` frames;
    /// * [`Error::NonFinite`] naming sequence, step and channel of a NaN.
    pub fn new(meta: DatasetMeta, values: Vec<f32>, images: Option<Frames>) -> Result<Self> {
        let n = meta.sequences.len();
        let first = meta
            .sequences
            .first()
            .ok_or_else(|| Error::invalid("dataset", "it has no sequences"))?;
        let t = first.schedule.len();
        if let Some((i, s)) = meta
            .sequences
            .iter()
            .enumerate()
            .find(|(_, s)| s.schedule.len() != t)
        {
            return Err(Error::invalid(
                "dataset",
                format!(
                    "sequence {i} (pattern '{}') has {} steps but sequence 0 has {t}",
                    s.pattern(),
                    s.schedule.len()
                ),
            ));
        }
        let d = meta.layout.width();
        if values.len() != n * t * d {
            return Err(Error::shape(
                "dataset values",
                format!("[{n}, {t}, {d}] = {} values", n * t * d),
                format!("{} values", values.len()),
            ));
        }
        if let Some(f) = &images {
            if f.count() != n * t {
                return Err(Error::shape(
                    "dataset images",
                    format!("[{n}, {t}, H, W, 3] = {} frames", n * t),
                    format!("{} frames", f.count()),
                ));
            }
        }
        for (r, row) in values.chunks_exact(d).enumerate() {
            if let Some(c) = row.iter().position(|v| !v.is_finite()) {
                return Err(Error::NonFinite {
                    sequence: Some(r / t),
                    step: r % t,
                    channel: c,
                    label: meta.layout.label(c).unwrap_or_default(),
                    value: row[c],
                });
            }
        }
        Ok(Dataset {
            meta,
            steps: t,
            values,
            images,
        })
    }

    /// The metadata.
    pub fn meta(&self) -> &DatasetMeta {
        &self.meta
    }

    /// The channel layout.
    pub fn layout(&self) -> &ChannelLayout {
        &self.meta.layout
    }

    /// Number of sequences `N`.
    pub fn len(&self) -> usize {
        self.meta.sequences.len()
    }

    /// Always `false`: a dataset has at least one sequence.
    pub fn is_empty(&self) -> bool {
        self.meta.sequences.is_empty()
    }

    /// Steps per sequence `T`.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Channels per step `D`.
    pub fn width(&self) -> usize {
        self.meta.layout.width()
    }

    /// All values, row-major `[N, T, D]`.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// The images, `N * T` frames in sequence-major order, if any.
    pub fn images(&self) -> Option<&Frames> {
        self.images.as_ref()
    }

    /// The frame of sequence `n` at step `t`, if there are images.
    pub fn frame(&self, n: usize, t: usize) -> Option<&[u8]> {
        if n >= self.len() || t >= self.steps {
            return None;
        }
        self.images.as_ref()?.frame(n * self.steps + t)
    }

    fn check_index(&self, n: usize) -> Result<()> {
        if n >= self.len() {
            return Err(Error::invalid(
                "sequence index",
                format!("{n} asked for, the dataset has {}", self.len()),
            ));
        }
        Ok(())
    }

    /// Values of sequence `n`, row-major `[T, D]`.
    ///
    /// # Errors
    /// [`Error::Invalid`] when `n >= len()`.
    pub fn sequence(&self, n: usize) -> Result<&[f32]> {
        self.check_index(n)?;
        let l = self.steps * self.width();
        Ok(&self.values[n * l..(n + 1) * l])
    }

    /// Metadata of sequence `n`.
    ///
    /// # Errors
    /// [`Error::Invalid`] when `n >= len()`.
    pub fn sequence_meta(&self, n: usize) -> Result<&SequenceMeta> {
        self.check_index(n)?;
        Ok(&self.meta.sequences[n])
    }

    /// Values of group `name` for all sequences, row-major `[N, T, width]`.
    ///
    /// # Errors
    /// [`Error::UnknownGroup`] when absent.
    pub fn group(&self, name: &str) -> Result<Vec<f32>> {
        let r = self.layout().range(name)?;
        let d = self.width();
        Ok(self
            .values
            .chunks_exact(d)
            .flat_map(|row| row[r.clone()].iter().copied())
            .collect())
    }

    fn check_group_values(&self, name: &str, width: usize, values: &[f32]) -> Result<()> {
        let rows = self.len() * self.steps;
        if values.len() != rows * width {
            return Err(Error::shape(
                format!("values for group '{name}'"),
                format!(
                    "[{}, {}, {width}] = {} values",
                    self.len(),
                    self.steps,
                    rows * width
                ),
                format!("{} values", values.len()),
            ));
        }
        for (r, row) in values.chunks_exact(width).enumerate() {
            if let Some(k) = row.iter().position(|v| !v.is_finite()) {
                return Err(Error::NonFinite {
                    sequence: Some(r / self.steps),
                    step: r % self.steps,
                    channel: k,
                    label: format!("{name}/{k}"),
                    value: row[k],
                });
            }
        }
        Ok(())
    }

    /// Overwrites group `name` with `values` (`[N, T, width]`), e.g. image
    /// features computed after assembly.
    ///
    /// # Errors
    /// [`Error::UnknownGroup`], [`Error::Shape`] or [`Error::NonFinite`].
    pub fn set_group(&mut self, name: &str, values: &[f32]) -> Result<()> {
        let r = self.layout().range(name)?;
        self.check_group_values(name, r.len(), values)?;
        let d = self.width();
        for (row, src) in self
            .values
            .chunks_exact_mut(d)
            .zip(values.chunks_exact(r.len()))
        {
            row[r.clone()].copy_from_slice(src);
        }
        Ok(())
    }

    /// Inserts a new group before group position `at`, with values
    /// `[N, T, group.width]`; e.g. add the CAE's `image` features to a
    /// dataset assembled from joints, grippers and instructions.
    ///
    /// # Errors
    /// As [`ChannelLayout::with_group_at`]; [`Error::Shape`] or
    /// [`Error::NonFinite`] for the values.
    pub fn insert_group(&mut self, at: usize, group: ChannelGroup, values: &[f32]) -> Result<()> {
        let name = group.name.clone();
        let layout = self.layout().with_group_at(at, group)?;
        let w = layout.range(&name)?.len();
        self.check_group_values(&name, w, values)?;
        let old_d = self.width();
        let new_d = layout.width();
        let start = layout.range(&name)?.start;
        let mut out = Vec::with_capacity(self.len() * self.steps * new_d);
        for (row, src) in self.values.chunks_exact(old_d).zip(values.chunks_exact(w)) {
            out.extend_from_slice(&row[..start]);
            out.extend_from_slice(src);
            out.extend_from_slice(&row[start..]);
        }
        self.values = out;
        self.meta.layout = layout;
        Ok(())
    }

    /// A dataset of the chosen sequences, in the order given.
    ///
    /// # Errors
    /// [`Error::Invalid`] for an empty list or an index out of range.
    pub fn subset(&self, indices: &[usize]) -> Result<Dataset> {
        let l = self.steps * self.width();
        let mut values = Vec::with_capacity(indices.len() * l);
        let mut pixels = Vec::new();
        let mut sequences = Vec::with_capacity(indices.len());
        for &n in indices {
            values.extend_from_slice(self.sequence(n)?);
            sequences.push(self.meta.sequences[n].clone());
            if let Some(f) = &self.images {
                let fl = f.frame_len() * self.steps;
                pixels.extend_from_slice(&f.data()[n * fl..(n + 1) * fl]);
            }
        }
        let images = match &self.images {
            Some(f) => Some(Frames::new(
                indices.len() * self.steps,
                f.height(),
                f.width(),
                pixels,
            )?),
            None => None,
        };
        let meta = DatasetMeta {
            layout: self.meta.layout.clone(),
            sequences,
            attributes: self.meta.attributes.clone(),
        };
        Dataset::new(meta, values, images)
    }

    /// The indices of the sequences with the given role.
    pub fn indices_with_role(&self, role: Role) -> Vec<usize> {
        (0..self.len())
            .filter(|&i| self.meta.sequences[i].role == Some(role))
            .collect()
    }

    /// Fits a [`Normaliser`] to all values; errors name sequence and step.
    ///
    /// # Errors
    /// As [`Normaliser::fit_sequences`].
    pub fn fit_normaliser(&self, config: &NormaliserConfig) -> Result<Normaliser> {
        Normaliser::fit_sequences(&self.values, Some(self.steps), self.layout(), config)
    }

    /// The values normalised by `normaliser`, `[N, T, D]`.
    ///
    /// # Errors
    /// [`Error::ChannelCount`] when the normaliser's layout differs in
    /// width from the dataset's.
    pub fn normalised(&self, normaliser: &Normaliser) -> Result<Vec<f32>> {
        if normaliser.width() != self.width() {
            return Err(Error::ChannelCount {
                context: "normaliser for this dataset".into(),
                expected: self.width(),
                got: normaliser.width(),
            });
        }
        normaliser.normalise(&self.values)
    }

    fn metadata_map(&self) -> HashMap<String, String> {
        let mut m = HashMap::new();
        m.insert("format".into(), DATASET_FORMAT.into());
        m.insert("version".into(), DATASET_VERSION.into());
        m.insert(
            "meta".into(),
            serde_json::to_string(&self.meta).expect("dataset metadata always serialises"),
        );
        m
    }

    fn with_tensors<R>(&self, f: impl FnOnce(Vec<(&str, TensorView<'_>)>) -> R) -> R {
        let bytes = f32_to_le(&self.values);
        let mut t = vec![(
            "values",
            TensorView::new(
                Dtype::F32,
                vec![self.len(), self.steps, self.width()],
                &bytes,
            )
            .expect("sizes checked"),
        )];
        if let Some(img) = &self.images {
            t.push((
                "images",
                TensorView::new(
                    Dtype::U8,
                    vec![self.len(), self.steps, img.height(), img.width(), 3],
                    img.data(),
                )
                .expect("sizes checked"),
            ));
        }
        f(t)
    }

    /// The dataset as safetensors bytes: tensor `values` (F32 `[N, T, D]`),
    /// tensor `images` (U8 `[N, T, H, W, 3]`) when present, and metadata
    /// keys `format`, `version` and `meta` (the [`DatasetMeta`] as JSON).
    ///
    /// # Errors
    /// [`Error::Invalid`] if safetensors refuses the data.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let meta = self.metadata_map();
        let mut bytes = self
            .with_tensors(|t| safetensors::serialize(t, Some(meta)))
            .map_err(|e| Error::invalid("dataset", format!("safetensors: {e}")))?;
        canonical_header(&mut std::io::Cursor::new(&mut bytes[..]))
            .map_err(|e| Error::invalid("dataset", format!("safetensors header: {e}")))?;
        Ok(bytes)
    }

    /// Writes the dataset as a safetensors file, atomically, with mode 0644
    /// on unix. The bytes are those of [`Dataset::to_bytes`]: the same
    /// dataset always gives the same file.
    ///
    /// # Errors
    /// [`Error::Io`] when the file cannot be written.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let meta = self.metadata_map();
        write_atomic_via_path(path, |tmp| {
            self.with_tensors(|t| safetensors::serialize_to_file(t, Some(meta), tmp))
                .map_err(|e| match e {
                    safetensors::SafeTensorError::IoError(io) => Error::io(path, io),
                    other => Error::invalid("dataset", format!("safetensors: {other}")),
                })?;
            std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .open(tmp)
                .and_then(|mut f| canonical_header(&mut f))
                .map_err(|e| Error::io(path, e))
        })
    }

    /// Reads a dataset written by [`Dataset::save`].
    ///
    /// # Errors
    /// [`Error::Io`] when it cannot be read; [`Error::Corrupt`], naming the
    /// file, when it is truncated, not a dataset, inconsistent with its
    /// metadata, or holds a NaN or an infinity (with the tensor, sequence,
    /// step and channel).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&bytes, path)
    }

    /// Parses safetensors bytes written by [`Dataset::to_bytes`].
    ///
    /// # Errors
    /// As [`Dataset::load`].
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        Self::parse(bytes, Path::new("<memory>"))
    }

    fn parse(bytes: &[u8], path: &Path) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes).map_err(|e| {
            corrupt(
                path,
                format!(
                    "not a complete safetensors file ({} bytes): {e}",
                    bytes.len()
                ),
            )
        })?;
        let meta = parse_meta(bytes, path)?;
        let n = meta.sequences.len();
        let t = meta.sequences.first().map_or(0, |s| s.schedule.len());
        let values = parse_values(&st, &meta, path)?;
        let images = match st.tensor("images") {
            Ok(img) => {
                let s = img.shape();
                if img.dtype() != Dtype::U8 || s.len() != 5 || s[0] != n || s[1] != t || s[4] != 3 {
                    return Err(corrupt(
                        path,
                        format!(
                            "tensor 'images' is {:?} {s:?}; expected U8 [{n}, {t}, H, W, 3]",
                            img.dtype()
                        ),
                    ));
                }
                Some(
                    Frames::new(n * t, s[2], s[3], img.data().to_vec())
                        .map_err(|e| corrupt(path, e.to_string()))?,
                )
            }
            Err(safetensors::SafeTensorError::TensorNotFound(_)) => None,
            Err(e) => return Err(corrupt(path, format!("tensor 'images': {e}"))),
        };
        Dataset::new(meta, values, images).map_err(|e| corrupt(path, e.to_string()))
    }

    /// Exports EIPL-style arrays into directory `dir` (created if needed):
    /// `joints.npy` float32 `[N, T, D]` of the chosen groups (all when
    /// `groups` is `None`), `images.npy` uint8 `[N, T, H, W, 3]` when the
    /// dataset has images, and `meta.json` describing the exported channels.
    /// Each file is written atomically.
    ///
    /// # Errors
    /// [`Error::UnknownGroup`] for a group the layout lacks; [`Error::Io`].
    pub fn export_eipl(&self, dir: impl AsRef<Path>, groups: Option<&[&str]>) -> Result<EiplFiles> {
        let dir = dir.as_ref();
        let (layout, joints) = match groups {
            None => (self.layout().clone(), self.values.clone()),
            Some(g) => {
                let layout = self.layout().select(g)?;
                let ranges = g
                    .iter()
                    .map(|n| self.layout().range(n))
                    .collect::<Result<Vec<_>>>()?;
                let joints = self
                    .values
                    .chunks_exact(self.width())
                    .flat_map(|row| {
                        ranges
                            .iter()
                            .flat_map(move |r| row[r.clone()].iter().copied())
                    })
                    .collect();
                (layout, joints)
            }
        };
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let jp = dir.join("joints.npy");
        NpyArray::from_f32(vec![self.len(), self.steps, layout.width()], joints)?.write(&jp)?;
        let ip = match &self.images {
            Some(img) => {
                let p = dir.join("images.npy");
                NpyArray::from_u8(
                    vec![self.len(), self.steps, img.height(), img.width(), 3],
                    img.data().to_vec(),
                )?
                .write(&p)?;
                Some(p)
            }
            None => None,
        };
        let mp = dir.join("meta.json");
        let meta = DatasetMeta {
            layout,
            sequences: self.meta.sequences.clone(),
            attributes: self.meta.attributes.clone(),
        };
        let text = serde_json::to_string_pretty(&meta).expect("dataset metadata always serialises");
        write_bytes_atomic(&mp, text.as_bytes())?;
        Ok(EiplFiles {
            joints: jp,
            images: ip,
            meta: mp,
        })
    }

    /// Imports EIPL-style arrays from directory `dir`: `joints.npy`
    /// (float32 or float64 `[N, T, D]`), `images.npy` (uint8
    /// `[N, T, H, W, 3]`) if the file exists, and the metadata: `meta` if
    /// given (for a user's own recordings), else `dir/meta.json`.
    ///
    /// # Errors
    /// [`Error::Npy`] for malformed arrays; [`Error::ChannelCount`] when
    /// `D` differs from the layout; [`Error::Shape`] when `N` or `T`
    /// differ from the metadata or the images do not match; [`Error::Io`]
    /// and [`Error::Json`] for unreadable files.
    pub fn import_eipl(dir: impl AsRef<Path>, meta: Option<DatasetMeta>) -> Result<Self> {
        let dir = dir.as_ref();
        let meta = match meta {
            Some(m) => m,
            None => {
                let mp = dir.join("meta.json");
                let text = std::fs::read_to_string(&mp).map_err(|e| Error::io(&mp, e))?;
                serde_json::from_str(&text)
                    .map_err(|e| Error::json(format!("'{}'", mp.display()), e))?
            }
        };
        let jp = dir.join("joints.npy");
        let joints = NpyArray::read(&jp)?;
        let (shape, values) = joints.into_f32().map_err(|_| Error::Npy {
            path: jp.clone(),
            reason: "joints must be float32 or float64".into(),
        })?;
        let n = meta.sequences.len();
        let t = meta.sequences.first().map_or(0, |s| s.schedule.len());
        if shape.len() != 3 {
            return Err(Error::shape(
                format!("'{}'", jp.display()),
                "3 dimensions [N, T, D]",
                format!("{shape:?}"),
            ));
        }
        if shape[2] != meta.layout.width() {
            return Err(Error::ChannelCount {
                context: format!(
                    "'{}' against layout {:?}",
                    jp.display(),
                    meta.layout.group_names()
                ),
                expected: meta.layout.width(),
                got: shape[2],
            });
        }
        if shape[0] != n || shape[1] != t {
            return Err(Error::shape(
                format!("'{}' against its metadata", jp.display()),
                format!("[{n}, {t}, D] ({n} sequences of {t} steps)"),
                format!("{shape:?}"),
            ));
        }
        let ip = dir.join("images.npy");
        let images = if ip.exists() {
            let (s, px) = NpyArray::read(&ip)?.into_u8().map_err(|_| Error::Npy {
                path: ip.clone(),
                reason: "images must be uint8".into(),
            })?;
            if s.len() != 5 || s[0] != n || s[1] != t || s[4] != 3 {
                return Err(Error::shape(
                    format!("'{}'", ip.display()),
                    format!("[{n}, {t}, H, W, 3]"),
                    format!("{s:?}"),
                ));
            }
            Some(Frames::new(n * t, s[2], s[3], px)?)
        } else {
            None
        };
        Dataset::new(meta, values, images)
    }
}
