//! The motor frame and the cloth locator on the simulated cell: the shirt
//! found from frames without the arms, and the fold moved with it.
#![cfg(feature = "sim")]

use std::sync::Arc;

use controller::{ClothLocator, Image, MotorFrame, MovedFrame, Palette};
use foldsim::{ShirtPosition, World, WorldConfig};
use nextage::nalgebra::Isometry3;
use nextage::{NamedPose, Nextage};

fn palette() -> Palette {
    let (cloth, other) = foldsim::scene_colours();
    Palette { cloth, other }
}

fn clear_view(x: f64, y: f64) -> Image {
    let mut config = WorldConfig::default();
    // The wide layout's reach box (its nearest place needs x from 0.17 m).
    config.cell.reach_x = [0.17, 0.43];
    let (w, h) = (config.camera.width, config.camera.height);
    let mut world = World::new(config, &ShirtPosition::new("p", x, y)).unwrap();
    let mut b = vec![0u8; world.config().camera.frame_len()];
    world.render_without_arms_into(&mut b).unwrap();
    Image::new(w as usize, h as usize, b).unwrap()
}

/// Calibrated on the wide layout's training places (the double budget's
/// eight), the locator finds the shirt at places it was not calibrated
/// on, in between and around them: within 1 mm sideways and 3 mm in
/// depth. The renderer samples each pixel at 2 x 2 points, so the
/// shirt's long straight edges across the view (hem, shoulders) jump by
/// half a pixel, about 2 mm in depth, at once.
#[test]
fn the_locator_finds_the_shirt_between_its_calibration_places() {
    let places = [
        [0.255, -0.02],
        [0.285, 0.02],
        [0.315, -0.02],
        [0.345, 0.02],
        [0.258, -0.022],
        [0.282, 0.022],
        [0.317, -0.017],
        [0.343, 0.017],
    ];
    let views: Vec<_> = places
        .iter()
        .map(|p| (clear_view(p[0], p[1]), *p))
        .collect();
    let locator = ClothLocator::calibrate(palette(), &views).unwrap();
    assert!(
        locator.residual() < 0.002,
        "residual {}",
        locator.residual()
    );
    let (mut worst_x, mut worst_y): (f64, f64) = (0.0, 0.0);
    for p in [
        [0.27, 0.0],
        [0.33, 0.0],
        [0.30, 0.01],
        [0.26, -0.015],
        [0.34, 0.018],
        [0.2873, 0.0042],
    ] {
        let got = locator.locate(&clear_view(p[0], p[1])).unwrap();
        let (ex, ey) = ((got[0] - p[0]).abs(), (got[1] - p[1]).abs());
        println!(
            "shirt at {p:?}: located {:.2} mm off in depth, {:.2} mm sideways",
            ex * 1e3,
            ey * 1e3
        );
        worst_x = worst_x.max(ex);
        worst_y = worst_y.max(ey);
    }
    assert!(
        worst_x < 0.003 && worst_y < 0.001,
        "worst {worst_x} m in depth, {worst_y} m sideways"
    );
}

#[test]
fn the_locator_names_what_it_cannot_work_with() {
    let v = clear_view(0.3, 0.0);
    let line: Vec<_> = [[0.27, 0.0], [0.30, 0.0], [0.33, 0.0]]
        .iter()
        .map(|p| (clear_view(p[0], p[1]), *p))
        .collect();
    let e = ClothLocator::calibrate(palette(), &line).unwrap_err();
    assert!(e.0.contains("line"), "{e}");
    let e = ClothLocator::calibrate(palette(), &[(v.clone(), [0.3, 0.0])]).unwrap_err();
    assert!(e.0.contains("at least 3"), "{e}");
    let nan = vec![(v.clone(), [f64::NAN, 0.0]); 3];
    assert!(ClothLocator::calibrate(palette(), &nan)
        .unwrap_err()
        .0
        .contains("not finite"));
    let table = Image::new(
        v.width,
        v.height,
        [198u8, 184, 160].repeat(v.width * v.height),
    )
    .unwrap();
    let e = ClothLocator::pixel_centroid(&palette(), &table).unwrap_err();
    assert!(e.0.contains("0 cloth pixels"), "{e}");
}

/// The frame moves the commanded tool points by the shift and maps the
/// measured joints back; the identity maps nothing.
#[test]
fn a_moved_frame_shifts_the_tools_both_ways() {
    let robot = Arc::new(Nextage::bundled().unwrap());
    let q = NamedPose::Initial.joints().arms();
    let mut frame = MovedFrame::shifted(robot.clone(), [0.03, -0.02]);
    let mut cmd = q.to_vec();
    frame.to_robot(&mut cmd).unwrap();
    let a = robot.tool_points(&q).unwrap();
    let b = robot.tool_points(&cmd.clone().try_into().unwrap()).unwrap();
    for k in 0..2 {
        let d = b[k] - a[k];
        assert!((d.x - 0.03).abs() < 1e-5 && (d.y + 0.02).abs() < 1e-5 && d.z.abs() < 1e-5);
    }
    frame.to_policy(&mut cmd).unwrap();
    for (x, y) in cmd.iter().zip(&q) {
        assert!((x - y).abs() < 1e-4);
    }
    assert!(frame.worst_error() < 1e-5);
    let mut same = q.to_vec();
    MovedFrame::new(robot, Isometry3::identity())
        .to_robot(&mut same)
        .unwrap();
    assert_eq!(same, q.to_vec());
    assert!(frame.to_robot(&mut [0.0; 3]).is_err());
}
