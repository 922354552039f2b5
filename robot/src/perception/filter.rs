//! The paper's pose filter: the trolley is static most of the time, so a steady estimate is
//! smoothed (a scalar Kalman filter per coordinate with a static model and a small process
//! noise), sudden jumps are rejected, and when no measurement arrives (the trolley is out of the
//! camera's field of view) the last estimate is held and its age reported. A trolley that really
//! moved is re-acquired after a few consecutive measurements agree with each other.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::model::{PlanarPose, wrap_angle};

/// Errors of the filter.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum FilterError {
    /// A measurement or its uncertainty is not finite (or the uncertainty is not positive).
    #[error("non-finite or invalid measurement")]
    InvalidMeasurement,
    /// Time went backwards.
    #[error("time went backwards: {now} s after {last} s")]
    TimeWentBackwards {
        /// The time given.
        now: f64,
        /// The last time seen.
        last: f64,
    },
    /// A setting is out of range.
    #[error("invalid filter setting: {0}")]
    InvalidConfig(&'static str),
}

/// Settings of the filter.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FilterConfig {
    /// Position innovations beyond this (m) are jumps, rejected.
    pub jump_distance: f64,
    /// Heading innovations beyond this (rad) are jumps, rejected.
    pub jump_angle: f64,
    /// Consecutive mutually consistent rejected measurements that re-initialise the estimate.
    pub relocate_count: usize,
    /// Radius (m) within which rejected measurements count as consistent.
    pub relocate_radius: f64,
    /// Position random-walk intensity (m^2/s).
    pub process_noise_pos: f64,
    /// Heading random-walk intensity (rad^2/s).
    pub process_noise_yaw: f64,
    /// Estimates older than this (s) are reported as [`FilterStatus::Holding`].
    pub hold_after: f64,
    /// Estimates older than this (s) are reported as [`FilterStatus::Stale`].
    pub stale_after: f64,
}

impl Default for FilterConfig {
    fn default() -> Self {
        Self {
            jump_distance: 0.5,
            jump_angle: 0.5,
            relocate_count: 5,
            relocate_radius: 0.3,
            process_noise_pos: 1e-4,
            process_noise_yaw: 1e-4,
            hold_after: 0.3,
            stale_after: 10.0,
        }
    }
}

/// A pose measurement with its standard deviations.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseMeasurement {
    /// Measured pose (world frame).
    pub pose: PlanarPose,
    /// Position standard deviation (m).
    pub sigma_pos: f64,
    /// Heading standard deviation (rad).
    pub sigma_yaw: f64,
}

/// What an update did.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum FilterUpdate {
    /// The first measurement started the estimate.
    Initialised,
    /// The measurement was fused.
    Fused,
    /// The measurement jumped too far and was rejected.
    RejectedJump,
    /// Enough consistent measurements away from the estimate moved it there.
    Relocated,
    /// No measurement: the estimate is held.
    Held,
}

/// How fresh the estimate is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum FilterStatus {
    /// Updated within [`FilterConfig::hold_after`].
    Tracking,
    /// Held: no fused measurement for a while.
    Holding,
    /// Held longer than [`FilterConfig::stale_after`].
    Stale,
}

/// The filtered estimate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FilteredPose {
    /// The pose.
    pub pose: PlanarPose,
    /// Position standard deviation (m).
    pub sigma_pos: f64,
    /// Heading standard deviation (rad).
    pub sigma_yaw: f64,
    /// Seconds since the last fused measurement.
    pub age: f64,
    /// Freshness.
    pub status: FilterStatus,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct State {
    pose: PlanarPose,
    var_pos: f64,
    var_yaw: f64,
    last_fused: f64,
}

/// The jump-rejecting, smoothing, holding pose filter.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseFilter {
    config: FilterConfig,
    state: Option<State>,
    rejected: Vec<PoseMeasurement>,
    now: f64,
}

impl PoseFilter {
    /// A filter with no estimate yet.
    ///
    /// # Errors
    /// [`FilterError::InvalidConfig`] for non-positive gates, noises or ages.
    pub fn new(config: FilterConfig) -> Result<Self, FilterError> {
        let c = &config;
        if !(c.jump_distance > 0.0 && c.jump_angle > 0.0 && c.relocate_radius > 0.0) {
            return Err(FilterError::InvalidConfig(
                "jump gates and relocation radius must be positive",
            ));
        }
        if !(c.process_noise_pos >= 0.0 && c.process_noise_yaw >= 0.0) {
            return Err(FilterError::InvalidConfig(
                "process noise must be non-negative",
            ));
        }
        if !(c.hold_after >= 0.0 && c.stale_after >= c.hold_after) || c.relocate_count == 0 {
            return Err(FilterError::InvalidConfig(
                "ages: 0 <= hold_after <= stale_after; relocate_count > 0",
            ));
        }
        Ok(Self {
            config,
            state: None,
            rejected: Vec::new(),
            now: f64::NEG_INFINITY,
        })
    }

    /// Advances to time `t` (s) with an optional measurement.
    ///
    /// # Errors
    /// [`FilterError::TimeWentBackwards`], [`FilterError::InvalidMeasurement`].
    pub fn update(
        &mut self,
        t: f64,
        measurement: Option<&PoseMeasurement>,
    ) -> Result<FilterUpdate, FilterError> {
        if !t.is_finite() {
            return Err(FilterError::InvalidMeasurement);
        }
        if t < self.now {
            return Err(FilterError::TimeWentBackwards {
                now: t,
                last: self.now,
            });
        }
        self.now = t;
        let Some(m) = measurement else {
            return Ok(FilterUpdate::Held);
        };
        let sigmas_ok = m.sigma_pos.is_finite()
            && m.sigma_yaw.is_finite()
            && m.sigma_pos > 0.0
            && m.sigma_yaw > 0.0;
        if !(m.pose.is_finite() && sigmas_ok) {
            return Err(FilterError::InvalidMeasurement);
        }
        let Some(s) = self.state.as_mut() else {
            self.state = Some(Self::fresh(m, t));
            return Ok(FilterUpdate::Initialised);
        };
        let dt = (t - s.last_fused).max(0.0);
        let var_pos = s.var_pos + self.config.process_noise_pos * dt;
        let var_yaw = s.var_yaw + self.config.process_noise_yaw * dt;
        let dx = m.pose.x - s.pose.x;
        let dy = m.pose.y - s.pose.y;
        let dth = wrap_angle(m.pose.theta - s.pose.theta);
        if dx.hypot(dy) > self.config.jump_distance || dth.abs() > self.config.jump_angle {
            let consistent = self.rejected.last().is_none_or(|r| {
                r.pose.distance(&m.pose) <= self.config.relocate_radius
                    && r.pose.heading_error(&m.pose) <= self.config.jump_angle
            });
            if !consistent {
                self.rejected.clear();
            }
            self.rejected.push(*m);
            if self.rejected.len() >= self.config.relocate_count {
                let n = self.rejected.len() as f64;
                let mean_x = self.rejected.iter().map(|r| r.pose.x).sum::<f64>() / n;
                let mean_y = self.rejected.iter().map(|r| r.pose.y).sum::<f64>() / n;
                let (ss, cs) = self.rejected.iter().fold((0.0, 0.0), |(a, b), r| {
                    (a + r.pose.theta.sin(), b + r.pose.theta.cos())
                });
                let mut fresh = Self::fresh(m, t);
                fresh.pose = PlanarPose::new(mean_x, mean_y, ss.atan2(cs));
                fresh.var_pos /= n;
                fresh.var_yaw /= n;
                *s = fresh;
                self.rejected.clear();
                return Ok(FilterUpdate::Relocated);
            }
            return Ok(FilterUpdate::RejectedJump);
        }
        self.rejected.clear();
        let kp = var_pos / (var_pos + m.sigma_pos * m.sigma_pos);
        let ky = var_yaw / (var_yaw + m.sigma_yaw * m.sigma_yaw);
        s.pose = PlanarPose::new(
            s.pose.x + kp * dx,
            s.pose.y + kp * dy,
            wrap_angle(s.pose.theta + ky * dth),
        );
        s.var_pos = (1.0 - kp) * var_pos;
        s.var_yaw = (1.0 - ky) * var_yaw;
        s.last_fused = t;
        Ok(FilterUpdate::Fused)
    }

    fn fresh(m: &PoseMeasurement, t: f64) -> State {
        State {
            pose: m.pose,
            var_pos: m.sigma_pos * m.sigma_pos,
            var_yaw: m.sigma_yaw * m.sigma_yaw,
            last_fused: t,
        }
    }

    /// The estimate at the last update time, `None` before the first measurement.
    #[must_use]
    pub fn estimate(&self) -> Option<FilteredPose> {
        let s = self.state?;
        let age = (self.now - s.last_fused).max(0.0);
        let status = if age <= self.config.hold_after {
            FilterStatus::Tracking
        } else if age <= self.config.stale_after {
            FilterStatus::Holding
        } else {
            FilterStatus::Stale
        };
        Some(FilteredPose {
            pose: s.pose,
            sigma_pos: (s.var_pos + self.config.process_noise_pos * age).sqrt(),
            sigma_yaw: (s.var_yaw + self.config.process_noise_yaw * age).sqrt(),
            age,
            status,
        })
    }

    /// Forgets the estimate.
    pub fn reset(&mut self) {
        self.state = None;
        self.rejected.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meas(x: f64, y: f64, th: f64) -> PoseMeasurement {
        PoseMeasurement {
            pose: PlanarPose::new(x, y, th),
            sigma_pos: 0.05,
            sigma_yaw: 0.02,
        }
    }

    #[test]
    fn steady_measurements_are_smoothed() {
        let mut f = PoseFilter::new(FilterConfig::default()).unwrap();
        let noisy = [0.04, -0.03, 0.05, -0.05, 0.02, -0.01, 0.03, -0.04];
        for (k, e) in noisy.iter().enumerate() {
            f.update(k as f64 * 0.1, Some(&meas(5.0 + e, 1.0 - e, 0.3 + e * 0.2)))
                .unwrap();
        }
        let est = f.estimate().unwrap();
        assert!(
            est.pose.distance(&PlanarPose::new(5.0, 1.0, 0.3)) < 0.015,
            "{est:?}"
        );
        assert!(est.sigma_pos < 0.05 / 2.0);
        assert_eq!(est.status, FilterStatus::Tracking);
    }

    #[test]
    fn the_estimate_is_held_through_a_dropout_and_its_age_reported() {
        let mut f = PoseFilter::new(FilterConfig::default()).unwrap();
        f.update(0.0, Some(&meas(4.0, 0.0, 0.1))).unwrap();
        f.update(0.1, Some(&meas(4.0, 0.0, 0.1))).unwrap();
        let before = f.estimate().unwrap().pose;
        for k in 2..40 {
            assert_eq!(f.update(k as f64 * 0.1, None).unwrap(), FilterUpdate::Held);
        }
        let held = f.estimate().unwrap();
        assert_eq!(held.pose, before);
        assert!((held.age - 3.8).abs() < 1e-9);
        assert_eq!(held.status, FilterStatus::Holding);
        f.update(20.0, None).unwrap();
        assert_eq!(f.estimate().unwrap().status, FilterStatus::Stale);
        // back in view: fused again, fresh
        assert_eq!(
            f.update(20.1, Some(&meas(4.01, 0.0, 0.1))).unwrap(),
            FilterUpdate::Fused
        );
        assert_eq!(f.estimate().unwrap().age, 0.0);
    }

    #[test]
    fn a_one_metre_jump_is_rejected() {
        let mut f = PoseFilter::new(FilterConfig::default()).unwrap();
        for k in 0..5 {
            f.update(k as f64 * 0.1, Some(&meas(6.0, 2.0, -0.5)))
                .unwrap();
        }
        let before = f.estimate().unwrap().pose;
        assert_eq!(
            f.update(0.5, Some(&meas(7.0, 2.0, -0.5))).unwrap(),
            FilterUpdate::RejectedJump
        );
        assert_eq!(f.estimate().unwrap().pose, before);
        // a heading flip is a jump too
        assert_eq!(
            f.update(0.6, Some(&meas(6.0, 2.0, 2.6))).unwrap(),
            FilterUpdate::RejectedJump
        );
        assert_eq!(
            f.update(0.7, Some(&meas(6.0, 2.0, -0.5))).unwrap(),
            FilterUpdate::Fused
        );
    }

    #[test]
    fn a_trolley_that_really_moved_is_reacquired() {
        let mut f = PoseFilter::new(FilterConfig::default()).unwrap();
        f.update(0.0, Some(&meas(3.0, 0.0, 0.0))).unwrap();
        let mut last = FilterUpdate::Fused;
        for k in 1..=5 {
            last = f
                .update(k as f64 * 0.1, Some(&meas(4.0, 0.0, 0.0)))
                .unwrap();
        }
        assert_eq!(last, FilterUpdate::Relocated);
        assert!(
            f.estimate()
                .unwrap()
                .pose
                .distance(&PlanarPose::new(4.0, 0.0, 0.0))
                < 1e-12
        );
    }

    #[test]
    fn bad_inputs_are_errors() {
        assert!(matches!(
            PoseFilter::new(FilterConfig {
                jump_distance: 0.0,
                ..FilterConfig::default()
            }),
            Err(FilterError::InvalidConfig(_))
        ));
        let mut f = PoseFilter::new(FilterConfig::default()).unwrap();
        assert_eq!(
            f.update(1.0, Some(&meas(f64::NAN, 0.0, 0.0))),
            Err(FilterError::InvalidMeasurement)
        );
        f.update(1.0, None).unwrap();
        assert_eq!(
            f.update(0.5, None),
            Err(FilterError::TimeWentBackwards {
                now: 0.5,
                last: 1.0
            })
        );
        assert!(f.estimate().is_none());
    }
}
