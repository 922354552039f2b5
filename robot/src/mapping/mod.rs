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
//! few scans) and integrates the scan at the corrected pose.

pub mod grid;
pub mod io;
pub mod matcher;
pub mod survey;

use grid::{GridGeometry, LikelihoodField, LogOddsParams, OccupancyGrid};
use matcher::{MatchParams, match_scan, refine};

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
            self.last_integrated = Some(self.pose);
            self.since_field += 1;
            if self.field.is_none() || self.since_field >= p.field_every {
                self.refresh_field();
            }
        }
        outcome
    }
}
