//! The simulated 2D laser scanner (ray casting against the walls, rectangles, discs, people and
//! the trolley of the [`World`]) and the noisy wheel odometry.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::world::{Disc, PERSON_RADIUS, Rect, World};
use crate::noise::{standard_normal, uniform};
use crate::perception::PlanarPose;
use crate::perception::model::wrap_angle;
use crate::scan::Scan;

/// Half extents of the trolley's frame as the laser sees it (m).
pub const TROLLEY_HALF: [f64; 2] = [0.45, 0.3];

/// The scanner's parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LaserParams {
    /// Field of view (rad), centred on the robot's heading.
    pub fov: f64,
    /// Angle between beams (rad).
    pub resolution: f64,
    /// Standard deviation of the range noise (m).
    pub sigma: f64,
    /// Largest range (m).
    pub range_max: f64,
    /// Probability that a beam returns nothing.
    pub dropout: f64,
}

impl Default for LaserParams {
    fn default() -> Self {
        Self {
            fov: 270f64.to_radians(),
            resolution: 0.25f64.to_radians(),
            sigma: 0.01,
            range_max: 20.0,
            dropout: 0.0,
        }
    }
}

impl LaserParams {
    /// Number of beams.
    #[must_use]
    pub fn beams(&self) -> usize {
        (self.fov / self.resolution).round() as usize + 1
    }
}

/// What the laser sees besides the static walls, rectangles and discs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Visible {
    /// People.
    pub people: bool,
    /// The trolley (when it stands on its own).
    pub trolley: bool,
}

/// A seeded laser scanner.
#[derive(Clone, Debug)]
pub struct SimulatedLaser {
    /// Parameters.
    pub params: LaserParams,
    rng: ChaCha8Rng,
}

/// The first hit of the ray `o + t d` (`d` unit) with a disc, `t > 0`.
fn ray_disc(o: [f64; 2], d: [f64; 2], c: [f64; 2], r: f64) -> Option<f64> {
    let (fx, fy) = (o[0] - c[0], o[1] - c[1]);
    let b = fx * d[0] + fy * d[1];
    let cc = fx * fx + fy * fy - r * r;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let t0 = -b - s;
    let t1 = -b + s;
    if t0 > 1e-9 {
        Some(t0)
    } else if t1 > 1e-9 && cc > 0.0 {
        Some(t1)
    } else {
        None
    }
}

/// The first hit of the ray with a rectangle from outside (slab method), `t > 0`.
fn ray_rect(o: [f64; 2], d: [f64; 2], rect: &Rect) -> Option<f64> {
    let (c, s) = (rect.yaw.cos(), rect.yaw.sin());
    let (dx, dy) = (o[0] - rect.centre[0], o[1] - rect.centre[1]);
    let lo = [c * dx + s * dy, -s * dx + c * dy];
    let ld = [c * d[0] + s * d[1], -s * d[0] + c * d[1]];
    let mut t_in = f64::NEG_INFINITY;
    let mut t_out = f64::INFINITY;
    for k in 0..2 {
        let h = rect.half[k];
        if ld[k].abs() < 1e-12 {
            if lo[k].abs() > h {
                return None;
            }
        } else {
            let a = (-h - lo[k]) / ld[k];
            let b = (h - lo[k]) / ld[k];
            t_in = t_in.max(a.min(b));
            t_out = t_out.min(a.max(b));
        }
    }
    (t_in <= t_out && t_in > 1e-9).then_some(t_in)
}

/// The range along `dir` from `o` to the nearest of `rects`, `discs` (and `people` discs),
/// `INFINITY` for none.
#[must_use]
pub fn cast(o: [f64; 2], dir: f64, rects: &[Rect], discs: &[Disc], people: &[[f64; 2]]) -> f64 {
    let d = [dir.cos(), dir.sin()];
    let mut best = f64::INFINITY;
    for r in rects {
        if let Some(t) = ray_rect(o, d, r) {
            best = best.min(t);
        }
    }
    for c in discs {
        if let Some(t) = ray_disc(o, d, c.centre, c.radius) {
            best = best.min(t);
        }
    }
    for p in people {
        if let Some(t) = ray_disc(o, d, *p, PERSON_RADIUS) {
            best = best.min(t);
        }
    }
    best
}

impl SimulatedLaser {
    /// A scanner with its own random stream.
    #[must_use]
    pub fn new(params: LaserParams, seed: u64) -> Self {
        Self {
            params,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The geometry the scanner sees in `world` (what `visible` asks for).
    fn geometry(world: &World, visible: Visible) -> (Vec<Rect>, Vec<[f64; 2]>) {
        let mut rects = world.rects.clone();
        if visible.trolley {
            let t = world.trolley;
            rects.push(Rect {
                centre: [t.x, t.y],
                half: TROLLEY_HALF,
                yaw: t.theta,
            });
        }
        let people = if visible.people {
            world.people.iter().map(|p| p.position).collect()
        } else {
            Vec::new()
        };
        (rects, people)
    }

    /// A scan from the robot pose `pose` in `world`, with noise (and drop-outs).
    pub fn scan(&mut self, world: &World, pose: &PlanarPose, visible: Visible) -> Scan {
        let mut s = Self::ideal(&self.params, world, pose, visible);
        let p = self.params;
        for r in &mut s.ranges {
            let drop = p.dropout > 0.0 && rand::Rng::random::<f64>(&mut self.rng) < p.dropout;
            let noisy = *r + p.sigma * standard_normal(&mut self.rng);
            *r = if drop || !r.is_finite() || noisy >= p.range_max || noisy <= 0.0 {
                f64::NAN
            } else {
                noisy
            };
        }
        s
    }

    /// The noiseless scan (`INFINITY`-free: no return is `NaN`).
    #[must_use]
    pub fn ideal(params: &LaserParams, world: &World, pose: &PlanarPose, visible: Visible) -> Scan {
        let (rects, people) = Self::geometry(world, visible);
        let o = [pose.x, pose.y];
        // only what can be within range
        let reach = params.range_max;
        let rects: Vec<Rect> = rects
            .into_iter()
            .filter(|r| r.distance(o[0], o[1]) < reach)
            .collect();
        let discs: Vec<Disc> = world
            .discs
            .iter()
            .copied()
            .filter(|d| (d.centre[0] - o[0]).hypot(d.centre[1] - o[1]) - d.radius < reach)
            .collect();
        let n = params.beams();
        let angle_min = -0.5 * params.fov;
        let ranges = (0..n)
            .map(|i| {
                let a = angle_min + params.resolution * i as f64;
                let r = cast(o, pose.theta + a, &rects, &discs, &people);
                if r < params.range_max { r } else { f64::NAN }
            })
            .collect();
        Scan {
            angle_min,
            angle_increment: params.resolution,
            range_max: params.range_max,
            ranges,
        }
    }
}

/// The wheel odometry's errors.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OdometryParams {
    /// Size of the distance scale error, fixed per run with a random sign (relative).
    pub scale_error: f64,
    /// Size of the heading error per metre driven (wheel radius mismatch), fixed per run with a
    /// random sign (rad/m).
    pub yaw_per_metre: f64,
    /// Random distance noise per step, relative to the distance driven.
    pub sigma_distance: f64,
    /// Random heading noise per step, relative to the distance and rotation (rad per m or rad).
    pub sigma_yaw: f64,
}

impl Default for OdometryParams {
    fn default() -> Self {
        Self {
            scale_error: 0.015,
            yaw_per_metre: 0.006,
            sigma_distance: 0.01,
            sigma_yaw: 0.005,
        }
    }
}

/// Integrated wheel odometry: the true motion increments with a scale error, a heading bias per
/// metre and random noise. Its pose drifts without bound.
#[derive(Clone, Debug)]
pub struct WheelOdometry {
    /// Parameters.
    pub params: OdometryParams,
    /// The odometry pose (starts at the true start pose).
    pub pose: PlanarPose,
    last_truth: PlanarPose,
    scale: f64,
    yaw_bias: f64,
    rng: ChaCha8Rng,
}

impl WheelOdometry {
    /// Odometry starting at `start`, with its own random stream.
    #[must_use]
    pub fn new(params: OdometryParams, start: PlanarPose, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let sign = |rng: &mut ChaCha8Rng| {
            if uniform(rng, -1.0, 1.0) < 0.0 {
                -1.0
            } else {
                1.0
            }
        };
        let scale = 1.0 + sign(&mut rng) * params.scale_error;
        let yaw_bias = sign(&mut rng) * params.yaw_per_metre;
        Self {
            params,
            pose: start,
            last_truth: start,
            scale,
            yaw_bias,
            rng,
        }
    }

    /// Integrates the motion from the previous true pose to `truth`; returns the odometry pose.
    pub fn update(&mut self, truth: &PlanarPose) -> PlanarPose {
        let d = self.last_truth.inverse().compose(truth);
        self.last_truth = *truth;
        let p = self.params;
        let dist = d.x.hypot(d.y);
        let n = |rng: &mut ChaCha8Rng| standard_normal(rng);
        let k = self.scale * (1.0 + p.sigma_distance * n(&mut self.rng));
        let dth = d.theta
            + self.yaw_bias * dist
            + p.sigma_yaw * (dist + d.theta.abs()) * n(&mut self.rng);
        let step = PlanarPose::new(k * d.x, k * d.y, wrap_angle(dth));
        self.pose = self.pose.compose(&step);
        self.pose
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::Person;

    fn boxed_world() -> World {
        World {
            discs: vec![Disc {
                centre: [2.0, 2.0],
                radius: 0.5,
            }],
            rects: vec![Rect {
                centre: [5.0, 0.0],
                half: [0.1, 5.0],
                yaw: 0.0,
            }],
            people: vec![Person::new(vec![[0.0, -2.0], [0.0, -3.0]], 1.0, 0.0, false)],
            trolley: PlanarPose::new(-3.0, 0.0, 0.0),
            return_spot: PlanarPose::new(0.0, 0.0, 0.0),
            time: 0.0,
        }
    }

    #[test]
    fn rays_hit_walls_discs_people_and_the_trolley() {
        let w = boxed_world();
        let p = LaserParams::default();
        assert_eq!(p.beams(), 1081);
        let all = Visible {
            people: true,
            trolley: true,
        };
        let s = SimulatedLaser::ideal(&p, &w, &PlanarPose::new(0.0, 0.0, 0.0), all);
        let at = |deg: f64| {
            s.ranges[((deg.to_radians() - s.angle_min) / s.angle_increment).round() as usize]
        };
        assert!((at(0.0) - 4.9).abs() < 1e-9, "wall {}", at(0.0));
        assert!(
            (at(45.0) - (8f64.sqrt() - 0.5)).abs() < 1e-9,
            "disc {}",
            at(45.0)
        );
        assert!((at(-90.0) - 1.75).abs() < 1e-9, "person {}", at(-90.0));
        assert!((at(135.0)).is_nan(), "nothing at 135 deg");
        let none = Visible {
            people: false,
            trolley: false,
        };
        let s = SimulatedLaser::ideal(
            &p,
            &w,
            &PlanarPose::new(0.0, 0.0, std::f64::consts::PI),
            none,
        );
        assert!(
            s.ranges[s.ranges.len() / 2].is_nan(),
            "the trolley is hidden"
        );
        let s = SimulatedLaser::ideal(
            &p,
            &w,
            &PlanarPose::new(0.0, 0.0, std::f64::consts::PI),
            all,
        );
        assert!((s.ranges[s.ranges.len() / 2] - 2.55).abs() < 1e-9);
    }

    #[test]
    fn noise_has_the_configured_spread() {
        let w = boxed_world();
        let mut l = SimulatedLaser::new(LaserParams::default(), 3);
        let ideal = SimulatedLaser::ideal(
            &l.params,
            &w,
            &PlanarPose::new(0.0, 0.0, 0.0),
            Visible {
                people: true,
                trolley: true,
            },
        );
        let mut sq = 0.0;
        let mut n = 0;
        for _ in 0..5 {
            let s = l.scan(
                &w,
                &PlanarPose::new(0.0, 0.0, 0.0),
                Visible {
                    people: true,
                    trolley: true,
                },
            );
            for (a, b) in s.ranges.iter().zip(&ideal.ranges) {
                if a.is_finite() && b.is_finite() {
                    sq += (a - b).powi(2);
                    n += 1;
                }
            }
        }
        let sd = (sq / f64::from(n)).sqrt();
        assert!((sd - 0.01).abs() < 0.001, "{sd}");
    }

    #[test]
    fn odometry_drifts_systematically() {
        let mut o =
            WheelOdometry::new(OdometryParams::default(), PlanarPose::new(0.0, 0.0, 0.0), 1);
        let mut truth = PlanarPose::new(0.0, 0.0, 0.0);
        for _ in 0..500 {
            truth = truth.compose(&PlanarPose::new(0.1, 0.0, 0.0));
            o.update(&truth);
        }
        // 50 m: 1.5 % scale and 0.3 rad of heading bias
        let err = (o.pose.x - truth.x).hypot(o.pose.y - truth.y);
        assert!(err > 2.0, "drift {err}");
        assert!((o.pose.theta.abs() - 0.3).abs() < 0.05, "{}", o.pose.theta);
    }
}
