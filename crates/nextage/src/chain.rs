//! Serial chains between two links: forward kinematics and the geometric
//! Jacobian.

use nalgebra::{Isometry3, Matrix6xX, Translation3, Unit, UnitQuaternion, Vector3};

use crate::error::{Error, Result};
use crate::model::{JointKind, JointLimits, RobotModel, LIMIT_TOLERANCE};

/// How one chain joint moves its frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Motion {
    Rotation,
    Translation,
}

/// One movable joint of a chain, followed by the fixed transform up to the
/// next joint (or the tip).
#[derive(Debug, Clone)]
pub(crate) struct Segment {
    pub(crate) motion: Motion,
    /// Axis in the frame reached so far; negated for joints crossed from
    /// child to parent.
    pub(crate) axis: Unit<Vector3<f64>>,
    pub(crate) post: Isometry3<f64>,
}

/// A serial chain between two links of a [`RobotModel`].
///
/// The chain gives the pose of its tip link in the frame of its base link as
/// a function of the movable joints between them: `T(q) = P * M1(q1) * F1 *
/// M2(q2) * F2 ... Mn(qn) * Fn`, with `P` and `Fi` fixed transforms merged at
/// build time and `Mi` a rotation about (or translation along) joint `i`'s
/// axis. Forward kinematics is then a flat loop with no allocation.
///
/// Base and tip may be any two links of the same tree. Joints between the
/// base and the common ancestor are crossed from child to parent; their
/// axes are negated, so joint values keep the meaning they have in the URDF.
/// Chain position vectors list the joints from base to tip; see
/// [`Chain::joint_names`].
#[derive(Debug, Clone)]
pub struct Chain {
    base: String,
    tip: String,
    pre: Isometry3<f64>,
    pub(crate) segments: Vec<Segment>,
    joint_names: Vec<String>,
    dof_indices: Vec<usize>,
    limits: Vec<JointLimits>,
    reversed: Vec<bool>,
}

/// Accumulates fixed transforms and joints into the `pre`/`segments` form.
struct Builder {
    pre: Isometry3<f64>,
    segments: Vec<Segment>,
}

impl Builder {
    fn new() -> Self {
        Builder {
            pre: Isometry3::identity(),
            segments: Vec::new(),
        }
    }
    fn fixed(&mut self, t: &Isometry3<f64>) {
        match self.segments.last_mut() {
            Some(s) => s.post *= t,
            None => self.pre *= t,
        }
    }
    fn motion(&mut self, motion: Motion, axis: Unit<Vector3<f64>>) {
        self.segments.push(Segment {
            motion,
            axis,
            post: Isometry3::identity(),
        });
    }
}

fn motion_transform(motion: Motion, axis: &Unit<Vector3<f64>>, q: f64) -> Isometry3<f64> {
    match motion {
        Motion::Rotation => Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(axis, q),
        ),
        Motion::Translation => Isometry3::from_parts(
            Translation3::from(axis.into_inner() * q),
            UnitQuaternion::identity(),
        ),
    }
}

impl Chain {
    /// Builds the chain from the joints crossed upwards from the base and
    /// then downwards to the tip.
    pub(crate) fn from_path(
        model: &RobotModel,
        base: &str,
        tip: &str,
        up: &[usize],
        down: &[usize],
    ) -> Chain {
        let mut b = Builder::new();
        let mut joint_names = Vec::new();
        let mut dof_indices = Vec::new();
        let mut limits = Vec::new();
        let mut reversed = Vec::new();
        let joints = model.joints();
        let motion_of = |k: JointKind| match k {
            JointKind::Prismatic => Some(Motion::Translation),
            JointKind::Revolute | JointKind::Continuous => Some(Motion::Rotation),
            JointKind::Fixed => None,
        };
        let mut record = |j: &crate::model::Joint, rev: bool| {
            joint_names.push(j.name().to_owned());
            // Movable joints always have a dof index.
            dof_indices.push(j.dof_index().unwrap_or(usize::MAX));
            limits.push(*j.limits());
            reversed.push(rev);
        };
        for &ji in up {
            let j = &joints[ji];
            // child -> parent = (origin * M(axis, q))^-1 = M(-axis, q) * origin^-1
            if let Some(m) = motion_of(j.kind()) {
                b.motion(m, -*j.axis());
                record(j, true);
            }
            b.fixed(&j.origin().inverse());
        }
        for &ji in down {
            let j = &joints[ji];
            b.fixed(j.origin());
            if let Some(m) = motion_of(j.kind()) {
                b.motion(m, *j.axis());
                record(j, false);
            }
        }
        Chain {
            base: base.to_owned(),
            tip: tip.to_owned(),
            pre: b.pre,
            segments: b.segments,
            joint_names,
            dof_indices,
            limits,
            reversed,
        }
    }

    /// The base link: poses are expressed in its frame.
    pub fn base(&self) -> &str {
        &self.base
    }
    /// The tip link (or the name given to [`Chain::with_tip_offset`]).
    pub fn tip(&self) -> &str {
        &self.tip
    }
    /// Number of movable joints in the chain.
    pub fn dof(&self) -> usize {
        self.segments.len()
    }
    /// Names of the chain's movable joints, from base to tip.
    pub fn joint_names(&self) -> &[String] {
        &self.joint_names
    }
    /// Limits of the chain's joints, from base to tip.
    pub fn limits(&self) -> &[JointLimits] {
        &self.limits
    }
    /// For each chain joint, whether it is crossed from child to parent
    /// (true for joints between the base and the common ancestor).
    pub fn reversed(&self) -> &[bool] {
        &self.reversed
    }
    /// For each chain joint, its index in the model's position vector.
    pub fn model_indices(&self) -> &[usize] {
        &self.dof_indices
    }

    /// Picks this chain's joint values out of a full model position vector.
    pub fn gather(&self, model_q: &[f64]) -> Result<Vec<f64>> {
        self.dof_indices
            .iter()
            .map(|&i| {
                model_q.get(i).copied().ok_or(Error::DimensionMismatch {
                    what: "model position vector".to_owned(),
                    expected: i + 1,
                    got: model_q.len(),
                })
            })
            .collect()
    }

    /// Writes this chain's joint values into a full model position vector.
    pub fn scatter(&self, q: &[f64], model_q: &mut [f64]) -> Result<()> {
        self.check(q)?;
        for (&i, &v) in self.dof_indices.iter().zip(q) {
            let len = model_q.len();
            let slot = model_q.get_mut(i).ok_or(Error::DimensionMismatch {
                what: "model position vector".to_owned(),
                expected: i + 1,
                got: len,
            })?;
            *slot = v;
        }
        Ok(())
    }

    /// Checks a chain position vector: length, and every value finite.
    pub fn check(&self, q: &[f64]) -> Result<()> {
        if q.len() != self.dof() {
            return Err(Error::DimensionMismatch {
                what: format!("chain `{}` -> `{}`", self.base, self.tip),
                expected: self.dof(),
                got: q.len(),
            });
        }
        for (k, &v) in q.iter().enumerate() {
            if !v.is_finite() {
                return Err(Error::NonFiniteAngle {
                    joint: self.joint_names[k].clone(),
                    value: v,
                });
            }
        }
        Ok(())
    }

    /// Like [`Chain::check`], and also that every value is inside its limits
    /// up to [`LIMIT_TOLERANCE`].
    pub fn check_limits(&self, q: &[f64]) -> Result<()> {
        self.check(q)?;
        for (k, (&v, l)) in q.iter().zip(&self.limits).enumerate() {
            if !l.contains(v, LIMIT_TOLERANCE) {
                return Err(Error::OutOfLimits {
                    joint: self.joint_names[k].clone(),
                    value: v,
                    lower: l.lower,
                    upper: l.upper,
                });
            }
        }
        Ok(())
    }

    /// Clamps every value to its joint's limits, in place.
    pub fn clamp(&self, q: &mut [f64]) {
        for (v, l) in q.iter_mut().zip(&self.limits) {
            *v = l.clamp(*v);
        }
    }

    /// Pose of the tip in the base frame at position `q`.
    pub fn forward(&self, q: &[f64]) -> Result<Isometry3<f64>> {
        self.check(q)?;
        Ok(self.forward_unchecked(q))
    }

    /// Forward kinematics without validating `q` (length must match; a NaN
    /// gives a NaN pose).
    #[inline]
    pub(crate) fn forward_unchecked(&self, q: &[f64]) -> Isometry3<f64> {
        let mut t = self.pre;
        for (s, &v) in self.segments.iter().zip(q) {
            match s.motion {
                Motion::Rotation => {
                    t.rotation *= UnitQuaternion::from_axis_angle(&s.axis, v);
                }
                Motion::Translation => {
                    t.translation.vector += t.rotation * (s.axis.into_inner() * v);
                }
            }
            t *= s.post;
        }
        t
    }

    /// Poses, in the base frame, of each joint's frame (after the joint's
    /// motion) and finally of the tip: `dof() + 1` poses.
    pub fn frames(&self, q: &[f64]) -> Result<Vec<Isometry3<f64>>> {
        self.check(q)?;
        let mut out = Vec::with_capacity(self.dof() + 1);
        let mut t = self.pre;
        for (s, &v) in self.segments.iter().zip(q) {
            t *= motion_transform(s.motion, &s.axis, v);
            out.push(t);
            t *= s.post;
        }
        out.push(t);
        Ok(out)
    }

    /// The geometric Jacobian at `q`: 6 x dof, rows (vx, vy, vz, wx, wy, wz),
    /// mapping joint velocities to the linear velocity of the tip origin and
    /// the angular velocity of the tip, both in the base frame.
    pub fn jacobian(&self, q: &[f64]) -> Result<Matrix6xX<f64>> {
        let mut j = Matrix6xX::zeros(self.dof());
        self.jacobian_into(q, &mut j)?;
        Ok(j)
    }

    /// Writes the Jacobian into `j` (resized if needed; no allocation when it
    /// already has `dof()` columns) and returns the tip pose.
    pub fn jacobian_into(&self, q: &[f64], j: &mut Matrix6xX<f64>) -> Result<Isometry3<f64>> {
        self.check(q)?;
        if j.ncols() != self.dof() {
            *j = Matrix6xX::zeros(self.dof());
        }
        Ok(self.jacobian_unchecked(q, j))
    }

    /// Jacobian without validation; `j` must have `dof()` columns.
    #[inline]
    pub(crate) fn jacobian_unchecked(&self, q: &[f64], j: &mut Matrix6xX<f64>) -> Isometry3<f64> {
        let mut t = self.pre;
        // First pass: joint axes and origins in the base frame.
        for (k, (s, &v)) in self.segments.iter().zip(q).enumerate() {
            let axis = t.rotation * s.axis.into_inner();
            let p = t.translation.vector;
            let mut col = j.column_mut(k);
            col[0] = p.x;
            col[1] = p.y;
            col[2] = p.z;
            col[3] = axis.x;
            col[4] = axis.y;
            col[5] = axis.z;
            match s.motion {
                Motion::Rotation => t.rotation *= UnitQuaternion::from_axis_angle(&s.axis, v),
                Motion::Translation => t.translation.vector += axis * v,
            }
            t *= s.post;
        }
        // Second pass: linear parts from the tip position.
        let tip = t.translation.vector;
        for (k, s) in self.segments.iter().enumerate() {
            let mut col = j.column_mut(k);
            let p = Vector3::new(col[0], col[1], col[2]);
            let a = Vector3::new(col[3], col[4], col[5]);
            let lin = match s.motion {
                Motion::Rotation => a.cross(&(tip - p)),
                Motion::Translation => a,
            };
            col[0] = lin.x;
            col[1] = lin.y;
            col[2] = lin.z;
            if s.motion == Motion::Translation {
                col[3] = 0.0;
                col[4] = 0.0;
                col[5] = 0.0;
            }
        }
        t
    }

    /// A copy of this chain whose tip is moved by `offset` (a pose in the
    /// old tip frame), renamed `tip_name`.
    pub fn with_tip_offset(&self, offset: &Isometry3<f64>, tip_name: impl Into<String>) -> Chain {
        let mut c = self.clone();
        match c.segments.last_mut() {
            Some(s) => s.post *= offset,
            None => c.pre *= offset,
        }
        c.tip = tip_name.into();
        c
    }

    /// A copy of this chain whose base is moved: poses are then expressed in
    /// a frame whose pose in the old base frame is `base_pose`.
    pub fn with_base_offset(
        &self,
        base_pose: &Isometry3<f64>,
        base_name: impl Into<String>,
    ) -> Chain {
        let mut c = self.clone();
        c.pre = base_pose.inverse() * c.pre;
        c.base = base_name.into();
        c
    }

    /// A copy of this chain with some joints locked at fixed values and
    /// folded into the fixed transforms, so the new chain has fewer joints.
    ///
    /// Unknown names, non-finite values and values outside the limits (beyond
    /// [`LIMIT_TOLERANCE`]) are errors.
    pub fn lock_joints(&self, locks: &[(&str, f64)]) -> Result<Chain> {
        let mut values: Vec<Option<f64>> = vec![None; self.dof()];
        for &(name, v) in locks {
            let k = self
                .joint_names
                .iter()
                .position(|n| n == name)
                .ok_or_else(|| Error::UnknownJoint(name.to_owned()))?;
            if !v.is_finite() {
                return Err(Error::NonFiniteAngle {
                    joint: name.to_owned(),
                    value: v,
                });
            }
            let l = &self.limits[k];
            if !l.contains(v, LIMIT_TOLERANCE) {
                return Err(Error::OutOfLimits {
                    joint: name.to_owned(),
                    value: v,
                    lower: l.lower,
                    upper: l.upper,
                });
            }
            values[k] = Some(v);
        }
        let mut b = Builder::new();
        b.pre = self.pre;
        let mut out = Chain {
            base: self.base.clone(),
            tip: self.tip.clone(),
            pre: Isometry3::identity(),
            segments: Vec::new(),
            joint_names: Vec::new(),
            dof_indices: Vec::new(),
            limits: Vec::new(),
            reversed: Vec::new(),
        };
        for (k, s) in self.segments.iter().enumerate() {
            match values[k] {
                Some(v) => b.fixed(&motion_transform(s.motion, &s.axis, v)),
                None => {
                    b.motion(s.motion, s.axis);
                    out.joint_names.push(self.joint_names[k].clone());
                    out.dof_indices.push(self.dof_indices[k]);
                    out.limits.push(self.limits[k]);
                    out.reversed.push(self.reversed[k]);
                }
            }
            b.fixed(&s.post);
        }
        out.pre = b.pre;
        out.segments = b.segments;
        Ok(out)
    }
}
