//! Helpers shared by the integration tests.
#![allow(dead_code)]

use foldsim::{Demonstration, ShirtPosition, Subtask, World, WorldConfig};

/// A world with the default cell and the shirt at `p`.
pub fn world_at(p: &ShirtPosition) -> World {
    World::new(WorldConfig::default(), p).expect("the default cell works at the standard positions")
}

/// Plays a demonstration in the world.
pub fn play(world: &mut World, demo: &Demonstration) {
    for (q, g) in demo.joints.iter().zip(&demo.grippers) {
        world
            .command(q, g)
            .expect("demonstration commands are valid");
    }
}

/// Plans `subtask` from the world's cloth (nominal when `seed` is None) and
/// plays it.
pub fn perform(world: &mut World, subtask: Subtask, seed: Option<u64>) -> Demonstration {
    let demo = world
        .demonstrator()
        .plan(subtask, world.cloth(), seed)
        .expect("the demonstrator reaches the standard positions");
    play(world, &demo);
    demo
}

/// Horizontal distance between two points.
pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}
