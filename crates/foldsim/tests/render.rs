//! The head camera: determinism, what the images show, configuration.

mod common;

use common::{perform, world_at};
use foldsim::{
    test_positions, training_positions, ArmView, CameraConfig, Error, Image, Subtask, World,
    WorldConfig,
};

/// Fraction of pixels whose channels differ by more than 40 in sum.
fn changed_fraction(a: &Image, b: &Image) -> f64 {
    let n = a
        .data()
        .chunks_exact(3)
        .zip(b.data().chunks_exact(3))
        .filter(|(p, q)| {
            p.iter()
                .zip(q.iter())
                .map(|(x, y)| x.abs_diff(*y) as u32)
                .sum::<u32>()
                > 40
        })
        .count();
    n as f64 / (a.width() * a.height()) as f64
}

#[test]
fn rendering_is_deterministic() {
    let p = &training_positions()[1];
    let mut a = world_at(p);
    let mut b = world_at(p);
    let demo = a
        .demonstrator()
        .plan(Subtask::C, a.cloth(), Some(11))
        .unwrap();
    let mut c = a.clone();
    for (t, (q, g)) in demo.joints.iter().zip(&demo.grippers).enumerate() {
        a.command(q, g).unwrap();
        b.command(q, g).unwrap();
        c.command(q, g).unwrap();
        if t % 33 == 0 || t == 60 {
            let x = a.render();
            assert_eq!(
                x,
                a.render(),
                "step {t}: the same world renders the same twice"
            );
            assert_eq!(
                x,
                b.render(),
                "step {t}: two worlds in one state render the same"
            );
            assert_eq!(x, c.render(), "step {t}: a clone renders the same");
        }
    }
    // And after a reset and a replay.
    let end = a.render();
    a.reset(p).unwrap();
    common::play(&mut a, &demo);
    assert_eq!(a.render(), end);
}

#[test]
fn the_start_of_d_and_the_start_of_a_differ_although_both_follow_right() {
    let p = &test_positions()[2];
    // Start of A in pattern 1 (flat) and pattern 3 (after B); start of D
    // (after A, B, C). The robot is at home in all three.
    let mut world = world_at(p);
    let a_flat = world.render();
    perform(&mut world, Subtask::B, Some(1));
    let a_after_b = world.render();
    perform(&mut world, Subtask::A, Some(2));
    let c_start = world.render();
    perform(&mut world, Subtask::C, Some(3));
    let d_start = world.render();
    for (name, a) in [("flat", &a_flat), ("after B", &a_after_b)] {
        let mad = d_start.mean_abs_diff(a).unwrap();
        let frac = changed_fraction(&d_start, a);
        assert!(
            mad > 6.0,
            "start of A ({name}) vs start of D: mean difference {mad:.2}"
        );
        assert!(
            frac > 0.08,
            "start of A ({name}) vs start of D: {frac:.3} of the pixels changed"
        );
    }
    // Every fold shows: consecutive instruction-phase images differ too.
    for (x, y) in [
        (&a_flat, &a_after_b),
        (&a_after_b, &c_start),
        (&c_start, &d_start),
    ] {
        assert!(changed_fraction(x, y) > 0.02);
    }
}

#[test]
fn the_front_and_the_back_of_the_cloth_have_their_colours() {
    let p = &training_positions()[0];
    let mut world = world_at(p);
    let lm = *world.cloth().landmarks();
    let table = world.config().cell.table_top_z;
    let at = |w: &World, i: usize| {
        let q = w.cloth().positions()[i];
        let px = w.project([q[0], q[1], table]).unwrap();
        w.clone()
            .render()
            .pixel(px[0] as u32, px[1] as u32)
            .unwrap()
    };
    let centre = at(&world, lm.centre);
    assert!(centre[2] > centre[0] + 60, "front is blue: {centre:?}");
    let mid_sleeve = world.cloth().particle_at_local(0.045, 0.115).unwrap();
    perform(&mut world, Subtask::A, None);
    // The middle of the left sleeve now lies on the body, back up.
    let back = at(&world, mid_sleeve);
    assert!(back[0] > back[2] + 60, "back is yellow: {back:?}");
}

#[test]
fn the_camera_is_configurable() {
    let mut config = WorldConfig {
        camera: CameraConfig {
            width: 64,
            height: 48,
            supersample: 1,
            ..CameraConfig::default()
        },
        ..WorldConfig::default()
    };
    let mut world = World::new(config.clone(), &training_positions()[0]).unwrap();
    let img = world.render();
    assert_eq!(
        (img.width(), img.height(), img.data().len()),
        (64, 48, 64 * 48 * 3)
    );
    for ss in [3, 4] {
        config.camera.supersample = ss;
        let mut w = World::new(config.clone(), &training_positions()[0]).unwrap();
        assert!(
            w.render().mean_abs_diff(&img).unwrap() < 12.0,
            "supersampling only smooths"
        );
    }
    config.camera.width = 4;
    assert!(matches!(
        World::new(config.clone(), &training_positions()[0]),
        Err(Error::InvalidConfig { .. })
    ));
    config.camera = CameraConfig {
        horizontal_fov_deg: f64::NAN,
        ..CameraConfig::default()
    };
    assert!(matches!(
        World::new(config, &training_positions()[0]),
        Err(Error::InvalidConfig { .. })
    ));
    assert!(matches!(
        Image::from_raw(2, 2, vec![0; 11]),
        Err(Error::ImageSize { expected: 12, .. })
    ));
}

#[test]
fn without_the_arms_the_camera_sees_only_the_cloth() {
    let p = &training_positions()[2];
    let mut seen = world_at(p);
    let view = |arms| {
        let mut config = WorldConfig::default();
        config.camera.arms = arms;
        World::new(config, p).unwrap()
    };
    let (mut clear, mut masked) = (view(ArmView::Transparent), view(ArmView::Masked));
    let start = clear.render();
    assert_eq!(
        masked.render(),
        start,
        "the masked view starts from the scene"
    );
    // Reach over the cloth without touching it (the first steps of A's
    // approach), then fold it and go home.
    let demo = seen
        .demonstrator()
        .plan(Subtask::A, seen.cloth(), None)
        .unwrap();
    let reach = 25;
    for (t, (q, g)) in demo.joints.iter().zip(&demo.grippers).enumerate() {
        for w in [&mut seen, &mut clear, &mut masked] {
            w.command(q, g).unwrap();
        }
        if t == reach {
            let arm = seen.render();
            assert!(
                changed_fraction(&start, &arm) > 0.01,
                "the arm moved in view"
            );
            assert_eq!(clear.render(), start, "an arm's move changes nothing");
            assert_eq!(masked.render(), start, "nor behind the mask");
        }
    }
    assert_eq!(seen.cloth().positions(), clear.cloth().positions());
    // Folded: the masked view shows the cloth where the arms have uncovered
    // it, and the fold is seen.
    let (folded, now) = (clear.render(), masked.render());
    assert!(changed_fraction(&start, &folded) > 0.02, "the fold is seen");
    assert!(
        changed_fraction(&folded, &now) < 0.01,
        "masked and transparent agree once the arms are home: {}",
        changed_fraction(&folded, &now)
    );
    // A reset starts the mask again.
    masked.reset(p).unwrap();
    assert_eq!(masked.render(), start);
}
