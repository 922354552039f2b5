//! The fork: a DC gear motor rotates it about a pivot and a draw-wire encoder measures the wire
//! length `l` between a fixed anchor on the base and a point on the fork.
//!
//! [`ForkController`] drives `l` to the lowered, engaged and lifted lengths and, from `l` and its
//! rate, detects: position reached, grasp (with the fork driven at a constant voltage the rate
//! drops as the trolley's weight comes on), a blocked fork (driven hard but the length does not
//! change for a set time) and encoder faults (non-finite, out-of-range or jumping readings).
//! It is a state machine with explicit commands ([`ForkCommand`]) and events ([`ForkEvent`]);
//! faults latch until [`ForkCommand::Reset`].
//!
//! [`ForkPlant`] simulates the mechanism to test it against: motor (torque constant, back EMF,
//! winding resistance), gear, inertia, gravity, friction, hard stops, the trolley's weight once
//! the fork touches its frame, jams and encoder faults on demand.

use std::collections::VecDeque;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::noise::standard_normal;

/// Gravity (m/s^2).
const G: f64 = 9.81;

/// Wire geometry: the anchor is `anchor` metres from the pivot, the wire's fork end `attach`
/// metres from it; the angle between the two arms is the fork angle plus `offset`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ForkGeometry {
    /// Pivot to anchor (m).
    pub anchor: f64,
    /// Pivot to the wire's attachment on the fork (m).
    pub attach: f64,
    /// Angle between the arms at fork angle 0 (rad).
    pub offset: f64,
}

impl ForkGeometry {
    /// The reference mechanism.
    pub const REFERENCE: ForkGeometry = ForkGeometry {
        anchor: 0.30,
        attach: 0.25,
        offset: 0.6,
    };

    /// Wire length at fork angle `phi` (law of cosines).
    #[must_use]
    pub fn wire_length(&self, phi: f64) -> f64 {
        let (a, b) = (self.anchor, self.attach);
        (a * a + b * b - 2.0 * a * b * (phi + self.offset).cos())
            .max(0.0)
            .sqrt()
    }
}

/// Target positions of the fork.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ForkTarget {
    /// Fully down, to drive under the trolley.
    Lowered,
    /// Just under the trolley's rear frame, with clearance.
    Engaged,
    /// Trolley lifted for transport.
    Lifted,
}

/// Commands from the mission.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ForkCommand {
    /// Move to [`ForkTarget::Lowered`].
    Lower,
    /// Move to [`ForkTarget::Engaged`].
    Engage,
    /// Lift with grasp detection, then carry to [`ForkTarget::Lifted`].
    Lift,
    /// Hold the current length.
    Stop,
    /// Clear a latched fault (motor off, state idle).
    Reset,
}

/// Faults: the motor must be off (0 V) while one is latched.
#[derive(Debug, Error, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum ForkFault {
    /// The encoder reading is NaN or infinite.
    #[error("encoder reading is not finite")]
    EncoderNonFinite,
    /// The encoder reading is outside the mechanism's range.
    #[error("encoder reading {reading:.4} m is outside the mechanism's range")]
    EncoderOutOfRange {
        /// The reading (m).
        reading: f64,
    },
    /// The encoder reading changed more in one sample than the mechanism can move.
    #[error("encoder jumped by {delta:.4} m in one sample")]
    EncoderJump {
        /// The change (m).
        delta: f64,
    },
    /// Driven but not moving for the block time.
    #[error("fork blocked at l = {length:.4} m")]
    Blocked {
        /// Wire length where it stopped (m).
        length: f64,
    },
    /// A move did not finish in time.
    #[error("fork move did not finish within the timeout")]
    Timeout,
    /// A command was given while a fault is latched.
    #[error("a fault is latched: reset first")]
    Latched,
}

/// Events reported by [`ForkController::step`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum ForkEvent {
    /// The target was reached and held.
    Reached(ForkTarget),
    /// The trolley's weight came on during the lift.
    GraspConfirmed,
    /// The fork passed the latest contact point without taking a load: no trolley.
    GraspRefused,
}

/// Controller states.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum ForkState {
    /// Motor off.
    Idle,
    /// Moving to a target under position control.
    Moving(ForkTarget),
    /// Holding a target.
    Holding(ForkTarget),
    /// Lifting at constant voltage, watching for the load.
    Probing,
    /// Load confirmed, carrying it up to the lifted length.
    Carrying,
    /// Lift refused (no load): holding where it stopped.
    Refused,
    /// Stopped on command: holding where it was.
    Stopped,
    /// A fault is latched; motor off.
    Faulted(ForkFault),
}

/// Controller settings (lengths in metres of wire, times in seconds, voltages in volts).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ForkConfig {
    /// Control period.
    pub dt: f64,
    /// Lowered length.
    pub l_lowered: f64,
    /// Engaged length.
    pub l_engaged: f64,
    /// Lifted length.
    pub l_lifted: f64,
    /// A lift that reaches this length without a load is refused (beyond the latest contact).
    pub l_grasp_check: f64,
    /// Plausible encoder range `[min, max]`.
    pub l_valid: [f64; 2],
    /// Largest plausible change between two samples.
    pub max_step: f64,
    /// Within this of the target counts as there.
    pub tolerance: f64,
    /// Time within tolerance before a target counts as reached.
    pub settle_time: f64,
    /// Proportional gain (V/m).
    pub kp: f64,
    /// Integral gain (V/(m s)).
    pub ki: f64,
    /// Voltage limit.
    pub max_voltage: f64,
    /// Constant voltage of the probing lift.
    pub lift_voltage: f64,
    /// Window of the rate estimate (samples).
    pub rate_window: usize,
    /// Grasp: rate below this share of the free-running peak.
    pub grasp_ratio: f64,
    /// Grasp: for this long.
    pub grasp_time: f64,
    /// Blocked: length change below this over `block_time`...
    pub block_distance: f64,
    /// ...while driven at `block_voltage` or more, farther than `block_min_error` from the target.
    pub block_time: f64,
    /// See `block_time`.
    pub block_voltage: f64,
    /// See `block_time`.
    pub block_min_error: f64,
    /// Time limit of a move or lift.
    pub timeout: f64,
}

impl ForkConfig {
    /// Settings for a mechanism with geometry `g`: lowered at 0, engaged at 0.12 rad, lifted at
    /// 0.6 rad, grasp check at 0.42 rad (the trolley frame is met between 0.2 and 0.3 rad).
    #[must_use]
    pub fn for_geometry(g: &ForkGeometry) -> Self {
        Self {
            dt: 0.01,
            l_lowered: g.wire_length(0.0),
            l_engaged: g.wire_length(0.12),
            l_lifted: g.wire_length(0.6),
            l_grasp_check: g.wire_length(0.42),
            l_valid: [g.wire_length(-0.1), g.wire_length(1.4)],
            max_step: 0.006,
            tolerance: 0.002,
            settle_time: 0.1,
            kp: 300.0,
            ki: 600.0,
            max_voltage: 12.0,
            lift_voltage: 10.0,
            rate_window: 4,
            grasp_ratio: 0.7,
            grasp_time: 0.05,
            block_distance: 0.001,
            block_time: 0.1,
            block_voltage: 6.0,
            block_min_error: 0.01,
            timeout: 5.0,
        }
    }

    /// Checks the settings.
    ///
    /// # Errors
    /// [`ForkConfigError`] naming the first inconsistent setting.
    pub fn validate(&self) -> Result<(), ForkConfigError> {
        let all = [
            self.dt,
            self.l_lowered,
            self.l_engaged,
            self.l_lifted,
            self.l_grasp_check,
            self.l_valid[0],
            self.l_valid[1],
            self.max_step,
            self.tolerance,
            self.settle_time,
            self.kp,
            self.ki,
            self.max_voltage,
            self.lift_voltage,
            self.grasp_ratio,
            self.grasp_time,
            self.block_distance,
            self.block_time,
            self.block_voltage,
            self.block_min_error,
            self.timeout,
        ];
        if !all.iter().all(|v| v.is_finite()) {
            return Err(ForkConfigError("every setting must be finite"));
        }
        if !(self.dt > 0.0 && self.timeout > 0.0 && self.block_time >= self.dt) {
            return Err(ForkConfigError("dt > 0, timeout > 0, block_time >= dt"));
        }
        if !(self.l_valid[0] < self.l_lowered
            && self.l_lowered < self.l_engaged
            && self.l_engaged < self.l_grasp_check
            && self.l_grasp_check < self.l_lifted
            && self.l_lifted < self.l_valid[1])
        {
            return Err(ForkConfigError(
                "lengths must satisfy valid_min < lowered < engaged < grasp_check < lifted < valid_max",
            ));
        }
        if !(self.max_voltage > 0.0
            && self.lift_voltage > 0.0
            && self.lift_voltage <= self.max_voltage)
        {
            return Err(ForkConfigError("0 < lift_voltage <= max_voltage"));
        }
        if !(self.grasp_ratio > 0.0 && self.grasp_ratio < 1.0) || self.rate_window == 0 {
            return Err(ForkConfigError("grasp_ratio in (0, 1), rate_window > 0"));
        }
        if !(self.tolerance > 0.0 && self.max_step > 0.0 && self.block_distance > 0.0) {
            return Err(ForkConfigError(
                "tolerance, max_step and block_distance must be positive",
            ));
        }
        Ok(())
    }
}

/// An inconsistent [`ForkConfig`].
#[derive(Debug, Error, Clone, Copy, PartialEq, Eq)]
#[error("invalid fork configuration: {0}")]
pub struct ForkConfigError(pub &'static str);

/// One control step's result.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ForkOutput {
    /// Motor voltage to apply (positive lifts).
    pub voltage: f64,
    /// State after the step.
    pub state: ForkState,
    /// Event of this step, if any.
    pub event: Option<ForkEvent>,
}

/// The fork controller. Call [`ForkController::step`] every [`ForkConfig::dt`] seconds with the
/// encoder reading.
#[derive(Clone, Debug)]
pub struct ForkController {
    config: ForkConfig,
    state: ForkState,
    t: f64,
    phase_start: f64,
    integral: f64,
    settled_since: Option<f64>,
    hold_length: f64,
    history: VecDeque<(f64, f64)>,
    last_voltage: f64,
    peak_rate: f64,
    low_rate_since: Option<f64>,
    probe_start_length: f64,
}

impl ForkController {
    /// A controller, idle.
    ///
    /// # Errors
    /// [`ForkConfigError`] for inconsistent settings.
    pub fn new(config: ForkConfig) -> Result<Self, ForkConfigError> {
        config.validate()?;
        let cap = (config.block_time / config.dt).ceil() as usize + config.rate_window + 2;
        Ok(Self {
            config,
            state: ForkState::Idle,
            t: 0.0,
            phase_start: 0.0,
            integral: 0.0,
            settled_since: None,
            hold_length: config.l_lowered,
            history: VecDeque::with_capacity(cap),
            last_voltage: 0.0,
            peak_rate: 0.0,
            low_rate_since: None,
            probe_start_length: 0.0,
        })
    }

    /// The settings.
    #[must_use]
    pub fn config(&self) -> &ForkConfig {
        &self.config
    }

    /// The current state.
    #[must_use]
    pub fn state(&self) -> ForkState {
        self.state
    }

    /// Controller time (s): steps taken times `dt`.
    #[must_use]
    pub fn time(&self) -> f64 {
        self.t
    }

    /// Whether a trolley is on the fork (confirmed grasp, carrying or held lifted).
    #[must_use]
    pub fn is_loaded(&self) -> bool {
        matches!(
            self.state,
            ForkState::Carrying | ForkState::Holding(ForkTarget::Lifted)
        )
    }

    /// Applies a command.
    ///
    /// # Errors
    /// [`ForkFault::Latched`] for any command but `Reset` while a fault is latched.
    pub fn command(&mut self, cmd: ForkCommand) -> Result<(), ForkFault> {
        if matches!(self.state, ForkState::Faulted(_)) && cmd != ForkCommand::Reset {
            return Err(ForkFault::Latched);
        }
        self.phase_start = self.t;
        self.settled_since = None;
        self.low_rate_since = None;
        self.peak_rate = 0.0;
        let current = self.history.back().map_or(self.hold_length, |h| h.0);
        self.state = match cmd {
            ForkCommand::Lower => ForkState::Moving(ForkTarget::Lowered),
            ForkCommand::Engage => ForkState::Moving(ForkTarget::Engaged),
            ForkCommand::Lift => {
                self.probe_start_length = current;
                ForkState::Probing
            }
            ForkCommand::Stop => {
                self.hold_length = current;
                ForkState::Stopped
            }
            ForkCommand::Reset => {
                self.history.clear();
                self.integral = 0.0;
                ForkState::Idle
            }
        };
        Ok(())
    }

    fn target_length(&self, target: ForkTarget) -> f64 {
        match target {
            ForkTarget::Lowered => self.config.l_lowered,
            ForkTarget::Engaged => self.config.l_engaged,
            ForkTarget::Lifted => self.config.l_lifted,
        }
    }

    fn fault(&mut self, f: ForkFault) -> Result<ForkOutput, ForkFault> {
        self.state = ForkState::Faulted(f);
        self.last_voltage = 0.0;
        self.integral = 0.0;
        Err(f)
    }

    /// Rate over the last `rate_window` samples (m/s), `None` until enough samples.
    fn rate(&self) -> Option<f64> {
        let w = self.config.rate_window;
        let n = self.history.len();
        (n > w).then(|| {
            (self.history[n - 1].0 - self.history[n - 1 - w].0) / (w as f64 * self.config.dt)
        })
    }

    /// Blocked: over the last `block_time`, every command was at least `block_voltage` and the
    /// length changed less than `block_distance`.
    fn blocked(&self) -> bool {
        let k = (self.config.block_time / self.config.dt).round() as usize;
        let n = self.history.len();
        if n <= k {
            return false;
        }
        let window = self.history.range(n - 1 - k..);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (i, (l, u)) in window.enumerate() {
            // the voltage stored with a sample was applied after it: skip the newest one's
            if i < k && u.abs() < self.config.block_voltage {
                return false;
            }
            lo = lo.min(*l);
            hi = hi.max(*l);
        }
        hi - lo < self.config.block_distance
    }

    fn pi(&mut self, error: f64, limit: f64) -> f64 {
        let c = self.config;
        let p = c.kp * error;
        let candidate = self.integral + c.ki * error * c.dt;
        // anti-windup: integrate only while the output is not saturated in the same direction
        let u = p + candidate;
        if u.abs() <= limit || u.signum() != error.signum() {
            self.integral = candidate.clamp(-limit, limit);
        }
        (p + self.integral).clamp(-limit, limit)
    }

    /// One control step with the encoder reading `l` (m).
    ///
    /// # Errors
    /// A [`ForkFault`] when one is detected this step or is latched; the motor must then be off.
    pub fn step(&mut self, l: f64) -> Result<ForkOutput, ForkFault> {
        self.t += self.config.dt;
        if let ForkState::Faulted(f) = self.state {
            return Err(f);
        }
        if !l.is_finite() {
            return self.fault(ForkFault::EncoderNonFinite);
        }
        if l < self.config.l_valid[0] || l > self.config.l_valid[1] {
            return self.fault(ForkFault::EncoderOutOfRange { reading: l });
        }
        if let Some(&(prev, _)) = self.history.back()
            && (l - prev).abs() > self.config.max_step
        {
            return self.fault(ForkFault::EncoderJump { delta: l - prev });
        }
        // the voltage applied over the last period is attached to the previous sample
        if let Some(back) = self.history.back_mut() {
            back.1 = self.last_voltage;
        }
        let cap =
            (self.config.block_time / self.config.dt).ceil() as usize + self.config.rate_window + 2;
        if self.history.len() >= cap {
            self.history.pop_front();
        }
        self.history.push_back((l, 0.0));

        let c = self.config;
        let elapsed = self.t - self.phase_start;
        let mut event = None;
        let voltage = match self.state {
            ForkState::Idle | ForkState::Faulted(_) => 0.0,
            ForkState::Moving(target) | ForkState::Holding(target) => {
                let holding = matches!(self.state, ForkState::Holding(_));
                let error = self.target_length(target) - l;
                let u = self.pi(error, c.max_voltage);
                if !holding {
                    if error.abs() <= c.tolerance {
                        let since = *self.settled_since.get_or_insert(self.t);
                        if self.t - since >= c.settle_time - 1e-9 {
                            self.state = ForkState::Holding(target);
                            self.hold_length = self.target_length(target);
                            event = Some(ForkEvent::Reached(target));
                        }
                    } else {
                        self.settled_since = None;
                    }
                    if error.abs() > c.block_min_error && self.blocked() {
                        return self.fault(ForkFault::Blocked { length: l });
                    }
                    if elapsed > c.timeout {
                        return self.fault(ForkFault::Timeout);
                    }
                }
                u
            }
            ForkState::Probing => {
                let rate = self.rate();
                if let Some(r) = rate {
                    self.peak_rate = self.peak_rate.max(r);
                    let moving = r > c.block_distance / c.block_time;
                    let travelled = l - self.probe_start_length > 0.003;
                    if travelled && moving && r < c.grasp_ratio * self.peak_rate {
                        let since = *self.low_rate_since.get_or_insert(self.t);
                        if self.t - since >= c.grasp_time - 1e-9 {
                            self.state = ForkState::Carrying;
                            self.phase_start = self.t;
                            self.integral = c.lift_voltage;
                            event = Some(ForkEvent::GraspConfirmed);
                        }
                    } else {
                        self.low_rate_since = None;
                    }
                }
                if event.is_none() && l >= c.l_grasp_check {
                    self.state = ForkState::Refused;
                    self.hold_length = l;
                    self.integral = 0.0;
                    event = Some(ForkEvent::GraspRefused);
                }
                if self.blocked() {
                    return self.fault(ForkFault::Blocked { length: l });
                }
                if elapsed > c.timeout {
                    return self.fault(ForkFault::Timeout);
                }
                c.lift_voltage
            }
            ForkState::Carrying => {
                let error = c.l_lifted - l;
                let u = if error > c.block_min_error {
                    c.max_voltage
                } else {
                    self.pi(error, c.max_voltage)
                };
                if error.abs() <= c.tolerance {
                    let since = *self.settled_since.get_or_insert(self.t);
                    if self.t - since >= c.settle_time - 1e-9 {
                        self.state = ForkState::Holding(ForkTarget::Lifted);
                        self.hold_length = c.l_lifted;
                        event = Some(ForkEvent::Reached(ForkTarget::Lifted));
                    }
                } else {
                    self.settled_since = None;
                }
                if error.abs() > c.block_min_error && self.blocked() {
                    return self.fault(ForkFault::Blocked { length: l });
                }
                if elapsed > c.timeout {
                    return self.fault(ForkFault::Timeout);
                }
                u
            }
            ForkState::Refused | ForkState::Stopped => {
                let error = self.hold_length - l;
                self.pi(error, c.max_voltage)
            }
        };
        self.last_voltage = voltage;
        Ok(ForkOutput {
            voltage,
            state: self.state,
            event,
        })
    }
}

/// Parameters of the simulated mechanism.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ForkPlantParams {
    /// Wire geometry.
    pub geometry: ForkGeometry,
    /// Supply scaling of the commanded voltage (battery state), 1.0 nominal.
    pub supply_scale: f64,
    /// Motor torque constant (N m/A).
    pub k_t: f64,
    /// Motor back-EMF constant (V s/rad).
    pub k_e: f64,
    /// Winding resistance (ohm).
    pub resistance: f64,
    /// Gear ratio.
    pub gear_ratio: f64,
    /// Gear efficiency.
    pub efficiency: f64,
    /// Rotor inertia (kg m^2).
    pub motor_inertia: f64,
    /// Fork inertia about the pivot (kg m^2).
    pub fork_inertia: f64,
    /// Fork weight moment about the pivot at angle 0 (N m).
    pub fork_moment: f64,
    /// Viscous friction at the pivot (N m s).
    pub viscous: f64,
    /// Coulomb friction at the pivot (N m).
    pub coulomb: f64,
    /// Hard stops `[min, max]` of the fork angle (rad).
    pub limits: [f64; 2],
    /// Encoder resolution (m).
    pub encoder_resolution: f64,
    /// Encoder noise standard deviation (m).
    pub encoder_noise: f64,
}

impl Default for ForkPlantParams {
    fn default() -> Self {
        Self {
            geometry: ForkGeometry::REFERENCE,
            supply_scale: 1.0,
            k_t: 0.03,
            k_e: 0.03,
            resistance: 1.0,
            gear_ratio: 400.0,
            efficiency: 0.7,
            motor_inertia: 1e-5,
            fork_inertia: 0.5,
            fork_moment: 7.4,
            viscous: 0.5,
            coulomb: 1.0,
            limits: [-0.05, 1.3],
            encoder_resolution: 5e-5,
            encoder_noise: 2e-5,
        }
    }
}

/// A trolley in front of the fork.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrolleyLoad {
    /// Trolley mass (kg).
    pub mass: f64,
    /// Fork angle at which the fork meets the frame (rad).
    pub contact_angle: f64,
    /// Share of the weight the fork takes when the rear is lifted (the front wheels carry the rest).
    pub share: f64,
    /// Lever arm of the load about the pivot (m).
    pub lever: f64,
}

/// An injected encoder fault.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum EncoderFaultKind {
    /// The reading jumps by this offset (m) and stays offset.
    Jump(f64),
    /// The reading is replaced by this value (m), e.g. a snapped wire reading 0.
    Stuck(f64),
    /// The reading becomes NaN.
    NotANumber,
}

/// The simulated fork.
#[derive(Clone, Debug)]
pub struct ForkPlant {
    /// Parameters.
    pub params: ForkPlantParams,
    /// The trolley, if one is in front of the fork.
    pub load: Option<TrolleyLoad>,
    /// Time at which the fork jams (it stops dead and stays stopped).
    pub jam_at: Option<f64>,
    /// Encoder fault from a time on.
    pub encoder_fault: Option<(f64, EncoderFaultKind)>,
    phi: f64,
    omega: f64,
    t: f64,
    rng: ChaCha8Rng,
}

impl ForkPlant {
    /// A fork at angle `phi`, at rest.
    #[must_use]
    pub fn new(params: ForkPlantParams, phi: f64, seed: u64) -> Self {
        Self {
            params,
            load: None,
            jam_at: None,
            encoder_fault: None,
            phi,
            omega: 0.0,
            t: 0.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Fork angle (rad).
    #[must_use]
    pub fn angle(&self) -> f64 {
        self.phi
    }

    /// Simulation time (s).
    #[must_use]
    pub fn time(&self) -> f64 {
        self.t
    }

    /// True wire length (m).
    #[must_use]
    pub fn wire_length(&self) -> f64 {
        self.params.geometry.wire_length(self.phi)
    }

    /// Whether the fork carries the trolley's weight.
    #[must_use]
    pub fn load_taken(&self) -> bool {
        self.load.is_some_and(|l| self.phi > l.contact_angle + 0.03)
    }

    fn load_torque(&self, phi: f64) -> f64 {
        self.load.map_or(0.0, |l| {
            let engaged = ((phi - l.contact_angle) / 0.03).clamp(0.0, 1.0);
            engaged * l.mass * G * l.share * l.lever * phi.cos()
        })
    }

    /// Advances by `dt` with motor voltage `voltage` (1 ms internal steps).
    pub fn step(&mut self, voltage: f64, dt: f64) {
        let p = self.params;
        let n = ((dt / 0.0005).ceil() as usize).max(1);
        let h = dt / n as f64;
        let inertia = p.fork_inertia + p.gear_ratio * p.gear_ratio * p.motor_inertia;
        let u = voltage.clamp(-12.0, 12.0) * p.supply_scale;
        for _ in 0..n {
            self.t += h;
            if self.jam_at.is_some_and(|tj| self.t >= tj) {
                self.omega = 0.0;
                continue;
            }
            let current = (u - p.k_e * p.gear_ratio * self.omega) / p.resistance;
            let motor = p.efficiency * p.gear_ratio * p.k_t * current;
            let gravity = (p.fork_moment * self.phi.cos()) + self.load_torque(self.phi);
            let friction = p.viscous * self.omega + p.coulomb * (self.omega / 0.01).tanh();
            let acc = (motor - gravity - friction) / inertia;
            self.omega += acc * h;
            self.phi += self.omega * h;
            if self.phi < p.limits[0] {
                self.phi = p.limits[0];
                self.omega = self.omega.max(0.0);
            } else if self.phi > p.limits[1] {
                self.phi = p.limits[1];
                self.omega = self.omega.min(0.0);
            }
        }
    }

    /// An encoder reading: quantised length plus noise, or the injected fault.
    pub fn read_encoder(&mut self) -> f64 {
        let p = self.params;
        let noisy = self.wire_length() + p.encoder_noise * standard_normal(&mut self.rng);
        let q = if p.encoder_resolution > 0.0 {
            (noisy / p.encoder_resolution).round() * p.encoder_resolution
        } else {
            noisy
        };
        match self.encoder_fault {
            Some((at, kind)) if self.t >= at => match kind {
                EncoderFaultKind::Jump(offset) => q + offset,
                EncoderFaultKind::Stuck(v) => v,
                EncoderFaultKind::NotANumber => f64::NAN,
            },
            _ => q,
        }
    }
}

/// Outcome of one simulated lift trial (see [`run_lift_trial`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LiftTrial {
    /// Whether a trolley was present.
    pub trolley: bool,
    /// Whether the controller confirmed the grasp.
    pub confirmed: bool,
    /// Whether it refused.
    pub refused: bool,
    /// Whether the plant really carries the trolley at the end.
    pub lifted: bool,
    /// Fault, if any.
    pub fault: Option<ForkFault>,
    /// Time from the lift command to the grasp decision (s).
    pub decision_time: f64,
}

/// Runs lowered → engage → lift on `plant` with `controller`; stops at the lifted hold, a
/// refusal, a fault, or after `max_time` seconds.
pub fn run_lift_trial(
    plant: &mut ForkPlant,
    controller: &mut ForkController,
    max_time: f64,
) -> LiftTrial {
    let dt = controller.config().dt;
    let mut trial = LiftTrial {
        trolley: plant.load.is_some(),
        confirmed: false,
        refused: false,
        lifted: false,
        fault: None,
        decision_time: f64::NAN,
    };
    if let Err(f) = controller.command(ForkCommand::Engage) {
        trial.fault = Some(f);
        return trial;
    }
    let mut lift_started: Option<f64> = None;
    let steps = (max_time / dt).ceil() as usize;
    for _ in 0..steps {
        let reading = plant.read_encoder();
        match controller.step(reading) {
            Ok(out) => {
                plant.step(out.voltage, dt);
                match out.event {
                    Some(ForkEvent::Reached(ForkTarget::Engaged)) => {
                        let _ = controller.command(ForkCommand::Lift);
                        lift_started = Some(controller.time());
                    }
                    Some(ForkEvent::GraspConfirmed) => {
                        trial.confirmed = true;
                        trial.decision_time = controller.time() - lift_started.unwrap_or(0.0);
                    }
                    Some(ForkEvent::GraspRefused) => {
                        trial.refused = true;
                        trial.decision_time = controller.time() - lift_started.unwrap_or(0.0);
                        break;
                    }
                    Some(ForkEvent::Reached(ForkTarget::Lifted)) => break,
                    _ => {}
                }
            }
            Err(f) => {
                plant.step(0.0, dt);
                trial.fault = Some(f);
                break;
            }
        }
    }
    trial.lifted = plant.load_taken();
    trial
}

/// A randomised plant for lift trials: supply 95-105 %, friction, fork inertia and encoder noise
/// varied; with `trolley`, a 25-40 kg trolley whose frame is met between 0.2 and 0.3 rad.
#[must_use]
pub fn randomized_plant(seed: u64, trolley: bool) -> ForkPlant {
    use crate::noise::uniform;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_f0c5);
    let params = ForkPlantParams {
        supply_scale: uniform(&mut rng, 0.95, 1.05),
        coulomb: uniform(&mut rng, 0.5, 1.5),
        viscous: uniform(&mut rng, 0.3, 0.8),
        fork_inertia: uniform(&mut rng, 0.4, 0.6),
        fork_moment: uniform(&mut rng, 6.5, 8.5),
        ..ForkPlantParams::default()
    };
    let mut plant = ForkPlant::new(params, uniform(&mut rng, 0.0, 0.03), seed);
    if trolley {
        plant.load = Some(TrolleyLoad {
            mass: uniform(&mut rng, 25.0, 40.0),
            contact_angle: uniform(&mut rng, 0.2, 0.3),
            share: 0.5,
            lever: 0.3,
        });
    }
    plant
}
