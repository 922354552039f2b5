//! This project's solver on every instance: the cold solve and the closed-loop warm-started step,
//! on the Riccati interior point and on Clarabel's QP path.

use std::time::Instant;

use generated::{Approach, ApproachN20, Dock, DockN20, approach_parameters, dock_parameters};
use robot::instances::{Instance, InstanceSet, Stage};
use robot::solve::median;
use runtime::OcpProblem;
use runtime::qp::QpBackend;
use runtime::reference::ClarabelQp;
use runtime::sqp::{Sqp, SqpSettings, SqpStart};

use crate::eval::{Evaluation, evaluate, step};
use crate::{CompareError, Mode, Record, Solver};

/// What [`run_ours`] returns.
#[derive(Clone, Debug)]
pub struct OursOutput {
    /// Cold and warm records, in instance order (cold, warm, cold, warm, ...).
    pub records: Vec<Record>,
    /// Per instance, the initial state of the warm-started step: `x0` advanced one step on the
    /// exact model with the first control of this project's cold solution. Every solver's warm
    /// step starts from these states, so all solve the same problems.
    pub warm_x0: Vec<[f64; 3]>,
}

/// The generated problem's parameter vector of an instance (`x0` is passed separately).
pub fn parameters(inst: &Instance) -> Vec<f64> {
    match inst.stage {
        Stage::Approach => approach_parameters(inst.goal, &inst.obstacles).to_vec(),
        Stage::Dock => dock_parameters(inst.goal, &inst.obstacles, inst.target).to_vec(),
    }
}

/// Evaluates `inputs` on the instance's generated problem for horizon `n` from `x0`.
pub fn evaluate_instance(
    inst: &Instance,
    n: usize,
    x0: &[f64],
    inputs: &[Vec<f64>],
) -> Result<Evaluation, CompareError> {
    let p = parameters(inst);
    Ok(match (inst.stage, n) {
        (Stage::Approach, 40) => evaluate::<Approach>(x0, &p, inputs),
        (Stage::Dock, 40) => evaluate::<Dock>(x0, &p, inputs),
        (Stage::Approach, 20) => evaluate::<ApproachN20>(x0, &p, inputs),
        (Stage::Dock, 20) => evaluate::<DockN20>(x0, &p, inputs),
        _ => return Err(CompareError::Horizon(n)),
    })
}

fn record<P: OcpProblem, const N: usize, const NU: usize, const NG: usize, Q>(
    sqp: &Sqp<P, N, 3, NU, NG, 0, Q>,
    solver: Solver,
    inst: &Instance,
    mode: Mode,
    x0: &[f64],
    p: &[f64],
    seconds: f64,
) -> Record
where
    Q: QpBackend<N, 3, NU, NG, 0>,
{
    let info = *sqp.info();
    let u: Vec<Vec<f64>> = sqp.iterate().u.iter().map(|u| u.to_vec()).collect();
    let e = evaluate::<P>(x0, p, &u);
    Record {
        solver,
        name: inst.name.clone(),
        stage: inst.stage.name().to_owned(),
        mode,
        status: format!("{:?}", info.status),
        success: info.status.is_converged(),
        iterations: info.iterations,
        inner_iterations: Some(info.qp_iterations),
        solve_time_us: seconds * 1e6,
        reported_objective: Some(info.objective),
        objective: e.objective,
        max_violation: e.max_violation,
        gap: None,
        u,
    }
}

/// Cold solve, one step on the exact model, warm-started (shifted) solve; each timed `repeat`
/// times (median; the warm step restarts from the cold solution every time).
fn solve_pair<P: OcpProblem, const N: usize, const NU: usize, const NG: usize, Q>(
    sqp: &mut Sqp<P, N, 3, NU, NG, 0, Q>,
    solver: Solver,
    inst: &Instance,
    repeat: usize,
    out: &mut OursOutput,
) where
    Q: QpBackend<N, 3, NU, NG, 0>,
{
    let p = parameters(inst);
    let mut times = Vec::with_capacity(repeat);
    for _ in 0..repeat.max(1) {
        let start = Instant::now();
        sqp.solve(&inst.x0, &p, SqpStart::Cold);
        times.push(start.elapsed().as_secs_f64());
    }
    let cold = median(&mut times);
    let cold_iterate = *sqp.iterate();
    out.records
        .push(record(sqp, solver, inst, Mode::Cold, &inst.x0, &p, cold));
    let u0 = sqp.iterate().u[0];
    let x1 = step::<P>(&inst.x0, &u0, &p)
        .and_then(|x| <[f64; 3]>::try_from(x).ok())
        .unwrap_or(inst.x0);
    times.clear();
    for r in 0..repeat.max(1) {
        if r > 0 {
            *sqp.iterate_mut() = cold_iterate;
        }
        let start = Instant::now();
        sqp.solve(&x1, &p, SqpStart::Shifted);
        times.push(start.elapsed().as_secs_f64());
    }
    let warm = median(&mut times);
    out.records
        .push(record(sqp, solver, inst, Mode::Warm, &x1, &p, warm));
    if solver == Solver::Ours {
        out.warm_x0.push(x1);
    }
}

/// Both of this project's solvers on every instance of one horizon: the SQP on the Riccati
/// interior point and, with `clarabel`, the same SQP on Clarabel's QP path.
fn run_horizon<A: OcpProblem, D: OcpProblem, const N: usize>(
    set: &InstanceSet,
    settings: SqpSettings,
    repeat: usize,
    clarabel: bool,
    out: &mut OursOutput,
) -> Result<(), CompareError> {
    let mut a = Box::new(Sqp::<A, N, 3, 2, 8, 0>::new(settings).map_err(CompareError::Sqp)?);
    let mut d = Box::new(Sqp::<D, N, 3, 3, 9, 0>::new(settings).map_err(CompareError::Sqp)?);
    for inst in &set.instances {
        match inst.stage {
            Stage::Approach => solve_pair(&mut a, Solver::Ours, inst, repeat, out),
            Stage::Dock => solve_pair(&mut d, Solver::Ours, inst, repeat, out),
        }
    }
    if clarabel {
        let mut a = Box::new(
            Sqp::<A, N, 3, 2, 8, 0, ClarabelQp<N, 3, 2, 8, 0>>::new(settings)
                .map_err(CompareError::Sqp)?,
        );
        let mut d = Box::new(
            Sqp::<D, N, 3, 3, 9, 0, ClarabelQp<N, 3, 3, 9, 0>>::new(settings)
                .map_err(CompareError::Sqp)?,
        );
        for inst in &set.instances {
            match inst.stage {
                Stage::Approach => solve_pair(&mut a, Solver::OursClarabel, inst, repeat, out),
                Stage::Dock => solve_pair(&mut d, Solver::OursClarabel, inst, repeat, out),
            }
        }
    }
    Ok(())
}

/// Runs this project's SQP (`settings`) on every instance of `set` for the file's horizon, each
/// solve timed `repeat` times (median); with `clarabel` also the SQP on Clarabel's QP path.
pub fn run_ours(
    set: &InstanceSet,
    settings: SqpSettings,
    repeat: usize,
    clarabel: bool,
) -> Result<OursOutput, CompareError> {
    let mut out = OursOutput {
        records: Vec::new(),
        warm_x0: Vec::new(),
    };
    match set.n {
        40 => run_horizon::<Approach, Dock, 40>(set, settings, repeat, clarabel, &mut out)?,
        20 => run_horizon::<ApproachN20, DockN20, 20>(set, settings, repeat, clarabel, &mut out)?,
        n => return Err(CompareError::Horizon(n)),
    }
    Ok(out)
}
