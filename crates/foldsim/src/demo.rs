//! The demonstrator: the human teacher's motion for each subtask, planned
//! from the cloth's current state and turned into joint angles by IK.

use std::sync::Arc;

use nextage::nalgebra::Point3;
use nextage::{Arm, ArmAngles, IkOptions, IkTarget, NamedPose, Nextage, ARM_DOF, DUAL_ARM_DOF};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::cell::FoldLine;
use crate::cloth::Cloth;
use crate::error::{Error, Result};
use crate::shirt::ShirtPosition;
use crate::subtask::Subtask;
use crate::world::WorldConfig;

/// Durations of the eight phases of a demonstration, in steps between
/// phase boundaries. They sum to the behaviour phase's length minus one:
/// the first step is the home pose and each phase ends where the next
/// starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhaseSteps {
    /// Home to above the grasp point (joint-space, minimum jerk).
    pub approach: usize,
    /// Down to the cloth.
    pub descend: usize,
    /// Close the gripper and settle.
    pub close: usize,
    /// The fold arc, up and over to above the release point.
    pub fold: usize,
    /// Down onto the cloth.
    pub lower: usize,
    /// Open the gripper and settle.
    pub release: usize,
    /// Up off the cloth.
    pub lift: usize,
    /// Back to the home pose (joint-space, minimum jerk).
    pub retreat: usize,
}

impl Default for PhaseSteps {
    /// 27 + 12 + 6 + 40 + 8 + 6 + 10 + 22 = 131 (132 steps).
    fn default() -> Self {
        PhaseSteps {
            approach: 27,
            descend: 12,
            close: 6,
            fold: 40,
            lower: 8,
            release: 6,
            lift: 10,
            retreat: 22,
        }
    }
}

impl PhaseSteps {
    /// The durations in phase order.
    pub fn to_array(&self) -> [usize; 8] {
        [
            self.approach,
            self.descend,
            self.close,
            self.fold,
            self.lower,
            self.release,
            self.lift,
            self.retreat,
        ]
    }

    /// Durations from an array in phase order.
    pub fn from_array(a: [usize; 8]) -> PhaseSteps {
        PhaseSteps {
            approach: a[0],
            descend: a[1],
            close: a[2],
            fold: a[3],
            lower: a[4],
            release: a[5],
            lift: a[6],
            retreat: a[7],
        }
    }

    /// Sum of the durations.
    pub fn total(&self) -> usize {
        self.to_array().iter().sum()
    }

    /// The phase boundaries: step 0, then the last step of each phase.
    pub fn boundaries(&self) -> [usize; 9] {
        let mut b = [0; 9];
        for (k, d) in self.to_array().iter().enumerate() {
            b[k + 1] = b[k] + d;
        }
        b
    }
}

/// Human-like variation of the demonstrations (uniform, seeded).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JitterConfig {
    /// Grasp and release points move by up to this much along x and y (m).
    /// Default 0.003.
    pub position: f64,
    /// Approach, arc and lift heights vary by up to this much (m). Default
    /// 0.008.
    pub height: f64,
    /// Each phase's duration varies by up to this many steps (the total is
    /// kept). Default 2.
    pub timing: usize,
    /// Corrective approaches (in the spirit of DART, Laskey et al. 2017):
    /// the pre-grasp point above the cloth moves by up to this much along
    /// x and y (m), so that the arm arrives off target and the descent
    /// corrects onto the (jittered) grasp point. The recorded frames then
    /// show the arm away from where it grasps, and what comes next
    /// depends on the cloth, not on where the arm already is. Default 0
    /// (straight down, as before it existed).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub approach: f64,
}

/// Whether `v` is exactly 0 (a setting left at 0 is written as before it
/// existed, so the keys of cached stages stay valid).
fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl Default for JitterConfig {
    fn default() -> Self {
        JitterConfig {
            position: 0.003,
            height: 0.008,
            timing: 2,
            approach: 0.0,
        }
    }
}

/// How the demonstrator moves.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoConfig {
    /// Steps of the behaviour phase. Default 132.
    pub behaviour_steps: usize,
    /// Nominal phase durations; they must sum to `behaviour_steps - 1`.
    pub phases: PhaseSteps,
    /// Height of the pre-grasp point above the cloth (m). Default 0.06.
    pub approach_height: f64,
    /// Height of the fold arc's bump above the straight grasp-release line
    /// (m). Default 0.07.
    pub fold_height: f64,
    /// The arc ends this far above the release height (m); the lower phase
    /// covers the rest. Default 0.015.
    pub lower_height: f64,
    /// How far the tool rises after releasing (m). Default 0.05.
    pub lift_height: f64,
    /// Tool point height above the cloth surface when closing (m). Default
    /// 0.003.
    pub grasp_clearance: f64,
    /// Steps over which a gripper command ramps between 0 and 1. Default 3.
    pub gripper_ramp: usize,
    /// Sleeve grasps lie this far inside the sleeve's outer edge (m).
    /// Default 0.01.
    pub sleeve_inset: f64,
    /// Hem grasps lie `[from the body side, from the hem]` inside the
    /// corner (m). Default `[0.025, 0.01]`.
    pub hem_inset: [f64; 2],
    /// Half-folds (D, E) grasp this far from the centre line (m) and
    /// release as far on the other side. Default 0.04.
    pub half_fold_offset: f64,
    /// ... but no closer than this (m), when the side margin leaves less.
    /// Default 0.015.
    pub half_fold_min_offset: f64,
    /// Half-fold releases stay this far inside the cell's side margin (m),
    /// leaving room for jitter. Default 0.006.
    pub side_clearance: f64,
    /// The variation added to seeded demonstrations.
    pub jitter: JitterConfig,
}

impl Default for DemoConfig {
    fn default() -> Self {
        DemoConfig {
            behaviour_steps: 132,
            phases: PhaseSteps::default(),
            approach_height: 0.06,
            fold_height: 0.07,
            lower_height: 0.015,
            lift_height: 0.05,
            grasp_clearance: 0.003,
            gripper_ramp: 3,
            sleeve_inset: 0.01,
            hem_inset: [0.025, 0.01],
            half_fold_offset: 0.04,
            half_fold_min_offset: 0.015,
            side_clearance: 0.006,
            jitter: JitterConfig::default(),
        }
    }
}

impl DemoConfig {
    fn min_phases(&self) -> [usize; 8] {
        let g = self.gripper_ramp + 1;
        [4, 3, g, 8, 2, g, 2, 4]
    }

    /// Checks every value.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the setting.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, reason: String| {
            Err(Error::InvalidConfig {
                what: format!("demo.{what}"),
                reason,
            })
        };
        if self.gripper_ramp == 0 {
            return bad("gripper_ramp", "must be at least 1 step".into());
        }
        if self.phases.total() + 1 != self.behaviour_steps {
            return bad(
                "phases",
                format!(
                    "durations sum to {} but a behaviour phase of {} steps needs {}",
                    self.phases.total(),
                    self.behaviour_steps,
                    self.behaviour_steps.saturating_sub(1)
                ),
            );
        }
        for (k, (d, m)) in self
            .phases
            .to_array()
            .iter()
            .zip(self.min_phases())
            .enumerate()
        {
            if *d < m {
                return bad(
                    "phases",
                    format!("phase {k} lasts {d} steps; it needs at least {m}"),
                );
            }
        }
        let lengths = [
            ("approach_height", self.approach_height),
            ("fold_height", self.fold_height),
            ("lift_height", self.lift_height),
            ("half_fold_offset", self.half_fold_offset),
            ("half_fold_min_offset", self.half_fold_min_offset),
        ];
        for (name, v) in lengths {
            if !(v.is_finite() && v > 0.0 && v < 0.3) {
                return bad(name, format!("{v} m must be in (0, 0.3)"));
            }
        }
        let non_negative = [
            ("lower_height", self.lower_height),
            ("grasp_clearance", self.grasp_clearance),
            ("sleeve_inset", self.sleeve_inset),
            ("hem_inset[0]", self.hem_inset[0]),
            ("hem_inset[1]", self.hem_inset[1]),
            ("side_clearance", self.side_clearance),
            ("jitter.position", self.jitter.position),
            ("jitter.height", self.jitter.height),
            ("jitter.approach", self.jitter.approach),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && (0.0..0.1).contains(&v)) {
                return bad(name, format!("{v} m must be in [0, 0.1)"));
            }
        }
        if self.half_fold_min_offset > self.half_fold_offset {
            return bad(
                "half_fold_min_offset",
                "must not exceed half_fold_offset".into(),
            );
        }
        if self.jitter.height >= self.approach_height.min(self.lift_height) {
            return bad(
                "jitter.height",
                "must be below the approach and lift heights".into(),
            );
        }
        Ok(())
    }
}

/// One arm's grasp and release points (m, WAIST x-y).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlannedGrasp {
    /// The arm.
    #[serde(with = "crate::serde_arm")]
    pub arm: Arm,
    /// Where it grasps.
    pub grasp: [f64; 2],
    /// Where it lets go.
    pub release: [f64; 2],
}

impl PlannedGrasp {
    /// The fold line this grasp alone makes: the bisector of grasp and
    /// release.
    pub fn line(&self) -> Option<FoldLine> {
        FoldLine::bisector(self.grasp, self.release, 1e-9)
    }
}

/// Where a subtask grasps and releases, and the fold that makes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FoldPlan {
    /// The subtask.
    pub subtask: Subtask,
    /// One entry per moving arm, right first.
    pub grasps: Vec<PlannedGrasp>,
    /// The intended fold line.
    pub line: FoldLine,
}

/// A planned demonstration: one behaviour phase of joint angles and
/// gripper commands.
#[derive(Debug, Clone, PartialEq)]
pub struct Demonstration {
    /// The subtask.
    pub subtask: Subtask,
    /// The seed of its variation (`None`: the nominal motion).
    pub seed: Option<u64>,
    /// Grasps as computed from the cloth, before any jitter.
    pub nominal: FoldPlan,
    /// Grasps actually used (with jitter).
    pub grasps: Vec<PlannedGrasp>,
    /// Phase durations actually used.
    pub phases: PhaseSteps,
    /// Joint angles per step (rad; RARM 0-5 then LARM 0-5).
    pub joints: Vec<[f64; DUAL_ARM_DOF]>,
    /// Gripper commands per step (`[right, left]`, 0 open to 1 closed).
    pub grippers: Vec<[f64; 2]>,
    /// Tool points per step from forward kinematics (m, WAIST; `[right,
    /// left]`).
    pub tool_points: Vec<[[f64; 3]; 2]>,
}

impl Demonstration {
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.joints.len()
    }

    /// Whether it has no steps (never, for a planned demonstration).
    pub fn is_empty(&self) -> bool {
        self.joints.is_empty()
    }

    /// Largest change of any joint between two consecutive steps (rad).
    pub fn max_joint_step(&self) -> f64 {
        self.joints
            .windows(2)
            .flat_map(|w| w[0].iter().zip(&w[1]).map(|(a, b)| (a - b).abs()))
            .fold(0.0, f64::max)
    }
}

/// Minimum-jerk timing: 0 at 0, 1 at 1, zero velocity and acceleration at
/// both ends.
pub fn min_jerk(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}

fn lerp3(a: [f64; 3], b: [f64; 3], s: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * s,
        a[1] + (b[1] - a[1]) * s,
        a[2] + (b[2] - a[2]) * s,
    ]
}

fn add(a: [f64; 2], b: [f64; 2], k: f64) -> [f64; 2] {
    [a[0] + k * b[0], a[1] + k * b[1]]
}

fn unit(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    let d = [b[0] - a[0], b[1] - a[1]];
    let n = d[0].hypot(d[1]).max(1e-12);
    [d[0] / n, d[1] / n]
}

/// Least distance (m) between the two landmarks a fold line is drawn
/// through.
const MIN_LANDMARK_SPAN: f64 = 0.01;

/// The error for a plan of `subtask` whose landmarks coincide.
fn degenerate(subtask: Subtask) -> Error {
    Error::InvalidConfig {
        what: "cloth".into(),
        reason: format!("landmarks for subtask {subtask} coincide; the cloth is degenerate"),
    }
}

/// The fold line through landmarks `a` and `b` of `cloth`, its normal
/// toward landmark `toward`. A line through two landmarks needs them well
/// apart: after an unexpected fold they may lie (nearly) on top of each
/// other, an error for `subtask`'s plan.
fn line_through(
    cloth: &Cloth,
    subtask: Subtask,
    [a, b]: [usize; 2],
    toward: usize,
) -> Result<FoldLine> {
    let p = cloth.positions();
    let (pa, pb) = (p[a], p[b]);
    if (pa[0] - pb[0]).hypot(pa[1] - pb[1]) < MIN_LANDMARK_SPAN {
        return Err(degenerate(subtask));
    }
    FoldLine::through(pa, pb, p[toward]).ok_or_else(|| degenerate(subtask))
}

/// The home pose's 12 arm angles (the Nextage initial pose).
pub fn home_joints() -> [f64; DUAL_ARM_DOF] {
    NamedPose::Initial.joints().arms()
}

/// The demonstrator for one cell.
#[derive(Debug, Clone)]
pub struct Demonstrator {
    robot: Arc<Nextage>,
    config: WorldConfig,
    ik: IkOptions,
    home: [f64; DUAL_ARM_DOF],
}

/// One moving arm's jittered plan of a subtask.
struct ArmPlan {
    arm: Arm,
    g: [f64; 2],
    r: [f64; 2],
    /// Approach, fold and lift heights (m).
    heights: [f64; 3],
    pre_offset: [f64; 2],
}

/// Joints and grippers of a demonstration being planned.
struct ArmTrack {
    joints: Vec<[f64; DUAL_ARM_DOF]>,
    grippers: Vec<[f64; 2]>,
}

/// The Cartesian waypoints of one arm's fold.
struct ArmPath {
    pre: [f64; 3],
    grasp: [f64; 3],
    arc_end: [f64; 3],
    release: [f64; 3],
    lifted: [f64; 3],
    fold_height: f64,
}

impl ArmPath {
    /// The tool target at step `t`, given the phase boundaries `b`.
    fn at(&self, t: usize, b: &[usize]) -> [f64; 3] {
        let phase = (1..8).rev().find(|&k| t >= b[k]).unwrap_or(1);
        let tau = |k: usize| {
            if b[k + 1] > b[k] {
                (t - b[k]) as f64 / (b[k + 1] - b[k]) as f64
            } else {
                1.0
            }
        };
        match phase {
            1 => lerp3(self.pre, self.grasp, min_jerk(tau(1))),
            2 => self.grasp,
            3 => {
                let s = min_jerk(tau(3));
                let mut p = lerp3(self.grasp, self.arc_end, s);
                p[2] += self.fold_height * (std::f64::consts::PI * s).sin();
                p
            }
            4 => lerp3(self.arc_end, self.release, min_jerk(tau(4))),
            5 => self.release,
            6 => lerp3(self.release, self.lifted, min_jerk(tau(6))),
            _ => self.lifted,
        }
    }
}

impl Demonstrator {
    /// A demonstrator for the cell described by `config`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a bad configuration.
    pub fn new(robot: Arc<Nextage>, config: &WorldConfig) -> Result<Demonstrator> {
        config.validate()?;
        Ok(Demonstrator {
            robot,
            config: config.clone(),
            ik: IkOptions::default(),
            home: home_joints(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &WorldConfig {
        &self.config
    }

    /// The kinematic model.
    pub fn robot(&self) -> &Arc<Nextage> {
        &self.robot
    }

    /// Grasp and release points for `subtask` read from the cloth's
    /// current state (its landmark particles), without variation:
    ///
    /// * A/B: the fold line is the sleeve's seam (through its two
    ///   ends); the arm grasps the middle of the sleeve's outer edge,
    ///   `sleeve_inset` inside it, and releases at its mirror image.
    /// * C: the fold line joins the body's side points halfway up; each
    ///   arm grasps near its hem corner (`hem_inset`) and releases at the
    ///   mirror image.
    /// * D/E: the fold line is the body's centre line (body centre to
    ///   collar); the arm grasps `half_fold_offset` to its side of it,
    ///   halfway along the cloth's current extent, and releases as far on
    ///   the other side, closer where the side margin needs it.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] when the two landmarks of the fold line lie
    /// within 1 cm of each other (an earlier fold laid one onto the other).
    pub fn fold_plan(&self, subtask: Subtask, cloth: &Cloth) -> Result<FoldPlan> {
        let lm = cloth.landmarks();
        let (grasps, line) = match subtask {
            Subtask::A => {
                self.sleeve_plan(cloth, subtask, Arm::Left, lm.left_seam, lm.left_sleeve_tip)?
            }
            Subtask::B => self.sleeve_plan(
                cloth,
                subtask,
                Arm::Right,
                lm.right_seam,
                lm.right_sleeve_tip,
            )?,
            Subtask::C => self.hem_plan(cloth)?,
            Subtask::D | Subtask::E => self.half_fold_plan(cloth, subtask)?,
        };
        Ok(FoldPlan {
            subtask,
            grasps,
            line,
        })
    }

    /// A or B: the fold line through the sleeve's `seam`; `arm` grasps
    /// `sleeve_inset` inside the sleeve's `tip` and releases at its mirror
    /// image.
    fn sleeve_plan(
        &self,
        cloth: &Cloth,
        subtask: Subtask,
        arm: Arm,
        seam: [usize; 2],
        tip: usize,
    ) -> Result<(Vec<PlannedGrasp>, FoldLine)> {
        let line = line_through(cloth, subtask, seam, cloth.landmarks().centre)?;
        let g = add(
            cloth.positions()[tip],
            line.normal,
            self.config.demo.sleeve_inset,
        );
        let grasp = PlannedGrasp {
            arm,
            grasp: g,
            release: line.reflect(g),
        };
        Ok((vec![grasp], line))
    }

    /// C: the fold line through the body's side points halfway up; each
    /// arm grasps near its hem corner (`hem_inset`) and releases at the
    /// mirror image.
    fn hem_plan(&self, cloth: &Cloth) -> Result<(Vec<PlannedGrasp>, FoldLine)> {
        let lm = cloth.landmarks();
        let p = |i: usize| cloth.positions()[i];
        let inset = self.config.demo.hem_inset;
        let line = line_through(cloth, Subtask::C, [lm.mid_left, lm.mid_right], lm.collar)?;
        let corner = |arm: Arm, a: usize, b: usize| {
            let across = unit(p(a), p(b));
            let g = add(add(p(a), across, inset[0]), line.normal, inset[1]);
            PlannedGrasp {
                arm,
                grasp: g,
                release: line.reflect(g),
            }
        };
        let grasps = vec![
            corner(Arm::Right, lm.hem_right, lm.hem_left),
            corner(Arm::Left, lm.hem_left, lm.hem_right),
        ];
        Ok((grasps, line))
    }

    /// D or E: the fold line is the body's centre line (body centre to
    /// collar); the arm grasps `half_fold_offset` to its side of it,
    /// halfway along the cloth's current extent, and releases as far on the
    /// other side, closer where the side margin needs it.
    fn half_fold_plan(
        &self,
        cloth: &Cloth,
        subtask: Subtask,
    ) -> Result<(Vec<PlannedGrasp>, FoldLine)> {
        let lm = cloth.landmarks();
        let d = &self.config.demo;
        let c = cloth.positions()[lm.centre];
        let collar = cloth.positions()[lm.collar];
        let axis = unit(c, collar);
        if (collar[0] - c[0]).hypot(collar[1] - c[1]) < MIN_LANDMARK_SPAN {
            return Err(degenerate(subtask));
        }
        let left = [-axis[1], axis[0]];
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for q in cloth.positions() {
            let s = (q[0] - c[0]) * axis[0] + (q[1] - c[1]) * axis[1];
            lo = lo.min(s);
            hi = hi.max(s);
        }
        let base = add(c, axis, 0.5 * (lo + hi));
        let m = self.config.cell.side_margin - d.side_clearance;
        let ly = left[1].max(1e-6);
        let (arm, sign, room) = if subtask == Subtask::D {
            // Left arm, releasing on the right: base.y - a * ly >= -m.
            (Arm::Left, 1.0, (base[1] + m) / ly)
        } else {
            // Right arm, releasing on the left: base.y + a * ly <= m.
            (Arm::Right, -1.0, (m - base[1]) / ly)
        };
        let a = d.half_fold_offset.min(room).max(d.half_fold_min_offset);
        let g = add(base, left, sign * a);
        let r = add(base, left, -sign * a);
        let line = FoldLine::bisector(g, r, 1e-9).ok_or_else(|| degenerate(subtask))?;
        let grasp = PlannedGrasp {
            arm,
            grasp: g,
            release: r,
        };
        Ok((vec![grasp], line))
    }

    fn out_of_reach(
        &self,
        cloth: &Cloth,
        subtask: Subtask,
        arm: Arm,
        what: String,
        point: [f64; 3],
        reason: String,
    ) -> Error {
        let pos = cloth.position();
        Error::OutOfReach {
            position: pos.label.clone(),
            x: pos.x,
            y: pos.y,
            subtask,
            arm,
            what,
            point,
            reason,
        }
    }

    fn solve(
        &self,
        arm: Arm,
        p: [f64; 3],
        seed: &ArmAngles,
    ) -> std::result::Result<ArmAngles, String> {
        let target = IkTarget::pointing_down(Point3::new(p[0], p[1], p[2]));
        let r = self
            .robot
            .solve_ik(arm, &target, seed, 0.0, &self.ik)
            .map_err(|e| e.to_string())?;
        let r = if r.converged {
            r
        } else {
            let reach = self
                .robot
                .reachability(arm, &target, Some(seed), 0.0, &self.ik)
                .map_err(|e| e.to_string())?;
            if !reach.best.converged {
                return Err(format!(
                    "inverse kinematics did not converge (position error {:.4} m)",
                    reach.best.position_error
                ));
            }
            reach.best
        };
        r.q_array()
            .ok_or_else(|| "inverse kinematics returned the wrong joint count".to_owned())
    }

    fn jitter_phases(&self, rng: &mut Option<ChaCha8Rng>) -> PhaseSteps {
        let d = &self.config.demo;
        let Some(rng) = rng.as_mut() else {
            return d.phases;
        };
        let mins = d.min_phases();
        let amp = d.jitter.timing as i64;
        let mut a = d.phases.to_array().map(|v| v as i64);
        for (k, v) in a.iter_mut().enumerate() {
            let j = if amp > 0 {
                rng.random_range(-amp..=amp)
            } else {
                0
            };
            *v = (*v + j).max(mins[k] as i64);
        }
        let target = d.phases.total() as i64;
        let mut diff = target - a.iter().sum::<i64>();
        let adjustable = [3usize, 7, 0, 1, 6];
        let mut k = 0;
        let mut guard = 0;
        while diff != 0 && guard < 10_000 {
            let i = adjustable[k % adjustable.len()];
            if diff > 0 {
                a[i] += 1;
                diff -= 1;
            } else if a[i] > mins[i] as i64 {
                a[i] -= 1;
                diff += 1;
            }
            k += 1;
            guard += 1;
        }
        PhaseSteps::from_array(a.map(|v| v as usize))
    }

    /// Plans the demonstration of `subtask` from the cloth's current state:
    /// home -> pre-grasp -> descend -> close -> fold arc -> lower -> release
    /// -> lift -> home, with minimum-jerk timing, IK at every step (tool
    /// pointing straight down) and, for `Some(seed)`, seeded jitter of the
    /// waypoints, heights and phase timing. The arm that does not take part
    /// stays at home with its gripper open. Step 0 and the last step are
    /// the home pose.
    ///
    /// # Errors
    /// [`Error::OutOfReach`] when a step cannot be reached by IK.
    pub fn plan(
        &self,
        subtask: Subtask,
        cloth: &Cloth,
        seed: Option<u64>,
    ) -> Result<Demonstration> {
        let nominal = self.fold_plan(subtask, cloth)?;
        let d = self.config.demo;
        let cell = &self.config.cell;
        let mut rng = seed.map(ChaCha8Rng::seed_from_u64);
        let phases = self.jitter_phases(&mut rng);
        let n = d.behaviour_steps;
        let mut track = ArmTrack {
            joints: vec![self.home; n],
            grippers: vec![[0.0; 2]; n],
        };
        let release_z = cell.table_top_z
            + d.grasp_clearance
            + cell.cloth_thickness * (2 * cloth.levels() + 1) as f64;
        let (grasps, plans) = self.jitter_grasps(&nominal, &mut rng);
        for ap in &plans {
            self.plan_arm(
                ap,
                subtask,
                cloth,
                &phases.boundaries(),
                release_z,
                &mut track,
            )?;
        }
        let mut tool_points = Vec::with_capacity(n);
        for q in &track.joints {
            let tp = self.robot.tool_points(q)?;
            tool_points.push([[tp[0].x, tp[0].y, tp[0].z], [tp[1].x, tp[1].y, tp[1].z]]);
        }
        Ok(Demonstration {
            subtask,
            seed,
            nominal,
            grasps,
            phases,
            joints: track.joints,
            grippers: track.grippers,
            tool_points,
        })
    }

    /// The jittered grasp and release points and heights of each grasp of
    /// `nominal`, drawn from `rng` (none: the nominal ones) in a fixed
    /// order: per grasp the grasp point, the release point, the approach
    /// and fold heights, the lift height (and one unused draw), the
    /// pre-grasp offset.
    fn jitter_grasps(
        &self,
        nominal: &FoldPlan,
        rng: &mut Option<ChaCha8Rng>,
    ) -> (Vec<PlannedGrasp>, Vec<ArmPlan>) {
        let d = self.config.demo;
        let jit = d.jitter;
        let mut rand2 = |amp: f64| -> [f64; 2] {
            match rng.as_mut() {
                Some(r) if amp > 0.0 => [r.random_range(-amp..=amp), r.random_range(-amp..=amp)],
                _ => [0.0; 2],
            }
        };
        let mut grasps = Vec::with_capacity(nominal.grasps.len());
        let mut plans = Vec::with_capacity(nominal.grasps.len());
        for pg in &nominal.grasps {
            let jg = rand2(jit.position);
            let jr = rand2(jit.position);
            let jh = rand2(jit.height);
            let jl = rand2(jit.height);
            let pre_offset = rand2(jit.approach);
            let g = [pg.grasp[0] + jg[0], pg.grasp[1] + jg[1]];
            let r = [pg.release[0] + jr[0], pg.release[1] + jr[1]];
            grasps.push(PlannedGrasp {
                arm: pg.arm,
                grasp: g,
                release: r,
            });
            plans.push(ArmPlan {
                arm: pg.arm,
                g,
                r,
                heights: [
                    d.approach_height + jh[0],
                    d.fold_height + jh[1],
                    d.lift_height + jl[0],
                ],
                pre_offset,
            });
        }
        (grasps, plans)
    }

    /// Writes one moving arm's part of the demonstration into `track`: its
    /// joints at every step (home -> pre-grasp in joint space, the Cartesian
    /// part by IK, lift -> home in joint space) and its gripper.
    fn plan_arm(
        &self,
        ap: &ArmPlan,
        subtask: Subtask,
        cloth: &Cloth,
        b: &[usize],
        release_z: f64,
        track: &mut ArmTrack,
    ) -> Result<()> {
        let d = self.config.demo;
        let cell = &self.config.cell;
        let arm = ap.arm;
        let off = arm.index() * ARM_DOF;
        let surface = cloth
            .surface_height(ap.g, 0.01, cell.cloth_thickness)
            .unwrap_or(cell.cloth_thickness);
        let grasp_z = cell.table_top_z + surface + d.grasp_clearance;
        let [h_approach, h_fold, h_lift] = ap.heights;
        let path = ArmPath {
            pre: [
                ap.g[0] + ap.pre_offset[0],
                ap.g[1] + ap.pre_offset[1],
                grasp_z + h_approach,
            ],
            grasp: [ap.g[0], ap.g[1], grasp_z],
            arc_end: [ap.r[0], ap.r[1], release_z + d.lower_height],
            release: [ap.r[0], ap.r[1], release_z],
            lifted: [ap.r[0], ap.r[1], release_z + h_lift],
            fold_height: h_fold,
        };
        let mut home_arm = [0.0; ARM_DOF];
        home_arm.copy_from_slice(&self.home[off..off + ARM_DOF]);
        let reach_err = |what: String, p: [f64; 3], reason: String| {
            self.out_of_reach(cloth, subtask, arm, what, p, reason)
        };
        let q_pre = self
            .solve(arm, path.pre, &home_arm)
            .map_err(|e| reach_err("pre-grasp".into(), path.pre, e))?;
        let q_lift = self.cartesian_part(arm, &path, b, q_pre, &mut track.joints, &reach_err)?;
        let joints = &mut track.joints;
        let n = joints.len();
        for (t, row) in joints.iter_mut().enumerate().take(b[1] + 1) {
            let s = min_jerk(t as f64 / b[1].max(1) as f64);
            for k in 0..ARM_DOF {
                row[off + k] = home_arm[k] + (q_pre[k] - home_arm[k]) * s;
            }
        }
        for (t, row) in joints.iter_mut().enumerate().skip(b[7]) {
            let s = min_jerk((t - b[7]) as f64 / (n - 1 - b[7]).max(1) as f64);
            for k in 0..ARM_DOF {
                row[off + k] = q_lift[k] + (home_arm[k] - q_lift[k]) * s;
            }
        }
        // Exactly home at the end, whatever the rounding.
        joints[n - 1][off..off + ARM_DOF].copy_from_slice(&home_arm);
        let ramp = d.gripper_ramp as f64;
        for (t, g) in track.grippers.iter_mut().enumerate() {
            let v = if t < b[2] {
                0.0
            } else if t < b[5] {
                ((t - b[2]) as f64 / ramp).min(1.0)
            } else {
                1.0 - ((t - b[5]) as f64 / ramp).min(1.0)
            };
            g[arm.index()] = v;
        }
        Ok(())
    }

    /// The Cartesian part of an arm's path, steps `b[1] ..= b[7]`: descend,
    /// close, fold arc, lower, release, lift, each step solved by IK from the
    /// previous one (from `q_pre` first). Returns the lifted pose.
    fn cartesian_part(
        &self,
        arm: Arm,
        path: &ArmPath,
        b: &[usize],
        q_pre: ArmAngles,
        joints: &mut [[f64; DUAL_ARM_DOF]],
        reach_err: &dyn Fn(String, [f64; 3], String) -> Error,
    ) -> Result<ArmAngles> {
        let off = arm.index() * ARM_DOF;
        let mut seed_q = q_pre;
        for (t, row) in joints.iter_mut().enumerate().take(b[7] + 1).skip(b[1]) {
            let target = path.at(t, b);
            let q = self
                .solve(arm, target, &seed_q)
                .map_err(|e| reach_err(format!("step {t}"), target, e))?;
            let jump = q
                .iter()
                .zip(&seed_q)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            if t > b[1] && jump > 0.3 {
                return Err(reach_err(
                    format!("step {t}"),
                    target,
                    format!("the IK solution jumps by {jump:.2} rad from the previous step"),
                ));
            }
            row[off..off + ARM_DOF].copy_from_slice(&q);
            seed_q = q;
        }
        Ok(seed_q)
    }

    /// Checks that the demonstrator can work with the shirt at `position`:
    /// the flat shirt lies on the table, and the nominal demonstrations of
    /// every subtask in the orders the task uses (A-B-C-D and B-A-C-E, each
    /// from the cloth the previous folds leave) are reachable by IK, keep
    /// every tool point of the moving arms inside the reach box and each
    /// arm on its own side.
    ///
    /// # Errors
    /// [`Error::InvalidPosition`] for a shirt off the table and
    /// [`Error::OutOfReach`] naming the subtask, arm and waypoint.
    pub fn check_position(&self, position: &ShirtPosition) -> Result<()> {
        let cloth = Cloth::new(&self.config.shirt, position)?;
        let cell = &self.config.cell;
        if let Some(p) = cloth.positions().iter().find(|p| !cell.on_table(**p)) {
            return Err(Error::InvalidPosition {
                position: position.label.clone(),
                reason: format!(
                    "the shirt does not lie on the table: a particle is at ({:.3}, {:.3}) m, \
                     the table spans x {:?}, y {:?} m",
                    p[0], p[1], cell.table_x, cell.table_y
                ),
            });
        }
        for chain in [
            [Subtask::A, Subtask::B, Subtask::C, Subtask::D],
            [Subtask::B, Subtask::A, Subtask::C, Subtask::E],
        ] {
            let mut c = cloth.clone();
            for s in chain {
                let demo = self.plan(s, &c, None)?;
                for (t, tp) in demo.tool_points.iter().enumerate() {
                    for &arm in s.arms() {
                        let p = tp[arm.index()];
                        if let Some(reason) = cell.reach_violation(arm, p, 1e-9) {
                            return Err(self.out_of_reach(
                                &c,
                                s,
                                arm,
                                format!("step {t}"),
                                p,
                                reason,
                            ));
                        }
                    }
                }
                c.fold(&demo.nominal.line);
            }
        }
        Ok(())
    }

    /// The home pose (12 arm angles).
    pub fn home(&self) -> &[f64; DUAL_ARM_DOF] {
        &self.home
    }
}
