//! The SQP on all 40 reference instances from the reference cold start: every solve reaches a
//! KKT point, checked here by an evaluation written from the kernels (not the solver's own
//! residuals); dock reaches the best known objective; approach (several local minima) is
//! compared with IPOPT. Also: NaN and infinite inputs give a status, not a panic or a hang.

#![allow(clippy::needless_range_loop)]

use generated::{Approach, Dock, approach_parameters, dock_parameters};
use robot::instances::{Instance, InstanceSet, Stage, load, reference_path};
use runtime::OcpProblem;
use runtime::qp::{QpBackend, QpStatus};
use runtime::reference::ClarabelQp;
use runtime::sqp::{
    Convexification, Globalization, NoClock, Sqp, SqpInfo, SqpIterate, SqpIterationRecord,
    SqpSettings, SqpStart, SqpStatus,
};

const TOL: f64 = 1e-6;

/// KKT residuals of an iterate, evaluated independently from the kernels with dense matrices.
#[derive(Debug, Default)]
struct Kkt {
    stat: f64,
    eq: f64,
    viol: f64,
    comp: f64,
    objective: f64,
}

fn dense(rows: &[u16], cols: &[u16], vals: &[f64], nrows: usize, ncols: usize) -> Vec<Vec<f64>> {
    let mut m = vec![vec![0.0; ncols]; nrows];
    for ((&r, &c), &v) in rows.iter().zip(cols).zip(vals) {
        m[r as usize][c as usize] = v;
    }
    m
}

/// Violation and complementarity of `v` in `[lb, ub]` with signed multiplier `nu`.
fn bound(v: f64, lb: f64, ub: f64, nu: f64, kkt: &mut Kkt) {
    kkt.viol = kkt.viol.max(lb - v).max(v - ub);
    let c = if nu > 0.0 {
        if ub.is_finite() { nu * (ub - v) } else { nu }
    } else if nu < 0.0 {
        if lb.is_finite() { -nu * (v - lb) } else { -nu }
    } else {
        0.0
    };
    kkt.comp = kkt.comp.max(c.abs());
}

fn evaluate<P: OcpProblem, const N: usize, const NU: usize, const NG: usize>(
    it: &SqpIterate<N, 3, NU, NG, 0>,
    p: &[f64],
) -> Kkt {
    let (nx, nu, ng) = (P::NX, P::NU, P::NG);
    let nz = nx + nu;
    let mut kkt = Kkt::default();
    // Gradient of the Lagrangian in every x_k (k = 0..=N) and u_k.
    let mut gx = vec![vec![0.0; nx]; N + 1];
    let mut gu = vec![vec![0.0; nu]; N];
    for k in 0..N {
        let (x, u) = (&it.x[k][..], &it.u[k][..]);
        let next: &[f64] = if k + 1 < N { &it.x[k + 1] } else { &it.x_n };
        kkt.objective += P::stage_cost(x, u, p).unwrap();
        let mut f = vec![0.0; nx];
        P::dynamics(x, u, p, &mut f).unwrap();
        for i in 0..nx {
            kkt.eq = kkt.eq.max((f[i] - next[i]).abs());
        }
        let mut jf = vec![0.0; P::JAC_DYNAMICS_ROWS.len()];
        P::dynamics_jacobian(x, u, p, &mut jf).unwrap();
        let jf = dense(P::JAC_DYNAMICS_ROWS, P::JAC_DYNAMICS_COLS, &jf, nx, nz);
        let mut grad = vec![0.0; P::GRAD_STAGE_COST_ROWS.len()];
        P::stage_cost_gradient(x, u, p, &mut grad).unwrap();
        let mut g = vec![0.0; ng];
        P::stage_constraints(x, u, p, &mut g).unwrap();
        let mut jg = vec![0.0; P::JAC_STAGE_CONSTRAINTS_ROWS.len()];
        P::stage_constraints_jacobian(x, u, p, &mut jg).unwrap();
        let jg = dense(
            P::JAC_STAGE_CONSTRAINTS_ROWS,
            P::JAC_STAGE_CONSTRAINTS_COLS,
            &jg,
            ng,
            nz,
        );
        let mut lz = vec![0.0; nz];
        for (&r, &v) in P::GRAD_STAGE_COST_ROWS.iter().zip(&grad) {
            lz[r as usize] += v;
        }
        for j in 0..nz {
            for i in 0..nx {
                lz[j] += jf[i][j] * it.pi[k][i];
            }
            for i in 0..ng {
                lz[j] += jg[i][j] * it.nu_g[k][i];
            }
        }
        for i in 0..nx {
            gx[k][i] += lz[i];
            gx[k + 1][i] -= it.pi[k][i];
        }
        for j in 0..nu {
            gu[k][j] = lz[nx + j] + it.nu_u[k][j];
            bound(u[j], P::U_LB[j], P::U_UB[j], it.nu_u[k][j], &mut kkt);
        }
        for i in 0..ng {
            bound(g[i], P::G_LB[i], P::G_UB[i], it.nu_g[k][i], &mut kkt);
        }
        if k > 0 {
            for i in 0..nx {
                gx[k][i] += it.nu_x[k][i];
                bound(x[i], P::X_LB[i], P::X_UB[i], it.nu_x[k][i], &mut kkt);
            }
        }
    }
    kkt.objective += P::terminal_cost(&it.x_n, p).unwrap();
    let mut grad = vec![0.0; P::GRAD_TERMINAL_COST_ROWS.len()];
    P::terminal_cost_gradient(&it.x_n, p, &mut grad).unwrap();
    for (&r, &v) in P::GRAD_TERMINAL_COST_ROWS.iter().zip(&grad) {
        gx[N][r as usize] += v;
    }
    for i in 0..nx {
        gx[N][i] += it.nu_xn[i];
        bound(it.x_n[i], P::X_LB[i], P::X_UB[i], it.nu_xn[i], &mut kkt);
    }
    assert_eq!(
        P::NG_TERMINAL,
        0,
        "terminal constraints are not evaluated here"
    );
    // x_0 is fixed: no stationarity condition for it.
    for v in gx.iter().skip(1).flatten().chain(gu.iter().flatten()) {
        kkt.stat = kkt.stat.max(v.abs());
    }
    kkt
}

#[derive(Debug)]
struct Outcome {
    name: String,
    stage: Stage,
    objective: f64,
    ipopt: f64,
    best_known: f64,
}

#[track_caller]
fn check<P: OcpProblem, const N: usize, const NU: usize, const NG: usize, Q>(
    sqp: &mut Sqp<P, N, 3, NU, NG, 0, Q>,
    inst: &Instance,
    p: &[f64],
) -> Outcome
where
    Q: QpBackend<N, 3, NU, NG, 0>,
{
    let status = sqp.solve(&inst.x0, p, SqpStart::Cold);
    let info = *sqp.info();
    assert_eq!(status, SqpStatus::Converged, "{}: {info:?}", inst.name);
    let kkt = evaluate::<P, N, NU, NG>(sqp.iterate(), p);
    assert!(
        kkt.stat <= TOL && kkt.eq <= TOL && kkt.viol <= TOL && kkt.comp <= TOL,
        "{}: independent KKT check failed: {kkt:?}",
        inst.name
    );
    assert!(
        (kkt.objective - info.objective).abs() <= 1e-9 * kkt.objective.abs().max(1.0),
        "{}: objective {} reported as {}",
        inst.name,
        kkt.objective,
        info.objective
    );
    let r = inst.reference.expect("the reference set has references");
    Outcome {
        name: inst.name.clone(),
        stage: inst.stage,
        objective: kkt.objective,
        ipopt: r.ipopt_objective,
        best_known: r.best_known_objective,
    }
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b) / b.abs().max(1e-12)
}

#[test]
fn sqp_reaches_a_kkt_point_on_every_reference_instance_from_the_cold_start() {
    let set = load(&reference_path()).expect("reference instances");
    assert_eq!(set.instances.len(), 40);
    let settings = SqpSettings::default();
    let mut approach = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).unwrap());
    let mut dock = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).unwrap());
    let outcomes: Vec<Outcome> = set
        .instances
        .iter()
        .map(|inst| match inst.stage {
            Stage::Approach => {
                let p = approach_parameters(inst.goal, &inst.obstacles);
                check(&mut approach, inst, &p)
            }
            Stage::Dock => {
                let p = dock_parameters(inst.goal, &inst.obstacles, inst.target);
                check(&mut dock, inst, &p)
            }
        })
        .collect();
    for o in outcomes.iter().filter(|o| o.stage == Stage::Dock) {
        assert!(
            rel(o.objective, o.best_known).abs() <= 1e-4,
            "{}: dock objective {} vs best known {}",
            o.name,
            o.objective,
            o.best_known
        );
    }
    let approach: Vec<&Outcome> = outcomes
        .iter()
        .filter(|o| o.stage == Stage::Approach)
        .collect();
    let as_good = approach
        .iter()
        .filter(|o| rel(o.objective, o.ipopt) <= 1e-4)
        .count();
    // The goal: 14 of 20 (OpEn 13/20, acados 13/19). Measured: 14 with the default
    // filter line search, 13 with the l1 merit line search, which holds the iterates back
    // where the first steps break the dynamics to lower the cost.
    assert!(
        as_good >= 14,
        "approach no worse than IPOPT on only {as_good} of 20: {approach:#?}"
    );
}

/// With every obstacle slot in use, by real obstacles far from the path instead of the parked
/// ones, the approach problems still converge to KKT points. The parked obstacles' large slacks
/// had hidden a fault: the inexact QP tolerance, relative to the size of the QP's gradient, let
/// a QP be solved by the zero step while the iterate was not a KKT point, and 11 of the 20
/// solves stopped at the iteration limit.
#[test]
fn approach_with_every_obstacle_slot_in_use_still_converges() {
    let set = load(&reference_path()).expect("reference instances");
    let settings = SqpSettings::default();
    let mut approach = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).unwrap());
    let mut far_slots = 0;
    for inst in set.instances.iter().filter(|i| i.stage == Stage::Approach) {
        let mut inst = inst.clone();
        for (j, o) in inst.obstacles.iter_mut().enumerate() {
            if o[0] > 900.0 {
                *o = [15.0 + 3.0 * j as f64, -15.0, 0.3];
                far_slots += 1;
            }
        }
        let p = approach_parameters(inst.goal, &inst.obstacles);
        check(&mut approach, &inst, &p);
    }
    assert!(far_slots >= 20, "the instances park {far_slots} obstacles");
}

/// The same SQP with its QP subproblems solved by Clarabel instead of the Riccati interior
/// point reaches the same KKT points (the comparison path of the benchmarks).
#[test]
fn sqp_on_the_clarabel_qp_path_reaches_the_same_kkt_points() {
    let set = load(&reference_path()).expect("reference instances");
    let settings = SqpSettings::default();
    let mut riccati = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).unwrap());
    let mut clarabel =
        Box::new(Sqp::<Dock, 40, 3, 3, 9, 0, ClarabelQp<40, 3, 3, 9, 0>>::new(settings).unwrap());
    let mut riccati_a = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).unwrap());
    let mut clarabel_a = Box::new(
        Sqp::<Approach, 40, 3, 2, 8, 0, ClarabelQp<40, 3, 2, 8, 0>>::new(settings).unwrap(),
    );
    let mut compared = 0;
    for inst in set
        .instances
        .iter()
        .filter(|i| i.name.ends_with(['0', '1']))
    {
        let (ours, reference) = match inst.stage {
            Stage::Dock => {
                let p = dock_parameters(inst.goal, &inst.obstacles, inst.target);
                (
                    check(&mut riccati, inst, &p),
                    check(&mut clarabel, inst, &p),
                )
            }
            Stage::Approach => {
                let p = approach_parameters(inst.goal, &inst.obstacles);
                (
                    check(&mut riccati_a, inst, &p),
                    check(&mut clarabel_a, inst, &p),
                )
            }
        };
        if inst.stage == Stage::Approach && rel(ours.objective, reference.objective).abs() > 1e-4 {
            // Another local minimum of the approach problem (both are verified KKT points).
            continue;
        }
        assert!(
            rel(ours.objective, reference.objective).abs() <= 1e-6,
            "{}: {} (Riccati) vs {} (Clarabel)",
            inst.name,
            ours.objective,
            reference.objective
        );
        compared += 1;
    }
    assert!(
        compared >= 6,
        "only {compared} instances ended at the same point"
    );
}

/// Runs of one setting on one stage's instances: the objective of every instance, and SQP
/// iterations, QP iterations and QPs solved again with convexified blocks, in all.
fn stage_runs(stage: Stage, settings: SqpSettings) -> (Vec<f64>, u32, u32, u32) {
    let set = load(&reference_path()).expect("reference instances");
    let mut approach = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).unwrap());
    let mut dock = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).unwrap());
    let (mut sqp_iterations, mut qp_iterations, mut resolves) = (0, 0, 0);
    let mut count = |info: &SqpInfo| {
        sqp_iterations += info.iterations;
        qp_iterations += info.qp_iterations;
        resolves += info.qp_resolves;
    };
    let objectives = set
        .instances
        .iter()
        .filter(|i| i.stage == stage)
        .map(|inst| {
            let o = match stage {
                Stage::Approach => {
                    let p = approach_parameters(inst.goal, &inst.obstacles);
                    let o = check(&mut approach, inst, &p);
                    count(approach.info());
                    o
                }
                Stage::Dock => {
                    let p = dock_parameters(inst.goal, &inst.obstacles, inst.target);
                    let o = check(&mut dock, inst, &p);
                    count(dock.info());
                    o
                }
            };
            o.objective
        })
        .collect();
    (objectives, sqp_iterations, qp_iterations, resolves)
}

/// The QPs solved again with convexified blocks, far from a solution, solved to `0.1 e`
/// without a cap: fewer interior-point iterations, the same local minima. A step the line
/// search refused is followed by an exact QP, which the closed loops of `sqp_closed_loop.rs`
/// need at this looseness (without it approach-010 stood still in one period).
#[test]
fn looser_convexified_qps_take_fewer_iterations_at_the_same_points() {
    let (objective_loose, sqp_loose, qp_loose, resolves_loose) =
        stage_runs(Stage::Approach, SqpSettings::default());
    let (objective_tight, sqp_tight, qp_tight, _) = stage_runs(
        Stage::Approach,
        SqpSettings::default().with_convexified_qp_tol_ratio(1.0),
    );
    assert!(resolves_loose > 100, "{resolves_loose} QPs solved again");
    for (a, b) in objective_loose.iter().zip(&objective_tight) {
        assert!(rel(*a, *b).abs() <= 1e-6, "{a} vs {b}");
    }
    // Measured: 1 255 against 1 533 interior-point iterations, 235 against 234 SQP ones (1 269
    // against 1 550 before the cold QPs started at `mu0 = 0.1`; 1 954 and 234 with those QPs
    // capped like the others, before the setting existed).
    assert!(
        10 * qp_loose <= 9 * qp_tight && sqp_loose <= sqp_tight + sqp_tight / 20,
        "QP iterations {qp_loose} vs {qp_tight}, SQP iterations {sqp_loose} vs {sqp_tight}"
    );
}

/// The first `count` approach instances of `set`, each with its parameter vector.
fn first_approach_instances(
    set: &InstanceSet,
    count: usize,
) -> impl Iterator<Item = (&Instance, [f64; generated::approach::NP])> {
    set.instances
        .iter()
        .filter(|i| i.stage == Stage::Approach)
        .take(count)
        .map(|i| (i, approach_parameters(i.goal, &i.obstacles)))
}

/// A cold solve of `inst` with its iteration log.
fn logged_cold_solve(
    sqp: &mut Sqp<Approach, 40, 3, 2, 8, 0>,
    inst: &Instance,
    p: &[f64],
) -> (SqpStatus, Vec<SqpIterationRecord>) {
    let mut log = Vec::new();
    let status = sqp.solve_observed(
        &inst.x0,
        p,
        SqpStart::Cold,
        &mut NoClock,
        &mut |r: &SqpIterationRecord| log.push(*r),
    );
    (status, log)
}

/// The iteration log of `Sqp::solve_observed`: one record per iteration, numbered from 1, whose
/// QP work adds up to the solve's, with the residuals where each QP was built (falling to the
/// tolerance only after the last), and the same solve as without an observer; a failed QP's
/// iteration is logged too, as the last, and a step the line search refused is flagged.
#[test]
fn the_iteration_log_accounts_for_every_iteration_of_the_same_solve() {
    let set = load(&reference_path()).expect("reference instances");
    let mut sqp = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(SqpSettings::default()).unwrap());
    for (inst, p) in first_approach_instances(&set, 3) {
        assert_eq!(
            sqp.solve(&inst.x0, &p, SqpStart::Cold),
            SqpStatus::Converged
        );
        let (plain, plain_u) = (*sqp.info(), sqp.iterate().u);
        let (status, log) = logged_cold_solve(&mut sqp, inst, &p);
        assert_eq!(status, SqpStatus::Converged);
        let info = *sqp.info();
        assert_eq!(sqp.iterate().u, plain_u, "{}: another solution", inst.name);
        assert_eq!(info.qp_iterations, plain.qp_iterations);
        assert_eq!(log.len(), info.iterations as usize, "{}", inst.name);
        for (i, r) in log.iter().enumerate() {
            assert_eq!(r.iteration as usize, i + 1);
            assert!(
                r.step > 0.0 && r.step <= 1.0,
                "{}: step {}",
                inst.name,
                r.step
            );
            // Under `WhenNeeded` blocks are convexified only for a QP solved again.
            assert!(
                r.qp_resolved || r.convexified_blocks == 0,
                "{}: {r:?}",
                inst.name
            );
            // Every QP was built where the solve had not yet converged.
            assert!(r.residuals.max() > 1e-6, "{}: {r:?}", inst.name);
        }
        let qp: u32 = log.iter().map(|r| r.qp_iterations).sum();
        let resolved = log.iter().filter(|r| r.qp_resolved).count();
        assert_eq!(qp, info.qp_iterations, "{}", inst.name);
        assert_eq!(resolved, info.qp_resolves as usize, "{}", inst.name);
        // The first QP is built at the cold start, whose objective the log reports.
        assert!(
            log[0].objective > info.objective,
            "{}: {:?}",
            inst.name,
            log[0]
        );
        assert!(log.iter().all(|r| r.qp_status == QpStatus::Solved));
    }
    // A QP that fails ends the solve; its iteration is the log's last record, with no step.
    let starved = SqpSettings::default().with_qp(SqpSettings::default().qp.with_max_iter(1));
    let mut sqp = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(starved).unwrap());
    let inst = set
        .instances
        .iter()
        .find(|i| i.stage == Stage::Approach)
        .unwrap();
    let p = approach_parameters(inst.goal, &inst.obstacles);
    let (status, log) = logged_cold_solve(&mut sqp, inst, &p);
    assert_eq!(status, SqpStatus::QpFailure);
    assert_eq!(log.len(), sqp.info().iterations as usize);
    let last = log.last().expect("the failed iteration is logged");
    assert_eq!(last.qp_status, QpStatus::MaxIterations);
    assert_eq!(last.step, 0.0);
    // A step the line search refuses is logged as such. With only the full step to try (a merit
    // line search with `min_step = 1`), a refused step is taken anyway and counted.
    let full_only = SqpSettings {
        globalization: Globalization::MeritLineSearch,
        min_step: 1.0,
        ..SqpSettings::default()
    };
    let mut sqp = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(full_only).unwrap());
    let mut refused = 0;
    for (inst, p) in first_approach_instances(&set, 3) {
        let (_, log) = logged_cold_solve(&mut sqp, inst, &p);
        let flagged = log.iter().filter(|r| r.line_search_failed).count();
        assert_eq!(
            flagged,
            sqp.info().line_search_failures as usize,
            "{}",
            inst.name
        );
        assert!(
            log.iter()
                .all(|r| r.step == 1.0 || r.qp_status != QpStatus::Solved),
            "{}: a step shorter than the only one tried",
            inst.name
        );
        refused += flagged;
    }
    assert!(refused > 0, "no refused step to log");
}

/// The SQP starts its cold QPs (the first of every cold solve) at the barrier parameter
/// `mu0 = 0.1` instead of the QP solver's default `1`: fewer interior-point iterations on the
/// dock, where the first QP is the largest share, at the same points and SQP iterations.
#[test]
fn cold_qps_started_at_a_smaller_barrier_take_fewer_iterations_at_the_same_points() {
    let default = SqpSettings::default();
    assert!(
        (default.qp.mu0 - 0.1).abs() < 1e-15,
        "mu0 {}",
        default.qp.mu0
    );
    let (objective_small, sqp_small, qp_small, _) = stage_runs(Stage::Dock, default);
    let (objective_one, sqp_one, qp_one, _) =
        stage_runs(Stage::Dock, default.with_qp(default.qp.with_mu0(1.0)));
    for (a, b) in objective_small.iter().zip(&objective_one) {
        assert!(rel(*a, *b).abs() <= 1e-5, "{a} vs {b}");
    }
    // Measured: 275 against 315 interior-point iterations, 110 SQP iterations for both.
    assert!(
        10 * qp_small <= 9 * qp_one && sqp_small <= sqp_one + sqp_one / 20,
        "QP iterations {qp_small} vs {qp_one}, SQP iterations {sqp_small} vs {sqp_one}"
    );
}

/// Keeping the exact Hessian blocks whenever the QP is convex without them gives the SQP its
/// fast local convergence back: fewer iterations than convexifying every block, same KKT
/// points. Solving the early QPs inexactly saves interior-point iterations, not SQP ones.
#[test]
fn exact_blocks_and_inexact_early_qps_save_iterations_at_the_same_kkt_points() {
    let exact = SqpSettings::default().with_inexact_qp(0.0, 0.0);
    let (objective_exact, sqp_exact, qp_exact, resolves_exact) = stage_runs(Stage::Dock, exact);
    let (objective_always, sqp_always, _, resolves_always) = stage_runs(
        Stage::Dock,
        exact.with_convexification(Convexification::Always),
    );
    let (objective_default, sqp_default, qp_default, _) =
        stage_runs(Stage::Dock, SqpSettings::default());
    // Convexifying first never solves a QP twice; trying the exact blocks first sometimes
    // meets negative curvature and solves again, but not on most iterations.
    assert_eq!(resolves_always, 0);
    assert!(
        resolves_exact > 0 && 2 * resolves_exact < sqp_exact,
        "{resolves_exact} re-solves in {sqp_exact} iterations"
    );
    for ((a, b), c) in objective_exact
        .iter()
        .zip(&objective_always)
        .zip(&objective_default)
    {
        assert!(
            rel(*a, *b).abs() <= 1e-5 && rel(*c, *b).abs() <= 1e-5,
            "{a} {b} {c}"
        );
    }
    // Measured: 108 SQP iterations with the exact blocks first, 151 convexifying always;
    // 647 interior-point iterations with exact QPs, 428 with the inexact early ones.
    assert!(
        10 * sqp_exact <= 8 * sqp_always,
        "{sqp_exact} vs {sqp_always} SQP iterations"
    );
    assert!(
        10 * qp_default <= 8 * qp_exact && sqp_default <= sqp_exact + sqp_exact / 10,
        "QP iterations {qp_default} vs {qp_exact}, SQP iterations {sqp_default} vs {sqp_exact}"
    );
}

/// A problem without a feasible point is reported as such, after the first QP and without a
/// step: at the centre of an obstacle of radius 10 m, the decay CBF asks the first step to
/// leave `0.55 r` behind (`h(x_1) >= (1 - 0.3) h(x_0)` with `h = d^2 - r^2`), and the robot covers
/// at most 0.1 m per step (0.04 m docking). Its linearisation has no feasible point either
/// (`grad h = 0` there), so the QP solver's certificate ends the solve. Both solvers stay usable
/// afterwards.
#[test]
fn a_start_that_no_input_can_save_is_reported_infeasible() {
    let set = load(&reference_path()).expect("reference instances");
    let mut approach =
        Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(SqpSettings::default()).unwrap());
    let mut dock = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(SqpSettings::default()).unwrap());
    for inst in set.instances.iter().take(4) {
        let mut trapped = inst.obstacles;
        trapped[0] = [inst.x0[0], inst.x0[1], 10.0];
        let mut log = Vec::new();
        let mut record = |r: &SqpIterationRecord| log.push(*r);
        let (status, iterations) = match inst.stage {
            Stage::Approach => {
                let p = approach_parameters(inst.goal, &trapped);
                let status = approach.solve_observed(
                    &inst.x0,
                    &p,
                    SqpStart::Cold,
                    &mut NoClock,
                    &mut record,
                );
                (status, approach.info().iterations)
            }
            Stage::Dock => {
                let p = dock_parameters(inst.goal, &trapped, inst.target);
                let status =
                    dock.solve_observed(&inst.x0, &p, SqpStart::Cold, &mut NoClock, &mut record);
                (status, dock.info().iterations)
            }
        };
        assert_eq!(status, SqpStatus::Infeasible, "{}", inst.name);
        assert_eq!(iterations, 1, "{}", inst.name);
        let last = log.last().expect("the infeasible QP is logged");
        assert_eq!(last.qp_status, QpStatus::PrimalInfeasible, "{}", inst.name);
        assert_eq!(last.step, 0.0, "{}", inst.name);
    }
    for inst in set.instances.iter().take(2) {
        let status = match inst.stage {
            Stage::Approach => approach.solve(
                &inst.x0,
                &approach_parameters(inst.goal, &inst.obstacles),
                SqpStart::Cold,
            ),
            Stage::Dock => dock.solve(
                &inst.x0,
                &dock_parameters(inst.goal, &inst.obstacles, inst.target),
                SqpStart::Cold,
            ),
        };
        assert_eq!(status, SqpStatus::Converged, "{}", inst.name);
    }
}

#[test]
fn non_finite_inputs_give_a_status() {
    let set = load(&reference_path()).expect("reference instances");
    let inst = set
        .instances
        .iter()
        .find(|i| i.stage == Stage::Dock)
        .unwrap();
    let mut dock = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(SqpSettings::default()).unwrap());
    let p = dock_parameters(inst.goal, &inst.obstacles, inst.target);
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut q = p;
        q[5] = bad;
        assert_eq!(
            dock.solve(&inst.x0, &q, SqpStart::Cold),
            SqpStatus::NonFinite
        );
        let mut x0 = inst.x0;
        x0[2] = bad;
        assert_eq!(dock.solve(&x0, &p, SqpStart::Cold), SqpStatus::NonFinite);
        assert_eq!(dock.info().status, SqpStatus::NonFinite);
    }
    assert_eq!(
        dock.solve(&inst.x0, &p[..10], SqpStart::Cold),
        SqpStatus::InvalidInput
    );
    // A NaN planted in the warm-start iterate is detected and replaced by the cold start.
    dock.iterate_mut().u[3][0] = f64::NAN;
    assert_eq!(
        dock.solve(&inst.x0, &p, SqpStart::Warm),
        SqpStatus::Converged
    );
    // The solver is still usable after all of that.
    assert_eq!(
        dock.solve(&inst.x0, &p, SqpStart::Cold),
        SqpStatus::Converged
    );
    // Mismatched const generics are an error at construction, not a panic later.
    assert!(Sqp::<Dock, 20, 3, 3, 9, 0>::new(SqpSettings::default()).is_err());
    assert!(Sqp::<Dock, 40, 3, 2, 9, 0>::new(SqpSettings::default()).is_err());
    assert!(Sqp::<Dock, 40, 3, 3, 9, 0>::new(SqpSettings::default().with_tol(f64::NAN)).is_err());
    let no_warm_iterations = SqpSettings::default().with_qp_warm_max_iter(0);
    assert!(Sqp::<Dock, 40, 3, 3, 9, 0>::new(no_warm_iterations).is_err());
    for (factor, max) in [(-1.0, 1e-4), (f64::NAN, 1e-4), (1e-2, f64::INFINITY)] {
        let settings = SqpSettings::default().with_inexact_qp(factor, max);
        assert!(
            Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).is_err(),
            "{factor} {max}"
        );
    }
    for max in [-1e-2, f64::NAN, f64::INFINITY] {
        let settings = SqpSettings::default().with_rti_qp_tol_max(max);
        assert!(Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).is_err(), "{max}");
    }
    // The retry's loosening must keep the tolerance below the KKT error.
    for (factor, ratio) in [(1e-2, 0.5), (1e-2, f64::NAN), (1e-2, 100.0), (0.2, 10.0)] {
        let settings = SqpSettings::default()
            .with_inexact_qp(factor, 1e-3)
            .with_convexified_qp_tol_ratio(ratio);
        assert!(
            Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).is_err(),
            "{factor} {ratio}"
        );
    }
}
