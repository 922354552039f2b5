//! The evaluations behind `trolley eval-perception` and `trolley eval-fork`: simulated sensors
//! over random trolley poses, error statistics per range bin, time per estimate, and randomised
//! fork trials. Deterministic for a seed.

use std::time::Instant;

use nalgebra::{Isometry3, Point3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use serde_json::{Value, json};

use crate::control::fork::{
    ForkCommand, ForkConfig, ForkController, ForkEvent, ForkFault, ForkGeometry, ForkTarget,
    randomized_plant, run_lift_trial,
};
use crate::noise::{standard_normal, uniform};
use crate::perception::camera::{
    KeypointNoise, PinholeCamera, SimulatedKeypoints, SimulatedObservation,
};
use crate::perception::epnp::{LmConfig, RobustPnpConfig, epnp, solve_pnp, solve_pnp_robust};
use crate::perception::lidar::{LidarModel, SimulatedLidar, cluttered_scene};
use crate::perception::model::{
    BACK_PLANE_X, KEYPOINT_COUNT, PlanarPose, SensorMount, trolley_keypoints,
};
use crate::perception::mono::{MonoConfig, MonoEstimator};
use crate::perception::plane::{BackPlaneConfig, EdgeState, Roi, fit_back_plane};

/// A position error above this (m), or above [`GROSS_POSITION_SHARE`] of the range, is a gross
/// failure.
pub const GROSS_POSITION: f64 = 0.25;
/// See [`GROSS_POSITION`]: at 8 m the depth noise alone has a standard deviation of about 0.1 m.
pub const GROSS_POSITION_SHARE: f64 = 0.05;
/// A yaw error above this (rad) is a gross failure.
pub const GROSS_YAW: f64 = 0.25;

/// Whether a position / yaw error at `range` is a gross failure.
#[must_use]
pub fn is_gross(range: f64, pos: f64, yaw: f64) -> bool {
    pos > GROSS_POSITION.max(GROSS_POSITION_SHARE * range) || yaw > GROSS_YAW
}

/// Settings of the perception evaluation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PerceptionEvalOptions {
    /// Seed.
    pub seed: u64,
    /// Trials per scenario.
    pub trials: usize,
    /// Keypoint noise (px).
    pub sigma_px: f64,
    /// Share of frames with one outlier keypoint in the outlier scenario.
    pub outlier_rate: f64,
    /// LiDAR trials.
    pub lidar_trials: usize,
}

/// Error statistics of one range bin.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BinStats {
    /// Range bin `[lo, hi)` (m).
    pub range: [f64; 2],
    /// Trials in the bin.
    pub trials: usize,
    /// Trials with no estimate (error returned).
    pub failures: usize,
    /// Estimates with a gross error.
    pub gross: usize,
    /// Mean position error (m) over the estimates.
    pub mean_pos: f64,
    /// Variance of the position error (m^2).
    pub var_pos: f64,
    /// Mean yaw error (rad).
    pub mean_yaw: f64,
    /// Variance of the yaw error (rad^2).
    pub var_yaw: f64,
    /// 95th percentile of the position error (m).
    pub p95_pos: f64,
    /// Largest position error (m).
    pub max_pos: f64,
}

impl BinStats {
    fn from_samples(
        range: [f64; 2],
        trials: usize,
        failures: usize,
        samples: &[(f64, f64, f64)],
    ) -> Self {
        let pos: Vec<f64> = samples.iter().map(|s| s.1).collect();
        let yaw: Vec<f64> = samples.iter().map(|s| s.2).collect();
        let n = pos.len().max(1) as f64;
        let mean_pos = pos.iter().sum::<f64>() / n;
        let mean_yaw = yaw.iter().sum::<f64>() / n;
        let var_pos = pos.iter().map(|e| (e - mean_pos).powi(2)).sum::<f64>() / n;
        let var_yaw = yaw.iter().map(|e| (e - mean_yaw).powi(2)).sum::<f64>() / n;
        let mut sorted = pos.clone();
        sorted.sort_by(f64::total_cmp);
        let p95_pos = sorted
            .get(((sorted.len() as f64 * 0.95) as usize).min(sorted.len().saturating_sub(1)))
            .copied()
            .unwrap_or(0.0);
        let gross = samples
            .iter()
            .filter(|(r, p, y)| is_gross(*r, *p, *y))
            .count();
        Self {
            range,
            trials,
            failures,
            gross,
            mean_pos,
            var_pos,
            mean_yaw,
            var_yaw,
            p95_pos,
            max_pos: sorted.last().copied().unwrap_or(0.0),
        }
    }
}

/// One estimator's results in one scenario.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EstimatorStats {
    /// Estimator name.
    pub name: String,
    /// All trials.
    pub overall: BinStats,
    /// Per range bin.
    pub bins: Vec<BinStats>,
    /// Mean wall time per estimate (microseconds).
    pub mean_time_us: f64,
    /// Mean CPU time of the thread per estimate (microseconds; 0 where not measured): on a
    /// shared machine the wall time also counts the time other processes had the core.
    pub mean_cpu_us: f64,
}

#[derive(Default)]
struct Collector {
    samples: Vec<(f64, Option<(f64, f64)>)>,
    time_s: f64,
    cpu_s: f64,
    calls: usize,
}

impl Collector {
    fn finish(&self, name: &str, edges: &[f64]) -> EstimatorStats {
        let stats = |lo: f64, hi: f64| {
            let inside: Vec<&(f64, Option<(f64, f64)>)> = self
                .samples
                .iter()
                .filter(|(r, _)| *r >= lo && (*r < hi || hi == edges[edges.len() - 1] && *r <= hi))
                .collect();
            let failures = inside.iter().filter(|(_, e)| e.is_none()).count();
            let samples: Vec<(f64, f64, f64)> = inside
                .iter()
                .filter_map(|(r, e)| e.map(|(p, y)| (*r, p, y)))
                .collect();
            BinStats::from_samples([lo, hi], inside.len(), failures, &samples)
        };
        EstimatorStats {
            name: name.to_string(),
            overall: stats(edges[0], edges[edges.len() - 1]),
            bins: edges.windows(2).map(|w| stats(w[0], w[1])).collect(),
            mean_time_us: 1e6 * self.time_s / self.calls.max(1) as f64,
            mean_cpu_us: 1e6 * self.cpu_s / self.calls.max(1) as f64,
        }
    }
}

/// One monocular scenario.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MonoScenario {
    /// Description.
    pub name: String,
    /// Share of frames with an outlier.
    pub outlier_rate: f64,
    /// Frames with fewer than 4 usable keypoints (no estimator can run).
    pub too_few_keypoints: usize,
    /// Frames with exactly 4 / 5 / 6 keypoints.
    pub keypoint_counts: [usize; 3],
    /// Per estimator.
    pub estimators: Vec<EstimatorStats>,
}

/// The LiDAR scenario.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LidarScenario {
    /// Centre and yaw errors of the back-plane estimator.
    pub estimator: EstimatorStats,
    /// Shares of frames by edges seen: both, one, neither.
    pub edges: [usize; 3],
    /// The same statistics over frames with both edges seen.
    pub both_edges: BinStats,
    /// Mean points per frame and in the ROI.
    pub mean_points: [f64; 2],
}

/// The docking-sequence scenario: the robot drives from 2 m to the catch pose (0.3 m) while the
/// LiDAR estimate is tracked by the [`PoseFilter`] with odometry between frames.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DockingScenario {
    /// Sequences run.
    pub sequences: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Error of the tracked estimate (sensor frame) per frame, by range.
    pub tracked: EstimatorStats,
    /// Error of the tracked estimate at the catch pose (last frame).
    pub at_catch: BinStats,
}

/// The whole perception report.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PerceptionReport {
    /// Options used.
    pub options: PerceptionEvalOptions,
    /// No outliers; with outliers.
    pub mono: Vec<MonoScenario>,
    /// LiDAR docking range, single frames.
    pub lidar: LidarScenario,
    /// LiDAR docking sequences with tracking.
    pub docking: DockingScenario,
}

/// A mono case for the `--dump` file.
#[derive(Clone, Debug, PartialEq)]
pub struct DumpCase {
    /// Scenario name.
    pub scenario: String,
    /// Noise.
    pub sigma_px: f64,
    /// The observation.
    pub observation: SimulatedObservation,
    /// True trolley-to-camera pose.
    pub truth: Isometry3<f64>,
    /// Our final estimate (robust EPnP + LM + floor).
    pub estimate: Option<Isometry3<f64>>,
    /// Our 6-DoF EPnP + LM estimate on all keypoints.
    pub estimate_epnp_lm: Option<Isometry3<f64>>,
}

const MONO_BINS: [f64; 6] = [3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
const LIDAR_BINS: [f64; 5] = [0.3, 0.5, 1.0, 1.5, 2.0];

/// Position (m, between trolley origins) and yaw (rad, about the floor normal) errors.
fn pose_errors(mount: &SensorMount, truth: &Isometry3<f64>, est: &Isometry3<f64>) -> (f64, f64) {
    let pos = (truth.translation.vector - est.translation.vector).norm();
    let yaw = mount
        .trolley_in_robot(truth)
        .heading_error(&mount.trolley_in_robot(est));
    (pos, yaw)
}

/// A random monocular case: trolley 3-8 m from the camera, bearing within ±25 deg, any yaw.
fn random_trolley(rng: &mut ChaCha8Rng, mount: &SensorMount) -> (PlanarPose, f64) {
    let range = uniform(rng, 3.0, 8.0);
    let bearing = uniform(rng, -25f64.to_radians(), 25f64.to_radians());
    let yaw = uniform(rng, -std::f64::consts::PI, std::f64::consts::PI);
    let (s, c) = (bearing + mount.yaw).sin_cos();
    (
        PlanarPose::new(mount.x + range * c, mount.y + range * s, yaw),
        range,
    )
}

/// CPU time of the calling thread (ns) from `/proc/thread-self/schedstat`, when available.
fn thread_cpu_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

/// Wall and CPU time of a batch of calls.
struct BatchTimer {
    wall: Instant,
    cpu: Option<u64>,
}

impl BatchTimer {
    fn start() -> Self {
        let cpu = thread_cpu_ns();
        Self {
            wall: Instant::now(),
            cpu,
        }
    }

    fn stop(self, c: &mut Collector, calls: usize) {
        c.time_s += self.wall.elapsed().as_secs_f64();
        if let (Some(a), Some(b)) = (self.cpu, thread_cpu_ns()) {
            c.cpu_s += b.saturating_sub(a) as f64 * 1e-9;
        }
        c.calls += calls;
    }
}

fn timed<T>(c: &mut Collector, f: impl FnOnce() -> T) -> T {
    let start = Instant::now();
    let out = f();
    c.time_s += start.elapsed().as_secs_f64();
    c.calls += 1;
    out
}

fn mono_scenario(
    opts: &PerceptionEvalOptions,
    outlier_rate: f64,
    seed: u64,
    dump: &mut Vec<DumpCase>,
) -> MonoScenario {
    let camera = PinholeCamera::REFERENCE;
    let mount = SensorMount::CAMERA;
    let noise = KeypointNoise {
        sigma_px: opts.sigma_px,
        outlier_frame_rate: outlier_rate,
        ..KeypointNoise::default()
    };
    let mut sim = SimulatedKeypoints::new(camera, noise, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(17));
    let robust = RobustPnpConfig {
        inlier_threshold_px: 4.0 * opts.sigma_px.max(0.5),
        ..RobustPnpConfig::default()
    };
    let full = MonoEstimator::new(
        camera,
        mount,
        MonoConfig {
            robust,
            pixel_sigma: opts.sigma_px.max(0.125),
            ..MonoConfig::default()
        },
    );
    let lm = LmConfig::default();
    let names = [
        "EPnP",
        "EPnP + LM",
        "robust EPnP + LM",
        "robust EPnP + LM + floor (pipeline)",
    ];
    let mut cols: Vec<Collector> = names.iter().map(|_| Collector::default()).collect();
    let model = trolley_keypoints();
    let mut too_few = 0;
    let mut counts = [0usize; 3];
    let name = if outlier_rate > 0.0 {
        format!(
            "sigma {} px, 1 outlier in {:.0} % of frames",
            opts.sigma_px,
            100.0 * outlier_rate
        )
    } else {
        format!("sigma {} px, no outliers", opts.sigma_px)
    };
    struct Case {
        range: f64,
        truth: Isometry3<f64>,
        obs: SimulatedObservation,
        object: Vec<Point3<f64>>,
        image: Vec<[f64; 2]>,
    }
    let mut cases: Vec<Case> = Vec::with_capacity(opts.trials);
    for _ in 0..opts.trials {
        let (trolley, range) = random_trolley(&mut rng, &mount);
        let truth = mount.camera_from_trolley(&trolley);
        let Some(obs) = sim.observe(&truth) else {
            too_few += 1;
            for c in &mut cols {
                c.samples.push((range, None));
            }
            continue;
        };
        let (object, image): (Vec<Point3<f64>>, Vec<[f64; 2]>) = (0..KEYPOINT_COUNT)
            .filter_map(|i| {
                obs.frame.keypoints[i]
                    .filter(|k| k.confidence >= 0.3)
                    .map(|k| (model[i], k.uv))
            })
            .unzip();
        match object.len() {
            0..=3 => too_few += 1,
            4 => counts[0] += 1,
            5 => counts[1] += 1,
            _ => counts[2] += 1,
        }
        cases.push(Case {
            range,
            truth,
            obs,
            object,
            image,
        });
    }
    // each estimator over all cases in one batch (wall and CPU time of the batch)
    let mut results: Vec<Vec<Option<Isometry3<f64>>>> = Vec::with_capacity(4);
    for (k, col) in cols.iter_mut().enumerate() {
        let timer = BatchTimer::start();
        let out: Vec<Option<Isometry3<f64>>> = cases
            .iter()
            .map(|c| match k {
                0 => epnp(&c.object, &c.image, &camera).ok().map(|s| s.pose),
                1 => solve_pnp(&c.object, &c.image, &camera, &lm)
                    .ok()
                    .map(|s| s.pose),
                2 => solve_pnp_robust(&c.object, &c.image, &camera, &robust)
                    .ok()
                    .map(|s| s.solution.pose),
                _ => full
                    .estimate(&c.obs.frame)
                    .ok()
                    .map(|e| e.camera_from_trolley),
            })
            .collect();
        timer.stop(col, cases.len());
        results.push(out);
    }
    for (i, c) in cases.iter().enumerate() {
        for (col, res) in cols.iter_mut().zip(&results) {
            col.samples
                .push((c.range, res[i].map(|p| pose_errors(&mount, &c.truth, &p))));
        }
        dump.push(DumpCase {
            scenario: name.clone(),
            sigma_px: opts.sigma_px,
            observation: c.obs,
            truth: c.truth,
            estimate: results[3][i],
            estimate_epnp_lm: results[1][i],
        });
    }
    MonoScenario {
        name,
        outlier_rate,
        too_few_keypoints: too_few,
        keypoint_counts: counts,
        estimators: cols
            .iter()
            .zip(names)
            .map(|(c, n)| c.finish(n, &MONO_BINS))
            .collect(),
    }
}

fn lidar_scenario(opts: &PerceptionEvalOptions, seed: u64) -> LidarScenario {
    let model = LidarModel::REFERENCE;
    let mount = model.mount;
    let mut lidar = SimulatedLidar::new(model, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(99));
    let mut col = Collector::default();
    let mut both = Collector::default();
    let mut edges = [0usize; 3];
    let (mut points, mut roi_points) = (0usize, 0usize);
    for _ in 0..opts.lidar_trials {
        // back-plane centre 0.3-2 m ahead of the sensor, +-10 cm aside, yaw +-0.35 rad
        let range = uniform(&mut rng, 0.3, 2.0);
        let lateral = uniform(&mut rng, -0.1, 0.1);
        let yaw = uniform(&mut rng, -0.35, 0.35);
        let centre_s = (range, lateral);
        let trolley_s = PlanarPose::new(
            centre_s.0 - BACK_PLANE_X * yaw.cos(),
            centre_s.1 - BACK_PLANE_X * yaw.sin(),
            yaw,
        );
        let sensor = PlanarPose::new(mount.x, mount.y, mount.yaw);
        let trolley_r = sensor.compose(&trolley_s);
        let scene = cluttered_scene(trolley_r, &mut rng);
        // the prior from the approach stage: about 10 cm, 0.05 rad off
        let prior = PlanarPose::new(
            trolley_s.x + 0.1 * standard_normal(&mut rng),
            trolley_s.y + 0.1 * standard_normal(&mut rng),
            trolley_s.theta + 0.05 * standard_normal(&mut rng),
        );
        let cloud = lidar.scan(&scene);
        points += cloud.len();
        let config = BackPlaneConfig {
            roi: Some(Roi::around(&prior, mount.z, 0.35)),
            prior: Some(prior),
            ransac: crate::perception::plane::RansacConfig {
                seed: rng.random(),
                ..Default::default()
            },
            sensor_height: mount.z,
            half_fov: model.half_fov(),
            ..BackPlaneConfig::default()
        };
        let est = timed(&mut col, || fit_back_plane(&cloud, &config));
        let err = est.as_ref().ok().map(|e| {
            roi_points += e.roi_points;
            let pos = (e.centre[0] - centre_s.0).hypot(e.centre[1] - centre_s.1);
            (pos, e.trolley.heading_error(&trolley_s))
        });
        if let Ok(e) = &est {
            match e.edges {
                EdgeState::Both => {
                    edges[0] += 1;
                    both.samples.push((range, err));
                }
                EdgeState::LeftOnly | EdgeState::RightOnly => edges[1] += 1,
                EdgeState::Neither => edges[2] += 1,
            }
        }
        col.samples.push((range, err));
    }
    let n = opts.lidar_trials.max(1) as f64;
    LidarScenario {
        estimator: col.finish("RANSAC plane + LS refit + edges", &LIDAR_BINS),
        edges,
        both_edges: both.finish("both edges", &LIDAR_BINS).overall,
        mean_points: [points as f64 / n, roi_points as f64 / n],
    }
}

/// One LiDAR fit for a trolley expected at `prior` (sensor frame).
fn lidar_fit(
    lidar: &mut SimulatedLidar,
    scene: &crate::perception::lidar::LidarScene,
    prior: &PlanarPose,
    seed: u64,
) -> Result<crate::perception::plane::BackPlaneEstimate, crate::perception::plane::PlaneError> {
    let model = lidar.model;
    let cloud = lidar.scan(scene);
    let config = BackPlaneConfig {
        roi: Some(Roi::around(prior, model.mount.z, 0.35)),
        prior: Some(*prior),
        ransac: crate::perception::plane::RansacConfig {
            seed,
            ..Default::default()
        },
        sensor_height: model.mount.z,
        half_fov: model.half_fov(),
        ..BackPlaneConfig::default()
    };
    fit_back_plane(&cloud, &config)
}

fn docking_scenario(opts: &PerceptionEvalOptions, seed: u64) -> DockingScenario {
    use crate::perception::filter::{FilterConfig, PoseFilter, PoseMeasurement};
    let model = LidarModel::REFERENCE;
    let mount = model.mount;
    let sensor_on_robot = PlanarPose::new(mount.x, mount.y, mount.yaw);
    let mut lidar = SimulatedLidar::new(model, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(5));
    let frames = 30;
    let sequences = (opts.lidar_trials / 10).max(1);
    let mut tracked = Collector::default();
    let mut at_catch = Collector::default();
    for _ in 0..sequences {
        // the trolley in the world; the robot starts with the sensor 2 m behind its back plane
        let trolley = PlanarPose::new(0.0, 0.0, uniform(&mut rng, -3.1, 3.1));
        let back = trolley.compose(&PlanarPose::new(BACK_PLANE_X, 0.0, 0.0));
        let start_sensor = back.compose(&PlanarPose::new(
            -2.0,
            uniform(&mut rng, -0.1, 0.1),
            uniform(&mut rng, -0.3, 0.3),
        ));
        let end_sensor = back.compose(&PlanarPose::new(
            -0.3,
            uniform(&mut rng, -0.01, 0.01),
            uniform(&mut rng, -0.02, 0.02),
        ));
        // clutter laid out as seen from the start pose, then put in the world
        let start_robot = start_sensor.compose(&sensor_on_robot.inverse());
        let seen = cluttered_scene(start_robot.inverse().compose(&trolley), &mut rng);
        let back_to_world = start_robot.inverse();
        let obstacles: Vec<crate::perception::lidar::Obstacle> = seen
            .obstacles
            .iter()
            .map(|o| relative_obstacle(o, &back_to_world))
            .collect();
        let mut filter = match PoseFilter::new(FilterConfig::default()) {
            Ok(f) => f,
            Err(_) => {
                return DockingScenario {
                    sequences: 0,
                    frames,
                    tracked: tracked.finish("", &LIDAR_BINS),
                    at_catch: at_catch.finish("", &LIDAR_BINS).overall,
                };
            }
        };
        // odometry: the robot's own idea of its pose, drifting 1 % of the distance and 0.005 rad/m
        let mut true_robot = start_sensor.compose(&sensor_on_robot.inverse());
        let mut odom_robot = true_robot;
        // the first prior comes from the approach stage: about 10 cm and 0.05 rad off
        let mut prior_world = PlanarPose::new(
            trolley.x + 0.1 * standard_normal(&mut rng),
            trolley.y + 0.1 * standard_normal(&mut rng),
            trolley.theta + 0.05 * standard_normal(&mut rng),
        );
        for k in 0..frames {
            let f = k as f64 / (frames - 1) as f64;
            let target_sensor = PlanarPose::new(
                start_sensor.x + f * (end_sensor.x - start_sensor.x),
                start_sensor.y + f * (end_sensor.y - start_sensor.y),
                start_sensor.theta
                    + f * crate::perception::model::wrap_angle(
                        end_sensor.theta - start_sensor.theta,
                    ),
            );
            let next_robot = target_sensor.compose(&sensor_on_robot.inverse());
            if k > 0 {
                let step = true_robot.inverse().compose(&next_robot);
                let dist = step.x.hypot(step.y);
                let noisy = PlanarPose::new(
                    step.x * (1.0 + 0.01 * standard_normal(&mut rng)),
                    step.y * (1.0 + 0.01 * standard_normal(&mut rng)),
                    step.theta + 0.005 * dist * standard_normal(&mut rng),
                );
                odom_robot = odom_robot.compose(&noisy);
            }
            true_robot = next_robot;
            let odom_sensor = odom_robot.compose(&sensor_on_robot);
            let true_sensor = true_robot.compose(&sensor_on_robot);
            // scene in the robot frame for the simulator
            let scene_robot = crate::perception::lidar::LidarScene {
                trolley: Some(true_robot.inverse().compose(&trolley)),
                obstacles: obstacles
                    .iter()
                    .map(|o| relative_obstacle(o, &true_robot))
                    .collect(),
                floor: true,
            };
            let prior_sensor = odom_sensor.inverse().compose(&prior_world);
            let fit = lidar_fit(&mut lidar, &scene_robot, &prior_sensor, rng.random());
            let t = 0.1 * k as f64;
            let measurement = fit.ok().and_then(|e| {
                let sigma_pos = match e.edges {
                    EdgeState::Both => 0.003,
                    EdgeState::LeftOnly | EdgeState::RightOnly => 0.006,
                    EdgeState::Neither => return None,
                };
                Some(PoseMeasurement {
                    pose: odom_sensor.compose(&e.trolley),
                    sigma_pos,
                    sigma_yaw: 0.006,
                })
            });
            let _ = filter.update(t, measurement.as_ref());
            if let Some(est) = filter.estimate() {
                prior_world = est.pose;
            }
            let truth_sensor = true_sensor.inverse().compose(&trolley);
            let est_sensor = odom_sensor.inverse().compose(&prior_world);
            let truth_back = truth_sensor.compose(&PlanarPose::new(BACK_PLANE_X, 0.0, 0.0));
            let est_back = est_sensor.compose(&PlanarPose::new(BACK_PLANE_X, 0.0, 0.0));
            let range = truth_back.x.hypot(truth_back.y);
            let err = filter.estimate().map(|_| {
                (
                    truth_back.distance(&est_back),
                    truth_back.heading_error(&est_back),
                )
            });
            tracked.samples.push((range.clamp(0.3, 2.0), err));
            if k == frames - 1 {
                at_catch.samples.push((0.3, err));
            }
        }
    }
    DockingScenario {
        sequences,
        frames,
        tracked: tracked.finish("tracked LiDAR estimate (filter + odometry)", &LIDAR_BINS),
        at_catch: at_catch.finish("at the catch pose", &[0.3, 2.0]).overall,
    }
}

/// An obstacle given in the world expressed in the frame of `robot`.
fn relative_obstacle(
    o: &crate::perception::lidar::Obstacle,
    robot: &PlanarPose,
) -> crate::perception::lidar::Obstacle {
    use crate::perception::lidar::Obstacle;
    let inv = robot.inverse();
    match *o {
        Obstacle::Wall { a, b, height } => {
            let (ax, ay) = inv.transform_point(a[0], a[1]);
            let (bx, by) = inv.transform_point(b[0], b[1]);
            Obstacle::Wall {
                a: [ax, ay],
                b: [bx, by],
                height,
            }
        }
        Obstacle::Person { x, y, heading } => {
            let (px, py) = inv.transform_point(x, y);
            Obstacle::Person {
                x: px,
                y: py,
                heading: heading + inv.theta,
            }
        }
        Obstacle::Crate { pose, half } => Obstacle::Crate {
            pose: inv.compose(&pose),
            half,
        },
    }
}

/// Runs the perception evaluation; mono cases are appended to `dump`.
#[must_use]
pub fn eval_perception(opts: &PerceptionEvalOptions, dump: &mut Vec<DumpCase>) -> PerceptionReport {
    let clean = mono_scenario(opts, 0.0, opts.seed, dump);
    let outliers = mono_scenario(opts, opts.outlier_rate, opts.seed.wrapping_add(1), dump);
    let lidar = lidar_scenario(opts, opts.seed.wrapping_add(2));
    let docking = docking_scenario(opts, opts.seed.wrapping_add(3));
    PerceptionReport {
        options: *opts,
        mono: vec![clean, outliers],
        lidar,
        docking,
    }
}

fn iso_json(iso: &Isometry3<f64>) -> Value {
    let r = iso.rotation.to_rotation_matrix();
    let m = r.matrix();
    let t = iso.translation.vector;
    json!({
        "R": [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]],
        "t": [t.x, t.y, t.z],
    })
}

/// The `--dump` document (format 1 of `perception.md`, plus `scenario` and `estimate_epnp_lm`).
#[must_use]
pub fn dump_json(cases: &[DumpCase]) -> Value {
    let camera = PinholeCamera::REFERENCE;
    let cases: Vec<Value> = cases
        .iter()
        .map(|c| {
            let image: Vec<Value> = c
                .observation
                .frame
                .keypoints
                .iter()
                .map(|k| k.map_or(Value::Null, |k| json!([k.uv[0], k.uv[1]])))
                .collect();
            json!({
                "scenario": c.scenario,
                "sigma_px": c.sigma_px,
                "image_points": image,
                "outlier": c.observation.outlier,
                "truth": iso_json(&c.truth),
                "estimate": c.estimate.as_ref().map_or(Value::Null, iso_json),
                "estimate_epnp_lm": c.estimate_epnp_lm.as_ref().map_or(Value::Null, iso_json),
            })
        })
        .collect();
    json!({
        "format": 1,
        "camera_matrix": camera.matrix(),
        "object_points": crate::perception::model::TROLLEY_KEYPOINTS,
        "cases": cases,
    })
}

/// Results of the fork evaluation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ForkReport {
    /// Seed.
    pub seed: u64,
    /// Lift trials run.
    pub lift_trials: usize,
    /// Trials with a trolley.
    pub with_trolley: usize,
    /// Grasps confirmed with a trolley present.
    pub confirmed_correctly: usize,
    /// Grasps refused with no trolley.
    pub refused_correctly: usize,
    /// Wrong decisions or faults.
    pub wrong: usize,
    /// Mean / max time from the lift command to the decision (s).
    pub decision_time: [f64; 2],
    /// Jam trials run.
    pub jam_trials: usize,
    /// Jams detected as `Blocked`.
    pub jams_detected: usize,
    /// Mean / max jam-to-detection latency (s).
    pub jam_latency: [f64; 2],
}

/// Runs `trials` randomised lift trials (every other one with a trolley) and as many jam trials
/// (jam at a random moment of a lift or a lowering).
#[must_use]
pub fn eval_fork(seed: u64, trials: usize) -> ForkReport {
    let config = ForkConfig::for_geometry(&ForkGeometry::REFERENCE);
    let mut report = ForkReport {
        seed,
        lift_trials: trials,
        with_trolley: 0,
        confirmed_correctly: 0,
        refused_correctly: 0,
        wrong: 0,
        decision_time: [0.0, 0.0],
        jam_trials: trials,
        jams_detected: 0,
        jam_latency: [0.0, 0.0],
    };
    let mut times = Vec::new();
    for k in 0..trials {
        let trolley = k % 2 == 0;
        let mut plant = randomized_plant(seed.wrapping_add(k as u64), trolley);
        let Ok(mut ctl) = ForkController::new(config) else {
            return report;
        };
        let trial = run_lift_trial(&mut plant, &mut ctl, 12.0);
        report.with_trolley += usize::from(trolley);
        match (trolley, trial.confirmed, trial.refused, trial.fault) {
            (true, true, false, None) if trial.lifted => report.confirmed_correctly += 1,
            (false, false, true, None) => report.refused_correctly += 1,
            _ => report.wrong += 1,
        }
        if trial.decision_time.is_finite() {
            times.push(trial.decision_time);
        }
    }
    report.decision_time = mean_max(&times);
    let mut latencies = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1a3);
    for k in 0..trials {
        let Ok(mut ctl) = ForkController::new(config) else {
            return report;
        };
        if let Some(latency) = jam_trial(
            &mut ctl,
            seed.wrapping_add(1000 + k as u64),
            k % 2 == 0,
            uniform(&mut rng, 0.05, 0.4),
        ) {
            report.jams_detected += 1;
            latencies.push(latency);
        }
    }
    report.jam_latency = mean_max(&latencies);
    report
}

fn mean_max(v: &[f64]) -> [f64; 2] {
    let n = v.len().max(1) as f64;
    [
        v.iter().sum::<f64>() / n,
        v.iter().copied().fold(0.0, f64::max),
    ]
}

/// One jam trial: `lifting` jams a loaded lift `after` seconds into it, otherwise a lowering
/// from the lifted position. Returns the jam-to-`Blocked` latency, `None` if not detected.
#[must_use]
pub fn jam_trial(ctl: &mut ForkController, seed: u64, lifting: bool, after: f64) -> Option<f64> {
    let dt = ctl.config().dt;
    let mut plant = randomized_plant(seed, lifting);
    if lifting {
        // engaged position first, unjammed
        let _ = ctl.command(ForkCommand::Engage);
        for _ in 0..1000 {
            let out = ctl.step(plant.read_encoder()).ok()?;
            plant.step(out.voltage, dt);
            if out.event == Some(ForkEvent::Reached(ForkTarget::Engaged)) {
                break;
            }
        }
        ctl.command(ForkCommand::Lift).ok()?;
    } else {
        plant = crate::control::fork::ForkPlant::new(plant.params, 0.6, seed);
        ctl.command(ForkCommand::Lower).ok()?;
    }
    let jam_at = plant.time() + after;
    plant.jam_at = Some(jam_at);
    for _ in 0..1000 {
        match ctl.step(plant.read_encoder()) {
            Ok(out) => plant.step(out.voltage, dt),
            Err(ForkFault::Blocked { .. }) => return Some(plant.time() - jam_at),
            Err(_) => return None,
        }
    }
    None
}
