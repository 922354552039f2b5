//! The whole mission closed loop on a short scenario: success and no collision.

use robot::sim::scenario::Scenario;
use robot::sim::{SimConfig, Simulation};

const SHORT: &str = r#"
name = "short"
duration = 120.0
robot = [0.0, 0.0, 0.0]
trolley = [5.5, 0.8, 0.2]
return_spot = [1.5, -1.5, 3.14159]
[[discs]]
centre = [2.5, 1.6]
radius = 0.3
[[people]]
waypoints = [[3.0, -3.0], [3.0, 4.0]]
speed = 1.2
delay = 1.0
looped = false
"#;

#[test]
fn short_scenario_succeeds_without_collision() {
    let scenario = Scenario::from_toml(SHORT).unwrap();
    let config = SimConfig {
        lidar_points: 4000,
        ..SimConfig::default()
    };
    let mut sim = Simulation::new(&scenario, config, 7).unwrap();
    let m = sim.run(|_| {});
    assert!(m.success, "{m:#?}");
    assert_eq!(m.collisions_static + m.collisions_person, 0, "{m:#?}");
    let [pos, yaw] = m.docking_error.unwrap();
    assert!(pos < 0.03 && yaw < 0.03, "{m:#?}");
    assert!(m.fov_kept > 0.95, "{m:#?}");
    assert!(robot::sim::plot::svg(&sim).starts_with("<svg"));
}

#[test]
fn scenario_files_parse() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            Scenario::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            n += 1;
        }
    }
    assert!(n >= 4);
}

#[test]
fn a_governor_braking_harder_than_the_base_or_invalid_is_refused() {
    use robot::control::governor::GovernorConfig;
    let scenario = Scenario::from_toml(SHORT).unwrap();
    let mut config = SimConfig::default();
    config.planner.governor = Some(GovernorConfig {
        decel: 2.0 * config.base.a_max,
        ..GovernorConfig::default()
    });
    let err = Simulation::new(&scenario, config, 7)
        .unwrap_err()
        .to_string();
    assert!(err.contains("acceleration limit"), "{err}");
    config.planner.governor = Some(GovernorConfig {
        margin: f64::NAN,
        ..GovernorConfig::default()
    });
    let err = Simulation::new(&scenario, config, 7)
        .unwrap_err()
        .to_string();
    assert!(err.contains("governor settings"), "{err}");
}
