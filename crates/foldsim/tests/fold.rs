//! Fold geometry: reflections, stacking, and the folds the grippers make.

mod common;

use common::{dist, perform, world_at};
use foldsim::{
    test_positions, training_positions, Cloth, FoldLine, Part, ShirtSpec, Subtask, ON_LINE,
};
use proptest::prelude::*;

fn flat(k: usize) -> Cloth {
    Cloth::new(&ShirtSpec::default(), &test_positions()[k]).unwrap()
}

fn seam_line(c: &Cloth) -> FoldLine {
    let lm = c.landmarks();
    let p = |i: usize| c.positions()[i];
    FoldLine::through(p(lm.left_seam[0]), p(lm.left_seam[1]), p(lm.centre)).unwrap()
}

#[test]
fn the_mesh_is_a_t_shirt() {
    let c = flat(0);
    let spec = ShirtSpec::default();
    let count = |part| c.parts().iter().filter(|&&p| p == part).count();
    // Sleeves: 14 columns beyond the seam by 13 rows each.
    assert_eq!(count(Part::LeftSleeve), 14 * 13);
    assert_eq!(count(Part::RightSleeve), 14 * 13);
    assert_eq!(c.len(), 1354);
    let b = c.bounds();
    assert!((b[2] - b[0] - spec.body_length).abs() < 1e-12);
    assert!((b[3] - b[1] - spec.span()).abs() < 1e-12);
    // Every triangle is counter-clockwise seen from above: the front faces up.
    assert_eq!(c.front_up_fraction(), 1.0);
    assert!(c.is_resting() && c.levels() == 1);
}

#[test]
fn a_sleeve_fold_reflects_exactly_the_sleeve() {
    let before = flat(0);
    let line = seam_line(&before);
    let mut after = before.clone();
    let moved = after.fold(&line);
    let sleeve: Vec<usize> = (0..before.len())
        .filter(|&i| before.parts()[i] == Part::LeftSleeve)
        .collect();
    assert_eq!(moved, sleeve.len());
    for i in 0..before.len() {
        let (p, q) = (before.positions()[i], after.positions()[i]);
        if before.parts()[i] == Part::LeftSleeve {
            let r = line.reflect(p);
            assert!(dist(q, r) < 1e-12, "particle {i}: {q:?} vs {r:?}");
            assert_eq!(after.orders()[i], 1, "the sleeve lies on top");
        } else {
            assert_eq!(p, q, "body particle {i} moved");
            assert_eq!(after.orders()[i], 0);
        }
    }
    // The folded sleeve shows its back.
    let f = after.front_up_fraction();
    assert!((0.8..0.9).contains(&f), "{f}");
}

#[test]
fn the_robot_folds_the_sleeve_along_the_seam() {
    // The nominal demonstration grasps the sleeve and releases it at the
    // mirror image across the seam: the gripper-made fold is the exact
    // seam fold up to the IK tolerance.
    let p = &training_positions()[1];
    let mut world = world_at(p);
    let before = world.cloth().clone();
    let mut exact = before.clone();
    exact.fold(&seam_line(&before));
    perform(&mut world, Subtask::A, None);
    let got = world.cloth();
    for i in 0..before.len() {
        let d = dist(got.positions()[i], exact.positions()[i]);
        assert!(
            d < 1e-4,
            "particle {i} ({:?}) is {d} m off",
            before.parts()[i]
        );
        let on_seam = (before.local_positions()[i][1] - 0.08).abs() < 1e-9;
        if !on_seam {
            assert_eq!(got.orders()[i], exact.orders()[i], "particle {i}");
        }
    }
}

#[test]
fn the_two_handed_fold_reflects_the_bottom_half() {
    let p = &test_positions()[1];
    let mut world = world_at(p);
    let before = world.cloth().clone();
    perform(&mut world, Subtask::C, None);
    let after = world.cloth();
    let line = FoldLine::new([p.x, p.y], [1.0, 0.0]).unwrap();
    for i in 0..before.len() {
        let (q, u) = (before.positions()[i], before.local_positions()[i][0]);
        let want = if u < -1e-9 { line.reflect(q) } else { q };
        let d = dist(after.positions()[i], want);
        assert!(d < 1e-4, "particle {i} at u = {u}: {d} m off");
    }
}

#[test]
fn layers_stack_and_later_folds_carry_earlier_ones() {
    let mut c = flat(2);
    c.fold(&seam_line(&c));
    let after_a = c.clone();
    let lm = *c.landmarks();
    let centre = c.positions()[lm.centre];
    let collar = c.positions()[lm.collar];
    // Fold in half toward the right: the left half goes over.
    let left = FoldLine::through(centre, collar, [centre[0], centre[1] - 1.0]).unwrap();
    c.fold(&left);
    let sleeve: Vec<usize> = (0..c.len())
        .filter(|&i| c.parts()[i] == Part::LeftSleeve)
        .collect();
    for &i in &sleeve {
        assert!(
            dist(c.positions()[i], after_a.positions()[i]) > 1e-3,
            "the sleeve moves again"
        );
        assert!(left.signed_distance(c.positions()[i]) > 0.0);
    }
    // The flap turned over: the sleeve that was on top of the left half is
    // now under the rest of it, and the whole flap is above the right half.
    let flap_body: Vec<usize> = (0..c.len())
        .filter(|&i| {
            c.parts()[i] == Part::Body && left.signed_distance(after_a.positions()[i]) < -ON_LINE
        })
        .collect();
    let right_half: Vec<usize> = (0..c.len())
        .filter(|&i| left.signed_distance(after_a.positions()[i]) >= -ON_LINE)
        .collect();
    let max = |v: &[usize]| v.iter().map(|&i| c.orders()[i]).max().unwrap();
    let min = |v: &[usize]| v.iter().map(|&i| c.orders()[i]).min().unwrap();
    assert!(max(&sleeve) < min(&flap_body));
    assert!(min(&sleeve) > max(&right_half));
    assert_eq!(c.levels(), 3);
}

#[test]
fn a_line_missing_the_cloth_folds_nothing() {
    let mut c = flat(0);
    let b = c.bounds();
    let line = FoldLine::new([b[0] - 0.05, 0.0], [1.0, 0.0]).unwrap();
    assert_eq!(c.fold(&line), 0);
    assert_eq!(c, flat(0));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Any fold reflects exactly the particles on the grasped side, stacks
    /// them on top, leaves the rest alone, never grows the silhouette and
    /// leaves nothing on the grasped side.
    #[test]
    fn a_fold_is_a_reflection_of_one_side(
        px in 0.20f64..0.36, py in -0.16f64..0.16, angle in 0.0f64..std::f64::consts::TAU, k in 0usize..6,
    ) {
        let before = flat(k);
        let line = FoldLine::new([px, py], [angle.cos(), angle.sin()]).unwrap();
        let mut after = before.clone();
        let moved = after.fold(&line);
        let mut count = 0;
        let mut top_rest = 0;
        let mut min_flap = u32::MAX;
        for i in 0..before.len() {
            let p = before.positions()[i];
            let q = after.positions()[i];
            if line.signed_distance(p) < -ON_LINE {
                count += 1;
                prop_assert!(dist(q, line.reflect(p)) < 1e-12);
                min_flap = min_flap.min(after.orders()[i]);
            } else {
                prop_assert_eq!(p, q);
                top_rest = top_rest.max(after.orders()[i]);
            }
            prop_assert!(line.signed_distance(q) >= -1e-9);
        }
        prop_assert_eq!(moved, count);
        if count > 0 && count < before.len() {
            prop_assert!(min_flap > top_rest);
        }
        let bounds = {
            let (a, b) = (before.bounds(), after.bounds());
            [a[0].min(b[0]) - 0.01, a[1].min(b[1]) - 0.01, a[2].max(b[2]) + 0.01, a[3].max(b[3]) + 0.01]
        };
        let a0 = before.silhouette(bounds, 0.001).area();
        let a1 = after.silhouette(bounds, 0.001).area();
        prop_assert!(a1 <= a0 + 0.0015, "area {a0} -> {a1}");
    }
}
