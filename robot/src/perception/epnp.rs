//! Perspective-n-point: EPnP (Lepetit, Moreno-Noguer, Fua 2009), Levenberg-Marquardt refinement of
//! the reprojection error, and a robust solve over subsets for one or two outlier keypoints.
//!
//! All functions take object points (model frame, metres) and pixel positions, and return the
//! model-to-camera isometry `X_c = R X + t` (OpenCV convention).

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Matrix6, Point3, Rotation3, SVD, SymmetricEigen, Translation3,
    UnitQuaternion, Vector3, Vector6,
};
use thiserror::Error;

use super::camera::PinholeCamera;

/// Why a PnP problem has no defined solution.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PnpError {
    /// Fewer than four correspondences.
    #[error("need at least 4 correspondences, got {got}")]
    TooFewPoints {
        /// Correspondences given.
        got: usize,
    },
    /// Different numbers of object and image points.
    #[error("{objects} object points but {images} image points")]
    LengthMismatch {
        /// Object points given.
        objects: usize,
        /// Image points given.
        images: usize,
    },
    /// An image point has a NaN or infinite coordinate.
    #[error("image point {index} is not finite")]
    NonFinitePixel {
        /// Index of the offending point.
        index: usize,
    },
    /// An object point has a NaN or infinite coordinate.
    #[error("object point {index} is not finite")]
    NonFiniteObjectPoint {
        /// Index of the offending point.
        index: usize,
    },
    /// The object points are collinear (or coincident): the pose about their line is undefined.
    #[error("the object points are collinear")]
    Collinear,
    /// The best pose places an object point at or behind the camera: the image points are not
    /// the view of the model from any camera pose.
    #[error("the solution puts object point {index} behind the camera (depth {depth:.3} m)")]
    BehindCamera {
        /// Index of the point.
        index: usize,
        /// Its depth (m).
        depth: f64,
    },
    /// The linear system is degenerate (e.g. all image points on one line through the camera).
    #[error("degenerate configuration: {0}")]
    Degenerate(&'static str),
    /// No subset's pose explains enough of the points.
    #[error("no pose explains {needed} of the points (best explained {best})")]
    NoConsensus {
        /// Inliers needed.
        needed: usize,
        /// Inliers of the best hypothesis.
        best: usize,
    },
}

/// A pose and its fit quality.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PnpSolution {
    /// Model-to-camera isometry.
    pub pose: Isometry3<f64>,
    /// Root mean square reprojection error over the points used (px).
    pub rms_px: f64,
}

/// Levenberg-Marquardt settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LmConfig {
    /// Maximum iterations.
    pub max_iterations: usize,
    /// Stop when the step is below this (rad / m).
    pub step_tolerance: f64,
}

impl Default for LmConfig {
    fn default() -> Self {
        Self {
            max_iterations: 20,
            step_tolerance: 1e-12,
        }
    }
}

/// Settings of the robust solve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobustPnpConfig {
    /// A point is an inlier when its reprojection error is below this (px); about 4 sigma of the
    /// keypoint noise.
    pub inlier_threshold_px: f64,
    /// Largest number of outliers searched for (subsets leaving out 1..=k points).
    pub max_outliers: usize,
    /// Cap on the subsets tried per outlier count.
    pub max_subsets: usize,
    /// Refinement settings.
    pub lm: LmConfig,
}

impl Default for RobustPnpConfig {
    fn default() -> Self {
        Self {
            inlier_threshold_px: 8.0,
            max_outliers: 2,
            max_subsets: 64,
            lm: LmConfig::default(),
        }
    }
}

/// A robust solution: the pose refit on the inliers.
#[derive(Clone, Debug, PartialEq)]
pub struct RobustPnpSolution {
    /// The refit pose.
    pub solution: PnpSolution,
    /// Per input point: inlier of the final pose.
    pub inliers: Vec<bool>,
    /// Number of pose hypotheses computed.
    pub hypotheses: usize,
}

impl RobustPnpSolution {
    /// Number of inliers.
    #[must_use]
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|&&b| b).count()
    }
}

/// Checks lengths, finiteness, count and collinearity.
///
/// # Errors
/// The first problem found, as a [`PnpError`].
pub fn validate(object: &[Point3<f64>], image: &[[f64; 2]]) -> Result<(), PnpError> {
    check(object, image).map(|_| ())
}

/// Centroid, principal axes (columns) and scatter eigenvalues (descending) of the model points.
pub(crate) type Pca = (Vector3<f64>, Matrix3<f64>, [f64; 3]);

/// [`validate`], returning the PCA it computed for the collinearity test.
pub(crate) fn check(object: &[Point3<f64>], image: &[[f64; 2]]) -> Result<Pca, PnpError> {
    if object.len() != image.len() {
        return Err(PnpError::LengthMismatch {
            objects: object.len(),
            images: image.len(),
        });
    }
    if object.len() < 4 {
        return Err(PnpError::TooFewPoints { got: object.len() });
    }
    if let Some(index) = image
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        return Err(PnpError::NonFinitePixel { index });
    }
    if let Some(index) = object
        .iter()
        .position(|p| !p.coords.iter().all(|c| c.is_finite()))
    {
        return Err(PnpError::NonFiniteObjectPoint { index });
    }
    let p = pca(object);
    let eig = p.2;
    let scale = eig[0].max(f64::MIN_POSITIVE);
    if eig[1] <= 1e-12 * scale || eig[0] <= 1e-24 {
        return Err(PnpError::Collinear);
    }
    Ok(p)
}

fn pca(object: &[Point3<f64>]) -> Pca {
    let n = object.len().max(1) as f64;
    let c = object
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        / n;
    let mut s = Matrix3::zeros();
    for p in object {
        let d = p.coords - c;
        s += d * d.transpose();
    }
    match SymmetricEigen::try_new(s, f64::EPSILON, 200) {
        Some(eig) => {
            let mut idx = [0usize, 1, 2];
            idx.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
            let axes = Matrix3::from_columns(&[
                eig.eigenvectors.column(idx[0]).into_owned(),
                eig.eigenvectors.column(idx[1]).into_owned(),
                eig.eigenvectors.column(idx[2]).into_owned(),
            ]);
            let vals = [
                eig.eigenvalues[idx[0]].max(0.0),
                eig.eigenvalues[idx[1]].max(0.0),
                eig.eigenvalues[idx[2]].max(0.0),
            ];
            (c, axes, vals)
        }
        None => (c, Matrix3::identity(), [0.0; 3]),
    }
}

/// EPnP alone (no iterative refinement of the reprojection error).
///
/// Non-planar configurations use four control points; (near-)planar ones three.
///
/// # Errors
/// See [`validate`]; [`PnpError::Degenerate`] when no candidate gives a finite pose;
/// [`PnpError::BehindCamera`] when the best pose has a point at or behind the camera.
pub fn epnp(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
) -> Result<PnpSolution, PnpError> {
    let pca = check(object, image)?;
    epnp_with_pca(object, image, camera, &pca)
}

fn epnp_unchecked(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
) -> Result<PnpSolution, PnpError> {
    epnp_with_pca(object, image, camera, &pca(object))
}

/// EPnP on points already checked, with their PCA.
pub(crate) fn epnp_with_pca(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    pca: &Pca,
) -> Result<PnpSolution, PnpError> {
    let xn: Vec<[f64; 2]> = image.iter().map(|&uv| camera.normalize(uv)).collect();
    let (r, t) = epnp_normalized(object, &xn, pca)?;
    let pose = isometry(&r, &t);
    check_depths(object, &pose)?;
    Ok(PnpSolution {
        pose,
        rms_px: rms_px(object, image, camera, &pose),
    })
}

/// EPnP followed by Levenberg-Marquardt on the reprojection error: the default solver.
///
/// # Errors
/// As [`epnp`].
pub fn solve_pnp(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    lm: &LmConfig,
) -> Result<PnpSolution, PnpError> {
    validate(object, image)?;
    solve_pnp_unchecked(object, image, camera, lm)
}

fn solve_pnp_unchecked(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    lm: &LmConfig,
) -> Result<PnpSolution, PnpError> {
    let initial = epnp_unchecked(object, image, camera)?;
    refine_lm_unchecked(object, image, camera, &initial.pose, lm)
}

/// Levenberg-Marquardt refinement of the reprojection error (6 degrees of freedom) from `initial`.
///
/// # Errors
/// See [`validate`]; [`PnpError::BehindCamera`] when the refined pose has a point behind the camera.
pub fn refine_lm(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    initial: &Isometry3<f64>,
    config: &LmConfig,
) -> Result<PnpSolution, PnpError> {
    validate(object, image)?;
    refine_lm_unchecked(object, image, camera, initial, config)
}

fn refine_lm_unchecked(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    initial: &Isometry3<f64>,
    config: &LmConfig,
) -> Result<PnpSolution, PnpError> {
    let mut rot = initial.rotation.to_rotation_matrix();
    let mut t = initial.translation.vector;
    let mut cost = reprojection_cost(object, image, camera, &rot, &t);
    let mut lambda = 1e-3;
    for _ in 0..config.max_iterations {
        if !cost.is_finite() {
            break;
        }
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        for (p, uv) in object.iter().zip(image) {
            let rp = rot * p.coords;
            let pc = rp + t;
            let iz = 1.0 / pc.z;
            let ru = camera.fx * pc.x * iz + camera.cx - uv[0];
            let rv = camera.fy * pc.y * iz + camera.cy - uv[1];
            // d(pixel)/d(pc)
            let du = Vector3::new(camera.fx * iz, 0.0, -camera.fx * pc.x * iz * iz);
            let dv = Vector3::new(0.0, camera.fy * iz, -camera.fy * pc.y * iz * iz);
            // d(pc)/d(omega) = -[rp]x (left perturbation), d(pc)/dt = I
            let ju = Vector6::new(
                rp.y * du.z - rp.z * du.y,
                rp.z * du.x - rp.x * du.z,
                rp.x * du.y - rp.y * du.x,
                du.x,
                du.y,
                du.z,
            );
            let jv = Vector6::new(
                rp.y * dv.z - rp.z * dv.y,
                rp.z * dv.x - rp.x * dv.z,
                rp.x * dv.y - rp.y * dv.x,
                dv.x,
                dv.y,
                dv.z,
            );
            jtj += ju * ju.transpose() + jv * jv.transpose();
            jtr += ju * ru + jv * rv;
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj;
            for k in 0..6 {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let omega = Vector3::new(step[0], step[1], step[2]);
            let new_rot = Rotation3::new(omega) * rot;
            let new_t = t + Vector3::new(step[3], step[4], step[5]);
            let new_cost = reprojection_cost(object, image, camera, &new_rot, &new_t);
            if new_cost <= cost {
                let small = step.norm() < config.step_tolerance || cost - new_cost <= 1e-12 * cost;
                rot = new_rot;
                t = new_t;
                cost = new_cost;
                lambda = (lambda * 0.1).max(1e-12);
                improved = !small;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let pose = isometry(rot.matrix(), &t);
    check_depths(object, &pose)?;
    Ok(PnpSolution {
        pose,
        rms_px: rms_px(object, image, camera, &pose),
    })
}

/// Robust PnP: EPnP + LM on all points; when a point's error exceeds the threshold, poses of the
/// subsets leaving out 1, then 2 points are scored by their truncated squared error over all
/// points, and the best is refit on its inliers. With 4 points there is no redundancy to find an
/// outlier and the plain solution is returned.
///
/// # Errors
/// See [`validate`]; [`PnpError::NoConsensus`] when no hypothesis has enough inliers.
pub fn solve_pnp_robust(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    config: &RobustPnpConfig,
) -> Result<RobustPnpSolution, PnpError> {
    validate(object, image)?;
    let n = object.len();
    let thr = config.inlier_threshold_px;
    let mut hypotheses = 1;
    let full = solve_pnp_unchecked(object, image, camera, &config.lm);
    if let Ok(sol) = &full {
        let errs = pixel_errors(object, image, camera, &sol.pose);
        if errs.iter().all(|&e| e < thr) || n <= 4 {
            return Ok(RobustPnpSolution {
                solution: *sol,
                inliers: vec![true; n],
                hypotheses,
            });
        }
    } else if n <= 4 {
        return full.map(|s| RobustPnpSolution {
            solution: s,
            inliers: vec![true; n],
            hypotheses,
        });
    }

    let mut best: Option<(f64, Isometry3<f64>, usize)> = None;
    let consider = |pose: &Isometry3<f64>, best: &mut Option<(f64, Isometry3<f64>, usize)>| {
        let errs = pixel_errors(object, image, camera, pose);
        let count = errs.iter().filter(|&&e| e < thr).count();
        let cost: f64 = errs.iter().map(|e| e.min(thr).powi(2)).sum();
        if best.as_ref().is_none_or(|(c, _, _)| cost < *c) {
            *best = Some((cost, *pose, count));
        }
    };
    if let Ok(sol) = &full {
        consider(&sol.pose, &mut best);
    }
    let mut sub_obj: Vec<Point3<f64>> = Vec::with_capacity(n);
    let mut sub_img: Vec<[f64; 2]> = Vec::with_capacity(n);
    for k in 1..=config.max_outliers {
        if n < 4 + k {
            break;
        }
        let mut left_out: Vec<usize> = (0..k).collect();
        let mut tried = 0;
        loop {
            sub_obj.clear();
            sub_img.clear();
            for i in 0..n {
                if !left_out.contains(&i) {
                    sub_obj.push(object[i]);
                    sub_img.push(image[i]);
                }
            }
            if let Ok(sol) = solve_pnp_unchecked(&sub_obj, &sub_img, camera, &config.lm) {
                consider(&sol.pose, &mut best);
            }
            hypotheses += 1;
            tried += 1;
            if tried >= config.max_subsets || !next_combination(&mut left_out, n) {
                break;
            }
        }
        if best.as_ref().is_some_and(|(_, _, count)| *count >= n - k) {
            break;
        }
    }
    let needed = n.saturating_sub(config.max_outliers).max(4);
    let Some((_, pose, count)) = best else {
        return Err(full
            .err()
            .unwrap_or(PnpError::NoConsensus { needed, best: 0 }));
    };
    if count < needed {
        return Err(PnpError::NoConsensus {
            needed,
            best: count,
        });
    }
    // refit on the inliers, then re-label once
    let mut inliers: Vec<bool> = pixel_errors(object, image, camera, &pose)
        .iter()
        .map(|&e| e < thr)
        .collect();
    let mut pose = pose;
    for _ in 0..2 {
        let (o, i): (Vec<Point3<f64>>, Vec<[f64; 2]>) = object
            .iter()
            .zip(image)
            .zip(&inliers)
            .filter(|(_, keep)| **keep)
            .map(|((o, i), _)| (*o, *i))
            .unzip();
        let refit = refine_lm_unchecked(&o, &i, camera, &pose, &config.lm)?;
        pose = refit.pose;
        let relabel: Vec<bool> = pixel_errors(object, image, camera, &pose)
            .iter()
            .map(|&e| e < thr)
            .collect();
        let relabel_count = relabel.iter().filter(|&&b| b).count();
        if relabel == inliers || relabel_count < 4 {
            return Ok(RobustPnpSolution {
                solution: refit,
                inliers,
                hypotheses,
            });
        }
        inliers = relabel;
    }
    let (o, i): (Vec<Point3<f64>>, Vec<[f64; 2]>) = object
        .iter()
        .zip(image)
        .zip(&inliers)
        .filter(|(_, keep)| **keep)
        .map(|((o, i), _)| (*o, *i))
        .unzip();
    let solution = refine_lm_unchecked(&o, &i, camera, &pose, &config.lm)?;
    Ok(RobustPnpSolution {
        solution,
        inliers,
        hypotheses,
    })
}

/// Advances a sorted k-combination of `0..n` in place; false after the last one.
fn next_combination(c: &mut [usize], n: usize) -> bool {
    let k = c.len();
    for i in (0..k).rev() {
        if c[i] < n - k + i {
            c[i] += 1;
            for j in i + 1..k {
                c[j] = c[j - 1] + 1;
            }
            return true;
        }
    }
    false
}

/// Per-point reprojection error (px) of `pose`; infinite for points behind the camera.
#[must_use]
pub fn pixel_errors(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    pose: &Isometry3<f64>,
) -> Vec<f64> {
    object
        .iter()
        .zip(image)
        .map(|(p, uv)| match camera.project(&(pose * p)) {
            Ok(q) => (q[0] - uv[0]).hypot(q[1] - uv[1]),
            Err(_) => f64::INFINITY,
        })
        .collect()
}

fn rms_px(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    pose: &Isometry3<f64>,
) -> f64 {
    let rot = pose.rotation.to_rotation_matrix();
    let c = reprojection_cost(object, image, camera, &rot, &pose.translation.vector);
    (c / object.len().max(1) as f64).sqrt()
}

/// Sum of squared pixel errors; infinite when a point is not in front of the camera.
fn reprojection_cost(
    object: &[Point3<f64>],
    image: &[[f64; 2]],
    camera: &PinholeCamera,
    rot: &Rotation3<f64>,
    t: &Vector3<f64>,
) -> f64 {
    let mut cost = 0.0;
    for (p, uv) in object.iter().zip(image) {
        let pc = rot * p.coords + t;
        if pc.z <= 1e-9 {
            return f64::INFINITY;
        }
        let du = camera.fx * pc.x / pc.z + camera.cx - uv[0];
        let dv = camera.fy * pc.y / pc.z + camera.cy - uv[1];
        cost += du * du + dv * dv;
    }
    cost
}

fn check_depths(object: &[Point3<f64>], pose: &Isometry3<f64>) -> Result<(), PnpError> {
    for (index, p) in object.iter().enumerate() {
        let depth = (pose * p).z;
        if depth.is_nan() || depth <= 0.0 {
            return Err(PnpError::BehindCamera { index, depth });
        }
    }
    Ok(())
}

fn isometry(r: &Matrix3<f64>, t: &Vector3<f64>) -> Isometry3<f64> {
    let rot = Rotation3::from_matrix_unchecked(*r);
    Isometry3::from_parts(
        Translation3::from(*t),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// Kernel basis vectors (padded to 12 entries) and the number of control points.
type Kernel = [[f64; 12]; 4];

/// EPnP on normalised image coordinates: returns `(R, t)`.
fn epnp_normalized(
    object: &[Point3<f64>],
    xn: &[[f64; 2]],
    pca: &Pca,
) -> Result<(Matrix3<f64>, Vector3<f64>), PnpError> {
    let n = object.len();
    let (c0, axes, vals) = *pca;
    let planar = vals[2] <= 1e-8 * vals[0];
    let m = if planar { 3 } else { 4 };
    let nf = n as f64;
    // control points and barycentric coordinates
    let mut cw = [Vector3::zeros(); 4];
    cw[0] = c0;
    let mut scales = [0.0; 3];
    for k in 0..m - 1 {
        scales[k] = (vals[k] / nf).sqrt();
        cw[k + 1] = c0 + axes.column(k) * scales[k];
    }
    let mut alphas = Vec::with_capacity(n);
    for p in object {
        let d = p.coords - c0;
        let mut a = [0.0f64; 4];
        let mut sum = 0.0;
        for k in 0..m - 1 {
            a[k + 1] = axes.column(k).dot(&d) / scales[k];
            sum += a[k + 1];
        }
        a[0] = 1.0 - sum;
        alphas.push(a);
    }
    // M^T M accumulated without forming M, then its kernel (eigenvectors of the smallest
    // eigenvalues)
    let v = if planar {
        kernel_3(&alphas, xn)?
    } else {
        kernel_4(&alphas, xn)?
    };
    let nv = m;
    // L (pairs x products) and rho; product order b11, b12, b22, b13, b23, b33, b14, b24, b34, b44
    let pairs: &[(usize, usize)] = if planar {
        &[(0, 1), (0, 2), (1, 2)]
    } else {
        &[(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    };
    let mut l = [[0.0f64; 10]; 6];
    let mut rho = [0.0f64; 6];
    for (r, &(a, b)) in pairs.iter().enumerate() {
        let mut dv = [Vector3::zeros(); 4];
        for (k, d) in dv.iter_mut().enumerate().take(nv) {
            *d = Vector3::new(
                v[k][3 * a] - v[k][3 * b],
                v[k][3 * a + 1] - v[k][3 * b + 1],
                v[k][3 * a + 2] - v[k][3 * b + 2],
            );
        }
        let mut col = 0;
        for j in 0..nv {
            for i in 0..=j {
                let f = if i == j { 1.0 } else { 2.0 };
                l[r][col] = f * dv[i].dot(&dv[j]);
                col += 1;
            }
        }
        rho[r] = (cw[a] - cw[b]).norm_squared();
    }
    let rows = pairs.len();

    let mut candidates: Vec<[f64; 4]> = Vec::with_capacity(5);
    // N = 1 (planar; the non-planar N = 4 approximation below contains it)
    if planar && let Some([b11]) = least_squares(&l, &rho, rows, [0]) {
        candidates.push([b11.abs().sqrt(), 0.0, 0.0, 0.0]);
    }
    // N = 2: b11, b12, b22
    if let Some(b) = least_squares(&l, &rho, rows, [0, 1, 2]) {
        candidates.push(two_betas(b[0], b[1], b[2]));
    }
    if !planar {
        // N = 4 approximation: b11, b12, b13, b14
        if let Some(b) = least_squares(&l, &rho, rows, [0, 1, 3, 6]) {
            let b0 = b[0].abs().sqrt();
            if b0 > 0.0 {
                let s = if b[0] < 0.0 { -1.0 } else { 1.0 };
                candidates.push([b0, s * b[1] / b0, s * b[2] / b0, s * b[3] / b0]);
            }
        }
        // N = 3 approximation: b11, b12, b22, b13, b23
        if let Some(b) = least_squares(&l, &rho, rows, [0, 1, 2, 3, 4]) {
            let mut betas = two_betas(b[0], b[1], b[2]);
            betas[2] = if betas[0] != 0.0 {
                b[3] / betas[0]
            } else {
                0.0
            };
            candidates.push(betas);
        }
    }
    // weak-perspective start: every point at one depth, scaled by the spread ratio; its control
    // points projected on the kernel. It rescues 4- and 5-point cases where the linearised starts
    // all fall into the same wrong basin.
    if n <= 5
        && let Some(betas) = weak_perspective_betas(object, xn, &alphas, &v, m)
    {
        candidates.push(betas);
    }

    let mut best: Option<(f64, Matrix3<f64>, Vector3<f64>)> = None;
    let mut pc = Vec::with_capacity(n);
    let mut seen: Vec<[f64; 4]> = Vec::with_capacity(candidates.len());
    // every start converged by Gauss-Newton, turned into a pose, judged by reprojection error
    for betas in candidates {
        let betas = gauss_newton_betas(&l, &rho, rows, betas, nv, 10);
        // starts that converged to the same betas (up to the sign) give the same pose
        let size = betas.iter().map(|b| b.abs()).sum::<f64>().max(1e-300);
        let same = |o: &[f64; 4]| {
            let d: f64 = betas.iter().zip(o).map(|(a, b)| (a - b).abs()).sum();
            let e: f64 = betas.iter().zip(o).map(|(a, b)| (a + b).abs()).sum();
            d.min(e) < 1e-9 * size
        };
        if seen.iter().any(same) {
            continue;
        }
        seen.push(betas);
        if let Some((r, t)) = pose_from_betas(object, &alphas, &v, &betas, m, &mut pc) {
            let err = normalized_error(object, xn, &r, &t);
            if err.is_finite() && best.as_ref().is_none_or(|(e, _, _)| err < *e) {
                best = Some((err, r, t));
            }
        }
    }
    best.map(|(_, r, t)| (r, t))
        .ok_or(PnpError::Degenerate("no finite EPnP candidate"))
}

/// The original EPnP sign logic for the two-beta approximations.
fn two_betas(b11: f64, b12: f64, b22: f64) -> [f64; 4] {
    let mut betas = [0.0; 4];
    if b11 < 0.0 {
        betas[0] = (-b11).sqrt();
        betas[1] = if b22 < 0.0 { (-b22).sqrt() } else { 0.0 };
    } else {
        betas[0] = b11.sqrt();
        betas[1] = if b22 > 0.0 { b22.sqrt() } else { 0.0 };
    }
    if b12 < 0.0 {
        betas[0] = -betas[0];
    }
    betas
}

/// `kernel_M(alphas, xn)`: a basis of the (approximate) kernel of EPnP's `M` (`2n x 3M`), padded
/// to 12 entries, smallest singular direction first.
///
/// The x and y coordinates of the control points enter `M` linearly and separately, so for given
/// depths `Z` the best `X = G^-1 (A^T U A) Z` and `Y = G^-1 (A^T V A) Z` (with `A` the barycentric
/// coordinates, `G = A^T A`, `U`, `V` the diagonal image coordinates). Eliminating them (a Schur
/// complement of `M^T M`) leaves an `M x M` generalised eigenproblem in `Z` (the Rayleigh
/// quotient of the lifted vector) instead of a `3M x 3M` one. In the noise-free case it has
/// exactly the same kernel; with noise the vectors agree with the full problem's to first order
/// in the (small) eigenvalues. It is several times cheaper.
macro_rules! kernel_fn {
    ($name:ident, $mat:ty, $m:literal) => {
        fn $name(alphas: &[[f64; 4]], xn: &[[f64; 2]]) -> Result<Kernel, PnpError> {
            let mut g = <$mat>::zeros();
            let mut cu = <$mat>::zeros();
            let mut cv = <$mat>::zeros();
            let mut w = <$mat>::zeros();
            for (a, x) in alphas.iter().zip(xn) {
                let (u, v) = (x[0], x[1]);
                for i in 0..$m {
                    for j in 0..$m {
                        let aa = a[i] * a[j];
                        g[(i, j)] += aa;
                        cu[(i, j)] += aa * u;
                        cv[(i, j)] += aa * v;
                        w[(i, j)] += aa * (u * u + v * v);
                    }
                }
            }
            let chol = g
                .cholesky()
                .ok_or(PnpError::Degenerate("barycentric coordinates are singular"))?;
            let bu = chol.solve(&cu);
            let bv = chol.solve(&cv);
            let q = w - cu.transpose() * bu - cv.transpose() * bv;
            // the Rayleigh quotient of the lifted vector (X, Y, Z) is z^T Q z / z^T N z: solve the
            // generalised problem through the Cholesky factor of N
            let nrm = <$mat>::identity() + bu.transpose() * bu + bv.transpose() * bv;
            let ln = nrm
                .cholesky()
                .ok_or(PnpError::Degenerate("kernel normalisation is singular"))?
                .l();
            let ln_inv = ln
                .try_inverse()
                .ok_or(PnpError::Degenerate("kernel normalisation is singular"))?;
            let mut red = ln_inv * q * ln_inv.transpose();
            red = (red + red.transpose()) * 0.5;
            let eig = SymmetricEigen::try_new(red, 1e-15, 10_000)
                .ok_or(PnpError::Degenerate("eigen-decomposition did not converge"))?;
            let mut order = [0usize; $m];
            for (i, o) in order.iter_mut().enumerate() {
                *o = i;
            }
            order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
            let mut v = [[0.0; 12]; 4];
            for (k, vk) in v.iter_mut().enumerate().take($m) {
                let z = ln_inv.transpose() * eig.eigenvectors.column(order[k]);
                let x = bu * z;
                let y = bv * z;
                let norm = (x.norm_squared() + y.norm_squared() + z.norm_squared()).sqrt();
                if norm.is_nan() || norm <= 0.0 {
                    return Err(PnpError::Degenerate("zero kernel vector"));
                }
                for j in 0..$m {
                    vk[3 * j] = x[j] / norm;
                    vk[3 * j + 1] = y[j] / norm;
                    vk[3 * j + 2] = z[j] / norm;
                }
            }
            Ok(v)
        }
    };
}
kernel_fn!(kernel_3, Matrix3<f64>, 3);
kernel_fn!(kernel_4, Matrix4<f64>, 4);

/// Betas of the kernel combination closest to "all points at one depth `D`", `D` being the ratio
/// of the model's spread to the image's.
fn weak_perspective_betas(
    object: &[Point3<f64>],
    xn: &[[f64; 2]],
    alphas: &[[f64; 4]],
    v: &Kernel,
    m: usize,
) -> Option<[f64; 4]> {
    let n = object.len() as f64;
    let mw = object.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let (mu, mv) = xn
        .iter()
        .fold((0.0, 0.0), |(a, b), x| (a + x[0] / n, b + x[1] / n));
    let sw: f64 = object.iter().map(|p| (p.coords - mw).norm_squared()).sum();
    let si: f64 = xn
        .iter()
        .map(|x| (x[0] - mu).powi(2) + (x[1] - mv).powi(2))
        .sum();
    if si.is_nan() || si <= 0.0 {
        return None;
    }
    let depth = (sw / si).sqrt();
    // control points: least squares of alphas * cc = depth * (x, y, 1), via the normal equations
    let mut ata = Matrix4::<f64>::zeros();
    let mut atb = nalgebra::Matrix4x3::<f64>::zeros();
    for (a, x) in alphas.iter().zip(xn) {
        let target = [depth * x[0], depth * x[1], depth];
        for i in 0..m {
            for j in 0..m {
                ata[(i, j)] += a[i] * a[j];
            }
            for (c, t) in target.iter().enumerate() {
                atb[(i, c)] += a[i] * t;
            }
        }
    }
    if m == 3 {
        ata[(3, 3)] = 1.0;
    }
    let cc = ata.lu().solve(&atb)?;
    let mut betas = [0.0; 4];
    for (k, vk) in v.iter().enumerate().take(m) {
        let mut dot = 0.0;
        for j in 0..m {
            for c in 0..3 {
                dot += vk[3 * j + c] * cc[(j, c)];
            }
        }
        betas[k] = dot;
    }
    betas.iter().all(|b| b.is_finite()).then_some(betas)
}

/// Least squares on the columns `cols` of the first `rows` rows of `l` (normal equations).
fn least_squares<const K: usize>(
    l: &[[f64; 10]; 6],
    rho: &[f64; 6],
    rows: usize,
    cols: [usize; K],
) -> Option<[f64; K]> {
    if rows < K {
        return None;
    }
    let mut a = [[0.0; K]; K];
    let mut b = [0.0; K];
    for r in 0..rows {
        for i in 0..K {
            b[i] += l[r][cols[i]] * rho[r];
            for j in 0..K {
                a[i][j] += l[r][cols[i]] * l[r][cols[j]];
            }
        }
    }
    solve_small(a, b)
}

/// Gaussian elimination with partial pivoting; `None` when (numerically) singular.
fn solve_small<const K: usize>(mut a: [[f64; K]; K], mut b: [f64; K]) -> Option<[f64; K]> {
    let scale = a
        .iter()
        .flatten()
        .fold(0.0f64, |m, v| m.max(v.abs()))
        .max(f64::MIN_POSITIVE);
    for c in 0..K {
        let (p, pv) = (c..K)
            .map(|r| (r, a[r][c].abs()))
            .fold((c, -1.0), |best, x| if x.1 > best.1 { x } else { best });
        if pv <= 1e-14 * scale {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        let pivot = a[c];
        for r in c + 1..K {
            let f = a[r][c] / pivot[c];
            for (x, p) in a[r].iter_mut().zip(&pivot).skip(c) {
                *x -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; K];
    for c in (0..K).rev() {
        let mut s = b[c];
        for k in c + 1..K {
            s -= a[c][k] * x[k];
        }
        x[c] = s / a[c][c];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Gauss-Newton on the betas so that control-point distances match the model's: up to
/// `iterations` full steps (the original EPnP takes 5), stopping early on an exact fit, a
/// converged step or a singular system. Unused betas (`nv = 3`) stay zero.
fn gauss_newton_betas(
    l: &[[f64; 10]; 6],
    rho: &[f64; 6],
    rows: usize,
    mut b: [f64; 4],
    nv: usize,
    iterations: usize,
) -> [f64; 4] {
    if nv == 3 {
        b[3] = 0.0;
    }
    for _ in 0..iterations {
        let mut jtj = Matrix4::<f64>::zeros();
        let mut jtr = nalgebra::Vector4::<f64>::zeros();
        let mut sq = 0.0;
        let p = [
            b[0] * b[0],
            b[0] * b[1],
            b[1] * b[1],
            b[0] * b[2],
            b[1] * b[2],
            b[2] * b[2],
            b[0] * b[3],
            b[1] * b[3],
            b[2] * b[3],
            b[3] * b[3],
        ];
        for (lr, rr) in l.iter().zip(rho).take(rows) {
            let val: f64 = lr.iter().zip(&p).map(|(x, y)| x * y).sum();
            let g = nalgebra::Vector4::new(
                2.0 * lr[0] * b[0] + lr[1] * b[1] + lr[3] * b[2] + lr[6] * b[3],
                lr[1] * b[0] + 2.0 * lr[2] * b[1] + lr[4] * b[2] + lr[7] * b[3],
                lr[3] * b[0] + lr[4] * b[1] + 2.0 * lr[5] * b[2] + lr[8] * b[3],
                lr[6] * b[0] + lr[7] * b[1] + lr[8] * b[2] + 2.0 * lr[9] * b[3],
            );
            let res = rr - val;
            sq += res * res;
            jtr += g * res;
            jtj.syger(1.0, &g, &g, 1.0);
        }
        if sq < 1e-30 {
            break;
        }
        if nv == 3 {
            for k in 0..3 {
                jtj[(3, k)] = 0.0;
            }
            jtj[(3, 3)] = 1.0;
            jtr[3] = 0.0;
        }
        // tiny damping keeps the factorisation defined when a direction is flat
        let scale = jtj[(0, 0)]
            .max(jtj[(1, 1)])
            .max(jtj[(2, 2)])
            .max(jtj[(3, 3)]);
        for k in 0..4 {
            jtj[(k, k)] += 1e-14 * scale;
        }
        let Some(chol) = jtj.cholesky() else {
            break;
        };
        let delta = chol.solve(&jtr);
        if !delta.iter().all(|d| d.is_finite()) {
            break;
        }
        let mut step = 0.0;
        let mut size = 0.0;
        for k in 0..nv {
            b[k] += delta[k];
            step += delta[k].abs();
            size += b[k].abs();
        }
        if step <= 1e-12 * size {
            break;
        }
    }
    b
}

fn pose_from_betas(
    object: &[Point3<f64>],
    alphas: &[[f64; 4]],
    v: &Kernel,
    betas: &[f64; 4],
    m: usize,
    pc: &mut Vec<Vector3<f64>>,
) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let mut cc = [Vector3::zeros(); 4];
    for (j, c) in cc.iter_mut().enumerate().take(m) {
        for (k, vk) in v.iter().enumerate().take(m) {
            *c += Vector3::new(vk[3 * j], vk[3 * j + 1], vk[3 * j + 2]) * betas[k];
        }
    }
    pc.clear();
    pc.extend(
        alphas
            .iter()
            .map(|a| (0..m).fold(Vector3::zeros(), |acc, j| acc + cc[j] * a[j])),
    );
    let mean_z = pc.iter().map(|p| p.z).sum::<f64>();
    if mean_z < 0.0 {
        for p in pc.iter_mut() {
            *p = -*p;
        }
    }
    absolute_orientation(object, pc)
}

/// Kabsch: the rotation and translation with `pc ≈ R pw + t` in least squares.
fn absolute_orientation(
    pw: &[Point3<f64>],
    pc: &[Vector3<f64>],
) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let n = pw.len() as f64;
    let mw = pw.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mc = pc.iter().fold(Vector3::zeros(), |a, p| a + p) / n;
    let mut h = Matrix3::zeros();
    for (w, c) in pw.iter().zip(pc) {
        h += (c - mc) * (w.coords - mw).transpose();
    }
    let svd = SVD::try_new(h, true, true, 1e-15, 200)?;
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * vt;
    let t = mc - r * mw;
    (r.iter().all(|x| x.is_finite()) && t.iter().all(|x| x.is_finite())).then_some((r, t))
}

fn normalized_error(
    object: &[Point3<f64>],
    xn: &[[f64; 2]],
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
) -> f64 {
    let mut e = 0.0;
    for (p, x) in object.iter().zip(xn) {
        let pc = r * p.coords + t;
        if pc.z <= 0.0 {
            return f64::INFINITY;
        }
        e += (pc.x / pc.z - x[0]).powi(2) + (pc.y / pc.z - x[1]).powi(2);
    }
    e
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::model::{PlanarPose, SensorMount, trolley_keypoints};

    fn project_all(pose: &Isometry3<f64>, pts: &[Point3<f64>]) -> Vec<[f64; 2]> {
        pts.iter()
            .map(|p| PinholeCamera::REFERENCE.project(&(pose * p)).unwrap())
            .collect()
    }

    fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
        let dt = (a.translation.vector - b.translation.vector).norm();
        let dr = a.rotation.angle_to(&b.rotation);
        (dt, dr)
    }

    #[test]
    fn combinations_enumerate_all_pairs() {
        let mut c = vec![0, 1];
        let mut count = 1;
        while next_combination(&mut c, 6) {
            count += 1;
        }
        assert_eq!(count, 15);
    }

    #[test]
    fn epnp_is_exact_on_noise_free_trolley_views() {
        let pts = trolley_keypoints();
        for (k, (x, y, th)) in [
            (3.0, 0.5, 0.3),
            (5.5, -1.2, 2.9),
            (8.0, 2.0, -1.4),
            (4.0, 0.0, 0.0),
        ]
        .iter()
        .enumerate()
        {
            let truth = SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(*x, *y, *th));
            let img = project_all(&truth, &pts);
            let sol = epnp(&pts, &img, &PinholeCamera::REFERENCE).unwrap();
            let (dt, dr) = pose_error(&sol.pose, &truth);
            assert!(dt <= 1e-9 && dr <= 1e-9, "case {k}: {dt:e} m, {dr:e} rad");
        }
    }

    #[test]
    fn epnp_is_exact_on_a_generic_3d_pose() {
        let pts: Vec<Point3<f64>> = (0..10)
            .map(|i| {
                let f = i as f64;
                Point3::new((f * 1.3).sin(), (f * 0.7).cos(), 0.5 * (f * 2.1).sin())
            })
            .collect();
        let truth = Isometry3::from_parts(
            Translation3::new(0.2, -0.1, 6.0),
            UnitQuaternion::from_euler_angles(0.3, -0.5, 1.1),
        );
        let img = project_all(&truth, &pts);
        let sol = epnp(&pts, &img, &PinholeCamera::REFERENCE).unwrap();
        let (dt, dr) = pose_error(&sol.pose, &truth);
        assert!(dt <= 1e-9 && dr <= 1e-9, "{dt:e} {dr:e}");
    }

    #[test]
    fn four_and_five_points_give_the_exact_pose_after_refinement() {
        let all = trolley_keypoints();
        let truth = SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(4.5, 0.4, 0.8));
        for subset in [
            &[0usize, 1, 2, 3][..],
            &[0, 1, 4, 5],
            &[0, 2, 3, 5],
            &[1, 2, 3, 4, 5],
            &[0, 1, 2, 3, 4],
        ] {
            let pts: Vec<Point3<f64>> = subset.iter().map(|&i| all[i]).collect();
            let img = project_all(&truth, &pts);
            let sol =
                solve_pnp(&pts, &img, &PinholeCamera::REFERENCE, &LmConfig::default()).unwrap();
            let (dt, dr) = pose_error(&sol.pose, &truth);
            assert!(dt <= 1e-6 && dr <= 1e-6, "{subset:?}: {dt:e} {dr:e}");
        }
    }

    #[test]
    fn lm_recovers_from_a_perturbed_start() {
        let pts = trolley_keypoints();
        let truth = SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(6.0, -0.5, 1.0));
        let img = project_all(&truth, &pts);
        let start = Isometry3::from_parts(
            Translation3::new(0.1, -0.05, 0.3),
            UnitQuaternion::from_euler_angles(0.05, 0.1, -0.05),
        ) * truth;
        let sol = refine_lm(
            &pts,
            &img,
            &PinholeCamera::REFERENCE,
            &start,
            &LmConfig::default(),
        )
        .unwrap();
        let (dt, dr) = pose_error(&sol.pose, &truth);
        assert!(dt <= 1e-9 && dr <= 1e-9, "{dt:e} {dr:e}");
        assert!(sol.rms_px < 1e-8);
    }

    #[test]
    fn fewer_than_four_points_is_an_error() {
        let pts = &trolley_keypoints()[..3];
        let img = [[1.0, 2.0]; 3];
        assert_eq!(
            epnp(pts, &img, &PinholeCamera::REFERENCE),
            Err(PnpError::TooFewPoints { got: 3 })
        );
    }

    #[test]
    fn mismatched_lengths_are_an_error() {
        let pts = trolley_keypoints();
        let img = [[1.0, 2.0]; 5];
        assert_eq!(
            epnp(&pts, &img, &PinholeCamera::REFERENCE),
            Err(PnpError::LengthMismatch {
                objects: 6,
                images: 5
            })
        );
    }

    #[test]
    fn collinear_points_are_an_error() {
        let pts: Vec<Point3<f64>> = (0..5)
            .map(|i| Point3::new(0.1 * i as f64, 0.2 * i as f64, 1.0))
            .collect();
        let img: Vec<[f64; 2]> = (0..5)
            .map(|i| [600.0 + i as f64, 300.0 + 2.0 * i as f64])
            .collect();
        assert_eq!(
            epnp(&pts, &img, &PinholeCamera::REFERENCE),
            Err(PnpError::Collinear)
        );
        let same = vec![Point3::new(1.0, 1.0, 1.0); 4];
        assert_eq!(
            epnp(&same, &img[..4], &PinholeCamera::REFERENCE),
            Err(PnpError::Collinear)
        );
    }

    #[test]
    fn non_finite_pixels_are_an_error() {
        let pts = trolley_keypoints();
        let mut img = [[600.0, 300.0]; 6];
        img[3][1] = f64::NAN;
        assert_eq!(
            epnp(&pts, &img, &PinholeCamera::REFERENCE),
            Err(PnpError::NonFinitePixel { index: 3 })
        );
        img[3][1] = f64::INFINITY;
        assert_eq!(
            solve_pnp_robust(
                &pts,
                &img,
                &PinholeCamera::REFERENCE,
                &RobustPnpConfig::default()
            )
            .map(|_| ()),
            Err(PnpError::NonFinitePixel { index: 3 })
        );
    }

    #[test]
    fn non_finite_object_points_are_an_error() {
        let mut pts = trolley_keypoints();
        pts[2].x = f64::NAN;
        let img = [[600.0, 300.0]; 6];
        assert_eq!(
            epnp(&pts, &img, &PinholeCamera::REFERENCE),
            Err(PnpError::NonFiniteObjectPoint { index: 2 })
        );
    }

    #[test]
    fn points_behind_the_camera_are_an_error() {
        // a pose with the model straddling the image plane: the pixels of the points behind the
        // camera are mirrored, so no pose in front of the camera explains them
        let pts = trolley_keypoints();
        let truth = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.1),
            UnitQuaternion::from_euler_angles(0.0, 1.4, 0.0),
        );
        let img: Vec<[f64; 2]> = pts
            .iter()
            .map(|p| {
                let c = truth * p;
                [900.0 * c.x / c.z + 640.0, 900.0 * c.y / c.z + 360.0]
            })
            .collect();
        assert!(pts.iter().any(|p| (truth * p).z < 0.0));
        let r = refine_lm(
            &pts,
            &img,
            &PinholeCamera::REFERENCE,
            &truth,
            &LmConfig::default(),
        );
        assert!(matches!(r, Err(PnpError::BehindCamera { .. })), "{r:?}");
    }

    #[test]
    fn robust_solve_removes_one_and_two_outliers() {
        let pts = trolley_keypoints();
        let truth = SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(5.0, 0.5, 0.6));
        let clean = project_all(&truth, &pts);
        for bad in [&[2usize][..], &[0, 5], &[3, 4]] {
            let mut img = clean.clone();
            for (k, &b) in bad.iter().enumerate() {
                img[b][0] += 45.0 + 10.0 * k as f64;
                img[b][1] -= 30.0;
            }
            let sol = solve_pnp_robust(
                &pts,
                &img,
                &PinholeCamera::REFERENCE,
                &RobustPnpConfig::default(),
            )
            .unwrap();
            for (i, inl) in sol.inliers.iter().enumerate() {
                assert_eq!(*inl, !bad.contains(&i), "{bad:?}: {:?}", sol.inliers);
            }
            let (dt, dr) = pose_error(&sol.solution.pose, &truth);
            assert!(dt < 1e-6 && dr < 1e-6, "{dt:e} {dr:e}");
        }
    }
}
