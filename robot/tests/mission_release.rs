//! The main job end to end in the release profile (the CI runs it with
//! `cargo test --release -p robot --test mission_release`): the default airport hall, with the
//! generated NMPC solvers in the loop among static obstacles and walking people, succeeds
//! without a collision and docks within the targets. Skipped in the (unoptimised) test profile.

use robot::sim::scenario::Scenario;
use robot::sim::{SimConfig, Simulation};

#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "release profile only: cargo test --release -p robot --test mission_release"
)]
fn airport_hall_succeeds_without_collision_in_release() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/airport_hall.toml");
    let scenario = Scenario::load(std::path::Path::new(path)).unwrap();
    assert!(!scenario.people.is_empty(), "people walk in the hall");
    let mut sim = Simulation::new(&scenario, SimConfig::default(), 1).unwrap();
    let m = sim.run(|_| {});
    assert!(m.success, "{m:#?}");
    assert_eq!(m.final_stage, "done", "{m:#?}");
    assert_eq!(m.collisions_static + m.collisions_person, 0, "{m:#?}");
    assert!(m.min_clearance > 0.0, "{m:#?}");
    let [pos, yaw] = m.docking_error.unwrap();
    assert!(pos <= 0.02 && yaw <= 0.02, "{m:#?}");
    assert!(m.fov_kept >= 0.99, "{m:#?}");
}
