//! Training-time augmentation: small translations, colour jitter
//! (brightness, contrast, saturation, hue) and Gaussian pixel noise.
//! Never flips: left and right carry meaning in the folding task.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Augmentation parameters. Each frame draws its own parameters:
/// a shift `(dx, dy)` uniform in `-max_shift..=max_shift` pixels (edges
/// replicated), brightness, contrast and saturation factors uniform in
/// `[1 - b, 1 + b]` etc., a hue rotation uniform in `[-hue, hue]` turns, then
/// noise `N(0, noise_std^2)` per value, clamped to `[0, 1]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Augment {
    /// Standard deviation of the additive pixel noise (pixels in `[0, 1]`).
    pub noise_std: f32,
    /// Brightness jitter: the image is scaled by a factor in `[1 - b, 1 + b]`.
    pub brightness: f32,
    /// Contrast jitter: blend towards the mean grey by a factor in `[1 - c, 1 + c]`.
    pub contrast: f32,
    /// Saturation jitter: blend towards the pixel's grey by a factor in `[1 - s, 1 + s]` (3-channel images).
    pub saturation: f32,
    /// Hue jitter: rotation of the chroma (YIQ) plane by up to this many turns, at most 0.5 (3-channel images).
    pub hue: f32,
    /// Largest translation in pixels, along each axis.
    pub max_shift: usize,
}

impl Default for Augment {
    /// Moderate jitter for 112 x 112 camera frames: noise 0.02, brightness,
    /// contrast and saturation 0.2, hue 0.02 turns (about 7 degrees), shifts
    /// up to 4 pixels.
    fn default() -> Self {
        Augment {
            noise_std: 0.02,
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            hue: 0.02,
            max_shift: 4,
        }
    }
}

/// Rec. 601 luma weights.
const LUMA: [f32; 3] = [0.299, 0.587, 0.114];

type M3 = [[f32; 3]; 3];

fn mul(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// The colour matrix that rotates hue by `theta` radians in YIQ space.
fn hue_matrix(theta: f32) -> M3 {
    const RGB2YIQ: M3 = [
        [0.299, 0.587, 0.114],
        [0.596, -0.274, -0.322],
        [0.211, -0.523, 0.312],
    ];
    const YIQ2RGB: M3 = [
        [1.0, 0.956, 0.621],
        [1.0, -0.272, -0.647],
        [1.0, -1.106, 1.703],
    ];
    let (s, c) = theta.sin_cos();
    let rot: M3 = [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]];
    mul(&YIQ2RGB, &mul(&rot, &RGB2YIQ))
}

impl Augment {
    /// No augmentation at all (the input equals the target).
    pub fn none() -> Self {
        Augment {
            noise_std: 0.0,
            brightness: 0.0,
            contrast: 0.0,
            saturation: 0.0,
            hue: 0.0,
            max_shift: 0,
        }
    }

    /// True when this configuration changes nothing.
    pub fn is_identity(&self) -> bool {
        *self == Augment::none()
    }

    /// Checks that every parameter is finite and in range.
    pub fn validate(&self) -> Result<()> {
        let ok = |v: f32, hi: f32| v.is_finite() && (0.0..=hi).contains(&v);
        if !ok(self.noise_std, 1.0)
            || !ok(self.brightness, 1.0)
            || !ok(self.contrast, 1.0)
            || !ok(self.saturation, 1.0)
            || !ok(self.hue, 0.5)
        {
            return Err(Error::Config(format!(
                "augmentation parameters out of range (noise, brightness, contrast, saturation in [0, 1], hue in [0, 0.5]): {self:?}"
            )));
        }
        Ok(())
    }

    /// Augments one clean `[c, h, w]` image with values in `[0, 1]` into
    /// `out` (same shape), with an RNG seeded from `seed`.
    /// Both slices must hold at least `c * h * w` values.
    pub fn apply(
        &self,
        clean: &[f32],
        c: usize,
        h: usize,
        w: usize,
        seed: u64,
        out: &mut [f32],
    ) -> Result<()> {
        let hw = h * w;
        let n = c * hw;
        if clean.len() < n || out.len() < n {
            return Err(Error::BadInput(format!(
                "augmenting a {c}x{h}x{w} image needs {n} values, got {} in and {} out",
                clean.len(),
                out.len()
            )));
        }
        if self.is_identity() {
            out[..n].copy_from_slice(&clean[..n]);
            return Ok(());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let draw = self.draw(h, w, &mut rng);
        translate(&clean[..n], &mut out[..n], (c, h, w), draw.shift);
        let colour =
            self.brightness > 0.0 || self.contrast > 0.0 || self.saturation > 0.0 || self.hue > 0.0;
        if colour && c == 3 {
            draw.colour_rgb(&mut out[..n]);
        } else if colour {
            draw.colour_grey(&mut out[..n]);
        }
        self.noise_and_clamp(&mut out[..n], &mut rng);
        Ok(())
    }

    /// Draws one image's shift and colour factors, in this order: the
    /// shift (x, then y), brightness, contrast, saturation, hue.
    fn draw(&self, h: usize, w: usize, rng: &mut ChaCha8Rng) -> Draw {
        let s = self.max_shift.min(h.max(w)) as i64;
        let shift = if s > 0 {
            (rng.random_range(-s..=s), rng.random_range(-s..=s))
        } else {
            (0, 0)
        };
        let mut jitter = |a: f32| {
            if a > 0.0 {
                1.0 + rng.random_range(-a..=a)
            } else {
                1.0
            }
        };
        let brightness = jitter(self.brightness);
        let contrast = jitter(self.contrast);
        let saturation = jitter(self.saturation);
        let theta = if self.hue > 0.0 {
            rng.random_range(-self.hue..=self.hue) * std::f32::consts::TAU
        } else {
            0.0
        };
        Draw {
            shift,
            brightness,
            contrast,
            saturation,
            theta,
        }
    }

    /// Adds the pixel noise (when configured), then clamps to `[0, 1]`.
    fn noise_and_clamp(&self, out: &mut [f32], rng: &mut ChaCha8Rng) {
        if self.noise_std > 0.0 {
            for v in out.iter_mut() {
                let z: f32 = rng.sample(StandardNormal);
                *v = (*v + self.noise_std * z).clamp(0.0, 1.0);
            }
        } else {
            for v in out.iter_mut() {
                *v = v.clamp(0.0, 1.0);
            }
        }
    }
}

/// One image's random draw: the shift in pixels `(dx, dy)`, the
/// brightness, contrast and saturation factors and the hue rotation.
struct Draw {
    shift: (i64, i64),
    brightness: f32,
    contrast: f32,
    saturation: f32,
    theta: f32,
}

impl Draw {
    /// Brightness, contrast, saturation and hue on a `[3, h, w]` image,
    /// composed into one affine map p -> A p + o (contrast blends towards
    /// the mean grey).
    fn colour_rgb(&self, out: &mut [f32]) {
        let hw = out.len() / 3;
        let (bf, cf, sf) = (self.brightness, self.contrast, self.saturation);
        let mut mean = 0f64;
        for p in 0..hw {
            mean += (0..3)
                .map(|ch| (LUMA[ch] * out[ch * hw + p]) as f64)
                .sum::<f64>();
        }
        let mean = (mean / hw.max(1) as f64) as f32;
        let mut sat = [[0f32; 3]; 3];
        for (i, row) in sat.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (1.0 - sf) * LUMA[j] + if i == j { sf } else { 0.0 };
            }
        }
        let mut a = if self.theta != 0.0 {
            mul(&hue_matrix(self.theta), &sat)
        } else {
            sat
        };
        for row in a.iter_mut() {
            for v in row.iter_mut() {
                *v *= cf * bf;
            }
        }
        let o = (1.0 - cf) * bf * mean;
        for p in 0..hw {
            let px = [out[p], out[hw + p], out[2 * hw + p]];
            for (ch, row) in a.iter().enumerate() {
                out[ch * hw + p] = row[0] * px[0] + row[1] * px[1] + row[2] * px[2] + o;
            }
        }
    }

    /// Brightness and contrast on an image that is not RGB.
    fn colour_grey(&self, out: &mut [f32]) {
        let (bf, cf) = (self.brightness, self.contrast);
        let mean = out.iter().map(|&v| v as f64).sum::<f64>() / out.len().max(1) as f64;
        let o = (1.0 - cf) * bf * mean as f32;
        for v in out.iter_mut() {
            *v = cf * bf * *v + o;
        }
    }
}

/// Translates each channel of a `[c, h, w]` image by `(dx, dy)` pixels,
/// replicating the edges.
fn translate(
    clean: &[f32],
    out: &mut [f32],
    (c, h, w): (usize, usize, usize),
    (dx, dy): (i64, i64),
) {
    let hw = h * w;
    for ch in 0..c {
        let src = &clean[ch * hw..(ch + 1) * hw];
        let dst = &mut out[ch * hw..(ch + 1) * hw];
        for y in 0..h {
            let sy = (y as i64 - dy).clamp(0, h as i64 - 1) as usize;
            for x in 0..w {
                let sx = (x as i64 - dx).clamp(0, w as i64 - 1) as usize;
                dst[y * w + x] = src[sy * w + sx];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hue_rotation_keeps_grey_and_composes() {
        let h = hue_matrix(0.3);
        for row in &h {
            assert!(
                (row.iter().sum::<f32>() - 1.0).abs() < 1e-2,
                "grey stays grey"
            );
        }
        let a = mul(&hue_matrix(0.2), &hue_matrix(0.1));
        let b = hue_matrix(0.3);
        for i in 0..3 {
            for j in 0..3 {
                assert!((a[i][j] - b[i][j]).abs() < 2e-2);
            }
        }
        let id = hue_matrix(0.0);
        for (i, row) in id.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                assert!((v - if i == j { 1.0 } else { 0.0 }).abs() < 2e-3);
            }
        }
    }

    #[test]
    fn identity_copies_and_shift_moves_pixels() {
        let (c, h, w) = (3, 6, 7);
        let clean: Vec<f32> = (0..c * h * w).map(|i| (i % 11) as f32 / 11.0).collect();
        let mut out = vec![0.0; clean.len()];
        Augment::none().apply(&clean, c, h, w, 1, &mut out).unwrap();
        assert_eq!(out, clean);
        let shift = Augment {
            max_shift: 2,
            ..Augment::none()
        };
        let mut moved = false;
        for seed in 0..10 {
            shift.apply(&clean, c, h, w, seed, &mut out).unwrap();
            // Every output value is some input value of the same channel.
            for ch in 0..c {
                for v in &out[ch * h * w..(ch + 1) * h * w] {
                    assert!(clean[ch * h * w..(ch + 1) * h * w].contains(v));
                }
            }
            moved |= out != clean;
        }
        assert!(moved);
    }

    #[test]
    fn jitter_is_seeded_and_bounded() {
        let (c, h, w) = (3, 8, 8);
        let clean: Vec<f32> = (0..c * h * w)
            .map(|i| ((i * 7) % 13) as f32 / 13.0)
            .collect();
        let aug = Augment {
            noise_std: 0.5,
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
            hue: 0.5,
            max_shift: 3,
        };
        let mut a = vec![0.0; clean.len()];
        let mut b = vec![0.0; clean.len()];
        aug.apply(&clean, c, h, w, 42, &mut a).unwrap();
        aug.apply(&clean, c, h, w, 42, &mut b).unwrap();
        assert_eq!(a, b);
        aug.apply(&clean, c, h, w, 43, &mut b).unwrap();
        assert_ne!(a, b);
        assert!(a.iter().all(|v| (0.0..=1.0).contains(v)));
        assert!(Augment {
            hue: 0.7,
            ..aug.clone()
        }
        .validate()
        .is_err());
        assert!(Augment {
            noise_std: f32::NAN,
            ..aug
        }
        .validate()
        .is_err());
    }
}
