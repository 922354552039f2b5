//! The simulated world: static discs and rectangles (walls, counters, pillars), people walking
//! along waypoints, the trolley (static unless pushed) and the return spot.

use serde::Serialize;

use crate::perception::PlanarPose;

/// A static disc (pillar, bin, standing luggage).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Disc {
    /// Centre `(x, y)` (m).
    pub centre: [f64; 2],
    /// Radius (m).
    pub radius: f64,
}

/// A static rectangle (wall, counter, bench), possibly rotated.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Rect {
    /// Centre `(x, y)` (m).
    pub centre: [f64; 2],
    /// Half extents along its own axes (m).
    pub half: [f64; 2],
    /// Rotation (rad).
    pub yaw: f64,
}

impl Rect {
    /// Signed distance from `(x, y)` to the rectangle (negative inside).
    #[must_use]
    pub fn distance(&self, x: f64, y: f64) -> f64 {
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        let (dx, dy) = (x - self.centre[0], y - self.centre[1]);
        let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
        let qx = lx.abs() - self.half[0];
        let qy = ly.abs() - self.half[1];
        let outside = qx.max(0.0).hypot(qy.max(0.0));
        outside + qx.max(qy).min(0.0)
    }

    /// The point of the rectangle nearest to `(x, y)` (the point itself when inside).
    #[must_use]
    pub fn nearest_point(&self, x: f64, y: f64) -> [f64; 2] {
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        let (dx, dy) = (x - self.centre[0], y - self.centre[1]);
        let lx = (c * dx + s * dy).clamp(-self.half[0], self.half[0]);
        let ly = (-s * dx + c * dy).clamp(-self.half[1], self.half[1]);
        [
            self.centre[0] + c * lx - s * ly,
            self.centre[1] + s * lx + c * ly,
        ]
    }

    /// The four corners, counter-clockwise.
    #[must_use]
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        let [hx, hy] = self.half;
        [[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]].map(|[lx, ly]| {
            [
                self.centre[0] + c * lx - s * ly,
                self.centre[1] + s * lx + c * ly,
            ]
        })
    }
}

/// Radius of a person's footprint (m).
pub const PERSON_RADIUS: f64 = 0.25;

/// A person walking a polyline of waypoints at a constant speed, starting after a delay.
/// People are polite: a person stops while the robot is right in front of them.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Person {
    /// Waypoints `(x, y)`; the person starts at the first.
    pub waypoints: Vec<[f64; 2]>,
    /// Walking speed (m/s).
    pub speed: f64,
    /// Seconds before the person starts walking.
    pub delay: f64,
    /// Whether the walk loops back to the first waypoint (otherwise the person stops at the last).
    pub looped: bool,
    /// Current position.
    pub position: [f64; 2],
    /// Current velocity.
    pub velocity: [f64; 2],
    next: usize,
}

impl Person {
    /// A person at the first waypoint.
    #[must_use]
    pub fn new(waypoints: Vec<[f64; 2]>, speed: f64, delay: f64, looped: bool) -> Self {
        let position = waypoints.first().copied().unwrap_or([0.0, 0.0]);
        Self {
            waypoints,
            speed,
            delay,
            looped,
            position,
            velocity: [0.0, 0.0],
            next: 1,
        }
    }

    /// Walks for `dt` at time `t`; stops while `blocked(next_position)` says the robot is in
    /// the way.
    pub fn step(&mut self, t: f64, dt: f64, robot_in_way: impl Fn([f64; 2], [f64; 2]) -> bool) {
        self.velocity = [0.0, 0.0];
        if t < self.delay || self.waypoints.len() < 2 {
            return;
        }
        if self.next >= self.waypoints.len() {
            if !self.looped {
                return;
            }
            self.next = 0;
        }
        let target = self.waypoints[self.next];
        let (dx, dy) = (target[0] - self.position[0], target[1] - self.position[1]);
        let d = dx.hypot(dy);
        if d < 1e-9 {
            self.next += 1;
            return;
        }
        let dir = [dx / d, dy / d];
        if robot_in_way(self.position, dir) {
            return;
        }
        let step = (self.speed * dt).min(d);
        self.position[0] += dir[0] * step;
        self.position[1] += dir[1] * step;
        self.velocity = [dir[0] * self.speed, dir[1] * self.speed];
        if step >= d - 1e-12 {
            self.next += 1;
        }
    }
}

/// The trolley's footprint as one disc for collision checks and planning (m): it covers the
/// 0.9 m x 0.6 m frame.
pub const TROLLEY_RADIUS: f64 = 0.55;

/// The world at one instant.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct World {
    /// Static discs.
    pub discs: Vec<Disc>,
    /// Static rectangles.
    pub rects: Vec<Rect>,
    /// People.
    pub people: Vec<Person>,
    /// The trolley's true pose.
    pub trolley: PlanarPose,
    /// Where the trolley is to be brought (robot pose at drop-off).
    pub return_spot: PlanarPose,
    /// Time (s).
    pub time: f64,
}

/// A footprint disc of the robot (or of the trolley it carries).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FootprintDisc {
    /// Centre.
    pub centre: [f64; 2],
    /// Radius.
    pub radius: f64,
}

impl World {
    /// Advances the people by `dt`; a person stops when the robot's `footprint` is within a
    /// metre ahead of them.
    pub fn step(&mut self, dt: f64, footprint: &[FootprintDisc]) {
        let t = self.time;
        for p in &mut self.people {
            p.step(t, dt, |pos, dir| {
                footprint.iter().any(|f| {
                    let (dx, dy) = (f.centre[0] - pos[0], f.centre[1] - pos[1]);
                    let ahead = dx * dir[0] + dy * dir[1];
                    let side = (dx * dir[1] - dy * dir[0]).abs();
                    ahead > 0.0
                        && ahead < 0.7 + f.radius + PERSON_RADIUS
                        && side < f.radius + PERSON_RADIUS + 0.1
                })
            });
        }
        self.time += dt;
    }

    /// Smallest clearance (m) between `footprint` and any static obstacle or person (negative:
    /// overlap), with what it was measured to.
    #[must_use]
    pub fn clearance(&self, footprint: &[FootprintDisc]) -> (f64, Contact) {
        let mut best = (f64::INFINITY, Contact::None);
        for f in footprint {
            let [x, y] = f.centre;
            for d in &self.discs {
                let c = (x - d.centre[0]).hypot(y - d.centre[1]) - d.radius - f.radius;
                if c < best.0 {
                    best = (c, Contact::Static);
                }
            }
            for r in &self.rects {
                let c = r.distance(x, y) - f.radius;
                if c < best.0 {
                    best = (c, Contact::Static);
                }
            }
            for p in &self.people {
                let c = (x - p.position[0]).hypot(y - p.position[1]) - PERSON_RADIUS - f.radius;
                if c < best.0 {
                    best = (c, Contact::Person);
                }
            }
        }
        best
    }

    /// Clearance between `footprint` and the trolley's disc.
    #[must_use]
    pub fn trolley_clearance(&self, footprint: &[FootprintDisc]) -> f64 {
        footprint
            .iter()
            .map(|f| {
                (f.centre[0] - self.trolley.x).hypot(f.centre[1] - self.trolley.y)
                    - TROLLEY_RADIUS
                    - f.radius
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// What a clearance was measured to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Contact {
    /// Nothing in the world.
    None,
    /// A disc or a rectangle.
    Static,
    /// A person.
    Person,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rect_distance_outside_inside_and_rotated() {
        let r = Rect {
            centre: [1.0, 0.0],
            half: [1.0, 0.5],
            yaw: 0.0,
        };
        assert!((r.distance(3.0, 0.0) - 1.0).abs() < 1e-12);
        assert!((r.distance(1.0, 0.0) + 0.5).abs() < 1e-12);
        assert!((r.distance(3.0, 1.5) - 2f64.sqrt()).abs() < 1e-12);
        let q = Rect {
            yaw: std::f64::consts::FRAC_PI_2,
            ..r
        };
        assert!((q.distance(1.0, 2.0) - 1.0).abs() < 1e-12);
        let n = q.nearest_point(1.0, 2.0);
        assert!((n[0] - 1.0).abs() < 1e-12 && (n[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn person_walks_waypoints_and_stops_for_the_robot() {
        let mut p = Person::new(vec![[0.0, 0.0], [1.2, 0.0]], 1.2, 0.0, false);
        for _ in 0..5 {
            p.step(0.0, 0.1, |_, _| false);
        }
        assert!((p.position[0] - 0.6).abs() < 1e-9);
        p.step(0.0, 0.1, |_, _| true);
        assert!((p.position[0] - 0.6).abs() < 1e-9 && p.velocity == [0.0, 0.0]);
        for _ in 0..20 {
            p.step(0.0, 0.1, |_, _| false);
        }
        assert!((p.position[0] - 1.2).abs() < 1e-9);
    }
}
