//! The head camera: a small deterministic software rasteriser.
//!
//! The static scene (table, floor, wall) is ray-cast once per camera into a
//! background image. Whenever the cloth has changed, a frame copies it, draws the cloth triangles
//! in stacking order with exact fixed-point edge functions (a top-left
//! style tie rule, so a continuous sheet covers every pixel once and the
//! per-pixel layer count is exact), shades the top layer by how many layers
//! lie under it and box-filters the supersampled image down to the output
//! size; that layer is kept while the cloth stays as it is. The arms and
//! grippers are then drawn over it at output resolution as shaded capsules
//! with a depth buffer and anti-aliased rims.

use nextage::nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::cell::CellConfig;
use crate::cloth::{Cloth, Part};
use crate::error::{Error, Result};

/// Head camera settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Image width (px). Default 112.
    pub width: u32,
    /// Image height (px). Default 112.
    pub height: u32,
    /// Horizontal field of view (degrees); pixels are square. Default 34.
    pub horizontal_fov_deg: f64,
    /// Samples per pixel along each axis (1-4), box-filtered. Default 2.
    pub supersample: u32,
    /// `HEAD_JOINT0` (pan, rad). Default 0.
    pub head_pan: f64,
    /// `HEAD_JOINT1` (tilt, rad; positive looks down). Default 1.22, near
    /// the joint's 1.2217 rad limit, so that the optical axis meets the
    /// table at about x = 0.33 m.
    pub head_tilt: f64,
    /// The tabletop point `(x, y)` (m, WAIST) at the centre of the image.
    /// The image is the window of the head camera's view around this
    /// point (a shifted principal point, as when a larger camera image is
    /// cropped); `None` centres the optical axis. Default `(0.30, 0.0)`,
    /// the middle of the shirt positions: the head cannot tilt down far
    /// enough to look straight at it.
    pub center_on: Option<[f64; 2]>,
    /// What the frames show of the arms and grippers. Default
    /// [`ArmView::Drawn`].
    #[serde(default, skip_serializing_if = "ArmView::is_drawn")]
    pub arms: ArmView,
}

/// What the head camera's frames show of the arms (see
/// `docs/experiment.md`, *E at p3*: the image features echo the arm the
/// network commands, and the recorded frames leak the demonstrator's arm).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ArmView {
    /// As a camera sees them.
    #[default]
    Drawn,
    /// Not at all: the cloth is seen as if the arms were transparent. An
    /// idealised ablation that no real camera gives (it shows cloth that
    /// an arm hides).
    Transparent,
    /// Masked: where an arm covers the view, the frame shows what the
    /// camera last saw there without it (at the start of an episode, the
    /// scene without the arms). A real robot can do the same from its
    /// joint angles, its kinematic model and the calibrated camera; cloth
    /// that moves under an arm shows where it was until the arm uncovers
    /// it.
    Masked,
}

impl ArmView {
    /// Whether this is the default, [`ArmView::Drawn`] (the setting is then
    /// written as before it existed, so the keys of cached stages stay
    /// valid).
    pub fn is_drawn(&self) -> bool {
        *self == ArmView::Drawn
    }
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width: 112,
            height: 112,
            horizontal_fov_deg: 34.0,
            supersample: 2,
            head_pan: 0.0,
            head_tilt: 1.22,
            center_on: Some([0.30, 0.0]),
            arms: ArmView::Drawn,
        }
    }
}

impl CameraConfig {
    /// Checks every value.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the setting.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, reason: String| {
            Err(Error::InvalidConfig {
                what: format!("camera.{what}"),
                reason,
            })
        };
        if !(8..=1024).contains(&self.width) || !(8..=1024).contains(&self.height) {
            return bad(
                "width/height",
                format!("{}x{} must be 8 to 1024 px each", self.width, self.height),
            );
        }
        if !(self.horizontal_fov_deg.is_finite()
            && (5.0..=120.0).contains(&self.horizontal_fov_deg))
        {
            return bad(
                "horizontal_fov_deg",
                format!(
                    "{} must be between 5 and 120 degrees",
                    self.horizontal_fov_deg
                ),
            );
        }
        if !(1..=4).contains(&self.supersample) {
            return bad(
                "supersample",
                format!("{} must be 1 to 4", self.supersample),
            );
        }
        if let Some(c) = self.center_on {
            if !(c[0].is_finite() && c[1].is_finite()) {
                return bad(
                    "center_on",
                    format!("non-finite point ({}, {})", c[0], c[1]),
                );
            }
        }
        if !(self.head_pan.is_finite() && self.head_tilt.is_finite()) {
            return bad(
                "head",
                format!(
                    "non-finite head angles ({}, {})",
                    self.head_pan, self.head_tilt
                ),
            );
        }
        Ok(())
    }

    /// Bytes of one RGB frame.
    pub fn frame_len(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }
}

/// An RGB8 image, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl Image {
    /// A black image.
    pub fn new(width: u32, height: u32) -> Image {
        Image {
            width,
            height,
            data: vec![0; width as usize * height as usize * 3],
        }
    }

    /// An image from its pixels.
    ///
    /// # Errors
    /// [`Error::ImageSize`] when `data` is not `width * height * 3` bytes.
    pub fn from_raw(width: u32, height: u32, data: Vec<u8>) -> Result<Image> {
        let expected = width as usize * height as usize * 3;
        if data.len() != expected {
            return Err(Error::ImageSize {
                width,
                height,
                expected,
                got: data.len(),
            });
        }
        Ok(Image {
            width,
            height,
            data,
        })
    }

    /// Width (px).
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height (px).
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The pixels.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// The pixels, mutable.
    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    /// The pixels, by value.
    pub fn into_data(self) -> Vec<u8> {
        self.data
    }

    /// The pixel at column `x`, row `y`.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        Some([self.data[i], self.data[i + 1], self.data[i + 2]])
    }

    /// Mean absolute difference per channel (0-255) from another image of
    /// the same size.
    ///
    /// # Errors
    /// [`Error::ImageSize`] when the sizes differ.
    pub fn mean_abs_diff(&self, other: &Image) -> Result<f64> {
        if (self.width, self.height) != (other.width, other.height) {
            return Err(Error::ImageSize {
                width: self.width,
                height: self.height,
                expected: self.data.len(),
                got: other.data.len(),
            });
        }
        let s: u64 = self
            .data
            .iter()
            .zip(&other.data)
            .map(|(&a, &b)| a.abs_diff(b) as u64)
            .sum();
        Ok(s as f64 / self.data.len().max(1) as f64)
    }
}

/// A shaded capsule (a cylinder with round ends) in WAIST: arm links,
/// hands and fingers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Capsule {
    pub a: [f64; 3],
    pub b: [f64; 3],
    pub radius: f64,
    pub colour: [u8; 3],
}

/// Colours of the scene (sRGB).
pub(crate) mod colours {
    pub const TABLE: [u8; 3] = [198, 184, 160];
    pub const TABLE_EDGE: [u8; 3] = [150, 136, 112];
    pub const FLOOR: [u8; 3] = [62, 64, 70];
    pub const WALL: [u8; 3] = [92, 98, 110];
    /// Shirt front: body, stripe/cuff, sleeve; back (inside).
    pub const CLOTH: [[u8; 3]; 4] = [
        [40, 78, 170],
        [226, 230, 238],
        [58, 100, 190],
        [238, 196, 100],
    ];
    pub const LINK: [u8; 3] = [228, 228, 232];
    pub const JOINT: [u8; 3] = [176, 178, 186];
    pub const HAND: [u8; 3] = [104, 106, 114];
    pub const FINGER_OPEN: [u8; 3] = [44, 44, 50];
    pub const FINGER_CLOSED: [u8; 3] = [196, 52, 40];
}

const SUB: i64 = 16; // sub-pixel steps of the fixed-point rasteriser
const NEAR: f32 = 0.05;
const MAX_COUNT: usize = 8;

/// Brightness of the top layer when `n` layers lie at a pixel: each extra
/// layer underneath darkens it a little, so stacked regions and fold edges
/// show.
fn layer_shade(n: usize) -> f32 {
    (1.0 - 0.11 * (n.saturating_sub(1)) as f32).max(0.6)
}

#[derive(Clone)]
pub(crate) struct Renderer {
    w: usize,
    h: usize,
    ss: usize,
    sw: usize,
    sh: usize,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    rot: [[f32; 3]; 3],
    origin: [f32; 3],
    table_z: f32,
    thickness: f32,
    front_sign: i64,
    background: Vec<[u8; 3]>,
    colour: Vec<[u8; 3]>,
    class: Vec<u8>,
    count: Vec<u8>,
    depth: Vec<f32>,
    order: Vec<(f32, usize, [f32; 3], [f32; 3])>,
    proj: Vec<[i64; 2]>,
    visible: Vec<bool>,
    keys: Vec<u64>,
    sorted_for: Vec<u32>,
    tri_class: Vec<u8>,
    class_for: Option<(crate::shirt::ShirtSpec, usize)>,
    lut: Vec<[u8; 3]>,
    layer: Vec<u8>,
    cached: Option<u64>,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Renderer {{ {}x{} x{} }}", self.w, self.h, self.ss)
    }
}

/// Colour class of a triangle's front (index into [`colours::CLOTH`]).
fn front_class(cloth: &Cloth, tri: &[u32; 3]) -> u8 {
    let spec = cloth.spec();
    let local = cloth.local_positions();
    let parts = cloth.parts();
    let u = tri.iter().map(|&k| local[k as usize][0]).sum::<f64>() / 3.0;
    let v = tri.iter().map(|&k| local[k as usize][1]).sum::<f64>() / 3.0;
    let sleeve = tri.iter().any(|&k| parts[k as usize] != Part::Body);
    if sleeve {
        if v.abs() > spec.body_width / 2.0 + spec.sleeve_length - 0.012 {
            1
        } else {
            2
        }
    } else {
        let from_hem = u + spec.body_length / 2.0;
        if (0.015..0.03).contains(&from_hem) {
            1
        } else {
            0
        }
    }
}

/// A capsule projected into the output image: its ends `pa`, `pb` in
/// pixels, their radii `ra`, `rb` in pixels, their depths, and what the
/// per-pixel test needs.
struct ProjectedCapsule {
    pa: [f32; 2],
    pb: [f32; 2],
    ra: f32,
    rb: f32,
    /// The ends' depths (m) and the radius (m).
    za: f32,
    zb: f32,
    r: f32,
    /// `pb - pa`, and one over its squared length (0 for a point).
    ab: [f32; 2],
    inv: f32,
    /// How far from the segment a pixel can be touched: the larger radius
    /// plus a pixel.
    big: f32,
    col: [f32; 3],
}

impl ProjectedCapsule {
    /// Projects the capsule whose ends are `a`, `b` in camera coordinates,
    /// with focal length and principal point `(fx, cx, cy)` in output pixels.
    #[inline]
    fn new(cap: &Capsule, a: [f32; 3], b: [f32; 3], (fx, cx, cy): (f32, f32, f32)) -> Self {
        let r = cap.radius as f32;
        let pa = [fx * a[0] / a[2] + cx, fx * a[1] / a[2] + cy];
        let pb = [fx * b[0] / b[2] + cx, fx * b[1] / b[2] + cy];
        let ra = r * fx / a[2];
        let rb = r * fx / b[2];
        let ab = [pb[0] - pa[0], pb[1] - pa[1]];
        let len2 = ab[0] * ab[0] + ab[1] * ab[1];
        ProjectedCapsule {
            pa,
            pb,
            ra,
            rb,
            za: a[2],
            zb: b[2],
            r,
            ab,
            inv: if len2 > 1e-6 { 1.0 / len2 } else { 0.0 },
            big: ra.max(rb) + 1.0,
            col: cap.colour.map(|v| v as f32),
        }
    }

    /// The pixels of the row at height `py` to test, within `[x0, x1]`:
    /// those within `big` of the part of the segment within `big` of the
    /// row. `None` when there are none.
    #[inline]
    fn row_span(&self, py: f32, x0: usize, x1: f32) -> Option<(usize, usize)> {
        let (pa, ab, big) = (self.pa, self.ab, self.big);
        let (t0, t1) = if ab[1].abs() < 1e-6 {
            if (py - pa[1]).abs() > big {
                return None;
            }
            (0.0, 1.0)
        } else {
            let u = (py - big - pa[1]) / ab[1];
            let v = (py + big - pa[1]) / ab[1];
            (u.min(v).max(0.0), u.max(v).min(1.0))
        };
        if t0 > t1 {
            return None;
        }
        let xa = pa[0] + t0 * ab[0];
        let xb = pa[0] + t1 * ab[0];
        let lo = ((xa.min(xb) - big).floor().max(x0 as f32)) as usize;
        let hi = (xa.max(xb) + big).ceil().min(x1);
        if hi < lo as f32 {
            return None;
        }
        Some((lo, hi as usize))
    }

    /// The capsule at pixel centre `(px, py)`: its surface depth, shade and
    /// coverage, or `None` when the pixel is outside its rim.
    #[inline]
    fn pixel(&self, px: f32, py: f32) -> Option<(f32, f32, f32)> {
        let (pa, ab) = (self.pa, self.ab);
        let t = (((px - pa[0]) * ab[0] + (py - pa[1]) * ab[1]) * self.inv).clamp(0.0, 1.0);
        let qx = pa[0] + t * ab[0] - px;
        let qy = pa[1] + t * ab[1] - py;
        let rad = self.ra + t * (self.rb - self.ra);
        let d2 = qx * qx + qy * qy;
        let lim = rad + 0.5;
        if d2 >= lim * lim {
            return None;
        }
        let d = d2.sqrt();
        let k = if d < rad {
            (1.0 - d2 / (rad * rad)).sqrt()
        } else {
            0.0
        };
        let z = self.za + t * (self.zb - self.za) - self.r * k;
        Some((z, 0.45 + 0.55 * k, (lim - d).min(1.0)))
    }
}

/// The principal point in supersampled pixels: the image centre, or the
/// point that puts `camera.center_on` (on the table top) there.
fn principal_point(
    camera: &CameraConfig,
    cell: &CellConfig,
    pose: &Isometry3<f64>,
    fx: f64,
    (sw, sh): (usize, usize),
) -> Result<(f64, f64)> {
    let (mut cx, mut cy) = (sw as f64 / 2.0, sh as f64 / 2.0);
    if let Some(c) = camera.center_on {
        let r = pose.rotation.to_rotation_matrix();
        let t = pose.translation.vector;
        let p = r.inverse() * (Vector3::new(c[0], c[1], cell.table_top_z) - t);
        if p.z <= 0.05 {
            return Err(Error::InvalidConfig {
                what: "camera.center_on".into(),
                reason: format!("({}, {}) is behind the head camera", c[0], c[1]),
            });
        }
        cx -= fx * p.x / p.z;
        cy -= fx * p.y / p.z;
    }
    Ok((cx, cy))
}

/// The scene's colours as the head camera renders them: `(cloth, other)`,
/// the cloth's four colours in every layer shade, and every colour that is
/// not cloth (table, its edge, floor, wall, the robot's links, joints,
/// hands and fingers). For telling the cloth apart in a frame
/// (`controller::Palette`).
pub fn scene_colours() -> (Vec<[u8; 3]>, Vec<[u8; 3]>) {
    use colours::*;
    let other = vec![
        TABLE,
        TABLE_EDGE,
        FLOOR,
        WALL,
        LINK,
        JOINT,
        HAND,
        FINGER_OPEN,
        FINGER_CLOSED,
    ];
    (cloth_lut(), other)
}

/// The cloth's colours shaded by layer count: `MAX_COUNT + 1` shades for
/// each of the four cloth colours.
fn cloth_lut() -> Vec<[u8; 3]> {
    let mut lut = Vec::with_capacity(4 * (MAX_COUNT + 1));
    for base in colours::CLOTH {
        for n in 0..=MAX_COUNT {
            let s = layer_shade(n);
            lut.push(base.map(|v| (v as f32 * s).round().clamp(0.0, 255.0) as u8));
        }
    }
    lut
}

impl Renderer {
    /// A renderer for `camera`, whose optical frame is at `pose` (camera to
    /// WAIST), looking at the cell `cell`.
    pub fn new(
        camera: &CameraConfig,
        pose: &Isometry3<f64>,
        cell: &CellConfig,
    ) -> Result<Renderer> {
        camera.validate()?;
        let ss = camera.supersample as usize;
        let (w, h) = (camera.width as usize, camera.height as usize);
        let (sw, sh) = (w * ss, h * ss);
        let half = (camera.horizontal_fov_deg.to_radians() / 2.0).tan();
        let fx = (sw as f64 / 2.0) / half;
        let r = pose.rotation.to_rotation_matrix();
        let m = r.matrix();
        // World to camera: R^T (p - t).
        let mut rot = [[0f32; 3]; 3];
        for (i, row) in rot.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = m[(j, i)] as f32;
            }
        }
        let t = pose.translation.vector;
        let (cx, cy) = principal_point(camera, cell, pose, fx, (sw, sh))?;
        let mut rr = Renderer {
            w,
            h,
            ss,
            sw,
            sh,
            fx: fx as f32,
            fy: fx as f32,
            cx: cx as f32,
            cy: cy as f32,
            rot,
            origin: [t.x as f32, t.y as f32, t.z as f32],
            table_z: cell.table_top_z as f32,
            thickness: cell.cloth_thickness as f32,
            front_sign: 1,
            background: vec![[0; 3]; sw * sh],
            colour: vec![[0; 3]; sw * sh],
            class: vec![0; sw * sh],
            count: vec![0; sw * sh],
            depth: vec![f32::INFINITY; w * h],
            order: Vec::new(),
            proj: Vec::new(),
            visible: Vec::new(),
            keys: Vec::new(),
            sorted_for: Vec::new(),
            tri_class: Vec::new(),
            class_for: None,
            lut: cloth_lut(),
            layer: Vec::new(),
            cached: None,
        };
        rr.cast_background(pose, cell, fx, (cx, cy));
        // Which image winding a face-up triangle has.
        let z = cell.table_top_z;
        let a = rr.project_fixed([0.30, 0.0, z]);
        let b = rr.project_fixed([0.31, 0.0, z]);
        let c = rr.project_fixed([0.31, 0.01, z]);
        if let (Some(a), Some(b), Some(c)) = (a, b, c) {
            rr.front_sign = orient(a, b, c).signum();
        }
        Ok(rr)
    }

    /// The background (table, its edge, floor and wall) by casting one ray
    /// per supersampled pixel from the camera at `pose`, with focal length
    /// `fx` and principal point `(cx, cy)` in supersampled pixels.
    fn cast_background(
        &mut self,
        pose: &Isometry3<f64>,
        cell: &CellConfig,
        fx: f64,
        (cx, cy): (f64, f64),
    ) {
        let r = pose.rotation.to_rotation_matrix();
        let t = pose.translation.vector;
        let o = Point3::new(t.x, t.y, t.z);
        let sw = self.sw;
        for j in 0..self.sh {
            for i in 0..sw {
                let dc = Vector3::new((i as f64 + 0.5 - cx) / fx, (j as f64 + 0.5 - cy) / fx, 1.0);
                let d = r * dc;
                let c = if d.z < 0.0 {
                    let tt = (cell.table_top_z - o.z) / d.z;
                    let p = o + d * tt;
                    if cell.on_table([p.x, p.y]) {
                        let edge = (p.x - cell.table_x[0])
                            .min(cell.table_x[1] - p.x)
                            .min(p.y - cell.table_y[0])
                            .min(cell.table_y[1] - p.y);
                        if edge < 0.008 {
                            colours::TABLE_EDGE
                        } else {
                            colours::TABLE
                        }
                    } else {
                        colours::FLOOR
                    }
                } else {
                    colours::WALL
                };
                self.background[j * sw + i] = c;
            }
        }
    }

    #[inline]
    fn to_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let d = [
            p[0] - self.origin[0],
            p[1] - self.origin[1],
            p[2] - self.origin[2],
        ];
        let r = &self.rot;
        [
            r[0][0] * d[0] + r[0][1] * d[1] + r[0][2] * d[2],
            r[1][0] * d[0] + r[1][1] * d[1] + r[1][2] * d[2],
            r[2][0] * d[0] + r[2][1] * d[1] + r[2][2] * d[2],
        ]
    }

    fn project_fixed(&self, p: [f64; 3]) -> Option<[i64; 2]> {
        let c = self.to_camera(p.map(|v| v as f32));
        if c[2] < NEAR {
            return None;
        }
        let u = self.fx * c[0] / c[2] + self.cx;
        let v = self.fy * c[1] / c[2] + self.cy;
        Some([
            (u * SUB as f32).round() as i64,
            (v * SUB as f32).round() as i64,
        ])
    }

    /// The pinhole intrinsics of the output image, `[fx, fy, cx, cy]` (px):
    /// a point `(x, y, z)` of the camera's optical frame (z along the view)
    /// appears at `(fx x / z + cx, fy y / z + cy)`, pixel centres at
    /// half-integers.
    pub fn intrinsics(&self) -> [f64; 4] {
        let s = self.ss as f64;
        [
            self.fx as f64 / s,
            self.fy as f64 / s,
            self.cx as f64 / s,
            self.cy as f64 / s,
        ]
    }

    /// Image coordinates (px, output resolution) of a WAIST point, if it is
    /// in front of the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        let c = self.to_camera(p.map(|v| v as f32));
        if c[2] < NEAR {
            return None;
        }
        let s = self.ss as f32;
        Some([
            ((self.fx * c[0] / c[2] + self.cx) / s) as f64,
            ((self.fy * c[1] / c[2] + self.cy) / s) as f64,
        ])
    }

    /// Draws `cloth` and `capsules` into `out` (RGB8, output size).
    /// `cloth_version` identifies the cloth's state: when it is the one of
    /// the previous frame, the table and cloth layer is reused and only the
    /// arms are drawn again (the result is the same).
    pub fn render(
        &mut self,
        cloth: &Cloth,
        cloth_version: u64,
        capsules: &[Capsule],
        out: &mut [u8],
    ) -> Result<()> {
        let need = self.w * self.h * 3;
        if out.len() != need {
            return Err(Error::ImageSize {
                width: self.w as u32,
                height: self.h as u32,
                expected: need,
                got: out.len(),
            });
        }
        if self.cached != Some(cloth_version) {
            self.colour.copy_from_slice(&self.background);
            self.draw_cloth(cloth);
            self.layer.resize(need, 0);
            let mut layer = std::mem::take(&mut self.layer);
            self.downsample(&mut layer);
            self.layer = layer;
            self.cached = Some(cloth_version);
        }
        out.copy_from_slice(&self.layer);
        self.draw_capsules(capsules, out);
        Ok(())
    }

    /// [`Renderer::render`] with the arms masked ([`ArmView::Masked`]):
    /// every pixel an arm or gripper changes takes its value from `memory`,
    /// every other pixel updates it. An empty (or wrongly sized) `memory`
    /// starts from the scene without the arms.
    ///
    /// # Errors
    /// As [`Renderer::render`].
    pub fn render_masked(
        &mut self,
        cloth: &Cloth,
        cloth_version: u64,
        capsules: &[Capsule],
        memory: &mut Vec<u8>,
        out: &mut [u8],
    ) -> Result<()> {
        self.render(cloth, cloth_version, capsules, out)?;
        if memory.len() != out.len() {
            memory.clear();
            memory.extend_from_slice(&self.layer);
        }
        for ((o, clear), m) in out
            .chunks_exact_mut(3)
            .zip(self.layer.chunks_exact(3))
            .zip(memory.chunks_exact_mut(3))
        {
            if o != clear {
                o.copy_from_slice(m);
            } else {
                m.copy_from_slice(o);
            }
        }
        Ok(())
    }

    fn draw_cloth(&mut self, cloth: &Cloth) {
        let tris = cloth.triangles();
        if self.class_for != Some((*cloth.spec(), tris.len())) {
            self.tri_class = tris.iter().map(|t| front_class(cloth, t)).collect();
            self.class_for = Some((*cloth.spec(), tris.len()));
        }
        self.project_vertices(cloth);
        self.sort_triangles(tris, cloth.orders());
        self.class.fill(0);
        self.count.fill(0);
        let keys = std::mem::take(&mut self.keys);
        for &key in &keys {
            let k = (key & 0xffff_ffff) as usize;
            let t = tris[k];
            if t.iter().any(|&i| !self.visible[i as usize]) {
                continue;
            }
            let mut p = t.map(|i| self.proj[i as usize]);
            let area = orient(p[0], p[1], p[2]);
            if area == 0 {
                continue;
            }
            let front = area.signum() == self.front_sign;
            if area < 0 {
                p.swap(1, 2);
            }
            let cls = if front { self.tri_class[k] } else { 3 } + 1;
            self.fill_triangle(p, cls);
        }
        self.keys = keys;
        for i in 0..self.sw * self.sh {
            let cls = self.class[i];
            if cls != 0 {
                let n = (self.count[i] as usize).min(MAX_COUNT);
                self.colour[i] = self.lut[(cls as usize - 1) * (MAX_COUNT + 1) + n];
            }
        }
    }

    /// Projects the cloth's vertices, each lifted by its layer order and
    /// lift, to supersampled sub-pixel coordinates (`self.proj`), marking
    /// those behind the near plane as not visible.
    fn project_vertices(&mut self, cloth: &Cloth) {
        let n = cloth.len();
        self.proj.resize(n, [0, 0]);
        self.visible.resize(n, false);
        let pos = cloth.positions();
        let order = cloth.orders();
        let lift = cloth.lifts();
        for i in 0..n {
            let z = self.table_z + self.thickness * (order[i] as f32 + 0.5) + lift[i] as f32;
            let c = self.to_camera([pos[i][0] as f32, pos[i][1] as f32, z]);
            if c[2] < NEAR {
                self.visible[i] = false;
                continue;
            }
            let u = self.fx * c[0] / c[2] + self.cx;
            let v = self.fy * c[1] / c[2] + self.cy;
            self.visible[i] = true;
            self.proj[i] = [
                (u * SUB as f32).round() as i64,
                (v * SUB as f32).round() as i64,
            ];
        }
    }

    /// Orders the triangles bottom layer first (by their highest vertex
    /// order, then index) into `self.keys`, unless the layer orders are
    /// those of the last call.
    fn sort_triangles(&mut self, tris: &[[u32; 3]], order: &[u32]) {
        if self.sorted_for.as_slice() == order && self.keys.len() == tris.len() {
            return;
        }
        self.keys.clear();
        for (k, t) in tris.iter().enumerate() {
            let o = t.iter().map(|&i| order[i as usize]).max().unwrap_or(0);
            self.keys.push(((o as u64) << 32) | k as u64);
        }
        self.keys.sort_unstable();
        self.sorted_for.clear();
        self.sorted_for.extend_from_slice(order);
    }

    /// Rasterises one triangle (sub-pixel vertices, counter-clockwise in
    /// the image) with integer edge functions and a top-left fill rule: its
    /// pixels take class `cls` and one more layer.
    fn fill_triangle(&mut self, p: [[i64; 2]; 3], cls: u8) {
        let (sw, sh) = (self.sw as i64, self.sh as i64);
        let min_x = p.iter().map(|q| q[0]).min().unwrap_or(0);
        let max_x = p.iter().map(|q| q[0]).max().unwrap_or(0);
        let min_y = p.iter().map(|q| q[1]).min().unwrap_or(0);
        let max_y = p.iter().map(|q| q[1]).max().unwrap_or(0);
        // Pixels whose centre (x * SUB + SUB / 2) may be inside.
        let x0 = ((min_x - SUB / 2).div_euclid(SUB)).max(0);
        let x1 = ((max_x - SUB / 2).div_euclid(SUB) + 1).min(sw - 1);
        let y0 = ((min_y - SUB / 2).div_euclid(SUB)).max(0);
        let y1 = ((max_y - SUB / 2).div_euclid(SUB) + 1).min(sh - 1);
        if x0 > x1 || y0 > y1 {
            return;
        }
        let edges = [(p[1], p[2]), (p[2], p[0]), (p[0], p[1])];
        let bias = edges.map(|(a, b)| if owns(a, b) { 0 } else { -1 });
        let step_x = edges.map(|(a, b)| -(b[1] - a[1]) * SUB);
        let step_y = edges.map(|(a, b)| (b[0] - a[0]) * SUB);
        let start = [x0 * SUB + SUB / 2, y0 * SUB + SUB / 2];
        let mut row = [0i64; 3];
        for e in 0..3 {
            row[e] = edge(edges[e].0, edges[e].1, start) + bias[e];
        }
        for y in y0..=y1 {
            let mut w = row;
            let base = (y * sw) as usize;
            for x in x0..=x1 {
                if (w[0] | w[1] | w[2]) >= 0 {
                    let i = base + x as usize;
                    self.class[i] = cls;
                    self.count[i] = self.count[i].saturating_add(1);
                }
                for e in 0..3 {
                    w[e] += step_x[e];
                }
            }
            for e in 0..3 {
                row[e] += step_y[e];
            }
        }
    }

    /// Draws the capsules at output resolution, far to near, with a depth
    /// buffer for their interiors and coverage-blended (anti-aliased) rims.
    fn draw_capsules(&mut self, capsules: &[Capsule], out: &mut [u8]) {
        if capsules.is_empty() {
            return;
        }
        self.depth.fill(f32::INFINITY);
        self.order_capsules(capsules);
        let order = std::mem::take(&mut self.order);
        for &(_, k, a, b) in &order {
            let cap = &capsules[k];
            let s = self.ss as f32;
            let p = ProjectedCapsule::new(cap, a, b, (self.fx / s, self.cx / s, self.cy / s));
            self.draw_capsule(&p, out);
        }
        self.order = order;
    }

    /// Puts the capsules' ends in camera coordinates, clipped to the near
    /// plane, into `self.order`, far first (so that rims blend over what
    /// lies behind them).
    fn order_capsules(&mut self, capsules: &[Capsule]) {
        self.order.clear();
        for (k, cap) in capsules.iter().enumerate() {
            let mut a = self.to_camera(cap.a.map(|v| v as f32));
            let mut b = self.to_camera(cap.b.map(|v| v as f32));
            if a[2] < NEAR && b[2] < NEAR {
                continue;
            }
            if a[2] < NEAR || b[2] < NEAR {
                let (lo, hi) = if a[2] < NEAR {
                    (&mut a, b)
                } else {
                    (&mut b, a)
                };
                let t = (NEAR - hi[2]) / (lo[2] - hi[2]);
                for i in 0..3 {
                    lo[i] = hi[i] + t * (lo[i] - hi[i]);
                }
            }
            self.order.push((a[2] + b[2], k, a, b));
        }
        self.order
            .sort_by(|p, q| q.0.total_cmp(&p.0).then(p.1.cmp(&q.1)));
    }

    /// Draws one projected capsule over `out` (at the output resolution),
    /// depth tested; its anti-aliased rim blends without writing depth.
    fn draw_capsule(&mut self, p: &ProjectedCapsule, out: &mut [u8]) {
        let (w, h) = (self.w, self.h);
        let big = p.big;
        let x0 = ((p.pa[0] - big).min(p.pb[0] - big).floor().max(0.0)) as usize;
        let x1 = (p.pa[0] + big)
            .max(p.pb[0] + big)
            .ceil()
            .min(w as f32 - 1.0);
        let y0 = ((p.pa[1] - big).min(p.pb[1] - big).floor().max(0.0)) as usize;
        let y1 = (p.pa[1] + big)
            .max(p.pb[1] + big)
            .ceil()
            .min(h as f32 - 1.0);
        if x1 < x0 as f32 || y1 < y0 as f32 {
            return;
        }
        for y in y0..=y1 as usize {
            let py = y as f32 + 0.5;
            let Some((lo, hi)) = p.row_span(py, x0, x1) else {
                continue;
            };
            for x in lo..=hi {
                let Some((z, shade, cov)) = p.pixel(x as f32 + 0.5, py) else {
                    continue;
                };
                let i = y * w + x;
                if z >= self.depth[i] {
                    continue;
                }
                let o = &mut out[i * 3..i * 3 + 3];
                if cov >= 1.0 {
                    self.depth[i] = z;
                    for (o, &col) in o.iter_mut().zip(&p.col) {
                        *o = (col * shade) as u8;
                    }
                } else {
                    for (o, &col) in o.iter_mut().zip(&p.col) {
                        *o = (*o as f32 * (1.0 - cov) + col * shade * cov) as u8;
                    }
                }
            }
        }
    }

    fn downsample(&self, out: &mut [u8]) {
        match self.ss {
            1 => {
                for (o, c) in out.chunks_exact_mut(3).zip(&self.colour) {
                    o.copy_from_slice(c);
                }
            }
            2 => self.box_filter::<2>(out),
            3 => self.box_filter::<3>(out),
            _ => self.box_filter::<4>(out),
        }
    }

    fn box_filter<const S: usize>(&self, out: &mut [u8]) {
        let n = (S * S) as u32;
        for y in 0..self.h {
            for x in 0..self.w {
                let mut acc = [0u32; 3];
                for dy in 0..S {
                    let row = (y * S + dy) * self.sw + x * S;
                    for c in &self.colour[row..row + S] {
                        acc[0] += c[0] as u32;
                        acc[1] += c[1] as u32;
                        acc[2] += c[2] as u32;
                    }
                }
                let o = (y * self.w + x) * 3;
                out[o] = ((acc[0] + n / 2) / n) as u8;
                out[o + 1] = ((acc[1] + n / 2) / n) as u8;
                out[o + 2] = ((acc[2] + n / 2) / n) as u8;
            }
        }
    }
}

#[inline]
fn orient(a: [i64; 2], b: [i64; 2], c: [i64; 2]) -> i64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

#[inline]
fn edge(a: [i64; 2], b: [i64; 2], p: [i64; 2]) -> i64 {
    orient(a, b, p)
}

/// Whether an edge owns the pixel centres lying exactly on it. Exactly one
/// of `a -> b` and `b -> a` does, so a pixel on an edge shared by two
/// triangles of one sheet is drawn once.
#[inline]
fn owns(a: [i64; 2], b: [i64; 2]) -> bool {
    let dy = b[1] - a[1];
    dy > 0 || (dy == 0 && b[0] - a[0] < 0)
}
