//! The Riccati IPM against the Clarabel reference on random OCP-QPs of assorted sizes
//! (feature `std`): objective within 1e-6 relative, primal trajectory within 1e-5, on feasible
//! problems of every [`Shape`] (including duplicated rows, `lower == upper` rows and constraints
//! active at the solution with a zero multiplier), costates compared on the nondegenerate
//! ones; random infeasible problems reported as `PrimalInfeasible` and random unbounded ones as
//! `DualInfeasible` by both; a primal-dual warm start from each solution converges in at most 3
//! iterations.
#![allow(non_snake_case, clippy::needless_range_loop)]

mod common;

use common::{Shape, random_qp};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use runtime::qp::{
    IneqDuals, OcpQp, QpBackend, QpIterate, QpSettings, QpSolver, QpStatus, WarmStart,
};
use runtime::reference::{ClarabelQp, solve_reference};

/// Settings for the comparisons: default, but complementarity `1e-11`. On degenerate QPs (an
/// equality row written as two bounds, weakly active rows) the primal error decays only like
/// `sqrt(mu)`, so matching Clarabel to 1e-5 needs `mu` below the default `1e-10`.
fn accurate() -> QpSettings {
    QpSettings::default().with_tol_comp(1e-11)
}

/// Largest absolute difference between the two primal trajectories, relative to `1 + |ref|`.
fn primal_gap<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    s: &QpSolver<N, NX, NU, NG, NGN>,
    r: &runtime::reference::ReferenceSolution<N, NX, NU>,
) -> f64 {
    let it = s.iterate();
    let mut gap: f64 = 0.0;
    let mut cmp = |a: f64, b: f64| gap = gap.max((a - b).abs() / (1.0 + b.abs()));
    for k in 0..N {
        for i in 0..NX {
            cmp(it.x[k][i], r.x[k][i]);
        }
        for i in 0..NU {
            cmp(it.u[k][i], r.u[k][i]);
        }
    }
    for i in 0..NX {
        cmp(it.x_n[i], r.x_n[i]);
    }
    gap
}

/// Pins some inactive constraints of `qp` at the reference solution `r` (relaxed by 1e-9 so
/// that Clarabel's own 1e-12 violations of other bounds cannot make the QP infeasible): they
/// become active with a zero multiplier and the solution does not change.
fn pin_weakly_active<
    R: Rng,
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    rng: &mut R,
    qp: &mut OcpQp<N, NX, NU, NG, NGN>,
    r: &runtime::reference::ReferenceSolution<N, NX, NU>,
) {
    for k in 0..N {
        let st = &mut qp.stages[k];
        for i in 0..NU {
            let v = r.u[k][i];
            if rng.random_bool(0.3) && v < st.u_ub[i] - 1e-3 && v > st.u_lb[i] + 1e-3 {
                st.u_ub[i] = v + 1e-9;
            }
        }
        for i in 0..NG {
            let mut v = 0.0;
            for j in 0..NX {
                v += st.C[i][j] * r.x[k][j];
            }
            for j in 0..NU {
                v += st.D[i][j] * r.u[k][j];
            }
            if rng.random_bool(0.3) && v > st.g_lb[i] + 1e-3 && v < st.g_ub[i] - 1e-3 {
                st.g_lb[i] = v - 1e-9;
            }
        }
    }
}

/// Largest residual of the slack equations `v - lb - s_l = 0`, `ub - v - s_u = 0` (and
/// `v - lb` of the rows with `lb = ub`) at the iterate `it`, `v` computed from the QP's data.
fn slack_residual<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    qp: &OcpQp<N, NX, NU, NG, NGN>,
    it: &QpIterate<N, NX, NU, NG, NGN>,
) -> f64 {
    fn block<const M: usize>(v: &[f64; M], lb: &[f64; M], ub: &[f64; M], d: &IneqDuals<M>) -> f64 {
        let mut r: f64 = 0.0;
        for i in 0..M {
            if lb[i] == ub[i] {
                r = r.max((v[i] - lb[i]).abs());
                continue;
            }
            if lb[i] > f64::NEG_INFINITY {
                r = r.max((v[i] - lb[i] - d.s_l[i]).abs());
            }
            if ub[i] < f64::INFINITY {
                r = r.max((ub[i] - v[i] - d.s_u[i]).abs());
            }
        }
        r
    }
    let mut r: f64 = 0.0;
    for (k, st) in qp.stages.iter().enumerate() {
        let (x, u) = (&it.x[k], &it.u[k]);
        r = r.max(block(u, &st.u_lb, &st.u_ub, &it.u_bounds[k]));
        if k > 0 {
            r = r.max(block(x, &st.x_lb, &st.x_ub, &it.x_bounds[k]));
        }
        let mut v = [0.0; NG];
        for (i, vi) in v.iter_mut().enumerate() {
            *vi = (0..NX).map(|j| st.C[i][j] * x[j]).sum::<f64>()
                + (0..NU).map(|j| st.D[i][j] * u[j]).sum::<f64>();
        }
        r = r.max(block(&v, &st.g_lb, &st.g_ub, &it.g[k]));
    }
    let t = &qp.terminal;
    r = r.max(block(&it.x_n, &t.x_lb, &t.x_ub, &it.x_n_bounds));
    let mut v = [0.0; NGN];
    for (i, vi) in v.iter_mut().enumerate() {
        *vi = (0..NX).map(|j| t.C[i][j] * it.x_n[j]).sum::<f64>();
    }
    r.max(block(&v, &t.g_lb, &t.g_ub, &it.g_n))
}

/// The residuals a solve stopped on (carried from step to step, see
/// `QpSolver::carried_residuals`) are those of its iterate: evaluated afresh by a solve with
/// the same tolerances that starts there (without floors) and need take no step, they meet the
/// tolerances again and agree with the reported ones far below them.
fn assert_stopped_on_its_own_residuals<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    solver: &QpSolver<N, NX, NU, NG, NGN>,
    qp: &OcpQp<N, NX, NU, NG, NGN>,
    settings: QpSettings,
    case: usize,
) {
    let fresh_settings = settings.with_max_iter(0).with_warm_start_floor(1e-300);
    let mut fresh = QpSolver::<N, NX, NU, NG, NGN>::new(fresh_settings).expect("valid");
    *fresh.iterate_mut() = *solver.iterate();
    assert_eq!(
        fresh.solve(qp, WarmStart::PrimalDual),
        QpStatus::Solved,
        "case {case}: the solution evaluated afresh"
    );
    // The fresh solve resets the slacks to the distances to the bounds: the inequality
    // residuals are evaluated here, from the QP's data.
    let (got, want) = (solver.info().residuals, fresh.info().residuals);
    for (name, a, b) in [
        ("stationarity", got.stat, want.stat),
        ("dynamics", got.eq, want.eq),
        (
            "inequalities",
            got.ineq,
            slack_residual(qp, solver.iterate()),
        ),
    ] {
        assert!(
            (a - b).abs() <= 1e-10,
            "case {case}: {name} residual {a:e} reported, {b:e} evaluated"
        );
    }
}

/// Solves `count` random feasible QPs of each shape and asserts agreement with Clarabel; then a
/// primal-dual warm start from the solution must converge in at most 3 iterations.
fn check_feasible<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    seed: u64,
    count: usize,
) -> usize {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut solver = QpSolver::<N, NX, NU, NG, NGN>::new(accurate()).expect("valid");
    let shapes = [
        Shape::Plain,
        Shape::ManyActive,
        Shape::Degenerate,
        Shape::OneSided,
    ];
    let mut solved = 0;
    for case in 0..count {
        let shape = shapes[case % shapes.len()];
        let mut qp: OcpQp<N, NX, NU, NG, NGN> = random_qp(&mut rng, shape);
        let mut reference = solve_reference(&qp);
        assert_eq!(
            reference.status,
            QpStatus::Solved,
            "Clarabel on case {case} ({shape:?}): {:?}",
            reference.clarabel_status
        );
        let weak = case % 8 == 5;
        if weak {
            pin_weakly_active(&mut rng, &mut qp, &reference);
            reference = solve_reference(&qp);
            assert_eq!(reference.status, QpStatus::Solved);
        }
        let status = solver.solve(&qp, WarmStart::Cold);
        let info = *solver.info();
        assert_eq!(
            status,
            QpStatus::Solved,
            "case {case} ({shape:?}, weak {weak}) N={N} NX={NX} NU={NU} NG={NG} NGN={NGN}: {info:?}"
        );
        let obj_err =
            (info.objective - reference.objective).abs() / reference.objective.abs().max(1.0);
        assert!(
            obj_err <= 1e-6,
            "case {case} ({shape:?}): objective {} vs Clarabel {} (rel {obj_err:e})",
            info.objective,
            reference.objective
        );
        let gap = primal_gap(&solver, &reference);
        assert!(gap <= 1e-5, "case {case} ({shape:?}): primal gap {gap:e}");
        if shape == Shape::Plain && !weak {
            // Nondegenerate problems have unique costates: they must agree too (this pins the
            // sign convention of `pi` that an SQP relies on).
            let mut dual_gap: f64 = 0.0;
            for k in 0..N {
                for i in 0..NX {
                    let (a, b) = (solver.iterate().pi[k][i], reference.pi[k][i]);
                    dual_gap = dual_gap.max((a - b).abs() / (1.0 + b.abs()));
                }
            }
            assert!(dual_gap <= 1e-4, "case {case}: costate gap {dual_gap:e}");
        }
        assert_stopped_on_its_own_residuals(&solver, &qp, accurate(), case);
        // Loose tolerances (as in the SQP's early QPs) stop after more carried steps, whose
        // rounding the fresh evaluation before the stop must not let through.
        let mut loose = QpSolver::<N, NX, NU, NG, NGN>::new(QpSettings::default().with_tol(1e-6))
            .expect("valid");
        assert_eq!(
            loose.solve(&qp, WarmStart::Cold),
            QpStatus::Solved,
            "case {case} loose"
        );
        assert_stopped_on_its_own_residuals(
            &loose,
            &qp,
            QpSettings::default().with_tol(1e-6),
            case,
        );
        let cold_iters = info.iterations;
        assert_eq!(solver.solve(&qp, WarmStart::PrimalDual), QpStatus::Solved);
        assert!(
            solver.info().iterations <= 3,
            "case {case} ({shape:?}): warm start took {} iterations (cold {cold_iters})",
            solver.info().iterations
        );
        solved += 1;
    }
    solved
}

/// Makes a feasible random QP infeasible in one of three ways and checks both solvers say so.
fn check_infeasible<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    seed: u64,
    count: usize,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut solver = QpSolver::<N, NX, NU, NG, NGN>::new(QpSettings::default()).expect("valid");
    for case in 0..count {
        let mut qp: OcpQp<N, NX, NU, NG, NGN> = random_qp(&mut rng, Shape::Plain);
        let how = case % 3;
        match how {
            0 => {
                // x_1 component 0 above everything |u_0| <= 1 can reach.
                let st = &mut qp.stages[0];
                st.u_lb = [-1.0; NU];
                st.u_ub = [1.0; NU];
                let mut reach = st.b[0];
                for j in 0..NX {
                    reach += st.A[0][j] * qp.x0[j];
                }
                for j in 0..NU {
                    reach += st.B[0][j].abs();
                }
                if N > 1 {
                    qp.stages[1].x_lb[0] = reach + 0.5;
                    qp.stages[1].x_ub[0] = f64::INFINITY;
                } else {
                    qp.terminal.x_lb[0] = reach + 0.5;
                    qp.terminal.x_ub[0] = f64::INFINITY;
                }
            }
            1 if NG >= 1 => {
                // A general row u_0 >= u_ub + 0.5 at a random stage.
                let k = rng.random_range(0..N);
                let st = &mut qp.stages[k];
                st.u_ub[0] = 0.5;
                st.C[0] = [0.0; NX];
                st.D[0] = [0.0; NU];
                st.D[0][0] = 1.0;
                st.g_lb[0] = 1.0;
                st.g_ub[0] = f64::INFINITY;
            }
            _ => {
                // Terminal: x_N component 0 in [1, 2] and (as a box of stage N-1 reached
                // through the dynamics) pinned by an impossible pair of terminal bounds.
                qp.terminal.x_lb[0] = 1.0;
                qp.terminal.x_ub[0] = 2.0;
                if NGN >= 1 {
                    qp.terminal.C[0] = [0.0; NX];
                    qp.terminal.C[0][0] = 1.0;
                    qp.terminal.g_lb[0] = f64::NEG_INFINITY;
                    qp.terminal.g_ub[0] = 0.0;
                } else {
                    // Without terminal rows: u_{N-1} drives nothing, so contradict a box
                    // through a state bound of the last stage instead.
                    qp.terminal.x_lb[0] = 3.0;
                    qp.terminal.x_ub[0] = 4.0;
                    let st = &mut qp.stages[N - 1];
                    st.u_lb = [-0.01; NU];
                    st.u_ub = [0.01; NU];
                    for j in 0..NX {
                        st.A[0][j] = 0.0;
                    }
                    st.b[0] = 0.0;
                }
            }
        }
        let reference = solve_reference(&qp);
        assert_eq!(
            reference.status,
            QpStatus::PrimalInfeasible,
            "Clarabel on infeasible case {case} (kind {how}): {:?}",
            reference.clarabel_status
        );
        let status = solver.solve(&qp, WarmStart::Cold);
        assert_eq!(
            status,
            QpStatus::PrimalInfeasible,
            "infeasible case {case} (kind {how}) N={N} NX={NX} NU={NU} NG={NG}: {:?}",
            solver.info()
        );
    }
}

/// Makes input 0 of a random stage free, uncosted in its square and decoupled from everything
/// else, with a linear cost pulling it to -inf: the objective is unbounded below.
fn check_unbounded<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    seed: u64,
    count: usize,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut solver = QpSolver::<N, NX, NU, NG, NGN>::new(QpSettings::default()).expect("valid");
    for case in 0..count {
        let mut qp: OcpQp<N, NX, NU, NG, NGN> = random_qp(&mut rng, Shape::Plain);
        let k = rng.random_range(0..N);
        let st = &mut qp.stages[k];
        for j in 0..NU {
            st.R[0][j] = 0.0;
            st.R[j][0] = 0.0;
        }
        st.S[0] = [0.0; NX];
        for i in 0..NX {
            st.B[i][0] = 0.0;
        }
        for i in 0..NG {
            st.D[i][0] = 0.0;
        }
        st.u_lb[0] = f64::NEG_INFINITY;
        st.u_ub[0] = f64::INFINITY;
        st.r[0] = 1.0;
        let reference = solve_reference(&qp);
        assert_eq!(
            reference.status,
            QpStatus::DualInfeasible,
            "Clarabel, case {case}"
        );
        let status = solver.solve(&qp, WarmStart::Cold);
        assert_eq!(
            status,
            QpStatus::DualInfeasible,
            "unbounded case {case} N={N}: {:?}",
            solver.info()
        );
    }
}

macro_rules! suite {
    ($name:ident, $seed:literal, N = $n:literal, NX = $nx:literal, NU = $nu:literal,
     NG = $ng:literal, NGN = $ngn:literal, feasible = $count:literal, infeasible = $inf:literal) => {
        mod $name {
            #[test]
            fn matches_clarabel_on_random_feasible_qps() {
                let solved = super::check_feasible::<$n, $nx, $nu, $ng, $ngn>($seed, $count);
                assert_eq!(solved, $count);
            }

            #[test]
            fn reports_random_infeasible_qps() {
                super::check_infeasible::<$n, $nx, $nu, $ng, $ngn>($seed + 1000, $inf);
            }

            #[test]
            fn reports_random_unbounded_qps() {
                super::check_unbounded::<$n, $nx, $nu, $ng, $ngn>($seed + 2000, 3);
            }
        }
    };
}

// 8 sizes x 30 feasible QPs = 240 comparisons, 48 infeasible and 24 unbounded QPs.
suite!(
    n1_nx1_nu1,
    1,
    N = 1,
    NX = 1,
    NU = 1,
    NG = 0,
    NGN = 0,
    feasible = 30,
    infeasible = 6
);
suite!(
    n3_nx2_nu1,
    2,
    N = 3,
    NX = 2,
    NU = 1,
    NG = 1,
    NGN = 0,
    feasible = 30,
    infeasible = 6
);
suite!(
    n5_nx2_nu2,
    3,
    N = 5,
    NX = 2,
    NU = 2,
    NG = 2,
    NGN = 1,
    feasible = 30,
    infeasible = 6
);
suite!(
    n10_nx3_nu2,
    4,
    N = 10,
    NX = 3,
    NU = 2,
    NG = 3,
    NGN = 1,
    feasible = 30,
    infeasible = 6
);
suite!(
    n20_nx4_nu2,
    5,
    N = 20,
    NX = 4,
    NU = 2,
    NG = 4,
    NGN = 2,
    feasible = 30,
    infeasible = 6
);
suite!(
    n8_nx3_nu3,
    6,
    N = 8,
    NX = 3,
    NU = 3,
    NG = 9,
    NGN = 0,
    feasible = 30,
    infeasible = 6
);
suite!(
    n15_nx1_nu2,
    7,
    N = 15,
    NX = 1,
    NU = 2,
    NG = 0,
    NGN = 1,
    feasible = 30,
    infeasible = 6
);
suite!(
    n40_nx3_nu3,
    8,
    N = 40,
    NX = 3,
    NU = 3,
    NG = 9,
    NGN = 0,
    feasible = 30,
    infeasible = 6
);

#[test]
fn dock_shaped_qps_match_clarabel() {
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let mut solver = QpSolver::<40, 3, 3, 9, 0>::new(QpSettings::default()).expect("valid");
    for case in 0..10 {
        let qp = common::dock_qp(&mut rng);
        let reference = solve_reference(&qp);
        assert_eq!(reference.status, QpStatus::Solved);
        assert_eq!(
            solver.solve(&qp, WarmStart::Cold),
            QpStatus::Solved,
            "dock case {case}: {:?}",
            solver.info()
        );
        let obj_err = (solver.info().objective - reference.objective).abs()
            / reference.objective.abs().max(1.0);
        assert!(
            obj_err <= 1e-6,
            "dock case {case}: objective rel {obj_err:e}"
        );
        assert!(primal_gap(&solver, &reference) <= 1e-5);
    }
}

/// Largest difference of the signed multipliers of two blocks, relative to `1 + |b|`.
fn multiplier_gap<const M: usize>(a: &IneqDuals<M>, b: &IneqDuals<M>) -> f64 {
    let (a, b) = (a.signed(), b.signed());
    (0..M).fold(0.0, |g: f64, i| {
        g.max((a[i] - b[i]).abs() / (1.0 + b[i].abs()))
    })
}

/// The Clarabel backend of the SQP reports the same solution and the same multipliers of
/// every bound and constraint (unique on nondegenerate problems) as the Riccati IPM: the SQP
/// reads the Hessian's multipliers from either.
#[test]
fn clarabel_backend_reports_the_multipliers_of_the_riccati_ipm() {
    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    let mut ipm = QpSolver::<12, 3, 2, 2, 1>::new(accurate()).expect("valid");
    let mut clarabel =
        <ClarabelQp<12, 3, 2, 2, 1> as QpBackend<12, 3, 2, 2, 1>>::new(accurate()).expect("valid");
    let mut active = 0;
    for case in 0..12 {
        let qp: OcpQp<12, 3, 2, 2, 1> = random_qp(&mut rng, Shape::Plain);
        assert_eq!(ipm.solve(&qp, WarmStart::Cold), QpStatus::Solved);
        assert_eq!(
            QpBackend::solve(&mut clarabel, &qp, WarmStart::Cold),
            QpStatus::Solved
        );
        let (a, b) = (ipm.iterate(), QpBackend::iterate(&clarabel));
        let mut gap: f64 = 0.0;
        for k in 0..12 {
            gap = gap
                .max(multiplier_gap(&a.u_bounds[k], &b.u_bounds[k]))
                .max(multiplier_gap(&a.g[k], &b.g[k]));
            if k > 0 {
                gap = gap.max(multiplier_gap(&a.x_bounds[k], &b.x_bounds[k]));
            }
            for i in 0..3 {
                gap = gap.max((a.pi[k][i] - b.pi[k][i]).abs() / (1.0 + b.pi[k][i].abs()));
            }
            active += b.g[k].signed().iter().filter(|v| v.abs() > 1e-6).count();
        }
        gap = gap
            .max(multiplier_gap(&a.x_n_bounds, &b.x_n_bounds))
            .max(multiplier_gap(&a.g_n, &b.g_n));
        assert!(gap <= 1e-4, "case {case}: multiplier gap {gap:e}");
        let obj = QpBackend::info(&clarabel).objective;
        assert!((ipm.info().objective - obj).abs() <= 1e-6 * obj.abs().max(1.0));
    }
    // The comparison covers active constraints, not only zero multipliers.
    assert!(active > 0);
}
