//! The planner: packs the parameters of the generated NMPC problems (goal, the M nearest
//! obstacles and people with their predicted positions, the trolley point of the field-of-view
//! constraint), calls the solver (full SQP from the shifted previous solution, or one real-time
//! iteration), and returns the first control, or a safe braking command when the solver fails.
//!
//! The first control then passes the braking-distance [`governor`](super::governor), which scales
//! the command where the base could not stop short of an obstacle.
//!
//! Obstacles are given with their own radius; the planner adds the robot's radius and a margin
//! (the return problem adds its two-disc footprint itself). Headings are unwrapped so that the
//! goal heading is the one nearest to the robot's.

use std::time::Instant;

use generated::{OBSTACLES, PARKED_OBSTACLE, approach_parameters, dock_parameters};
use runtime::OcpProblem;
use runtime::sqp::{
    Convexification, Globalization, Sqp, SqpError, SqpSettings, SqpStart, SqpStatus,
};
use serde::Serialize;

use super::governor::{FootprintDisc, GovernorConfig, govern};
use crate::perception::model::wrap_angle;

/// Radius of the robot's footprint disc (m), as in the return problem.
pub const ROBOT_RADIUS: f64 = 0.35;
/// Distance from the robot's centre to the carried trolley's centre (m).
pub const CARRIED_TROLLEY_OFFSET: f64 = 0.8;
/// Radius of the carried trolley's disc (m).
pub const CARRIED_TROLLEY_RADIUS: f64 = 0.55;

/// Obstacles already closer than their grown radius are shrunk to this much short of the
/// robot's current position (m).
pub const FEASIBILITY_GAP: f64 = 0.005;
/// The margin (m) that is never given up, even when the robot is already inside the full one.
pub const HARD_MARGIN: f64 = 0.04;

/// Which generated problem plans.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum PlanStage {
    /// `generated::Approach` (N = 40).
    Approach,
    /// `generated::Dock` (N = 40), field of view kept on the trolley point.
    Dock,
    /// `generated::ReturnTrolleyN20`, trolley attached.
    Return,
}

/// How the NMPC is solved at every control step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum SolveMode {
    /// Full SQP from the shifted previous solution (iteration and time limited).
    Sqp,
    /// One real-time iteration per step (a full solve after a stage change or a failure).
    Rti,
}

/// How the generated problems keep the robot away from obstacles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Constraints {
    /// Discrete-time obstacle CBFs `h(x_{k+1}) >= (1 - 0.3) h(x_k)` (`generated::approach`, ...).
    Cbf,
    /// Plain distance constraints `h(x_k) >= 0` at every step (`generated::approach_dist`, ...):
    /// the baseline.
    Distance,
}

/// An obstacle seen by the robot (world frame).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ObstacleDisc {
    /// Centre.
    pub centre: [f64; 2],
    /// Own radius (m), without the robot's.
    pub radius: f64,
    /// Velocity (m/s), zero for static obstacles.
    pub velocity: [f64; 2],
}

/// Planner settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlannerConfig {
    /// SQP settings (`max_time` is enforced with the wall clock; the default has none, so that
    /// a run is deterministic for a seed, and caps the iterations instead).
    pub sqp: SqpSettings,
    /// Solve mode.
    pub mode: SolveMode,
    /// Obstacle constraints of the generated problems.
    pub constraints: Constraints,
    /// Safety margin added to every obstacle (m).
    pub margin: f64,
    /// Moving obstacles are placed where they will be after this time (s) ...
    pub predict_time: f64,
    /// ... and grown by their speed times this time (s), so their current position stays covered.
    pub predict_grow: f64,
    /// A result whose constraint violation exceeds this is not applied ...
    pub max_violation: f64,
    /// ... unless it is below this and its first control passes [`first_step_safe`] (equal to
    /// `max_violation` by default: the check is off).
    pub max_violation_first_step_checked: f64,
    /// After a failed solve, the next (cold) solve may take this many times the SQP's
    /// iteration limit: a cold start from standing still is feasible, but ten iterations may
    /// not bring it back to feasibility, and the same cold solve would fail again.
    pub retry_iterations_factor: u32,
    /// The braking-distance speed governor applied to every command (`None`: off).
    pub governor: Option<GovernorConfig>,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            // The solver's conservative settings: in the closed loop with AMCL and tracked
            // obstacles (`trolley batch --seeds 0..50 --localization amcl`, 2026-12-15) they
            // gave 47/50 against 42/50 with the defaults (exact Hessian blocks first, inexact
            // early QPs, QPs started from the last solution), whose speed the 100 ms period
            // does not need. Likewise the l1 merit line search: with the filter line search
            // the truth batch (`trolley batch --seeds 0..50`) had 47/50 against 48/50.
            sqp: SqpSettings::default()
                .with_max_iter(10)
                .with_tol(1e-5)
                .with_globalization(Globalization::MeritLineSearch)
                .with_convexification(Convexification::Always)
                .with_inexact_qp(0.0, 0.0)
                .with_reuse_qp_solution(false),
            mode: SolveMode::Sqp,
            constraints: Constraints::Cbf,
            margin: 0.1,
            predict_time: 0.4,
            predict_grow: 0.45,
            max_violation: 1e-3,
            // off by default: 0.05 gave 45/50 done but one run touched a person (seeds 1..50)
            max_violation_first_step_checked: 1e-3,
            retry_iterations_factor: 5,
            governor: Some(GovernorConfig::default()),
        }
    }
}

/// One planning request.
#[derive(Clone, Copy, Debug)]
pub struct PlanRequest<'a> {
    /// Stage.
    pub stage: PlanStage,
    /// Robot pose `(x, y, heading)`.
    pub x0: [f64; 3],
    /// Measured forward speed (m/s) and turn rate (rad/s) of the base, for the governor.
    pub velocity: [f64; 2],
    /// Goal pose.
    pub goal: [f64; 3],
    /// Obstacles and people.
    pub obstacles: &'a [ObstacleDisc],
    /// Trolley point kept in view (dock only).
    pub target: [f64; 2],
}

/// What the planner returned.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Plan {
    /// The command `(v, w)`.
    pub cmd: [f64; 2],
    /// Solver status.
    pub status: SolveOutcome,
    /// Whether the safe braking command replaced the solver's.
    pub fallback: bool,
    /// Whether the governor scaled the solver's command down.
    pub speed_capped: bool,
    /// Wall time of the solve (s).
    pub solve_time: f64,
    /// SQP iterations.
    pub iterations: u32,
    /// Field-of-view slack of the first stage (dock only; 0 otherwise).
    pub fov_slack: f64,
    /// The solver's own status (`QpFailure`, `Infeasible`, ...), or `Violation` when a
    /// returned iterate violates the constraints.
    pub detail: &'static str,
}

/// The solver status as recorded (a serialisable copy of [`SqpStatus`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, PartialOrd, Ord)]
pub enum SolveOutcome {
    /// Converged.
    Converged,
    /// Iteration limit, result applied.
    MaxIterations,
    /// Time limit, result applied.
    TimeLimit,
    /// One real-time iteration.
    RealTimeStep,
    /// The solver failed (QP failure, infeasible, non-finite, invalid input, or a result
    /// violating the constraints): braking.
    Failed,
}

/// The solvers of one set of generated problems.
enum Solvers {
    Cbf {
        approach: Box<generated::approach::Solver>,
        dock: Box<generated::dock::Solver>,
        ret: Box<generated::return_trolley_n20::Solver>,
    },
    Distance {
        approach: Box<generated::approach_dist::Solver>,
        dock: Box<generated::dock_dist::Solver>,
        ret: Box<generated::return_trolley_dist_n20::Solver>,
    },
}

/// The NMPC planner: one boxed solver per generated problem.
pub struct Planner {
    config: PlannerConfig,
    solvers: Solvers,
    last: Option<PlanStage>,
    heading: Option<f64>,
    failures: u32,
}

impl std::fmt::Debug for Planner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Planner")
            .field("config", &self.config)
            .field("last", &self.last)
            .field("failures", &self.failures)
            .finish_non_exhaustive()
    }
}

impl Planner {
    /// A planner with `config`.
    ///
    /// # Errors
    /// The solver settings are invalid.
    pub fn new(config: PlannerConfig) -> Result<Self, PlannerError> {
        if config.governor.is_some_and(|g| !g.is_valid()) {
            return Err(PlannerError::Governor);
        }
        let s = config.sqp;
        let solvers = match config.constraints {
            Constraints::Cbf => Solvers::Cbf {
                approach: boxed(|| Sqp::new(s))?,
                dock: boxed(|| Sqp::new(s))?,
                ret: boxed(|| Sqp::new(s))?,
            },
            Constraints::Distance => Solvers::Distance {
                approach: boxed(|| Sqp::new(s))?,
                dock: boxed(|| Sqp::new(s))?,
                ret: boxed(|| Sqp::new(s))?,
            },
        };
        Ok(Self {
            config,
            solvers,
            last: None,
            heading: None,
            failures: 0,
        })
    }

    /// The settings.
    #[must_use]
    pub fn config(&self) -> &PlannerConfig {
        &self.config
    }

    /// Consecutive failed solves.
    #[must_use]
    pub fn consecutive_failures(&self) -> u32 {
        self.failures
    }

    /// Forgets the warm start: the next solve starts cold.
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// The obstacle slots of `request`: the [`OBSTACLES`] nearest (by surface distance to the
    /// footprint), moving ones at their predicted position, radii grown by the footprint (except
    /// for the return problem) and the margin; unused slots parked.
    #[must_use]
    pub fn obstacle_slots(&self, request: &PlanRequest<'_>) -> [[f64; 3]; OBSTACLES] {
        let c = &self.config;
        let [x, y, th] = request.x0;
        let carried = [
            x + CARRIED_TROLLEY_OFFSET * th.cos(),
            y + CARRIED_TROLLEY_OFFSET * th.sin(),
        ];
        let grow = match request.stage {
            PlanStage::Return => c.margin,
            PlanStage::Approach | PlanStage::Dock => ROBOT_RADIUS + c.margin,
        };
        let mut slots: Vec<(f64, [f64; 3])> = request
            .obstacles
            .iter()
            .filter(|o| o.centre.iter().chain(&o.velocity).all(|v| v.is_finite()))
            .map(|o| {
                let speed = o.velocity[0].hypot(o.velocity[1]);
                let cx = o.centre[0] + o.velocity[0] * c.predict_time;
                let cy = o.centre[1] + o.velocity[1] * c.predict_time;
                let r = o.radius + speed * c.predict_grow;
                let to_robot = (cx - x).hypot(cy - y);
                let mut d = to_robot - r - ROBOT_RADIUS;
                // inside the margin an obstacle is taken no closer than it is (h(x0) >= 0, so
                // standing still stays feasible and the CBFs only forbid getting closer), but
                // never closer than its own radius plus the hard margin
                let mut r_max = to_robot - ROBOT_RADIUS - FEASIBILITY_GAP;
                if request.stage == PlanStage::Return {
                    let to_trolley = (cx - carried[0]).hypot(cy - carried[1]);
                    d = d.min(to_trolley - r - CARRIED_TROLLEY_RADIUS);
                    r_max = r_max.min(to_trolley - CARRIED_TROLLEY_RADIUS - FEASIBILITY_GAP);
                    let hard = o.radius + HARD_MARGIN;
                    (d, [cx, cy, (r + grow).min(r_max).max(hard)])
                } else {
                    let hard = o.radius + ROBOT_RADIUS + HARD_MARGIN;
                    (d, [cx, cy, (r + grow).min(r_max + ROBOT_RADIUS).max(hard)])
                }
            })
            .collect();
        slots.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut out = [PARKED_OBSTACLE; OBSTACLES];
        for (slot, (_, o)) in out.iter_mut().zip(slots) {
            *slot = o;
        }
        out
    }

    /// The command `cmd` for the base at `pose` (x, y, heading) with the measured `velocity`
    /// (v, w) after the planner's braking-distance governor, with the footprint of `stage`,
    /// and whether the governor scaled it: every command of [`Planner::plan`] passes here, and
    /// so must any other motion the mission commands near obstacles (backing off). Unchanged
    /// without a governor ([`PlannerConfig::governor`] `None`).
    #[must_use]
    pub fn govern(
        &self,
        stage: PlanStage,
        pose: &[f64; 3],
        velocity: [f64; 2],
        cmd: [f64; 2],
        obstacles: &[ObstacleDisc],
    ) -> ([f64; 2], bool) {
        match &self.config.governor {
            Some(g) => govern(g, pose, velocity, cmd, footprint(stage), obstacles),
            None => (cmd, false),
        }
    }

    /// Plans one control step.
    pub fn plan(&mut self, request: &PlanRequest<'_>) -> Plan {
        // unwrap the heading so that x0 is continuous and the goal heading is the nearest one
        let th = match self.heading {
            Some(prev) if self.last.is_some() => prev + wrap_angle(request.x0[2] - prev),
            _ => request.x0[2],
        };
        self.heading = Some(th);
        let x0 = [request.x0[0], request.x0[1], th];
        let goal = [
            request.goal[0],
            request.goal[1],
            th + wrap_angle(request.goal[2] - th),
        ];
        let obstacles = self.obstacle_slots(request);
        let start = if self.last == Some(request.stage) {
            SqpStart::Shifted
        } else {
            SqpStart::Cold
        };
        let config = self.config;
        let mode = config.mode;
        let sqp = if self.failures > 0 {
            let max_iter = config
                .sqp
                .max_iter
                .saturating_mul(config.retry_iterations_factor.max(1));
            config.sqp.with_max_iter(max_iter)
        } else {
            config.sqp
        };
        let (status, cmd, iterations, violation, slack, time) = match request.stage {
            PlanStage::Approach | PlanStage::Return => {
                let p = approach_parameters(goal, &obstacles);
                let ret = request.stage == PlanStage::Return;
                match &mut self.solvers {
                    Solvers::Cbf { ret: s, .. } if ret => run(s, &x0, &p, start, mode, &sqp),
                    Solvers::Cbf { approach: s, .. } => run(s, &x0, &p, start, mode, &sqp),
                    Solvers::Distance { ret: s, .. } if ret => run(s, &x0, &p, start, mode, &sqp),
                    Solvers::Distance { approach: s, .. } => run(s, &x0, &p, start, mode, &sqp),
                }
            }
            PlanStage::Dock => {
                let p = dock_parameters(goal, &obstacles, request.target);
                match &mut self.solvers {
                    Solvers::Cbf { dock, .. } => run(dock, &x0, &p, start, mode, &sqp),
                    Solvers::Distance { dock, .. } => run(dock, &x0, &p, start, mode, &sqp),
                }
            }
        };
        let outcome = match status {
            SqpStatus::Converged => SolveOutcome::Converged,
            SqpStatus::MaxIterations => SolveOutcome::MaxIterations,
            SqpStatus::TimeLimit => SolveOutcome::TimeLimit,
            SqpStatus::RealTimeStep => SolveOutcome::RealTimeStep,
            _ => SolveOutcome::Failed,
        };
        // an iterate that is not yet feasible over the whole horizon is still applied when its
        // first control keeps every obstacle CBF of the first step (checked on the exact model)
        let usable = outcome != SolveOutcome::Failed
            && cmd.iter().all(|c| c.is_finite())
            && (violation <= config.max_violation
                || (violation <= config.max_violation_first_step_checked
                    && first_step_safe(request.stage, &x0, cmd, &obstacles, config.constraints)));
        let detail = match status {
            _ if outcome != SolveOutcome::Failed && !usable => "Violation",
            SqpStatus::Unsolved => "Unsolved",
            SqpStatus::Converged => "Converged",
            SqpStatus::MaxIterations => "MaxIterations",
            SqpStatus::TimeLimit => "TimeLimit",
            SqpStatus::QpFailure => "QpFailure",
            SqpStatus::Infeasible => "Infeasible",
            SqpStatus::NonFinite => "NonFinite",
            SqpStatus::InvalidInput => "InvalidInput",
            SqpStatus::RealTimeStep => "RealTimeStep",
        };
        if usable {
            self.failures = 0;
            self.last = Some(request.stage);
            let (cmd, speed_capped) =
                self.govern(request.stage, &x0, request.velocity, cmd, request.obstacles);
            Plan {
                cmd,
                status: outcome,
                fallback: false,
                speed_capped,
                solve_time: time,
                iterations,
                fov_slack: slack,
                detail,
            }
        } else {
            // brake (the base ramps down at its deceleration limit) and retry cold next time
            self.failures += 1;
            self.last = None;
            Plan {
                cmd: [0.0, 0.0],
                status: SolveOutcome::Failed,
                fallback: true,
                speed_capped: false,
                solve_time: time,
                iterations,
                fov_slack: 0.0,
                detail,
            }
        }
    }
}

/// Whether the control `u` applied for one step from `x0` keeps the discrete obstacle CBF
/// `h(x1) >= (1 - lambda) h(x0)` of every slot (both footprint discs for the return stage), on
/// the exact unicycle model; with [`Constraints::Distance`], `h(x1) >= 0`.
#[must_use]
pub fn first_step_safe(
    stage: PlanStage,
    x0: &[f64; 3],
    u: [f64; 2],
    slots: &[[f64; 3]; OBSTACLES],
    constraints: Constraints,
) -> bool {
    const DT: f64 = 0.1;
    let rate = match constraints {
        Constraints::Cbf => 0.3,
        Constraints::Distance => 1.0,
    };
    let [x, y, th] = *x0;
    let [v, w] = u;
    let x1 = if w.abs() < 1e-9 {
        [x + v * DT * th.cos(), y + v * DT * th.sin(), th]
    } else {
        let r = v / w;
        [
            x + r * ((th + w * DT).sin() - th.sin()),
            y - r * ((th + w * DT).cos() - th.cos()),
            th + w * DT,
        ]
    };
    let discs: &[(f64, f64)] = match stage {
        PlanStage::Return => &[
            (0.0, ROBOT_RADIUS),
            (CARRIED_TROLLEY_OFFSET, CARRIED_TROLLEY_RADIUS),
        ],
        PlanStage::Approach | PlanStage::Dock => &[(0.0, 0.0)],
    };
    slots.iter().all(|o| {
        discs.iter().all(|&(offset, extra)| {
            let h = |s: &[f64; 3]| {
                let px = s[0] + offset * s[2].cos();
                let py = s[1] + offset * s[2].sin();
                (px - o[0]).powi(2) + (py - o[1]).powi(2) - (o[2] + extra).powi(2)
            };
            h(&x1) >= (1.0 - rate) * h(x0) - 1e-9
        })
    })
}

/// A planner set-up error.
#[derive(Debug, thiserror::Error)]
pub enum PlannerError {
    /// The solver settings are invalid.
    #[error("solver settings: {0}")]
    Solver(SqpError),
    /// The governor settings are invalid.
    #[error(
        "governor settings: the decelerations and the period must be positive and finite, the margins finite with 0 <= hard_margin <= margin"
    )]
    Governor,
}

impl From<SqpError> for PlannerError {
    fn from(e: SqpError) -> Self {
        Self::Solver(e)
    }
}

/// The footprint of `stage` as the governor checks it: the robot's disc, and the carried
/// trolley's on the way back.
fn footprint(stage: PlanStage) -> &'static [FootprintDisc] {
    const ROBOT: FootprintDisc = FootprintDisc {
        offset: 0.0,
        radius: ROBOT_RADIUS,
    };
    match stage {
        PlanStage::Approach | PlanStage::Dock => &[ROBOT],
        PlanStage::Return => &[
            ROBOT,
            FootprintDisc {
                offset: CARRIED_TROLLEY_OFFSET,
                radius: CARRIED_TROLLEY_RADIUS,
            },
        ],
    }
}

/// A solver made in its own stack frame and moved to the heap: the solvers are a few hundred
/// kilobytes each, and six temporaries in one frame overflow a test thread's stack.
#[inline(never)]
fn boxed<T>(make: impl FnOnce() -> Result<T, SqpError>) -> Result<Box<T>, SqpError> {
    Ok(Box::new(make()?))
}

type Outcome = (SqpStatus, [f64; 2], u32, f64, f64, f64);

fn run<P: OcpProblem, const N: usize, const NU: usize, const NG: usize>(
    sqp: &mut Sqp<P, N, 3, NU, NG, 0>,
    x0: &[f64; 3],
    p: &[f64],
    start: SqpStart,
    mode: SolveMode,
    settings: &SqpSettings,
) -> Outcome {
    if sqp.settings() != settings {
        // the settings were validated when the planner was made; only max_iter differs
        let _ = sqp.set_settings(*settings);
    }
    let t0 = Instant::now();
    let mut clock = || t0.elapsed().as_secs_f64();
    let status = match (mode, start) {
        (SolveMode::Rti, SqpStart::Shifted) => match sqp.rti_preparation(p, true) {
            SqpStatus::Unsolved => sqp.rti_feedback(x0),
            failed => failed,
        },
        _ => sqp.solve_with_clock(x0, p, start, &mut clock),
    };
    let time = t0.elapsed().as_secs_f64();
    let u = sqp.first_input();
    let info = sqp.info();
    let slack = if NU > 2 { u[NU - 1] } else { 0.0 };
    let cmd = [
        u.first().copied().unwrap_or(0.0),
        u.get(1).copied().unwrap_or(0.0),
    ];
    (
        status,
        cmd,
        info.iterations,
        info.max_violation,
        slack,
        time,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(obstacles: &[ObstacleDisc]) -> PlanRequest<'_> {
        PlanRequest {
            stage: PlanStage::Approach,
            x0: [0.0, 0.0, 0.0],
            velocity: [0.0, 0.0],
            goal: [3.0, 0.0, 0.0],
            obstacles,
            target: [0.0, 0.0],
        }
    }

    #[test]
    fn nearest_obstacles_fill_the_slots_with_margin_and_prediction() {
        let planner = Planner::new(PlannerConfig::default()).unwrap();
        let mut obs: Vec<ObstacleDisc> = (0..12)
            .map(|i| ObstacleDisc {
                centre: [2.0 + f64::from(i), 3.0],
                radius: 0.2,
                velocity: [0.0, 0.0],
            })
            .collect();
        obs.push(ObstacleDisc {
            centre: [1.0, -1.0],
            radius: 0.25,
            velocity: [0.0, 1.0],
        });
        let slots = planner.obstacle_slots(&request(&obs));
        // the person comes first, moved ahead 0.4 s and grown by 0.45 m
        assert!((slots[0][1] - -0.6).abs() < 1e-12);
        assert!((slots[0][2] - (0.25 + 0.45 + ROBOT_RADIUS + 0.1)).abs() < 1e-12);
        assert!((slots[1][0] - 2.0).abs() < 1e-12);
        assert!((slots[7][0] - 8.0).abs() < 1e-12);
        let few = planner.obstacle_slots(&request(&obs[..1]));
        assert_eq!(few[1], PARKED_OBSTACLE);
    }

    #[test]
    fn solver_failure_gives_the_braking_command_then_retries_cold() {
        let mut planner = Planner::new(PlannerConfig::default()).unwrap();
        let mut bad = request(&[]);
        bad.goal = [f64::NAN, 0.0, 0.0];
        let plan = planner.plan(&bad);
        assert!(plan.fallback);
        assert_eq!(plan.status, SolveOutcome::Failed);
        assert_eq!(plan.cmd, [0.0, 0.0]);
        assert_eq!(planner.consecutive_failures(), 1);
        let plan = planner.plan(&request(&[]));
        assert!(!plan.fallback, "{plan:?}");
        assert!(plan.cmd[0] > 0.1, "drives towards the goal: {plan:?}");
        assert_eq!(planner.consecutive_failures(), 0);
    }

    #[test]
    fn distance_constraint_planner_plans_with_its_own_problems() {
        let config = PlannerConfig {
            constraints: Constraints::Distance,
            ..PlannerConfig::default()
        };
        let mut planner = Planner::new(config).unwrap();
        let obs = [ObstacleDisc {
            centre: [1.5, 0.9],
            radius: 0.3,
            velocity: [0.0, 0.0],
        }];
        for stage in [PlanStage::Approach, PlanStage::Dock, PlanStage::Return] {
            let mut r = request(&obs);
            r.stage = stage;
            r.target = [4.0, 0.0];
            let plan = planner.plan(&r);
            assert!(!plan.fallback, "{stage:?}: {plan:?}");
            assert!(
                plan.cmd[0] > 0.05,
                "{stage:?} drives towards the goal: {plan:?}"
            );
        }
    }

    #[test]
    fn the_governor_scales_a_command_the_base_could_not_brake_from() {
        // 0.45 m ahead: braking from 1 m/s takes 0.5 m
        let post = [ObstacleDisc {
            centre: [0.9, 0.0],
            radius: 0.1,
            velocity: [0.0, 0.0],
        }];
        let mut moving = request(&post);
        moving.velocity = [1.0, 0.0];
        let mut planner = Planner::new(PlannerConfig::default()).unwrap();
        let governed = planner.plan(&moving);
        assert!(governed.speed_capped && !governed.fallback, "{governed:?}");
        // no command stops the base 5 cm short, so it brakes as hard as it can
        assert_eq!(governed.cmd[0], 0.0, "{governed:?}");
        let mut free = Planner::new(PlannerConfig {
            governor: None,
            ..PlannerConfig::default()
        })
        .unwrap();
        let ungoverned = free.plan(&moving);
        assert!(!ungoverned.speed_capped);
        assert!(
            ungoverned.cmd[0] > governed.cmd[0],
            "{ungoverned:?} {governed:?}"
        );
        let bad = PlannerConfig {
            governor: Some(GovernorConfig {
                decel: -1.0,
                ..GovernorConfig::default()
            }),
            ..PlannerConfig::default()
        };
        assert!(matches!(Planner::new(bad), Err(PlannerError::Governor)));
    }

    #[test]
    fn time_limit_is_enforced() {
        let config = PlannerConfig {
            sqp: SqpSettings::default().with_max_time(1e-9).with_max_iter(50),
            ..PlannerConfig::default()
        };
        let mut planner = Planner::new(config).unwrap();
        let plan = planner.plan(&request(&[]));
        assert!(
            matches!(plan.status, SolveOutcome::TimeLimit | SolveOutcome::Failed),
            "{plan:?}"
        );
        assert!(plan.solve_time < 0.5);
    }
}

#[cfg(test)]
mod first_step_tests {
    use super::*;

    #[test]
    fn first_step_check_rejects_driving_into_an_obstacle() {
        let mut slots = [PARKED_OBSTACLE; OBSTACLES];
        slots[0] = [1.0, 0.0, 0.8];
        assert!(first_step_safe(
            PlanStage::Approach,
            &[0.0, 0.0, 0.0],
            [-0.2, 0.0],
            &slots,
            Constraints::Cbf
        ));
        assert!(!first_step_safe(
            PlanStage::Approach,
            &[0.0, 0.0, 0.0],
            [1.0, 0.0],
            &slots,
            Constraints::Cbf
        ));
        // closing in at full speed breaks the CBF's decay rate but not the plain distance
        let mut near = [PARKED_OBSTACLE; OBSTACLES];
        near[0] = [1.0, 0.0, 0.8];
        let (x0, u) = ([0.0, 0.0, 0.0], [1.0, 0.0]);
        assert!(!first_step_safe(
            PlanStage::Approach,
            &x0,
            u,
            &near,
            Constraints::Cbf
        ));
        assert!(first_step_safe(
            PlanStage::Approach,
            &x0,
            u,
            &near,
            Constraints::Distance
        ));
        // carrying: the trolley 0.8 m ahead meets it first
        slots[0] = [1.6, 0.0, 0.1];
        assert!(!first_step_safe(
            PlanStage::Return,
            &[0.0, 0.0, 0.0],
            [0.6, 0.0],
            &slots,
            Constraints::Cbf
        ));
        assert!(first_step_safe(
            PlanStage::Approach,
            &[0.0, 0.0, 0.0],
            [0.6, 0.0],
            &slots,
            Constraints::Cbf
        ));
    }
}
