//! The fold in the shirt's frame ([`crate::experiment::MtrnnStage::shirt_frame`]).
//!
//! The MTRNN learns and generates the joints that would fold a shirt lying
//! at one reference place (the mean of the training positions): every
//! training sequence's joints are moved there from its own shirt position
//! ([`to_shirt_frame`]), and in the trials a [`controller::MovedFrame`]
//! moves the network's folds to where the camera shows the shirt
//! ([`ShirtFrameSetup::frame`]). The shirt's place comes from the frame
//! without the arms the arm mask starts from, through a
//! [`controller::ClothLocator`] calibrated on the same kind of frame at the
//! training positions (never the test-only ones). With the camera cut off
//! (the blind ablation) nothing locates the shirt and the folds go to the
//! reference place.

use std::sync::Arc;

use anyhow::{ensure, Context, Result};
use controller::{ClothLocator, Image, MotorFrame, MovedFrame, Palette};
use foldsim::{ShirtPosition, World, WorldConfig};
use nextage::nalgebra::Isometry3;
use nextage::{DualArmAngles, Nextage, DUAL_ARM_DOF};
use sequencer::{ChannelLayout, Dataset};

/// Largest tool position error accepted when a demonstration is moved to
/// the reference place (m): the move is a translation of a few
/// centimetres inside the reach the demonstrator itself used.
const MAX_MOVE_ERROR: f64 = 1e-4;

/// What the trials need to run the network in the shirt's frame.
#[derive(Debug, Clone)]
pub struct ShirtFrameSetup {
    /// Finds the shirt in a frame without the arms.
    pub locator: ClothLocator,
    /// The reference place `[x, y]` (m): the mean training position.
    pub reference: [f64; 2],
    /// The kinematic model the frame moves the tools with.
    pub robot: Arc<Nextage>,
}

impl ShirtFrameSetup {
    /// Calibrates the locator on frames without the arms of `world` with
    /// the shirt at each of `places` (the training positions) and 3 to 4
    /// mm from each in four directions ([`calibration_places`]), and sets
    /// the reference place to the mean of `places`.
    ///
    /// # Errors
    /// When a place cannot be simulated or the calibration fails.
    pub fn calibrate(world: &WorldConfig, places: &[ShirtPosition]) -> Result<Self> {
        let reference = reference_place(places)?;
        let robot = Arc::new(Nextage::bundled()?);
        let (cloth, other) = foldsim::scene_colours();
        let views = calibration_places(places)
            .iter()
            .map(|p| Ok((clear_view(world, robot.clone(), p)?, [p.x, p.y])))
            .collect::<Result<Vec<_>>>()?;
        let locator = ClothLocator::calibrate(Palette { cloth, other }, &views)
            .map_err(|e| anyhow::anyhow!("calibrating the shirt locator: {e}"))?;
        Ok(ShirtFrameSetup {
            locator,
            reference,
            robot,
        })
    }

    /// Where the shirt in `view` (a frame without the arms) lies.
    ///
    /// # Errors
    /// When the frame does not fit `world`'s camera or shows no shirt.
    pub fn locate(&self, world: &WorldConfig, view: &[u8]) -> Result<[f64; 2]> {
        let (w, h) = (world.camera.width as usize, world.camera.height as usize);
        let image = Image::new(w, h, view.to_vec()).map_err(|e| anyhow::anyhow!(e.0))?;
        self.locator
            .locate(&image)
            .map_err(|e| anyhow::anyhow!("locating the shirt: {e}"))
    }

    /// The trial's motor frame: the network's folds moved from the
    /// reference place to `located` (where the camera shows the shirt), or
    /// left at the reference place without a location (camera cut off).
    pub fn frame(&self, located: Option<[f64; 2]>) -> MovedFrame {
        let shift = located.map_or([0.0, 0.0], |p| {
            [p[0] - self.reference[0], p[1] - self.reference[1]]
        });
        MovedFrame::shifted(self.robot.clone(), shift)
    }
}

/// The mean of `places`.
///
/// # Errors
/// When there are none.
pub fn reference_place(places: &[ShirtPosition]) -> Result<[f64; 2]> {
    ensure!(
        !places.is_empty(),
        "no training positions to take the reference place from"
    );
    let n = places.len() as f64;
    Ok([
        places.iter().map(|p| p.x).sum::<f64>() / n,
        places.iter().map(|p| p.y).sum::<f64>() / n,
    ])
}

/// Where the locator is calibrated: each of `places` and four more around
/// it, shifted by [`crate::experiment::Budget::SECOND_OFFSETS`] (3 to 4 mm,
/// in four directions), as one would lay a shirt at marked places around
/// each training position to calibrate a real camera. Never nearer the
/// test-only positions than that.
pub fn calibration_places(places: &[ShirtPosition]) -> Vec<ShirtPosition> {
    let mut all = Vec::with_capacity(places.len() * 5);
    for p in places {
        all.push(p.clone());
        for (k, d) in crate::experiment::Budget::SECOND_OFFSETS.iter().enumerate() {
            let label = format!("{}~{k}", p.label);
            all.push(ShirtPosition::new(label, p.x + d[0], p.y + d[1]));
        }
    }
    all
}

fn clear_view(world: &WorldConfig, robot: Arc<Nextage>, p: &ShirtPosition) -> Result<Image> {
    let mut w = World::with_robot(world.clone(), robot, p)
        .with_context(|| format!("the shirt at '{}'", p.label))?;
    let mut b = vec![0u8; world.camera.frame_len()];
    w.render_without_arms_into(&mut b)?;
    let (cw, ch) = (world.camera.width as usize, world.camera.height as usize);
    Image::new(cw, ch, b).map_err(|e| anyhow::anyhow!(e.0))
}

/// Moves a run of dual-arm joint rows so that both tool frames move by
/// `motion`, row by row through a [`MovedFrame`] (each row's IK started
/// from the previous row's result, as in the trials).
///
/// # Errors
/// When a row cannot be moved to within 0.1 mm.
pub fn move_rows(
    robot: &Arc<Nextage>,
    rows: &mut [DualArmAngles],
    motion: &Isometry3<f64>,
    what: &str,
) -> Result<()> {
    let mut frame = MovedFrame::new(robot.clone(), *motion);
    for (t, q) in rows.iter_mut().enumerate() {
        frame
            .to_robot(q)
            .map_err(|e| anyhow::anyhow!("{what} step {t}: {e}"))?;
        ensure!(
            frame.worst_error() <= MAX_MOVE_ERROR,
            "{what} step {t}: the fold cannot be moved to the reference place (tool {:.2} mm off)",
            frame.worst_error() * 1e3
        );
    }
    Ok(())
}

/// The translation that moves a fold done with the shirt at `from` to one
/// done with it at `to`.
pub fn shift(from: [f64; 2], to: [f64; 2]) -> Isometry3<f64> {
    Isometry3::translation(to[0] - from[0], to[1] - from[1], 0.0)
}

/// Moves every sequence of `dataset` into the shirt's frame: its joint
/// rows moved from its shirt position (its metadata's) to `reference`.
///
/// # Errors
/// When a sequence has no shirt position or a row cannot be moved.
pub fn to_shirt_frame(
    dataset: &mut Dataset,
    robot: &Arc<Nextage>,
    reference: [f64; 2],
) -> Result<()> {
    let mut joints = dataset.group(ChannelLayout::JOINTS)?;
    let steps = dataset.steps();
    let width = joints.len() / (dataset.len() * steps).max(1);
    ensure!(
        width == DUAL_ARM_DOF,
        "the dataset has {width} joint channels, the shirt's frame moves {DUAL_ARM_DOF}"
    );
    for (n, seq) in joints.chunks_exact_mut(steps * width).enumerate() {
        let meta = dataset.sequence_meta(n)?;
        let p = meta
            .object_position
            .as_ref()
            .with_context(|| format!("sequence {n} has no shirt position"))?;
        let mut rows: Vec<DualArmAngles> = seq
            .chunks_exact(width)
            .map(|r| std::array::from_fn(|k| f64::from(r[k])))
            .collect();
        move_rows(
            robot,
            &mut rows,
            &shift([p.x, p.y], reference),
            &format!("sequence {n} ({})", p.label),
        )?;
        for (dst, src) in seq.chunks_exact_mut(width).zip(&rows) {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = *s as f32;
            }
        }
    }
    dataset.set_group(ChannelLayout::JOINTS, &joints)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nextage::nalgebra::Point3;
    use nextage::{Arm, IkOptions, IkTarget, NamedPose};
    use sequencer::{ObjectPosition, SequenceMeta, TaskSet};

    /// Both hands pointing down over the table at `x`.
    fn over_the_table(robot: &Nextage, x: f64) -> DualArmAngles {
        let mut j = NamedPose::Initial.joints();
        for (arm, y) in [(Arm::Right, -0.12), (Arm::Left, 0.12)] {
            let t = IkTarget::pointing_down(Point3::new(x, y, -0.12));
            let r = robot
                .solve_ik(arm, &t, j.arm(arm), 0.0, &IkOptions::default())
                .unwrap();
            *j.arm_mut(arm) = r.q_array::<6>().unwrap();
        }
        j.arms()
    }

    fn dataset(position: Option<ObjectPosition>, rows: &[DualArmAngles]) -> Dataset {
        let tasks = TaskSet::table_one();
        let schedule = tasks.schedule("pattern1").unwrap();
        let layout = ChannelLayout::nextage();
        let (w, n) = (layout.width(), schedule.len());
        let mut values = vec![0.5f32; n * w];
        let joints = layout.range(ChannelLayout::JOINTS).unwrap();
        for t in 0..n {
            let q = &rows[t % rows.len()];
            for (k, c) in joints.clone().enumerate() {
                values[t * w + c] = q[k] as f32;
            }
        }
        let mut seq = SequenceMeta::new(schedule);
        if let Some(p) = position {
            seq = seq.with_position(p);
        }
        let meta = sequencer::DatasetMeta {
            layout,
            sequences: vec![seq],
            attributes: Default::default(),
        };
        Dataset::new(meta, values, None).unwrap()
    }

    #[test]
    fn a_sequence_moves_to_the_reference_place_by_its_shirts_offset() {
        let robot = Arc::new(Nextage::bundled().unwrap());
        let rows = [over_the_table(&robot, 0.31), over_the_table(&robot, 0.33)];
        let mut ds = dataset(Some(ObjectPosition::new("p4", 0.33, 0.02)), &rows);
        let before = ds.group(ChannelLayout::JOINTS).unwrap();
        to_shirt_frame(&mut ds, &robot, [0.30, 0.0]).unwrap();
        let after = ds.group(ChannelLayout::JOINTS).unwrap();
        for t in [0, 1, 100] {
            let q = |v: &[f32]| -> DualArmAngles {
                std::array::from_fn(|k| f64::from(v[t * DUAL_ARM_DOF + k]))
            };
            let (a, b) = (
                robot.tool_points(&q(&before)).unwrap(),
                robot.tool_points(&q(&after)).unwrap(),
            );
            for k in 0..2 {
                let d = b[k] - a[k];
                assert!(
                    (d.x + 0.03).abs() < 2e-4 && (d.y + 0.02).abs() < 2e-4 && d.z.abs() < 2e-4,
                    "step {t} arm {k}: moved by {d:?}"
                );
            }
        }
        // The other channels stay as they were.
        assert_eq!(ds.group(ChannelLayout::GRIPPERS).unwrap()[0], 0.5);
        // Without a shirt position there is nothing to move from.
        let mut bare = dataset(None, &rows);
        let e = to_shirt_frame(&mut bare, &robot, [0.30, 0.0]).unwrap_err();
        assert!(e.to_string().contains("no shirt position"), "{e}");
        assert!(reference_place(&[]).is_err());
        let places = calibration_places(&[ShirtPosition::new("p1", 0.27, -0.01)]);
        assert_eq!(places.len(), 5);
        assert!(places
            .iter()
            .skip(1)
            .all(|p| (p.x - 0.27).hypot(p.y + 0.01) < 0.0037));
    }
}
