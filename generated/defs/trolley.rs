//! The trolley-collection NMPC problems of `shared/bench/reference_problem.md`, written once.
//!
//! This file is the single problem definition: `generated/build.rs` compiles it, and the
//! `ocpc` command and the tests include it with `#[path]`. It depends on `ocp_dsl` only.

use ocp_dsl::{Expr, Integrator, Ocp, OcpBuilder, OcpError, Softness, cbf};

/// Number of obstacle slots (unused ones are parked far away).
pub const OBSTACLES: usize = 8;
/// Decay rate of the obstacle CBFs.
pub const OBSTACLE_RATE: f64 = 0.3;
/// Decay rate of the field-of-view CBF.
pub const FOV_RATE: f64 = 0.3;
/// Half-angle of the LiDAR's field of view.
pub const FOV_HALF_ANGLE: f64 = 35.0 * std::f64::consts::PI / 180.0;
/// Smoothing of the distance to the trolley point.
pub const FOV_EPS: f64 = 1e-3;
/// Penalty weight of the field-of-view slack.
pub const FOV_SLACK_WEIGHT: f64 = 1000.0;
/// Terminal weights on `(px, py, th)`.
pub const TERMINAL_WEIGHTS: [f64; 3] = [100.0, 100.0, 50.0];
/// Control-effort weights on `(v, w)`.
pub const CONTROL_WEIGHTS: [f64; 2] = [1.0, 1.0];
/// Sampling time in seconds.
pub const DT: f64 = 0.1;
/// Return stage: radius of the robot's own disc (m), added to each obstacle's radius.
pub const RETURN_ROBOT_RADIUS: f64 = 0.35;
/// Return stage: radius of the disc around the carried trolley (m), added to each obstacle's
/// radius (the trolley's footprint is 0.9 m x 0.6 m).
pub const RETURN_TROLLEY_RADIUS: f64 = 0.55;
/// Return stage: distance from the robot's centre to the carried trolley's centre, ahead (m).
pub const RETURN_TROLLEY_OFFSET: f64 = 0.8;

/// How the obstacle constraints of a problem are written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Safety {
    /// Discrete-time CBFs `h(x_{k+1}) >= (1 - OBSTACLE_RATE) h(x_k)`: the paper's formulation.
    Cbf,
    /// Plain distance constraints `h(x_{k+1}) >= 0` at every step (the baseline): the same
    /// constraint with the rate 1, so that nothing limits how fast an obstacle is approached.
    Distance,
}

impl Safety {
    /// Decay rate of the obstacle constraints.
    pub fn rate(self) -> f64 {
        match self {
            Safety::Cbf => OBSTACLE_RATE,
            Safety::Distance => 1.0,
        }
    }
}

/// Which stage of the mission a problem plans.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Drive to the pose behind the trolley, camera-based.
    Approach,
    /// Drive to the catch pose, LiDAR-based, keeping the trolley in view.
    Dock,
    /// Carry the trolley to the return spot: a two-disc footprint (robot and trolley ahead),
    /// slower. Obstacle radii are the obstacles' own (plus margin); the footprint radii
    /// [`RETURN_ROBOT_RADIUS`] and [`RETURN_TROLLEY_RADIUS`] are added by the problem.
    Return,
}

impl Stage {
    /// Bounds of the forward speed `v` in m/s.
    pub fn speed_bounds(self) -> (f64, f64) {
        match self {
            Stage::Approach => (-0.3, 1.0),
            Stage::Dock => (-0.2, 0.4),
            Stage::Return => (-0.2, 0.6),
        }
    }

    /// Name of the stage's problem for a horizon of `n` stages (`dock`, `dock_n20`).
    pub fn problem_name(self, n: usize) -> String {
        self.variant_name(n, Safety::Cbf)
    }

    /// Name of the stage's problem for a horizon of `n` stages and the obstacle constraints
    /// `safety` (`dock`, `dock_n20`, `dock_dist`, `return_trolley_dist_n20`).
    pub fn variant_name(self, n: usize, safety: Safety) -> String {
        let stage = match self {
            Stage::Approach => "approach",
            Stage::Dock => "dock",
            Stage::Return => "return_trolley",
        };
        let safety = match safety {
            Safety::Cbf => "",
            Safety::Distance => "_dist",
        };
        if n == 40 {
            format!("{stage}{safety}")
        } else {
            format!("{stage}{safety}_n{n}")
        }
    }
}

/// The problem of `stage` with horizon `n` and obstacle CBFs ([`Safety::Cbf`]).
pub fn problem(stage: Stage, n: usize) -> Result<Ocp, OcpError> {
    variant(stage, n, Safety::Cbf)
}

/// The problem of `stage` with horizon `n` and the obstacle constraints `safety` (the
/// field-of-view CBF of the dock stage is the same for both).
///
/// Parameters, in order: the goal `(xg, yg, thg)`, the obstacles `(xo_i, yo_i, r_i)` for
/// `i < 8`, and for docking the trolley point `(xt, yt)`. The initial state is not a
/// parameter: the solver fixes `x_0`.
pub fn variant(stage: Stage, n: usize, safety: Safety) -> Result<Ocp, OcpError> {
    let mut b = Ocp::builder(&stage.variant_name(n, safety));
    let rate = safety.rate();
    let [px, py, th] = b.states(["px", "py", "th"])?;
    let [v, w] = b.controls(["v", "w"])?;
    let goal = b.parameters(["xg", "yg", "thg"])?;
    b.horizon(n)?.dt(DT)?;
    b.continuous_dynamics(
        &[&v * th.cos(), &v * th.sin(), w.clone()],
        Integrator::Rk4 { substeps: 1 },
    )?;
    let [qv, qw] = CONTROL_WEIGHTS;
    b.stage_cost(&(0.5 * (qv * v.powi(2) + qw * w.powi(2))))?;
    let [wx, wy, wth] = TERMINAL_WEIGHTS;
    let [xg, yg, thg] = &goal;
    b.terminal_cost(
        &(0.5 * (wx * (&px - xg).powi(2) + wy * (&py - yg).powi(2) + wth * (&th - thg).powi(2))),
    )?;
    let (v_lb, v_ub) = stage.speed_bounds();
    b.bounds("v", v_lb, v_ub)?.bounds("w", -1.0, 1.0)?;
    if stage == Stage::Return {
        let (c, s) = (th.cos(), th.sin());
        let tx = &px + RETURN_TROLLEY_OFFSET * c;
        let ty = &py + RETURN_TROLLEY_OFFSET * s;
        for i in 0..OBSTACLES {
            carried_obstacle(&mut b, i, [&px, &py], [&tx, &ty], rate)?;
        }
    } else {
        for i in 0..OBSTACLES {
            obstacle(&mut b, i, &px, &py, rate)?;
        }
    }
    if stage == Stage::Dock {
        let [xt, yt] = b.parameters(["xt", "yt"])?;
        let h = cbf::field_of_view(&px, &py, &th, &xt, &yt, FOV_HALF_ANGLE, FOV_EPS);
        b.cbf(
            "fov",
            &h,
            FOV_RATE,
            Softness::Soft {
                weight: FOV_SLACK_WEIGHT,
            },
        )?;
    }
    b.build()
}

fn obstacle(b: &mut OcpBuilder, i: usize, px: &Expr, py: &Expr, rate: f64) -> Result<(), OcpError> {
    let [xo, yo, r] = b.parameters([
        format!("xo_{i}").as_str(),
        format!("yo_{i}").as_str(),
        format!("r_{i}").as_str(),
    ])?;
    let h = cbf::obstacle_disc(px, py, &xo, &yo, &r);
    b.cbf(&format!("obstacle_{i}"), &h, rate, Softness::Hard)?;
    Ok(())
}

/// Obstacle `i` against both discs of the return stage's footprint.
fn carried_obstacle(
    b: &mut OcpBuilder,
    i: usize,
    robot: [&Expr; 2],
    trolley: [&Expr; 2],
    rate: f64,
) -> Result<(), OcpError> {
    let [xo, yo, r] = b.parameters([
        format!("xo_{i}").as_str(),
        format!("yo_{i}").as_str(),
        format!("r_{i}").as_str(),
    ])?;
    let h = cbf::obstacle_disc(robot[0], robot[1], &xo, &yo, &(&r + RETURN_ROBOT_RADIUS));
    b.cbf(&format!("obstacle_{i}"), &h, rate, Softness::Hard)?;
    let h = cbf::obstacle_disc(
        trolley[0],
        trolley[1],
        &xo,
        &yo,
        &(&r + RETURN_TROLLEY_RADIUS),
    );
    b.cbf(&format!("trolley_obstacle_{i}"), &h, rate, Softness::Hard)?;
    Ok(())
}

/// Every problem the robot uses: approach and dock for N = 40 and N = 20, and the return
/// stage (trolley attached) for N = 20, with obstacle CBFs; and the problems the planner uses
/// (approach and dock N = 40, return N = 20) with plain distance constraints, for the baseline.
pub const VARIANTS: [(Stage, usize, Safety); 8] = [
    (Stage::Approach, 40, Safety::Cbf),
    (Stage::Dock, 40, Safety::Cbf),
    (Stage::Approach, 20, Safety::Cbf),
    (Stage::Dock, 20, Safety::Cbf),
    (Stage::Return, 20, Safety::Cbf),
    (Stage::Approach, 40, Safety::Distance),
    (Stage::Dock, 40, Safety::Distance),
    (Stage::Return, 20, Safety::Distance),
];

/// The problems of [`VARIANTS`], in order.
pub fn all() -> Result<Vec<Ocp>, OcpError> {
    VARIANTS
        .iter()
        .map(|&(stage, n, safety)| variant(stage, n, safety))
        .collect()
}
