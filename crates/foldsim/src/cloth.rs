//! The garment as a particle mesh in the table plane, and the fold
//! geometry acting on it.

use serde::{Deserialize, Serialize};

use crate::cell::FoldLine;
use crate::error::{Error, Result};
use crate::shirt::{ShirtPosition, ShirtSpec};

/// Particles closer than this to a fold line (m) count as on it and stay.
pub const ON_LINE: f64 = 1e-9;

/// Which piece of the shirt a particle belongs to. Seam particles (on the
/// line where a sleeve meets the body) belong to the body.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Part {
    /// The body.
    Body,
    /// The sleeve on the robot's left (+y when the collar points forward).
    LeftSleeve,
    /// The sleeve on the robot's right.
    RightSleeve,
}

/// Particles the demonstrator reads the cloth's state from (indices into
/// the particle arrays).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Landmarks {
    /// Left seam `[top (shoulder), bottom (armpit)]`.
    pub left_seam: [usize; 2],
    /// Right seam `[top, bottom]`.
    pub right_seam: [usize; 2],
    /// Middle of the left sleeve's outer edge.
    pub left_sleeve_tip: usize,
    /// Middle of the right sleeve's outer edge.
    pub right_sleeve_tip: usize,
    /// Hem corner on the shirt's left.
    pub hem_left: usize,
    /// Hem corner on the shirt's right.
    pub hem_right: usize,
    /// Body edge halfway up, on the left.
    pub mid_left: usize,
    /// Body edge halfway up, on the right.
    pub mid_right: usize,
    /// The body's centre.
    pub centre: usize,
    /// The highest particle of the centre line (at the bottom of the collar
    /// notch).
    pub collar: usize,
}

/// Extra height of folded particles while a gripper holds the flap up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Lift {
    /// Distance of the held point from the fold line (m).
    pub hold_distance: f64,
    /// Height of the held point above the cloth (m).
    pub height: f64,
}

/// The shirt: particles on a square grid in the table plane, each with a
/// horizontal position (WAIST x-y, m), a stacking order (higher lies on
/// top), a lift above the stack while a gripper holds it, and the triangle
/// mesh that joins them.
///
/// Folding reflects every particle on the grasped side of a
/// [`FoldLine`] into the other side, puts them on top of everything in
/// reverse stacking order (the flap turns over), and so flips their
/// triangles (the back of the cloth faces up). Earlier folds are carried
/// along: a later fold moves whatever lies on its grasped side, all layers
/// together.
/// Serialisable (serde) so that a cloth can cross a process boundary, as
/// the simulated cell's ROS node sends its snapshots.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cloth {
    spec: ShirtSpec,
    position: ShirtPosition,
    rows: usize,
    cols: usize,
    grid_index: Vec<u32>,
    grid: Vec<[u16; 2]>,
    local: Vec<[f64; 2]>,
    part: Vec<Part>,
    pos: Vec<[f64; 2]>,
    order: Vec<u32>,
    lift: Vec<f64>,
    triangles: Vec<[u32; 3]>,
    landmarks: Landmarks,
}

const NONE: u32 = u32::MAX;

/// The particles of a flat shirt on its grid (the [`Cloth`] fields of the
/// same names), before its triangles and landmarks.
struct FlatGrid {
    rows: usize,
    cols: usize,
    /// Grid row of `u = 0`.
    r0: i64,
    /// Grid column of `v = 0`.
    c0: i64,
    grid_index: Vec<u32>,
    grid: Vec<[u16; 2]>,
    local: Vec<[f64; 2]>,
    part: Vec<Part>,
    pos: Vec<[f64; 2]>,
}

impl FlatGrid {
    /// The particles of a shirt of grid dimensions `[hw, hl, sl, sw, hn,
    /// nd]` ([`ShirtSpec::grid`]), `h` apart, lying flat at `position`.
    fn lay_out(dims: [usize; 6], h: f64, position: &ShirtPosition) -> FlatGrid {
        let [hw, hl, sl, sw, hn, nd] = dims;
        let rows = 2 * hl + 1;
        let cols = 2 * (hw + sl) + 1;
        let mut g = FlatGrid {
            rows,
            cols,
            r0: hl as i64,
            c0: (hw + sl) as i64,
            grid_index: vec![NONE; rows * cols],
            grid: Vec::new(),
            local: Vec::new(),
            part: Vec::new(),
            pos: Vec::new(),
        };
        let (s, c) = position.yaw.sin_cos();
        for i in 0..rows {
            for j in 0..cols {
                let di = i as i64 - g.r0; // u in steps
                let dj = j as i64 - g.c0; // v in steps
                let in_body = dj.unsigned_abs() as usize <= hw;
                let in_neck = (dj.unsigned_abs() as usize) < hn && di > hl as i64 - nd as i64;
                let in_sleeve = !in_body
                    && dj.unsigned_abs() as usize <= hw + sl
                    && di >= hl as i64 - sw as i64;
                if !((in_body && !in_neck) || in_sleeve) {
                    continue;
                }
                let u = di as f64 * h;
                let v = dj as f64 * h;
                g.grid_index[i * cols + j] = g.grid.len() as u32;
                g.grid.push([i as u16, j as u16]);
                g.local.push([u, v]);
                g.part.push(if in_body {
                    Part::Body
                } else if dj > 0 {
                    Part::LeftSleeve
                } else {
                    Part::RightSleeve
                });
                g.pos
                    .push([position.x + c * u - s * v, position.y + s * u + c * v]);
            }
        }
        g
    }

    /// The particle at grid row `i`, column `j`, if there is one.
    fn at(&self, i: usize, j: usize) -> Option<u32> {
        let k = self.grid_index[i * self.cols + j];
        (k != NONE).then_some(k)
    }

    /// Two triangles per grid square whose four corners are particles,
    /// counter-clockwise seen from above in `(u, v)`.
    fn triangles(&self) -> Vec<[u32; 3]> {
        let mut triangles = Vec::new();
        for i in 0..self.rows - 1 {
            for j in 0..self.cols - 1 {
                if let (Some(a), Some(b), Some(cc), Some(d)) = (
                    self.at(i, j),
                    self.at(i + 1, j),
                    self.at(i + 1, j + 1),
                    self.at(i, j + 1),
                ) {
                    triangles.push([a, b, cc]);
                    triangles.push([a, cc, d]);
                }
            }
        }
        triangles
    }

    /// The particle `di` grid steps along `u` and `dj` along `v` from the
    /// centre, or an error naming the step.
    fn step(&self, di: i64, dj: i64) -> Result<usize> {
        let i = self.r0 + di;
        let j = self.c0 + dj;
        let found = (0..self.rows as i64).contains(&i) && (0..self.cols as i64).contains(&j);
        found
            .then(|| self.at(i as usize, j as usize))
            .flatten()
            .map(|k| k as usize)
            .ok_or_else(|| Error::InvalidConfig {
                what: "shirt".into(),
                reason: format!("no particle at grid step ({di}, {dj}); check the dimensions"),
            })
    }

    /// The landmarks of a shirt of grid dimensions `dims`.
    fn landmarks(&self, dims: [usize; 6]) -> Result<Landmarks> {
        let [hw, hl, sl, sw, _, _] = dims.map(|d| d as i64);
        let idx = |di: i64, dj: i64| self.step(di, dj);
        let mut collar_row = hl;
        while collar_row > 0 && idx(collar_row, 0).is_err() {
            collar_row -= 1;
        }
        Ok(Landmarks {
            left_seam: [idx(hl, hw)?, idx(hl - sw, hw)?],
            right_seam: [idx(hl, -hw)?, idx(hl - sw, -hw)?],
            left_sleeve_tip: idx(hl - sw / 2, hw + sl)?,
            right_sleeve_tip: idx(hl - sw / 2, -hw - sl)?,
            hem_left: idx(-hl, hw)?,
            hem_right: idx(-hl, -hw)?,
            mid_left: idx(0, hw)?,
            mid_right: idx(0, -hw)?,
            centre: idx(0, 0)?,
            collar: idx(collar_row, 0)?,
        })
    }
}

impl Cloth {
    /// A flat, unfolded shirt of `spec` lying at `position`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a bad spec and
    /// [`Error::InvalidPosition`] for a bad position.
    pub fn new(spec: &ShirtSpec, position: &ShirtPosition) -> Result<Cloth> {
        let dims = spec.grid()?;
        position.validate()?;
        let flat = FlatGrid::lay_out(dims, spec.spacing, position);
        let triangles = flat.triangles();
        let landmarks = flat.landmarks(dims)?;
        let n = flat.pos.len();
        Ok(Cloth {
            spec: *spec,
            position: position.clone(),
            rows: flat.rows,
            cols: flat.cols,
            grid_index: flat.grid_index,
            grid: flat.grid,
            local: flat.local,
            part: flat.part,
            pos: flat.pos,
            order: vec![0; n],
            lift: vec![0.0; n],
            triangles,
            landmarks,
        })
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// Always `false`: a shirt has particles.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// The shirt's dimensions.
    pub fn spec(&self) -> &ShirtSpec {
        &self.spec
    }

    /// Where the shirt was laid out flat.
    pub fn position(&self) -> &ShirtPosition {
        &self.position
    }

    /// Current horizontal positions (m, WAIST x-y).
    pub fn positions(&self) -> &[[f64; 2]] {
        &self.pos
    }

    /// Position of particle `i` (m).
    pub fn position_of(&self, i: usize) -> Option<[f64; 2]> {
        self.pos.get(i).copied()
    }

    /// Positions in the shirt's own flat frame `(u, v)` (m): where each
    /// particle lay before any fold.
    pub fn local_positions(&self) -> &[[f64; 2]] {
        &self.local
    }

    /// Stacking order: particles with a higher value lie on top. Dense from
    /// 0 once no gripper holds the cloth.
    pub fn orders(&self) -> &[u32] {
        &self.order
    }

    /// Height of each particle above its stacking height while a gripper
    /// holds it up (m); all 0 when the cloth rests.
    pub fn lifts(&self) -> &[f64] {
        &self.lift
    }

    /// Which part each particle belongs to.
    pub fn parts(&self) -> &[Part] {
        &self.part
    }

    /// Triangles of the mesh (particle indices), counter-clockwise seen
    /// from above in the unfolded shirt.
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// The landmark particles.
    pub fn landmarks(&self) -> &Landmarks {
        &self.landmarks
    }

    /// The particle that lay at `(u, v)` (m, shirt frame) in the flat
    /// shirt, if there is one within a quarter of the grid spacing.
    pub fn particle_at_local(&self, u: f64, v: f64) -> Option<usize> {
        let h = self.spec.spacing;
        let i = (u / h).round() + ((self.rows - 1) / 2) as f64;
        let j = (v / h).round() + ((self.cols - 1) / 2) as f64;
        if !(i >= 0.0 && j >= 0.0 && (i as usize) < self.rows && (j as usize) < self.cols) {
            return None;
        }
        let k = self.grid_index[i as usize * self.cols + j as usize];
        let p = self.local.get(k as usize)?;
        ((p[0] - u).abs() < h / 4.0 && (p[1] - v).abs() < h / 4.0).then_some(k as usize)
    }

    /// Grid `(row, column)` of each particle: rows from the hem, columns
    /// from the right sleeve tip.
    pub fn grid_coords(&self) -> &[[u16; 2]] {
        &self.grid
    }

    /// Number of distinct layers' stacking levels (highest order + 1).
    pub fn levels(&self) -> u32 {
        self.order.iter().copied().max().map_or(0, |m| m + 1)
    }

    /// Whether nothing is lifted (no gripper holds the cloth up).
    pub fn is_resting(&self) -> bool {
        self.lift.iter().all(|&l| l == 0.0)
    }

    /// Folds the cloth along `line` and lets it rest there: every particle
    /// on the grasped side (signed distance below `-ON_LINE`) is reflected
    /// and stacked on top, in reverse order. Returns how many particles
    /// moved.
    pub fn fold(&mut self, line: &FoldLine) -> usize {
        let n = self.apply(line, None);
        self.flatten();
        n
    }

    /// Sets `self` to `base` folded along `line` (a fold in progress when
    /// `lift` is given). `base` must be the same mesh.
    pub(crate) fn set_folded(
        &mut self,
        base: &Cloth,
        line: Option<&FoldLine>,
        lift: Option<Lift>,
    ) -> usize {
        self.pos.copy_from_slice(&base.pos);
        self.order.copy_from_slice(&base.order);
        self.lift.copy_from_slice(&base.lift);
        match line {
            Some(l) => self.apply(l, lift),
            None => 0,
        }
    }

    fn apply(&mut self, line: &FoldLine, lift: Option<Lift>) -> usize {
        let top = self.order.iter().copied().max().unwrap_or(0);
        let mut flap_top = None::<u32>;
        for (p, &o) in self.pos.iter().zip(&self.order) {
            if line.signed_distance(*p) < -ON_LINE {
                flap_top = Some(flap_top.map_or(o, |m: u32| m.max(o)));
            }
        }
        let Some(flap_top) = flap_top else {
            return 0;
        };
        let mut moved = 0;
        for i in 0..self.pos.len() {
            let d = line.signed_distance(self.pos[i]);
            if d < -ON_LINE {
                self.pos[i] = line.reflect(self.pos[i]);
                self.order[i] = top + 1 + (flap_top - self.order[i]);
                if let Some(l) = lift {
                    let frac = if l.hold_distance > 0.0 {
                        (-d / l.hold_distance).min(1.0)
                    } else {
                        1.0
                    };
                    self.lift[i] = l.height.max(0.0) * frac;
                }
                moved += 1;
            }
        }
        moved
    }

    /// Lets a held cloth drop (lift to 0) and renumbers the stacking order
    /// densely from 0, keeping it.
    pub(crate) fn flatten(&mut self) {
        self.lift.fill(0.0);
        let mut levels: Vec<u32> = self.order.clone();
        levels.sort_unstable();
        levels.dedup();
        for o in &mut self.order {
            // Present by construction.
            *o = levels.binary_search(o).unwrap_or(0) as u32;
        }
    }

    /// The particle nearest to `p` horizontally, with its distance (m).
    pub fn nearest(&self, p: [f64; 2]) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        for (i, q) in self.pos.iter().enumerate() {
            let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
            if best.is_none_or(|(_, b)| d2 < b) {
                best = Some((i, d2));
            }
        }
        best.map(|(i, d2)| (i, d2.sqrt()))
    }

    /// Particles within `radius` of `p` horizontally.
    pub fn within(&self, p: [f64; 2], radius: f64) -> Vec<usize> {
        let r2 = radius * radius;
        self.pos
            .iter()
            .enumerate()
            .filter(|(_, q)| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) <= r2)
            .map(|(i, _)| i)
            .collect()
    }

    /// Height of the cloth's top surface above the table within `radius`
    /// of `p` (m), for layers `thickness` m thick; `None` when no particle
    /// is that close.
    pub fn surface_height(&self, p: [f64; 2], radius: f64, thickness: f64) -> Option<f64> {
        let r2 = radius * radius;
        let mut top: Option<f64> = None;
        for (i, q) in self.pos.iter().enumerate() {
            if (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) <= r2 {
                let h = thickness * (self.order[i] as f64 + 1.0) + self.lift[i];
                top = Some(top.map_or(h, |t: f64| t.max(h)));
            }
        }
        top
    }

    fn check_same(&self, other: &Cloth) -> Result<()> {
        if self.pos.len() != other.pos.len() {
            return Err(Error::ClothMismatch {
                what: "particle count",
                a: self.pos.len(),
                b: other.pos.len(),
            });
        }
        if self.triangles != other.triangles || self.local != other.local {
            return Err(Error::ClothMismatch {
                what: "mesh (same particle count, different shirt)",
                a: self.triangles.len(),
                b: other.triangles.len(),
            });
        }
        Ok(())
    }

    /// Horizontal distance of every particle from its place in `other` (m).
    ///
    /// # Errors
    /// [`Error::ClothMismatch`] when the two are not the same mesh.
    pub fn displacements(&self, other: &Cloth) -> Result<Vec<f64>> {
        self.check_same(other)?;
        Ok(self
            .pos
            .iter()
            .zip(&other.pos)
            .map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1]))
            .collect())
    }

    /// Mean horizontal particle displacement from `other` (m).
    ///
    /// # Errors
    /// [`Error::ClothMismatch`] when the two are not the same mesh.
    pub fn mean_displacement(&self, other: &Cloth) -> Result<f64> {
        let d = self.displacements(other)?;
        Ok(d.iter().sum::<f64>() / d.len().max(1) as f64)
    }

    /// Largest horizontal particle displacement from `other` (m).
    ///
    /// # Errors
    /// [`Error::ClothMismatch`] when the two are not the same mesh.
    pub fn max_displacement(&self, other: &Cloth) -> Result<f64> {
        Ok(self.displacements(other)?.into_iter().fold(0.0, f64::max))
    }

    /// Horizontal bounding box `[min x, min y, max x, max y]` (m).
    pub fn bounds(&self) -> [f64; 4] {
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for p in &self.pos {
            b[0] = b[0].min(p[0]);
            b[1] = b[1].min(p[1]);
            b[2] = b[2].max(p[0]);
            b[3] = b[3].max(p[1]);
        }
        b
    }

    /// The top view as a grid of `cell`-sized squares over `bounds`
    /// (`[min x, min y, max x, max y]`): whether each cell's centre is
    /// covered by a triangle. Row-major, `x` along rows.
    pub fn silhouette(&self, bounds: [f64; 4], cell: f64) -> Silhouette {
        let nx = (((bounds[2] - bounds[0]) / cell).ceil().max(1.0) as usize).min(4096);
        let ny = (((bounds[3] - bounds[1]) / cell).ceil().max(1.0) as usize).min(4096);
        let mut covered = vec![false; nx * ny];
        let eps = 1e-12;
        for t in &self.triangles {
            let [a, b, c] = t.map(|k| self.pos[k as usize]);
            let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
            if area.abs() < eps {
                continue;
            }
            let lo_x = a[0].min(b[0]).min(c[0]);
            let hi_x = a[0].max(b[0]).max(c[0]);
            let lo_y = a[1].min(b[1]).min(c[1]);
            let hi_y = a[1].max(b[1]).max(c[1]);
            let i0 = (((lo_x - bounds[0]) / cell - 0.5).ceil().max(0.0)) as usize;
            let i1 = (((hi_x - bounds[0]) / cell - 0.5)
                .floor()
                .min(nx as f64 - 1.0)) as isize;
            let j0 = (((lo_y - bounds[1]) / cell - 0.5).ceil().max(0.0)) as usize;
            let j1 = (((hi_y - bounds[1]) / cell - 0.5)
                .floor()
                .min(ny as f64 - 1.0)) as isize;
            if i1 < 0 || j1 < 0 {
                continue;
            }
            let s = area.signum();
            for i in i0..=i1 as usize {
                let x = bounds[0] + (i as f64 + 0.5) * cell;
                for j in j0..=j1 as usize {
                    let y = bounds[1] + (j as f64 + 0.5) * cell;
                    let e = |p: [f64; 2], q: [f64; 2]| {
                        s * ((q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0]))
                    };
                    if e(a, b) >= -eps && e(b, c) >= -eps && e(c, a) >= -eps {
                        covered[i * ny + j] = true;
                    }
                }
            }
        }
        Silhouette {
            nx,
            ny,
            cell,
            covered,
        }
    }

    /// Intersection over union of the two top-view silhouettes, on a grid
    /// of `cell`-sized squares (m) over both.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a cell outside 0.5 mm - 5 cm.
    pub fn silhouette_iou(&self, other: &Cloth, cell: f64) -> Result<f64> {
        if !(cell.is_finite() && (0.0005..=0.05).contains(&cell)) {
            return Err(Error::InvalidConfig {
                what: "silhouette cell".into(),
                reason: format!("{cell} m must be between 0.0005 and 0.05 m"),
            });
        }
        let a = self.bounds();
        let b = other.bounds();
        let bounds = [
            a[0].min(b[0]) - cell,
            a[1].min(b[1]) - cell,
            a[2].max(b[2]) + cell,
            a[3].max(b[3]) + cell,
        ];
        let sa = self.silhouette(bounds, cell);
        let sb = other.silhouette(bounds, cell);
        let (mut inter, mut union) = (0usize, 0usize);
        for (&x, &y) in sa.covered.iter().zip(&sb.covered) {
            inter += (x && y) as usize;
            union += (x || y) as usize;
        }
        Ok(if union == 0 {
            1.0
        } else {
            inter as f64 / union as f64
        })
    }

    /// Fraction of the mesh's triangle area whose front faces up (1 for the
    /// flat shirt; a folded flap shows its back).
    pub fn front_up_fraction(&self) -> f64 {
        let (mut up, mut all) = (0.0, 0.0);
        for t in &self.triangles {
            let [a, b, c] = t.map(|k| self.pos[k as usize]);
            let area = 0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]));
            all += area.abs();
            if area > 0.0 {
                up += area;
            }
        }
        if all > 0.0 {
            up / all
        } else {
            1.0
        }
    }
}

/// A top-view occupancy grid (see [`Cloth::silhouette`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Silhouette {
    /// Cells along x.
    pub nx: usize,
    /// Cells along y.
    pub ny: usize,
    /// Cell size (m).
    pub cell: f64,
    /// Coverage, index `i * ny + j` for cell `(i, j)`.
    pub covered: Vec<bool>,
}

impl Silhouette {
    /// Covered area (m²).
    pub fn area(&self) -> f64 {
        self.covered.iter().filter(|&&c| c).count() as f64 * self.cell * self.cell
    }
}
