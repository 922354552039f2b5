//! The estimation chain of the closed loop when the mission does not read the ground truth
//! ([`LocalizationMode::Amcl`]): the simulated laser and wheel odometry feed AMCL on the
//! surveyed map (the robot pose, and through it the trolley estimates in the world frame) and
//! the obstacle tracker (people with velocities); static obstacles come from the scan points
//! the map explains (a fitted circle for a pillar, otherwise the nearest point of the cluster to
//! the robot and to a carried trolley, as the truth mode does for walls).
//!
//! A lost localisation (covariance above AMCL's thresholds) or a blind scanner (no valid beam)
//! makes the simulator stop the robot (the mission is held, the base brakes) until it recovers;
//! after [`EstimationConfig::lost_timeout`] the run fails (`LocalizationLost`).

use serde::Serialize;

use super::laser::{LaserParams, OdometryParams, SimulatedLaser, Visible, WheelOdometry};
use super::world::World;
use crate::control::mission::Stage;
use crate::control::planner::{CARRIED_TROLLEY_OFFSET, ObstacleDisc};
use crate::localization::{Amcl, AmclError, AmclParams, Initial, Outcome};
use crate::mapping::grid::{LikelihoodField, OccupancyMap};
use crate::perception::PlanarPose;
use crate::scan::Scan;
use crate::tracking::{SensorView, Tracker, TrackerParams, detect};

/// Where the mission's robot pose and obstacles come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub enum LocalizationMode {
    /// The simulator's noisy truth (the default).
    #[default]
    Truth,
    /// AMCL on the surveyed map and tracked obstacles.
    Amcl,
}

/// Settings of the estimation chain.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EstimationConfig {
    /// Laser.
    pub laser: LaserParams,
    /// Odometry errors.
    pub odometry: OdometryParams,
    /// AMCL.
    pub amcl: AmclParams,
    /// Tracker.
    pub tracker: TrackerParams,
    /// Lost (or blind) longer than this fails the run (s).
    pub lost_timeout: f64,
    /// Initial position and heading spread of AMCL around the start pose.
    pub initial_spread: [f64; 2],
    /// Start AMCL from a uniform prior over the map instead (global localisation).
    pub global_start: bool,
}

impl Default for EstimationConfig {
    fn default() -> Self {
        Self {
            laser: LaserParams::default(),
            odometry: OdometryParams::default(),
            amcl: AmclParams::default(),
            tracker: TrackerParams::default(),
            lost_timeout: 10.0,
            initial_spread: [0.1, 0.05],
            global_start: false,
        }
    }
}

/// Localisation and tracking figures of a run (`metrics.json`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct EstimationMetrics {
    /// Control steps with an estimate.
    pub steps: usize,
    /// Mean position error (m).
    pub mean_position_error: f64,
    /// Mean heading error (rad).
    pub mean_heading_error: f64,
    /// Largest position error (m).
    pub max_position_error: f64,
    /// Largest position error while docking (m).
    pub max_docking_error: f64,
    /// First time (s) the localisation was not lost (and the scan not blind).
    pub localized_at: Option<f64>,
    /// Position error at that time (m).
    pub localized_error: Option<f64>,
    /// Steps with the robot stopped because the localisation was lost or the scan blind.
    pub lost_steps: usize,
    /// Track-to-person comparisons (confirmed tracks at least 1 s old, within 0.5 m).
    pub track_samples: usize,
    /// Mean position error of those tracks (m).
    pub track_position_error: f64,
    /// Mean velocity error of those tracks (m/s).
    pub track_velocity_error: f64,
    /// 95th percentile of the tracks' position error (m).
    pub track_position_p95: f64,
    /// 95th percentile of the tracks' velocity error (m/s).
    pub track_velocity_p95: f64,
}

/// What the estimation chain gives the mission in one control step.
#[derive(Clone, Debug)]
pub struct Sensed {
    /// Robot pose.
    pub pose: PlanarPose,
    /// Obstacles and people.
    pub obstacles: Vec<ObstacleDisc>,
    /// Localisation lost or scanner blind: the robot must stop.
    pub stop: bool,
}

/// The estimation chain.
#[derive(Clone, Debug)]
pub struct Estimator {
    /// Settings.
    pub config: EstimationConfig,
    laser: SimulatedLaser,
    odometry: WheelOdometry,
    amcl: Amcl,
    tracker: Tracker,
    field: LikelihoodField,
    sums: [f64; 2],
    track_pos: Vec<f64>,
    track_vel: Vec<f64>,
    metrics: EstimationMetrics,
}

impl Estimator {
    /// The chain on `map` with the robot starting at `start`.
    ///
    /// # Errors
    /// The map is unusable for AMCL, or AMCL's settings are invalid.
    pub fn new(
        config: EstimationConfig,
        map: &OccupancyMap,
        start: PlanarPose,
        seed: u64,
    ) -> Result<Self, AmclError> {
        let s = |k: u64| seed.wrapping_mul(0x2545_f491_4f6c_dd1d).wrapping_add(k);
        let initial = if config.global_start {
            Initial::Global
        } else {
            Initial::Pose(start, config.initial_spread)
        };
        let amcl = Amcl::new(config.amcl, map, initial, s(1))?;
        Ok(Self {
            config,
            laser: SimulatedLaser::new(config.laser, s(2)),
            odometry: WheelOdometry::new(config.odometry, start, s(3)),
            amcl,
            tracker: Tracker::new(config.tracker),
            field: LikelihoodField::from_map(map, 1.0),
            sums: [0.0; 2],
            track_pos: Vec::new(),
            track_vel: Vec::new(),
            metrics: EstimationMetrics::default(),
        })
    }

    /// Forgets the pose: particles uniform over the map (global localisation, kidnapping).
    pub fn reset_global(&mut self) {
        self.amcl.reset(Initial::Global);
    }

    /// The figures so far.
    #[must_use]
    pub fn metrics(&self) -> EstimationMetrics {
        let mut m = self.metrics.clone();
        let n = m.steps.max(1) as f64;
        m.mean_position_error = self.sums[0] / n;
        m.mean_heading_error = self.sums[1] / n;
        let k = self.track_pos.len().max(1) as f64;
        m.track_samples = self.track_pos.len();
        m.track_position_error = self.track_pos.iter().sum::<f64>() / k;
        m.track_velocity_error = self.track_vel.iter().sum::<f64>() / k;
        let mut p = self.track_pos.clone();
        let mut v = self.track_vel.clone();
        m.track_position_p95 = crate::solve::quantile(&mut p, 0.95);
        m.track_velocity_p95 = crate::solve::quantile(&mut v, 0.95);
        m
    }

    /// One control step: odometry, scan, AMCL, tracking. `truth` is the true pose (the sensors
    /// are simulated from it and the errors measured against it).
    #[allow(clippy::too_many_arguments)]
    pub fn sense(
        &mut self,
        world: &World,
        truth: &PlanarPose,
        t: f64,
        attached: bool,
        trolley_estimate: Option<PlanarPose>,
        stage: Stage,
    ) -> Sensed {
        let odom = self.odometry.update(truth);
        let scan = self.laser.scan(
            world,
            truth,
            Visible {
                people: true,
                trolley: !attached,
            },
        );
        // the standing trolley is not in the map: its returns are no evidence about the pose, and
        // close up (docking) they fill so much of the scan that AMCL's recovery would take the
        // drop in likelihood for a kidnapping and scatter the particles
        let masked = match trolley_estimate {
            Some(tr) if !attached => mask_around(
                &scan,
                &self.amcl.estimate().pose,
                [tr.x, tr.y],
                TROLLEY_MASK,
            ),
            _ => scan.clone(),
        };
        let outcome = self.amcl.update(&odom, &masked);
        let est = self.amcl.estimate();
        let pose = est.pose;
        let blind = outcome == Outcome::NoValidBeams;
        let stop = blind || self.amcl.is_lost();
        // errors against the truth
        let err = pose.distance(truth);
        self.metrics.steps += 1;
        self.sums[0] += err;
        self.sums[1] += pose.heading_error(truth);
        self.metrics.max_position_error = self.metrics.max_position_error.max(err);
        if stage == Stage::Dock {
            self.metrics.max_docking_error = self.metrics.max_docking_error.max(err);
        }
        if stop {
            self.metrics.lost_steps += 1;
        } else if self.metrics.localized_at.is_none() {
            self.metrics.localized_at = Some(t);
            self.metrics.localized_error = Some(err);
        }
        let p = self.config.tracker;
        let mut dets = detect(&self.field, &scan, &pose, &p);
        // the trolley being docked is the target, not an obstacle
        if matches!(stage, Stage::Dock | Stage::Catch | Stage::BackOff)
            && let Some(tr) = trolley_estimate
        {
            dets.retain(|d| (d.centre[0] - tr.x).hypot(d.centre[1] - tr.y) > 1.0);
        }
        self.tracker
            .update(t, &dets, &SensorView::of_scan(&scan, &pose, p.range));
        for tr in self.tracker.tracks() {
            if tr.confirmed(&p) && t - tr.born >= 1.0 {
                let nearest = world
                    .people
                    .iter()
                    .map(|person| {
                        let e = (person.position[0] - tr.state[0])
                            .hypot(person.position[1] - tr.state[1]);
                        (e, person.velocity)
                    })
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                if let Some((e, v)) = nearest
                    && e < 0.5
                {
                    self.track_pos.push(e);
                    self.track_vel
                        .push((v[0] - tr.state[2]).hypot(v[1] - tr.state[3]));
                }
            }
        }
        let mut obstacles = static_obstacles(&self.field, &scan, &pose, attached, &p);
        obstacles.extend(self.tracker.obstacles());
        Sensed {
            pose,
            obstacles,
            stop,
        }
    }
}

/// Radius around the trolley estimate whose returns AMCL does not use (m): the trolley's
/// half diagonal and some.
pub const TROLLEY_MASK: f64 = 0.75;

/// `scan` (taken at `pose`) with the beams ending within `radius` of `centre` made invalid; a
/// scan whose every beam ends there stays as it is.
#[must_use]
pub fn mask_around(scan: &Scan, pose: &PlanarPose, centre: [f64; 2], radius: f64) -> Scan {
    let mut out = scan.clone();
    for (i, a, r) in scan.valid_beams(1) {
        let (x, y) = pose.transform_point(r * a.cos(), r * a.sin());
        if (x - centre[0]).hypot(y - centre[1]) < radius {
            out.ranges[i] = f64::NAN;
        }
    }
    if out.valid_count() == 0 {
        return scan.clone();
    }
    out
}

/// The static obstacles of a scan: the clusters of the points the map explains, as a fitted
/// circle (a pillar) or as the points nearest to the robot and to a carried trolley.
fn static_obstacles(
    field: &LikelihoodField,
    scan: &Scan,
    pose: &PlanarPose,
    attached: bool,
    params: &TrackerParams,
) -> Vec<ObstacleDisc> {
    let mut from = vec![[pose.x, pose.y]];
    if attached {
        from.push([
            pose.x + CARRIED_TROLLEY_OFFSET * pose.theta.cos(),
            pose.y + CARRIED_TROLLEY_OFFSET * pose.theta.sin(),
        ]);
    }
    let clusters = crate::tracking::clusters(field, scan, pose, params, true);
    let static_params = TrackerParams {
        circle_radius: [0.1, 0.8],
        person_radius: None,
        circle_tolerance: 0.04,
        ..*params
    };
    let mut out = Vec::new();
    for pts in clusters.iter().filter(|c| c.len() >= 3) {
        if let Some(d) = crate::tracking::disc_of(pts, pose, &static_params)
            && d.round
        {
            out.push(ObstacleDisc {
                centre: d.centre,
                radius: d.radius,
                velocity: [0.0, 0.0],
            });
            continue;
        }
        let mut seen: Vec<[f64; 2]> = Vec::new();
        for f in &from {
            if let Some(n) = pts.iter().min_by(|a, b| {
                let da = (a[0] - f[0]).hypot(a[1] - f[1]);
                let db = (b[0] - f[0]).hypot(b[1] - f[1]);
                da.total_cmp(&db)
            }) && seen.iter().all(|s| (s[0] - n[0]).hypot(s[1] - n[1]) > 0.1)
            {
                seen.push(*n);
                out.push(ObstacleDisc {
                    centre: *n,
                    radius: 0.02,
                    velocity: [0.0, 0.0],
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beams_on_the_trolley_are_masked_unless_nothing_would_be_left() {
        let scan = Scan {
            angle_min: 0.0,
            angle_increment: std::f64::consts::FRAC_PI_2,
            range_max: 20.0,
            ranges: vec![2.0, 3.0, f64::NAN],
        };
        let pose = PlanarPose::new(1.0, 0.0, 0.0);
        // beam 0 ends at (3, 0), beam 1 at (1, 3)
        let m = mask_around(&scan, &pose, [3.1, 0.0], 0.5);
        assert!(m.ranges[0].is_nan());
        assert_eq!(m.ranges[1], 3.0);
        assert_eq!(m.valid_count(), 1);
        // everything inside: the scan is kept (blindness is decided elsewhere)
        let all = mask_around(&scan, &pose, [2.0, 1.5], 5.0);
        assert!(all.ranges[0] == 2.0 && all.ranges[1] == 3.0);
    }
}
