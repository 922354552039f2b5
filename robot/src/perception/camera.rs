//! The pinhole camera, the [`KeypointSource`] boundary and the simulated keypoint detector.
//!
//! Any detector (the simulated one here, a learned network later) hands the pipeline a
//! [`KeypointFrame`] per image: a 2D box and up to six keypoints with confidences.

use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::model::{KEYPOINT_COUNT, TROLLEY_KEYPOINTS, WHEEL_RADIUS, trolley_keypoints};
use crate::noise::{standard_normal, uniform};

/// Errors of the camera model.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum CameraError {
    /// An intrinsic parameter is not finite, or a focal length or image size is not positive.
    #[error("invalid camera intrinsics: {0}")]
    InvalidIntrinsics(&'static str),
    /// The point is not in front of the camera (depth at or below zero).
    #[error("point is behind the camera (depth {depth} m)")]
    BehindCamera {
        /// Depth along the optical axis (m).
        depth: f64,
    },
    /// A coordinate is not finite.
    #[error("non-finite coordinate")]
    NonFinite,
}

/// A pinhole camera without distortion (pixels; `u` right, `v` down).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
    /// Focal length along u (px).
    pub fx: f64,
    /// Focal length along v (px).
    pub fy: f64,
    /// Principal point u (px).
    pub cx: f64,
    /// Principal point v (px).
    pub cy: f64,
    /// Image width (px).
    pub width: f64,
    /// Image height (px).
    pub height: f64,
}

impl PinholeCamera {
    /// The reference camera of `perception.md`: 1280 x 720, fx = fy = 900, principal point at the
    /// image centre.
    pub const REFERENCE: PinholeCamera = PinholeCamera {
        fx: 900.0,
        fy: 900.0,
        cx: 640.0,
        cy: 360.0,
        width: 1280.0,
        height: 720.0,
    };

    /// A validated camera.
    ///
    /// # Errors
    /// [`CameraError::InvalidIntrinsics`] for a non-finite value, a non-positive focal length or
    /// a non-positive image size.
    pub fn new(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: f64,
        height: f64,
    ) -> Result<Self, CameraError> {
        if ![fx, fy, cx, cy, width, height]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(CameraError::InvalidIntrinsics("non-finite value"));
        }
        if fx <= 0.0 || fy <= 0.0 {
            return Err(CameraError::InvalidIntrinsics(
                "focal length must be positive",
            ));
        }
        if width <= 0.0 || height <= 0.0 {
            return Err(CameraError::InvalidIntrinsics(
                "image size must be positive",
            ));
        }
        Ok(Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        })
    }

    /// The camera matrix `K` row by row.
    #[must_use]
    pub fn matrix(&self) -> [[f64; 3]; 3] {
        [
            [self.fx, 0.0, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ]
    }

    /// Projects a point given in camera coordinates to pixels.
    ///
    /// # Errors
    /// [`CameraError::BehindCamera`] when the depth is not positive, [`CameraError::NonFinite`]
    /// for a non-finite point.
    pub fn project(&self, p: &Point3<f64>) -> Result<[f64; 2], CameraError> {
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Err(CameraError::NonFinite);
        }
        if p.z <= 0.0 {
            return Err(CameraError::BehindCamera { depth: p.z });
        }
        Ok([self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy])
    }

    /// Normalised image coordinates `((u - cx) / fx, (v - cy) / fy)`.
    #[must_use]
    pub fn normalize(&self, uv: [f64; 2]) -> [f64; 2] {
        [(uv[0] - self.cx) / self.fx, (uv[1] - self.cy) / self.fy]
    }

    /// Whether a pixel lies inside the image.
    #[must_use]
    pub fn contains(&self, uv: [f64; 2]) -> bool {
        uv[0] >= 0.0 && uv[0] < self.width && uv[1] >= 0.0 && uv[1] < self.height
    }
}

/// An axis-aligned image box (px).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoundingBox {
    /// Left edge.
    pub u_min: f64,
    /// Top edge.
    pub v_min: f64,
    /// Right edge.
    pub u_max: f64,
    /// Bottom edge.
    pub v_max: f64,
}

impl BoundingBox {
    /// Width (px).
    #[must_use]
    pub fn width(&self) -> f64 {
        self.u_max - self.u_min
    }
    /// Height (px).
    #[must_use]
    pub fn height(&self) -> f64 {
        self.v_max - self.v_min
    }
}

/// One detected keypoint.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Keypoint {
    /// Pixel position `[u, v]`.
    pub uv: [f64; 2],
    /// Detector confidence in `[0, 1]`.
    pub confidence: f64,
}

/// What a detector reports for one image: the trolley's box and its keypoints (`None` when a
/// keypoint was not found), indexed as [`TROLLEY_KEYPOINTS`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeypointFrame {
    /// The 2D box around the trolley.
    pub bbox: BoundingBox,
    /// Keypoints by id.
    pub keypoints: [Option<Keypoint>; KEYPOINT_COUNT],
}

impl KeypointFrame {
    /// Number of keypoints present.
    #[must_use]
    pub fn visible(&self) -> usize {
        self.keypoints.iter().flatten().count()
    }
}

/// The boundary between a keypoint detector and the pose pipeline.
pub trait KeypointSource {
    /// The detection for the next image, `None` when no trolley is in view.
    fn next_frame(&mut self) -> Option<KeypointFrame>;
}

/// Noise and corruption settings of the simulated detector.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeypointNoise {
    /// Standard deviation of the i.i.d. Gaussian pixel noise per coordinate (px).
    pub sigma_px: f64,
    /// Share of frames that carry outliers.
    pub outlier_frame_rate: f64,
    /// Number of keypoints replaced by an outlier (uniform on the box) in such a frame.
    pub outliers_per_frame: usize,
    /// Share of frames in which a passer-by hides a vertical band of the trolley.
    pub occluder_rate: f64,
    /// Whether the wheels and the handle bar hide keypoints behind them.
    pub self_occlusion: bool,
}

impl Default for KeypointNoise {
    fn default() -> Self {
        Self {
            sigma_px: 2.0,
            outlier_frame_rate: 0.0,
            outliers_per_frame: 1,
            occluder_rate: 0.0,
            self_occlusion: true,
        }
    }
}

/// One simulated detection with its ground truth bookkeeping.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimulatedObservation {
    /// What the detector reports.
    pub frame: KeypointFrame,
    /// Per keypoint: was it replaced by an outlier.
    pub outlier: [bool; KEYPOINT_COUNT],
    /// Per keypoint: was it hidden (self-occlusion or a passer-by).
    pub occluded: [bool; KEYPOINT_COUNT],
}

/// The simulated detector: projects the trolley model through the camera, adds pixel noise,
/// drops keypoints outside the image or occluded, and injects outliers.
#[derive(Clone, Debug)]
pub struct SimulatedKeypoints {
    camera: PinholeCamera,
    noise: KeypointNoise,
    rng: ChaCha8Rng,
    truth: Option<Isometry3<f64>>,
}

impl SimulatedKeypoints {
    /// A detector with its own deterministic random stream.
    #[must_use]
    pub fn new(camera: PinholeCamera, noise: KeypointNoise, seed: u64) -> Self {
        Self {
            camera,
            noise,
            rng: ChaCha8Rng::seed_from_u64(seed),
            truth: None,
        }
    }

    /// Sets the true trolley-to-camera pose used by [`KeypointSource::next_frame`] (`None`: no
    /// trolley in the scene).
    pub fn set_truth(&mut self, camera_from_trolley: Option<Isometry3<f64>>) {
        self.truth = camera_from_trolley;
    }

    /// The camera model.
    #[must_use]
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Simulates one detection of a trolley at `camera_from_trolley`. `None` when fewer than one
    /// keypoint is visible (the detector finds no trolley).
    pub fn observe(
        &mut self,
        camera_from_trolley: &Isometry3<f64>,
    ) -> Option<SimulatedObservation> {
        let model = trolley_keypoints();
        let cam_in_trolley = camera_from_trolley.inverse().translation.vector;
        let mut clean = [None; KEYPOINT_COUNT];
        let mut occluded = [false; KEYPOINT_COUNT];
        for (i, p) in model.iter().enumerate() {
            let pc = camera_from_trolley * p;
            if let Ok(uv) = self.camera.project(&pc)
                && self.camera.contains(uv)
            {
                clean[i] = Some(uv);
                if self.noise.self_occlusion && self_occluded(i, &cam_in_trolley) {
                    occluded[i] = true;
                }
            }
        }
        // the box: all projectable keypoints, 10 % margin, clipped to the image
        let pts: Vec<[f64; 2]> = clean.iter().flatten().copied().collect();
        if pts.is_empty() {
            return None;
        }
        let bbox = self.box_around(&pts);
        if self.rng.random::<f64>() < self.noise.occluder_rate {
            let w = bbox.width() * uniform(&mut self.rng, 0.15, 0.4);
            let centre = uniform(&mut self.rng, bbox.u_min, bbox.u_max);
            for (i, uv) in clean.iter().enumerate() {
                if let Some(uv) = uv
                    && (uv[0] - centre).abs() < 0.5 * w
                {
                    occluded[i] = true;
                }
            }
        }
        let mut keypoints = [None; KEYPOINT_COUNT];
        for i in 0..KEYPOINT_COUNT {
            if let (Some(uv), false) = (clean[i], occluded[i]) {
                let u = uv[0] + self.noise.sigma_px * standard_normal(&mut self.rng);
                let v = uv[1] + self.noise.sigma_px * standard_normal(&mut self.rng);
                let confidence = uniform(&mut self.rng, 0.6, 1.0);
                keypoints[i] = Some(Keypoint {
                    uv: [u, v],
                    confidence,
                });
            }
        }
        let mut outlier = [false; KEYPOINT_COUNT];
        if self.rng.random::<f64>() < self.noise.outlier_frame_rate {
            let present: Vec<usize> = (0..KEYPOINT_COUNT)
                .filter(|&i| keypoints[i].is_some())
                .collect();
            let k = self.noise.outliers_per_frame.min(present.len());
            let mut chosen: Vec<usize> = Vec::with_capacity(k);
            while chosen.len() < k {
                let idx = present[self.rng.random_range(0..present.len())];
                if !chosen.contains(&idx) {
                    chosen.push(idx);
                }
            }
            for idx in chosen {
                let u = uniform(&mut self.rng, bbox.u_min, bbox.u_max);
                let v = uniform(&mut self.rng, bbox.v_min, bbox.v_max);
                let confidence = uniform(&mut self.rng, 0.6, 1.0);
                keypoints[idx] = Some(Keypoint {
                    uv: [u, v],
                    confidence,
                });
                outlier[idx] = true;
            }
        }
        if keypoints.iter().all(Option::is_none) {
            return None;
        }
        Some(SimulatedObservation {
            frame: KeypointFrame { bbox, keypoints },
            outlier,
            occluded,
        })
    }

    fn box_around(&self, pts: &[[f64; 2]]) -> BoundingBox {
        let (mut u0, mut v0, mut u1, mut v1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in pts {
            u0 = u0.min(p[0]);
            v0 = v0.min(p[1]);
            u1 = u1.max(p[0]);
            v1 = v1.max(p[1]);
        }
        let mu = 0.1 * (u1 - u0).max(10.0);
        let mv = 0.1 * (v1 - v0).max(10.0);
        BoundingBox {
            u_min: (u0 - mu).max(0.0),
            v_min: (v0 - mv).max(0.0),
            u_max: (u1 + mu).min(self.camera.width),
            v_max: (v1 + mv).min(self.camera.height),
        }
    }
}

impl KeypointSource for SimulatedKeypoints {
    fn next_frame(&mut self) -> Option<KeypointFrame> {
        let truth = self.truth?;
        self.observe(&truth).map(|o| o.frame)
    }
}

/// Whether keypoint `i` is hidden from a camera at `cam` (trolley frame) by another wheel disc
/// (wheels: discs of [`WHEEL_RADIUS`] in the trolley's x-z plane) or by the handle bar.
fn self_occluded(i: usize, cam: &Vector3<f64>) -> bool {
    let target = Vector3::from(TROLLEY_KEYPOINTS[i]);
    let dir = target - cam;
    if i < 4 {
        for (j, hub) in TROLLEY_KEYPOINTS.iter().enumerate().take(4) {
            if j == i || dir.y.abs() < 1e-12 {
                continue;
            }
            let hub = Vector3::from(*hub);
            let s = (hub.y - cam.y) / dir.y;
            if s > 0.0 && s < 1.0 - 1e-9 {
                let hit = cam + dir * s;
                if (hit - hub).norm() < WHEEL_RADIUS {
                    return true;
                }
            }
        }
        false
    } else {
        // the handle bar seen end-on hides its far end: distance between the sight segment
        // (stopping 5 cm short of the end) and the bar's other part
        let other = Vector3::from(TROLLEY_KEYPOINTS[9 - i]);
        let len = dir.norm();
        if len < 0.1 {
            return false;
        }
        let seg_end = target - dir * (0.05 / len);
        let bar_from = target + (other - target) * (0.05 / (other - target).norm());
        segment_distance(cam, &seg_end, &bar_from, &other) < super::model::HANDLE_RADIUS
    }
}

/// Closest distance between segments `p0-p1` and `q0-q1`.
fn segment_distance(
    p0: &Vector3<f64>,
    p1: &Vector3<f64>,
    q0: &Vector3<f64>,
    q1: &Vector3<f64>,
) -> f64 {
    let d1 = p1 - p0;
    let d2 = q1 - q0;
    let r = p0 - q0;
    let a = d1.dot(&d1);
    let e = d2.dot(&d2);
    let f = d2.dot(&r);
    let c = d1.dot(&r);
    let b = d1.dot(&d2);
    let denom = a * e - b * b;
    let mut s = if denom > 1e-15 {
        ((b * f - c * e) / denom).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let mut t = (b * s + f) / e;
    if t < 0.0 {
        t = 0.0;
        s = (-c / a).clamp(0.0, 1.0);
    } else if t > 1.0 {
        t = 1.0;
        s = ((b - c) / a).clamp(0.0, 1.0);
    }
    (p0 + d1 * s - (q0 + d2 * t)).norm()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::model::{PlanarPose, SensorMount};

    #[test]
    fn reference_camera_projects_the_principal_axis_to_the_centre() {
        let cam = PinholeCamera::REFERENCE;
        let uv = cam.project(&Point3::new(0.0, 0.0, 4.0)).unwrap();
        assert_eq!(uv, [640.0, 360.0]);
        assert_eq!(cam.normalize([1540.0, 360.0]), [1.0, 0.0]);
    }

    #[test]
    fn projecting_a_point_behind_the_camera_is_an_error() {
        let cam = PinholeCamera::REFERENCE;
        assert_eq!(
            cam.project(&Point3::new(0.1, 0.0, -1.0)),
            Err(CameraError::BehindCamera { depth: -1.0 })
        );
        assert_eq!(
            cam.project(&Point3::new(f64::NAN, 0.0, 1.0)),
            Err(CameraError::NonFinite)
        );
    }

    #[test]
    fn invalid_intrinsics_are_rejected() {
        assert!(matches!(
            PinholeCamera::new(-1.0, 900.0, 640.0, 360.0, 1280.0, 720.0),
            Err(CameraError::InvalidIntrinsics(_))
        ));
        assert!(matches!(
            PinholeCamera::new(900.0, 900.0, f64::NAN, 360.0, 1280.0, 720.0),
            Err(CameraError::InvalidIntrinsics(_))
        ));
        assert!(PinholeCamera::new(900.0, 900.0, 640.0, 360.0, 1280.0, 720.0).is_ok());
    }

    #[test]
    fn noise_free_detection_reproduces_the_projection() {
        let noise = KeypointNoise {
            sigma_px: 0.0,
            self_occlusion: false,
            ..KeypointNoise::default()
        };
        let mut sim = SimulatedKeypoints::new(PinholeCamera::REFERENCE, noise, 3);
        let truth = SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(5.0, 0.3, 0.4));
        let obs = sim.observe(&truth).unwrap();
        for (i, p) in trolley_keypoints().iter().enumerate() {
            let uv = PinholeCamera::REFERENCE.project(&(truth * p)).unwrap();
            assert_eq!(obs.frame.keypoints[i].unwrap().uv, uv);
        }
        assert_eq!(obs.frame.visible(), 6);
    }

    #[test]
    fn side_view_from_afar_hides_the_far_wheels() {
        let noise = KeypointNoise {
            sigma_px: 0.0,
            ..KeypointNoise::default()
        };
        let mut sim = SimulatedKeypoints::new(PinholeCamera::REFERENCE, noise, 3);
        // trolley 8 m ahead, side-on: its left side faces the robot, the right hubs are far
        let truth = SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(
            8.0,
            0.0,
            std::f64::consts::FRAC_PI_2,
        ));
        let obs = sim.observe(&truth).unwrap();
        assert!(obs.occluded[1] && obs.occluded[3], "{:?}", obs.occluded);
        assert!(!obs.occluded[0] && !obs.occluded[2]);
    }

    #[test]
    fn a_trolley_out_of_view_gives_no_frame() {
        let mut sim =
            SimulatedKeypoints::new(PinholeCamera::REFERENCE, KeypointNoise::default(), 3);
        sim.set_truth(Some(
            SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(-5.0, 0.0, 0.0)),
        ));
        assert!(sim.next_frame().is_none());
        sim.set_truth(None);
        assert!(sim.next_frame().is_none());
    }

    #[test]
    fn outliers_are_injected_at_the_requested_rate() {
        let noise = KeypointNoise {
            outlier_frame_rate: 1.0,
            outliers_per_frame: 2,
            ..KeypointNoise::default()
        };
        let mut sim = SimulatedKeypoints::new(PinholeCamera::REFERENCE, noise, 9);
        let truth = SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(4.0, 0.0, 0.2));
        let obs = sim.observe(&truth).unwrap();
        assert_eq!(obs.outlier.iter().filter(|&&o| o).count(), 2);
    }
}
