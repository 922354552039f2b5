//! The hand-over between the long-range (camera) and short-range (LiDAR) estimates.
//!
//! - Beyond [`HandoverConfig::lidar_max_range`] only the camera is used (the LiDAR pipeline is
//!   designed for 0.3-2 m).
//! - Below [`HandoverConfig::camera_min_range`] only the LiDAR is used (the trolley overfills the
//!   image and the keypoints leave it).
//! - In the band `blend_end..blend_start` both are cross-faded: the LiDAR's share grows linearly
//!   from 0 at `blend_start` to 1 at `blend_end`, so the estimate never jumps when a source
//!   appears. (Inverse-variance weights were tried: the LiDAR is so much better that they jump
//!   to it within a centimetre of range, which is the discontinuity the ramp is there to avoid.)
//! - When both are valid but disagree by more than [`HandoverConfig::max_disagreement`] the one
//!   the ramp favours is used alone and the result is flagged as a conflict.

use serde::{Deserialize, Serialize};

use super::model::{PlanarPose, wrap_angle};
use super::plane::EdgeState;

/// Hand-over settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HandoverConfig {
    /// LiDAR estimates are used up to this range (m).
    pub lidar_max_range: f64,
    /// Camera estimates are used down to this range (m).
    pub camera_min_range: f64,
    /// Blending starts (LiDAR weight 0) at this range (m).
    pub blend_start: f64,
    /// Blending ends (LiDAR weight 1) at this range (m).
    pub blend_end: f64,
    /// Position disagreement (m) above which the two are not blended.
    pub max_disagreement: f64,
}

impl Default for HandoverConfig {
    fn default() -> Self {
        Self {
            lidar_max_range: 2.0,
            camera_min_range: 1.0,
            blend_start: 2.0,
            blend_end: 1.3,
            max_disagreement: 0.4,
        }
    }
}

/// An estimate offered to the hand-over (world frame).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SourceEstimate {
    /// Pose.
    pub pose: PlanarPose,
    /// Position standard deviation (m).
    pub sigma_pos: f64,
    /// Heading standard deviation (rad).
    pub sigma_yaw: f64,
}

impl SourceEstimate {
    /// A camera estimate with the standard deviations measured by `eval-perception`
    /// (about 1 % of the range plus 1 cm; 0.015 rad).
    #[must_use]
    pub fn camera(pose: PlanarPose, range: f64) -> Self {
        Self {
            pose,
            sigma_pos: 0.01 + 0.01 * range.abs(),
            sigma_yaw: 0.015,
        }
    }

    /// A LiDAR estimate: millimetres with both edges seen, about a centimetre with one, and a
    /// large lateral uncertainty (taken isotropically) when neither edge is in view.
    #[must_use]
    pub fn lidar(pose: PlanarPose, edges: EdgeState) -> Self {
        let sigma_pos = match edges {
            EdgeState::Both => 0.005,
            EdgeState::LeftOnly | EdgeState::RightOnly => 0.01,
            EdgeState::Neither => 0.15,
        };
        Self {
            pose,
            sigma_pos,
            sigma_yaw: 0.01,
        }
    }
}

/// Which source the fused estimate came from.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Source {
    /// The camera alone.
    Camera,
    /// The LiDAR alone.
    Lidar,
    /// Both, with the LiDAR's share of the position weight.
    Blend {
        /// LiDAR share in `[0, 1]`.
        lidar_weight: f64,
    },
}

/// The estimate the mission uses.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FusedEstimate {
    /// Pose.
    pub pose: PlanarPose,
    /// Position standard deviation (m).
    pub sigma_pos: f64,
    /// Heading standard deviation (rad).
    pub sigma_yaw: f64,
    /// Where it came from.
    pub source: Source,
    /// Both sources were valid but disagreed.
    pub conflict: bool,
}

/// Chooses or blends the camera and LiDAR estimates for a trolley `range` metres away.
#[must_use]
pub fn fuse(
    config: &HandoverConfig,
    range: f64,
    camera: Option<&SourceEstimate>,
    lidar: Option<&SourceEstimate>,
) -> Option<FusedEstimate> {
    let camera = camera.filter(|_| range >= config.camera_min_range);
    let lidar = lidar.filter(|_| range <= config.lidar_max_range);
    let single = |e: &SourceEstimate, source, conflict| FusedEstimate {
        pose: e.pose,
        sigma_pos: e.sigma_pos,
        sigma_yaw: e.sigma_yaw,
        source,
        conflict,
    };
    match (camera, lidar) {
        (None, None) => None,
        (Some(c), None) => Some(single(c, Source::Camera, false)),
        (None, Some(l)) => Some(single(l, Source::Lidar, false)),
        (Some(c), Some(l)) => {
            let span = (config.blend_start - config.blend_end).max(1e-9);
            let ramp = ((config.blend_start - range) / span).clamp(0.0, 1.0);
            if c.pose.distance(&l.pose) > config.max_disagreement {
                return Some(if ramp >= 0.5 {
                    single(l, Source::Lidar, true)
                } else {
                    single(c, Source::Camera, true)
                });
            }
            if ramp <= 0.0 {
                return Some(single(c, Source::Camera, false));
            }
            if ramp >= 1.0 {
                return Some(single(l, Source::Lidar, false));
            }
            // linear cross-fade: the LiDAR's share grows with the ramp, so the pose is continuous
            let a = ramp;
            let theta = wrap_angle(c.pose.theta + a * wrap_angle(l.pose.theta - c.pose.theta));
            let pose = PlanarPose::new(
                c.pose.x + a * (l.pose.x - c.pose.x),
                c.pose.y + a * (l.pose.y - c.pose.y),
                theta,
            );
            let var = |sl: f64, sc: f64| (a * a * sl * sl + (1.0 - a) * (1.0 - a) * sc * sc).sqrt();
            Some(FusedEstimate {
                pose,
                sigma_pos: var(l.sigma_pos, c.sigma_pos),
                sigma_yaw: var(l.sigma_yaw, c.sigma_yaw),
                source: Source::Blend { lidar_weight: a },
                conflict: false,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> SourceEstimate {
        SourceEstimate::camera(PlanarPose::new(2.0, 0.10, 0.05), 2.0)
    }
    fn lid() -> SourceEstimate {
        SourceEstimate::lidar(PlanarPose::new(2.0, 0.0, 0.0), EdgeState::Both)
    }

    #[test]
    fn each_range_uses_the_right_source() {
        let c = HandoverConfig::default();
        assert_eq!(
            fuse(&c, 5.0, Some(&cam()), Some(&lid())).unwrap().source,
            Source::Camera
        );
        assert_eq!(
            fuse(&c, 0.5, Some(&cam()), Some(&lid())).unwrap().source,
            Source::Lidar
        );
        assert_eq!(
            fuse(&c, 1.5, None, Some(&lid())).unwrap().source,
            Source::Lidar
        );
        assert_eq!(
            fuse(&c, 1.5, Some(&cam()), None).unwrap().source,
            Source::Camera
        );
        assert!(fuse(&c, 0.5, Some(&cam()), None).is_none());
        assert!(fuse(&c, 3.0, None, Some(&lid())).is_none());
    }

    #[test]
    fn blending_is_continuous_across_the_band() {
        let c = HandoverConfig::default();
        let mut prev: Option<f64> = None;
        let mut r = 2.2;
        while r > 1.0 {
            let f = fuse(&c, r, Some(&cam()), Some(&lid())).unwrap();
            if let Some(p) = prev {
                assert!(
                    (f.pose.y - p).abs() < 0.02,
                    "jump at {r}: {} -> {}",
                    p,
                    f.pose.y
                );
            }
            prev = Some(f.pose.y);
            r -= 0.01;
        }
        assert!(prev.unwrap().abs() < 1e-12);
        let mid = fuse(&c, 1.9, Some(&cam()), Some(&lid())).unwrap();
        assert!(
            matches!(mid.source, Source::Blend { lidar_weight } if lidar_weight > 0.0 && lidar_weight < 1.0)
        );
    }

    #[test]
    fn disagreeing_sources_are_not_blended() {
        let c = HandoverConfig::default();
        let far = SourceEstimate::camera(PlanarPose::new(3.0, 0.0, 0.0), 2.0);
        let f = fuse(&c, 1.5, Some(&far), Some(&lid())).unwrap();
        assert!(f.conflict);
        assert_eq!(f.source, Source::Lidar);
    }
}
