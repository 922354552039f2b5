//! Scan-to-map matching: Gauss-Newton on the likelihood field (the distance of every scan end
//! point to the nearest occupied cell), robustly weighted (Huber) so that people and unmapped
//! clutter do not pull, with a weak prior on the odometry guess for degenerate scenes.

use nalgebra::{Matrix3, Vector3};

use super::grid::LikelihoodField;
use crate::perception::PlanarPose;
use crate::perception::model::wrap_angle;

/// Settings of the matcher.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchParams {
    /// End points farther than this from the map are ignored (m).
    pub max_distance: f64,
    /// Huber threshold (m).
    pub huber: f64,
    /// Gauss-Newton iterations at most.
    pub iterations: usize,
    /// Fewest matched points for a result.
    pub min_points: usize,
    /// Information of the prior on the guess, `(x, y, heading)`, in units of one point.
    pub prior: [f64; 3],
}

impl Default for MatchParams {
    fn default() -> Self {
        Self {
            max_distance: 0.3,
            huber: 0.03,
            iterations: 15,
            min_points: 30,
            prior: [0.5, 0.5, 5.0],
        }
    }
}

/// A match.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    /// The pose.
    pub pose: PlanarPose,
    /// Points used in the last iteration.
    pub matched: usize,
    /// RMS distance of those points to the map (m).
    pub rms: f64,
}

/// One Gauss-Newton update from the normal equations `h`, `b` of `n` matched points (squared
/// distances summing to `sq`): adds the prior pulling towards `guess`, solves and steps.
/// Returns the match and whether the step fell below the tolerance; `None` when fewer than
/// [`MatchParams::min_points`] points matched or the system is singular.
fn prior_step(
    pose: &PlanarPose,
    guess: &PlanarPose,
    mut h: Matrix3<f64>,
    mut b: Vector3<f64>,
    n: usize,
    sq: f64,
    params: &MatchParams,
) -> Option<(Match, bool)> {
    if n < params.min_points {
        return None;
    }
    let e = Vector3::new(
        pose.x - guess.x,
        pose.y - guess.y,
        wrap_angle(pose.theta - guess.theta),
    );
    for k in 0..3 {
        h[(k, k)] += params.prior[k] + 1e-9;
        b[k] += params.prior[k] * e[k];
    }
    let step = h.lu().solve(&(-b))?;
    let m = Match {
        pose: PlanarPose::new(
            pose.x + step[0],
            pose.y + step[1],
            wrap_angle(pose.theta + step[2]),
        ),
        matched: n,
        rms: (sq / n as f64).sqrt(),
    };
    Some((m, step[0].hypot(step[1]) < 1e-5 && step[2].abs() < 1e-5))
}

/// Aligns `points` (scan end points in the robot frame) with `field`, starting from `guess`.
/// `None` when fewer than [`MatchParams::min_points`] points lie near the map.
#[must_use]
pub fn match_scan(
    field: &LikelihoodField,
    points: &[[f64; 2]],
    guess: &PlanarPose,
    params: &MatchParams,
) -> Option<Match> {
    let mut pose = *guess;
    let mut last = None;
    for _ in 0..params.iterations {
        let (s, c) = pose.theta.sin_cos();
        let mut h = Matrix3::<f64>::zeros();
        let mut b = Vector3::<f64>::zeros();
        let (mut n, mut sq) = (0usize, 0.0);
        for p in points {
            let x = pose.x + c * p[0] - s * p[1];
            let y = pose.y + s * p[0] + c * p[1];
            let (d, g) = field.distance_gradient(x, y);
            if d > params.max_distance {
                continue;
            }
            let w = if d <= params.huber {
                1.0
            } else {
                params.huber / d
            };
            let j = Vector3::new(
                g[0],
                g[1],
                g[0] * (-s * p[0] - c * p[1]) + g[1] * (c * p[0] - s * p[1]),
            );
            h += w * j * j.transpose();
            b += w * j * d;
            n += 1;
            sq += d * d;
        }
        let (m, converged) = prior_step(&pose, guess, h, b, n, sq, params)?;
        pose = m.pose;
        last = Some(m);
        if converged {
            break;
        }
    }
    last
}

/// Refines `start` by point-to-point Gauss-Newton: every point of `points` (robot frame) is
/// pulled to what `nearest` returns for it (a surface point within reach, or none), Huber
/// weighted, with the prior on `guess`. `None` when fewer than [`MatchParams::min_points`]
/// points have a partner.
#[must_use]
pub fn refine(
    nearest: impl Fn([f64; 2]) -> Option<[f64; 2]>,
    points: &[[f64; 2]],
    start: &PlanarPose,
    guess: &PlanarPose,
    params: &MatchParams,
) -> Option<Match> {
    refine_lines(
        |q| nearest(q).map(|m| (m, None)),
        points,
        start,
        guess,
        params,
    )
}

/// Refines `start` by point-to-line Gauss-Newton: every point of `points` (robot frame) is
/// pulled onto the surface `nearest` returns for it: a surface point and, where known, the
/// surface's unit normal (the residual is then the distance along the normal, so points slide
/// freely along walls; without a normal, point to point). Huber weighted, with the prior on
/// `guess`. `None` when fewer than [`MatchParams::min_points`] points have a partner.
#[must_use]
pub fn refine_lines(
    nearest: impl Fn([f64; 2]) -> Option<([f64; 2], Option<[f64; 2]>)>,
    points: &[[f64; 2]],
    start: &PlanarPose,
    guess: &PlanarPose,
    params: &MatchParams,
) -> Option<Match> {
    let mut pose = *start;
    let mut last = None;
    for _ in 0..params.iterations {
        let (s, c) = pose.theta.sin_cos();
        let mut h = Matrix3::<f64>::zeros();
        let mut b = Vector3::<f64>::zeros();
        let (mut n, mut sq) = (0usize, 0.0);
        for p in points {
            let q = [pose.x + c * p[0] - s * p[1], pose.y + s * p[0] + c * p[1]];
            let Some((m, normal)) = nearest(q) else {
                continue;
            };
            let r = [q[0] - m[0], q[1] - m[1]];
            let jt = [-s * p[0] - c * p[1], c * p[0] - s * p[1]];
            let jx = Vector3::new(1.0, 0.0, jt[0]);
            let jy = Vector3::new(0.0, 1.0, jt[1]);
            let d = match normal {
                Some(nv) => {
                    let e = nv[0] * r[0] + nv[1] * r[1];
                    let w = if e.abs() <= params.huber {
                        1.0
                    } else {
                        params.huber / e.abs()
                    };
                    let j = jx * nv[0] + jy * nv[1];
                    h += w * j * j.transpose();
                    b += w * j * e;
                    e.abs()
                }
                None => {
                    let d = r[0].hypot(r[1]);
                    let w = if d <= params.huber {
                        1.0
                    } else {
                        params.huber / d
                    };
                    h += w * (jx * jx.transpose() + jy * jy.transpose());
                    b += w * (jx * r[0] + jy * r[1]);
                    d
                }
            };
            n += 1;
            sq += d * d;
        }
        let (m, converged) = prior_step(&pose, guess, h, b, n, sq, params)?;
        pose = m.pose;
        last = Some(m);
        if converged {
            break;
        }
    }
    last
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::grid::GridGeometry;

    #[test]
    fn recovers_an_offset_in_a_room() {
        // a 6 m x 4 m room with a pillar; points seen from (2, 1.5, 0.2)
        let geo = GridGeometry::covering([-1.0, -1.0], [7.0, 5.0], 0.05);
        let wall = |x: f64, y: f64| {
            x.abs() < 0.05
                || (x - 6.0).abs() < 0.05
                || y.abs() < 0.05
                || (y - 4.0).abs() < 0.05
                || (x - 4.0).hypot(y - 3.0) < 0.3
        };
        let f = LikelihoodField::new(geo, 1.0, |k| {
            let c = geo.centre(k % geo.width, k / geo.width);
            wall(c[0], c[1]) && c[0] > -0.1 && c[0] < 6.1 && c[1] > -0.1 && c[1] < 4.1
        });
        let truth = PlanarPose::new(2.0, 1.5, 0.2);
        let mut pts = Vec::new();
        for k in 0..360 {
            let a = f64::from(k).to_radians();
            let mut r = 0.0;
            while r < 8.0 {
                let (x, y) = truth.transform_point(r * a.cos(), r * a.sin());
                if wall(x, y) {
                    break;
                }
                r += 0.005;
            }
            pts.push([r * a.cos(), r * a.sin()]);
        }
        let guess = truth.compose(&PlanarPose::new(0.12, -0.08, 0.05));
        let m = match_scan(&f, &pts, &guess, &MatchParams::default()).unwrap();
        assert!(m.pose.distance(&truth) < 0.01, "{:?}", m.pose);
        assert!((m.pose.theta - truth.theta).abs() < 0.005, "{:?}", m.pose);
        // nothing near the map: no match
        let far: Vec<[f64; 2]> = pts.iter().map(|p| [p[0] + 20.0, p[1]]).collect();
        assert!(match_scan(&f, &far, &guess, &MatchParams::default()).is_none());
    }

    /// Range from `o` along `a` to the walls of the 6 m x 4 m room `[0, 6] x [0, 4]` or its
    /// pillar (radius 0.3 m at (4, 3)), from inside.
    fn room_range(o: [f64; 2], a: f64) -> f64 {
        let d = [a.cos(), a.sin()];
        let mut t = f64::INFINITY;
        for (k, lo, hi) in [(0, 0.0, 6.0), (1, 0.0, 4.0)] {
            if d[k].abs() > 1e-12 {
                for w in [lo, hi] {
                    let s = (w - o[k]) / d[k];
                    if s > 0.0 {
                        t = t.min(s);
                    }
                }
            }
        }
        let f = [o[0] - 4.0, o[1] - 3.0];
        let b = f[0] * d[0] + f[1] * d[1];
        let disc = b * b - (f[0] * f[0] + f[1] * f[1] - 0.09);
        if disc >= 0.0 && -b - disc.sqrt() > 0.0 {
            t = t.min(-b - disc.sqrt());
        }
        t
    }

    #[test]
    fn point_to_line_refinement_recovers_an_offset() {
        use crate::mapping::grid::{LogOddsParams, OccupancyGrid};
        use crate::scan::Scan;
        let inc = 0.25f64.to_radians();
        let scan_at = |p: &PlanarPose| Scan {
            angle_min: -0.75 * std::f64::consts::PI,
            angle_increment: inc,
            range_max: 20.0,
            ranges: (0..1081)
                .map(|i| {
                    room_range(
                        [p.x, p.y],
                        p.theta - 0.75 * std::f64::consts::PI + inc * f64::from(i),
                    )
                })
                .collect(),
        };
        let geo = GridGeometry::covering([-1.0, -1.0], [7.0, 5.0], 0.05);
        let mut grid = OccupancyGrid::new(geo, LogOddsParams::default());
        for p in [
            PlanarPose::new(1.0, 1.0, 0.0),
            PlanarPose::new(3.0, 2.0, 1.5),
            PlanarPose::new(5.0, 1.0, 3.0),
            PlanarPose::new(2.0, 3.0, -1.0),
        ] {
            grid.integrate(&p, &scan_at(&p), 1);
        }
        let truth = PlanarPose::new(2.0, 1.5, 0.2);
        let pts = scan_at(&truth).points(&PlanarPose::new(0.0, 0.0, 0.0), 3);
        let guess = truth.compose(&PlanarPose::new(0.03, -0.02, 0.01));
        let m = refine_lines(
            |q| grid.nearest_surface_line(q, 2, |k| grid.counts_occupied(k, 0.55, 1)),
            &pts,
            &guess,
            &guess,
            &MatchParams::default(),
        )
        .unwrap();
        assert!(m.pose.distance(&truth) < 0.003, "{:?}", m.pose);
        assert!(m.pose.heading_error(&truth).abs() < 0.001, "{:?}", m.pose);
        // nothing near the map: no match
        let far: Vec<[f64; 2]> = pts.iter().map(|p| [p[0] + 20.0, p[1]]).collect();
        assert!(
            refine_lines(
                |q| grid.nearest_surface_line(q, 2, |k| grid.counts_occupied(k, 0.55, 1)),
                &far,
                &guess,
                &guess,
                &MatchParams::default(),
            )
            .is_none()
        );
    }
}
