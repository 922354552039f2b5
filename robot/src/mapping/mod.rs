//! Mapping from the 2D laser: a log-odds occupancy grid (5 cm cells) built with scan-to-map
//! matching that corrects the wheel odometry's drift, written in the ROS map_server format.
//!
//! - [`grid`]: the log-odds grid, the three-state map, the likelihood field.
//! - [`matcher`]: Gauss-Newton scan matching on the likelihood field.
//! - [`io`]: PGM + YAML (map_server) and a PNG preview; the loader.
//! - [`survey`]: `trolley map`: drive a route through a scenario's world and build its map.
//!
//! The [`Mapper`] predicts each pose from the previous corrected pose and the odometry
//! increment, aligns the scan with the map built so far (its likelihood field is refreshed every
//! few scans) and integrates the scan at the corrected pose. At the end ([`Mapper::finish`])
//! every integrated scan is matched once more against the complete map, point to line, the map
//! frame is re-anchored at the known start, and the map is rebuilt by the counting model
//! (the share of the beams reaching a cell that ended in it), which keeps walls one cell thick.

pub mod grid;
pub mod io;
pub mod matcher;
pub mod survey;

use grid::{GridGeometry, LikelihoodField, LogOddsParams, OccupancyGrid, OccupancyMap};
use matcher::{MatchParams, match_scan, refine, refine_lines};

use crate::perception::PlanarPose;
use crate::scan::Scan;

/// Mapper settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapperParams {
    /// Cell size (m).
    pub resolution: f64,
    /// Log-odds update.
    pub log_odds: LogOddsParams,
    /// Scan matching.
    pub matching: MatchParams,
    /// Every n-th beam is matched.
    pub match_step: usize,
    /// Refresh the likelihood field after this many integrated scans.
    pub field_every: usize,
    /// Cap of the likelihood field (m).
    pub field_max: f64,
    /// A scan is integrated after the robot moved this far (m) ...
    pub integrate_distance: f64,
    /// ... or turned this much (rad).
    pub integrate_angle: f64,
    /// A correction larger than this (m) is rejected (odometry kept).
    pub max_correction: f64,
    /// Passes of the final refinement ([`Mapper::refined`]).
    pub refine_passes: usize,
    /// The counting model's occupied ratio of the final map ([`OccupancyGrid::counting_map`]).
    pub occupied_ratio: f64,
}

impl Default for MapperParams {
    fn default() -> Self {
        Self {
            resolution: 0.05,
            log_odds: LogOddsParams::default(),
            matching: MatchParams::default(),
            match_step: 3,
            field_every: 5,
            field_max: 1.0,
            integrate_distance: 0.1,
            integrate_angle: 0.05,
            max_correction: 0.3,
            refine_passes: 1,
            occupied_ratio: 0.55,
        }
    }
}

/// What one mapper update did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MapUpdate {
    /// Matched and (maybe) integrated.
    Matched,
    /// The map was empty: the scan was integrated at the odometry prediction.
    First,
    /// The scan matched too little of the map: odometry prediction kept.
    NoMatch,
    /// No valid beam in the scan: odometry prediction kept, nothing integrated.
    NoValidBeams,
}

/// The incremental mapper.
#[derive(Clone, Debug)]
pub struct Mapper {
    /// Settings.
    pub params: MapperParams,
    /// The grid so far.
    pub grid: OccupancyGrid,
    field: Option<LikelihoodField>,
    pose: PlanarPose,
    last_odom: Option<PlanarPose>,
    last_integrated: Option<PlanarPose>,
    since_field: usize,
    /// The integrated scans with their corrected poses (for the final pass).
    keyframes: Vec<(PlanarPose, Scan)>,
}

impl Mapper {
    /// A mapper over `geometry` with the robot at `start`.
    #[must_use]
    pub fn new(params: MapperParams, geometry: GridGeometry, start: PlanarPose) -> Self {
        Self {
            params,
            grid: OccupancyGrid::new(geometry, params.log_odds),
            field: None,
            pose: start,
            last_odom: None,
            last_integrated: None,
            since_field: 0,
            keyframes: Vec::new(),
        }
    }

    /// The corrected pose.
    #[must_use]
    pub fn pose(&self) -> PlanarPose {
        self.pose
    }

    fn refresh_field(&mut self) {
        let map = self.grid.to_map();
        self.field = Some(LikelihoodField::from_map(&map, self.params.field_max));
        self.since_field = 0;
    }

    /// One scan with the odometry pose at the same instant.
    pub fn update(&mut self, odom: &PlanarPose, scan: &Scan) -> MapUpdate {
        let predicted = match self.last_odom {
            Some(prev) => self.pose.compose(&prev.inverse().compose(odom)),
            None => self.pose,
        };
        self.last_odom = Some(*odom);
        self.pose = predicted;
        if scan.valid_count() == 0 {
            return MapUpdate::NoValidBeams;
        }
        let p = self.params;
        let outcome = match &self.field {
            None => MapUpdate::First,
            Some(field) => {
                let pts = scan.points(&PlanarPose::new(0.0, 0.0, 0.0), p.match_step);
                let coarse = match_scan(field, &pts, &predicted, &p.matching);
                // then to the cells' mean end points: no quantisation bias of the cell centres
                let grid = &self.grid;
                let fine = coarse.and_then(|m| {
                    refine(
                        |q| grid.nearest_surface(q, 2).map(|(s, _)| s),
                        &pts,
                        &m.pose,
                        &predicted,
                        &p.matching,
                    )
                    .or(Some(m))
                });
                match fine {
                    Some(m) if m.pose.distance(&predicted) < p.max_correction => {
                        self.pose = m.pose;
                        MapUpdate::Matched
                    }
                    _ => MapUpdate::NoMatch,
                }
            }
        };
        let moved = self.last_integrated.is_none_or(|l| {
            l.distance(&self.pose) >= p.integrate_distance
                || l.heading_error(&self.pose) >= p.integrate_angle
        });
        if outcome != MapUpdate::NoMatch && moved {
            self.grid.integrate(&self.pose, scan, 1);
            self.keyframes.push((self.pose, scan.clone()));
            self.last_integrated = Some(self.pose);
            self.since_field += 1;
            if self.field.is_none() || self.since_field >= p.field_every {
                self.refresh_field();
            }
        }
        outcome
    }

    /// Number of integrated scans.
    #[must_use]
    pub fn keyframe_count(&self) -> usize {
        self.keyframes.len()
    }

    /// The corrected poses of the integrated scans, in order.
    #[must_use]
    pub fn keyframe_poses(&self) -> Vec<PlanarPose> {
        self.keyframes.iter().map(|(p, _)| *p).collect()
    }

    /// The grid of the integrated scans placed at `poses` (one per keyframe).
    #[must_use]
    pub fn rebuild(&self, poses: &[PlanarPose]) -> OccupancyGrid {
        let mut grid = OccupancyGrid::new(self.grid.geometry, self.params.log_odds);
        for (pose, (_, scan)) in poses.iter().zip(&self.keyframes) {
            grid.integrate(pose, scan, 1);
        }
        grid
    }

    /// The final map: the grid of [`Self::refined`] with [`MapperParams::refine_passes`], by
    /// the counting model with [`MapperParams::occupied_ratio`]; with the keyframe poses.
    #[must_use]
    pub fn finish(&self) -> (OccupancyMap, Vec<PlanarPose>) {
        let (grid, poses) = self.refined(self.params.refine_passes);
        (grid.counting_map(self.params.occupied_ratio, 1), poses)
    }

    /// The final refinement: `passes` times, every integrated scan is matched once more (point
    /// to line, [`refine_lines`], on the surfaces of the cells the counting model marks
    /// occupied) against the complete map of all the scans, then the grid is rebuilt from the
    /// corrected poses. A scan early in the route was matched online against the part of the
    /// map that existed then; now it is aligned with everything seen later too. The map frame
    /// stays where the first scan was taken (the known start): after each pass all poses move
    /// rigidly so that the first is back there, or the map as a whole would keep the small
    /// rotation and offset it picked up early in the route. Returns the rebuilt grid and the
    /// poses.
    #[must_use]
    pub fn refined(&self, passes: usize) -> (OccupancyGrid, Vec<PlanarPose>) {
        let mut poses = self.keyframe_poses();
        let mut grid = self.rebuild(&poses);
        let p = self.params;
        for _ in 0..passes {
            for (pose, (_, scan)) in poses.iter_mut().zip(&self.keyframes) {
                let pts = scan.points(&PlanarPose::new(0.0, 0.0, 0.0), p.match_step);
                let m = refine_lines(
                    |q| {
                        grid.nearest_surface_line(q, 2, |k| {
                            grid.counts_occupied(k, p.occupied_ratio, 1)
                        })
                    },
                    &pts,
                    pose,
                    pose,
                    &p.matching,
                );
                if let Some(m) = m.filter(|m| m.pose.distance(pose) < p.max_correction) {
                    *pose = m.pose;
                }
            }
            // the first scan was taken at the known start: the map frame is anchored there
            if let (Some(first), Some((start, _))) =
                (poses.first().copied(), self.keyframes.first())
            {
                let t = start.compose(&first.inverse());
                for pose in &mut poses {
                    *pose = t.compose(pose);
                }
            }
            grid = self.rebuild(&poses);
        }
        (grid, poses)
    }
}
