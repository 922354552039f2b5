//! A simulated solid-state LiDAR (Livox Mid-70-like) ray casting against the trolley's back frame
//! (mesh panel, rear posts, handle bar), the floor, walls, people and luggage.
//!
//! Ray directions are drawn uniformly over the circular field of view each frame (a stand-in for
//! the Mid-70's non-repetitive rosette); range noise is Gaussian along the ray.

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::model::{
    BACK_PLANE_HALF_WIDTH, BACK_PLANE_X, BACK_PLANE_Z_MAX, BACK_PLANE_Z_MIN, HANDLE_RADIUS,
    HANDLE_X, HANDLE_Z, MESH_PASS_THROUGH, POST_HEIGHT, POST_RADIUS, PlanarPose, SensorMount,
};
use crate::noise::{standard_normal, uniform};

/// The sensor model.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LidarModel {
    /// Full circular field of view (degrees).
    pub fov_deg: f64,
    /// Range noise standard deviation (m).
    pub range_sigma: f64,
    /// Returns closer than this are dropped (m).
    pub min_range: f64,
    /// No return beyond this (m).
    pub max_range: f64,
    /// Rays per frame.
    pub points_per_frame: usize,
    /// Mount on the robot.
    pub mount: SensorMount,
}

impl LidarModel {
    /// The reference model of `perception.md`: 70.4 deg, 2 cm noise, 0.05 m minimum range,
    /// 10 000 points per frame, 0.4 m high facing forward.
    pub const REFERENCE: LidarModel = LidarModel {
        fov_deg: 70.4,
        range_sigma: 0.02,
        min_range: 0.05,
        max_range: 40.0,
        points_per_frame: 10_000,
        mount: SensorMount::LIDAR,
    };

    /// Half of the field of view (rad).
    #[must_use]
    pub fn half_fov(&self) -> f64 {
        0.5 * self.fov_deg.to_radians()
    }
}

/// Something in the scene besides the floor and the trolley (robot frame, metres).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Obstacle {
    /// A vertical wall from `a` to `b`, from the floor up to `height`.
    Wall {
        /// One end `(x, y)`.
        a: [f64; 2],
        /// The other end `(x, y)`.
        b: [f64; 2],
        /// Height (m).
        height: f64,
    },
    /// A standing person at `(x, y)` facing `heading`: two legs and a torso.
    Person {
        /// Position.
        x: f64,
        /// Position.
        y: f64,
        /// Facing direction (rad).
        heading: f64,
    },
    /// A box (luggage) on the floor.
    Crate {
        /// Centre and heading.
        pose: PlanarPose,
        /// Half extents `(x, y, z)`; it stands on the floor.
        half: [f64; 3],
    },
}

/// The scene one frame sees (robot frame).
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct LidarScene {
    /// The trolley, if present.
    pub trolley: Option<PlanarPose>,
    /// Clutter.
    pub obstacles: Vec<Obstacle>,
    /// Whether the floor returns points (it always does on the robot).
    pub floor: bool,
}

/// The simulated sensor with its own deterministic random stream.
#[derive(Clone, Debug)]
pub struct SimulatedLidar {
    /// The sensor model.
    pub model: LidarModel,
    rng: ChaCha8Rng,
}

impl SimulatedLidar {
    /// A sensor seeded with `seed`.
    #[must_use]
    pub fn new(model: LidarModel, seed: u64) -> Self {
        Self {
            model,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// One frame: points in the sensor's floor-aligned frame (x along the optical axis, z up,
    /// origin at the sensor). Rays without a return are not reported.
    pub fn scan(&mut self, scene: &LidarScene) -> Vec<Point3<f64>> {
        let m = self.model;
        let origin = Vector3::new(m.mount.x, m.mount.y, m.mount.z);
        let (sy, cy) = m.mount.yaw.sin_cos();
        let cos_half = m.half_fov().cos();
        // the trolley frame: ray origin once
        let trolley = scene.trolley.map(|t| {
            let inv = t.inverse();
            let (ox, oy) = inv.transform_point(origin.x, origin.y);
            (inv, Vector3::new(ox, oy, origin.z))
        });
        let mut out = Vec::with_capacity(m.points_per_frame);
        for _ in 0..m.points_per_frame {
            // uniform over the spherical cap
            let ct = uniform(&mut self.rng, cos_half, 1.0);
            let st = (1.0 - ct * ct).max(0.0).sqrt();
            let phi = uniform(&mut self.rng, 0.0, std::f64::consts::TAU);
            let ds = Vector3::new(ct, st * phi.cos(), st * phi.sin());
            let d = Vector3::new(cy * ds.x - sy * ds.y, sy * ds.x + cy * ds.y, ds.z);
            let mut best = m.max_range;
            if scene.floor && d.z < -1e-12 {
                best = best.min(-origin.z / d.z);
            }
            if let Some((inv, o_t)) = &trolley {
                let (s, c) = inv.theta.sin_cos();
                let d_t = Vector3::new(c * d.x - s * d.y, s * d.x + c * d.y, d.z);
                if let Some(t) = hit_trolley(o_t, &d_t, &mut self.rng) {
                    best = best.min(t);
                }
            }
            for obs in &scene.obstacles {
                if let Some(t) = hit_obstacle(obs, &origin, &d) {
                    best = best.min(t);
                }
            }
            if best >= m.max_range {
                continue;
            }
            let r = best + m.range_sigma * standard_normal(&mut self.rng);
            if r < m.min_range {
                continue;
            }
            out.push(Point3::from(ds * r));
        }
        out
    }
}

/// Nearest hit of the ray with the trolley's back frame (trolley coordinates).
fn hit_trolley<R: Rng>(o: &Vector3<f64>, d: &Vector3<f64>, rng: &mut R) -> Option<f64> {
    let mut best: Option<f64> = None;
    let mut take = |t: f64| {
        if t > 0.0 && best.is_none_or(|b| t < b) {
            best = Some(t);
        }
    };
    // mesh panel
    if d.x.abs() > 1e-12 {
        let t = (BACK_PLANE_X - o.x) / d.x;
        let p = o + d * t;
        if t > 0.0
            && p.y.abs() <= BACK_PLANE_HALF_WIDTH
            && (BACK_PLANE_Z_MIN..=BACK_PLANE_Z_MAX).contains(&p.z)
            && rng.random::<f64>() >= MESH_PASS_THROUGH
        {
            take(t);
        }
    }
    // rear posts
    for side in [-1.0, 1.0] {
        if let Some(t) = vertical_cylinder(
            o,
            d,
            BACK_PLANE_X,
            side * BACK_PLANE_HALF_WIDTH,
            POST_RADIUS,
            0.0,
            POST_HEIGHT,
        ) {
            take(t);
        }
    }
    // handle bar: a cylinder along y
    let (ox, oz, dx, dz) = (o.x - HANDLE_X, o.z - HANDLE_Z, d.x, d.z);
    if let Some(t) = circle_hit(ox, oz, dx, dz, HANDLE_RADIUS) {
        let y = o.y + d.y * t;
        if y.abs() <= BACK_PLANE_HALF_WIDTH + POST_RADIUS {
            take(t);
        }
    }
    best
}

/// First positive `t` where the 2D ray `(ox, oy) + t (dx, dy)` meets the circle of radius `r` about
/// the origin.
fn circle_hit(ox: f64, oy: f64, dx: f64, dy: f64, r: f64) -> Option<f64> {
    let a = dx * dx + dy * dy;
    if a < 1e-18 {
        return None;
    }
    let b = 2.0 * (ox * dx + oy * dy);
    let c = ox * ox + oy * oy - r * r;
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let t0 = (-b - sq) / (2.0 * a);
    let t1 = (-b + sq) / (2.0 * a);
    if t0 > 0.0 {
        Some(t0)
    } else if t1 > 0.0 {
        Some(t1)
    } else {
        None
    }
}

fn vertical_cylinder(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    cx: f64,
    cy: f64,
    r: f64,
    z0: f64,
    z1: f64,
) -> Option<f64> {
    let t = circle_hit(o.x - cx, o.y - cy, d.x, d.y, r)?;
    let z = o.z + d.z * t;
    (z0..=z1).contains(&z).then_some(t)
}

fn hit_obstacle(obs: &Obstacle, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
    match *obs {
        Obstacle::Wall { a, b, height } => {
            // solve o + t d = a + s (b - a) in the plane
            let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
            let den = d.x * ey - d.y * ex;
            if den.abs() < 1e-12 {
                return None;
            }
            let (wx, wy) = (a[0] - o.x, a[1] - o.y);
            let t = (wx * ey - wy * ex) / den;
            let s = (wx * d.y - wy * d.x) / den;
            let z = o.z + d.z * t;
            (t > 0.0 && (0.0..=1.0).contains(&s) && (0.0..=height).contains(&z)).then_some(t)
        }
        Obstacle::Person { x, y, heading } => {
            let (s, c) = heading.sin_cos();
            let mut best: Option<f64> = None;
            for side in [-0.1, 0.1] {
                let (lx, ly) = (x - s * side, y + c * side);
                if let Some(t) = vertical_cylinder(o, d, lx, ly, 0.06, 0.0, 0.85) {
                    best = Some(best.map_or(t, |b: f64| b.min(t)));
                }
            }
            if let Some(t) = vertical_cylinder(o, d, x, y, 0.18, 0.85, 1.7) {
                best = Some(best.map_or(t, |b: f64| b.min(t)));
            }
            best
        }
        Obstacle::Crate { pose, half } => {
            let inv = pose.inverse();
            let (ox, oy) = inv.transform_point(o.x, o.y);
            let (s, c) = inv.theta.sin_cos();
            let dl = [c * d.x - s * d.y, s * d.x + c * d.y, d.z];
            let ol = [ox, oy, o.z - half[2]];
            let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
            for k in 0..3 {
                if dl[k].abs() < 1e-12 {
                    if ol[k].abs() > half[k] {
                        return None;
                    }
                } else {
                    let a = (-half[k] - ol[k]) / dl[k];
                    let b = (half[k] - ol[k]) / dl[k];
                    t0 = t0.max(a.min(b));
                    t1 = t1.min(a.max(b));
                }
            }
            (t0 <= t1 && t0 > 0.0).then_some(t0)
        }
    }
}

/// A random cluttered docking scene: a trolley at `trolley`, a wall behind it, 0-3 people and
/// 0-2 crates kept clear of the trolley's footprint.
pub fn cluttered_scene<R: Rng>(trolley: PlanarPose, rng: &mut R) -> LidarScene {
    let mut obstacles = Vec::new();
    let (bx, by) = trolley.transform_point(0.0, 0.0);
    let wall_x = bx + uniform(rng, 1.5, 4.0);
    obstacles.push(Obstacle::Wall {
        a: [wall_x, by - 6.0],
        b: [wall_x + uniform(rng, -1.0, 1.0), by + 6.0],
        height: 3.0,
    });
    let clear = |x: f64, y: f64, r: f64| {
        let inv = trolley.inverse();
        let (lx, ly) = inv.transform_point(x, y);
        lx.abs() > 0.5 + r + 0.2 || ly.abs() > 0.35 + r + 0.2
    };
    let people = rng.random_range(0..=3);
    let mut placed = 0;
    let mut attempts = 0;
    while placed < people && attempts < 50 {
        attempts += 1;
        let x = bx + uniform(rng, -1.0, 2.5);
        let y = by + uniform(rng, -2.0, 2.0);
        if clear(x, y, 0.2) && x > 0.6 {
            obstacles.push(Obstacle::Person {
                x,
                y,
                heading: uniform(rng, -3.0, 3.0),
            });
            placed += 1;
        }
    }
    let crates = rng.random_range(0..=2);
    placed = 0;
    attempts = 0;
    while placed < crates && attempts < 50 {
        attempts += 1;
        let x = bx + uniform(rng, -1.0, 2.5);
        let y = by + uniform(rng, -2.0, 2.0);
        if clear(x, y, 0.4) && x > 0.8 {
            let half = [
                uniform(rng, 0.15, 0.35),
                uniform(rng, 0.1, 0.25),
                uniform(rng, 0.2, 0.4),
            ];
            obstacles.push(Obstacle::Crate {
                pose: PlanarPose::new(x, y, uniform(rng, -1.5, 1.5)),
                half,
            });
            placed += 1;
        }
    }
    LidarScene {
        trolley: Some(trolley),
        obstacles,
        floor: true,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_only_returns_points_on_the_floor() {
        let mut lidar = SimulatedLidar::new(
            LidarModel {
                range_sigma: 0.0,
                ..LidarModel::REFERENCE
            },
            1,
        );
        let pts = lidar.scan(&LidarScene {
            trolley: None,
            obstacles: vec![],
            floor: true,
        });
        assert!(!pts.is_empty());
        assert!(pts.iter().all(|p| (p.z + 0.4).abs() < 1e-9));
        // about half of the cone looks down
        let share = pts.len() as f64 / 10_000.0;
        assert!((0.4..0.6).contains(&share), "{share}");
    }

    #[test]
    fn the_mesh_panel_lets_about_forty_percent_through() {
        let mut lidar = SimulatedLidar::new(
            LidarModel {
                range_sigma: 0.0,
                ..LidarModel::REFERENCE
            },
            2,
        );
        // trolley back plane 1.2 m ahead of the sensor, nothing else
        let trolley = PlanarPose::new(0.2 + 1.2 + 0.45, 0.0, 0.0);
        let pts = lidar.scan(&LidarScene {
            trolley: Some(trolley),
            obstacles: vec![],
            floor: false,
        });
        let on_panel = pts
            .iter()
            .filter(|p| (p.x - 1.2).abs() < 1e-6 && p.y.abs() < 0.28)
            .count();
        // rays into the panel's solid angle that hit nothing behind it are not returned
        let expected_rays: f64 = 10_000.0 * panel_share(1.2);
        let hit_share = on_panel as f64 / expected_rays;
        assert!((0.5..0.7).contains(&hit_share), "{hit_share}");
    }

    /// Share of the FoV's solid angle covered by the panel inner part (|y| < 0.28) at distance x.
    fn panel_share(x: f64) -> f64 {
        let cap = std::f64::consts::TAU * (1.0 - LidarModel::REFERENCE.half_fov().cos());
        let mut omega = 0.0;
        let n = 200;
        for i in 0..n {
            for j in 0..n {
                let y = -0.28 + 0.56 * (i as f64 + 0.5) / n as f64;
                let z = (BACK_PLANE_Z_MIN - 0.4)
                    + (BACK_PLANE_Z_MAX - BACK_PLANE_Z_MIN) * (j as f64 + 0.5) / n as f64;
                let r2 = x * x + y * y + z * z;
                let inside = (x / r2.sqrt()) >= LidarModel::REFERENCE.half_fov().cos();
                if inside {
                    omega += x / r2.powf(1.5)
                        * (0.56 / n as f64)
                        * ((BACK_PLANE_Z_MAX - BACK_PLANE_Z_MIN) / n as f64);
                }
            }
        }
        omega / cap
    }

    #[test]
    fn obstacles_are_hit() {
        let o = Vector3::new(0.0, 0.0, 0.4);
        let d = Vector3::new(1.0, 0.0, 0.0);
        let wall = Obstacle::Wall {
            a: [3.0, -1.0],
            b: [3.0, 1.0],
            height: 2.0,
        };
        assert!((hit_obstacle(&wall, &o, &d).unwrap() - 3.0).abs() < 1e-12);
        let person = Obstacle::Person {
            x: 2.0,
            y: 0.0,
            heading: 0.0,
        };
        // between the legs at knee height, the torso higher up
        assert!(hit_obstacle(&person, &o, &d).is_none());
        let high = Vector3::new(0.0, 0.0, 1.2);
        assert!((hit_obstacle(&person, &high, &d).unwrap() - 1.82).abs() < 1e-9);
        let leg = Vector3::new(0.0, 0.1, 0.4);
        assert!((hit_obstacle(&person, &leg, &d).unwrap() - 1.94).abs() < 1e-9);
        let crate_ = Obstacle::Crate {
            pose: PlanarPose::new(1.5, 0.0, 0.0),
            half: [0.2, 0.2, 0.3],
        };
        assert!((hit_obstacle(&crate_, &o, &d).unwrap() - 1.3).abs() < 1e-12);
    }
}
