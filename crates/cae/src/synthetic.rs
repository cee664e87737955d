//! Synthetic frames with distinct visual states, for tests, benchmarks and
//! demos until the `foldsim` simulator renders the real task.
//!
//! A flat, shirt-like shape (body, two sleeves, a collar) lies on a table
//! and is folded step by step: sleeve A (the image's right sleeve) over the
//! body, sleeve B (left) over the body, the bottom half up (C), then the
//! right half over the left (D). The back of the cloth shows a contrasting
//! lining colour. The six labelled stages follow the paper's fold stages: flat,
//! after A, after B, after A+B, after C, after D (or E). Every frame gets a
//! random offset, lighting change and pixel noise. This is a test pattern,
//! not a simulation: it only guarantees visually distinct, smoothly
//! connected states.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::error::{Error, Result};

/// Names of the six fold stages, indexed by stage label.
pub const STAGES: [&str; 6] = [
    "flat",
    "after A",
    "after B",
    "after A+B",
    "after C",
    "after D/E",
];

/// How far each fold has progressed, each in `[0, 1]`.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Folds {
    /// Sleeve A (image right) folded over the body.
    pub a: f32,
    /// Sleeve B (image left) folded over the body.
    pub b: f32,
    /// Bottom half folded up.
    pub c: f32,
    /// Right half folded over the left.
    pub d: f32,
}

impl Folds {
    /// The completed folds of a stage label (`0..6`, see [`STAGES`]).
    pub fn of_stage(stage: usize) -> Option<Folds> {
        let f = |a, b, c, d| Folds { a, b, c, d };
        Some(match stage {
            0 => f(0.0, 0.0, 0.0, 0.0),
            1 => f(1.0, 0.0, 0.0, 0.0),
            2 => f(0.0, 1.0, 0.0, 0.0),
            3 => f(1.0, 1.0, 0.0, 0.0),
            4 => f(1.0, 1.0, 1.0, 0.0),
            5 => f(1.0, 1.0, 1.0, 1.0),
            _ => return None,
        })
    }
}

/// The scene renderer.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// Largest random offset of the shirt, as a fraction of the image size.
    pub jitter: f32,
    /// Largest random lighting change (a factor in `[1 - l, 1 + l]`).
    pub light: f32,
    /// Standard deviation of the pixel noise (in 0..255 units).
    pub noise: f32,
}

impl Scene {
    /// A scene of `height x width` pixels with mild jitter.
    pub fn new(height: usize, width: usize) -> Self {
        Scene {
            height,
            width,
            jitter: 0.03,
            light: 0.08,
            noise: 3.0,
        }
    }

    /// Renders one `[height, width, 3]` frame.
    pub fn render(&self, folds: Folds, seed: u64) -> Vec<u8> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let j = self.jitter.max(0.0);
        let (ox, oy) = if j > 0.0 {
            (rng.random_range(-j..=j), rng.random_range(-j..=j))
        } else {
            (0.0, 0.0)
        };
        let l = self.light.clamp(0.0, 0.9);
        let light = if l > 0.0 {
            1.0 + rng.random_range(-l..=l)
        } else {
            1.0
        };
        let rects = layout(folds);
        let (h, w) = (self.height, self.width);
        let mut out = vec![0u8; h * w * 3];
        for y in 0..h {
            let v = (y as f32 + 0.5) / h as f32 - oy;
            for x in 0..w {
                let u = (x as f32 + 0.5) / w as f32 - ox;
                // Table: a soft vertical gradient.
                let mut col = [150.0 - 30.0 * v, 135.0 - 20.0 * v, 110.0];
                for r in &rects {
                    if u >= r.x0 && u < r.x1 && v >= r.y0 && v < r.y1 {
                        col = r.colour;
                    }
                }
                for (c, val) in col.iter().enumerate() {
                    let z: f32 = if self.noise > 0.0 {
                        rng.sample(StandardNormal)
                    } else {
                        0.0
                    };
                    out[(y * w + x) * 3 + c] =
                        (val * light + self.noise * z).clamp(0.0, 255.0) as u8;
                }
            }
        }
        out
    }

    /// `per_stage` frames of each of the six stages, with labels:
    /// `([n, h, w, 3] bytes, labels)`, stages interleaved.
    pub fn stage_frames(&self, per_stage: usize, seed: u64) -> (Vec<u8>, Vec<usize>) {
        let mut data = Vec::with_capacity(per_stage * STAGES.len() * self.height * self.width * 3);
        let mut labels = Vec::new();
        for i in 0..per_stage {
            for (s, _) in STAGES.iter().enumerate() {
                let folds = Folds::of_stage(s).unwrap_or_default();
                data.extend(
                    self.render(
                        folds,
                        seed.wrapping_mul(1_000_003)
                            .wrapping_add((i * 6 + s) as u64),
                    ),
                );
                labels.push(s);
            }
        }
        (data, labels)
    }

    /// A demonstration of `steps` frames: flat, then fold A (or B first
    /// when `b_first`), the other sleeve, C and D, each fold taking a tenth
    /// of the demonstration and the rest holding still.
    pub fn demonstration(&self, steps: usize, b_first: bool, seed: u64) -> Result<Demonstration> {
        if steps < 10 {
            return Err(Error::Config(format!(
                "a demonstration needs at least 10 steps, got {steps}"
            )));
        }
        let mut frames = Vec::with_capacity(steps * self.height * self.width * 3);
        let mut stages = Vec::with_capacity(steps);
        let mut settled = Vec::with_capacity(steps);
        // Four folds, each over [start, start + 0.1) of the normalised time.
        let starts = [0.1f32, 0.3, 0.5, 0.7];
        for t in 0..steps {
            let s = t as f32 / (steps - 1) as f32;
            let p: Vec<f32> = starts
                .iter()
                .map(|&a| ((s - a) / 0.1).clamp(0.0, 1.0))
                .collect();
            let (a, b) = if b_first { (p[1], p[0]) } else { (p[0], p[1]) };
            let folds = Folds {
                a,
                b,
                c: p[2],
                d: p[3],
            };
            let stage = match (a >= 0.5, b >= 0.5, p[2] >= 0.5, p[3] >= 0.5) {
                (_, _, _, true) => 5,
                (_, _, true, _) => 4,
                (true, true, _, _) => 3,
                (false, true, _, _) => 2,
                (true, false, _, _) => 1,
                _ => 0,
            };
            frames.extend(self.render(folds, seed.wrapping_mul(7919).wrapping_add(t as u64)));
            stages.push(stage);
            settled.push(p.iter().all(|&v| v == 0.0 || v == 1.0));
        }
        Ok(Demonstration {
            frames,
            stages,
            settled,
        })
    }
}

/// A synthetic demonstration from [`Scene::demonstration`].
#[derive(Clone, Debug, PartialEq)]
pub struct Demonstration {
    /// `[steps, height, width, 3]` bytes.
    pub frames: Vec<u8>,
    /// The stage label of every frame (see [`STAGES`]; a fold counts as done
    /// from half way).
    pub stages: Vec<usize>,
    /// True for frames where no fold is in progress.
    pub settled: Vec<bool>,
}

#[derive(Clone, Copy, Debug)]
struct Rect {
    x0: f32,
    x1: f32,
    y0: f32,
    y1: f32,
    colour: [f32; 3],
}

const FRONT: [f32; 3] = [40.0, 95.0, 205.0];
const BACK: [f32; 3] = [160.0, 70.0, 35.0];
const COLLAR: [f32; 3] = [230.0, 230.0, 235.0];

/// A flap hinged at `hinge` reaching `reach` (signed) when flat; folding
/// by `f` turns it over: returns `(lo, hi, front_up)`.
fn flap(hinge: f32, reach: f32, f: f32) -> (f32, f32, bool) {
    let e = hinge + reach * (std::f32::consts::PI * f.clamp(0.0, 1.0)).cos();
    (hinge.min(e), hinge.max(e), f < 0.5)
}

/// The rectangles to paint, back to front, in normalised coordinates.
fn layout(f: Folds) -> Vec<Rect> {
    let (bx0, bx1, by0, by1) = (0.32f32, 0.68f32, 0.25f32, 0.80f32);
    let mid_x = 0.5f32;
    let hinge_y = 0.52f32;
    let mut rects = Vec::new();
    // Clip everything right of the D hinge while D turns it over.
    let (dlo, dhi, d_front) = flap(mid_x, bx1 - mid_x, f.d);
    let right_limit = if d_front { dhi } else { mid_x };
    let mut push = |x0: f32, x1: f32, y0: f32, y1: f32, colour| {
        let x1 = x1.min(right_limit.max(x0));
        if x1 > x0 && y1 > y0 {
            rects.push(Rect {
                x0,
                x1,
                y0,
                y1,
                colour,
            });
        }
    };
    // Body: the top half always, the bottom half as flap C.
    let (clo, chi, c_front) = flap(hinge_y, by1 - hinge_y, f.c);
    push(bx0, bx1, by0, hinge_y, FRONT);
    if c_front {
        push(bx0, bx1, clo, chi, FRONT);
    }
    push(0.45, 0.55, by0, by0 + 0.04, COLLAR);
    // Sleeves.
    let (sy0, sy1) = (by0, by0 + 0.2);
    let (alo, ahi, a_front) = flap(bx1, 0.28, f.a);
    let (blo, bhi, b_front) = flap(bx0, -0.28, f.b);
    push(alo, ahi, sy0, sy1, if a_front { FRONT } else { BACK });
    push(blo, bhi, sy0, sy1, if b_front { FRONT } else { BACK });
    if !c_front {
        push(bx0, bx1, clo, chi, BACK);
    }
    if !d_front {
        let y1 = if c_front { chi.max(hinge_y) } else { hinge_y };
        rects.push(Rect {
            x0: dlo,
            x1: dhi,
            y0: by0,
            y1,
            colour: BACK,
        });
    }
    rects
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_look_different() {
        let scene = Scene {
            noise: 0.0,
            jitter: 0.0,
            light: 0.0,
            ..Scene::new(32, 32)
        };
        let frames: Vec<Vec<u8>> = (0..6)
            .map(|s| scene.render(Folds::of_stage(s).unwrap(), 0))
            .collect();
        for i in 0..6 {
            for j in 0..i {
                let d: u64 = frames[i]
                    .iter()
                    .zip(&frames[j])
                    .map(|(a, b)| (*a as i64 - *b as i64).unsigned_abs())
                    .sum();
                assert!(d > 2000, "stages {i} and {j} differ by only {d}");
            }
        }
        for b_first in [false, true] {
            let d = scene.demonstration(40, b_first, 1).unwrap();
            assert_eq!(d.frames.len(), 40 * 32 * 32 * 3);
            assert_eq!(d.stages.first(), Some(&0));
            assert_eq!(d.stages.last(), Some(&5));
            assert!(d.stages.contains(&if b_first { 2 } else { 1 }));
            assert!(d.stages.contains(&3) && d.stages.contains(&4));
            assert!(d.settled[0] && d.settled[39] && d.settled.iter().any(|s| !s));
        }
    }
}
