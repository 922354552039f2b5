//! Monte-Carlo localisation on an occupancy map, the AMCL method (Fox; Thrun, Burgard and Fox,
//! *Probabilistic Robotics*; as in ROS `amcl`):
//!
//! - motion: the odometry motion model (`rot1, trans, rot2` with noise `alpha1..4`), sampled
//!   per particle; driving backwards is modelled as a negative translation;
//! - sensor: the likelihood field (distance of each beam end point to the nearest occupied
//!   cell, zero inside an occupied cell), `z_hit` Gaussian plus `z_rand`, on a subsample of the
//!   beams, tempered so that a few dozen beams do not make the weights degenerate;
//! - resampling: low variance, with the particle count adapted by KLD sampling (Fox 2003) over
//!   `(x, y, heading)` bins, and random particles injected when the short-term likelihood drops
//!   below the long-term one (augmented MCL: recovery, kidnapping);
//! - global localisation: particles uniform over the map's free cells.
//!
//! The estimate is the weighted mean with its covariance. Everything random comes from a
//! seeded generator: a run is deterministic for a seed.

use std::collections::HashSet;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

use crate::mapping::grid::{Cell, LikelihoodField, OccupancyMap};
use crate::noise::standard_normal;
use crate::perception::PlanarPose;
use crate::perception::model::wrap_angle;
use crate::scan::Scan;

/// AMCL settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AmclParams {
    /// Fewest particles.
    pub min_particles: usize,
    /// Most particles.
    pub max_particles: usize,
    /// Particles of a global (uniform) initialisation.
    pub global_particles: usize,
    /// KLD error bound.
    pub kld_err: f64,
    /// KLD upper standard normal quantile.
    pub kld_z: f64,
    /// KLD bin size `(x, y, heading)` (m, m, rad).
    pub kld_bin: [f64; 3],
    /// Odometry noise: rotation from rotation, rotation from translation, translation from
    /// translation, translation from rotation (ROS `odom_alpha1..4`).
    pub alpha: [f64; 4],
    /// Beams used (evenly subsampled).
    pub beams: usize,
    /// Standard deviation of a hit (m).
    pub sigma_hit: f64,
    /// Weight of the hit model.
    pub z_hit: f64,
    /// Weight of the random model.
    pub z_rand: f64,
    /// The beam log likelihoods are multiplied by this (1: independent beams).
    pub temperature: f64,
    /// Cap of the likelihood field (m).
    pub field_max: f64,
    /// End points farther than this from the map are outliers (a person, the trolley): they
    /// all get the same likelihood, so they do not pull (m).
    pub outlier: f64,
    /// Clouds with a position spread above this (m) are weighted with the temperature scaled
    /// by `anneal / spread` (at least 2 %) and roughened.
    pub anneal: f64,
    /// Roughening noise `(position, heading)` of a spread cloud after resampling.
    pub roughening: [f64; 2],
    /// Recovery averages (`alpha_slow`, `alpha_fast`; zero disables recovery).
    pub recovery: [f64; 2],
    /// Random particles are injected when the short-term likelihood falls below this share of
    /// the long-term one (1: as in Probabilistic Robotics; smaller tolerates occlusions).
    pub recovery_ratio: f64,
    /// Lost when the position standard deviation exceeds this (m) ...
    pub lost_position: f64,
    /// ... or the heading standard deviation this (rad).
    pub lost_heading: f64,
}

impl Default for AmclParams {
    fn default() -> Self {
        Self {
            min_particles: 200,
            max_particles: 5000,
            global_particles: 30_000,
            kld_err: 0.02,
            kld_z: 2.33,
            kld_bin: [0.1, 0.1, 0.1],
            alpha: [0.05, 0.01, 0.05, 0.01],
            beams: 60,
            sigma_hit: 0.05,
            z_hit: 0.95,
            z_rand: 0.05,
            temperature: 0.5,
            field_max: 2.0,
            outlier: 0.15,
            anneal: 0.3,
            roughening: [0.03, 0.01],
            recovery: [0.001, 0.1],
            recovery_ratio: 0.5,
            lost_position: 0.25,
            lost_heading: 0.25,
        }
    }
}

/// A localiser that could not be set up.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum AmclError {
    /// The map has no occupied cell (nothing to localise against).
    #[error("the map has no occupied cell")]
    NoOccupiedCells,
    /// The map has no free cell (nowhere to put particles).
    #[error("the map has no free cell")]
    NoFreeCells,
    /// A setting is out of range.
    #[error("setting `{0}` is out of range")]
    Settings(&'static str),
}

/// How the particles start.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Initial {
    /// Gaussian around a pose with standard deviations `(position, heading)`.
    Pose(PlanarPose, [f64; 2]),
    /// Uniform over the free cells (global localisation).
    Global,
}

/// The estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// Weighted mean pose.
    pub pose: PlanarPose,
    /// Covariance of `(x, y, heading)`.
    pub covariance: [[f64; 3]; 3],
}

impl Estimate {
    /// Standard deviation of the position along its worst axis (m).
    #[must_use]
    pub fn position_std(&self) -> f64 {
        let c = self.covariance;
        let (a, b, d) = (c[0][0], c[0][1], c[1][1]);
        let tr = 0.5 * (a + d);
        let det = a * d - b * b;
        (tr + (tr * tr - det).max(0.0).sqrt()).max(0.0).sqrt()
    }

    /// Standard deviation of the heading (rad).
    #[must_use]
    pub fn heading_std(&self) -> f64 {
        self.covariance[2][2].max(0.0).sqrt()
    }
}

/// What an update did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// Motion and sensor update, resampled.
    Corrected,
    /// No valid beam: motion update only (the estimate's covariance grows).
    NoValidBeams,
}

#[derive(Clone, Copy, Debug)]
struct Particle {
    pose: PlanarPose,
    log_w: f64,
}

/// The localiser.
#[derive(Clone, Debug)]
pub struct Amcl {
    /// Settings.
    pub params: AmclParams,
    field: LikelihoodField,
    free: Vec<[f64; 2]>,
    half_cell: f64,
    particles: Vec<Particle>,
    rng: ChaCha8Rng,
    last_odom: Option<PlanarPose>,
    w_slow: f64,
    w_fast: f64,
    weighted: Option<Estimate>,
}

impl Amcl {
    /// A localiser on `map`.
    ///
    /// # Errors
    /// A map without occupied or free cells, or settings out of range.
    pub fn new(
        params: AmclParams,
        map: &OccupancyMap,
        initial: Initial,
        seed: u64,
    ) -> Result<Self, AmclError> {
        if params.min_particles == 0 || params.max_particles < params.min_particles {
            return Err(AmclError::Settings("min_particles/max_particles"));
        }
        if !(params.sigma_hit > 0.0 && params.beams > 0 && params.temperature > 0.0) {
            return Err(AmclError::Settings("sigma_hit/beams/temperature"));
        }
        if map.occupied_count() == 0 {
            return Err(AmclError::NoOccupiedCells);
        }
        let g = map.geometry;
        let free: Vec<[f64; 2]> = (0..g.len())
            .filter(|k| map.cells[*k] == Cell::Free)
            .map(|k| g.centre(k % g.width, k / g.width))
            .collect();
        if free.is_empty() {
            return Err(AmclError::NoFreeCells);
        }
        let mut a = Self {
            params,
            field: LikelihoodField::from_map(map, params.field_max),
            free,
            half_cell: 0.5 * g.resolution,
            particles: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            last_odom: None,
            w_slow: 0.0,
            w_fast: 0.0,
            weighted: None,
        };
        a.reset(initial);
        Ok(a)
    }

    /// Re-initialises the particles (e.g. [`Initial::Global`] for global localisation).
    pub fn reset(&mut self, initial: Initial) {
        self.particles.clear();
        match initial {
            Initial::Pose(p, [sp, sy]) => {
                for _ in 0..self
                    .params
                    .max_particles
                    .min(2000)
                    .max(self.params.min_particles)
                {
                    let pose = PlanarPose::new(
                        p.x + sp * standard_normal(&mut self.rng),
                        p.y + sp * standard_normal(&mut self.rng),
                        wrap_angle(p.theta + sy * standard_normal(&mut self.rng)),
                    );
                    self.particles.push(Particle { pose, log_w: 0.0 });
                }
            }
            Initial::Global => {
                for _ in 0..self.params.global_particles.max(self.params.min_particles) {
                    let pose = self.random_pose();
                    self.particles.push(Particle { pose, log_w: 0.0 });
                }
            }
        }
        self.w_slow = 0.0;
        self.w_fast = 0.0;
        self.weighted = None;
    }

    fn random_pose(&mut self) -> PlanarPose {
        let k = self.rng.random_range(0..self.free.len());
        let c = self.free[k];
        let h = self.half_cell;
        PlanarPose::new(
            c[0] + self.rng.random_range(-h..h),
            c[1] + self.rng.random_range(-h..h),
            self.rng
                .random_range(-std::f64::consts::PI..std::f64::consts::PI),
        )
    }

    /// Number of particles.
    #[must_use]
    pub fn len(&self) -> usize {
        self.particles.len()
    }

    /// Whether there are no particles (never after construction).
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.particles.is_empty()
    }

    /// The weighted mean and covariance (of the last sensor update's weights, before
    /// resampling; after a motion-only update, of the moved particles).
    #[must_use]
    pub fn estimate(&self) -> Estimate {
        self.weighted.unwrap_or_else(|| self.compute_estimate())
    }

    fn compute_estimate(&self) -> Estimate {
        let max = self
            .particles
            .iter()
            .map(|p| p.log_w)
            .fold(f64::NEG_INFINITY, f64::max);
        let w: Vec<f64> = self
            .particles
            .iter()
            .map(|p| (p.log_w - max).exp())
            .collect();
        let total: f64 = w.iter().sum();
        let (mut x, mut y, mut s, mut c) = (0.0, 0.0, 0.0, 0.0);
        for (p, wi) in self.particles.iter().zip(&w) {
            x += wi * p.pose.x;
            y += wi * p.pose.y;
            s += wi * p.pose.theta.sin();
            c += wi * p.pose.theta.cos();
        }
        let (x, y) = (x / total, y / total);
        let th = s.atan2(c);
        let mut cov = [[0.0; 3]; 3];
        for (p, wi) in self.particles.iter().zip(&w) {
            let e = [p.pose.x - x, p.pose.y - y, wrap_angle(p.pose.theta - th)];
            for (a, row) in cov.iter_mut().enumerate() {
                for (b, v) in row.iter_mut().enumerate() {
                    *v += wi * e[a] * e[b] / total;
                }
            }
        }
        Estimate {
            pose: PlanarPose::new(x, y, th),
            covariance: cov,
        }
    }

    /// Whether the estimate is too uncertain to drive on.
    #[must_use]
    pub fn is_lost(&self) -> bool {
        let e = self.estimate();
        e.position_std() > self.params.lost_position || e.heading_std() > self.params.lost_heading
    }

    fn motion(&mut self, odom: &PlanarPose) {
        self.weighted = None;
        let Some(prev) = self.last_odom.replace(*odom) else {
            return;
        };
        let (dx, dy) = (odom.x - prev.x, odom.y - prev.y);
        let mut trans = dx.hypot(dy);
        let mut rot1 = if trans < 1e-3 {
            0.0
        } else {
            wrap_angle(dy.atan2(dx) - prev.theta)
        };
        if rot1.abs() > std::f64::consts::FRAC_PI_2 {
            // driving backwards
            trans = -trans;
            rot1 = wrap_angle(rot1 - std::f64::consts::PI);
        }
        let rot2 = wrap_angle(odom.theta - prev.theta - rot1);
        if trans == 0.0 && rot2.abs() < 1e-9 {
            return;
        }
        let [a1, a2, a3, a4] = self.params.alpha;
        let sd_r1 = (a1 * rot1 * rot1 + a2 * trans * trans).sqrt();
        let sd_t = (a3 * trans * trans + a4 * (rot1 * rot1 + rot2 * rot2)).sqrt();
        let sd_r2 = (a1 * rot2 * rot2 + a2 * trans * trans).sqrt();
        for k in 0..self.particles.len() {
            let r1 = rot1 - sd_r1 * standard_normal(&mut self.rng);
            let t = trans - sd_t * standard_normal(&mut self.rng);
            let r2 = rot2 - sd_r2 * standard_normal(&mut self.rng);
            let p = &mut self.particles[k].pose;
            let h = p.theta + r1;
            *p = PlanarPose::new(p.x + t * h.cos(), p.y + t * h.sin(), wrap_angle(h + r2));
        }
    }

    /// One update with the odometry pose and the scan of the same instant.
    pub fn update(&mut self, odom: &PlanarPose, scan: &Scan) -> Outcome {
        self.motion(odom);
        let step = (scan.ranges.len() / self.params.beams.max(1)).max(1);
        let beams: Vec<[f64; 2]> = scan
            .valid_beams(step)
            .map(|(_, a, r)| [r * a.cos(), r * a.sin()])
            .collect();
        if beams.is_empty() {
            return Outcome::NoValidBeams;
        }
        let p = self.params;
        // annealing: a spread cloud (global localisation) is weighted more gently, so that the
        // hypotheses near the truth survive until the cloud has concentrated
        let spread = self.compute_estimate().position_std();
        let temperature = p.temperature * (p.anneal / spread.max(1e-9)).clamp(0.02, 1.0);
        let norm = 1.0 / (p.sigma_hit * (std::f64::consts::TAU).sqrt());
        let rand = p.z_rand / scan.range_max;
        let inv2s2 = 0.5 / (p.sigma_hit * p.sigma_hit);
        let mut mean_lik = 0.0;
        for part in &mut self.particles {
            let (s, c) = part.pose.theta.sin_cos();
            let mut ll = 0.0;
            for b in &beams {
                let x = part.pose.x + c * b[0] - s * b[1];
                let y = part.pose.y + s * b[0] + c * b[1];
                let d =
                    (self.field.distance_gradient(x, y).0 - self.half_cell).clamp(0.0, p.outlier);
                ll += (p.z_hit * norm * (-d * d * inv2s2).exp() + rand).ln();
            }
            part.log_w = temperature * ll;
            mean_lik += (ll / beams.len() as f64).exp();
        }
        mean_lik /= self.particles.len() as f64;
        self.weighted = Some(self.compute_estimate());
        let [a_slow, a_fast] = p.recovery;
        if a_slow > 0.0 {
            if self.w_slow == 0.0 {
                self.w_slow = mean_lik;
                self.w_fast = mean_lik;
            } else {
                self.w_slow += a_slow * (mean_lik - self.w_slow);
                self.w_fast += a_fast * (mean_lik - self.w_fast);
            }
        }
        self.resample(spread);
        Outcome::Corrected
    }

    /// Low-variance resampling of `n` particles from the current weights.
    fn low_variance(&mut self, n: usize) -> Vec<Particle> {
        let max = self
            .particles
            .iter()
            .map(|p| p.log_w)
            .fold(f64::NEG_INFINITY, f64::max);
        let w: Vec<f64> = self
            .particles
            .iter()
            .map(|p| (p.log_w - max).exp())
            .collect();
        let total: f64 = w.iter().sum();
        let step = total / n as f64;
        let mut r = self.rng.random::<f64>() * step;
        let mut out = Vec::with_capacity(n);
        let (mut k, mut acc) = (0, w[0]);
        for _ in 0..n {
            while acc < r && k + 1 < w.len() {
                k += 1;
                acc += w[k];
            }
            out.push(Particle {
                pose: self.particles[k].pose,
                log_w: 0.0,
            });
            r += step;
        }
        out
    }

    fn kld_bound(&self, bins: usize) -> usize {
        if bins <= 1 {
            return self.params.min_particles;
        }
        let k = (bins - 1) as f64;
        let a = 2.0 / (9.0 * k);
        let n = k / (2.0 * self.params.kld_err) * (1.0 - a + a.sqrt() * self.params.kld_z).powi(3);
        (n.ceil() as usize).clamp(self.params.min_particles, self.params.max_particles)
    }

    fn resample(&mut self, spread: f64) {
        let first = self.low_variance(self.particles.len());
        let b = self.params.kld_bin;
        let bins: HashSet<(i64, i64, i64)> = first
            .iter()
            .map(|p| {
                (
                    (p.pose.x / b[0]).floor() as i64,
                    (p.pose.y / b[1]).floor() as i64,
                    (p.pose.theta / b[2]).floor() as i64,
                )
            })
            .collect();
        let n = self.kld_bound(bins.len());
        let mut next = if n == first.len() {
            first
        } else {
            self.low_variance(n)
        };
        // recovery: random particles when the short-term likelihood fell below the long-term
        let p_random = if self.w_slow > 0.0 {
            (1.0 - self.w_fast / (self.params.recovery_ratio * self.w_slow)).max(0.0)
        } else {
            0.0
        };
        if spread > self.params.anneal {
            // roughening while the cloud is spread: duplicates explore their neighbourhood
            let [rp, ry] = self.params.roughening;
            for part in &mut next {
                let q = &mut part.pose;
                *q = PlanarPose::new(
                    q.x + rp * standard_normal(&mut self.rng),
                    q.y + rp * standard_normal(&mut self.rng),
                    wrap_angle(q.theta + ry * standard_normal(&mut self.rng)),
                );
            }
        }
        if p_random > 0.0 {
            for part in &mut next {
                if self.rng.random::<f64>() < p_random {
                    part.pose = {
                        let k = self.rng.random_range(0..self.free.len());
                        let c = self.free[k];
                        let h = self.half_cell;
                        PlanarPose::new(
                            c[0] + self.rng.random_range(-h..h),
                            c[1] + self.rng.random_range(-h..h),
                            self.rng
                                .random_range(-std::f64::consts::PI..std::f64::consts::PI),
                        )
                    };
                }
            }
        }
        self.particles = next;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::survey::rasterize;
    use crate::sim::laser::{LaserParams, SimulatedLaser, Visible};
    use crate::sim::scenario::Scenario;

    fn room() -> (crate::sim::world::World, OccupancyMap) {
        let sc = Scenario::from_toml(
            r#"
name = "room"
robot = [1.5, 1.5, 0.0]
trolley = [30.0, 30.0, 0.0]
return_spot = [1.5, 1.5, 0.0]
[[walls]]
from = [0.0, 0.0]
to = [8.0, 0.0]
[[walls]]
from = [8.0, 0.0]
to = [8.0, 5.0]
[[walls]]
from = [8.0, 5.0]
to = [0.0, 5.0]
[[walls]]
from = [0.0, 5.0]
to = [0.0, 0.0]
[[discs]]
centre = [5.0, 3.0]
radius = 0.4
[[rects]]
centre = [2.5, 3.8]
half = [0.8, 0.3]
"#,
        )
        .unwrap();
        let w = sc.world();
        let map = rasterize(&w, [1.5, 1.5], 0.05);
        (w, map)
    }

    /// Drives a straight line with exact odometry; returns the position and heading errors
    /// per step.
    fn drive(
        amcl: &mut Amcl,
        world: &crate::sim::world::World,
        steps: usize,
        seed: u64,
    ) -> Vec<(f64, f64)> {
        let mut laser = SimulatedLaser::new(LaserParams::default(), seed);
        let vis = Visible {
            people: false,
            trolley: false,
        };
        let mut out = Vec::new();
        for k in 0..steps {
            let truth = PlanarPose::new(1.5 + 0.05 * k as f64, 1.5 + 0.02 * k as f64, 0.3);
            let scan = laser.scan(world, &truth, vis);
            assert_eq!(amcl.update(&truth, &scan), Outcome::Corrected);
            let e = amcl.estimate();
            out.push((e.pose.distance(&truth), e.pose.heading_error(&truth)));
        }
        out
    }

    #[test]
    fn converges_on_a_known_pose_from_a_wrong_guess() {
        let (world, map) = room();
        let guess = PlanarPose::new(1.7, 1.35, 0.35);
        let mut amcl = Amcl::new(
            AmclParams::default(),
            &map,
            Initial::Pose(guess, [0.2, 0.1]),
            3,
        )
        .unwrap();
        let errs = drive(&mut amcl, &world, 40, 4);
        let tail = &errs[20..];
        let mean = tail.iter().map(|e| e.0).sum::<f64>() / tail.len() as f64;
        let yaw = tail.iter().map(|e| e.1).sum::<f64>() / tail.len() as f64;
        assert!(mean < 0.03, "mean position error {mean}");
        assert!(yaw < 0.01, "mean heading error {yaw}");
        assert!(!amcl.is_lost());
        assert!(amcl.len() <= AmclParams::default().max_particles);
    }

    #[test]
    fn global_localisation_converges_from_a_uniform_prior() {
        let (world, map) = room();
        let params = AmclParams {
            global_particles: 8000,
            ..AmclParams::default()
        };
        let mut amcl = Amcl::new(params, &map, Initial::Global, 5).unwrap();
        assert!(amcl.is_lost(), "a uniform prior is lost");
        let errs = drive(&mut amcl, &world, 30, 6);
        // within 3 s (30 scans at 10 Hz)
        let last = errs[errs.len() - 1];
        assert!(last.0 < 0.05 && last.1 < 0.02, "{last:?}");
        assert!(!amcl.is_lost());
        // the particle count adapted down (KLD)
        assert!(amcl.len() < 8000, "{}", amcl.len());
    }

    #[test]
    fn deterministic_for_a_seed() {
        let (world, map) = room();
        let run = |seed| {
            let mut a = Amcl::new(
                AmclParams::default(),
                &map,
                Initial::Pose(PlanarPose::new(1.5, 1.5, 0.3), [0.1, 0.05]),
                seed,
            )
            .unwrap();
            drive(&mut a, &world, 5, 1);
            a.estimate()
        };
        assert_eq!(run(9), run(9));
    }

    #[test]
    fn a_blind_scan_only_moves_the_particles() {
        let (world, map) = room();
        let start = PlanarPose::new(1.5, 1.5, 0.3);
        let mut amcl = Amcl::new(
            AmclParams::default(),
            &map,
            Initial::Pose(start, [0.02, 0.01]),
            3,
        )
        .unwrap();
        drive(&mut amcl, &world, 3, 1);
        let before = amcl.estimate();
        let blind = Scan {
            angle_min: -2.0,
            angle_increment: 0.01,
            range_max: 20.0,
            ranges: vec![f64::NAN; 400],
        };
        let moved = before.pose.compose(&PlanarPose::new(0.5, 0.0, 0.2));
        let odom =
            PlanarPose::new(1.5 + 0.1, 1.5 + 0.04, 0.3).compose(&PlanarPose::new(0.5, 0.0, 0.2));
        let _ = moved;
        assert_eq!(amcl.update(&odom, &blind), Outcome::NoValidBeams);
        let after = amcl.estimate();
        assert!(
            after.position_std() > before.position_std(),
            "{after:?} vs {before:?}"
        );
        assert!((wrap_angle(after.pose.theta - before.pose.theta) - 0.2).abs() < 0.05);
    }

    #[test]
    fn unusable_maps_and_settings_are_errors() {
        let (_, map) = room();
        let empty = OccupancyMap {
            geometry: map.geometry,
            cells: vec![Cell::Free; map.cells.len()],
        };
        assert_eq!(
            Amcl::new(AmclParams::default(), &empty, Initial::Global, 1).unwrap_err(),
            AmclError::NoOccupiedCells
        );
        let full = OccupancyMap {
            geometry: map.geometry,
            cells: vec![Cell::Occupied; map.cells.len()],
        };
        assert_eq!(
            Amcl::new(AmclParams::default(), &full, Initial::Global, 1).unwrap_err(),
            AmclError::NoFreeCells
        );
        let bad = AmclParams {
            min_particles: 0,
            ..AmclParams::default()
        };
        assert!(matches!(
            Amcl::new(bad, &map, Initial::Global, 1),
            Err(AmclError::Settings(_))
        ));
    }
}
