//! The mission: a hierarchical state machine over the stages of the paper,
//! search → approach → dock → catch → return → release → done, with recovery sub-states.
//!
//! - **Approach**: the trolley pose comes from the camera (blended into the LiDAR by
//!   [`handover::fuse`] as it comes into range) through the static-trolley [`PoseFilter`]; the
//!   goal is the pose [`MissionConfig::approach_standoff`] behind the trolley with its heading.
//! - **Dock**: LiDAR only; the goal is the catch pose computed from the LiDAR estimate, the
//!   field-of-view point is the back-plane centre. The fork is lowered on entry.
//! - **Catch**: stopped; the fork engages, then lifts with grasp detection (draw-wire encoder).
//! - **Return**: the return problem (trolley attached) drives to the return spot; **release**
//!   lowers the fork.
//!
//! Failure handling: a lost target is held (the filter's last estimate) and re-acquired; after
//! [`MissionConfig::lost_timeout`] without a measurement the mission gives up. A failed or
//! over-time solve brakes (the planner's fallback) and is retried cold; too many in a row fail
//! the mission. A blocked fork or a refused grasp lowers the fork, backs off and docks again (a
//! limited number of times). A trolley that moves while docking moves the catch goal (re-plan,
//! cold start), or sends the robot back to the approach when it moved far. A goal that lies in
//! an obstacle, or that the robot makes no progress towards, is unreachable.

use serde::Serialize;

use super::fork::{ForkCommand, ForkEvent, ForkFault, ForkTarget};
use super::planner::{ObstacleDisc, Plan, PlanRequest, PlanStage, Planner, ROBOT_RADIUS};
use super::servo::{ServoConfig, bearing_range, servo, turn_to};
use crate::perception::PlanarPose;
use crate::perception::filter::{
    FilterConfig, FilterError, FilterUpdate, PoseFilter, PoseMeasurement,
};
use crate::perception::handover::{HandoverConfig, SourceEstimate, fuse};
use crate::perception::model::{BACK_PLANE_X, wrap_angle};
use crate::perception::plane::EdgeState;

/// What drives the base in the approach, dock and return stages.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Controller {
    /// The NMPC planner (goal poses from the trolley estimate, obstacles avoided).
    Nmpc,
    /// The visual-servoing baseline ([`super::servo`]): keep the trolley centred and drive at
    /// it, stop at a distance; no obstacles, no trolley orientation.
    VisualServo,
}

/// Mission settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MissionConfig {
    /// What drives the base.
    pub controller: Controller,
    /// Visual-servoing settings (with [`Controller::VisualServo`]).
    pub servo: ServoConfig,
    /// Robot centre behind the trolley centre at the approach goal (m).
    pub approach_standoff: f64,
    /// Robot centre behind the trolley centre at the catch pose (m).
    pub catch_offset: f64,
    /// Approach goal reached within this distance (m) ...
    pub approach_tol_pos: f64,
    /// ... and heading error (rad).
    pub approach_tol_yaw: f64,
    /// Catch pose reached within this distance (m) ...
    pub dock_tol_pos: f64,
    /// ... and heading error (rad) ...
    pub dock_tol_yaw: f64,
    /// ... at a speed below this (m/s).
    pub dock_settle_speed: f64,
    /// After this long docking (s), a pose within twice the tolerances is accepted; otherwise
    /// the robot backs off and docks again.
    pub dock_timeout: f64,
    /// Return spot reached within this distance (m) and heading error (rad).
    pub return_tol: [f64; 2],
    /// Give up after this long without a trolley measurement (s).
    pub lost_timeout: f64,
    /// Give up searching (turning in place) after this long (s).
    pub search_timeout: f64,
    /// A catch goal that moved farther than this (m) re-plans from a cold start.
    pub replan_distance: f64,
    /// A trolley that moved farther than this (m) while docking sends the robot back to approach.
    pub moved_far: f64,
    /// Backing-off speed (m/s, negative) and duration (s).
    pub backoff: [f64; 2],
    /// Dock attempts before the mission fails.
    pub max_dock_attempts: u32,
    /// A goal not approached by `progress[1]` metres within `progress[0]` seconds is unreachable.
    pub progress: [f64; 2],
    /// Consecutive solver failures before the mission fails.
    pub max_solver_failures: u32,
    /// A goal farther than this (m) is replaced, for the NMPC, by the point this far along the
    /// straight line to it, with the heading of that line (approach, return and search): the
    /// horizon cannot reach a far goal, and its terminal heading would otherwise turn the robot
    /// away from the way (and the camera away from the trolley) long before it matters.
    pub intermediate_goal: f64,
    /// Control period (s).
    pub dt: f64,
    /// Camera/LiDAR hand-over.
    pub handover: HandoverConfig,
}

impl Default for MissionConfig {
    fn default() -> Self {
        Self {
            controller: Controller::Nmpc,
            servo: ServoConfig::default(),
            approach_standoff: 2.0,
            catch_offset: 0.8,
            approach_tol_pos: 0.2,
            approach_tol_yaw: 0.15,
            dock_tol_pos: 0.01,
            dock_tol_yaw: 0.01,
            dock_settle_speed: 0.01,
            dock_timeout: 30.0,
            return_tol: [0.25, 0.2],
            lost_timeout: 45.0,
            search_timeout: 60.0,
            replan_distance: 0.05,
            moved_far: 0.5,
            backoff: [-0.15, 2.5],
            max_dock_attempts: 3,
            progress: [60.0, 0.3],
            max_solver_failures: 30,
            intermediate_goal: 3.0,
            dt: 0.1,
            handover: HandoverConfig::default(),
        }
    }
}

/// Why a mission failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Failure {
    /// The trolley was never seen.
    TargetNotFound,
    /// The trolley was not measured for too long.
    TargetLost,
    /// The goal is inside an obstacle or no progress was made towards it.
    GoalUnreachable,
    /// The solver failed too many times in a row.
    PlannerFailure,
    /// Docking or the catch failed too many times.
    CatchFailed,
}

/// Mission stages (the top level of the state machine).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum Stage {
    /// Looking for the trolley: driving towards the reported location, if any, or turning in
    /// place, until the camera sees it.
    Search,
    /// Driving to the pose behind the trolley.
    Approach,
    /// Driving to the catch pose.
    Dock,
    /// Stopped, fork engaging and lifting.
    Catch,
    /// Backing off after a failed catch, before docking again.
    BackOff,
    /// Carrying the trolley to the return spot.
    Return,
    /// Lowering the fork at the return spot.
    Release,
    /// Done.
    Done,
    /// Failed.
    Failed(Failure),
}

impl Stage {
    /// A short name for tables.
    #[must_use]
    pub fn name(&self) -> &'static str {
        match self {
            Stage::Search => "search",
            Stage::Approach => "approach",
            Stage::Dock => "dock",
            Stage::Catch => "catch",
            Stage::BackOff => "back-off",
            Stage::Return => "return",
            Stage::Release => "release",
            Stage::Done => "done",
            Stage::Failed(_) => "failed",
        }
    }
}

/// Something worth logging that happened in a step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum MissionEvent {
    /// Entered a stage.
    Entered(Stage),
    /// No measurement: the last estimate is held.
    TargetHeld,
    /// Measurements are back after a hold.
    TargetReacquired,
    /// The solver failed: braking.
    SolverFallback,
    /// The fork reported a block.
    ForkBlocked,
    /// The lift found no trolley.
    GraspRefused,
    /// The trolley moved while docking: the catch goal was re-planned.
    TrolleyMoved,
}

/// The fork's report for one control step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct ForkReport {
    /// An event of the controller, if any.
    pub event: Option<ForkEvent>,
    /// A fault, if one is latched.
    pub fault: Option<ForkFault>,
}

/// What the mission sees in one control step (world frame, from localisation).
#[derive(Clone, Copy, Debug)]
pub struct MissionInput<'a> {
    /// Time (s).
    pub t: f64,
    /// Localised robot pose.
    pub pose: PlanarPose,
    /// Measured forward speed (m/s).
    pub speed: f64,
    /// Measured turn rate (rad/s).
    pub turn_rate: f64,
    /// Camera estimate of the trolley (world), if any.
    pub camera: Option<PlanarPose>,
    /// LiDAR estimate of the trolley (world) with the edges seen, if any.
    pub lidar: Option<(PlanarPose, EdgeState)>,
    /// Fork controller report.
    pub fork: ForkReport,
    /// Obstacles and people (laser).
    pub obstacles: &'a [ObstacleDisc],
}

/// What the mission commands.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MissionOutput {
    /// Base command `(v, w)`.
    pub cmd: [f64; 2],
    /// Fork command, if a new one.
    pub fork: Option<ForkCommand>,
    /// The stage after this step.
    pub stage: Stage,
    /// The planner's result, if it ran.
    pub plan: Option<Plan>,
    /// An event, if any.
    pub event: Option<MissionEvent>,
    /// Whether the braking-distance governor scaled this step's base command: the planner's
    /// ([`Plan::speed_capped`]) or the blind reversing of [`Stage::BackOff`].
    pub speed_capped: bool,
}

/// The mission state machine.
#[derive(Debug)]
pub struct Mission {
    config: MissionConfig,
    planner: Planner,
    filter: PoseFilter,
    return_goal: PlanarPose,
    stage: Stage,
    stage_since: f64,
    dock_goal_basis: Option<PlanarPose>,
    attempts: u32,
    holding: bool,
    best_distance: f64,
    best_since: f64,
    last_measurement: Option<f64>,
    settled_since: Option<f64>,
    lift_sent: bool,
    hint: Option<PlanarPose>,
    event: Option<MissionEvent>,
    fork_cmd: Option<ForkCommand>,
}

impl Mission {
    /// A mission with `config` planning with `planner`, bringing the trolley to `return_spot`.
    ///
    /// # Errors
    /// The target filter's settings are invalid.
    pub fn new(
        config: MissionConfig,
        planner: Planner,
        return_spot: PlanarPose,
    ) -> Result<Self, FilterError> {
        let filter = PoseFilter::new(FilterConfig {
            jump_distance: 0.15,
            relocate_count: 4,
            ..FilterConfig::default()
        })?;
        Ok(Self {
            config,
            planner,
            filter,
            return_goal: return_spot,
            stage: Stage::Search,
            stage_since: 0.0,
            dock_goal_basis: None,
            attempts: 0,
            holding: false,
            best_distance: f64::INFINITY,
            best_since: 0.0,
            last_measurement: None,
            settled_since: None,
            lift_sent: false,
            hint: None,
            event: None,
            fork_cmd: None,
        })
    }

    /// Sets the trolley's reported location (e.g. from the airport's trolley tracking; metres
    /// off), which the search drives towards until the camera sees the trolley.
    #[must_use]
    pub fn with_hint(mut self, hint: PlanarPose) -> Self {
        self.hint = Some(hint);
        self
    }

    /// The current stage.
    #[must_use]
    pub fn stage(&self) -> Stage {
        self.stage
    }

    /// Dock attempts started so far.
    #[must_use]
    pub fn dock_attempts(&self) -> u32 {
        self.attempts
    }

    /// The trolley estimate the mission plans with (world).
    #[must_use]
    pub fn trolley_estimate(&self) -> Option<PlanarPose> {
        self.filter.estimate().map(|e| e.pose)
    }

    /// The catch pose for a trolley at `trolley`.
    #[must_use]
    pub fn catch_pose(&self, trolley: &PlanarPose) -> PlanarPose {
        trolley.compose(&PlanarPose::new(-self.config.catch_offset, 0.0, 0.0))
    }

    /// The approach goal for a trolley at `trolley`.
    #[must_use]
    pub fn approach_goal(&self, trolley: &PlanarPose) -> PlanarPose {
        trolley.compose(&PlanarPose::new(-self.config.approach_standoff, 0.0, 0.0))
    }

    fn enter(&mut self, stage: Stage, t: f64) {
        self.stage = stage;
        self.stage_since = t;
        self.best_distance = f64::INFINITY;
        self.best_since = t;
        self.settled_since = None;
        // an event that caused the change (a block, a move) is reported rather than the entry
        if self.event.is_none() {
            self.event = Some(MissionEvent::Entered(stage));
        }
        self.planner.reset();
        match stage {
            Stage::Dock => {
                self.attempts += 1;
                self.dock_goal_basis = None;
                self.fork_cmd = Some(ForkCommand::Lower);
            }
            Stage::Catch => {
                self.lift_sent = false;
                self.fork_cmd = Some(ForkCommand::Engage);
            }
            Stage::Release => self.fork_cmd = Some(ForkCommand::Lower),
            _ => {}
        }
    }

    fn update_target(&mut self, input: &MissionInput<'_>) -> Option<FilterUpdate> {
        let range = self
            .filter
            .estimate()
            .map(|e| e.pose)
            .or(input.camera)
            .map_or(f64::INFINITY, |p| {
                (p.x - input.pose.x).hypot(p.y - input.pose.y)
            });
        let docking = matches!(self.stage, Stage::Dock | Stage::Catch | Stage::BackOff);
        let lidar = input
            .lidar
            .filter(|(_, edges)| *edges != EdgeState::Neither)
            .map(|(p, edges)| SourceEstimate::lidar(p, edges));
        let measurement = if docking {
            lidar.map(|l| PoseMeasurement {
                pose: l.pose,
                sigma_pos: l.sigma_pos,
                sigma_yaw: l.sigma_yaw,
            })
        } else {
            let camera = input.camera.map(|p| SourceEstimate::camera(p, range));
            fuse(
                &self.config.handover,
                range,
                camera.as_ref(),
                lidar.as_ref(),
            )
            .map(|f| PoseMeasurement {
                pose: f.pose,
                sigma_pos: f.sigma_pos,
                sigma_yaw: f.sigma_yaw,
            })
        };
        let update = self.filter.update(input.t, measurement.as_ref()).ok();
        let seen_close = docking && input.lidar.is_some();
        if measurement.is_some() || seen_close {
            self.last_measurement = Some(input.t);
            if self.holding {
                self.holding = false;
                self.event = Some(MissionEvent::TargetReacquired);
            }
        } else if self.filter.estimate().is_some() && !self.holding && self.stage != Stage::Return {
            self.holding = true;
            self.event = Some(MissionEvent::TargetHeld);
        }
        update
    }

    fn goal_blocked(&self, goal: &PlanarPose, obstacles: &[ObstacleDisc]) -> bool {
        obstacles.iter().any(|o| {
            o.velocity == [0.0, 0.0]
                && (o.centre[0] - goal.x).hypot(o.centre[1] - goal.y) < o.radius + ROBOT_RADIUS
        })
    }

    fn drive(
        &mut self,
        stage: PlanStage,
        input: &MissionInput<'_>,
        goal: &PlanarPose,
        target: [f64; 2],
    ) -> ([f64; 2], Option<Plan>) {
        let goal = &if stage == PlanStage::Dock {
            *goal
        } else {
            intermediate_goal(&input.pose, goal, self.config.intermediate_goal)
        };
        let plan = self.planner.plan(&PlanRequest {
            stage,
            x0: [input.pose.x, input.pose.y, input.pose.theta],
            velocity: [input.speed, input.turn_rate],
            goal: [goal.x, goal.y, goal.theta],
            obstacles: input.obstacles,
            target,
        });
        if plan.fallback {
            self.event = Some(MissionEvent::SolverFallback);
            if self.planner.consecutive_failures() >= self.config.max_solver_failures {
                self.enter(Stage::Failed(Failure::PlannerFailure), input.t);
            }
        }
        (plan.cmd, Some(plan))
    }

    /// Progress towards `distance`: `true` when none was made for too long.
    fn stalled(&mut self, t: f64, distance: f64) -> bool {
        if distance < self.best_distance - self.config.progress[1] {
            self.best_distance = distance;
            self.best_since = t;
        }
        t - self.best_since > self.config.progress[0]
    }

    /// One control step.
    pub fn step(&mut self, input: &MissionInput<'_>) -> MissionOutput {
        self.event = None;
        self.fork_cmd = None;
        let update = self.update_target(input);
        let c = self.config;
        let t = input.t;
        let mut cmd = [0.0, 0.0];
        let mut plan = None;
        let mut backoff_capped = false;
        let estimate = self.filter.estimate();
        let lost = self.last_measurement.is_none_or(|m| t - m > c.lost_timeout);
        match self.stage {
            Stage::Search => match estimate {
                Some(_) => self.enter(Stage::Approach, t),
                None if t - self.stage_since > c.search_timeout => {
                    self.enter(Stage::Failed(Failure::TargetNotFound), t);
                }
                None => match self.hint {
                    Some(h) => {
                        // stop 3 m short of the reported location, facing it
                        let (dx, dy) = (h.x - input.pose.x, h.y - input.pose.y);
                        let d = dx.hypot(dy);
                        let th = dy.atan2(dx);
                        let s = (d - 3.0).max(0.0) / d.max(1e-9);
                        let goal =
                            PlanarPose::new(input.pose.x + s * dx, input.pose.y + s * dy, th);
                        if d < 3.5 && wrap_angle(th - input.pose.theta).abs() < 0.2 {
                            cmd = [0.0, 0.5];
                        } else if c.controller == Controller::VisualServo {
                            cmd =
                                servo(&c.servo, &input.pose, [h.x, h.y], [3.0, c.servo.speed, 1.0]);
                        } else {
                            (cmd, plan) = self.drive(PlanStage::Approach, input, &goal, [0.0, 0.0]);
                        }
                    }
                    None => cmd = [0.0, 0.5],
                },
            },
            Stage::Approach => match estimate {
                None => self.enter(Stage::Search, t),
                Some(_) if lost => self.enter(Stage::Failed(Failure::TargetLost), t),
                Some(e) if c.controller == Controller::VisualServo => {
                    // keep the trolley centred, stop at the stand-off distance from it
                    let centre = [e.pose.x, e.pose.y];
                    let (bearing, range) = bearing_range(&input.pose, centre);
                    let d = (range - c.approach_standoff).abs();
                    if d < c.approach_tol_pos && bearing.abs() < c.approach_tol_yaw {
                        self.enter(Stage::Dock, t);
                    } else if self.stalled(t, d) {
                        self.enter(Stage::Failed(Failure::GoalUnreachable), t);
                    } else {
                        let s = &c.servo;
                        cmd = servo(
                            s,
                            &input.pose,
                            centre,
                            [c.approach_standoff, s.speed, s.slow_down],
                        );
                    }
                }
                Some(e) => {
                    let goal = self.approach_goal(&e.pose);
                    let d = (goal.x - input.pose.x).hypot(goal.y - input.pose.y);
                    let yaw = wrap_angle(goal.theta - input.pose.theta).abs();
                    if d < c.approach_tol_pos && yaw < c.approach_tol_yaw {
                        self.enter(Stage::Dock, t);
                    } else if self.goal_blocked(&goal, input.obstacles) || self.stalled(t, d) {
                        self.enter(Stage::Failed(Failure::GoalUnreachable), t);
                    } else {
                        (cmd, plan) = self.drive(PlanStage::Approach, input, &goal, [0.0, 0.0]);
                    }
                }
            },
            Stage::Dock => match estimate {
                None => self.enter(Stage::Search, t),
                Some(_) if lost => self.enter(Stage::Failed(Failure::TargetLost), t),
                Some(e) => {
                    let basis = *self.dock_goal_basis.get_or_insert(e.pose);
                    let moved = basis.distance(&e.pose);
                    if moved > c.moved_far {
                        self.event = Some(MissionEvent::TrolleyMoved);
                        self.enter(Stage::Approach, t);
                    } else {
                        if moved > c.replan_distance || update == Some(FilterUpdate::Relocated) {
                            // the trolley was pushed: re-plan to the new catch pose, cold
                            self.dock_goal_basis = Some(e.pose);
                            self.planner.reset();
                            self.settled_since = None;
                            self.event = Some(MissionEvent::TrolleyMoved);
                        }
                        let goal = self.catch_pose(&e.pose);
                        let back = e.pose.compose(&PlanarPose::new(BACK_PLANE_X, 0.0, 0.0));
                        // the servo's own errors: the back plane centred, at the catch range
                        let servo_stop = c.catch_offset + BACK_PLANE_X;
                        let (d, yaw) = if c.controller == Controller::VisualServo {
                            let (bearing, range) = bearing_range(&input.pose, [back.x, back.y]);
                            ((range - servo_stop).abs(), bearing.abs())
                        } else {
                            (
                                goal.distance(&input.pose),
                                goal.heading_error(&input.pose).abs(),
                            )
                        };
                        let inside = d < c.dock_tol_pos && yaw < c.dock_tol_yaw;
                        let settled = inside && input.speed.abs() < c.dock_settle_speed;
                        let late = t - self.stage_since > c.dock_timeout;
                        if settled {
                            let since = *self.settled_since.get_or_insert(t);
                            if t - since >= 0.3 {
                                self.enter(Stage::Catch, t);
                            }
                        } else {
                            self.settled_since = None;
                        }
                        if self.stage == Stage::Dock && late {
                            if d < 2.0 * c.dock_tol_pos && yaw < 2.0 * c.dock_tol_yaw {
                                self.enter(Stage::Catch, t);
                            } else {
                                self.retry_dock(t);
                            }
                        }
                        if self.stage == Stage::Dock {
                            if c.controller == Controller::VisualServo {
                                let s = &c.servo;
                                let how = [servo_stop, s.dock_speed, s.dock_slow_down];
                                cmd = servo(s, &input.pose, [back.x, back.y], how);
                            } else {
                                (cmd, plan) =
                                    self.drive(PlanStage::Dock, input, &goal, [back.x, back.y]);
                            }
                        }
                    }
                }
            },
            Stage::Catch => {
                if let Some(ForkFault::Blocked { .. }) = input.fork.fault {
                    self.event = Some(MissionEvent::ForkBlocked);
                    self.fork_cmd = Some(ForkCommand::Reset);
                    self.retry_dock(t);
                } else if input.fork.fault.is_some() {
                    self.fork_cmd = Some(ForkCommand::Reset);
                    self.retry_dock(t);
                } else {
                    match input.fork.event {
                        Some(ForkEvent::Reached(ForkTarget::Engaged)) if !self.lift_sent => {
                            self.lift_sent = true;
                            self.fork_cmd = Some(ForkCommand::Lift);
                        }
                        Some(ForkEvent::GraspRefused) => {
                            self.event = Some(MissionEvent::GraspRefused);
                            self.retry_dock(t);
                        }
                        Some(ForkEvent::Reached(ForkTarget::Lifted)) => {
                            self.enter(Stage::Return, t);
                        }
                        _ if t - self.stage_since > 20.0 => self.retry_dock(t),
                        _ => {}
                    }
                }
            }
            Stage::BackOff => {
                if t - self.stage_since < c.backoff[1] {
                    // blind reversing, held back by the governor like the planner's commands
                    (cmd, backoff_capped) = self.planner.govern(
                        PlanStage::Dock,
                        &[input.pose.x, input.pose.y, input.pose.theta],
                        [input.speed, input.turn_rate],
                        [c.backoff[0], 0.0],
                        input.obstacles,
                    );
                } else {
                    self.enter(Stage::Dock, t);
                }
            }
            Stage::Return => {
                let goal = self.return_goal;
                let d = (goal.x - input.pose.x).hypot(goal.y - input.pose.y);
                let yaw = goal.heading_error(&input.pose).abs();
                if d < c.return_tol[0] && yaw < c.return_tol[1] {
                    self.enter(Stage::Release, t);
                } else if c.controller == Controller::VisualServo {
                    // straight to the spot, then turn in place; no obstacles
                    if self.stalled(t, d) {
                        self.enter(Stage::Failed(Failure::GoalUnreachable), t);
                    } else if d < c.return_tol[0] {
                        cmd = turn_to(&c.servo, &input.pose, goal.theta);
                    } else {
                        let speed = c.servo.speed.min(0.6);
                        cmd = servo(&c.servo, &input.pose, [goal.x, goal.y], [0.0, speed, 1.0]);
                    }
                } else if self.goal_blocked(&goal, input.obstacles) || self.stalled(t, d) {
                    self.enter(Stage::Failed(Failure::GoalUnreachable), t);
                } else {
                    (cmd, plan) = self.drive(PlanStage::Return, input, &goal, [0.0, 0.0]);
                }
            }
            Stage::Release => {
                if input.fork.event == Some(ForkEvent::Reached(ForkTarget::Lowered)) {
                    self.enter(Stage::Done, t);
                }
            }
            Stage::Done | Stage::Failed(_) => {}
        }
        let speed_capped = backoff_capped || plan.as_ref().is_some_and(|p| p.speed_capped);
        MissionOutput {
            cmd,
            fork: self.fork_cmd,
            stage: self.stage,
            plan,
            event: self.event,
            speed_capped,
        }
    }

    fn retry_dock(&mut self, t: f64) {
        let reset = self.fork_cmd == Some(ForkCommand::Reset);
        if self.attempts >= self.config.max_dock_attempts {
            self.enter(Stage::Failed(Failure::CatchFailed), t);
        } else {
            self.enter(Stage::BackOff, t);
        }
        // the fault is cleared first; the fork is lowered when docking starts again
        self.fork_cmd = Some(if reset {
            ForkCommand::Reset
        } else {
            ForkCommand::Lower
        });
    }
}

/// The NMPC's goal on the way from `pose` to `goal`: `goal` itself within `reach` metres,
/// otherwise the point `reach` metres along the straight line to it, heading along the line.
#[must_use]
pub fn intermediate_goal(pose: &PlanarPose, goal: &PlanarPose, reach: f64) -> PlanarPose {
    let (dx, dy) = (goal.x - pose.x, goal.y - pose.y);
    let d = dx.hypot(dy);
    if !(d > reach && reach > 0.0) {
        return *goal;
    }
    let s = reach / d;
    PlanarPose::new(pose.x + s * dx, pose.y + s * dy, dy.atan2(dx))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::planner::PlannerConfig;

    fn mission(config: MissionConfig) -> Mission {
        let planner = Planner::new(PlannerConfig::default()).unwrap();
        Mission::new(config, planner, PlanarPose::new(0.0, -3.0, 0.0)).unwrap()
    }

    const TROLLEY: PlanarPose = PlanarPose {
        x: 6.0,
        y: 0.0,
        theta: 0.0,
    };

    fn input(t: f64, pose: PlanarPose, camera: Option<PlanarPose>) -> MissionInput<'static> {
        MissionInput {
            t,
            pose,
            speed: 0.0,
            turn_rate: 0.0,
            camera,
            lidar: None,
            fork: ForkReport::default(),
            obstacles: &[],
        }
    }

    #[test]
    fn target_lost_is_held_reacquired_then_given_up() {
        let config = MissionConfig {
            lost_timeout: 1.0,
            ..MissionConfig::default()
        };
        let mut m = mission(config);
        let start = PlanarPose::new(0.0, 0.0, 0.0);
        m.step(&input(0.0, start, Some(TROLLEY)));
        let out = m.step(&input(0.1, start, Some(TROLLEY)));
        assert_eq!(out.stage, Stage::Approach);
        // no measurement: the last estimate is held and the robot keeps driving to it
        let out = m.step(&input(0.2, start, None));
        assert_eq!(out.event, Some(MissionEvent::TargetHeld));
        assert!(out.cmd[0] > 0.05, "{out:?}");
        assert_eq!(m.trolley_estimate().map(|p| p.x.round()), Some(6.0));
        let out = m.step(&input(0.3, start, Some(TROLLEY)));
        assert_eq!(out.event, Some(MissionEvent::TargetReacquired));
        // gone for longer than the timeout
        let mut t = 0.4;
        while t < 1.5 {
            m.step(&input(t, start, None));
            t += 0.1;
        }
        assert_eq!(m.stage(), Stage::Failed(Failure::TargetLost));
    }

    #[test]
    fn solver_failure_brakes_retries_then_fails() {
        let config = MissionConfig {
            max_solver_failures: 3,
            ..MissionConfig::default()
        };
        let mut m = mission(config);
        let start = PlanarPose::new(0.0, 0.0, 0.0);
        m.step(&input(0.0, start, Some(TROLLEY)));
        let bad = PlanarPose::new(f64::NAN, 0.0, 0.0);
        let out = m.step(&input(0.1, bad, Some(TROLLEY)));
        assert_eq!(out.event, Some(MissionEvent::SolverFallback));
        assert_eq!(out.cmd, [0.0, 0.0]);
        // retried: a good state plans again
        let out = m.step(&input(0.2, start, Some(TROLLEY)));
        assert!(
            out.plan.is_some_and(|p| !p.fallback) && out.cmd[0] > 0.05,
            "{out:?}"
        );
        for k in 0..3 {
            m.step(&input(0.3 + 0.1 * f64::from(k), bad, Some(TROLLEY)));
        }
        assert_eq!(m.stage(), Stage::Failed(Failure::PlannerFailure));
    }

    #[test]
    fn fork_blocked_lowers_backs_off_and_docks_again() {
        let mut m = mission(MissionConfig::default());
        let catch = m.catch_pose(&TROLLEY);
        m.step(&input(0.0, catch, Some(TROLLEY)));
        m.enter(Stage::Dock, 0.0);
        m.enter(Stage::Catch, 0.1);
        assert_eq!(m.fork_cmd, Some(ForkCommand::Engage));
        let mut i = input(0.2, catch, None);
        i.fork.event = Some(ForkEvent::Reached(ForkTarget::Engaged));
        assert_eq!(m.step(&i).fork, Some(ForkCommand::Lift));
        let mut i = input(0.3, catch, None);
        i.fork.fault = Some(ForkFault::Blocked { length: 0.1 });
        let out = m.step(&i);
        assert_eq!(out.event, Some(MissionEvent::ForkBlocked));
        assert_eq!(out.fork, Some(ForkCommand::Reset));
        assert_eq!(out.stage, Stage::BackOff);
        let out = m.step(&input(0.4, catch, None));
        assert!(out.cmd[0] < 0.0, "backs off: {out:?}");
        let out = m.step(&input(3.5, catch, None));
        assert_eq!(out.stage, Stage::Dock);
        assert_eq!(out.fork, Some(ForkCommand::Lower));
        assert_eq!(m.dock_attempts(), 2);
    }

    #[test]
    fn backing_off_is_held_back_by_an_obstacle_behind() {
        let mut m = mission(MissionConfig::default());
        let catch = m.catch_pose(&TROLLEY);
        m.step(&input(0.0, catch, Some(TROLLEY)));
        m.enter(Stage::BackOff, 0.1);
        let free = m.step(&input(0.2, catch, None));
        assert_eq!(free.cmd, [MissionConfig::default().backoff[0], 0.0]);
        assert!(
            !free.speed_capped,
            "nothing behind: the command as configured"
        );
        // a post just behind the robot, nearer than the braking margin: no reversing into it
        let behind = catch.compose(&PlanarPose::new(-(ROBOT_RADIUS + 0.1 + 0.03), 0.0, 0.0));
        let post = [ObstacleDisc {
            centre: [behind.x, behind.y],
            radius: 0.1,
            velocity: [0.0, 0.0],
        }];
        let blocked = m.step(&MissionInput {
            obstacles: &post,
            ..input(0.3, catch, None)
        });
        assert_eq!(blocked.stage, Stage::BackOff);
        assert!(
            blocked.cmd[0] > 0.5 * free.cmd[0] && blocked.cmd[0] <= 0.0,
            "held back: {blocked:?}"
        );
        assert!(blocked.speed_capped, "the scaled back-off is reported");
    }

    #[test]
    fn trolley_moved_while_docking_replans_or_returns_to_approach() {
        let mut m = mission(MissionConfig::default());
        let near = TROLLEY.compose(&PlanarPose::new(-1.5, 0.0, 0.0));
        let lidar = |t: f64, p: PlanarPose| MissionInput {
            lidar: Some((p, EdgeState::Both)),
            ..input(t, near, None)
        };
        m.step(&input(0.0, near, Some(TROLLEY)));
        m.enter(Stage::Dock, 0.0);
        let mut t = 0.1;
        for _ in 0..3 {
            m.step(&lidar(t, TROLLEY));
            t += 0.1;
        }
        // pushed by 0.25 m: rejected as a jump at first, then relocated, and the goal moves
        let pushed = TROLLEY.compose(&PlanarPose::new(0.1, 0.23, 0.05));
        let mut moved = false;
        for _ in 0..8 {
            let out = m.step(&lidar(t, pushed));
            moved |= out.event == Some(MissionEvent::TrolleyMoved);
            t += 0.1;
        }
        assert!(moved);
        assert_eq!(m.stage(), Stage::Dock);
        let goal = m.catch_pose(&m.trolley_estimate().unwrap());
        assert!(goal.distance(&m.catch_pose(&pushed)) < 0.02, "{goal:?}");
        // pushed far: back to the approach
        let far = pushed.compose(&PlanarPose::new(0.0, 0.6, 0.0));
        for _ in 0..8 {
            m.step(&lidar(t, far));
            t += 0.1;
        }
        assert_eq!(m.stage(), Stage::Approach);
    }

    #[test]
    fn goal_inside_an_obstacle_is_unreachable() {
        let mut m = mission(MissionConfig::default());
        let start = PlanarPose::new(0.0, 0.0, 0.0);
        let goal = m.approach_goal(&TROLLEY);
        let blocking = [ObstacleDisc {
            centre: [goal.x, goal.y + 0.1],
            radius: 0.4,
            velocity: [0.0, 0.0],
        }];
        let mut i = input(0.0, start, Some(TROLLEY));
        i.obstacles = &blocking;
        m.step(&i);
        i.t = 0.1;
        m.step(&i);
        assert_eq!(m.stage(), Stage::Failed(Failure::GoalUnreachable));
    }

    #[test]
    fn far_goals_are_replaced_by_a_reachable_one_on_the_way() {
        let pose = PlanarPose::new(0.0, 0.0, 0.0);
        let far = PlanarPose::new(0.0, 10.0, -2.0);
        let g = intermediate_goal(&pose, &far, 3.0);
        assert!(g.x.abs() < 1e-12 && (g.y - 3.0).abs() < 1e-12, "{g:?}");
        assert!((g.theta - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let near = PlanarPose::new(1.0, 2.0, -2.0);
        assert_eq!(intermediate_goal(&pose, &near, 3.0), near);
        let bad = PlanarPose::new(f64::NAN, 0.0, 0.0);
        assert!(intermediate_goal(&pose, &bad, 3.0).x.is_nan());
        // the mission drives forward towards a far trolley (not backwards into its heading)
        let mut m = mission(MissionConfig::default());
        let trolley = PlanarPose::new(12.0, 0.0, std::f64::consts::PI);
        m.step(&input(0.0, pose, Some(trolley)));
        let out = m.step(&input(0.1, pose, Some(trolley)));
        assert_eq!(out.stage, Stage::Approach);
        assert!(out.cmd[0] > 0.5, "{out:?}");
    }

    #[test]
    fn visual_servoing_drives_at_the_trolley_ignoring_obstacles() {
        let config = MissionConfig {
            controller: Controller::VisualServo,
            ..MissionConfig::default()
        };
        let mut m = mission(config);
        let start = PlanarPose::new(0.0, 0.0, 0.0);
        let blocking = [ObstacleDisc {
            centre: [2.0, 0.0],
            radius: 0.4,
            velocity: [0.0, 0.0],
        }];
        let mut i = input(0.0, start, Some(TROLLEY));
        i.obstacles = &blocking;
        m.step(&i);
        i.t = 0.1;
        let out = m.step(&i);
        assert_eq!(out.stage, Stage::Approach);
        assert!(out.plan.is_none(), "no NMPC: {out:?}");
        assert!(out.cmd[0] > 0.5 && out.cmd[1].abs() < 0.05, "{out:?}");
        // at the stand-off distance, facing the trolley: docking starts
        let standoff = PlanarPose::new(TROLLEY.x - 2.0, 0.0, 0.0);
        let out = m.step(&input(0.2, standoff, Some(TROLLEY)));
        assert_eq!(out.stage, Stage::Dock);
    }

    #[test]
    fn no_progress_is_unreachable() {
        let config = MissionConfig {
            progress: [2.0, 0.3],
            ..MissionConfig::default()
        };
        let mut m = mission(config);
        // the robot does not move (e.g. boxed in): no progress for 2 s
        let start = PlanarPose::new(0.0, 0.0, 0.0);
        let mut t = 0.0;
        while t < 3.0 {
            m.step(&input(t, start, Some(TROLLEY)));
            t += 0.1;
        }
        assert_eq!(m.stage(), Stage::Failed(Failure::GoalUnreachable));
    }
}
