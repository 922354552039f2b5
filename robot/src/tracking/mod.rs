//! Obstacles and people from the laser: the scan points the map does not explain (farther than
//! [`TrackerParams::unexplained`] from an occupied cell) are clustered (consecutive beams with a
//! gap below [`TrackerParams::cluster_gap`]), each cluster becomes a disc (a person-sized
//! cluster a least-squares circle of the person's radius, [`fit_circle_radius`]; otherwise a
//! free least-squares circle for a round arc, or the points' centroid and their extent), and
//! the discs are tracked with constant-velocity Kalman filters. Each track estimates its
//! person's body radius from the arcs wide enough to tell it and moves the detections' centres
//! to it. Data association: Mahalanobis gating (chi-square, 2 degrees of freedom), then nearest
//! neighbour, cheapest pair first; the leftovers within [`TrackerParams::manoeuvre_gate`] are
//! paired as manoeuvres (a person starting, stopping or turning back) with the velocity
//! covariance inflated. A track that misses its detections is dropped after
//! [`TrackerParams::max_missed`], or held up to [`TrackerParams::max_hidden`] while its
//! prediction lies out of the scanner's view ([`SensorView`]). Confirmed tracks become the planner's [`ObstacleDisc`]s (radius plus
//! the safety margin, velocity zero below a threshold, so that standing things count as static).

use std::f64::consts::PI;

use nalgebra::{Matrix2, Matrix3, Matrix4, Vector2, Vector3, Vector4};

use crate::control::planner::ObstacleDisc;
use crate::mapping::grid::LikelihoodField;
use crate::perception::PlanarPose;
use crate::perception::model::wrap_angle;
use crate::scan::Scan;

/// Tracker settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerParams {
    /// A point farther than this from the map is unexplained (m).
    pub unexplained: f64,
    /// Points farther than this from the robot are ignored (m).
    pub range: f64,
    /// Largest gap between consecutive points of a cluster (m).
    pub cluster_gap: f64,
    /// Fewest points of a cluster.
    pub min_points: usize,
    /// A fitted circle is used when its radius is within this range (m) ...
    pub circle_radius: [f64; 2],
    /// ... and every point lies within this distance of it (m). The static obstacles use a
    /// tight one, so that the end of a counter (a flat face between two corners) is not taken
    /// for a pillar; the default (people: partial, noisy arcs) checks nothing.
    pub circle_tolerance: f64,
    /// The radius of a person's body as the laser sees it (m). A cluster no wider than a
    /// person (its end points at most this diameter plus 0.1 m apart, the points within 4 cm
    /// root mean square of the circle) gets a least-squares
    /// circle of this radius ([`fit_circle_radius`]): a partial arc does not determine the
    /// radius well (the free fit shrinks it, and rejects slivers), and the points' centroid of a
    /// half arc lies about `2 r / pi` in front of the centre. `None` (the static obstacles)
    /// fits the radius too.
    pub person_radius: Option<f64>,
    /// A person-sized cluster measures the body radius (a free circle fit) when its points
    /// span at least this angle around the centre (rad).
    pub body_arc: f64,
    /// Margin added to every disc's radius (m).
    pub margin: f64,
    /// Measurement noise of a disc centre (m).
    pub sigma_measurement: f64,
    /// White acceleration noise of the motion model (m/s^2).
    pub sigma_accel: f64,
    /// Gate on the squared Mahalanobis distance (chi-square, 2 dof; 9.21 is 99 %).
    pub gate: f64,
    /// A track and a person-sized detection left over by the gated association are still
    /// paired when the detection lies within this distance (m) of the track's prediction: a
    /// manoeuvre (a person
    /// starting, stopping or turning back within a scan period; the filter's acceleration noise
    /// covers walking, not such steps). 0 turns it off.
    pub manoeuvre_gate: f64,
    /// On such a pairing the velocity variance grows by the square of this (m/s) and the
    /// position variance by the squared innovation, so the filter follows the new motion
    /// within a few scans instead of coasting on the old one.
    pub sigma_manoeuvre: f64,
    /// Updates before a track is confirmed.
    pub confirm: u32,
    /// A track without a measurement for this long is dropped (s) ...
    pub max_missed: f64,
    /// ... unless it is confirmed and its predicted centre lies outside the scanner's view
    /// (behind the robot, in the sector the scanner does not cover, or beyond
    /// [`TrackerParams::range`]): then it coasts on its velocity for up to this long (s), since
    /// its missing detections say nothing. A person standing behind a reversing robot keeps
    /// their track; a walker who left the view coasts on and is dropped, or is dropped as soon
    /// as the prediction comes back into view without a detection.
    pub max_hidden: f64,
    /// Tracks slower than this are reported as static (m/s).
    pub static_speed: f64,
}

impl Default for TrackerParams {
    fn default() -> Self {
        Self {
            unexplained: 0.2,
            range: 8.0,
            cluster_gap: 0.2,
            min_points: 4,
            circle_radius: [0.1, 0.45],
            circle_tolerance: f64::INFINITY,
            person_radius: Some(0.25),
            body_arc: 2.0,
            margin: 0.05,
            sigma_measurement: 0.03,
            sigma_accel: 1.5,
            gate: 9.21,
            manoeuvre_gate: 0.5,
            sigma_manoeuvre: 1.5,
            confirm: 3,
            max_missed: 0.6,
            max_hidden: 2.0,
            static_speed: 0.15,
        }
    }
}

/// What the scanner covers in one scan: the points within `range` of `origin` whose bearing
/// from `heading` lies in `[angle_min, angle_max]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorView {
    /// The scanner's position (world frame).
    pub origin: [f64; 2],
    /// The scanner's heading (rad).
    pub heading: f64,
    /// Bearing of the first beam, relative to the heading (rad).
    pub angle_min: f64,
    /// Bearing of the last beam, relative to the heading (rad).
    pub angle_max: f64,
    /// Range within which the tracker uses points (m).
    pub range: f64,
}

impl SensorView {
    /// A view of everything: every track that misses its detections is dropped after
    /// [`TrackerParams::max_missed`].
    pub const EVERYWHERE: Self = Self {
        origin: [0.0, 0.0],
        heading: 0.0,
        angle_min: -PI,
        angle_max: PI,
        range: f64::INFINITY,
    };

    /// The view of `scan`, taken at `pose`, out to the tracker's `range`.
    #[must_use]
    pub fn of_scan(scan: &Scan, pose: &PlanarPose, range: f64) -> Self {
        let last = scan.angle(scan.ranges.len().saturating_sub(1));
        Self {
            origin: [pose.x, pose.y],
            heading: pose.theta,
            angle_min: scan.angle_min.min(last),
            angle_max: scan.angle_min.max(last),
            range: range.min(scan.range_max),
        }
    }

    /// Whether the scanner covers `point`. A non-finite point is not seen.
    #[must_use]
    pub fn sees(&self, point: [f64; 2]) -> bool {
        let (dx, dy) = (point[0] - self.origin[0], point[1] - self.origin[1]);
        let d = dx.hypot(dy);
        if d.is_nan() || d > self.range {
            return false;
        }
        if self.angle_max - self.angle_min >= 2.0 * PI || d == 0.0 {
            return true;
        }
        let bearing = wrap_angle(dy.atan2(dx) - self.heading);
        (self.angle_min..=self.angle_max).contains(&bearing)
    }
}

/// A disc detected in one scan (world frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    /// Centre.
    pub centre: [f64; 2],
    /// Radius covering the points (m), without the margin.
    pub radius: f64,
    /// Points in the cluster.
    pub points: usize,
    /// The body radius the centre was fitted with (m; see [`TrackerParams::person_radius`]).
    pub fit_radius: f64,
    /// How the centre moves per metre of a larger body radius (zero when the radius was not
    /// fixed): the tracker moves it to the radius it estimated for the track.
    pub centre_per_radius: [f64; 2],
    /// The radius of a free circle fit when the arc is wide enough to tell it
    /// ([`TrackerParams::body_arc`]): a measurement of the body radius.
    pub body_radius: Option<f64>,
    /// A person-sized cluster (fitted with the person's radius): only these may be paired as
    /// manoeuvres (the centre of a larger object jumps as its visible faces change).
    pub person: bool,
}

impl From<ClusterDisc> for Detection {
    /// The detection of a cluster's disc (`round` is not carried: a detection is used whatever
    /// its shape).
    fn from(d: ClusterDisc) -> Self {
        Self {
            centre: d.centre,
            radius: d.radius,
            points: d.points,
            fit_radius: d.fit_radius,
            centre_per_radius: d.centre_per_radius,
            body_radius: d.body_radius,
            person: d.person,
        }
    }
}

impl Detection {
    /// The centre for a body of radius `radius`.
    #[must_use]
    pub fn centre_for(&self, radius: f64) -> [f64; 2] {
        let k = radius - self.fit_radius;
        [
            self.centre[0] + k * self.centre_per_radius[0],
            self.centre[1] + k * self.centre_per_radius[1],
        ]
    }
}

/// A track.
#[derive(Clone, Debug, PartialEq)]
pub struct Track {
    /// Identifier.
    pub id: u64,
    /// State `(x, y, vx, vy)`.
    pub state: [f64; 4],
    covariance: Matrix4<f64>,
    /// Radius (m), without the margin.
    pub radius: f64,
    /// Estimated body radius (m): the prior [`TrackerParams::person_radius`], averaged with
    /// the detections' free-fit radii.
    pub body_radius: f64,
    body_samples: f64,
    /// Time of the first measurement (s).
    pub born: f64,
    /// Time of the last measurement (s).
    pub seen: f64,
    /// Measurements so far.
    pub hits: u32,
}

impl Track {
    /// Whether the track is confirmed.
    #[must_use]
    pub fn confirmed(&self, params: &TrackerParams) -> bool {
        self.hits >= params.confirm
    }
}

/// Least-squares circle through `pts` (Kasa): `(centre, radius)`.
fn fit_circle(pts: &[[f64; 2]]) -> Option<([f64; 2], f64)> {
    let n = pts.len() as f64;
    let (mx, my) = pts
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p[0] / n, b + p[1] / n));
    let (mut suu, mut svv, mut suv, mut suuu, mut svvv, mut suvv, mut svuu) =
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for p in pts {
        let (u, v) = (p[0] - mx, p[1] - my);
        suu += u * u;
        svv += v * v;
        suv += u * v;
        suuu += u * u * u;
        svvv += v * v * v;
        suvv += u * v * v;
        svuu += v * u * u;
    }
    let a = Matrix2::new(suu, suv, suv, svv);
    let b = Vector2::new(0.5 * (suuu + suvv), 0.5 * (svvv + svuu));
    let c = a.lu().solve(&b)?;
    let r = (c[0] * c[0] + c[1] * c[1] + (suu + svv) / n).sqrt();
    r.is_finite().then_some(([mx + c[0], my + c[1]], r))
}

/// A person-sized cluster is a person when its points lie within this root mean square
/// distance (m) of the circle of the person's radius (a flat face or a corner does not).
const PERSON_RMS: f64 = 0.04;

/// Least-squares circle of the given `radius` through `pts` seen from `from` (Gauss-Newton on
/// the geometric distances, started behind the points' centroid): its centre, `None` when it
/// does not converge or lies in front of the points.
#[must_use]
pub fn fit_circle_radius(pts: &[[f64; 2]], radius: f64, from: [f64; 2]) -> Option<[f64; 2]> {
    if pts.is_empty() || !radius.is_finite() || radius <= 0.0 {
        return None;
    }
    let n = pts.len() as f64;
    let m = pts
        .iter()
        .fold([0.0, 0.0], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
    let (dx, dy) = (m[0] - from[0], m[1] - from[1]);
    let dist = dx.hypot(dy);
    if !dist.is_finite() || dist <= 0.0 {
        return None;
    }
    let u = [dx / dist, dy / dist];
    let mut c = [m[0] + 0.8 * radius * u[0], m[1] + 0.8 * radius * u[1]];
    // the damping keeps the direction along the arc well-posed for a short sliver
    let damping = 1e-3 * n;
    for _ in 0..30 {
        let (mut a, mut g) = (Matrix2::identity() * damping, Vector2::zeros());
        for p in pts {
            let (ex, ey) = (c[0] - p[0], c[1] - p[1]);
            let d = ex.hypot(ey);
            if d < 1e-9 {
                continue;
            }
            let j = Vector2::new(ex / d, ey / d);
            a += j * j.transpose();
            g += j * (d - radius);
        }
        let step = a.lu().solve(&(-g))?;
        c = [c[0] + step[0], c[1] + step[1]];
        if step.norm() < 1e-7 {
            break;
        }
    }
    let behind = (c[0] - from[0]).hypot(c[1] - from[1]) > dist;
    (c[0].is_finite() && c[1].is_finite() && behind).then_some(c)
}

/// Least-squares circle through `pts` (Gauss-Newton on the geometric distances from the
/// centre `c` and radius `r`): `(centre, radius)`.
fn fit_circle_free(pts: &[[f64; 2]], c: [f64; 2], r: f64) -> Option<([f64; 2], f64)> {
    let (mut c, mut r) = (c, r);
    for _ in 0..30 {
        let (mut a, mut g) = (Matrix3::identity() * 1e-9, Vector3::zeros());
        for p in pts {
            let (ex, ey) = (c[0] - p[0], c[1] - p[1]);
            let d = ex.hypot(ey);
            if d < 1e-9 {
                continue;
            }
            let j = Vector3::new(ex / d, ey / d, -1.0);
            a += j * j.transpose();
            g += j * (d - r);
        }
        let step = a.lu().solve(&(-g))?;
        c = [c[0] + step[0], c[1] + step[1]];
        r += step[2];
        if step.norm() < 1e-7 {
            break;
        }
    }
    (c[0].is_finite() && c[1].is_finite() && r.is_finite() && r > 0.0).then_some((c, r))
}

/// The scan points within [`TrackerParams::range`] (world frame, robot at `pose`) that `field`
/// explains (`explained`: within [`TrackerParams::unexplained`] of the map) or does not, cut
/// into clusters wherever consecutive points are more than [`TrackerParams::cluster_gap`]
/// apart. The last cluster may be empty.
#[must_use]
pub fn clusters(
    field: &LikelihoodField,
    scan: &Scan,
    pose: &PlanarPose,
    params: &TrackerParams,
    explained: bool,
) -> Vec<Vec<[f64; 2]>> {
    let mut clusters: Vec<Vec<[f64; 2]>> = Vec::new();
    let mut current: Vec<[f64; 2]> = Vec::new();
    for (_, a, r) in scan.valid_beams(1) {
        if r > params.range {
            continue;
        }
        let (x, y) = pose.transform_point(r * a.cos(), r * a.sin());
        if (field.distance(x, y) < params.unexplained) != explained {
            continue;
        }
        if let Some(last) = current.last()
            && (last[0] - x).hypot(last[1] - y) > params.cluster_gap
        {
            clusters.push(std::mem::take(&mut current));
        }
        current.push([x, y]);
    }
    clusters.push(current);
    clusters
}

/// The discs of the scan points that `field` does not explain, for the robot at `pose`.
#[must_use]
pub fn detect(
    field: &LikelihoodField,
    scan: &Scan,
    pose: &PlanarPose,
    params: &TrackerParams,
) -> Vec<Detection> {
    let clusters = clusters(field, scan, pose, params, false);
    clusters
        .iter()
        .filter(|c| c.len() >= params.min_points)
        .filter_map(|pts| disc_of(pts, pose, params))
        .map(Detection::from)
        .collect()
}

/// A cluster's disc.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClusterDisc {
    /// Centre.
    pub centre: [f64; 2],
    /// Radius covering the points (m).
    pub radius: f64,
    /// Points.
    pub points: usize,
    /// Whether a circle fitted (a round arc facing the robot).
    pub round: bool,
    /// The radius the centre was fitted with (the person's radius, or the free fit's).
    pub fit_radius: f64,
    /// How the centre moves per metre of a larger person radius (zero unless it was fixed).
    pub centre_per_radius: [f64; 2],
    /// The free circle fit's radius of a person-sized arc wide enough to tell it.
    pub body_radius: Option<f64>,
    /// Fitted with the person's radius.
    pub person: bool,
}

/// The disc of the cluster `pts` seen from `pose`: for a person-sized cluster (see
/// [`TrackerParams::person_radius`]) the circle of the person's radius, with the free fit's
/// radius when the arc spans [`TrackerParams::body_arc`]; otherwise the least-squares circle
/// when it is round (radius within [`TrackerParams::circle_radius`], every point within
/// [`TrackerParams::circle_tolerance`] of it, centre behind the points), otherwise the
/// centroid and the points' extent. `None` for an empty cluster.
#[must_use]
pub fn disc_of(pts: &[[f64; 2]], pose: &PlanarPose, params: &TrackerParams) -> Option<ClusterDisc> {
    if pts.is_empty() {
        return None;
    }
    let n = pts.len() as f64;
    let centroid = pts
        .iter()
        .fold([0.0, 0.0], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
    let extent = |c: [f64; 2]| {
        pts.iter()
            .map(|p| (p[0] - c[0]).hypot(p[1] - c[1]))
            .fold(0.0, f64::max)
    };
    if let Some(r) = params.person_radius
        && let (Some(first), Some(last)) = (pts.first(), pts.last())
        && (first[0] - last[0]).hypot(first[1] - last[1]) <= 2.0 * r + 0.1
        && let Some(c) = fit_circle_radius(pts, r, [pose.x, pose.y])
        && pts
            .iter()
            .map(|p| ((p[0] - c[0]).hypot(p[1] - c[1]) - r).powi(2))
            .sum::<f64>()
            <= n * PERSON_RMS * PERSON_RMS
    {
        const DR: f64 = 0.01;
        let centre_per_radius = fit_circle_radius(pts, r + DR, [pose.x, pose.y])
            .map_or([0.0, 0.0], |c2| [(c2[0] - c[0]) / DR, (c2[1] - c[1]) / DR]);
        let (u, v) = (
            [first[0] - c[0], first[1] - c[1]],
            [last[0] - c[0], last[1] - c[1]],
        );
        let span = (u[0] * v[1] - u[1] * v[0])
            .abs()
            .atan2(u[0] * v[0] + u[1] * v[1]);
        let body_radius = (span >= params.body_arc)
            .then(|| fit_circle_free(pts, c, r))
            .flatten()
            .map(|(_, rf)| rf)
            .filter(|rf| (params.circle_radius[0]..=params.circle_radius[1]).contains(rf));
        return Some(ClusterDisc {
            centre: c,
            radius: extent(c).max(r),
            points: pts.len(),
            round: true,
            fit_radius: r,
            centre_per_radius,
            body_radius,
            person: true,
        });
    }
    let circle = if pts.len() >= 3 {
        fit_circle(pts)
    } else {
        None
    }
    .filter(|(c, r)| {
        let behind = (c[0] - pose.x).hypot(c[1] - pose.y)
            > (centroid[0] - pose.x).hypot(centroid[1] - pose.y);
        let on_circle = pts
            .iter()
            .all(|p| ((p[0] - c[0]).hypot(p[1] - c[1]) - r).abs() <= params.circle_tolerance);
        (params.circle_radius[0]..=params.circle_radius[1]).contains(r) && behind && on_circle
    });
    let centre = circle.map_or(centroid, |(c, _)| c);
    Some(ClusterDisc {
        centre,
        radius: extent(centre).max(circle.map_or(0.0, |(_, r)| r)),
        points: pts.len(),
        round: circle.is_some(),
        fit_radius: circle.map_or(0.0, |(_, r)| r),
        centre_per_radius: [0.0, 0.0],
        body_radius: None,
        person: false,
    })
}

/// The body radius of a track is the mean of at most this many measurements (the prior
/// included): a running mean that still follows a track handed over to another person.
const BODY_SAMPLES_MAX: f64 = 30.0;

/// The multi-target tracker.
#[derive(Clone, Debug)]
pub struct Tracker {
    /// Settings.
    pub params: TrackerParams,
    tracks: Vec<Track>,
    next_id: u64,
    time: Option<f64>,
}

impl Tracker {
    /// An empty tracker.
    #[must_use]
    pub fn new(params: TrackerParams) -> Self {
        Self {
            params,
            tracks: Vec::new(),
            next_id: 0,
            time: None,
        }
    }

    /// All tracks, tentative ones included.
    #[must_use]
    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    fn predict(&mut self, dt: f64) {
        let f = Matrix4::new(
            1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        );
        let q = self.params.sigma_accel.powi(2);
        let (a, b, c) = (dt.powi(4) / 4.0 * q, dt.powi(3) / 2.0 * q, dt * dt * q);
        let qm = Matrix4::new(
            a, 0.0, b, 0.0, 0.0, a, 0.0, b, b, 0.0, c, 0.0, 0.0, b, 0.0, c,
        );
        for t in &mut self.tracks {
            let x = f * Vector4::from(t.state);
            t.state = [x[0], x[1], x[2], x[3]];
            t.covariance = f * t.covariance * f.transpose() + qm;
        }
    }

    /// Advances to time `t` and updates with `detections` of a scan that covered `view` (an
    /// empty slice, e.g. from a scan without valid beams, only predicts and ages the tracks).
    pub fn update(&mut self, t: f64, detections: &[Detection], view: &SensorView) {
        let dt = self.time.map_or(0.0, |t0| (t - t0).max(0.0));
        self.time = Some(t);
        if dt > 0.0 {
            self.predict(dt);
        }
        let p = self.params;
        let r = Matrix2::identity() * p.sigma_measurement.powi(2);
        // gated pairs by Mahalanobis distance, cheapest first
        let mut pairs = Vec::new();
        for (ti, tr) in self.tracks.iter().enumerate() {
            let s = tr.covariance.fixed_view::<2, 2>(0, 0) + r;
            let Some(si) = s.try_inverse() else { continue };
            for (di, d) in detections.iter().enumerate() {
                let c = d.centre_for(tr.body_radius);
                let y = Vector2::new(c[0] - tr.state[0], c[1] - tr.state[1]);
                let m = (y.transpose() * si * y)[0];
                if m <= p.gate {
                    pairs.push((m, ti, di));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut track_used = vec![false; self.tracks.len()];
        let mut det_used = vec![false; detections.len()];
        let mut matched = Vec::new();
        for (_, ti, di) in pairs {
            if !track_used[ti] && !det_used[di] {
                track_used[ti] = true;
                det_used[di] = true;
                matched.push((ti, di, false));
            }
        }
        // manoeuvres: the leftovers within the Euclidean gate, nearest first
        let mut pairs = Vec::new();
        for (ti, tr) in self
            .tracks
            .iter()
            .enumerate()
            .filter(|(ti, _)| !track_used[*ti])
        {
            for (di, d) in detections
                .iter()
                .enumerate()
                .filter(|(di, _)| !det_used[*di])
            {
                let c = d.centre_for(tr.body_radius);
                let e = (c[0] - tr.state[0]).hypot(c[1] - tr.state[1]);
                if e <= p.manoeuvre_gate {
                    pairs.push((e, ti, di));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, ti, di) in pairs {
            if !track_used[ti] && !det_used[di] {
                track_used[ti] = true;
                det_used[di] = true;
                matched.push((ti, di, true));
            }
        }
        for (ti, di, manoeuvre) in matched {
            let d = &detections[di];
            let tr = &mut self.tracks[ti];
            if let Some(b) = d.body_radius {
                tr.body_samples = (tr.body_samples + 1.0).min(BODY_SAMPLES_MAX);
                tr.body_radius += (b - tr.body_radius) / tr.body_samples;
            }
            let z = d.centre_for(tr.body_radius);
            if manoeuvre {
                let y2 = (z[0] - tr.state[0]).powi(2) + (z[1] - tr.state[1]).powi(2);
                for k in 0..2 {
                    tr.covariance[(k, k)] += y2;
                    tr.covariance[(k + 2, k + 2)] += p.sigma_manoeuvre.powi(2);
                }
            }
            let pm = tr.covariance;
            let s = pm.fixed_view::<2, 2>(0, 0) + r;
            let Some(si) = s.try_inverse() else { continue };
            let k = pm.fixed_view::<4, 2>(0, 0) * si;
            let y = Vector2::new(z[0] - tr.state[0], z[1] - tr.state[1]);
            let x = Vector4::from(tr.state) + k * y;
            tr.state = [x[0], x[1], x[2], x[3]];
            let mut ikh = Matrix4::identity();
            let mut block = ikh.fixed_view_mut::<4, 2>(0, 0);
            block -= &k;
            tr.covariance = ikh * pm;
            tr.radius = 0.7 * tr.radius + 0.3 * d.radius.max(tr.radius * 0.8);
            tr.hits += 1;
            tr.seen = t;
        }
        self.tracks.retain(|tr| {
            let missed = t - tr.seen;
            missed <= p.max_missed
                || (missed <= p.max_hidden
                    && tr.confirmed(&p)
                    && !view.sees([tr.state[0], tr.state[1]]))
        });
        for (di, d) in detections.iter().enumerate() {
            if det_used[di] {
                continue;
            }
            let mut cov = Matrix4::zeros();
            cov[(0, 0)] = p.sigma_measurement.powi(2);
            cov[(1, 1)] = p.sigma_measurement.powi(2);
            cov[(2, 2)] = 1.0;
            cov[(3, 3)] = 1.0;
            // the prior counts as one sample
            let prior = p.person_radius.unwrap_or(d.fit_radius);
            let (body_radius, body_samples) = d
                .body_radius
                .map_or((prior, 1.0), |b| (0.5 * (prior + b), 2.0));
            let c = d.centre_for(body_radius);
            self.tracks.push(Track {
                id: self.next_id,
                state: [c[0], c[1], 0.0, 0.0],
                covariance: cov,
                radius: d.radius,
                body_radius,
                body_samples,
                born: t,
                seen: t,
                hits: 1,
            });
            self.next_id += 1;
        }
    }

    /// The confirmed tracks as planner obstacles.
    #[must_use]
    pub fn obstacles(&self) -> Vec<ObstacleDisc> {
        let p = self.params;
        self.tracks
            .iter()
            .filter(|t| t.confirmed(&p))
            .map(|t| {
                let v = [t.state[2], t.state[3]];
                ObstacleDisc {
                    centre: [t.state[0], t.state[1]],
                    radius: t.radius + p.margin,
                    velocity: if v[0].hypot(v[1]) < p.static_speed {
                        [0.0, 0.0]
                    } else {
                        v
                    },
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::grid::{Cell, GridGeometry, OccupancyMap};
    use crate::sim::laser::{LaserParams, SimulatedLaser, Visible};
    use crate::sim::world::{Person, Rect, World};

    fn room() -> (World, LikelihoodField) {
        let rects = vec![
            Rect {
                centre: [5.0, -0.1],
                half: [5.2, 0.1],
                yaw: 0.0,
            },
            Rect {
                centre: [5.0, 8.1],
                half: [5.2, 0.1],
                yaw: 0.0,
            },
            Rect {
                centre: [-0.1, 4.0],
                half: [0.1, 4.2],
                yaw: 0.0,
            },
            Rect {
                centre: [10.1, 4.0],
                half: [0.1, 4.2],
                yaw: 0.0,
            },
        ];
        let world = World {
            discs: Vec::new(),
            rects: rects.clone(),
            people: vec![Person::new(vec![[2.0, 6.0], [8.0, 2.0]], 1.2, 0.0, false)],
            trolley: PlanarPose::new(50.0, 50.0, 0.0),
            return_spot: PlanarPose::new(0.0, 0.0, 0.0),
            time: 0.0,
        };
        let geo = GridGeometry::covering([-1.0, -1.0], [11.0, 9.0], 0.05);
        let cells = (0..geo.len())
            .map(|k| {
                let c = geo.centre(k % geo.width, k / geo.width);
                if rects.iter().any(|r| r.distance(c[0], c[1]) <= 0.025) {
                    Cell::Occupied
                } else {
                    Cell::Free
                }
            })
            .collect();
        let map = OccupancyMap {
            geometry: geo,
            cells,
        };
        (world, LikelihoodField::from_map(&map, 1.0))
    }

    #[test]
    fn a_walking_person_gets_position_and_velocity() {
        let (mut world, field) = room();
        let params = TrackerParams::default();
        let mut tracker = Tracker::new(params);
        let mut laser = SimulatedLaser::new(LaserParams::default(), 5);
        let robot = PlanarPose::new(5.0, 1.0, std::f64::consts::FRAC_PI_2);
        let vis = Visible {
            people: true,
            trolley: false,
        };
        let (mut worst_p, mut worst_v) = (0.0f64, 0.0f64);
        for k in 0..40 {
            let t = 0.1 * f64::from(k);
            let scan = laser.scan(&world, &robot, vis);
            let dets = detect(&field, &scan, &robot, &params);
            assert!(dets.len() <= 1, "{dets:?}");
            tracker.update(t, &dets, &SensorView::EVERYWHERE);
            let person = &world.people[0];
            if let Some(tr) = tracker.tracks().iter().find(|tr| t - tr.born >= 1.0) {
                let ep = (tr.state[0] - person.position[0]).hypot(tr.state[1] - person.position[1]);
                let ev = (tr.state[2] - person.velocity[0]).hypot(tr.state[3] - person.velocity[1]);
                worst_p = worst_p.max(ep);
                worst_v = worst_v.max(ev);
            }
            world.step(0.1, &[]);
        }
        assert!(worst_p > 0.0, "a track older than 1 s exists");
        assert!(worst_p < 0.05, "position error {worst_p}");
        assert!(worst_v < 0.15, "velocity error {worst_v}");
        let obs = tracker.obstacles();
        assert_eq!(obs.len(), 1);
        assert!(
            obs[0].velocity[0].hypot(obs[0].velocity[1]) > 1.0,
            "{obs:?}"
        );
        assert!(
            (obs[0].radius - 0.25 - params.margin).abs() < 0.06,
            "{obs:?}"
        );
    }

    /// A scan of the room without its people, taken at `robot`, and the room's likelihood field.
    fn empty_room_scan(robot: &PlanarPose) -> (Scan, LikelihoodField) {
        let (mut world, field) = room();
        world.people.clear();
        let mut laser = SimulatedLaser::new(LaserParams::default(), 5);
        let scan = laser.scan(
            &world,
            robot,
            Visible {
                people: true,
                trolley: false,
            },
        );
        (scan, field)
    }

    /// A standing person's detection at `centre`.
    fn standing_at(centre: [f64; 2]) -> Detection {
        Detection {
            centre,
            radius: 0.3,
            points: 10,
            fit_radius: 0.25,
            centre_per_radius: [0.0, 0.0],
            body_radius: None,
            person: false,
        }
    }

    #[test]
    fn nothing_unexplained_gives_no_tracks_and_an_invalid_scan_ages_them_out() {
        let params = TrackerParams::default();
        let robot = PlanarPose::new(5.0, 4.0, 0.3);
        let (scan, field) = empty_room_scan(&robot);
        assert!(detect(&field, &scan, &robot, &params).is_empty());
        // a confirmed track coasts through scans with no valid range, then is dropped
        let mut tracker = Tracker::new(params);
        let d = standing_at([3.0, 3.0]);
        for k in 0..3 {
            tracker.update(0.1 * f64::from(k), &[d], &SensorView::EVERYWHERE);
        }
        assert_eq!(tracker.obstacles().len(), 1);
        let blind = Scan {
            ranges: vec![f64::NAN; scan.ranges.len()],
            ..scan
        };
        assert!(detect(&field, &blind, &robot, &params).is_empty());
        tracker.update(0.5, &[], &SensorView::EVERYWHERE);
        assert_eq!(tracker.obstacles().len(), 1, "coasting");
        assert_eq!(tracker.obstacles()[0].velocity, [0.0, 0.0], "static");
        tracker.update(1.5, &[], &SensorView::EVERYWHERE);
        assert!(tracker.tracks().is_empty());
    }

    #[test]
    fn the_view_of_a_scan_is_its_sector_out_to_the_range() {
        let robot = PlanarPose::new(5.0, 4.0, 0.3);
        let (scan, _) = empty_room_scan(&robot);
        let view = SensorView::of_scan(&scan, &robot, 8.0);
        let at = |bearing: f64, d: f64| {
            let a = robot.theta + bearing;
            [robot.x + d * a.cos(), robot.y + d * a.sin()]
        };
        assert!(view.sees(at(0.0, 2.0)), "ahead");
        assert!(
            view.sees(at(2.3, 2.0)),
            "inside the 270 degrees, to the left"
        );
        assert!(
            view.sees(at(-2.3, 2.0)),
            "inside the 270 degrees, to the right"
        );
        assert!(
            !view.sees(at(PI, 2.0)),
            "behind, in the 90 degrees the scanner lacks"
        );
        assert!(!view.sees(at(2.5, 2.0)), "just past the last beam");
        assert!(!view.sees(at(0.0, 8.5)), "beyond the tracker's range");
        assert!(!view.sees([f64::NAN, 4.0]), "a non-finite point");
        assert!(SensorView::EVERYWHERE.sees(at(PI, 100.0)));
    }

    #[test]
    fn a_confirmed_track_out_of_view_is_held_and_one_in_view_is_dropped() {
        let params = TrackerParams::default();
        // the robot at the origin looking along +x; the scanner lacks the sector behind it
        let view = SensorView {
            origin: [0.0, 0.0],
            heading: 0.0,
            angle_min: -0.75 * PI,
            angle_max: 0.75 * PI,
            range: 8.0,
        };
        let behind = [-1.5, 0.0];
        let ahead = [1.5, 0.0];
        let mut tracker = Tracker::new(params);
        for k in 0..3 {
            let t = 0.1 * f64::from(k);
            tracker.update(t, &[standing_at(behind), standing_at(ahead)], &view);
        }
        assert_eq!(tracker.obstacles().len(), 2);
        // both miss their detections for longer than `max_missed`
        let t = 0.2 + params.max_missed + 0.2;
        tracker.update(t, &[], &view);
        let held = tracker.obstacles();
        assert_eq!(
            held.len(),
            1,
            "the track ahead is dropped, the one behind held"
        );
        assert!((held[0].centre[0] - behind[0]).abs() < 0.05);
        assert_eq!(held[0].velocity, [0.0, 0.0], "still standing");
        // ... until `max_hidden`
        tracker.update(0.2 + params.max_hidden + 0.1, &[], &view);
        assert!(tracker.tracks().is_empty());
        // a hidden track whose prediction comes back into view unseen is dropped at once
        let mut tracker = Tracker::new(params);
        for k in 0..3 {
            tracker.update(0.1 * f64::from(k), &[standing_at(behind)], &view);
        }
        let turned = SensorView {
            heading: PI,
            ..view
        };
        tracker.update(0.2 + params.max_missed + 0.2, &[], &turned);
        assert!(tracker.tracks().is_empty());
        // a tentative track is not held
        let mut tracker = Tracker::new(params);
        tracker.update(0.0, &[standing_at(behind)], &view);
        tracker.update(params.max_missed + 0.1, &[], &view);
        assert!(tracker.tracks().is_empty());
    }

    #[test]
    fn a_flat_face_between_corners_is_not_a_circle_but_an_arc_is() {
        let pose = PlanarPose::new(0.0, 0.0, 0.0);
        let params = TrackerParams {
            circle_radius: [0.1, 0.8],
            circle_tolerance: 0.04,
            person_radius: None,
            ..TrackerParams::default()
        };
        // the end of a counter 0.93 m wide, 2 m ahead, and 0.3 m of both its sides
        let mut face: Vec<[f64; 2]> = (0..=30)
            .map(|k| [2.0, -0.465 + 0.031 * f64::from(k)])
            .collect();
        for k in 1..=10 {
            let x = 2.0 + 0.03 * f64::from(k);
            face.insert(0, [x, -0.465]);
            face.push([x, 0.465]);
        }
        let d = disc_of(&face, &pose, &params).unwrap();
        assert!(!d.round, "{d:?}");
        // the front half of a pillar of radius 0.3 m centred 2.3 m ahead
        let arc: Vec<[f64; 2]> = (0..=20)
            .map(|k| {
                let a = PI * (0.5 + f64::from(k) / 20.0);
                [2.3 + 0.3 * a.cos(), 0.3 * a.sin()]
            })
            .collect();
        let d = disc_of(&arc, &pose, &params).unwrap();
        assert!(d.round, "{d:?}");
        assert!((d.centre[0] - 2.3).abs() < 1e-6 && (d.radius - 0.3).abs() < 1e-6);
    }

    /// The scan points of a disc (`centre`, `radius`) seen from the origin: beams every
    /// 0.25 deg with 1 cm range noise, in beam order.
    fn scanned_disc(centre: [f64; 2], radius: f64, seed: u64) -> Vec<[f64; 2]> {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let disc = crate::sim::world::Disc { centre, radius };
        let step = 0.25f64.to_radians();
        (-720..=720)
            .filter_map(|k| {
                let a = step * f64::from(k);
                let r = crate::sim::laser::cast([0.0, 0.0], a, &[], &[disc], &[]);
                r.is_finite().then(|| {
                    let r = r + 0.01 * crate::noise::standard_normal(&mut rng);
                    [r * a.cos(), r * a.sin()]
                })
            })
            .collect()
    }

    #[test]
    fn the_fixed_radius_fit_finds_the_centre_of_a_half_arc() {
        let pose = PlanarPose::new(0.0, 0.0, 0.0);
        let (mut worst, mut worst_centroid) = (0.0f64, f64::INFINITY);
        for (k, centre) in [[1.0, 0.3], [3.0, -1.0], [6.0, 2.0]]
            .into_iter()
            .enumerate()
        {
            let pts = scanned_disc(centre, 0.25, k as u64);
            assert!(pts.len() >= 8, "{}", pts.len());
            let c = fit_circle_radius(&pts, 0.25, [0.0, 0.0]).unwrap();
            worst = worst.max((c[0] - centre[0]).hypot(c[1] - centre[1]));
            // the points' centroid lies in front of the centre (about 2 r / pi for a half arc)
            let n = pts.len() as f64;
            let m = pts
                .iter()
                .fold([0.0, 0.0], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
            worst_centroid = worst_centroid.min((m[0] - centre[0]).hypot(m[1] - centre[1]));
            // the cluster's disc is that fit, and its free fit measures the radius
            let d = disc_of(&pts, &pose, &TrackerParams::default()).unwrap();
            assert!(d.round && d.fit_radius == 0.25, "{d:?}");
            let b = d.body_radius.unwrap();
            assert!((b - 0.25).abs() < 0.02, "{b}");
        }
        assert!(worst < 0.01, "centre error {worst}");
        assert!(worst_centroid > 0.12, "centroid offset {worst_centroid}");
        // a sliver (a person mostly hidden): the centre is still behind the points, within 3 cm
        let pts: Vec<[f64; 2]> = scanned_disc([2.0, 0.0], 0.25, 7)
            .into_iter()
            .filter(|p| p[1] > 0.12)
            .collect();
        assert!(pts.len() >= 4 && pts.len() < 20, "{}", pts.len());
        let c = fit_circle_radius(&pts, 0.25, [0.0, 0.0]).unwrap();
        assert!((c[0] - 2.0).hypot(c[1]) < 0.03, "{c:?}");
        // a wrong radius moves the centre along the line of sight by about the difference,
        // which the detection's sensitivity predicts
        let pts = scanned_disc([3.0, 0.0], 0.3, 8);
        let d = disc_of(&pts, &pose, &TrackerParams::default()).unwrap();
        let c = Detection::from(d).centre_for(0.3);
        assert!((d.centre[0] - 3.0).abs() > 0.03, "{d:?}");
        assert!((c[0] - 3.0).hypot(c[1]) < 0.01, "{c:?}");
        // a flat face as wide as a person (the trolley seen end on) is no person
        let face: Vec<[f64; 2]> = (0..=20)
            .map(|k| [2.0, -0.275 + 0.0275 * f64::from(k)])
            .collect();
        assert!(
            !disc_of(&face, &pose, &TrackerParams::default())
                .unwrap()
                .person
        );
        // no points, no radius, or points at the sensor: no fit
        assert!(fit_circle_radius(&[], 0.25, [0.0, 0.0]).is_none());
        assert!(fit_circle_radius(&pts, 0.0, [0.0, 0.0]).is_none());
        assert!(fit_circle_radius(&pts, f64::NAN, [0.0, 0.0]).is_none());
        assert!(fit_circle_radius(&[[0.0, 0.0]], 0.25, [0.0, 0.0]).is_none());
    }

    #[test]
    fn a_track_learns_a_body_radius_other_than_the_prior() {
        // a person of radius 0.3 m walking across at 1 m/s, 3 m ahead; the prior is 0.25 m
        let params = TrackerParams::default();
        let pose = PlanarPose::new(0.0, 0.0, 0.0);
        let mut tracker = Tracker::new(params);
        let mut worst = 0.0f64;
        for k in 0..30u32 {
            let t = 0.1 * f64::from(k);
            let centre = [3.0, -1.5 + t];
            let pts = scanned_disc(centre, 0.3, u64::from(k));
            let d = disc_of(&pts, &pose, &params).unwrap();
            let det = Detection::from(d);
            tracker.update(t, &[det], &SensorView::EVERYWHERE);
            let tr = &tracker.tracks()[0];
            if t >= 1.0 {
                worst = worst.max((tr.state[0] - centre[0]).hypot(tr.state[1] - centre[1]));
            }
        }
        assert_eq!(tracker.tracks().len(), 1);
        let tr = &tracker.tracks()[0];
        assert!((tr.body_radius - 0.3).abs() < 0.01, "{}", tr.body_radius);
        assert!(worst < 0.02, "position error {worst}");
        assert!((tr.state[3] - 1.0).abs() < 0.1, "{:?}", tr.state);
    }

    #[test]
    fn a_person_turning_back_keeps_its_track() {
        // 1.3 m/s along x, turning back at t = 1 s: the prediction overshoots by more than the
        // chi-square gate; the manoeuvre gate keeps the track, which follows within 0.5 s
        let params = TrackerParams::default();
        let det = |c: [f64; 2]| Detection {
            centre: c,
            radius: 0.27,
            points: 20,
            fit_radius: 0.25,
            centre_per_radius: [0.0, 0.0],
            body_radius: None,
            person: false,
        };
        let path = |t: f64| [if t <= 1.0 { 1.3 * t } else { 1.3 * (2.0 - t) }, 0.0];
        for (gate, keeps) in [(params.manoeuvre_gate, true), (0.0, false)] {
            let mut tracker = Tracker::new(TrackerParams {
                manoeuvre_gate: gate,
                ..params
            });
            let mut last_error = 0.0;
            for k in 0..=20u32 {
                let t = 0.1 * f64::from(k);
                tracker.update(t, &[det(path(t))], &SensorView::EVERYWHERE);
                let first = tracker.tracks().iter().find(|tr| tr.id == 0);
                if t >= 1.5 {
                    assert_eq!(first.is_some_and(|tr| t - tr.seen < 1e-9), keeps, "{t}");
                }
                if let Some(tr) = first {
                    last_error = (tr.state[0] - path(t)[0]).abs() + (tr.state[2] + 1.3).abs();
                }
            }
            if keeps {
                assert_eq!(tracker.tracks().len(), 1);
                assert!(last_error < 0.15, "{last_error}");
            }
        }
    }
}
