//! `trolley solve`: the generated NMPC solvers on every instance of an instance file, from the
//! reference cold start, with one record per instance.

use std::time::Instant;

use generated::{approach_parameters, dock_parameters};
use runtime::OcpProblem;
use runtime::sqp::{NoClock, Sqp, SqpError, SqpIterationRecord, SqpSettings, SqpStart, SqpStatus};
use serde::Serialize;

use crate::instances::{Instance, InstanceSet, Stage};

/// Horizon of the generated problems to solve with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Horizon {
    /// N = 40 (the instance files' references).
    N40,
    /// N = 20 (references under `n20`).
    N20,
}

/// One SQP iteration of an instance's logged solve (`trolley solve --trace`): the residuals and
/// objective where its QP was built, the QP's work and the step.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct IterationRow {
    /// Iteration number, from 1.
    pub iteration: u32,
    /// Largest KKT residual.
    pub kkt: f64,
    /// Stationarity residual.
    pub stationarity: f64,
    /// Dynamics defect.
    pub dynamics: f64,
    /// Bound and constraint violation.
    pub inequality: f64,
    /// Complementarity residual.
    pub complementarity: f64,
    /// Objective.
    pub objective: f64,
    /// How the QP ended (`Solved`, or why it failed and ended the solve).
    pub qp_status: String,
    /// Interior-point iterations of the iteration's QP solves.
    pub qp_iterations: u32,
    /// Whether the QP was solved again with convexified blocks.
    pub qp_resolved: bool,
    /// Hessian blocks (stages and terminal) the convexification changed.
    pub convexified_blocks: u32,
    /// Step length taken (0 when the QP or the step failed).
    pub step: f64,
    /// Whether the line search found no acceptable step length.
    pub line_search_failed: bool,
}

impl From<&SqpIterationRecord> for IterationRow {
    fn from(r: &SqpIterationRecord) -> Self {
        Self {
            iteration: r.iteration,
            kkt: r.residuals.max(),
            stationarity: r.residuals.stat,
            dynamics: r.residuals.eq,
            inequality: r.residuals.ineq,
            complementarity: r.residuals.comp,
            objective: r.objective,
            qp_status: format!("{:?}", r.qp_status),
            qp_iterations: r.qp_iterations,
            qp_resolved: r.qp_resolved,
            convexified_blocks: r.convexified_blocks,
            step: r.step,
            line_search_failed: r.line_search_failed,
        }
    }
}

/// The outcome of one instance.
#[derive(Clone, Debug, Serialize)]
pub struct SolveRecord {
    /// Instance name.
    pub name: String,
    /// `approach` or `dock`.
    pub stage: &'static str,
    /// Solver status (`Converged`, `MaxIterations`, ...).
    pub status: String,
    /// SQP iterations.
    pub iterations: u32,
    /// Interior-point iterations over all QPs.
    pub qp_iterations: u32,
    /// QPs solved again with convexified Hessian blocks after the exact blocks failed.
    pub qp_resolves: u32,
    /// Objective at the returned iterate.
    pub objective: f64,
    /// Largest constraint violation at the returned iterate.
    pub max_violation: f64,
    /// Largest KKT residual at the returned iterate.
    pub kkt_residual: f64,
    /// Wall time of the solve in microseconds.
    pub solve_time_us: f64,
    /// IPOPT's objective on this instance, when the file has it.
    pub ipopt_objective: Option<f64>,
    /// Best objective known, when the file has it.
    pub best_known_objective: Option<f64>,
    /// The optimal stage inputs (controls, then slacks).
    pub u: Vec<Vec<f64>>,
    /// Every SQP iteration of one more, untimed cold solve (empty unless asked for).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub iteration_log: Vec<IterationRow>,
}

/// One solver per generated problem, built once and re-used for every instance.
struct Solvers {
    approach: Box<generated::approach::Solver>,
    dock: Box<generated::dock::Solver>,
    approach_n20: Box<generated::approach_n20::Solver>,
    dock_n20: Box<generated::dock_n20::Solver>,
}

/// How each instance is solved: the fastest of `repeats` timed cold solves, and with `trace` one
/// more, logged.
#[derive(Clone, Copy)]
struct Runs {
    horizon: Horizon,
    repeats: usize,
    trace: bool,
}

fn solve_one<P: OcpProblem, const N: usize, const NU: usize, const NG: usize>(
    sqp: &mut Sqp<P, N, 3, NU, NG, 0>,
    inst: &Instance,
    p: &[f64],
    runs: Runs,
) -> SolveRecord {
    let Runs {
        horizon,
        repeats,
        trace,
    } = runs;
    let stage = inst.stage.name();
    let reference = match horizon {
        Horizon::N40 => inst.reference,
        Horizon::N20 => inst.n20,
    };
    // Every repetition is a full cold start; the fastest is kept (a loaded machine only adds time).
    let mut best = f64::INFINITY;
    let mut status = SqpStatus::Unsolved;
    for _ in 0..repeats.max(1) {
        let start = Instant::now();
        status = sqp.solve(&inst.x0, p, SqpStart::Cold);
        best = best.min(start.elapsed().as_secs_f64());
    }
    let mut iteration_log = Vec::new();
    if trace {
        // The same cold solve again (the same iterates), logged; its status is the record's.
        status = sqp.solve_observed(
            &inst.x0,
            p,
            SqpStart::Cold,
            &mut NoClock,
            &mut |r: &SqpIterationRecord| iteration_log.push(IterationRow::from(r)),
        );
    }
    let info = *sqp.info();
    let u = sqp.iterate().u.iter().map(|u| u.to_vec()).collect();
    SolveRecord {
        name: inst.name.clone(),
        stage,
        status: format!("{status:?}"),
        iterations: info.iterations,
        qp_iterations: info.qp_iterations,
        qp_resolves: info.qp_resolves,
        objective: info.objective,
        max_violation: info.max_violation,
        kkt_residual: info.residuals.max(),
        solve_time_us: best * 1e6,
        ipopt_objective: reference.map(|r| r.ipopt_objective),
        best_known_objective: reference.map(|r| r.best_known_objective),
        u,
        iteration_log,
    }
}

/// Bytes of the solver workspace of each generated problem: approach, dock (N = 40), approach,
/// dock (N = 20).
pub fn workspace_sizes() -> [usize; 4] {
    [
        std::mem::size_of::<generated::approach::Solver>(),
        std::mem::size_of::<generated::dock::Solver>(),
        std::mem::size_of::<generated::approach_n20::Solver>(),
        std::mem::size_of::<generated::dock_n20::Solver>(),
    ]
}

/// Solves every instance of `set` with the problems of `horizon` and `settings`, timing the
/// fastest of `repeats` cold solves of each; with `trace`, each record also logs every SQP
/// iteration of one more cold solve.
pub fn solve_instances(
    set: &InstanceSet,
    horizon: Horizon,
    settings: SqpSettings,
    repeats: usize,
    trace: bool,
) -> Result<Vec<SolveRecord>, SqpError> {
    let mut solvers = Solvers {
        approach: Box::new(Sqp::new(settings)?),
        dock: Box::new(Sqp::new(settings)?),
        approach_n20: Box::new(Sqp::new(settings)?),
        dock_n20: Box::new(Sqp::new(settings)?),
    };
    let runs = Runs {
        horizon,
        repeats,
        trace,
    };
    let records = set
        .instances
        .iter()
        .map(|inst| {
            let pa = approach_parameters(inst.goal, &inst.obstacles);
            let pd = dock_parameters(inst.goal, &inst.obstacles, inst.target);
            match (inst.stage, horizon) {
                (Stage::Approach, Horizon::N40) => {
                    solve_one(&mut solvers.approach, inst, &pa, runs)
                }
                (Stage::Dock, Horizon::N40) => solve_one(&mut solvers.dock, inst, &pd, runs),
                (Stage::Approach, Horizon::N20) => {
                    solve_one(&mut solvers.approach_n20, inst, &pa, runs)
                }
                (Stage::Dock, Horizon::N20) => solve_one(&mut solvers.dock_n20, inst, &pd, runs),
            }
        })
        .collect();
    Ok(records)
}

/// Median of `values` (NaN when empty).
pub fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    match values.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => values[n / 2],
        n => 0.5 * (values[n / 2 - 1] + values[n / 2]),
    }
}

/// The `q`-quantile (0..=1) of `values` by the nearest-rank method (NaN when empty).
pub fn quantile(values: &mut [f64], q: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    if values.is_empty() {
        return f64::NAN;
    }
    let rank = (q * values.len() as f64).ceil() as usize;
    values[rank.clamp(1, values.len()) - 1]
}
