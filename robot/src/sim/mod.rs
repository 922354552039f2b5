//! The closed-loop simulator: the world (static obstacles, walking people, the trolley), the
//! differential-drive base with noisy localisation, the camera and LiDAR simulators of the
//! perception chain, a 2D laser for obstacles, the fork and its draw-wire encoder, and the
//! mission with the generated NMPC solvers in the loop. Control runs at 10 Hz, physics and the
//! fork at 100 Hz. Everything random is seeded: a run is deterministic for a seed (solver
//! timings aside).
//!
//! - [`world`]: geometry, people, clearances.
//! - [`model`]: the base and the localisation.
//! - [`scenario`]: scenario files and the random generator.
//! - [`plot`]: the SVG of a run.
//! - [`method`]: the compared methods (CBF NMPC, distance-constraint NMPC, visual servoing).

pub mod estimation;
pub mod laser;
pub mod method;
pub mod model;
pub mod plot;
pub mod scenario;
pub mod world;

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::control::fork::{
    ForkCommand, ForkConfig, ForkController, ForkGeometry, ForkPlant, ForkPlantParams, ForkState,
    TrolleyLoad,
};
use crate::control::mission::{
    Failure, ForkReport, Mission, MissionConfig, MissionEvent, MissionInput, Stage,
};
use crate::control::planner::{
    CARRIED_TROLLEY_OFFSET, CARRIED_TROLLEY_RADIUS, ObstacleDisc, Planner, PlannerConfig,
    SolveOutcome,
};
use crate::noise::standard_normal;
use crate::perception::lidar::{LidarModel, LidarScene, Obstacle, SimulatedLidar};
use crate::perception::model::{BACK_PLANE_X, wrap_angle};
use crate::perception::plane::{BackPlaneConfig, RansacConfig, Roi, fit_back_plane};
use crate::perception::{
    KeypointNoise, MonoConfig, MonoEstimator, PinholeCamera, PlanarPose, SensorMount,
    SimulatedKeypoints,
};
use estimation::{EstimationConfig, EstimationMetrics, Estimator, LocalizationMode};
use model::{Base, BaseParams, Localization, LocalizationParams};
use scenario::Scenario;
use world::{Contact, FootprintDisc, PERSON_RADIUS, TROLLEY_RADIUS, World};

/// Which keypoint source the simulated camera runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum KeypointMode {
    /// The projected trolley model with pixel noise and occlusion ([`SimulatedKeypoints`]).
    #[default]
    Geometric,
    /// Rendered images through the learned detector and keypoint network (feature `learned`,
    /// the shipped weights).
    Learned,
}

impl std::str::FromStr for KeypointMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "geometric" => Ok(Self::Geometric),
            "learned" => Ok(Self::Learned),
            other => Err(format!(
                "unknown keypoint source `{other}` (geometric or learned)"
            )),
        }
    }
}

/// Simulator settings.
#[derive(Clone, Copy, Debug)]
pub struct SimConfig {
    /// The camera's keypoint source.
    pub keypoints: KeypointMode,
    /// Control period (s).
    pub control_dt: f64,
    /// Physics steps per control period.
    pub substeps: usize,
    /// Range of the 2D laser (m).
    pub laser_range: f64,
    /// Largest camera range at which keypoints are detected (m).
    pub camera_range: f64,
    /// LiDAR rays per frame.
    pub lidar_points: usize,
    /// Planner settings.
    pub planner: PlannerConfig,
    /// Mission settings.
    pub mission: MissionConfig,
    /// Base settings.
    pub base: BaseParams,
    /// Localisation noise.
    pub localization: LocalizationParams,
    /// Where the mission's pose and obstacles come from (truth by default).
    pub localization_mode: LocalizationMode,
    /// The estimation chain of [`LocalizationMode::Amcl`].
    pub estimation: EstimationConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            keypoints: KeypointMode::Geometric,
            control_dt: 0.1,
            substeps: 10,
            laser_range: 8.0,
            camera_range: 16.0,
            lidar_points: 10_000,
            planner: PlannerConfig::default(),
            mission: MissionConfig::default(),
            base: BaseParams::default(),
            localization: LocalizationParams::default(),
            localization_mode: LocalizationMode::Truth,
            estimation: EstimationConfig::default(),
        }
    }
}

/// A simulator set-up error.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The solver settings are invalid.
    #[error("solver settings: {0}")]
    Solver(String),
    /// The fork or filter settings are invalid.
    #[error("settings: {0}")]
    Settings(String),
}

/// One control step of the log.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct LogEntry {
    /// Time (s).
    pub t: f64,
    /// True robot pose.
    pub pose: [f64; 3],
    /// Stage.
    pub stage: &'static str,
    /// Command `(v, w)`.
    pub cmd: [f64; 2],
    /// Clearance to obstacles and people (m).
    pub clearance: f64,
}

/// The metrics of one run (`metrics.json`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Metrics {
    /// Scenario name.
    pub scenario: String,
    /// Seed.
    pub seed: u64,
    /// Whether the mission finished without a collision.
    pub success: bool,
    /// The mission's final stage.
    pub final_stage: String,
    /// Failure reason, if any.
    pub failure: Option<String>,
    /// Mission time (s).
    pub time: f64,
    /// Time per stage (s).
    pub stage_time: BTreeMap<String, f64>,
    /// Physics steps with an overlap with a static obstacle.
    pub collisions_static: usize,
    /// Physics steps with an overlap with a person.
    pub collisions_person: usize,
    /// Smallest clearance to any obstacle or person (m).
    pub min_clearance: f64,
    /// Final docking error at the catch: position (m) and heading (rad), true poses.
    pub docking_error: Option<[f64; 2]>,
    /// Share of the docking time with the trolley's back plane inside the LiDAR's field of view.
    pub fov_kept: f64,
    /// Solver time median, p99, max (ms).
    pub solver_ms: [f64; 3],
    /// Solves per status.
    pub solver_status: BTreeMap<String, usize>,
    /// Dock attempts.
    pub dock_attempts: u32,
    /// Mission events by kind.
    pub events: BTreeMap<String, usize>,
    /// Localisation and tracking figures (AMCL mode only).
    pub estimation: Option<EstimationMetrics>,
}

/// A running simulation.
pub struct Simulation {
    /// The scenario.
    pub scenario: Scenario,
    /// The world.
    pub world: World,
    /// The base.
    pub base: Base,
    /// Settings.
    pub config: SimConfig,
    localization: Localization,
    camera: SimulatedKeypoints,
    #[cfg(feature = "learned")]
    learned: Option<(
        crate::perception::learned::LearnedKeypoints,
        crate::perception::render::Look,
    )>,
    camera_frames: u64,
    mono: MonoEstimator,
    lidar: SimulatedLidar,
    fork: ForkController,
    plant: ForkPlant,
    mission: Mission,
    rng: ChaCha8Rng,
    attached: bool,
    jam_pending: bool,
    dock_started: Option<f64>,
    pushed: bool,
    fork_report: ForkReport,
    /// Control-step log.
    pub log: Vec<LogEntry>,
    /// People's positions per control step.
    pub people_tracks: Vec<Vec<[f64; 2]>>,
    metrics: Metrics,
    solve_times: Vec<f64>,
    dock_ticks: usize,
    fov_ticks: usize,
    estimator: Option<Box<Estimator>>,
    stopped_since: Option<f64>,
    localization_failed: bool,
}

impl std::fmt::Debug for Simulation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Simulation")
            .field("scenario", &self.scenario.name)
            .field("time", &self.world.time)
            .finish_non_exhaustive()
    }
}

impl Simulation {
    /// A simulation of `scenario` with `config`, seeded with `seed`.
    ///
    /// # Errors
    /// Invalid solver, fork or filter settings.
    pub fn new(scenario: &Scenario, config: SimConfig, seed: u64) -> Result<Self, SimError> {
        let world = scenario.world();
        let start = PlanarPose::new(scenario.robot[0], scenario.robot[1], scenario.robot[2]);
        let s = |k: u64| seed.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(k);
        if let Some(g) = config.planner.governor
            && (g.decel > config.base.a_max || g.angular_decel > config.base.alpha_max)
        {
            return Err(SimError::Settings(format!(
                "the governor brakes at {} m/s^2 and {} rad/s^2, more than the base's acceleration limits {} and {}",
                g.decel, g.angular_decel, config.base.a_max, config.base.alpha_max
            )));
        }
        let planner = Planner::new(config.planner).map_err(|e| SimError::Solver(e.to_string()))?;
        let mut rng = ChaCha8Rng::seed_from_u64(s(6));
        // the trolley's reported location: about a metre off
        let hint = PlanarPose::new(
            world.trolley.x + standard_normal(&mut rng),
            world.trolley.y + standard_normal(&mut rng),
            0.0,
        );
        let mission = Mission::new(config.mission, planner, world.return_spot)
            .map_err(|e| SimError::Settings(e.to_string()))?
            .with_hint(hint);
        let fork = ForkController::new(ForkConfig::for_geometry(&ForkGeometry::REFERENCE))
            .map_err(|e| SimError::Settings(e.to_string()))?;
        let lidar_model = LidarModel {
            points_per_frame: config.lidar_points,
            ..LidarModel::REFERENCE
        };
        let people = world.people.len();
        let estimator = match config.localization_mode {
            LocalizationMode::Truth => None,
            LocalizationMode::Amcl => {
                let map = crate::mapping::survey::rasterize(&world, [start.x, start.y], 0.05);
                Some(Box::new(
                    Estimator::new(config.estimation, &map, start, s(7))
                        .map_err(|e| SimError::Settings(e.to_string()))?,
                ))
            }
        };
        #[cfg(feature = "learned")]
        let learned = match config.keypoints {
            KeypointMode::Geometric => None,
            KeypointMode::Learned => {
                let chain = crate::perception::learned::LearnedChain::shipped()
                    .map_err(|e| SimError::Settings(e.to_string()))?;
                // the hall's look (floor, backdrop, light) is fixed for the run
                let look = crate::perception::render::SceneSampler::default()
                    .sample(s(7))
                    .look;
                Some((
                    crate::perception::learned::LearnedKeypoints::new(chain),
                    look,
                ))
            }
        };
        #[cfg(not(feature = "learned"))]
        if config.keypoints == KeypointMode::Learned {
            return Err(SimError::Settings(
                "the learned keypoint source needs the `learned` feature".into(),
            ));
        }
        Ok(Self {
            scenario: scenario.clone(),
            world,
            base: Base::new(config.base, start, s(1)),
            config,
            localization: Localization::new(config.localization, s(2)),
            camera: SimulatedKeypoints::new(
                PinholeCamera::REFERENCE,
                KeypointNoise::default(),
                s(3),
            ),
            #[cfg(feature = "learned")]
            learned,
            camera_frames: 0,
            mono: MonoEstimator::new(
                PinholeCamera::REFERENCE,
                SensorMount::CAMERA,
                MonoConfig::default(),
            ),
            lidar: SimulatedLidar::new(lidar_model, s(4)),
            fork,
            plant: ForkPlant::new(ForkPlantParams::default(), 0.0, s(5)),
            mission,
            rng,
            attached: false,
            jam_pending: scenario.events.fork_jam,
            dock_started: None,
            pushed: false,
            fork_report: ForkReport::default(),
            log: Vec::new(),
            people_tracks: vec![Vec::new(); people],
            metrics: Metrics {
                scenario: scenario.name.clone(),
                seed,
                min_clearance: f64::INFINITY,
                ..Metrics::default()
            },
            solve_times: Vec::new(),
            dock_ticks: 0,
            fov_ticks: 0,
            estimator,
            stopped_since: None,
            localization_failed: false,
        })
    }

    /// The mission's stage.
    #[must_use]
    pub fn stage(&self) -> Stage {
        self.mission.stage()
    }

    /// Whether the run is over (done, failed or out of time).
    #[must_use]
    pub fn finished(&self) -> bool {
        matches!(self.mission.stage(), Stage::Done | Stage::Failed(_))
            || self.localization_failed
            || self.world.time >= self.scenario.duration
    }

    fn footprint(&self) -> Vec<FootprintDisc> {
        let p = self.base.pose;
        let mut f = vec![FootprintDisc {
            centre: [p.x, p.y],
            radius: self.base.params.radius,
        }];
        if self.attached {
            f.push(FootprintDisc {
                centre: [
                    p.x + CARRIED_TROLLEY_OFFSET * p.theta.cos(),
                    p.y + CARRIED_TROLLEY_OFFSET * p.theta.sin(),
                ],
                radius: CARRIED_TROLLEY_RADIUS,
            });
        }
        f
    }

    fn camera_sees(&mut self, loc: &PlanarPose) -> Option<PlanarPose> {
        if self.attached {
            return None;
        }
        let t = self.world.time;
        if let Some([a, b]) = self.scenario.events.camera_blackout
            && (a..=b).contains(&t)
        {
            return None;
        }
        let robot = self.base.pose;
        let rel = robot.inverse().compose(&self.world.trolley);
        let range = rel.x.hypot(rel.y);
        if range > self.config.camera_range {
            return None;
        }
        // a person or an obstacle on the line of sight hides the trolley
        let (cx, cy) = robot.transform_point(SensorMount::CAMERA.x, 0.0);
        let (tx, ty) = (self.world.trolley.x, self.world.trolley.y);
        let blocked_by =
            |px: f64, py: f64, r: f64| segment_distance([cx, cy], [tx, ty], [px, py]) < r;
        if self
            .world
            .people
            .iter()
            .any(|p| blocked_by(p.position[0], p.position[1], PERSON_RADIUS))
            || self
                .world
                .discs
                .iter()
                .any(|d| blocked_by(d.centre[0], d.centre[1], d.radius))
        {
            return None;
        }
        self.camera_frames += 1;
        #[cfg(feature = "learned")]
        if let Some((source, look)) = &mut self.learned {
            use crate::perception::render::{Distractor, Scene};
            let inv = robot.inverse();
            let people = self
                .world
                .people
                .iter()
                .map(|p| {
                    let (x, y) = inv.transform_point(p.position[0], p.position[1]);
                    Distractor::Person {
                        at: [x, y],
                        radius: PERSON_RADIUS,
                        height: 1.75,
                        colour: [0.25, 0.3, 0.45],
                    }
                })
                .collect();
            let scene = Scene::new(
                Some(rel),
                *look,
                people,
                PinholeCamera::REFERENCE,
                SensorMount::CAMERA,
                self.metrics.seed ^ self.camera_frames.wrapping_mul(0x9e37_79b9_7f4a_7c15),
            );
            let frame = source.observe(&scene)?;
            let est = source.chain().estimate(&self.mono, &frame)?;
            return Some(est.in_world(loc));
        }
        let obs = self
            .camera
            .observe(&SensorMount::CAMERA.camera_from_trolley(&rel))?;
        let est = self.mono.estimate(&obs.frame).ok()?;
        Some(est.in_world(loc))
    }

    fn lidar_sees(
        &mut self,
        loc: &PlanarPose,
    ) -> Option<(PlanarPose, crate::perception::EdgeState)> {
        let stage = self.mission.stage();
        if self.attached
            || !matches!(
                stage,
                Stage::Approach | Stage::Dock | Stage::Catch | Stage::BackOff
            )
        {
            return None;
        }
        let prior_world = self.mission.trolley_estimate()?;
        let robot = self.base.pose;
        let mount = self.lidar.model.mount;
        let sensor_on_robot = PlanarPose::new(mount.x, mount.y, mount.yaw);
        let loc_sensor = loc.compose(&sensor_on_robot);
        let prior = loc_sensor.inverse().compose(&prior_world);
        let back = prior.compose(&PlanarPose::new(BACK_PLANE_X, 0.0, 0.0));
        if back.x.hypot(back.y) > 2.2 || back.x < 0.0 {
            return None;
        }
        let inv = robot.inverse();
        let mut obstacles = Vec::new();
        for p in &self.world.people {
            if (p.position[0] - robot.x).hypot(p.position[1] - robot.y) < 5.0 {
                let (x, y) = inv.transform_point(p.position[0], p.position[1]);
                let heading = p.velocity[1].atan2(p.velocity[0]) - robot.theta;
                obstacles.push(Obstacle::Person { x, y, heading });
            }
        }
        for d in &self.world.discs {
            if (d.centre[0] - robot.x).hypot(d.centre[1] - robot.y) < 5.0 {
                let (x, y) = inv.transform_point(d.centre[0], d.centre[1]);
                obstacles.push(Obstacle::Crate {
                    pose: PlanarPose::new(x, y, 0.0),
                    half: [d.radius, d.radius, 1.0],
                });
            }
        }
        for r in &self.world.rects {
            if r.distance(robot.x, robot.y) < 5.0 {
                let (x, y) = inv.transform_point(r.centre[0], r.centre[1]);
                obstacles.push(Obstacle::Crate {
                    pose: PlanarPose::new(x, y, r.yaw - robot.theta),
                    half: [r.half[0], r.half[1], 1.2],
                });
            }
        }
        let scene = LidarScene {
            trolley: Some(inv.compose(&self.world.trolley)),
            obstacles,
            floor: true,
        };
        let cloud = self.lidar.scan(&scene);
        let model = self.lidar.model;
        let config = BackPlaneConfig {
            roi: Some(Roi::around(&prior, model.mount.z, 0.35)),
            prior: Some(prior),
            ransac: RansacConfig {
                seed: rand::Rng::random(&mut self.rng),
                ..RansacConfig::default()
            },
            sensor_height: model.mount.z,
            half_fov: model.half_fov(),
            ..BackPlaneConfig::default()
        };
        let est = fit_back_plane(&cloud, &config).ok()?;
        Some((loc_sensor.compose(&est.trolley), est.edges))
    }

    fn laser(&mut self) -> Vec<ObstacleDisc> {
        let robot = self.base.pose;
        let range = self.config.laser_range;
        let mut out = Vec::new();
        let noise = 0.01;
        let mut jitter = || noise * standard_normal(&mut self.rng);
        for d in &self.world.discs {
            if (d.centre[0] - robot.x).hypot(d.centre[1] - robot.y) - d.radius < range {
                out.push(ObstacleDisc {
                    centre: [d.centre[0] + jitter(), d.centre[1] + jitter()],
                    radius: d.radius,
                    velocity: [0.0, 0.0],
                });
            }
        }
        // the nearest points of walls and counters, to the robot and to a carried trolley
        let mut from = vec![[robot.x, robot.y]];
        if self.attached {
            from.push([
                robot.x + CARRIED_TROLLEY_OFFSET * robot.theta.cos(),
                robot.y + CARRIED_TROLLEY_OFFSET * robot.theta.sin(),
            ]);
        }
        for r in &self.world.rects {
            if r.distance(robot.x, robot.y) < range {
                let mut seen: Vec<[f64; 2]> = Vec::new();
                for f in &from {
                    let n = r.nearest_point(f[0], f[1]);
                    if seen.iter().all(|s| (s[0] - n[0]).hypot(s[1] - n[1]) > 0.1) {
                        seen.push(n);
                        out.push(ObstacleDisc {
                            centre: [n[0] + jitter(), n[1] + jitter()],
                            radius: 0.02,
                            velocity: [0.0, 0.0],
                        });
                    }
                }
            }
        }
        for p in &self.world.people {
            if (p.position[0] - robot.x).hypot(p.position[1] - robot.y) < range {
                out.push(ObstacleDisc {
                    centre: [p.position[0] + jitter(), p.position[1] + jitter()],
                    radius: PERSON_RADIUS,
                    velocity: p.velocity,
                });
            }
        }
        if !self.attached && matches!(self.mission.stage(), Stage::Search | Stage::Approach) {
            let t = self.world.trolley;
            out.push(ObstacleDisc {
                centre: [t.x, t.y],
                radius: TROLLEY_RADIUS,
                velocity: [0.0, 0.0],
            });
        }
        out
    }

    /// One control step (sensing, mission, planner) and its physics steps.
    pub fn step(&mut self) {
        let dt = self.config.control_dt;
        let t = self.world.time;
        let (loc, obstacles) = match self.estimator.as_mut() {
            None => {
                let loc = self.localization.read(&self.base.pose, dt);
                (loc, self.laser())
            }
            Some(e) => {
                let trolley = self.mission.trolley_estimate();
                let s = e.sense(
                    &self.world,
                    &self.base.pose,
                    t,
                    self.attached,
                    trolley,
                    self.mission.stage(),
                );
                if s.stop {
                    self.stopped_step(t, dt);
                    return;
                }
                self.stopped_since = None;
                (s.pose, s.obstacles)
            }
        };
        let camera = self.camera_sees(&loc);
        let lidar = self.lidar_sees(&loc);
        let input = MissionInput {
            t,
            pose: loc,
            speed: self.base.v,
            turn_rate: self.base.w,
            camera,
            lidar,
            fork: self.fork_report,
            obstacles: &obstacles,
        };
        let before = self.mission.stage();
        let out = self.mission.step(&input);
        if out.speed_capped {
            *self
                .metrics
                .events
                .entry("SpeedCapped".to_owned())
                .or_default() += 1;
        }
        if let Some(plan) = out.plan {
            self.solve_times.push(plan.solve_time);
            *self
                .metrics
                .solver_status
                .entry(if plan.fallback {
                    format!("Failed({})", plan.detail)
                } else {
                    format!("{:?}", plan.status)
                })
                .or_default() += 1;
        }
        if let Some(ev) = out.event {
            let key = match ev {
                MissionEvent::Entered(_) => None,
                other => Some(format!("{other:?}")),
            };
            if let Some(k) = key {
                *self.metrics.events.entry(k).or_default() += 1;
            }
        }
        self.on_stage_change(before, out.stage);
        if let Some(cmd) = out.fork {
            if cmd == ForkCommand::Lift && self.jam_pending {
                self.jam_pending = false;
                self.plant.jam_at = Some(self.plant.time() + 0.3);
            }
            if cmd == ForkCommand::Reset {
                self.plant.jam_at = None;
            }
            let _ = self.fork.command(cmd);
            if cmd == ForkCommand::Reset {
                let _ = self.fork.command(ForkCommand::Lower);
            }
        }
        *self
            .metrics
            .stage_time
            .entry(out.stage.name().to_owned())
            .or_default() += dt;
        if out.stage == Stage::Dock {
            self.dock_ticks += 1;
            if self.trolley_in_fov() {
                self.fov_ticks += 1;
            }
            self.maybe_push(t);
        }
        self.physics(out.cmd, dt);
        let (clearance, _) = self.world.clearance(&self.footprint());
        let p = self.base.pose;
        self.log.push(LogEntry {
            t,
            pose: [p.x, p.y, p.theta],
            stage: out.stage.name(),
            cmd: out.cmd,
            clearance,
        });
        for (track, person) in self.people_tracks.iter_mut().zip(&self.world.people) {
            track.push(person.position);
        }
    }

    /// A control step with the localisation lost or the scanner blind: the mission is held and
    /// the base brakes; the run fails when it lasts too long.
    fn stopped_step(&mut self, t: f64, dt: f64) {
        let since = *self.stopped_since.get_or_insert(t);
        if t - since >= self.config.estimation.lost_timeout {
            self.localization_failed = true;
        }
        *self
            .metrics
            .events
            .entry("LocalizationLost".to_owned())
            .or_default() += 1;
        self.physics([0.0, 0.0], dt);
        let (clearance, _) = self.world.clearance(&self.footprint());
        let p = self.base.pose;
        self.log.push(LogEntry {
            t,
            pose: [p.x, p.y, p.theta],
            stage: "stopped",
            cmd: [0.0, 0.0],
            clearance,
        });
        for (track, person) in self.people_tracks.iter_mut().zip(&self.world.people) {
            track.push(person.position);
        }
    }

    /// Makes AMCL forget the pose (particles uniform over the map: global localisation, as
    /// after a kidnapping). No effect in the truth mode.
    pub fn reset_localization(&mut self) {
        if let Some(e) = self.estimator.as_mut() {
            e.reset_global();
        }
    }

    fn on_stage_change(&mut self, before: Stage, after: Stage) {
        if before == after {
            return;
        }
        match after {
            Stage::Dock => self.dock_started = Some(self.world.time),
            Stage::Catch => {
                // the true docking error decides whether the fork meets the trolley's frame
                let catch = self.world.trolley.compose(&PlanarPose::new(
                    -self.config.mission.catch_offset,
                    0.0,
                    0.0,
                ));
                let rel = catch.inverse().compose(&self.base.pose);
                let pos = rel.x.hypot(rel.y);
                let yaw = wrap_angle(rel.theta).abs();
                self.metrics.docking_error = Some([pos, yaw]);
                let fits = rel.x.abs() < 0.05 && rel.y.abs() < 0.04 && yaw < 0.08;
                self.plant.load = fits.then_some(TrolleyLoad {
                    mass: 32.0,
                    contact_angle: 0.25,
                    share: 0.5,
                    lever: 0.3,
                });
            }
            _ => {}
        }
    }

    fn maybe_push(&mut self, t: f64) {
        if self.pushed {
            return;
        }
        if let (Some(push), Some(t0)) = (self.scenario.events.push_trolley, self.dock_started)
            && t - t0 >= push.after_dock
        {
            self.pushed = true;
            self.world.trolley = self
                .world
                .trolley
                .compose(&PlanarPose::new(push.by[0], push.by[1], push.by[2]));
        }
    }

    fn trolley_in_fov(&self) -> bool {
        let mount = self.lidar.model.mount;
        let sensor = self
            .base
            .pose
            .compose(&PlanarPose::new(mount.x, mount.y, mount.yaw));
        let back = self
            .world
            .trolley
            .compose(&PlanarPose::new(BACK_PLANE_X, 0.0, 0.0));
        let (x, y) = sensor.inverse().transform_point(back.x, back.y);
        x > 0.0 && y.atan2(x).abs() <= self.lidar.model.half_fov()
    }

    fn physics(&mut self, cmd: [f64; 2], dt: f64) {
        let n = self.config.substeps.max(1);
        let h = dt / n as f64;
        let fork_dt = self.fork.config().dt;
        let fork_steps = ((h / fork_dt).round() as usize).max(1);
        let mut report = ForkReport::default();
        for _ in 0..n {
            self.base.step(
                if self.attached || !matches!(self.mission.stage(), Stage::Catch | Stage::Release) {
                    cmd
                } else {
                    [0.0, 0.0]
                },
                h,
            );
            for _ in 0..fork_steps {
                match self.fork.step(self.plant.read_encoder()) {
                    Ok(out) => {
                        self.plant.step(out.voltage, fork_dt);
                        if out.event.is_some() {
                            report.event = out.event;
                        }
                    }
                    Err(f) => {
                        self.plant.step(0.0, fork_dt);
                        report.fault = Some(f);
                    }
                }
            }
            if let ForkState::Faulted(f) = self.fork.state() {
                report.fault = Some(f);
            }
            self.attached = self.plant.load.is_some() && self.plant.load_taken();
            if self.attached {
                self.world.trolley =
                    self.base
                        .pose
                        .compose(&PlanarPose::new(CARRIED_TROLLEY_OFFSET, 0.0, 0.0));
            } else if self.plant.load.is_some() && self.mission.stage() == Stage::Done {
                self.plant.load = None;
            }
            let footprint = self.footprint();
            self.world.step(h, &footprint);
            let (c, contact) = self.world.clearance(&footprint);
            self.metrics.min_clearance = self.metrics.min_clearance.min(c);
            if c < 0.0 {
                match contact {
                    Contact::Person => self.metrics.collisions_person += 1,
                    Contact::Static | Contact::None => self.metrics.collisions_static += 1,
                }
            }
        }
        self.fork_report = report;
    }

    /// Runs to the end; `progress` is called after every control step with the time.
    pub fn run(&mut self, mut progress: impl FnMut(f64)) -> Metrics {
        while !self.finished() {
            self.step();
            progress(self.world.time);
        }
        self.metrics()
    }

    /// The metrics so far.
    #[must_use]
    pub fn metrics(&self) -> Metrics {
        let mut m = self.metrics.clone();
        let stage = self.mission.stage();
        m.final_stage = stage.name().to_owned();
        m.failure = match stage {
            Stage::Failed(f) => Some(format!("{f:?}")),
            Stage::Done => None,
            _ if self.localization_failed => Some("LocalizationLost".to_owned()),
            _ if self.world.time >= self.scenario.duration => Some("Timeout".to_owned()),
            _ => None,
        };
        m.time = self.world.time;
        m.success = stage == Stage::Done && m.collisions_static + m.collisions_person == 0;
        m.dock_attempts = self.mission.dock_attempts();
        m.estimation = self.estimator.as_ref().map(|e| e.metrics());
        m.fov_kept = if self.dock_ticks > 0 {
            self.fov_ticks as f64 / self.dock_ticks as f64
        } else {
            f64::NAN
        };
        let mut times: Vec<f64> = self.solve_times.iter().map(|t| t * 1e3).collect();
        m.solver_ms = [
            crate::solve::median(&mut times),
            crate::solve::quantile(&mut times, 0.99),
            crate::solve::quantile(&mut times, 1.0),
        ];
        m
    }

    /// All solve times so far (s).
    #[must_use]
    pub fn solve_times(&self) -> &[f64] {
        &self.solve_times
    }
}

/// Whether a run failed with `failure`.
#[must_use]
pub fn failed_with(m: &Metrics, failure: Failure) -> bool {
    m.failure.as_deref() == Some(format!("{failure:?}").as_str())
}

/// Distance from `p` to the segment `a`-`b`.
fn segment_distance(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let s = if l2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - a[0] - s * dx).hypot(p[1] - a[1] - s * dy)
}

/// Whether `outcome` counts as a solver failure.
#[must_use]
pub fn is_failure(outcome: SolveOutcome) -> bool {
    outcome == SolveOutcome::Failed
}

#[cfg(test)]
mod keypoint_mode_tests {
    use super::KeypointMode;

    #[test]
    fn keypoint_sources_parse_and_unknown_ones_are_rejected() {
        assert_eq!(
            "geometric".parse::<KeypointMode>(),
            Ok(KeypointMode::Geometric)
        );
        assert_eq!("learned".parse::<KeypointMode>(), Ok(KeypointMode::Learned));
        let err = "neural".parse::<KeypointMode>().unwrap_err();
        assert!(err.contains("geometric or learned"), "{err}");
    }
}
