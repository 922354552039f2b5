//! The closed loop with AMCL and tracked obstacles instead of the truth: the pose error stays
//! small, a lost localisation stops the robot until it is found again, a blind scanner stops
//! it and fails the run after the timeout.

use robot::sim::estimation::LocalizationMode;
use robot::sim::scenario::Scenario;
use robot::sim::{SimConfig, Simulation};

const HALL: &str = r#"
name = "small hall"
duration = 120.0
robot = [1.5, 2.0, 0.0]
trolley = [8.0, 3.0, 0.2]
return_spot = [2.0, 5.0, 3.14159]
[[walls]]
from = [0.0, 0.0]
to = [11.0, 0.0]
[[walls]]
from = [11.0, 0.0]
to = [11.0, 7.0]
[[walls]]
from = [11.0, 7.0]
to = [0.0, 7.0]
[[walls]]
from = [0.0, 7.0]
to = [0.0, 0.0]
[[discs]]
centre = [4.0, 4.5]
radius = 0.35
[[people]]
waypoints = [[5.0, 6.0], [5.0, 1.0]]
speed = 1.0
delay = 1.0
"#;

fn amcl_config() -> SimConfig {
    SimConfig {
        lidar_points: 3000,
        localization_mode: LocalizationMode::Amcl,
        ..SimConfig::default()
    }
}

#[test]
fn amcl_in_the_loop_keeps_the_pose_error_small() {
    let scenario = Scenario::from_toml(HALL).unwrap();
    let mut sim = Simulation::new(&scenario, amcl_config(), 3).unwrap();
    for _ in 0..80 {
        sim.step();
    }
    let m = sim.metrics();
    let e = m.estimation.clone().unwrap();
    assert!(e.mean_position_error < 0.03, "{e:#?}");
    assert!(e.mean_heading_error < 0.01, "{e:#?}");
    assert_eq!(e.lost_steps, 0, "{e:#?}");
    assert_eq!(m.collisions_static + m.collisions_person, 0, "{m:#?}");
    let start = sim.log[0].pose;
    let now = sim.log[sim.log.len() - 1].pose;
    assert!(
        (now[0] - start[0]).hypot(now[1] - start[1]) > 1.0,
        "the robot drove"
    );
}

#[test]
fn lost_localisation_stops_the_robot_until_relocalised() {
    let scenario = Scenario::from_toml(HALL).unwrap();
    let mut sim = Simulation::new(&scenario, amcl_config(), 4).unwrap();
    for _ in 0..40 {
        sim.step();
    }
    sim.reset_localization();
    sim.step();
    let last = sim.log[sim.log.len() - 1];
    assert_eq!(last.stage, "stopped");
    assert_eq!(last.cmd, [0.0, 0.0]);
    // the base brakes while lost, and global localisation finds the pose again
    let mut recovered = false;
    for _ in 0..50 {
        sim.step();
        if sim.log[sim.log.len() - 1].stage != "stopped" {
            recovered = true;
            break;
        }
    }
    assert!(recovered, "relocalised within 5 s");
    let m = sim.metrics();
    assert!(m.events.get("LocalizationLost").copied().unwrap_or(0) >= 1);
    assert!(m.failure.is_none(), "{m:#?}");
    assert_eq!(m.collisions_static + m.collisions_person, 0);
}

#[test]
fn blind_scanner_stops_the_robot_and_fails_after_the_timeout() {
    let scenario = Scenario::from_toml(HALL).unwrap();
    let mut config = amcl_config();
    config.estimation.laser.dropout = 1.0;
    config.estimation.lost_timeout = 2.0;
    let mut sim = Simulation::new(&scenario, config, 5).unwrap();
    let m = sim.run(|_| {});
    assert_eq!(m.failure.as_deref(), Some("LocalizationLost"), "{m:#?}");
    assert!(m.time < 3.0, "{}", m.time);
    assert!(
        sim.log
            .iter()
            .all(|l| l.stage == "stopped" && l.cmd == [0.0, 0.0])
    );
    let [x, y, _] = sim.log[sim.log.len() - 1].pose;
    assert!((x - 1.5).hypot(y - 2.0) < 0.01, "did not move");
}
