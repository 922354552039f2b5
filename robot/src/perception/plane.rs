//! The short-range pipeline: a LiDAR cloud → region-of-interest filter → RANSAC plane → least
//! squares refit on the inliers → the trolley's back-plane centre and yaw.
//!
//! The yaw comes from the plane normal (its sign chosen towards the sensor). The centre's depth
//! comes from the plane; its lateral position from the frame's side edges (the rear posts): the
//! inliers are projected onto the fitted plane *along their rays*, which removes the range noise,
//! and the extreme lateral returns give the edges. When only one edge is in the field of view the
//! model width places the centre; when neither is, the centre is the middle of what is seen and
//! is flagged as laterally unobservable.

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::model::{
    BACK_PLANE_HALF_WIDTH, BACK_PLANE_X, BACK_PLANE_Z_MAX, BACK_PLANE_Z_MIN, POST_RADIUS,
    PlanarPose,
};

/// Why no back plane was found.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PlaneError {
    /// The cloud has no finite point.
    #[error("the point cloud is empty")]
    EmptyCloud,
    /// Too few points survive the region-of-interest filter.
    #[error("{got} points in the region of interest, need {need}")]
    TooFewPoints {
        /// Points left.
        got: usize,
        /// Points needed.
        need: usize,
    },
    /// No plane has enough inliers.
    #[error("no plane with {need} inliers (best had {best})")]
    NoPlane {
        /// Inliers of the best hypothesis.
        best: usize,
        /// Inliers needed.
        need: usize,
    },
    /// The dominant plane is tilted from the vertical by more than allowed.
    #[error("the plane is tilted {tilt_deg:.1} deg from the vertical")]
    NotVertical {
        /// Tilt (degrees).
        tilt_deg: f64,
    },
    /// The plane is too far from the expected trolley (heading or back-plane centre): something
    /// else (a person between the sensor and the trolley, a crate) dominates the region of
    /// interest.
    #[error(
        "the plane is {deviation_deg:.1} deg and {distance:.3} m away from the expected trolley's back plane"
    )]
    PriorMismatch {
        /// Heading deviation (degrees).
        deviation_deg: f64,
        /// Distance between the found and the expected back-plane centres (m).
        distance: f64,
    },
    /// The plane's main object is wider than the trolley's back frame: clutter lies in its plane.
    #[error("the object in the plane is {width:.3} m wide, wider than the back frame")]
    TooWide {
        /// Measured width (m).
        width: f64,
    },
    /// A setting is out of range.
    #[error("invalid plane-fit setting: {0}")]
    InvalidConfig(&'static str),
}

/// An axis-aligned box in the sensor frame (floor-aligned axes, origin at the sensor).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Roi {
    /// x range (m).
    pub x: [f64; 2],
    /// y range (m).
    pub y: [f64; 2],
    /// z range (m), relative to the sensor.
    pub z: [f64; 2],
}

impl Roi {
    /// The box around the back plane of a trolley expected at `expected` (sensor frame), with
    /// `margin` (m) around the frame, and the height band of the mesh panel (floor relative)
    /// for a sensor `sensor_height` above the floor: this drops the floor, the wheels and the
    /// handle bar.
    #[must_use]
    pub fn around(expected: &PlanarPose, sensor_height: f64, margin: f64) -> Roi {
        let (bx, by) = expected.transform_point(BACK_PLANE_X, 0.0);
        let half = BACK_PLANE_HALF_WIDTH + POST_RADIUS + margin;
        Roi {
            x: [bx - margin - 0.3 * half, bx + margin + 0.3 * half],
            y: [by - half, by + half],
            z: [
                BACK_PLANE_Z_MIN - 0.03 - sensor_height,
                BACK_PLANE_Z_MAX - 0.02 - sensor_height,
            ],
        }
    }

    /// Whether `p` is inside.
    #[must_use]
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        (self.x[0]..=self.x[1]).contains(&p.x)
            && (self.y[0]..=self.y[1]).contains(&p.y)
            && (self.z[0]..=self.z[1]).contains(&p.z)
    }
}

/// A plane `normal · p + offset = 0` with a unit normal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    /// Unit normal.
    pub normal: Vector3<f64>,
    /// Offset.
    pub offset: f64,
}

impl Plane {
    /// Signed distance of `p`.
    #[must_use]
    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        self.normal.dot(&p.coords) + self.offset
    }

    /// Tilt of the plane from the vertical (rad): 0 for a wall, pi/2 for the floor.
    #[must_use]
    pub fn tilt(&self) -> f64 {
        self.normal.z.abs().min(1.0).asin()
    }
}

/// RANSAC settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RansacConfig {
    /// Inlier band half-width (m); about 2.5 sigma of the range noise.
    pub threshold: f64,
    /// Iteration cap.
    pub max_iterations: usize,
    /// Wanted probability of drawing one all-inlier sample (adapts the iteration count).
    pub confidence: f64,
    /// Hypotheses tilted more than this (rad) are scored apart: only a vertical plane is accepted.
    pub max_tilt: f64,
    /// Seed of the sampler (each call restarts it: a cloud always gives the same answer).
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            threshold: 0.05,
            max_iterations: 300,
            confidence: 0.999,
            max_tilt: 10f64.to_radians(),
            seed: 7,
        }
    }
}

/// A RANSAC result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacPlane {
    /// The best vertical plane (after the least-squares refit on its inliers).
    pub plane: Plane,
    /// Its inliers.
    pub inliers: usize,
    /// RMS distance of the inliers (m).
    pub rms: f64,
    /// Hypotheses drawn.
    pub iterations: usize,
}

/// Fits a near-vertical plane with RANSAC (MSAC scoring), then refits it by least squares on the
/// inliers twice.
///
/// # Errors
/// [`PlaneError::TooFewPoints`] below 3 points or `min_inliers`; [`PlaneError::NotVertical`]
/// when only a tilted plane has `min_inliers`; [`PlaneError::NoPlane`] otherwise.
pub fn ransac_plane(
    points: &[Point3<f64>],
    config: &RansacConfig,
    min_inliers: usize,
) -> Result<RansacPlane, PlaneError> {
    if config.threshold.is_nan()
        || config.threshold <= 0.0
        || config.max_iterations == 0
        || !(0.0..1.0).contains(&config.confidence)
    {
        return Err(PlaneError::InvalidConfig(
            "threshold > 0, iterations > 0, confidence in [0, 1)",
        ));
    }
    let n = points.len();
    let need = min_inliers.max(3);
    if n < need {
        return Err(PlaneError::TooFewPoints { got: n, need });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let thr2 = config.threshold * config.threshold;
    let mut best: Option<(f64, Plane, usize)> = None;
    let mut best_tilted: Option<(usize, Plane)> = None;
    let mut needed_iterations = config.max_iterations;
    let mut it = 0;
    while it < needed_iterations.min(config.max_iterations) {
        it += 1;
        let a = rng.random_range(0..n);
        let b = rng.random_range(0..n);
        let c = rng.random_range(0..n);
        if a == b || b == c || a == c {
            continue;
        }
        let nrm = (points[b] - points[a]).cross(&(points[c] - points[a]));
        let len = nrm.norm();
        if len < 1e-9 {
            continue;
        }
        let normal = nrm / len;
        let plane = Plane {
            normal,
            offset: -normal.dot(&points[a].coords),
        };
        let mut cost = 0.0;
        let mut count = 0;
        for p in points {
            let d2 = plane.distance(p).powi(2);
            if d2 < thr2 {
                count += 1;
                cost += d2;
            } else {
                cost += thr2;
            }
        }
        if plane.tilt() > config.max_tilt {
            if best_tilted.is_none_or(|(c, _)| count > c) {
                best_tilted = Some((count, plane));
            }
            continue;
        }
        if best.is_none_or(|(c, _, _)| cost < c) {
            best = Some((cost, plane, count));
            let w = count as f64 / n as f64;
            let denom = (1.0 - w.powi(3)).ln();
            if denom < 0.0 {
                let k = ((1.0 - config.confidence).ln() / denom).ceil();
                needed_iterations = if k.is_finite() {
                    (k as usize).max(10)
                } else {
                    config.max_iterations
                };
            }
        }
    }
    let best_count = best.map_or(0, |(_, _, c)| c);
    let Some((_, mut plane, count)) = best.filter(|&(_, _, c)| c >= need) else {
        if let Some((tc, tp)) = best_tilted
            && tc >= need
            && tc > best_count
        {
            return Err(PlaneError::NotVertical {
                tilt_deg: tp.tilt().to_degrees(),
            });
        }
        return Err(PlaneError::NoPlane {
            best: best_count,
            need,
        });
    };
    let mut inliers = count;
    let mut rms = 0.0;
    for _ in 0..2 {
        let Some((refit, k, r)) = refit_plane(points, &plane, config.threshold) else {
            break;
        };
        plane = refit;
        inliers = k;
        rms = r;
    }
    if plane.tilt() > config.max_tilt {
        return Err(PlaneError::NotVertical {
            tilt_deg: plane.tilt().to_degrees(),
        });
    }
    if inliers < need {
        return Err(PlaneError::NoPlane {
            best: inliers,
            need,
        });
    }
    Ok(RansacPlane {
        plane,
        inliers,
        rms,
        iterations: it,
    })
}

/// Least-squares plane (smallest principal axis) through the points within `threshold` of `plane`.
fn refit_plane(
    points: &[Point3<f64>],
    plane: &Plane,
    threshold: f64,
) -> Option<(Plane, usize, f64)> {
    let mut sum = Vector3::zeros();
    let mut k = 0usize;
    for p in points {
        if plane.distance(p).abs() < threshold {
            sum += p.coords;
            k += 1;
        }
    }
    if k < 3 {
        return None;
    }
    let c = sum / k as f64;
    let mut s = Matrix3::zeros();
    for p in points {
        if plane.distance(p).abs() < threshold {
            let d = p.coords - c;
            s += d * d.transpose();
        }
    }
    let eig = SymmetricEigen::try_new(s, f64::EPSILON, 200)?;
    let imin = eig.eigenvalues.imin();
    let mut normal: Vector3<f64> = eig.eigenvectors.column(imin).into_owned();
    if normal.dot(&plane.normal) < 0.0 {
        normal = -normal;
    }
    let refit = Plane {
        normal,
        offset: -normal.dot(&c),
    };
    let mut sq = 0.0;
    let mut count = 0usize;
    for p in points {
        let d = refit.distance(p);
        if d.abs() < threshold {
            sq += d * d;
            count += 1;
        }
    }
    (count >= 3).then(|| (refit, count, (sq / count as f64).sqrt()))
}

/// Settings of the back-plane estimator.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BackPlaneConfig {
    /// Region of interest; `None` keeps every point.
    pub roi: Option<Roi>,
    /// RANSAC settings.
    pub ransac: RansacConfig,
    /// Points needed in the ROI and as plane inliers.
    pub min_inliers: usize,
    /// Sensor height above the floor (m): places the panel's mid-height.
    pub sensor_height: f64,
    /// Half the sensor's field of view (rad): an extreme return at the border is a cut, not an edge.
    pub half_fov: f64,
    /// A gap wider than this (m) along the plane splits the returns into separate objects.
    pub cluster_gap: f64,
    /// Accepted deviation of the measured frame width from the model (m).
    pub width_tolerance: f64,
    /// Expected trolley pose (sensor frame), e.g. the tracked estimate: its lateral position is
    /// used when neither edge is in view, and a result whose heading deviates from it by more
    /// than `max_prior_deviation` or whose back-plane centre lies farther than
    /// `max_prior_distance` from the expected one is rejected.
    pub prior: Option<PlanarPose>,
    /// See `prior` (rad).
    pub max_prior_deviation: f64,
    /// See `prior` (m).
    pub max_prior_distance: f64,
}

impl Default for BackPlaneConfig {
    fn default() -> Self {
        Self {
            roi: None,
            ransac: RansacConfig::default(),
            min_inliers: 40,
            sensor_height: 0.4,
            half_fov: 35.2f64.to_radians(),
            cluster_gap: 0.06,
            width_tolerance: 0.04,
            prior: None,
            max_prior_deviation: 0.3,
            max_prior_distance: 0.35,
        }
    }
}

/// Which side edges of the back frame were found.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum EdgeState {
    /// Both posts seen: the centre is their midpoint.
    Both,
    /// Only the trolley's left edge seen: the model width places the centre.
    LeftOnly,
    /// Only the trolley's right edge seen.
    RightOnly,
    /// Neither edge seen (too close): the lateral position is not observable.
    Neither,
}

/// The back-plane estimate (sensor frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BackPlaneEstimate {
    /// The refit plane, normal towards the sensor.
    pub plane: Plane,
    /// Back-plane centre on the floor `(x, y)` (m).
    pub centre: [f64; 2],
    /// The trolley's planar pose (sensor frame): centre moved half a trolley along its heading.
    pub trolley: PlanarPose,
    /// Which edges were seen.
    pub edges: EdgeState,
    /// Points in the region of interest.
    pub roi_points: usize,
    /// Plane inliers.
    pub inliers: usize,
    /// RMS distance of the inliers from the plane (m).
    pub rms: f64,
    /// Tilt from the vertical (rad).
    pub tilt: f64,
}

impl BackPlaneEstimate {
    /// Whether the lateral position was measured (at least one edge seen).
    #[must_use]
    pub fn lateral_observable(&self) -> bool {
        self.edges != EdgeState::Neither
    }
}

/// Estimates the trolley's back plane from one cloud (sensor frame). Non-finite points are
/// dropped (no-return markers).
///
/// Steps: ROI filter; RANSAC (vertical planes only) with a least-squares refit; the inliers
/// projected onto the plane along their rays and split into objects at lateral gaps; the plane
/// refit on the largest object only (this drops clutter that happens to lie in the plane's band);
/// edges: an extreme of that object is a real edge when the field of view and the ROI would
/// have shown more beyond it. The centre is the midpoint of the post axes when both edges are
/// seen, an edge moved by the model half-width when one is, and the prior's (else the object's
/// middle) lateral position when neither is.
///
/// # Errors
/// [`PlaneError::EmptyCloud`], [`PlaneError::TooFewPoints`], [`PlaneError::NoPlane`],
/// [`PlaneError::NotVertical`], [`PlaneError::TooWide`], [`PlaneError::PriorMismatch`],
/// [`PlaneError::InvalidConfig`].
pub fn fit_back_plane(
    points: &[Point3<f64>],
    config: &BackPlaneConfig,
) -> Result<BackPlaneEstimate, PlaneError> {
    if !(config.cluster_gap > 0.0 && config.half_fov > 0.0 && config.width_tolerance >= 0.0) {
        return Err(PlaneError::InvalidConfig(
            "cluster gap, field of view and width tolerance",
        ));
    }
    let finite = points
        .iter()
        .filter(|p| p.coords.iter().all(|c| c.is_finite()));
    if finite.clone().next().is_none() {
        return Err(PlaneError::EmptyCloud);
    }
    let roi: Vec<Point3<f64>> = finite
        .filter(|p| config.roi.is_none_or(|r| r.contains(p)))
        .copied()
        .collect();
    let need = config.min_inliers.max(3);
    if roi.len() < need {
        return Err(PlaneError::TooFewPoints {
            got: roi.len(),
            need,
        });
    }
    let fit = ransac_plane(&roi, &config.ransac, need)?;
    let thr = config.ransac.threshold;
    let mut plane = towards_sensor(fit.plane);
    let mut inliers = fit.inliers;
    let mut rms = fit.rms;
    let mut cluster: Vec<Sample> = Vec::new();
    for round in 0..2 {
        let samples = project_inliers(&roi, &plane, thr);
        cluster = largest_cluster(samples, config.cluster_gap);
        if round == 1 {
            break;
        }
        // refit on the main object's points only
        let (lo, hi) = match (cluster.first(), cluster.last()) {
            (Some(f), Some(l)) => (f.s - config.cluster_gap, l.s + config.cluster_gap),
            _ => return Err(PlaneError::NoPlane { best: 0, need }),
        };
        let lateral = lateral_axis(&plane);
        let members: Vec<Point3<f64>> = roi
            .iter()
            .filter(|p| plane.distance(p).abs() < thr)
            .filter(|p| {
                let along = plane.normal.dot(&p.coords);
                along.abs() > 1e-9 && {
                    let s = lateral.dot(&(p.coords * (-plane.offset / along)));
                    (lo..=hi).contains(&s)
                }
            })
            .copied()
            .collect();
        if members.len() >= need
            && let Some((refit, k, r)) = refit_plane(&members, &plane, thr)
        {
            plane = towards_sensor(refit);
            inliers = k;
            rms = r;
        }
    }
    if plane.tilt() > config.ransac.max_tilt {
        return Err(PlaneError::NotVertical {
            tilt_deg: plane.tilt().to_degrees(),
        });
    }
    let (Some(first), Some(last)) = (cluster.first().copied(), cluster.last().copied()) else {
        return Err(PlaneError::NoPlane { best: 0, need });
    };
    let lateral = lateral_axis(&plane);
    let theta = (-plane.normal.y).atan2(-plane.normal.x);
    let p0 = -plane.normal * plane.offset;
    let up = plane.normal.cross(&lateral);
    // what the sensor could have seen of this plane: field of view and ROI, over the panel band
    let band = [
        BACK_PLANE_Z_MIN - config.sensor_height,
        BACK_PLANE_Z_MAX - config.sensor_height,
    ];
    let (vis_lo, vis_hi) = visible_span(
        &plane,
        &lateral,
        &up,
        band,
        config.half_fov,
        config.roi.as_ref(),
    );
    let margin = 0.01;
    let right_seen = first.s > vis_lo + margin;
    let left_seen = last.s < vis_hi - margin;
    let width = last.s - first.s;
    let model_width = 2.0 * (BACK_PLANE_HALF_WIDTH + POST_RADIUS);
    if width > model_width + config.width_tolerance {
        return Err(PlaneError::TooWide { width });
    }
    // a post seen at horizontal angle beta to the normal has its silhouette r / cos(beta) from
    // its axis, in the plane through the axes
    let post_axis = |x: &Sample, inward: f64| x.s + inward * POST_RADIUS / x.cos_beta.max(0.3);
    let prior_s = config.prior.map(|q| {
        let (bx, by) = q.transform_point(BACK_PLANE_X, 0.0);
        lateral.dot(&Vector3::new(bx, by, 0.0))
    });
    let (centre_s, edges) = match (left_seen, right_seen) {
        (true, true) if (width - model_width).abs() <= config.width_tolerance => (
            0.5 * (post_axis(&first, 1.0) + post_axis(&last, -1.0)),
            EdgeState::Both,
        ),
        (true, false) => (
            post_axis(&last, -1.0) - BACK_PLANE_HALF_WIDTH,
            EdgeState::LeftOnly,
        ),
        (false, true) => (
            post_axis(&first, 1.0) + BACK_PLANE_HALF_WIDTH,
            EdgeState::RightOnly,
        ),
        _ => (
            prior_s.unwrap_or(0.5 * (first.s + last.s)),
            EdgeState::Neither,
        ),
    };
    // the plane's point closest to the sensor, moved along the lateral axis and to mid-panel height
    let a = centre_s - lateral.dot(&p0);
    let z_mid = 0.5 * (BACK_PLANE_Z_MIN + BACK_PLANE_Z_MAX) - config.sensor_height;
    let b = if up.z.abs() > 1e-9 {
        (z_mid - p0.z) / up.z
    } else {
        0.0
    };
    let c = p0 + lateral * a + up * b;
    let (s, co) = theta.sin_cos();
    let trolley = PlanarPose::new(c.x - BACK_PLANE_X * co, c.y - BACK_PLANE_X * s, theta);
    if let Some(prior) = config.prior {
        let deviation = crate::perception::model::wrap_angle(theta - prior.theta).abs();
        let (bx, by) = prior.transform_point(BACK_PLANE_X, 0.0);
        let distance = (c.x - bx).hypot(c.y - by);
        if deviation > config.max_prior_deviation || distance > config.max_prior_distance {
            return Err(PlaneError::PriorMismatch {
                deviation_deg: deviation.to_degrees(),
                distance,
            });
        }
    }
    Ok(BackPlaneEstimate {
        plane,
        centre: [c.x, c.y],
        trolley,
        edges,
        roi_points: roi.len(),
        inliers,
        rms,
        tilt: plane.tilt(),
    })
}

/// An inlier projected onto the plane along its ray.
#[derive(Clone, Copy, Debug)]
struct Sample {
    /// Lateral coordinate (m) along the trolley's y axis.
    s: f64,
    /// Cosine of the ray's horizontal angle to the plane normal.
    cos_beta: f64,
}

/// The plane with its normal pointing to the sensor (the origin).
fn towards_sensor(p: Plane) -> Plane {
    if p.offset < 0.0 {
        Plane {
            normal: -p.normal,
            offset: -p.offset,
        }
    } else {
        p
    }
}

/// The trolley's y axis (left) for a back plane whose normal points to the sensor: `(n_y, -n_x)`.
fn lateral_axis(p: &Plane) -> Vector3<f64> {
    let h = p.normal.x.hypot(p.normal.y).max(1e-12);
    Vector3::new(p.normal.y / h, -p.normal.x / h, 0.0)
}

fn project_inliers(points: &[Point3<f64>], plane: &Plane, thr: f64) -> Vec<Sample> {
    let lateral = lateral_axis(plane);
    let nh = Vector3::new(plane.normal.x, plane.normal.y, 0.0);
    let nh_len = nh.norm().max(1e-12);
    let mut out: Vec<Sample> = points
        .iter()
        .filter(|p| plane.distance(p).abs() < thr)
        .filter_map(|p| {
            let along = plane.normal.dot(&p.coords);
            if along.abs() < 1e-9 {
                return None;
            }
            let q = p.coords * (-plane.offset / along);
            let qh = q.x.hypot(q.y);
            let cos_beta = if qh > 1e-9 {
                (nh.dot(&Vector3::new(q.x, q.y, 0.0)) / (nh_len * qh)).abs()
            } else {
                1.0
            };
            Some(Sample {
                s: lateral.dot(&q),
                cos_beta,
            })
        })
        .collect();
    out.sort_by(|a, b| a.s.total_cmp(&b.s));
    out
}

/// The largest run of samples without a lateral gap wider than `gap`.
fn largest_cluster(samples: Vec<Sample>, gap: f64) -> Vec<Sample> {
    let (mut best_lo, mut best_hi, mut start) = (0usize, 0usize, 0usize);
    for i in 1..=samples.len() {
        if i == samples.len() || samples[i].s - samples[i - 1].s > gap {
            if i - start > best_hi - best_lo {
                best_lo = start;
                best_hi = i;
            }
            start = i;
        }
    }
    samples[best_lo..best_hi].to_vec()
}

/// The lateral interval of the plane that lies inside the field of view (a cone of half-angle
/// `half_fov` about the x axis) and the ROI, at any height of `band` (sensor frame).
fn visible_span(
    plane: &Plane,
    lateral: &Vector3<f64>,
    up: &Vector3<f64>,
    band: [f64; 2],
    half_fov: f64,
    roi: Option<&Roi>,
) -> (f64, f64) {
    let p0 = -plane.normal * plane.offset;
    let t2 = half_fov.tan().powi(2);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let steps = 24;
    for k in 0..=steps {
        let z = band[0] + (band[1] - band[0]) * k as f64 / steps as f64;
        if up.z.abs() < 1e-9 {
            break;
        }
        let c = p0 + up * ((z - p0.z) / up.z);
        // t2 (c.x + a l.x)^2 - (c.y + a l.y)^2 - (c.z + a l.z)^2 >= 0
        let qa = t2 * lateral.x * lateral.x - lateral.y * lateral.y - lateral.z * lateral.z;
        let qb = 2.0 * (t2 * c.x * lateral.x - c.y * lateral.y - c.z * lateral.z);
        let qc = t2 * c.x * c.x - c.y * c.y - c.z * c.z;
        let disc = qb * qb - 4.0 * qa * qc;
        let (mut a0, mut a1) = if qa < -1e-12 {
            if disc < 0.0 {
                continue;
            }
            let r = disc.sqrt();
            let (x, y) = ((-qb + r) / (2.0 * qa), (-qb - r) / (2.0 * qa));
            (x.min(y), x.max(y))
        } else {
            // a grazing plane: the cone does not bound it laterally
            (f64::NEG_INFINITY, f64::INFINITY)
        };
        if let Some(r) = roi {
            for (axis, bounds) in [(0usize, r.x), (1usize, r.y)] {
                let (ci, li) = (c[axis], lateral[axis]);
                if li.abs() > 1e-9 {
                    let (x, y) = ((bounds[0] - ci) / li, (bounds[1] - ci) / li);
                    a0 = a0.max(x.min(y));
                    a1 = a1.min(x.max(y));
                } else if !(bounds[0]..=bounds[1]).contains(&ci) {
                    a1 = a0 - 1.0;
                }
            }
        }
        if a1 >= a0 {
            let base = lateral.dot(&c);
            lo = lo.min(base + a0);
            hi = hi.max(base + a1);
        }
    }
    (lo, hi)
}
