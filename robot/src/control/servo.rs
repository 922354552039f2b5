//! The visual-servoing baseline (the prior work the paper compares with): steer so that the
//! target stays centred in the sensor's image (its bearing is zero) and drive forward until it
//! is at a stopping distance. It has no obstacle model and no notion of the target's
//! orientation.
//!
//! The bearing of the trolley's bounding-box centre is the bearing of the trolley's centre seen
//! from the robot; the mission gives it the camera's (then the LiDAR's) estimate of that point.

use serde::Serialize;

use crate::perception::PlanarPose;
use crate::perception::model::wrap_angle;

/// Visual-servoing gains and speeds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ServoConfig {
    /// Turn rate per radian of bearing (1/s).
    pub gain: f64,
    /// Forward speed far from the target (m/s).
    pub speed: f64,
    /// Forward speed while docking (m/s).
    pub dock_speed: f64,
    /// The speed falls linearly to zero over this distance before the stop (m) ...
    pub slow_down: f64,
    /// ... and over this one while docking (m).
    pub dock_slow_down: f64,
    /// Largest turn rate (rad/s).
    pub w_max: f64,
}

impl Default for ServoConfig {
    fn default() -> Self {
        Self {
            gain: 1.5,
            speed: 0.8,
            dock_speed: 0.2,
            slow_down: 1.0,
            dock_slow_down: 0.3,
            w_max: 1.0,
        }
    }
}

/// Bearing (rad, positive to the left) and range (m) of `point` from `pose`.
#[must_use]
pub fn bearing_range(pose: &PlanarPose, point: [f64; 2]) -> (f64, f64) {
    let (x, y) = pose.inverse().transform_point(point[0], point[1]);
    (y.atan2(x), x.hypot(y))
}

/// The servo command: turn towards `point`, drive forward at up to `speed` (less while the
/// bearing is large, and linearly less over the last `slow_down` metres) until `point` is
/// `stop` metres away. Non-finite input gives a stop.
#[must_use]
pub fn servo(
    config: &ServoConfig,
    pose: &PlanarPose,
    point: [f64; 2],
    [stop, speed, slow_down]: [f64; 3],
) -> [f64; 2] {
    let (bearing, range) = bearing_range(pose, point);
    if !(bearing.is_finite() && range.is_finite()) {
        return [0.0, 0.0];
    }
    let w = (config.gain * bearing).clamp(-config.w_max, config.w_max);
    let ahead = ((range - stop) / slow_down.max(1e-3)).clamp(0.0, 1.0);
    let v = speed * ahead * bearing.cos().max(0.0);
    [v, w]
}

/// Turn in place to `heading`.
#[must_use]
pub fn turn_to(config: &ServoConfig, pose: &PlanarPose, heading: f64) -> [f64; 2] {
    let e = wrap_angle(heading - pose.theta);
    if !e.is_finite() {
        return [0.0, 0.0];
    }
    [0.0, (config.gain * e).clamp(-config.w_max, config.w_max)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn servo_centres_the_target_and_stops_at_the_distance() {
        let c = ServoConfig::default();
        let pose = PlanarPose::new(0.0, 0.0, 0.0);
        // target to the left: turn left, drive forward more slowly
        let [v, w] = servo(&c, &pose, [5.0, 1.0], [2.0, c.speed, 1.0]);
        assert!(w > 0.0 && v > 0.0 && v < c.speed, "{v} {w}");
        // straight ahead and far: full speed, no turn
        let [v, w] = servo(&c, &pose, [5.0, 0.0], [2.0, c.speed, 1.0]);
        assert!((v - c.speed).abs() < 1e-12 && w.abs() < 1e-12);
        // at the stopping distance: stopped
        let [v, _] = servo(&c, &pose, [2.0, 0.0], [2.0, c.speed, 1.0]);
        assert!(v.abs() < 1e-12);
        // behind: turn only
        let [v, w] = servo(&c, &pose, [-3.0, -0.1], [2.0, c.speed, 1.0]);
        assert!(v.abs() < 1e-12 && (w + c.w_max).abs() < 1e-12);
        // bad input: stop
        assert_eq!(
            servo(&c, &pose, [f64::NAN, 0.0], [2.0, c.speed, 1.0]),
            [0.0, 0.0]
        );
    }

    #[test]
    fn servo_loop_reaches_the_point_facing_it() {
        let c = ServoConfig::default();
        let mut p = PlanarPose::new(0.0, 0.0, 1.0);
        let target = [6.0, -2.0];
        for _ in 0..300 {
            let [v, w] = servo(&c, &p, target, [1.0, c.speed, c.slow_down]);
            p = PlanarPose::new(
                p.x + 0.1 * v * p.theta.cos(),
                p.y + 0.1 * v * p.theta.sin(),
                p.theta + 0.1 * w,
            );
        }
        let (bearing, range) = bearing_range(&p, target);
        assert!(bearing.abs() < 0.01 && (range - 1.0).abs() < 0.05, "{p:?}");
        let [_, w] = turn_to(&c, &p, p.theta + 0.3);
        assert!(w > 0.0);
    }
}
