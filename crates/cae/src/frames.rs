//! Borrowed views of `u8` image stacks and their conversion to tensors.

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::augment::Augment;
use crate::error::{Error, Result};

/// A borrowed stack of `u8` frames, `[n, height, width, channels]`
/// (row-major, channels last), as cameras and the `sequencer` crate's
/// `Dataset::images()` store them: one buffer ([`Frames::new`]) or several
/// in a row ([`Frames::from_parts`], numbered across them in order, so that
/// frames of separate datasets train together without being copied into
/// one buffer). Nothing is copied.
#[derive(Clone, Copy, Debug)]
pub struct Frames<'a> {
    parts: Parts<'a>,
    len: usize,
    height: usize,
    width: usize,
    channels: usize,
}

/// Where the frames lie: one buffer, or frames `skip..skip + len` of
/// several buffers in a row.
#[derive(Clone, Copy, Debug)]
enum Parts<'a> {
    One(&'a [u8]),
    Many { parts: &'a [&'a [u8]], skip: usize },
}

impl<'a> Frames<'a> {
    /// A view of `data`, which must hold a whole number of
    /// `height x width x channels` frames.
    pub fn new(data: &'a [u8], height: usize, width: usize, channels: usize) -> Result<Self> {
        Self::from_parts_inner(Parts::One(data), &[data], height, width, channels)
    }

    /// A view of the buffers `parts` one after another: frame `i` of the
    /// view is frame `i` of the first part, then of the second, and so on.
    /// Each part must hold a whole number of `height x width x channels`
    /// frames.
    ///
    /// ```
    /// use cae::Frames;
    /// let (a, b) = (vec![1u8; 2 * 12], vec![2u8; 3 * 12]);
    /// let parts = [a.as_slice(), b.as_slice()];
    /// let frames = Frames::from_parts(&parts, 2, 2, 3)?;
    /// assert_eq!(frames.len(), 5);
    /// assert_eq!(frames.frame(2), Some(&b[..12]));
    /// # Ok::<(), cae::Error>(())
    /// ```
    pub fn from_parts(
        parts: &'a [&'a [u8]],
        height: usize,
        width: usize,
        channels: usize,
    ) -> Result<Self> {
        Self::from_parts_inner(
            Parts::Many { parts, skip: 0 },
            parts,
            height,
            width,
            channels,
        )
    }

    fn from_parts_inner(
        where_: Parts<'a>,
        parts: &[&[u8]],
        height: usize,
        width: usize,
        channels: usize,
    ) -> Result<Self> {
        let frame = height * width * channels;
        let mut len = 0;
        for data in parts {
            if frame == 0 || !data.len().is_multiple_of(frame) {
                return Err(Error::FrameBuffer {
                    len: data.len(),
                    height,
                    width,
                    channels,
                });
            }
            len += data.len() / frame;
        }
        Ok(Frames {
            parts: where_,
            len,
            height,
            width,
            channels,
        })
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.len
    }
    /// True when there are no frames.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Frame height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Frame width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Channels per pixel.
    pub fn channels(&self) -> usize {
        self.channels
    }
    /// Bytes per frame.
    pub fn frame_len(&self) -> usize {
        self.height * self.width * self.channels
    }
    /// The whole buffer, when the frames lie in one ([`Frames::new`], or
    /// a [`Frames::range`] within one part); `None` otherwise
    /// ([`Frames::runs`] gives every part).
    pub fn data(&self) -> Option<&'a [u8]> {
        match self.parts {
            Parts::One(d) => Some(d),
            Parts::Many { .. } => match self.runs()[..] {
                [] => Some(&[]),
                [one] => Some(one),
                _ => None,
            },
        }
    }
    /// Frame `i`, `[height, width, channels]`.
    pub fn frame(&self, i: usize) -> Option<&'a [u8]> {
        if i >= self.len {
            return None;
        }
        let n = self.frame_len();
        match self.parts {
            Parts::One(d) => d.get(i * n..(i + 1) * n),
            Parts::Many { parts, skip } => {
                let mut i = i + skip;
                for p in parts {
                    let k = p.len() / n;
                    if i < k {
                        return p.get(i * n..(i + 1) * n);
                    }
                    i -= k;
                }
                None
            }
        }
    }
    /// The frames as runs of whole frames, each run within one buffer, in
    /// order (one run for a single buffer; none when empty).
    pub fn runs(&self) -> Vec<&'a [u8]> {
        let n = self.frame_len();
        match self.parts {
            Parts::One(d) => vec![d].into_iter().filter(|d| !d.is_empty()).collect(),
            Parts::Many { parts, skip } => {
                let (mut skip, mut left) = (skip, self.len);
                let mut runs = Vec::new();
                for p in parts {
                    let k = p.len() / n;
                    if skip >= k {
                        skip -= k;
                        continue;
                    }
                    let take = (k - skip).min(left);
                    if take > 0 {
                        runs.push(&p[skip * n..(skip + take) * n]);
                    }
                    skip = 0;
                    left -= take;
                }
                runs
            }
        }
    }
    /// Frames `start..end` as a view.
    pub fn range(&self, start: usize, end: usize) -> Result<Frames<'a>> {
        if start > end || end > self.len {
            return Err(Error::FrameIndex {
                index: end.max(start),
                len: self.len,
            });
        }
        let n = self.frame_len();
        let parts = match self.parts {
            Parts::One(d) => Parts::One(&d[start * n..end * n]),
            Parts::Many { parts, skip } => Parts::Many {
                parts,
                skip: skip + start,
            },
        };
        Ok(Frames {
            parts,
            len: end - start,
            ..*self
        })
    }

    /// The mean squared error per value (pixels in `[0, 1]`) of the frames
    /// at `indices` (all frames when `None`) about their own mean frame: the
    /// reconstruction loss of a model that has learned the mean frame and
    /// nothing else, and so the yardstick of
    /// [`crate::Cae::reconstruction_mse`] on the same frames. A trained
    /// CAE's loss as a fraction of it is the share of the frames' variance
    /// the CAE leaves unexplained.
    ///
    /// ```
    /// use cae::Frames;
    /// // Two 1x1 grey frames, 0 and 255: each lies 0.5 from their mean.
    /// let data = [0u8, 0, 0, 255, 255, 255];
    /// let frames = Frames::new(&data, 1, 1, 3)?;
    /// assert!((frames.mean_frame_mse(None)? - 0.25).abs() < 1e-12);
    /// # Ok::<(), cae::Error>(())
    /// ```
    ///
    /// # Errors
    /// [`Error::FrameIndex`] for an index out of range, [`Error::Empty`]
    /// when there is no frame to measure.
    pub fn mean_frame_mse(&self, indices: Option<&[usize]>) -> Result<f64> {
        let all: Vec<usize>;
        let idx = match indices {
            Some(i) => i,
            None => {
                all = (0..self.len).collect();
                &all
            }
        };
        self.check(idx)?;
        if idx.is_empty() || self.frame_len() == 0 {
            return Err(Error::Empty("no frames to measure".into()));
        }
        // Per value: the sum and the sum of squares over the frames, in
        // integer units (exact), then var = E[x^2] - E[x]^2 in f64.
        let n = self.frame_len();
        let (mut sum, mut sq) = (vec![0u64; n], vec![0u64; n]);
        for &i in idx {
            for ((s, q), &v) in sum.iter_mut().zip(sq.iter_mut()).zip(self.at(i)) {
                let v = u64::from(v);
                *s += v;
                *q += v * v;
            }
        }
        let k = idx.len() as f64;
        let total: f64 = sum
            .iter()
            .zip(&sq)
            .map(|(&s, &q)| {
                let mean = s as f64 / k;
                (q as f64 / k - mean * mean).max(0.0)
            })
            .sum();
        Ok(total / n as f64 / (255.0 * 255.0))
    }

    /// Frame `i`, known to be in range.
    fn at(&self, i: usize) -> &'a [u8] {
        self.frame(i).unwrap_or(&[])
    }

    fn check(&self, indices: &[usize]) -> Result<()> {
        match indices.iter().find(|&&i| i >= self.len) {
            Some(&index) => Err(Error::FrameIndex {
                index,
                len: self.len,
            }),
            None => Ok(()),
        }
    }

    /// The frames at `indices` as an `f32` tensor `[k, channels, height,
    /// width]` with values in `[0, 1]` (pixel / 255).
    pub fn to_tensor(&self, indices: &[usize]) -> Result<Tensor> {
        self.check(indices)?;
        let (c, hw) = (self.channels, self.height * self.width);
        let mut out = vec![0f32; indices.len() * c * hw];
        if !out.is_empty() {
            out.par_chunks_mut(c * hw)
                .zip(indices.par_iter())
                .for_each(|(o, &i)| {
                    to_chw(self.at(i), c, hw, o);
                });
        }
        Ok(Tensor::from_vec(
            out,
            (indices.len(), c, self.height, self.width),
            &Device::Cpu,
        )?)
    }

    /// The frames at `indices` twice: augmented by `augment` (the network
    /// input) and clean (the reconstruction target), both `[k, c, h, w]` in
    /// `[0, 1]`. Frame `indices[j]` is augmented with its own RNG seeded
    /// from `seeds[j]`, so a batch is reproducible regardless of threads.
    pub fn to_augmented_tensors(
        &self,
        indices: &[usize],
        seeds: &[u64],
        augment: &Augment,
    ) -> Result<(Tensor, Tensor)> {
        self.check(indices)?;
        if seeds.len() != indices.len() {
            return Err(Error::Config(format!(
                "{} seeds for {} frames",
                seeds.len(),
                indices.len()
            )));
        }
        augment.validate()?;
        let (c, h, w) = (self.channels, self.height, self.width);
        let fl = c * h * w;
        let mut clean = vec![0f32; indices.len() * fl];
        let mut noisy = vec![0f32; indices.len() * fl];
        if !clean.is_empty() {
            clean
                .par_chunks_mut(fl)
                .zip(noisy.par_chunks_mut(fl))
                .zip(indices.par_iter().zip(seeds.par_iter()))
                .try_for_each(|((cl, no), (&i, &seed))| {
                    to_chw(self.at(i), c, h * w, cl);
                    augment.apply(cl, c, h, w, seed, no)
                })?;
        }
        let shape = (indices.len(), c, h, w);
        Ok((
            Tensor::from_vec(noisy, shape, &Device::Cpu)?,
            Tensor::from_vec(clean, shape, &Device::Cpu)?,
        ))
    }
}

/// `[hw, c]` bytes to `[c, hw]` floats in `[0, 1]`.
fn to_chw(src: &[u8], c: usize, hw: usize, out: &mut [f32]) {
    const INV: f32 = 1.0 / 255.0;
    for (p, px) in src.chunks_exact(c).enumerate().take(hw) {
        for (ch, &v) in px.iter().enumerate() {
            out[ch * hw + p] = v as f32 * INV;
        }
    }
}

/// Converts `[k, c, h, w]` values in `[0, 1]` (clamped) back to `[k, h, w,
/// c]` bytes, the layout of [`Frames`].
pub fn to_bytes(t: &Tensor) -> Result<Vec<u8>> {
    let (k, c, h, w) = t
        .dims4()
        .map_err(|_| Error::BadInput(format!("expected [k, c, h, w], got {:?}", t.dims())))?;
    let v = t
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let hw = h * w;
    let mut out = vec![0u8; k * hw * c];
    for n in 0..k {
        for ch in 0..c {
            for p in 0..hw {
                let x = v[(n * c + ch) * hw + p];
                out[(n * hw + p) * c + ch] = (x.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    }
    Ok(out)
}
