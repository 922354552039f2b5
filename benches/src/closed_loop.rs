//! The closed-loop comparison of the reference protocol: every solver runs the MPC for `S`
//! periods from each instance's `x0` on the exact model (one RK4 step with its own first
//! control per period), each period's solve warm-started from its previous solution shifted by
//! one stage. Each solver reports per period `t = 0..=S` (0: the cold solve at `x0`, not part
//! of the timing statistics) the time, status, iterations and the first control it returned.
//! The robot applies it saturated to the input bounds (a non-finite control stops the robot:
//! 0), as every solver's loop does ([`applied`]), and that moves the state `x_t` to `x_{t+1}`.
//! The harness re-simulates every solver's states `x_1 .. x_{S+1}` from the reported controls
//! and measures their clearance to the instance's obstacles, so safety is judged by one
//! yardstick.

use std::fmt::Write as _;
use std::time::Instant;

use generated::{Approach, ApproachN20, Dock, DockN20};
use robot::instances::{Instance, InstanceSet, Stage};
use robot::solve::{median, quantile};
use runtime::OcpProblem;
use runtime::sqp::{Sqp, SqpSettings, SqpStart, SqpStatus};
use serde::{Deserialize, Serialize};

use crate::eval::step;
use crate::ours::parameters;
use crate::{CompareError, Solver};

/// One period of one solver's closed loop on one instance.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LoopStep {
    /// The solver.
    pub solver: Solver,
    /// Instance name.
    pub name: String,
    /// `approach` or `dock`.
    pub stage: String,
    /// Period, `0..=S`: the solve at the state `x_t` (period 0: the cold solve at `x0`).
    pub t: u32,
    /// The solver's own status text.
    pub status: String,
    /// The solver reported convergence.
    pub success: bool,
    /// Iterations (as in [`crate::Record::iterations`]).
    pub iterations: u32,
    /// Wall time of the solve call in microseconds.
    pub solve_time_us: f64,
    /// The first control `[v, w]` the solve returned, applied to the model: `x_{t+1} =
    /// F(x_t, u0)`.
    pub u0: Vec<f64>,
}

/// One solver's closed loop on one stage.
#[derive(Clone, Debug, Serialize)]
pub struct LoopSummary {
    /// The solver.
    pub solver: Solver,
    /// `approach` or `dock`.
    pub stage: String,
    /// Instances run.
    pub instances: usize,
    /// Warm-started periods (`t >= 1`) over all instances.
    pub periods: usize,
    /// Warm-started periods whose solve reported convergence.
    pub converged: usize,
    /// Median time per period in milliseconds.
    pub median_ms: f64,
    /// 99th percentile (nearest rank) in milliseconds.
    pub p99_ms: f64,
    /// Largest time in milliseconds.
    pub max_ms: f64,
    /// Median iterations per period.
    pub median_iterations: f64,
    /// Periods whose returned control was more than [`SATURATION_TOL`] outside the input
    /// bounds or not finite (it was saturated before it was applied).
    pub saturated: usize,
    /// Smallest distance (m) of a simulated state to an obstacle's disc (negative: inside).
    pub min_clearance_m: f64,
    /// Simulated states more than [`CLEARANCE_TOL`] inside an obstacle's disc.
    pub states_in_obstacle: usize,
    /// Median over the instances of the distance (m) of the last simulated state to the goal.
    pub median_final_distance_m: f64,
    /// This solver's median time over this project's median time on the stage.
    pub ratio_to_ours: Option<f64>,
}

/// A state counts as inside an obstacle when it is more than this (m) inside its disc: the
/// solvers meet the CBF constraints to their tolerances (about `1e-6` in `h = d^2 - r^2`).
pub const CLEARANCE_TOL: f64 = 1e-6;

/// A returned control counts as saturated when the bounds moved it by more than this (the
/// solvers meet the bounds only to their tolerances).
pub const SATURATION_TOL: f64 = 1e-6;

/// The control the robot applies for the returned first control `u0 = [v, w, ..]` on `stage`:
/// each entry saturated to the input bounds of the generated problem, a non-finite entry
/// replaced by 0 (stop). Whether it had to change anything is the second value.
pub fn applied(stage: Stage, u0: &[f64]) -> ([f64; 2], bool) {
    let (lb, ub) = match stage {
        Stage::Approach => (Approach::U_LB, Approach::U_UB),
        Stage::Dock => (Dock::U_LB, Dock::U_UB),
    };
    let mut out = [0.0; 2];
    let mut changed = u0.len() < 2;
    for i in 0..2 {
        let v = u0.get(i).copied().unwrap_or(0.0);
        let a = if v.is_finite() {
            v.clamp(lb[i], ub[i])
        } else {
            0.0
        };
        let moved = (a - v).abs();
        changed |= moved.is_nan() || moved > SATURATION_TOL;
        out[i] = a;
    }
    (out, changed)
}

/// Runs this project's SQP (`settings`) for `periods` periods on every instance of `set` as a
/// full solve every period (shifted warm start, [`Solver::Ours`]) and, with `real_time`, again
/// as real-time iterations ([`Solver::OursRti`]: each period one preparation, which shifts the
/// last iterate and linearises at it, and one feedback, which embeds the state and solves that
/// one QP). Both loops start with the same cold solve at `x0` (period 0).
pub fn run_ours(
    set: &InstanceSet,
    settings: SqpSettings,
    periods: usize,
    real_time: bool,
) -> Result<Vec<LoopStep>, CompareError> {
    let solvers: &[Solver] = if real_time {
        &[Solver::Ours, Solver::OursRti]
    } else {
        &[Solver::Ours]
    };
    match set.n {
        40 => run_horizon::<Approach, Dock, 40>(set, settings, periods, solvers),
        20 => run_horizon::<ApproachN20, DockN20, 20>(set, settings, periods, solvers),
        n => Err(CompareError::Horizon(n)),
    }
}

fn run_horizon<A: OcpProblem, D: OcpProblem, const N: usize>(
    set: &InstanceSet,
    settings: SqpSettings,
    periods: usize,
    solvers: &[Solver],
) -> Result<Vec<LoopStep>, CompareError> {
    let mut a = Box::new(Sqp::<A, N, 3, 2, 8, 0>::new(settings).map_err(CompareError::Sqp)?);
    let mut d = Box::new(Sqp::<D, N, 3, 3, 9, 0>::new(settings).map_err(CompareError::Sqp)?);
    let mut out = Vec::with_capacity(solvers.len() * set.instances.len() * (periods + 1));
    for &solver in solvers {
        for inst in &set.instances {
            match inst.stage {
                Stage::Approach => run_instance(&mut a, solver, inst, periods, &mut out),
                Stage::Dock => run_instance(&mut d, solver, inst, periods, &mut out),
            }
        }
    }
    Ok(out)
}

/// One period's solve of `solver`'s loop at the state `x` (period `t`); whether it succeeded
/// (converged; for a real-time iteration: took its step).
fn solve_period<P: OcpProblem, const N: usize, const NU: usize, const NG: usize>(
    sqp: &mut Sqp<P, N, 3, NU, NG, 0>,
    solver: Solver,
    t: usize,
    x: &[f64; 3],
    p: &[f64],
) -> (SqpStatus, bool) {
    if t == 0 {
        let status = sqp.solve(x, p, SqpStart::Cold);
        return (status, status.is_converged());
    }
    if solver == Solver::OursRti {
        let prepared = sqp.rti_preparation(p, true);
        let status = if prepared == SqpStatus::Unsolved {
            sqp.rti_feedback(x)
        } else {
            prepared
        };
        return (status, status == SqpStatus::RealTimeStep);
    }
    let status = sqp.solve(x, p, SqpStart::Shifted);
    (status, status.is_converged())
}

fn run_instance<P: OcpProblem, const N: usize, const NU: usize, const NG: usize>(
    sqp: &mut Sqp<P, N, 3, NU, NG, 0>,
    solver: Solver,
    inst: &Instance,
    periods: usize,
    out: &mut Vec<LoopStep>,
) {
    let p = parameters(inst);
    let mut x = inst.x0;
    for t in 0..=periods {
        let start = Instant::now();
        let (status, success) = solve_period(sqp, solver, t, &x, &p);
        let seconds = start.elapsed().as_secs_f64();
        let mut u0 = sqp.iterate().u[0];
        let (control, _) = applied(inst.stage, &u0);
        out.push(LoopStep {
            solver,
            name: inst.name.clone(),
            stage: inst.stage.name().to_owned(),
            t: u32::try_from(t).unwrap_or(u32::MAX),
            status: format!("{status:?}"),
            success,
            iterations: sqp.info().iterations,
            solve_time_us: seconds * 1e6,
            u0: u0[..2].to_vec(),
        });
        u0[..2].copy_from_slice(&control);
        x = step::<P>(&x, &u0, &p)
            .and_then(|v| <[f64; 3]>::try_from(v).ok())
            .unwrap_or(x);
    }
}

/// Distance of `(px, py)` to the nearest obstacle disc of `inst` (negative inside; NaN for a
/// non-finite state).
fn clearance(inst: &Instance, x: &[f64; 3]) -> f64 {
    if !x.iter().all(|v| v.is_finite()) {
        return f64::NAN;
    }
    inst.obstacles
        .iter()
        .map(|o| ((x[0] - o[0]).powi(2) + (x[1] - o[1]).powi(2)).sqrt() - o[2])
        .fold(f64::INFINITY, f64::min)
}

/// The states `x_1 ..` of one loop: `x0` advanced by each period's applied control with the
/// generated model, in period order (the dock's slack does not enter the model).
fn simulate(inst: &Instance, steps: &[&LoopStep]) -> Vec<[f64; 3]> {
    let p = parameters(inst);
    let mut x = inst.x0;
    let mut states = Vec::with_capacity(steps.len());
    for s in steps {
        let ([v, w], _) = applied(inst.stage, &s.u0);
        let next = match inst.stage {
            Stage::Approach => step::<Approach>(&x, &[v, w], &p),
            Stage::Dock => step::<Dock>(&x, &[v, w, 0.0], &p),
        };
        x = next
            .and_then(|n| <[f64; 3]>::try_from(n).ok())
            .unwrap_or([f64::NAN; 3]);
        states.push(x);
    }
    states
}

/// Summaries per stage and solver (table order), with the states re-simulated from each
/// solver's first controls.
pub fn summarize(set: &InstanceSet, steps: &[LoopStep]) -> Vec<LoopSummary> {
    let mut stages: Vec<&str> = steps.iter().map(|s| s.stage.as_str()).collect();
    stages.sort_unstable();
    stages.dedup();
    let mut out = Vec::new();
    for stage in stages {
        let mut ours_median = None;
        for solver in Solver::ALL {
            let mine: Vec<&LoopStep> = steps
                .iter()
                .filter(|s| s.solver == solver && s.stage == stage)
                .collect();
            if mine.is_empty() {
                continue;
            }
            let (mut instances, mut in_obstacle, mut saturated) = (0, 0, 0);
            let mut min_clearance = f64::INFINITY;
            let mut final_distances = Vec::new();
            for inst in &set.instances {
                let mut own: Vec<&LoopStep> = mine
                    .iter()
                    .copied()
                    .filter(|s| s.name == inst.name)
                    .collect();
                if own.is_empty() {
                    continue;
                }
                own.sort_by_key(|s| s.t);
                instances += 1;
                saturated += own.iter().filter(|s| applied(inst.stage, &s.u0).1).count();
                let states = simulate(inst, &own);
                for x in &states {
                    let c = clearance(inst, x);
                    if c.is_nan() || c < -CLEARANCE_TOL {
                        in_obstacle += 1;
                    }
                    min_clearance = min_clearance.min(c);
                }
                if let Some(last) = states.last() {
                    final_distances.push(
                        ((last[0] - inst.goal[0]).powi(2) + (last[1] - inst.goal[1]).powi(2))
                            .sqrt(),
                    );
                }
            }
            let warm: Vec<&LoopStep> = mine.iter().copied().filter(|s| s.t > 0).collect();
            let mut times: Vec<f64> = warm.iter().map(|s| s.solve_time_us / 1e3).collect();
            let mut its: Vec<f64> = warm.iter().map(|s| f64::from(s.iterations)).collect();
            let median_ms = median(&mut times);
            if solver == Solver::Ours {
                ours_median = Some(median_ms);
            }
            out.push(LoopSummary {
                solver,
                stage: stage.to_owned(),
                instances,
                periods: warm.len(),
                converged: warm.iter().filter(|s| s.success).count(),
                median_ms,
                p99_ms: quantile(&mut times, 0.99),
                max_ms: times.iter().copied().fold(f64::NAN, f64::max),
                median_iterations: median(&mut its),
                saturated,
                min_clearance_m: min_clearance,
                states_in_obstacle: in_obstacle,
                median_final_distance_m: median(&mut final_distances),
                ratio_to_ours: ours_median.map(|o| median_ms / o),
            });
        }
    }
    out
}

/// The Markdown table of the closed loops.
pub fn markdown(summaries: &[LoopSummary], periods: usize) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\n### closed loop ({periods} periods per instance, warm-started)\n"
    );
    let _ = writeln!(
        s,
        "| solver | stage | converged | median ms | p99 ms | max ms | median it | saturated | min clearance m | states in obstacle | median final distance m | ratio |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for x in summaries {
        let _ = writeln!(
            s,
            "| {} | {} | {}/{} | {:.3} | {:.3} | {:.3} | {} | {} | {:.4} | {} | {:.3} | {} |",
            x.solver.label(),
            x.stage,
            x.converged,
            x.periods,
            x.median_ms,
            x.p99_ms,
            x.max_ms,
            x.median_iterations,
            x.saturated,
            x.min_clearance_m,
            x.states_in_obstacle,
            x.median_final_distance_m,
            x.ratio_to_ours
                .map_or_else(|| "-".to_owned(), |r| format!("{r:.1}x")),
        );
    }
    let _ = writeln!(
        s,
        "\nEach solver runs its own loop (its first control drives the model, so the states differ between solvers); the harness re-simulates every loop from the reported first controls (the generated RK4 model, dt 0.1), each saturated to the input bounds (a non-finite one: 0) as every loop applies it (\"saturated\" counts the periods where that moved it by more than 1e-6), for the clearance (distance of the robot centre to the nearest obstacle disc, whose radius includes the robot and margin; \"in obstacle\" = more than 1e-6 m inside) and the final distance to the goal. Warm starts as in the warm step above. The real-time iteration takes one SQP iteration per period (its preparation and its feedback both timed) and counts a period as converged when it took its step: it does not solve each period's problem to the tolerance. Ratio: the solver's median over the full solve's (ours)."
    );
    let rti_ratios: Vec<String> = summaries
        .iter()
        .filter(|x| !matches!(x.solver, Solver::Ours | Solver::OursRti))
        .filter_map(|x| {
            let rti = summaries
                .iter()
                .find(|r| r.solver == Solver::OursRti && r.stage == x.stage)?;
            Some(format!(
                "{} {} {:.1}x",
                x.solver.label(),
                x.stage,
                x.median_ms / rti.median_ms
            ))
        })
        .collect();
    if !rti_ratios.is_empty() {
        let _ = writeln!(
            s,
            "\nPer period, the peers' median over the real-time iteration's: {}.",
            rti_ratios.join(", ")
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn instance() -> Instance {
        let set = robot::instances::load(&robot::instances::reference_path()).expect("instances");
        set.instances[0].clone()
    }

    #[test]
    fn the_real_time_loop_takes_one_step_per_period_beside_the_full_solves() {
        let mut set =
            robot::instances::load(&robot::instances::reference_path()).expect("instances");
        set.instances.truncate(2);
        let periods = 4;
        let steps = run_ours(&set, SqpSettings::default(), periods, true).expect("loops");
        assert_eq!(steps.len(), 2 * 2 * (periods + 1));
        for s in &steps {
            assert!(
                s.success,
                "{} {:?} t = {}: {}",
                s.name, s.solver, s.t, s.status
            );
            if s.solver == Solver::OursRti && s.t > 0 {
                assert_eq!(s.iterations, 1, "{} t = {}", s.name, s.t);
                assert_eq!(s.status, "RealTimeStep");
            }
        }
        // Both loops start with the same cold solve.
        let first = |solver| {
            steps
                .iter()
                .find(|s| s.solver == solver && s.t == 0)
                .map(|s| s.u0.clone())
        };
        assert_eq!(first(Solver::Ours), first(Solver::OursRti));
        let summaries = summarize(&set, &steps);
        let rti: Vec<&LoopSummary> = summaries
            .iter()
            .filter(|x| x.solver == Solver::OursRti)
            .collect();
        assert_eq!(rti.len(), 2, "one row per stage");
        for x in rti {
            assert_eq!((x.periods, x.converged), (periods, periods));
            assert_eq!(x.states_in_obstacle, 0);
            assert!(x.ratio_to_ours.is_some_and(f64::is_finite));
        }
        assert!(markdown(&summaries, periods).contains("ours (real-time iteration)"));
        // Without `real_time` (`compare --skip rti`) only the full solves' loop runs.
        let full = run_ours(&set, SqpSettings::default(), 1, false).expect("loops");
        assert_eq!(full.len(), 2 * 2);
        assert!(full.iter().all(|s| s.solver == Solver::Ours));
    }

    #[test]
    fn a_loop_into_an_obstacle_is_counted_and_bad_controls_are_saturated() {
        let mut inst = instance();
        inst.x0 = [0.0, 0.0, 0.0];
        inst.obstacles = [[1e3, 1e3, 0.1]; 8];
        inst.obstacles[0] = [0.55, 0.0, 0.2];
        let period = |t: u32, u0: Vec<f64>| LoopStep {
            solver: Solver::Ipopt,
            name: inst.name.clone(),
            stage: "approach".to_owned(),
            t,
            status: "x".to_owned(),
            success: true,
            iterations: 1,
            solve_time_us: 1.0,
            u0,
        };
        // 1 m/s straight ahead: x = 0.1 .. 0.5, the last two inside the disc [0.35, 0.75].
        let steps: Vec<LoopStep> = (0..5).map(|t| period(t, vec![1.0, 0.0])).collect();
        let set = InstanceSet {
            instances: vec![inst.clone()],
            ..robot::instances::load(&robot::instances::reference_path()).expect("instances")
        };
        let s = &summarize(&set, &steps)[0];
        assert_eq!(s.states_in_obstacle, 2);
        assert_eq!(s.periods, 4, "period 0 is the cold solve");
        assert!(
            (s.min_clearance_m + 0.15).abs() < 1e-9,
            "{}",
            s.min_clearance_m
        );
        // A non-finite control stops the robot; a too fast one is saturated (1 m/s here).
        let broken = vec![period(0, vec![f64::NAN, 0.0]), period(1, vec![1e70, 0.0])];
        let s = &summarize(&set, &broken)[0];
        assert_eq!(s.saturated, 2);
        assert_eq!(s.states_in_obstacle, 0);
        assert!(
            (s.min_clearance_m - 0.25).abs() < 1e-9,
            "{}",
            s.min_clearance_m
        );
    }
}
