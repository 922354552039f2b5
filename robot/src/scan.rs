//! A 2D laser scan (the ROS `LaserScan` layout): ranges at evenly spaced angles in the
//! scanner's frame, which is the robot's frame (the scanner sits on the robot's centre, facing
//! forward). An invalid beam (no return within range, or a dropped reading) is `NaN`.

use crate::perception::PlanarPose;

/// One scan.
#[derive(Clone, Debug, PartialEq)]
pub struct Scan {
    /// Angle of the first beam (rad).
    pub angle_min: f64,
    /// Angle between beams (rad).
    pub angle_increment: f64,
    /// Largest valid range (m).
    pub range_max: f64,
    /// Ranges (m); `NaN` (or anything not in `(0, range_max)`) is invalid.
    pub ranges: Vec<f64>,
}

impl Scan {
    /// The angle of beam `i`.
    #[must_use]
    pub fn angle(&self, i: usize) -> f64 {
        self.angle_min + self.angle_increment * i as f64
    }

    /// Whether range `r` is a valid return.
    #[must_use]
    pub fn is_valid(&self, r: f64) -> bool {
        r.is_finite() && r > 0.0 && r < self.range_max
    }

    /// The valid beams `(index, angle, range)`, every `step`-th beam (`step` 0 is taken as 1).
    pub fn valid_beams(&self, step: usize) -> impl Iterator<Item = (usize, f64, f64)> + '_ {
        self.ranges
            .iter()
            .enumerate()
            .step_by(step.max(1))
            .filter(|(_, r)| self.is_valid(**r))
            .map(|(i, r)| (i, self.angle(i), *r))
    }

    /// Number of valid beams.
    #[must_use]
    pub fn valid_count(&self) -> usize {
        self.valid_beams(1).count()
    }

    /// The end points of the valid beams (every `step`-th) in the frame placed by `pose`.
    #[must_use]
    pub fn points(&self, pose: &PlanarPose, step: usize) -> Vec<[f64; 2]> {
        self.valid_beams(step)
            .map(|(_, a, r)| {
                let (x, y) = pose.transform_point(r * a.cos(), r * a.sin());
                [x, y]
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_ranges_are_skipped_and_points_are_placed() {
        let s = Scan {
            angle_min: -std::f64::consts::FRAC_PI_2,
            angle_increment: std::f64::consts::FRAC_PI_2,
            range_max: 10.0,
            ranges: vec![1.0, f64::NAN, 2.0, 10.0, -1.0],
        };
        assert_eq!(s.valid_count(), 2);
        let p = s.points(&PlanarPose::new(1.0, 0.0, std::f64::consts::FRAC_PI_2), 1);
        assert!(
            (p[0][0] - 2.0).abs() < 1e-12 && p[0][1].abs() < 1e-12,
            "{p:?}"
        );
        assert!(
            (p[1][0] + 1.0).abs() < 1e-12 && p[1][1].abs() < 1e-12,
            "{p:?}"
        );
    }
}
