//! Obstacles and people from the laser: the scan points the map does not explain (farther than
//! [`TrackerParams::unexplained`] from an occupied cell) are clustered (consecutive beams with a
//! gap below [`TrackerParams::cluster_gap`]), each cluster becomes a disc (a least-squares
//! circle for a round, person-sized arc; otherwise the points' centroid and their extent), and
//! the discs are tracked with constant-velocity Kalman filters. Data association: Mahalanobis
//! gating (chi-square, 2 degrees of freedom), then nearest neighbour, cheapest pair first.
//! Confirmed tracks become the planner's [`ObstacleDisc`]s (radius plus the safety margin,
//! velocity zero below a threshold, so that standing things count as static).

use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};

use crate::control::planner::ObstacleDisc;
use crate::mapping::grid::LikelihoodField;
use crate::perception::PlanarPose;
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
    /// Margin added to every disc's radius (m).
    pub margin: f64,
    /// Measurement noise of a disc centre (m).
    pub sigma_measurement: f64,
    /// White acceleration noise of the motion model (m/s^2).
    pub sigma_accel: f64,
    /// Gate on the squared Mahalanobis distance (chi-square, 2 dof; 9.21 is 99 %).
    pub gate: f64,
    /// Updates before a track is confirmed.
    pub confirm: u32,
    /// A track without a measurement for this long is dropped (s).
    pub max_missed: f64,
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
            margin: 0.05,
            sigma_measurement: 0.03,
            sigma_accel: 1.5,
            gate: 9.21,
            confirm: 3,
            max_missed: 0.6,
            static_speed: 0.15,
        }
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
        .map(|d| Detection {
            centre: d.centre,
            radius: d.radius,
            points: d.points,
        })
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
}

/// The disc of the cluster `pts` seen from `pose`: the least-squares circle when it is round
/// (radius within [`TrackerParams::circle_radius`], every point within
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
    })
}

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

    /// Advances to time `t` and updates with `detections` (an empty slice, e.g. from a scan
    /// without valid beams, only predicts and ages the tracks).
    pub fn update(&mut self, t: f64, detections: &[Detection]) {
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
                let y = Vector2::new(d.centre[0] - tr.state[0], d.centre[1] - tr.state[1]);
                let m = (y.transpose() * si * y)[0];
                if m <= p.gate {
                    pairs.push((m, ti, di));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut track_used = vec![false; self.tracks.len()];
        let mut det_used = vec![false; detections.len()];
        for (_, ti, di) in pairs {
            if track_used[ti] || det_used[di] {
                continue;
            }
            track_used[ti] = true;
            det_used[di] = true;
            let d = &detections[di];
            let tr = &mut self.tracks[ti];
            let pm = tr.covariance;
            let s = pm.fixed_view::<2, 2>(0, 0) + r;
            let Some(si) = s.try_inverse() else { continue };
            let k = pm.fixed_view::<4, 2>(0, 0) * si;
            let y = Vector2::new(d.centre[0] - tr.state[0], d.centre[1] - tr.state[1]);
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
        self.tracks.retain(|tr| t - tr.seen <= p.max_missed);
        for (di, d) in detections.iter().enumerate() {
            if det_used[di] {
                continue;
            }
            let mut cov = Matrix4::zeros();
            cov[(0, 0)] = p.sigma_measurement.powi(2);
            cov[(1, 1)] = p.sigma_measurement.powi(2);
            cov[(2, 2)] = 1.0;
            cov[(3, 3)] = 1.0;
            self.tracks.push(Track {
                id: self.next_id,
                state: [d.centre[0], d.centre[1], 0.0, 0.0],
                covariance: cov,
                radius: d.radius,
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
            tracker.update(t, &dets);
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

    #[test]
    fn nothing_unexplained_gives_no_tracks_and_an_invalid_scan_ages_them_out() {
        let (mut world, field) = room();
        world.people.clear();
        let params = TrackerParams::default();
        let mut laser = SimulatedLaser::new(LaserParams::default(), 5);
        let robot = PlanarPose::new(5.0, 4.0, 0.3);
        let scan = laser.scan(
            &world,
            &robot,
            Visible {
                people: true,
                trolley: false,
            },
        );
        assert!(detect(&field, &scan, &robot, &params).is_empty());
        // a confirmed track coasts through scans with no valid range, then is dropped
        let mut tracker = Tracker::new(params);
        let d = Detection {
            centre: [3.0, 3.0],
            radius: 0.3,
            points: 10,
        };
        for k in 0..3 {
            tracker.update(0.1 * f64::from(k), &[d]);
        }
        assert_eq!(tracker.obstacles().len(), 1);
        let blind = Scan {
            ranges: vec![f64::NAN; scan.ranges.len()],
            ..scan
        };
        assert!(detect(&field, &blind, &robot, &params).is_empty());
        tracker.update(0.5, &[]);
        assert_eq!(tracker.obstacles().len(), 1, "coasting");
        assert_eq!(tracker.obstacles()[0].velocity, [0.0, 0.0], "static");
        tracker.update(1.5, &[]);
        assert!(tracker.tracks().is_empty());
    }

    #[test]
    fn a_flat_face_between_corners_is_not_a_circle_but_an_arc_is() {
        let pose = PlanarPose::new(0.0, 0.0, 0.0);
        let params = TrackerParams {
            circle_radius: [0.1, 0.8],
            circle_tolerance: 0.04,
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
                let a = std::f64::consts::PI * (0.5 + f64::from(k) / 20.0);
                [2.3 + 0.3 * a.cos(), 0.3 * a.sin()]
            })
            .collect();
        let d = disc_of(&arc, &pose, &params).unwrap();
        assert!(d.round, "{d:?}");
        assert!((d.centre[0] - 2.3).abs() < 1e-6 && (d.radius - 0.3).abs() < 1e-6);
    }
}
