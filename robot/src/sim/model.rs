//! The differential-drive base (velocity and acceleration limits, actuation noise, exact
//! unicycle integration) and the localisation it reports (noisy, slowly drifting).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::noise::{standard_normal, uniform};
use crate::perception::PlanarPose;
use crate::perception::model::wrap_angle;

/// Limits and noise of the base.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaseParams {
    /// Forward speed limits `[min, max]` (m/s).
    pub v_limits: [f64; 2],
    /// Turn-rate limit (rad/s).
    pub w_max: f64,
    /// Forward acceleration limit (m/s^2).
    pub a_max: f64,
    /// Angular acceleration limit (rad/s^2).
    pub alpha_max: f64,
    /// Relative spread of the wheels' gain errors (fixed per run, uniform in `±`).
    pub gain_error: f64,
    /// Standard deviation of the velocity noise per physics step, relative to the speed.
    pub velocity_noise: f64,
    /// Radius of the robot's footprint disc (m).
    pub radius: f64,
}

impl Default for BaseParams {
    fn default() -> Self {
        Self {
            v_limits: [-0.3, 1.0],
            w_max: 1.0,
            a_max: 1.0,
            alpha_max: 2.0,
            gain_error: 0.02,
            velocity_noise: 0.02,
            radius: 0.35,
        }
    }
}

/// The simulated base.
#[derive(Clone, Debug)]
pub struct Base {
    /// Parameters.
    pub params: BaseParams,
    /// True pose.
    pub pose: PlanarPose,
    /// Current forward speed (m/s).
    pub v: f64,
    /// Current turn rate (rad/s).
    pub w: f64,
    gains: [f64; 2],
    rng: ChaCha8Rng,
}

impl Base {
    /// A base at rest at `pose`, with its own random stream.
    #[must_use]
    pub fn new(params: BaseParams, pose: PlanarPose, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let gains = [
            1.0 + uniform(&mut rng, -params.gain_error, params.gain_error),
            1.0 + uniform(&mut rng, -params.gain_error, params.gain_error),
        ];
        Self {
            params,
            pose,
            v: 0.0,
            w: 0.0,
            gains,
            rng,
        }
    }

    /// Tracks the command `(v, w)` for `dt` seconds: limits, acceleration limits, noise, exact
    /// unicycle motion.
    pub fn step(&mut self, cmd: [f64; 2], dt: f64) {
        let p = self.params;
        let v_ref =
            if cmd[0].is_finite() { cmd[0] } else { 0.0 }.clamp(p.v_limits[0], p.v_limits[1]);
        let w_ref = if cmd[1].is_finite() { cmd[1] } else { 0.0 }.clamp(-p.w_max, p.w_max);
        self.v += (v_ref - self.v).clamp(-p.a_max * dt, p.a_max * dt);
        self.w += (w_ref - self.w).clamp(-p.alpha_max * dt, p.alpha_max * dt);
        let v = self.v * self.gains[0] * (1.0 + p.velocity_noise * standard_normal(&mut self.rng));
        let w = self.w * self.gains[1]
            + p.velocity_noise * self.v.abs() * 0.2 * standard_normal(&mut self.rng);
        let th = self.pose.theta;
        let (x, y) = if w.abs() < 1e-9 {
            (
                self.pose.x + v * dt * th.cos(),
                self.pose.y + v * dt * th.sin(),
            )
        } else {
            let r = v / w;
            (
                self.pose.x + r * ((th + w * dt).sin() - th.sin()),
                self.pose.y - r * ((th + w * dt).cos() - th.cos()),
            )
        };
        self.pose = PlanarPose::new(x, y, wrap_angle(th + w * dt));
    }
}

/// Noise of the localisation (AMCL on the map, as in the paper).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LocalizationParams {
    /// White position noise per reading (m).
    pub sigma_pos: f64,
    /// White heading noise per reading (rad).
    pub sigma_yaw: f64,
    /// Random-walk intensity of the slowly varying bias, position (m per sqrt(s)).
    pub drift_pos: f64,
    /// Random-walk intensity of the bias, heading (rad per sqrt(s)).
    pub drift_yaw: f64,
    /// Largest bias (m, and rad for the heading): the map bounds it.
    pub max_bias: f64,
}

impl Default for LocalizationParams {
    fn default() -> Self {
        Self {
            sigma_pos: 0.002,
            sigma_yaw: 0.001,
            drift_pos: 0.001,
            drift_yaw: 0.0005,
            max_bias: 0.05,
        }
    }
}

/// The localisation: the true pose plus a bounded random-walk bias plus white noise.
#[derive(Clone, Debug)]
pub struct Localization {
    /// Parameters.
    pub params: LocalizationParams,
    bias: [f64; 3],
    rng: ChaCha8Rng,
}

impl Localization {
    /// A localisation with its own random stream.
    #[must_use]
    pub fn new(params: LocalizationParams, seed: u64) -> Self {
        Self {
            params,
            bias: [0.0; 3],
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The pose estimate for the true pose `truth`, `dt` seconds after the previous one.
    pub fn read(&mut self, truth: &PlanarPose, dt: f64) -> PlanarPose {
        let p = self.params;
        let s = dt.max(0.0).sqrt();
        let m = p.max_bias;
        self.bias[0] =
            (self.bias[0] + p.drift_pos * s * standard_normal(&mut self.rng)).clamp(-m, m);
        self.bias[1] =
            (self.bias[1] + p.drift_pos * s * standard_normal(&mut self.rng)).clamp(-m, m);
        self.bias[2] =
            (self.bias[2] + p.drift_yaw * s * standard_normal(&mut self.rng)).clamp(-m, m);
        PlanarPose::new(
            truth.x + self.bias[0] + p.sigma_pos * standard_normal(&mut self.rng),
            truth.y + self.bias[1] + p.sigma_pos * standard_normal(&mut self.rng),
            wrap_angle(truth.theta + self.bias[2] + p.sigma_yaw * standard_normal(&mut self.rng)),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base_respects_speed_and_acceleration_limits() {
        let params = BaseParams {
            gain_error: 0.0,
            velocity_noise: 0.0,
            ..BaseParams::default()
        };
        let mut b = Base::new(params, PlanarPose::new(0.0, 0.0, 0.0), 1);
        b.step([5.0, 0.0], 0.1);
        assert!((b.v - 0.1).abs() < 1e-12, "acceleration limited: {}", b.v);
        for _ in 0..100 {
            b.step([5.0, 0.0], 0.1);
        }
        assert!((b.v - 1.0).abs() < 1e-12);
        assert!(b.pose.y.abs() < 1e-12 && b.pose.x > 9.0);
    }

    #[test]
    fn base_turns_on_the_exact_arc() {
        let params = BaseParams {
            gain_error: 0.0,
            velocity_noise: 0.0,
            a_max: 100.0,
            alpha_max: 100.0,
            ..BaseParams::default()
        };
        let mut b = Base::new(params, PlanarPose::new(0.0, 0.0, 0.0), 1);
        // quarter circle of radius 1 at v = w = 0.5
        for _ in 0..3142 {
            b.step([0.5, 0.5], 0.001);
        }
        assert!((b.pose.x - 1.0).abs() < 1e-2 && (b.pose.y - 1.0).abs() < 1e-2);
    }
}
