//! The long-range pipeline: a [`KeypointFrame`] → EPnP → Levenberg-Marquardt on the reprojection
//! error → the planar trolley pose in the robot frame, robust to one or two outlier keypoints.
//!
//! By default the refinement uses what is known about the rig: the camera is mounted level at a
//! known height and the trolley stands on the floor, so only `(x, y, theta)` are free. It is a
//! 3-parameter Levenberg-Marquardt on the same reprojection error, started from EPnP. The same
//! knowledge makes outliers easy to find: two keypoints back-projected to their known heights
//! already fix a planar pose. Without the constraint the pipeline is the free 6-DoF EPnP + LM
//! with subset RANSAC of [`super::epnp`].

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

use super::camera::{KeypointFrame, PinholeCamera};
use super::epnp::{Pca, PnpError, RobustPnpConfig, check, epnp_with_pca, solve_pnp_robust};
use super::model::{KEYPOINT_COUNT, PlanarPose, SensorMount, trolley_keypoints, wrap_angle};

/// Settings of the monocular pipeline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MonoConfig {
    /// Keypoints with a lower confidence are ignored.
    pub min_confidence: f64,
    /// Robust PnP settings.
    pub robust: RobustPnpConfig,
    /// Fit `(x, y, theta)` with the trolley on the floor (level camera at known height) instead
    /// of a free 6-DoF pose.
    pub floor_constraint: bool,
    /// Expected keypoint noise (px, per coordinate). With the floor constraint, a fit whose sum of
    /// squared errors exceeds the 99.9 % chi-square bound for this noise is not accepted as is:
    /// it hides an outlier that no single error reveals.
    pub pixel_sigma: f64,
}

impl Default for MonoConfig {
    fn default() -> Self {
        Self {
            min_confidence: 0.3,
            robust: RobustPnpConfig::default(),
            floor_constraint: true,
            pixel_sigma: 2.0,
        }
    }
}

/// One monocular estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MonoEstimate {
    /// Planar trolley pose in the robot frame (the final estimate).
    pub trolley: PlanarPose,
    /// The final estimate as a trolley-to-camera isometry.
    pub camera_from_trolley: Isometry3<f64>,
    /// Keypoints used in the final fit (present, confident and inliers).
    pub used: [bool; KEYPOINT_COUNT],
    /// Keypoints present and confident enough to enter the robust solve.
    pub offered: [bool; KEYPOINT_COUNT],
    /// RMS reprojection error of the final fit over the used keypoints (px).
    pub rms_px: f64,
    /// Horizontal distance camera → trolley origin (m).
    pub range: f64,
    /// Pose hypotheses computed (1 when all keypoints agreed at once).
    pub hypotheses: usize,
}

impl MonoEstimate {
    /// The trolley in the world frame, given the robot's pose from localisation.
    #[must_use]
    pub fn in_world(&self, robot: &PlanarPose) -> PlanarPose {
        robot.compose(&self.trolley)
    }
}

/// The monocular pose estimator.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MonoEstimator {
    /// Camera intrinsics.
    pub camera: PinholeCamera,
    /// Camera mount on the robot.
    pub mount: SensorMount,
    /// Settings.
    pub config: MonoConfig,
}

impl MonoEstimator {
    /// An estimator for a camera at `mount`.
    #[must_use]
    pub fn new(camera: PinholeCamera, mount: SensorMount, config: MonoConfig) -> Self {
        Self {
            camera,
            mount,
            config,
        }
    }

    /// Estimates the trolley pose from one detection.
    ///
    /// With the floor constraint: EPnP gives the start, a 3-parameter LM fits all keypoints, and
    /// when a keypoint's error exceeds the inlier threshold, hypotheses from every pair of
    /// keypoints (each back-projected to its known height, then a 2D rigid fit) are refit on
    /// their inliers and scored by the truncated squared error; the best is refit on its inliers.
    /// Without it: the 6-DoF robust EPnP + LM of [`solve_pnp_robust`].
    ///
    /// # Errors
    /// A [`PnpError`]: fewer than 4 usable keypoints, non-finite pixels, no consensus, ...
    pub fn estimate(&self, frame: &KeypointFrame) -> Result<MonoEstimate, PnpError> {
        let model = trolley_keypoints();
        let mut ids = [0usize; KEYPOINT_COUNT];
        let mut object = [Point3::origin(); KEYPOINT_COUNT];
        let mut image = [[0.0; 2]; KEYPOINT_COUNT];
        let mut n = 0;
        let mut offered = [false; KEYPOINT_COUNT];
        for (i, kp) in frame.keypoints.iter().enumerate() {
            if let Some(kp) = kp
                && kp.confidence >= self.config.min_confidence
            {
                ids[n] = i;
                object[n] = model[i];
                image[n] = kp.uv;
                offered[i] = true;
                n += 1;
            }
        }
        let (object, image) = (&object[..n], &image[..n]);
        let pca = check(object, image)?;
        let (trolley, inliers, rms_px, hypotheses) = if self.config.floor_constraint {
            self.floor_robust(object, image, &pca)?
        } else {
            let robust = solve_pnp_robust(object, image, &self.camera, &self.config.robust)?;
            let mut inl = [false; KEYPOINT_COUNT];
            inl[..n].copy_from_slice(&robust.inliers);
            let pose = self.mount.trolley_in_robot(&robust.solution.pose);
            (pose, inl, robust.solution.rms_px, robust.hypotheses)
        };
        let mut used = [false; KEYPOINT_COUNT];
        for k in 0..n {
            used[ids[k]] = inliers[k];
        }
        let range = (trolley.x - self.mount.x).hypot(trolley.y - self.mount.y);
        Ok(MonoEstimate {
            trolley,
            camera_from_trolley: self.mount.camera_from_trolley(&trolley),
            used,
            offered,
            rms_px,
            range,
            hypotheses,
        })
    }

    /// Per-point pixel errors of the planar pose `q`.
    fn errors(
        &self,
        object: &[Point3<f64>],
        image: &[[f64; 2]],
        q: &PlanarPose,
    ) -> [f64; KEYPOINT_COUNT] {
        let iso = self.mount.camera_from_trolley(q);
        let mut e = [f64::INFINITY; KEYPOINT_COUNT];
        for (k, (p, uv)) in object.iter().zip(image).enumerate().take(KEYPOINT_COUNT) {
            if let Ok(q) = self.camera.project(&(iso * p)) {
                e[k] = (q[0] - uv[0]).hypot(q[1] - uv[1]);
            }
        }
        e
    }

    /// Floor-constrained fit on the points flagged in `mask`, from `start`.
    fn fit_mask(
        &self,
        object: &[Point3<f64>],
        image: &[[f64; 2]],
        mask: &[bool],
        start: &PlanarPose,
    ) -> (PlanarPose, f64) {
        let mut o = [Point3::origin(); KEYPOINT_COUNT];
        let mut i = [[0.0; 2]; KEYPOINT_COUNT];
        let mut m = 0;
        for k in 0..object.len().min(KEYPOINT_COUNT) {
            if mask[k] {
                o[m] = object[k];
                i[m] = image[k];
                m += 1;
            }
        }
        refine_on_floor(&o[..m], &i[..m], &self.camera, &self.mount, start)
    }

    fn floor_robust(
        &self,
        object: &[Point3<f64>],
        image: &[[f64; 2]],
        pca: &Pca,
    ) -> Result<(PlanarPose, [bool; KEYPOINT_COUNT], f64, usize), PnpError> {
        let n = object.len().min(KEYPOINT_COUNT);
        let thr = self.config.robust.inlier_threshold_px;
        let all = [true; KEYPOINT_COUNT];
        let mut hypotheses = 1;
        // fast path: EPnP start, LM on the floor over all points
        let first = epnp_with_pca(object, image, &self.camera, pca)
            .ok()
            .map(|s| {
                let start = self.mount.trolley_in_robot(&s.pose);
                self.fit_mask(object, image, &all, &start)
            });
        let consistent = |e: &[f64; KEYPOINT_COUNT], mask: &[bool; KEYPOINT_COUNT]| {
            let (mut sq, mut m) = (0.0, 0);
            for k in 0..n {
                if mask[k] {
                    sq += e[k] * e[k];
                    m += 1;
                }
            }
            let s2 = self.config.pixel_sigma * self.config.pixel_sigma;
            m >= 2 && sq <= s2 * chi2_999(2 * m - 3)
        };
        if let Some((q, rms)) = first {
            let e = self.errors(object, image, &q);
            if e[..n].iter().all(|&x| x < thr) && consistent(&e, &all) {
                return Ok((q, all, rms, hypotheses));
            }
        }
        // hypotheses: the full fit, and every pair of keypoints back-projected to the floor
        let cost =
            |e: &[f64; KEYPOINT_COUNT]| e[..n].iter().map(|x| x.min(thr).powi(2)).sum::<f64>();
        let mut best: Option<(f64, PlanarPose)> = None;
        let consider = |q: PlanarPose, best: &mut Option<(f64, PlanarPose)>| {
            let e = self.errors(object, image, &q);
            let c = cost(&e);
            if best.is_none_or(|(bc, _)| c < bc) {
                *best = Some((c, q));
            }
        };
        if let Some((q, _)) = first {
            consider(q, &mut best);
        }
        let ground: Vec<Option<(f64, f64)>> = object
            .iter()
            .zip(image)
            .map(|(p, uv)| self.back_project(uv, p.z))
            .collect();
        for i in 0..n {
            for j in i + 1..n {
                let (Some(bi), Some(bj)) = (ground[i], ground[j]) else {
                    continue;
                };
                let Some(h) = rigid_2d(
                    [object[i].x, object[i].y],
                    [object[j].x, object[j].y],
                    bi,
                    bj,
                ) else {
                    continue;
                };
                hypotheses += 1;
                // inliers of the rough hypothesis (loose), refit on them, score over all points
                let e = self.errors(object, image, &h);
                let mut mask = [false; KEYPOINT_COUNT];
                let mut count = 0;
                for k in 0..n {
                    mask[k] = e[k] < 3.0 * thr || k == i || k == j;
                    count += usize::from(mask[k]);
                }
                if count < 3 {
                    continue;
                }
                let (q, _) = self.fit_mask(object, image, &mask, &h);
                consider(q, &mut best);
                // tighten: refit on the points within the inlier threshold of that fit
                let e = self.errors(object, image, &q);
                let mut strict = [false; KEYPOINT_COUNT];
                let mut count = 0;
                for k in 0..n {
                    strict[k] = e[k] < thr;
                    count += usize::from(strict[k]);
                }
                if count >= 3 && strict != mask {
                    let (q2, _) = self.fit_mask(object, image, &strict, &q);
                    consider(q2, &mut best);
                }
            }
        }
        // at least 4 inliers: with 3 the pose is determined but an outlier among them is not
        let needed = n.saturating_sub(self.config.robust.max_outliers).max(4);
        let Some((_, mut q)) = best else {
            return Err(PnpError::NoConsensus { needed, best: 0 });
        };
        // refit on the inliers, re-label, once more
        let mut rms = 0.0;
        let mut mask = [false; KEYPOINT_COUNT];
        for _ in 0..2 {
            let e = self.errors(object, image, &q);
            let mut count = 0;
            for k in 0..n {
                mask[k] = e[k] < thr;
                count += usize::from(mask[k]);
            }
            if count < needed {
                return Err(PnpError::NoConsensus {
                    needed,
                    best: count,
                });
            }
            (q, rms) = self.fit_mask(object, image, &mask, &q);
        }
        let e = self.errors(object, image, &q);
        let mut count = 0;
        for k in 0..n {
            mask[k] = e[k] < thr;
            count += usize::from(mask[k]);
        }
        if count < needed || !consistent(&e, &mask) {
            return Err(PnpError::NoConsensus {
                needed,
                best: count,
            });
        }
        Ok((q, mask, rms, hypotheses))
    }

    /// Where the ray through pixel `uv` meets the horizontal plane at `height` (robot frame).
    fn back_project(&self, uv: &[f64; 2], height: f64) -> Option<(f64, f64)> {
        let [x, y] = self.camera.normalize(*uv);
        let robot_from_camera = self.mount.robot_from_camera();
        let d = robot_from_camera.rotation * Vector3::new(x, y, 1.0);
        let o = robot_from_camera.translation.vector;
        if d.z.abs() < 1e-9 {
            return None;
        }
        let s = (height - o.z) / d.z;
        // in front, and not absurdly far (a keypoint near the horizon)
        (s > 0.0 && s < 100.0).then(|| (o.x + s * d.x, o.y + s * d.y))
    }
}

/// The 99.9 % quantile of the chi-square distribution with `dof` degrees of freedom (table up
/// to 12, Wilson-Hilferty beyond).
fn chi2_999(dof: usize) -> f64 {
    const TABLE: [f64; 12] = [
        10.83, 13.82, 16.27, 18.47, 20.52, 22.46, 24.32, 26.12, 27.88, 29.59, 31.26, 32.91,
    ];
    match dof {
        0 => 0.0,
        1..=12 => TABLE[dof - 1],
        _ => {
            let k = dof as f64;
            let z = 3.090_2;
            k * (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3)
        }
    }
}

/// The planar pose mapping model points `a0`, `a1` (trolley frame) onto `b0`, `b1` (robot
/// frame): heading from the segment directions, translation from the midpoints.
fn rigid_2d(a0: [f64; 2], a1: [f64; 2], b0: (f64, f64), b1: (f64, f64)) -> Option<PlanarPose> {
    let (ax, ay) = (a1[0] - a0[0], a1[1] - a0[1]);
    let (bx, by) = (b1.0 - b0.0, b1.1 - b0.1);
    if ax.hypot(ay) < 1e-6 || bx.hypot(by) < 1e-6 {
        return None;
    }
    let theta = (ax * by - ay * bx).atan2(ax * bx + ay * by);
    let (s, c) = theta.sin_cos();
    let (mx, my) = (0.5 * (a0[0] + a1[0]), 0.5 * (a0[1] + a1[1]));
    let (nx, ny) = (0.5 * (b0.0 + b1.0), 0.5 * (b0.1 + b1.1));
    Some(PlanarPose::new(
        nx - (c * mx - s * my),
        ny - (s * mx + c * my),
        theta,
    ))
}

/// Levenberg-Marquardt over `(x, y, theta)` of a trolley on the floor (robot frame), minimising
/// the reprojection error of `object` (trolley frame) seen by a level camera at `mount`. Returns the
/// refined pose and its RMS error (px). A start that cannot be improved is returned as is.
#[must_use]
pub fn refine_on_floor(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    mount: &SensorMount,
    start: &PlanarPose,
) -> (PlanarPose, f64) {
    let cam_from_robot = mount.camera_from_robot();
    let rcr: Matrix3<f64> = cam_from_robot.rotation.to_rotation_matrix().into_inner();
    let tcr = cam_from_robot.translation.vector;
    let cost_of = |q: &PlanarPose| -> f64 {
        let (s, c) = q.theta.sin_cos();
        let mut cost = 0.0;
        for (p, uv) in object.iter().zip(image) {
            let pr = Vector3::new(q.x + c * p.x - s * p.y, q.y + s * p.x + c * p.y, p.z);
            let pc = rcr * pr + tcr;
            if pc.z <= 1e-9 {
                return f64::INFINITY;
            }
            let du = camera.fx * pc.x / pc.z + camera.cx - uv[0];
            let dv = camera.fy * pc.y / pc.z + camera.cy - uv[1];
            cost += du * du + dv * dv;
        }
        cost
    };
    let mut q = *start;
    let mut cost = cost_of(&q);
    let mut lambda = 1e-3;
    for _ in 0..30 {
        if !cost.is_finite() {
            break;
        }
        let (s, c) = q.theta.sin_cos();
        let mut jtj = Matrix3::<f64>::zeros();
        let mut jtr = Vector3::<f64>::zeros();
        for (p, uv) in object.iter().zip(image) {
            let pr = Vector3::new(q.x + c * p.x - s * p.y, q.y + s * p.x + c * p.y, p.z);
            let pc = rcr * pr + tcr;
            let iz = 1.0 / pc.z;
            let ru = camera.fx * pc.x * iz + camera.cx - uv[0];
            let rv = camera.fy * pc.y * iz + camera.cy - uv[1];
            let du = Vector3::new(camera.fx * iz, 0.0, -camera.fx * pc.x * iz * iz);
            let dv = Vector3::new(0.0, camera.fy * iz, -camera.fy * pc.y * iz * iz);
            let dx = rcr.column(0).into_owned();
            let dy = rcr.column(1).into_owned();
            let dth = rcr * Vector3::new(-s * p.x - c * p.y, c * p.x - s * p.y, 0.0);
            let ju = Vector3::new(du.dot(&dx), du.dot(&dy), du.dot(&dth));
            let jv = Vector3::new(dv.dot(&dx), dv.dot(&dy), dv.dot(&dth));
            jtj += ju * ju.transpose() + jv * jv.transpose();
            jtr += ju * ru + jv * rv;
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj;
            for k in 0..3 {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|ch| ch.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let cand = PlanarPose::new(q.x + step[0], q.y + step[1], wrap_angle(q.theta + step[2]));
            let new_cost = cost_of(&cand);
            if new_cost <= cost {
                improved = step.norm() > 1e-12 && cost - new_cost > 1e-12 * cost;
                q = cand;
                cost = new_cost;
                lambda = (lambda * 0.1).max(1e-12);
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (q, (cost / object.len().max(1) as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::camera::{KeypointNoise, SimulatedKeypoints};

    #[test]
    fn noise_free_frame_gives_the_true_planar_pose() {
        let est = MonoEstimator::new(
            PinholeCamera::REFERENCE,
            SensorMount::CAMERA,
            MonoConfig::default(),
        );
        let noise = KeypointNoise {
            sigma_px: 0.0,
            ..KeypointNoise::default()
        };
        let mut sim = SimulatedKeypoints::new(PinholeCamera::REFERENCE, noise, 1);
        for truth in [
            PlanarPose::new(4.0, 0.5, 0.3),
            PlanarPose::new(7.5, -2.0, -2.5),
        ] {
            let obs = sim
                .observe(&SensorMount::CAMERA.camera_from_trolley(&truth))
                .unwrap();
            let e = est.estimate(&obs.frame).unwrap();
            assert!(
                e.trolley.distance(&truth) < 1e-9 && e.trolley.heading_error(&truth) < 1e-9,
                "{e:?}"
            );
            let world = e.in_world(&PlanarPose::new(10.0, 5.0, std::f64::consts::FRAC_PI_2));
            let expect = PlanarPose::new(10.0, 5.0, std::f64::consts::FRAC_PI_2).compose(&truth);
            assert!(world.distance(&expect) < 1e-9);
        }
    }

    #[test]
    fn low_confidence_keypoints_are_ignored_and_too_few_is_an_error() {
        let est = MonoEstimator::new(
            PinholeCamera::REFERENCE,
            SensorMount::CAMERA,
            MonoConfig::default(),
        );
        let noise = KeypointNoise {
            sigma_px: 0.0,
            ..KeypointNoise::default()
        };
        let mut sim = SimulatedKeypoints::new(PinholeCamera::REFERENCE, noise, 1);
        let obs = sim
            .observe(&SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(4.0, 0.0, 0.1)))
            .unwrap();
        let mut frame = obs.frame;
        for kp in frame.keypoints.iter_mut().take(3).flatten() {
            kp.confidence = 0.1;
        }
        assert_eq!(est.estimate(&frame), Err(PnpError::TooFewPoints { got: 3 }));
    }
}
