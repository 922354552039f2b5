//! `trolley map`: drives the robot along a route through a scenario's world (people walking),
//! with the noisy wheel odometry and the simulated laser, builds the map with the [`Mapper`] and
//! compares it with the ground truth.
//!
//! The route visits a lattice of points of the free space (every [`SurveyParams::spacing`]
//! metres, nearest first by path length on a coarse grid kept clear of the static obstacles)
//! and comes back to the start. A path follower drives it on the true pose (the mapper only
//! sees odometry and scans). The map is the mapper's final one ([`Mapper::finish`]: refined
//! poses, counting model). The ground-truth grid is the surface layer of the static world
//! ([`truth_map`]: the cells a surface passes through, on the material's side), restricted to
//! the cells near what noiseless scans from the true poses of the route saw.

use std::collections::VecDeque;

use super::grid::{Cell, GridGeometry, OccupancyGrid, OccupancyMap};
use super::{MapUpdate, Mapper, MapperParams};
use crate::perception::PlanarPose;
use crate::perception::model::wrap_angle;
use crate::sim::laser::{
    LaserParams, OdometryParams, SimulatedLaser, TROLLEY_HALF, Visible, WheelOdometry,
};
use crate::sim::model::{Base, BaseParams};
use crate::sim::scenario::Scenario;
use crate::sim::world::{FootprintDisc, Rect, World};

/// Survey settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurveyParams {
    /// Mapper.
    pub mapper: MapperParams,
    /// Laser.
    pub laser: LaserParams,
    /// Odometry errors.
    pub odometry: OdometryParams,
    /// Lattice spacing of the route's points (m).
    pub spacing: f64,
    /// Clearance the route keeps from static obstacles (m).
    pub clearance: f64,
    /// Cruise speed (m/s).
    pub speed: f64,
    /// Give up after this long (s).
    pub max_time: f64,
}

impl Default for SurveyParams {
    fn default() -> Self {
        Self {
            mapper: MapperParams::default(),
            laser: LaserParams::default(),
            odometry: OdometryParams::default(),
            spacing: 4.0,
            clearance: 0.8,
            speed: 0.6,
            max_time: 600.0,
        }
    }
}

/// The result of a survey.
#[derive(Clone, Debug)]
pub struct Survey {
    /// The map built.
    pub map: OccupancyMap,
    /// The ground-truth grid of the same geometry.
    pub truth: OccupancyMap,
    /// IoU of the occupied cells.
    pub iou: f64,
    /// Route length driven (m).
    pub distance: f64,
    /// Time driven (s).
    pub time: f64,
    /// Scans taken.
    pub scans: usize,
    /// Scans not matched (odometry kept).
    pub unmatched: usize,
    /// Odometry position error at the end and its maximum over the route (m).
    pub odometry_error: [f64; 2],
    /// Odometry heading error at the end (rad).
    pub odometry_yaw_error: f64,
    /// Corrected (mapper, online) position error at the end and its maximum (m).
    pub corrected_error: [f64; 2],
    /// Position error of the integrated scans' poses after the final refinement: mean and
    /// maximum (m).
    pub keyframe_error: [f64; 2],
    /// Whether the route was completed within the time limit.
    pub completed: bool,
}

/// The static geometry's bounds with a margin.
fn bounds(world: &World, margin: f64) -> ([f64; 2], [f64; 2]) {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let mut add = |p: [f64; 2], r: f64| {
        lo = [lo[0].min(p[0] - r), lo[1].min(p[1] - r)];
        hi = [hi[0].max(p[0] + r), hi[1].max(p[1] + r)];
    };
    for r in &world.rects {
        for c in r.corners() {
            add(c, 0.0);
        }
    }
    for d in &world.discs {
        add(d.centre, d.radius);
    }
    add([world.trolley.x, world.trolley.y], 1.0);
    add([world.return_spot.x, world.return_spot.y], 1.0);
    (
        [(lo[0] - margin).floor(), (lo[1] - margin).floor()],
        [(hi[0] + margin).ceil(), (hi[1] + margin).ceil()],
    )
}

/// The geometry of a scenario's map: its static obstacles' bounds plus a metre, 5 cm cells.
#[must_use]
pub fn map_geometry(world: &World, resolution: f64) -> GridGeometry {
    let (lo, hi) = bounds(world, 1.0);
    GridGeometry::covering(lo, hi, resolution)
}

fn trolley_rect(world: &World) -> Rect {
    Rect {
        centre: [world.trolley.x, world.trolley.y],
        half: TROLLEY_HALF,
        yaw: world.trolley.theta,
    }
}

/// Clearance of `(x, y)` from the static world and the standing trolley.
fn static_clearance(world: &World, x: f64, y: f64) -> f64 {
    let mut c = trolley_rect(world).distance(x, y);
    for r in &world.rects {
        c = c.min(r.distance(x, y));
    }
    for d in &world.discs {
        c = c.min((x - d.centre[0]).hypot(y - d.centre[1]) - d.radius);
    }
    c
}

/// Signed distance of `(x, y)` to the union of the static obstacles and the standing trolley.
fn sdf(world: &World, x: f64, y: f64) -> f64 {
    static_clearance(world, x, y)
}

/// The ground-truth grid: the surface layer of the static world's rasterisation, i.e. the cells
/// that contain obstacle material and touch free space (signed distance sampled at 5 x 5 points
/// of the cell: below -1 mm somewhere and above -1 mm somewhere; a surface on a cell edge
/// belongs to the cell on the obstacle side), restricted to what the route saw: cells within
/// one cell of a noiseless beam end point from the true poses (`seen`).
#[must_use]
pub fn truth_map(world: &World, seen: &OccupancyGrid) -> OccupancyMap {
    let g = seen.geometry;
    let mut cells = vec![Cell::Unknown; g.len()];
    for j in 0..g.height {
        for i in 0..g.width {
            let near_hit = (j.saturating_sub(1)..=(j + 1).min(g.height - 1)).any(|jj| {
                (i.saturating_sub(1)..=(i + 1).min(g.width - 1))
                    .any(|ii| seen.hit_count(ii, jj) > 0)
            });
            if !near_hit {
                continue;
            }
            let o = [
                g.origin[0] + i as f64 * g.resolution,
                g.origin[1] + j as f64 * g.resolution,
            ];
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for a in 0..5 {
                for b in 0..5 {
                    let d = sdf(
                        world,
                        o[0] + g.resolution * f64::from(a) / 4.0,
                        o[1] + g.resolution * f64::from(b) / 4.0,
                    );
                    lo = lo.min(d);
                    hi = hi.max(d);
                }
            }
            if lo < -1e-3 && hi >= -1e-3 {
                cells[g.index(i, j)] = Cell::Occupied;
            }
        }
    }
    OccupancyMap { geometry: g, cells }
}

/// The map of a scenario's static world as surveyed (no trolley): a cell is occupied when its
/// centre is within half a cell of an obstacle, free when reachable from `start` (4-connected
/// flood fill through non-occupied cells), unknown otherwise.
#[must_use]
pub fn rasterize(world: &World, start: [f64; 2], resolution: f64) -> OccupancyMap {
    let g = map_geometry(world, resolution);
    let mut cells = vec![Cell::Unknown; g.len()];
    let mut occupied = vec![false; g.len()];
    for (k, o) in occupied.iter_mut().enumerate() {
        let c = g.centre(k % g.width, k / g.width);
        let mut d = f64::INFINITY;
        for r in &world.rects {
            d = d.min(r.distance(c[0], c[1]));
        }
        for disc in &world.discs {
            d = d.min((c[0] - disc.centre[0]).hypot(c[1] - disc.centre[1]) - disc.radius);
        }
        if d <= 0.5 * resolution {
            *o = true;
            cells[k] = Cell::Occupied;
        }
    }
    if let Some((i, j)) = g.cell(start[0], start[1]) {
        let mut stack = vec![g.index(i, j)];
        while let Some(k) = stack.pop() {
            if occupied[k] || cells[k] == Cell::Free {
                continue;
            }
            cells[k] = Cell::Free;
            let (i, j) = (k % g.width, k / g.width);
            if i > 0 {
                stack.push(k - 1);
            }
            if i + 1 < g.width {
                stack.push(k + 1);
            }
            if j > 0 {
                stack.push(k - g.width);
            }
            if j + 1 < g.height {
                stack.push(k + g.width);
            }
        }
    }
    OccupancyMap { geometry: g, cells }
}

/// The route: waypoints from `start` through the lattice points and back.
#[must_use]
pub fn route(world: &World, start: [f64; 2], spacing: f64, clearance: f64) -> Vec<[f64; 2]> {
    let (lo, hi) = bounds(world, 0.0);
    let res = 0.25;
    let geo = GridGeometry::covering(lo, hi, res);
    let free: Vec<bool> = (0..geo.len())
        .map(|k| {
            let c = geo.centre(k % geo.width, k / geo.width);
            static_clearance(world, c[0], c[1]) > clearance
        })
        .collect();
    let nearest_free = |p: [f64; 2]| -> Option<usize> {
        let mut best = None;
        let mut bd = f64::INFINITY;
        let (ci, cj) = geo.cell_signed(p[0], p[1]);
        for dj in -6..=6 {
            for di in -6..=6 {
                let (i, j) = (ci + di, cj + dj);
                if i < 0 || j < 0 || i >= geo.width as i64 || j >= geo.height as i64 {
                    continue;
                }
                let k = geo.index(i as usize, j as usize);
                let c = geo.centre(i as usize, j as usize);
                let d = (c[0] - p[0]).hypot(c[1] - p[1]);
                if free[k] && d < bd {
                    bd = d;
                    best = Some(k);
                }
            }
        }
        best
    };
    // BFS (8-connected) distances and parents from a cell
    let bfs = |from: usize| -> (Vec<f64>, Vec<usize>) {
        let mut dist = vec![f64::INFINITY; geo.len()];
        let mut parent = vec![usize::MAX; geo.len()];
        let mut q = VecDeque::new();
        dist[from] = 0.0;
        q.push_back(from);
        while let Some(k) = q.pop_front() {
            let (i, j) = ((k % geo.width) as i64, (k / geo.width) as i64);
            for (di, dj) in [
                (1, 0),
                (-1, 0),
                (0, 1),
                (0, -1),
                (1, 1),
                (1, -1),
                (-1, 1),
                (-1, -1),
            ] {
                let (ni, nj) = (i + di, j + dj);
                if ni < 0 || nj < 0 || ni >= geo.width as i64 || nj >= geo.height as i64 {
                    continue;
                }
                let n = geo.index(ni as usize, nj as usize);
                let step = if di != 0 && dj != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                };
                if free[n] && dist[n].is_infinite() {
                    dist[n] = dist[k] + step;
                    parent[n] = k;
                    q.push_back(n);
                }
            }
        }
        (dist, parent)
    };
    let Some(start_cell) = nearest_free(start) else {
        return vec![start];
    };
    let mut goals = Vec::new();
    let mut y = lo[1] + 0.5 * spacing;
    while y < hi[1] {
        let mut x = lo[0] + 0.5 * spacing;
        while x < hi[0] {
            if let Some(k) = nearest_free([x, y]) {
                goals.push(k);
            }
            x += spacing;
        }
        y += spacing;
    }
    let mut out = vec![start];
    let mut at = start_cell;
    let mut visited = vec![false; goals.len()];
    loop {
        let (dist, parent) = bfs(at);
        let next = goals
            .iter()
            .enumerate()
            .filter(|(g, k)| !visited[*g] && dist[**k].is_finite())
            .min_by(|a, b| dist[*a.1].total_cmp(&dist[*b.1]));
        let target = match next {
            Some((g, k)) => {
                visited[g] = true;
                *k
            }
            None if at != start_cell && dist[start_cell].is_finite() => start_cell,
            None => break,
        };
        let mut path = vec![target];
        let mut k = target;
        while parent[k] != usize::MAX {
            k = parent[k];
            path.push(k);
        }
        path.reverse();
        for k in path.into_iter().skip(1).step_by(2) {
            out.push(geo.centre(k % geo.width, k / geo.width));
        }
        out.push(geo.centre(target % geo.width, target / geo.width));
        // goals passed close by count as visited
        for (g, gk) in goals.iter().enumerate() {
            let c = geo.centre(gk % geo.width, gk / geo.width);
            if out
                .iter()
                .rev()
                .take(200)
                .any(|p| (p[0] - c[0]).hypot(p[1] - c[1]) < 0.5 * spacing)
            {
                visited[g] = true;
            }
        }
        at = target;
        if target == start_cell {
            break;
        }
    }
    out
}

/// Drives `route` with a pure-pursuit follower on the true pose. Calls `tick` every control
/// period (0.1 s) with the world and the true pose; stops at the end or after `max_time`.
/// Returns `(time, distance, completed)`.
pub fn drive(
    world: &mut World,
    base: &mut Base,
    route: &[[f64; 2]],
    speed: f64,
    max_time: f64,
    mut tick: impl FnMut(&World, &PlanarPose),
) -> (f64, f64, bool) {
    let dt = 0.1;
    let sub = 10;
    let mut k = 0;
    let mut t = 0.0;
    let mut distance = 0.0;
    loop {
        let p = base.pose;
        while k + 1 < route.len() && (route[k][0] - p.x).hypot(route[k][1] - p.y) < 0.4 {
            k += 1;
        }
        let last = k + 1 >= route.len();
        let target = route[k.min(route.len() - 1)];
        let d = (target[0] - p.x).hypot(target[1] - p.y);
        if (last && d < 0.3) || t >= max_time {
            return (t, distance, t < max_time);
        }
        let e = wrap_angle((target[1] - p.y).atan2(target[0] - p.x) - p.theta);
        let w = (1.5 * e).clamp(-0.8, 0.8);
        let v = if e.abs() < 0.7 {
            speed * e.cos().powi(2)
        } else {
            0.0
        };
        tick(world, &p);
        let h = dt / f64::from(sub);
        for _ in 0..sub {
            let before = base.pose;
            base.step([v, w], h);
            distance += before.distance(&base.pose);
            let fp = [FootprintDisc {
                centre: [base.pose.x, base.pose.y],
                radius: base.params.radius,
            }];
            world.step(h, &fp);
        }
        t += dt;
    }
}

/// Surveys `scenario`: drives the route, builds the map, measures it.
#[must_use]
pub fn survey(scenario: &Scenario, params: &SurveyParams, seed: u64) -> Survey {
    let mut world = scenario.world();
    let start = PlanarPose::new(scenario.robot[0], scenario.robot[1], scenario.robot[2]);
    let s = |k: u64| seed.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(k);
    let mut base = Base::new(BaseParams::default(), start, s(11));
    let mut laser = SimulatedLaser::new(params.laser, s(12));
    let mut odom = WheelOdometry::new(params.odometry, start, s(13));
    let geo = map_geometry(&world, params.mapper.resolution);
    let mut mapper = Mapper::new(params.mapper, geo, start);
    let mut truth = OccupancyGrid::new(geo, params.mapper.log_odds);
    let path = route(&world, [start.x, start.y], params.spacing, params.clearance);
    let (mut scans, mut unmatched) = (0, 0);
    let (mut odo_max, mut cor_max) = (0.0f64, 0.0f64);
    let (mut odo_end, mut cor_end, mut yaw_end) = (0.0, 0.0, 0.0);
    let mut key_truth = Vec::new();
    let all = Visible {
        people: true,
        trolley: true,
    };
    let statics = Visible {
        people: false,
        trolley: true,
    };
    let (time, distance, completed) = drive(
        &mut world,
        &mut base,
        &path,
        params.speed,
        params.max_time,
        |w, pose| {
            let o = odom.update(pose);
            let scan = laser.scan(w, pose, all);
            if mapper.update(&o, &scan) == MapUpdate::NoMatch {
                unmatched += 1;
            }
            scans += 1;
            if mapper.keyframe_count() > key_truth.len() {
                key_truth.push(*pose);
            }
            let ideal = SimulatedLaser::ideal(&params.laser, w, pose, statics);
            truth.integrate(pose, &ideal, 1);
            odo_end = o.distance(pose);
            yaw_end = o.heading_error(pose);
            cor_end = mapper.pose().distance(pose);
            odo_max = odo_max.max(odo_end);
            cor_max = cor_max.max(cor_end);
        },
    );
    let truth = truth_map(&scenario.world(), &truth);
    let (map, poses) = mapper.finish();
    let errors: Vec<f64> = poses
        .iter()
        .zip(&key_truth)
        .map(|(a, b)| a.distance(b))
        .collect();
    let keyframe_error = [
        errors.iter().sum::<f64>() / errors.len().max(1) as f64,
        errors.iter().copied().fold(0.0, f64::max),
    ];
    let iou = map.occupied_iou(&truth).unwrap_or(0.0);
    Survey {
        map,
        truth,
        iou,
        distance,
        time,
        scans,
        unmatched,
        odometry_error: [odo_end, odo_max],
        odometry_yaw_error: yaw_end,
        corrected_error: [cor_end, cor_max],
        keyframe_error,
        completed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 9 m x 6 m room with a pillar, a box and a person walking across.
    pub(crate) fn small_room() -> Scenario {
        Scenario::from_toml(
            r#"
name = "small room"
robot = [1.5, 1.5, 0.0]
trolley = [7.0, 4.5, 1.0]
return_spot = [1.5, 4.5, 0.0]
[[walls]]
from = [0.0, 0.0]
to = [9.0, 0.0]
[[walls]]
from = [9.0, 0.0]
to = [9.0, 6.0]
[[walls]]
from = [9.0, 6.0]
to = [0.0, 6.0]
[[walls]]
from = [0.0, 6.0]
to = [0.0, 0.0]
[[discs]]
centre = [4.5, 3.0]
radius = 0.4
[[rects]]
centre = [6.5, 1.2]
half = [0.6, 0.3]
yaw = 0.3
[[people]]
waypoints = [[3.0, 5.0], [3.0, 1.0]]
speed = 1.0
"#,
        )
        .unwrap()
    }

    #[test]
    fn survey_corrects_the_drift_and_matches_the_ground_truth() {
        let params = SurveyParams {
            spacing: 3.0,
            odometry: OdometryParams {
                scale_error: 0.03,
                yaw_per_metre: 0.02,
                ..OdometryParams::default()
            },
            ..SurveyParams::default()
        };
        let s = survey(&small_room(), &params, 1);
        assert!(s.completed, "{} s", s.time);
        assert!(s.odometry_error[1] > 0.3, "drift {:?}", s.odometry_error);
        assert!(
            s.corrected_error[1] < 0.06,
            "corrected {:?}",
            s.corrected_error
        );
        // the final refinement (re-anchored at the start) and the counting model
        assert!(s.iou > 0.8, "IoU {}", s.iou);
        assert!(
            s.keyframe_error[0] < 0.01 && s.keyframe_error[1] < 0.03,
            "refined {:?}",
            s.keyframe_error
        );
        // the map is far better than one built on the raw odometry
        let mut grid = OccupancyGrid::new(s.map.geometry, params.mapper.log_odds);
        let sc = small_room();
        let mut world = sc.world();
        let start = PlanarPose::new(sc.robot[0], sc.robot[1], sc.robot[2]);
        let mut base = Base::new(BaseParams::default(), start, 7);
        let mut laser = SimulatedLaser::new(params.laser, 8);
        let mut odom = WheelOdometry::new(params.odometry, start, 9);
        let path = route(&world, [start.x, start.y], params.spacing, params.clearance);
        let all = Visible {
            people: true,
            trolley: true,
        };
        drive(
            &mut world,
            &mut base,
            &path,
            params.speed,
            300.0,
            |w, pose| {
                let o = odom.update(pose);
                grid.integrate(&o, &laser.scan(w, pose, all), 1);
            },
        );
        let raw = grid.to_map().occupied_iou(&s.truth).unwrap_or(0.0);
        assert!(raw < s.iou - 0.2, "raw odometry IoU {raw} vs {}", s.iou);
    }

    #[test]
    fn rasterized_map_is_occupied_at_obstacles_and_free_inside() {
        let sc = small_room();
        let w = sc.world();
        let m = rasterize(&w, [1.5, 1.5], 0.05);
        assert_eq!(m.at(4.5, 3.0), Cell::Occupied);
        assert_eq!(m.at(0.02, 3.0), Cell::Occupied);
        assert_eq!(m.at(2.0, 2.0), Cell::Free);
        assert_eq!(m.at(-0.5, 3.0), Cell::Unknown, "outside the walls");
    }
}
