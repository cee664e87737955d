//! Borrowed views of `u8` image stacks and their conversion to tensors.

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::augment::Augment;
use crate::error::{Error, Result};

/// A borrowed stack of `u8` frames, `[n, height, width, channels]`
/// (row-major, channels last), as cameras and the `sequencer` crate's
/// `Dataset::images()` store them. Nothing is copied.
#[derive(Clone, Copy, Debug)]
pub struct Frames<'a> {
    data: &'a [u8],
    len: usize,
    height: usize,
    width: usize,
    channels: usize,
}

impl<'a> Frames<'a> {
    /// A view of `data`, which must hold a whole number of
    /// `height x width x channels` frames.
    pub fn new(data: &'a [u8], height: usize, width: usize, channels: usize) -> Result<Self> {
        let frame = height * width * channels;
        if frame == 0 || !data.len().is_multiple_of(frame) {
            return Err(Error::FrameBuffer {
                len: data.len(),
                height,
                width,
                channels,
            });
        }
        Ok(Frames {
            data,
            len: data.len() / frame,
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
    /// The whole buffer.
    pub fn data(&self) -> &'a [u8] {
        self.data
    }
    /// Frame `i`, `[height, width, channels]`.
    pub fn frame(&self, i: usize) -> Option<&'a [u8]> {
        let n = self.frame_len();
        self.data.get(i * n..(i + 1) * n)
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
        Ok(Frames {
            data: &self.data[start * n..end * n],
            len: end - start,
            ..*self
        })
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
                    let src = &self.data[i * c * hw..(i + 1) * c * hw];
                    to_chw(src, c, hw, o);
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
                    let src = &self.data[i * fl..(i + 1) * fl];
                    to_chw(src, c, h * w, cl);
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
