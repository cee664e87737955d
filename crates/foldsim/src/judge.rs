//! Success judged from the cloth: does the fold the robot made match the
//! one the demonstrator makes from the same start?

use std::sync::Arc;

use nextage::Nextage;
use serde::{Deserialize, Serialize};

use crate::cloth::Cloth;
use crate::error::{Error, Result};
use crate::shirt::ShirtPosition;
use crate::subtask::Subtask;
use crate::world::{Snapshot, World, WorldConfig};

/// Tolerances of the success test.
///
/// Measured with the default shirt (`tests/judge.rs` and the numbers in
/// the crate README): the demonstrator's own jitter gives silhouette IoUs
/// of 0.87-1.0 and moved-particle displacements under 0.8 cm against the
/// nominal fold. A fold line `d` off the right one moves the flap by about
/// `2d` (1 cm off: 2.0 cm, 1.5 cm off: 2.9 cm, 2 cm off: 3.7 cm), and a
/// missing fold leaves the flap 7.8-9 cm from where the reference puts it.
/// The displacement bound of 3 cm therefore accepts a fold line up to
/// about 1.5 cm off and rejects missing, partial and much-misplaced folds.
/// IoU is sensitive for the small folded shapes of C-E (a line 1.5 cm too
/// far gives 0.57-0.59 there, while D done as E gives below 0.1), so its
/// bound of 0.55 is there to reject folds of the wrong region or to the
/// wrong side.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SuccessCriteria {
    /// Least intersection over union of the top-view silhouettes. Default
    /// 0.55.
    pub min_iou: f64,
    /// Largest mean displacement from the reference (m) over the particles
    /// that moved: those the reference or the robot displaced by more than
    /// `moved_threshold` from the start. Default 0.03.
    pub max_moved_displacement: f64,
    /// Displacement from the start (m) above which a particle counts as
    /// moved. Default 0.01.
    pub moved_threshold: f64,
    /// Cell size of the silhouette grid (m). Default 0.0025.
    pub silhouette_cell: f64,
    /// The grippers must have let go by the end. Default true.
    pub require_release: bool,
}

impl Default for SuccessCriteria {
    fn default() -> Self {
        SuccessCriteria {
            min_iou: 0.55,
            max_moved_displacement: 0.03,
            moved_threshold: 0.01,
            silhouette_cell: 0.0025,
            require_release: true,
        }
    }
}

impl SuccessCriteria {
    /// Checks every value.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the setting.
    pub fn validate(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.min_iou) {
            return Err(Error::InvalidConfig {
                what: "success.min_iou".into(),
                reason: format!("{} must be in [0, 1]", self.min_iou),
            });
        }
        for (what, v) in [
            (
                "success.max_moved_displacement",
                self.max_moved_displacement,
            ),
            ("success.moved_threshold", self.moved_threshold),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::InvalidConfig {
                    what: what.into(),
                    reason: format!("{v} m must be finite and > 0"),
                });
            }
        }
        if !(self.silhouette_cell.is_finite() && (0.0005..=0.05).contains(&self.silhouette_cell)) {
            return Err(Error::InvalidConfig {
                what: "success.silhouette_cell".into(),
                reason: format!(
                    "{} m must be between 0.0005 and 0.05 m",
                    self.silhouette_cell
                ),
            });
        }
        Ok(())
    }
}

/// How an outcome compares with the reference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// Silhouette intersection over union with the reference.
    pub iou: f64,
    /// Mean displacement from the reference over the moved particles (m).
    pub moved_displacement: f64,
    /// How many particles counted as moved.
    pub moved_particles: usize,
    /// Mean displacement from the reference over all particles (m).
    pub mean_displacement: f64,
    /// Whether no gripper held the cloth at the end.
    pub released: bool,
}

/// The verdict on one subtask.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubtaskVerdict {
    /// The subtask judged.
    pub subtask: Subtask,
    /// Whether it succeeded.
    pub success: bool,
    /// The numbers, when a reference could be made.
    pub comparison: Option<Comparison>,
    /// Why it failed, in words (`None` on success).
    pub reason: Option<String>,
}

/// The verdict on a trial: each subtask in order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialVerdict {
    /// One verdict per subtask, in order.
    pub subtasks: Vec<SubtaskVerdict>,
    /// Whether every subtask succeeded.
    pub success: bool,
    /// How many subtasks succeeded before the first failure.
    pub completed: usize,
}

/// The verdict on a whole sequence's end state against the demonstrator's
/// chain from the same start (for runs that repeat subtasks, such as error
/// recovery).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutcomeVerdict {
    /// The subtasks the reference performed, in order.
    pub subtasks: Vec<Subtask>,
    /// Whether the end state matches.
    pub success: bool,
    /// The numbers, when a reference could be made.
    pub comparison: Option<Comparison>,
    /// Why it failed, in words (`None` on success).
    pub reason: Option<String>,
}

/// Judges outcomes by replaying the nominal (jitter-free) demonstration in
/// a scratch copy of the cell from the same start.
#[derive(Debug, Clone)]
pub struct Judge {
    world: World,
    criteria: SuccessCriteria,
}

impl Judge {
    /// A judge for the cell `config`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for bad settings.
    pub fn new(
        config: WorldConfig,
        robot: Arc<Nextage>,
        criteria: SuccessCriteria,
    ) -> Result<Judge> {
        criteria.validate()?;
        let cloth = Cloth::new(&config.shirt, &ShirtPosition::new("judge", 0.3, 0.0))?;
        Ok(Judge {
            world: World::build(config, robot, cloth)?,
            criteria,
        })
    }

    /// A judge for the same cell as `world`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for bad criteria.
    pub fn for_world(world: &World, criteria: SuccessCriteria) -> Result<Judge> {
        Judge::new(world.config().clone(), world.robot().clone(), criteria)
    }

    /// The tolerances.
    pub fn criteria(&self) -> &SuccessCriteria {
        &self.criteria
    }

    /// The state the nominal demonstrator reaches from `start` by doing
    /// `subtasks` in order.
    ///
    /// # Errors
    /// [`Error::OutOfReach`] when the demonstrator cannot plan a subtask
    /// from the state it is in, [`Error::InvalidConfig`] when the cloth's
    /// landmarks for it coincide. The verdicts count both as failures.
    pub fn reference(&mut self, subtasks: &[Subtask], start: &Snapshot) -> Result<Snapshot> {
        self.world.reset_to(start)?;
        for &s in subtasks {
            let demo = self
                .world
                .demonstrator()
                .plan(s, self.world.cloth(), None)?;
            for (q, g) in demo.joints.iter().zip(&demo.grippers) {
                self.world.command(q, g)?;
            }
        }
        Ok(self.world.snapshot())
    }

    /// Compares `actual` with `reference`, both reached from `start`.
    ///
    /// # Errors
    /// [`Error::ClothMismatch`] when the states are not of one shirt.
    pub fn compare(
        &self,
        start: &Cloth,
        reference: &Cloth,
        actual: &Snapshot,
    ) -> Result<Comparison> {
        let c = &self.criteria;
        let iou = actual.cloth.silhouette_iou(reference, c.silhouette_cell)?;
        let to_ref = actual.cloth.displacements(reference)?;
        let ref_moved = reference.displacements(start)?;
        let act_moved = actual.cloth.displacements(start)?;
        let mut sum = 0.0;
        let mut n = 0usize;
        for k in 0..to_ref.len() {
            if ref_moved[k] > c.moved_threshold || act_moved[k] > c.moved_threshold {
                sum += to_ref[k];
                n += 1;
            }
        }
        Ok(Comparison {
            iou,
            moved_displacement: if n > 0 { sum / n as f64 } else { 0.0 },
            moved_particles: n,
            mean_displacement: to_ref.iter().sum::<f64>() / to_ref.len().max(1) as f64,
            released: !actual.holding.iter().any(|&h| h),
        })
    }

    fn decide(&self, c: &Comparison) -> Option<String> {
        let k = &self.criteria;
        let mut why = Vec::new();
        if c.iou < k.min_iou {
            why.push(format!("silhouette IoU {:.3} < {:.3}", c.iou, k.min_iou));
        }
        if c.moved_displacement > k.max_moved_displacement {
            why.push(format!(
                "moved cloth is {:.1} cm from the reference on average (> {:.1} cm)",
                100.0 * c.moved_displacement,
                100.0 * k.max_moved_displacement
            ));
        }
        if k.require_release && !c.released {
            why.push("a gripper still holds the cloth".into());
        }
        (!why.is_empty()).then(|| why.join("; "))
    }

    fn judge(
        &mut self,
        subtasks: &[Subtask],
        start: &Snapshot,
        end: &Snapshot,
    ) -> Result<(Option<Comparison>, Option<String>)> {
        let reference = match self.reference(subtasks, start) {
            Ok(r) => r,
            // The demonstrator cannot fold from where the robot left the
            // cloth (out of reach, or landmarks folded onto each other).
            Err(e @ (Error::OutOfReach { .. } | Error::InvalidConfig { .. })) => {
                return Ok((None, Some(format!("no reference: {e}"))));
            }
            Err(e) => return Err(e),
        };
        let mut start_cloth = start.cloth.clone();
        start_cloth.flatten();
        let c = self.compare(&start_cloth, &reference.cloth, end)?;
        Ok((Some(c), self.decide(&c)))
    }

    /// Judges one subtask: `start` is the state before it (the robot at
    /// home), `end` the state after the robot's motion.
    ///
    /// # Errors
    /// [`Error::ClothMismatch`] when the snapshots are not of one shirt.
    pub fn subtask(
        &mut self,
        subtask: Subtask,
        start: &Snapshot,
        end: &Snapshot,
    ) -> Result<SubtaskVerdict> {
        let (comparison, reason) = self.judge(&[subtask], start, end)?;
        Ok(SubtaskVerdict {
            subtask,
            success: reason.is_none(),
            comparison,
            reason,
        })
    }

    /// Judges a trial: `snapshots` holds the state before each subtask and
    /// the state at the end (`subtasks.len() + 1` snapshots). Each subtask
    /// is judged from the state the robot actually left; the trial succeeds
    /// when all do, in order.
    ///
    /// # Errors
    /// [`Error::SnapshotCount`] for the wrong number of snapshots, and as
    /// [`Judge::subtask`].
    pub fn trial(&mut self, subtasks: &[Subtask], snapshots: &[Snapshot]) -> Result<TrialVerdict> {
        if snapshots.len() != subtasks.len() + 1 {
            return Err(Error::SnapshotCount {
                subtasks: subtasks.len(),
                expected: subtasks.len() + 1,
                got: snapshots.len(),
            });
        }
        let mut verdicts = Vec::with_capacity(subtasks.len());
        for (k, &s) in subtasks.iter().enumerate() {
            verdicts.push(self.subtask(s, &snapshots[k], &snapshots[k + 1])?);
        }
        let completed = verdicts.iter().take_while(|v| v.success).count();
        Ok(TrialVerdict {
            success: completed == verdicts.len(),
            completed,
            subtasks: verdicts,
        })
    }

    /// Judges a whole run by its end state: does `end` match what the
    /// demonstrator reaches from `start` by doing `subtasks` once each, in
    /// order? For runs that repeat a subtask after a failure.
    ///
    /// # Errors
    /// As [`Judge::subtask`].
    pub fn outcome(
        &mut self,
        subtasks: &[Subtask],
        start: &Snapshot,
        end: &Snapshot,
    ) -> Result<OutcomeVerdict> {
        let (comparison, reason) = self.judge(subtasks, start, end)?;
        Ok(OutcomeVerdict {
            subtasks: subtasks.to_vec(),
            success: reason.is_none(),
            comparison,
            reason,
        })
    }
}
