//! The simulated cell in the robot and camera roles.

use controller::sim::SimCell;
use controller::{Camera, Command, CommandError, Robot};
use foldsim::{home_joints, training_positions, Subtask, World, WorldConfig};

fn world() -> World {
    World::new(WorldConfig::default(), &training_positions()[0]).unwrap()
}

fn cmd(joints: &[f64], grippers: &[f64]) -> Command {
    Command {
        joints: joints.to_vec(),
        grippers: grippers.to_vec(),
    }
}

#[test]
fn the_world_is_a_robot_and_a_camera() {
    let mut w = world();
    let s = Robot::read(&mut w).unwrap();
    assert_eq!(s.joints, home_joints().to_vec());
    assert_eq!(s.grippers, vec![0.0, 0.0]);
    let f = w.capture().unwrap().unwrap();
    assert_eq!((f.width, f.height), (112, 112));
    assert_eq!(f.data, w.render().into_data());
}

#[test]
fn a_shared_cell_folds_through_the_roles() {
    let w = world();
    let demo = w
        .demonstrator()
        .plan(Subtask::B, w.cloth(), Some(3))
        .unwrap();
    let cell = SimCell::new(w);
    let before = cell.with(|w| w.cloth().clone()).unwrap();
    let (mut robot, mut camera) = (cell.robot(), cell.camera());
    let mut frames = Vec::new();
    for (q, g) in demo.joints.iter().zip(&demo.grippers) {
        robot.command(&cmd(q, g)).unwrap();
        frames.push(camera.capture().unwrap().unwrap());
    }
    let after = cell.with(|w| w.cloth().clone()).unwrap();
    assert!(
        after.max_displacement(&before).unwrap() > 0.05,
        "the sleeve was folded"
    );
    assert_ne!(frames[0], frames[131], "the camera sees the fold");
    assert_eq!(robot.read().unwrap().joints, home_joints().to_vec());
}

#[test]
fn refused_and_malformed_commands() {
    let cell = SimCell::new(world());
    let mut robot = cell.robot();
    let home = home_joints();
    let mut bad = home;
    bad[8] = 3.0; // LARM_JOINT2 only goes to 0.
    let e = robot.command(&cmd(&bad, &[0.0, 0.0])).unwrap_err();
    assert!(
        matches!(&e, CommandError::Rejected(m) if m.contains("LARM_JOINT2")),
        "{e}"
    );
    let mut nan = home;
    nan[3] = f64::NAN;
    assert!(matches!(
        robot.command(&cmd(&nan, &[0.0, 0.0])),
        Err(CommandError::Rejected(_))
    ));
    assert_eq!(
        robot.read().unwrap().joints,
        home.to_vec(),
        "a refused command changes nothing"
    );
    let e = robot.command(&cmd(&home[..11], &[0.0, 0.0])).unwrap_err();
    assert!(
        matches!(&e, CommandError::Failed(m) if m.contains("expected 12 channels, got 11")),
        "{e}"
    );
}

/// The controller's arm mask, computed from the joint angles and the
/// camera's calibration alone, covers every pixel where the simulator
/// draws an arm, over a whole demonstration, and not much more.
#[test]
fn the_arm_mask_covers_every_pixel_an_arm_is_drawn_on() {
    use foldsim::record::{record_sequence, RecordOptions};
    use foldsim::{ArmView, CameraConfig};
    let camera = |arms| CameraConfig {
        arms,
        ..CameraConfig::default()
    };
    let p = &training_positions()[1];
    let order = Subtask::parse_sequence("B-A").unwrap();
    let record = |arms| {
        let config = WorldConfig {
            camera: camera(arms),
            ..WorldConfig::default()
        };
        let mut w = World::new(config, p).unwrap();
        let r = record_sequence(&mut w, "p", &order, p, 3, &RecordOptions::default()).unwrap();
        (w, r)
    };
    let (world, drawn) = record(ArmView::Drawn);
    let (_, clear) = record(ArmView::Transparent);
    let mut mask = controller::sim::arm_mask(&world, controller::ArmMaskConfig::default()).unwrap();
    let px = 112 * 112;
    let (mut changed, mut covered, mut steps) = (0usize, 0usize, 0usize);
    for (s, c) in drawn.subtasks.iter().zip(&clear.subtasks) {
        assert_eq!(
            s.joints, c.joints,
            "the arms do not change the demonstration"
        );
        let (fd, fc) = (s.frames.as_ref().unwrap(), c.frames.as_ref().unwrap());
        for t in 0..s.steps() {
            let state = controller::RobotState {
                joints: s.joints[t * 12..(t + 1) * 12].to_vec(),
                grippers: s.grippers[t * 2..(t + 1) * 2].to_vec(),
            };
            let m = mask.covered(&state).unwrap();
            let (d, c) = (
                &fd[t * px * 3..(t + 1) * px * 3],
                &fc[t * px * 3..(t + 1) * px * 3],
            );
            for k in 0..px {
                if d[k * 3..k * 3 + 3] != c[k * 3..k * 3 + 3] {
                    assert!(
                        m[k],
                        "step {t} of {}: pixel {k} shows an arm the mask misses",
                        s.subtask
                    );
                    changed += 1;
                }
            }
            covered += m.iter().filter(|&&v| v).count();
            steps += 1;
        }
    }
    println!("{steps} steps: {changed} pixels drawn on, {covered} masked");
    assert!(
        changed > 50 * steps,
        "the arms are in view: {changed} pixels over {steps} steps"
    );
    // The mask's rim is a pixel wide: it covers at most half as much again.
    assert!(
        (covered as f64) < 1.5 * changed as f64,
        "{covered} pixels masked for {changed} drawn on"
    );
}

#[test]
fn the_view_with_the_arms_folded_away_is_the_scene_rendered_without_them() {
    use controller::adapters::NextageSafety;
    use controller::{ArmMaskConfig, ClearView, SystemClock};
    use nextage::NamedPose;
    for p in training_positions() {
        let w = World::new(WorldConfig::default(), &p).unwrap();
        let mut mask = controller::sim::arm_mask(&w, ArmMaskConfig::default()).unwrap();
        let off = w.robot().clamp_arms(&NamedPose::Off.joints().arms());
        let mut safety = NextageSafety::new(w.robot().as_ref().clone(), 0.1);
        let cell = SimCell::new(w);
        let (start, cloth, arm_free) = cell
            .with(|w| {
                let mut b = vec![0u8; w.config().camera.frame_len()];
                w.render_without_arms_into(&mut b).unwrap();
                (w.joints().to_vec(), w.cloth().clone(), b)
            })
            .unwrap();
        assert_ne!(
            arm_free,
            cell.with(|w| w.render().into_data()).unwrap(),
            "the arms are in view at the start"
        );
        let frame = ClearView::new(off.to_vec())
            .take(
                &mut cell.robot(),
                &mut cell.camera(),
                &mut SystemClock::default(),
                &mut safety,
                &mut mask,
            )
            .unwrap();
        assert!(
            frame.data == arm_free,
            "at {p:?}: the frame is the arm-free render, bit for bit"
        );
        cell.with(|w| {
            assert_eq!(w.joints().to_vec(), start, "back where they were");
            assert_eq!(w.cloth(), &cloth, "the shirt did not move");
            assert!(w.events().is_empty());
        })
        .unwrap();
    }
}
