//! Damped-least-squares inverse kinematics on a [`Chain`].

use nalgebra::{Isometry3, Matrix6, Matrix6xX, Point3, Unit, Vector3, Vector6};

use crate::chain::Chain;
use crate::error::{Error, Result};

/// What the chain tip should reach, in the chain's base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IkTarget {
    /// The full 6-D pose of the tip frame.
    Pose(Isometry3<f64>),
    /// 5-D: the tip origin at `position` with the tip's +z axis along
    /// `direction`; the rotation about that axis is free.
    Aim {
        /// Where the tip origin should be.
        position: Point3<f64>,
        /// Where the tip's +z axis should point.
        direction: Unit<Vector3<f64>>,
    },
    /// 3-D: only the tip origin's position.
    Position(Point3<f64>),
}

impl IkTarget {
    /// The 5-D table-top grasp task: the tip at `position` with its +z axis
    /// straight down (-z of the base frame), any yaw.
    pub fn pointing_down(position: Point3<f64>) -> IkTarget {
        IkTarget::Aim {
            position,
            direction: -Vector3::z_axis(),
        }
    }

    /// The position the tip should reach.
    pub fn position(&self) -> Point3<f64> {
        match self {
            IkTarget::Pose(p) => Point3::from(p.translation.vector),
            IkTarget::Aim { position, .. } | IkTarget::Position(position) => *position,
        }
    }

    /// The same target expressed in another frame: `frame_from_base` maps
    /// points in the current base frame to the new one.
    pub fn transformed(&self, frame_from_base: &Isometry3<f64>) -> IkTarget {
        match self {
            IkTarget::Pose(p) => IkTarget::Pose(frame_from_base * p),
            IkTarget::Aim {
                position,
                direction,
            } => IkTarget::Aim {
                position: frame_from_base * position,
                direction: frame_from_base.rotation * *direction,
            },
            IkTarget::Position(p) => IkTarget::Position(frame_from_base * p),
        }
    }

    /// Checks that every number is finite.
    pub fn validate(&self) -> Result<()> {
        let ok = match self {
            IkTarget::Pose(p) => {
                p.translation.vector.iter().all(|v| v.is_finite())
                    && p.rotation.coords.iter().all(|v| v.is_finite())
            }
            IkTarget::Aim {
                position,
                direction,
            } => {
                position.coords.iter().all(|v| v.is_finite())
                    && direction.iter().all(|v| v.is_finite())
            }
            IkTarget::Position(p) => p.coords.iter().all(|v| v.is_finite()),
        };
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidTarget(format!(
                "non-finite value in {self:?}"
            )))
        }
    }
}

/// Settings of the damped-least-squares solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// Most steps tried (accepted or rejected). Default 100.
    pub max_iterations: usize,
    /// Initial damping λ of `dq = Jᵀ (J Jᵀ + μ I)⁻¹ e` (weighted), μ = λ²
    /// at the start. The solver raises μ after a step that increases the
    /// error and lowers it after a good one (Levenberg-Marquardt with
    /// Nielsen's update), down to 1e-6 λ². Default 0.01.
    pub damping: f64,
    /// Converged when the position error is at most this (m). Default 1e-6.
    pub position_tolerance: f64,
    /// Converged when the orientation error is at most this (rad).
    /// Default 1e-5.
    pub orientation_tolerance: f64,
    /// Largest change of any joint in one step (rad or m); a larger step is
    /// scaled down as a whole. Default 0.3.
    pub max_step: f64,
    /// Per-axis weights of the task error: position x, y, z then rotation
    /// about x, y, z, in the chain's base frame. For [`IkTarget::Aim`] the
    /// last three are the tilts about the tip's own x and y axes (the third is
    /// unused); for [`IkTarget::Position`] they are unused. A zero weight
    /// leaves that axis free, and it is then left out of the convergence
    /// test. Default: all 1.
    pub weights: [f64; 6],
    /// Keep every iterate inside the joint limits (the seed is clamped too).
    /// Joints pushed against a limit are taken out of the next step's
    /// solve. Default true.
    pub clamp_to_limits: bool,
}

impl Default for IkOptions {
    fn default() -> Self {
        IkOptions {
            max_iterations: 100,
            damping: 0.01,
            position_tolerance: 1e-6,
            orientation_tolerance: 1e-5,
            max_step: 0.3,
            weights: [1.0; 6],
            clamp_to_limits: true,
        }
    }
}

impl IkOptions {
    /// Checks that every setting is usable.
    pub fn validate(&self) -> Result<()> {
        let bad = |name, value, reason| {
            Err(Error::InvalidParameter {
                name,
                value,
                reason,
            })
        };
        if !(self.damping.is_finite() && self.damping > 0.0) {
            return bad("damping", self.damping, "must be finite and > 0");
        }
        if !(self.position_tolerance.is_finite() && self.position_tolerance > 0.0) {
            return bad(
                "position_tolerance",
                self.position_tolerance,
                "must be finite and > 0",
            );
        }
        if !(self.orientation_tolerance.is_finite() && self.orientation_tolerance > 0.0) {
            return bad(
                "orientation_tolerance",
                self.orientation_tolerance,
                "must be finite and > 0",
            );
        }
        if !(self.max_step.is_finite() && self.max_step > 0.0) {
            return bad("max_step", self.max_step, "must be finite and > 0");
        }
        for &w in &self.weights {
            if !(w.is_finite() && w >= 0.0) {
                return bad("weights", w, "must be finite and >= 0");
            }
        }
        Ok(())
    }
}

/// What the solver found.
#[derive(Debug, Clone, PartialEq)]
pub struct IkResult {
    /// The joint values found, one per chain joint: the final iterate, or
    /// the best one before a limit bounce if that was better.
    pub q: Vec<f64>,
    /// Whether both errors are within their tolerances.
    pub converged: bool,
    /// Steps tried, accepted or rejected (0 if the seed already solved it).
    pub iterations: usize,
    /// Remaining position error (m), over the position axes with non-zero
    /// weight.
    pub position_error: f64,
    /// Remaining orientation error (rad), over the constrained rotation
    /// axes with non-zero weight; 0 for [`IkTarget::Position`].
    pub orientation_error: f64,
    /// Remaining weighted error norm, the quantity the solver minimises.
    pub residual: f64,
}

impl IkResult {
    /// The solution as a fixed-size array, if it has `N` joints.
    pub fn q_array<const N: usize>(&self) -> Option<[f64; N]> {
        self.q.as_slice().try_into().ok()
    }
}

/// Solver state at one iterate: weighted task-space Jacobian columns and
/// weighted error.
struct Eval {
    cols: Matrix6xX<f64>,
    err: Vector6<f64>,
    err2: f64,
    pos_err: f64,
    rot_err: f64,
}

impl Eval {
    fn new(n: usize) -> Self {
        Eval {
            cols: Matrix6xX::zeros(n),
            err: Vector6::zeros(),
            err2: 0.0,
            pos_err: 0.0,
            rot_err: 0.0,
        }
    }
}

/// Rotation vector (axis * angle) turning unit vector `a` onto unit vector
/// `d`; for opposite vectors the axis is `fallback`.
fn align_rotation(a: &Vector3<f64>, d: &Vector3<f64>, fallback: &Vector3<f64>) -> Vector3<f64> {
    let cross = a.cross(d);
    let s = cross.norm();
    let c = a.dot(d);
    let angle = s.atan2(c);
    if s > 1e-12 {
        cross * (angle / s)
    } else if c > 0.0 {
        Vector3::zeros()
    } else {
        fallback * std::f64::consts::PI
    }
}

fn evaluate(chain: &Chain, target: &IkTarget, w: &[f64; 6], q: &[f64], ev: &mut Eval) {
    let t = chain.jacobian_unchecked(q, &mut ev.cols);
    let p = t.translation.vector;
    let mut e = Vector6::zeros();
    let ep = target.position().coords - p;
    e[0] = ep.x;
    e[1] = ep.y;
    e[2] = ep.z;
    // Which rotation rows are part of the task.
    let rot_active = match target {
        IkTarget::Pose(goal) => {
            let r = (goal.rotation * t.rotation.inverse()).scaled_axis();
            e[3] = r.x;
            e[4] = r.y;
            e[5] = r.z;
            [true, true, true]
        }
        IkTarget::Aim { direction, .. } => {
            let bx = t.rotation * Vector3::x();
            let by = t.rotation * Vector3::y();
            let a = t.rotation * Vector3::z();
            let r = align_rotation(&a, direction, &bx);
            e[3] = bx.dot(&r);
            e[4] = by.dot(&r);
            e[5] = 0.0;
            // Angular rows become the rates about the tip's x and y axes.
            for mut col in ev.cols.column_iter_mut() {
                let wv = Vector3::new(col[3], col[4], col[5]);
                col[3] = bx.dot(&wv);
                col[4] = by.dot(&wv);
                col[5] = 0.0;
            }
            [true, true, false]
        }
        IkTarget::Position(_) => {
            for mut col in ev.cols.column_iter_mut() {
                col[3] = 0.0;
                col[4] = 0.0;
                col[5] = 0.0;
            }
            [false, false, false]
        }
    };
    let mut pos2 = 0.0;
    let mut rot2 = 0.0;
    let mut err2 = 0.0;
    for i in 0..6 {
        let active = (i < 3 || rot_active[i - 3]) && w[i] > 0.0;
        let wi = if active { w[i] } else { 0.0 };
        if active {
            if i < 3 {
                pos2 += e[i] * e[i];
            } else {
                rot2 += e[i] * e[i];
            }
        }
        e[i] *= wi;
        err2 += e[i] * e[i];
        if wi != 1.0 {
            for mut col in ev.cols.column_iter_mut() {
                col[i] *= wi;
            }
        }
    }
    ev.err = e;
    ev.err2 = err2;
    ev.pos_err = pos2.sqrt();
    ev.rot_err = rot2.sqrt();
}

/// One damped-least-squares step `dq = Jᵀ (J Jᵀ + mu I)⁻¹ e`, leaving out
/// the columns flagged in `blocked`.
fn dls_step(ev: &Eval, mu: f64, blocked: &[bool], dq: &mut [f64]) -> bool {
    let mut a = Matrix6::identity() * mu;
    for (k, col) in ev.cols.column_iter().enumerate() {
        if !blocked[k] {
            a.ger(1.0, &col, &col, 1.0);
        }
    }
    let Some(chol) = a.cholesky() else {
        return false;
    };
    let y = chol.solve(&ev.err);
    for (k, col) in ev.cols.column_iter().enumerate() {
        dq[k] = if blocked[k] { 0.0 } else { col.dot(&y) };
    }
    true
}

impl Chain {
    /// Solves inverse kinematics for `target` (in the base frame) by damped
    /// least squares, starting from `seed`.
    ///
    /// Each iteration takes the step `dq = J̃ᵀ (J̃ J̃ᵀ + μ I)⁻¹ ẽ` with the
    /// weighted Jacobian `J̃` and error `ẽ` (a 6 x 6 Cholesky solve whatever
    /// the chain length), scales it so no joint moves more than
    /// [`IkOptions::max_step`], and clamps the result into the limits. A step
    /// that increases the error is rejected and μ is raised; an accepted
    /// step lowers μ by how well the linear model predicted the decrease
    /// (Nielsen's rule), so the last steps are close to Gauss-Newton. If the
    /// solver stalls with joints on a limit, those joints are moved 0.2 rad
    /// back into their range and the solve goes on (at most twice): an elbow
    /// stretched against its stop is also singular, and the gradient alone
    /// would not bend it back.
    ///
    /// Errors: a seed of the wrong length or with NaN, a non-finite target or
    /// invalid options. Not converging is not an error: see
    /// [`IkResult::converged`].
    pub fn solve_ik(&self, target: &IkTarget, seed: &[f64], opts: &IkOptions) -> Result<IkResult> {
        self.check(seed)?;
        target.validate()?;
        opts.validate()?;
        let n = self.dof();
        let mut q = seed.to_vec();
        if opts.clamp_to_limits {
            self.clamp(&mut q);
        }
        let mut cur = Eval::new(n);
        let mut trial = Eval::new(n);
        evaluate(self, target, &opts.weights, &q, &mut cur);
        let mut q_trial = vec![0.0; n];
        let mut dq = vec![0.0; n];
        let mut blocked = vec![false; n];
        let mut damping = Damping::new(opts.damping);
        const MAX_BOUNCES: usize = 2;
        let mut bounces = 0;
        let mut best: Option<Best> = None;
        let mut iterations = 0;
        let converged = |e: &Eval| {
            e.pos_err <= opts.position_tolerance && e.rot_err <= opts.orientation_tolerance
        };

        while !converged(&cur) && iterations < opts.max_iterations {
            iterations += 1;
            let clamp = opts.clamp_to_limits;
            self.limited_step(&cur, damping.mu, &q, clamp, &mut blocked, &mut dq);
            let largest = scaled_step(&q, &dq, opts.max_step, &mut q_trial);
            if clamp {
                self.clamp(&mut q_trial);
            }
            evaluate(self, target, &opts.weights, &q_trial, &mut trial);
            let actual = cur.err2 - trial.err2;
            if trial.err2.is_finite() && actual > 0.0 {
                damping.accepted(accepted_damping(&cur, &q, &q_trial, actual, damping.mu));
                std::mem::swap(&mut cur, &mut trial);
                std::mem::swap(&mut q, &mut q_trial);
                continue;
            }
            damping.rejected();
            // Damping this large means no step lowers the error: a local
            // minimum has been reached. If joints sit on a limit, it is
            // often the limit that holds the solver there (an elbow
            // stretched against its stop is also singular, so the gradient
            // cannot say which way to bend it): move those joints back into
            // their range and go on, at most twice.
            if !(damping.mu > 1e8 || largest < 1e-14) {
                continue;
            }
            if !clamp || bounces >= MAX_BOUNCES {
                break;
            }
            if best.as_ref().is_none_or(|b| cur.err2 < b.err2) {
                best = Some(Best::of(&q, &cur));
            }
            if !self.bounce_off_limits(&mut q) {
                break;
            }
            bounces += 1;
            damping.reset();
            evaluate(self, target, &opts.weights, &q, &mut cur);
        }
        let done = converged(&cur);
        Ok(match best {
            Some(b) if !done && b.err2 < cur.err2 => b.result(iterations),
            _ => IkResult {
                converged: done,
                q,
                iterations,
                position_error: cur.pos_err,
                orientation_error: cur.rot_err,
                residual: cur.err2.sqrt(),
            },
        })
    }

    /// The damped step from `cur` into `dq`. With `clamp`, up to three
    /// passes: joints whose step would push them further into a limit they
    /// already sit on are flagged in `blocked`, and the step is solved again
    /// without them.
    fn limited_step(
        &self,
        cur: &Eval,
        mu: f64,
        q: &[f64],
        clamp: bool,
        blocked: &mut [bool],
        dq: &mut [f64],
    ) {
        blocked.iter_mut().for_each(|b| *b = false);
        for _ in 0..3 {
            if !dls_step(cur, mu, blocked, dq) || !clamp {
                break;
            }
            let mut changed = false;
            for (k, l) in self.limits().iter().enumerate() {
                let at_lower = q[k] <= l.lower && dq[k] < 0.0;
                let at_upper = q[k] >= l.upper && dq[k] > 0.0;
                if !blocked[k] && (at_lower || at_upper) {
                    blocked[k] = true;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
    }

    /// Moves every joint that sits on a limit back into its range, by 0.2
    /// rad or a quarter of the range if that is less. Whether any moved.
    fn bounce_off_limits(&self, q: &mut [f64]) -> bool {
        const BOUNCE: f64 = 0.2;
        let mut moved = false;
        for (v, l) in q.iter_mut().zip(self.limits()) {
            let bounce = (0.25 * (l.upper - l.lower)).min(BOUNCE);
            if *v <= l.lower {
                *v = l.lower + bounce;
                moved = true;
            } else if *v >= l.upper {
                *v = l.upper - bounce;
                moved = true;
            }
        }
        moved
    }
}

/// The Levenberg-Marquardt damping `mu` (Nielsen's rule): it starts at
/// λ², falls after an accepted step as the gain ratio says (near the
/// solution far below λ², so that the last steps are almost Gauss-Newton
/// and converge fast even where the Jacobian is badly conditioned), and
/// rises ever faster after rejected ones.
struct Damping {
    mu: f64,
    nu: f64,
    base: f64,
    min: f64,
}

impl Damping {
    fn new(lambda: f64) -> Damping {
        let base = lambda * lambda;
        Damping {
            mu: base,
            nu: 2.0,
            base,
            min: base * 1e-6,
        }
    }

    /// After an accepted step: `mu`, no lower than 1e-6 λ².
    fn accepted(&mut self, mu: f64) {
        self.mu = mu.max(self.min);
        self.nu = 2.0;
    }

    /// After a rejected step.
    fn rejected(&mut self) {
        self.mu *= self.nu;
        self.nu *= 2.0;
    }

    /// After moving joints off their limits: the start again.
    fn reset(&mut self) {
        self.mu = self.base;
        self.nu = 2.0;
    }
}

/// The best iterate before a bounce off the limits.
struct Best {
    q: Vec<f64>,
    err2: f64,
    pos_err: f64,
    rot_err: f64,
}

impl Best {
    fn of(q: &[f64], e: &Eval) -> Best {
        Best {
            q: q.to_vec(),
            err2: e.err2,
            pos_err: e.pos_err,
            rot_err: e.rot_err,
        }
    }

    /// The result that ends on it, unconverged.
    fn result(self, iterations: usize) -> IkResult {
        IkResult {
            converged: false,
            q: self.q,
            iterations,
            position_error: self.pos_err,
            orientation_error: self.rot_err,
            residual: self.err2.sqrt(),
        }
    }
}

/// `q + dq` into `q_trial`, `dq` scaled down so that no joint moves more
/// than `max_step`; returns the largest `|dq|`.
fn scaled_step(q: &[f64], dq: &[f64], max_step: f64, q_trial: &mut [f64]) -> f64 {
    let largest = dq.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let scale = if largest > max_step {
        max_step / largest
    } else {
        1.0
    };
    for ((t, &a), &d) in q_trial.iter_mut().zip(q).zip(dq) {
        *t = a + d * scale;
    }
    largest
}

/// Nielsen's damping update after an accepted step from `q` to `q_trial`
/// that lowered the squared error by `actual`: the gain ratio is `actual`
/// over the decrease the linear model of `cur` predicted for the step
/// really taken (after scaling and clamping).
fn accepted_damping(cur: &Eval, q: &[f64], q_trial: &[f64], actual: f64, mu: f64) -> f64 {
    let mut predicted_err = cur.err;
    for (k, col) in cur.cols.column_iter().enumerate() {
        predicted_err -= col * (q_trial[k] - q[k]);
    }
    let predicted = cur.err2 - predicted_err.norm_squared();
    let rho = if predicted > 0.0 {
        actual / predicted
    } else {
        1.0
    };
    let f = 1.0 - (2.0 * rho - 1.0).powi(3);
    mu * f.max(1.0 / 3.0)
}
