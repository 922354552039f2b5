//! Tiny hand-checkable OCP-QPs (solutions in the comments), one test per status, warm starts
//! and the workspace sizes. No `std` feature needed.
#![allow(non_snake_case, clippy::needless_range_loop)]

use runtime::qp::{OcpQp, QpSettings, QpSolver, QpStatus, WarmStart};

#[track_caller]
fn assert_close(got: f64, want: f64, tol: f64) {
    assert!(
        (got - want).abs() <= tol,
        "got {got}, want {want} (tol {tol})"
    );
}

fn solver<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize>()
-> QpSolver<N, NX, NU, NG, NGN> {
    QpSolver::new(QpSettings::default()).expect("default settings are valid")
}

/// N = 1, x1 = x0 + u, x0 = 1, cost 1/2 u^2 + 1/2 x1^2.
fn scalar_qp() -> OcpQp<1, 1, 1, 0, 0> {
    let mut qp = OcpQp::new();
    qp.x0 = [1.0];
    qp.stages[0].A = [[1.0]];
    qp.stages[0].B = [[1.0]];
    qp.stages[0].R = [[1.0]];
    qp.terminal.Q = [[1.0]];
    qp
}

#[test]
fn qp_unconstrained_scalar_solved() {
    // min 1/2 u^2 + 1/2 (1 + u)^2: u = -1/2, x1 = 1/2, objective 1/4.
    // Costate: Q_N x1 - pi_0 = 0, so pi_0 = 1/2.
    let qp = scalar_qp();
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::Solved);
    let it = s.iterate();
    assert_close(it.u[0][0], -0.5, 1e-9);
    assert_close(it.x_n[0], 0.5, 1e-9);
    assert_close(it.pi[0][0], 0.5, 1e-9);
    assert_close(s.info().objective, 0.25, 1e-9);
    // Without inequalities one Newton step is exact.
    assert_eq!(s.info().iterations, 1);
}

#[test]
fn qp_box_active_bound_solved() {
    // Add u >= -1/4: u = -1/4, x1 = 3/4, objective 1/32 + 9/32 = 5/16.
    // Stationarity R u + pi - lam_l = 0 with pi = x1 gives lam_l = -1/4 + 3/4 = 1/2.
    let mut qp = scalar_qp();
    qp.stages[0].u_lb = [-0.25];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::Solved);
    let it = s.iterate();
    assert_close(it.u[0][0], -0.25, 1e-7);
    assert_close(it.x_n[0], 0.75, 1e-7);
    assert_close(it.u_bounds[0].lam_l[0], 0.5, 1e-7);
    assert_close(it.u_bounds[0].lam_u[0], 0.0, 0.0);
    assert_close(it.u_bounds[0].signed()[0], -0.5, 1e-7);
    assert_close(s.info().objective, 5.0 / 16.0, 1e-7);
    let r = s.info().residuals;
    assert!(r.stat <= 1e-8 && r.eq <= 1e-8 && r.ineq <= 1e-8 && r.comp <= 1e-8);
}

#[test]
fn qp_cross_term_solved() {
    // Stage cost 1/2 u^2 + u S x0 with S = 1, x0 = 1, terminal 1/2 x1^2, x1 = x0 + u:
    // u + 1 + (1 + u) = 0 gives u = -1, x1 = 0, objective 1/2 - 1 = -1/2.
    let mut qp = scalar_qp();
    qp.stages[0].S = [[1.0]];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::Solved);
    assert_close(s.iterate().u[0][0], -1.0, 1e-9);
    assert_close(s.iterate().x_n[0], 0.0, 1e-9);
    assert_close(s.info().objective, -0.5, 1e-9);
}

#[test]
fn qp_terminal_equality_solved() {
    // N = 2, x_{k+1} = x_k + u_k, x0 = 0, cost 1/2 (u0^2 + u1^2), terminal C_N x_2 = 1 given as
    // lower == upper: u0 = u1 = 1/2, x1 = 1/2, objective 1/4. u_k + pi_k = 0 gives pi = -1/2, and
    // -pi_1 - (lam_l - lam_u) = 0 gives lam_l - lam_u = 1/2.
    let mut qp = OcpQp::<2, 1, 1, 0, 1>::new();
    for st in &mut qp.stages {
        st.A = [[1.0]];
        st.B = [[1.0]];
        st.R = [[1.0]];
    }
    qp.terminal.C = [[1.0]];
    qp.terminal.g_lb = [1.0];
    qp.terminal.g_ub = [1.0];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::Solved);
    let it = s.iterate();
    assert_close(it.u[0][0], 0.5, 1e-7);
    assert_close(it.u[1][0], 0.5, 1e-7);
    assert_close(it.x[1][0], 0.5, 1e-7);
    assert_close(it.x_n[0], 1.0, 1e-7);
    assert_close(it.pi[0][0], -0.5, 1e-7);
    assert_close(it.pi[1][0], -0.5, 1e-7);
    // lower == upper: the free multiplier y carries it, lam_l = lam_u = 0.
    assert_close(it.g_n.y[0], 0.5, 1e-7);
    assert_close(it.g_n.signed()[0], -0.5, 1e-7);
    assert_close(it.g_n.lam_l[0] + it.g_n.lam_u[0], 0.0, 0.0);
    assert_close(s.info().objective, 0.25, 1e-7);
}

#[test]
fn qp_state_bound_and_duplicate_general_constraints_solved() {
    // N = 2, NX = 1, NU = 1, x_{k+1} = x_k + u_k, x0 = 1, cost 1/2 (u0^2 + u1^2) + 1/2 x2^2 * 10
    // with x1 >= 0.8 (state box) and the duplicated general constraint x_1 + u_1 >= 0.7 (twice).
    // Without constraints: u0 = u1 = -10/21 (x1 = 0.524). With x1 = 0.8 (u0 = -0.2) and
    // x2 = 0.8 + u1: min 1/2 u1^2 + 5 (0.8 + u1)^2 gives u1 = -8/11, x2 = 0.0727 < 0.7, so the
    // general constraint binds: x2 = 0.7, u1 = -0.1. Check u0: stationarity of
    // 1/2 u0^2 + 1/2 (0.7 - x1)^2 (u1 = 0.7 - x1) gives u0 = -(x1 - 0.7)... with x1 = 1 + u0:
    // u0 + (0.3 + u0) = 0, u0 = -0.15, x1 = 0.85 >= 0.8 so the state bound is inactive.
    // Solution: u0 = -0.15, x1 = 0.85, u1 = -0.15, x2 = 0.7,
    // objective 0.01125 + 0.01125 + 2.45 = 2.4725.
    let mut qp = OcpQp::<2, 1, 1, 2, 0>::new();
    qp.x0 = [1.0];
    for st in &mut qp.stages {
        st.A = [[1.0]];
        st.B = [[1.0]];
        st.R = [[1.0]];
        st.C = [[1.0], [1.0]];
        st.D = [[1.0], [1.0]];
    }
    qp.stages[1].x_lb = [0.8];
    qp.stages[1].g_lb = [0.7, 0.7];
    qp.terminal.Q = [[10.0]];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::Solved);
    let it = s.iterate();
    assert_close(it.u[0][0], -0.15, 1e-7);
    assert_close(it.x[1][0], 0.85, 1e-7);
    assert_close(it.u[1][0], -0.15, 1e-7);
    assert_close(it.x_n[0], 0.7, 1e-7);
    assert_close(s.info().objective, 2.4725, 1e-7);
    // The two copies share the multiplier 10 * 0.7 - ... : together they carry Q_N x2 = 7 minus
    // what the costate carries; each copy gets a positive share.
    let lam = it.g[1].lam_l;
    assert!(lam[0] > 0.0 && lam[1] > 0.0);
}

#[test]
fn qp_contradicting_constraints_primal_infeasible() {
    // 0 <= u <= 1 and the general constraint u <= -1 have no common point.
    let mut qp = OcpQp::<1, 1, 1, 1, 0>::new();
    qp.stages[0].A = [[1.0]];
    qp.stages[0].B = [[1.0]];
    qp.stages[0].R = [[1.0]];
    qp.stages[0].u_lb = [0.0];
    qp.stages[0].u_ub = [1.0];
    qp.stages[0].D = [[1.0]];
    qp.stages[0].g_ub = [-1.0];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::PrimalInfeasible);
    assert!(s.info().status.is_infeasible());
}

#[test]
fn qp_unreachable_terminal_state_primal_infeasible() {
    // x1 = x0 + u with x0 = 0, |u| <= 1, but x1 >= 2: infeasible through the dynamics.
    let mut qp = scalar_qp();
    qp.x0 = [0.0];
    qp.stages[0].u_lb = [-1.0];
    qp.stages[0].u_ub = [1.0];
    qp.terminal.x_lb = [2.0];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::PrimalInfeasible);
}

#[test]
fn qp_empty_bound_pair_primal_infeasible() {
    let mut qp = scalar_qp();
    qp.stages[0].u_lb = [1.0];
    qp.stages[0].u_ub = [0.0];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::PrimalInfeasible);
}

#[test]
fn qp_unbounded_objective_dual_infeasible() {
    // min -u s.t. u >= 0, x1 = u free and not penalised: unbounded below.
    let mut qp = OcpQp::<1, 1, 1, 0, 0>::new();
    qp.stages[0].B = [[1.0]];
    qp.stages[0].r = [-1.0];
    qp.stages[0].u_lb = [0.0];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::DualInfeasible);
}

#[test]
fn qp_nan_in_data_non_finite() {
    let mut qp = scalar_qp();
    qp.stages[0].A = [[f64::NAN]];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::NonFiniteData);
    let mut qp = scalar_qp();
    qp.stages[0].u_lb = [f64::NAN];
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::NonFiniteData);
    let mut qp = scalar_qp();
    qp.x0 = [f64::INFINITY];
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::NonFiniteData);
}

#[test]
fn qp_iteration_limit_max_iterations() {
    let mut qp = scalar_qp();
    qp.stages[0].u_lb = [-0.25];
    let mut s = QpSolver::new(QpSettings::default().with_max_iter(1)).expect("valid");
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::MaxIterations);
    assert_eq!(s.info().iterations, 1);
}

#[test]
fn qp_negative_input_hessian_not_convex() {
    // R = -1 with u free and no terminal cost: the reduced Hessian is -1.
    let mut qp = scalar_qp();
    qp.stages[0].R = [[-1.0]];
    qp.terminal.Q = [[0.0]];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::NotConvex);
}

#[test]
fn qp_singular_input_hessian_regularised() {
    // R = 0 but u is boxed and pulled by a linear cost: solvable after regularisation.
    // min u s.t. -1 <= u <= 1, x1 = u free with Q_N = 0: u = -1, objective -1.
    let mut qp = OcpQp::<1, 1, 1, 0, 0>::new();
    qp.stages[0].B = [[1.0]];
    qp.stages[0].r = [1.0];
    qp.stages[0].u_lb = [-1.0];
    qp.stages[0].u_ub = [1.0];
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::Solved);
    assert_close(s.iterate().u[0][0], -1.0, 1e-7);
    assert_close(s.info().objective, -1.0, 1e-7);
}

/// A small double-integrator QP with active input bounds.
fn double_integrator() -> OcpQp<10, 2, 1, 1, 0> {
    let mut qp = OcpQp::new();
    qp.x0 = [1.0, 0.5];
    for st in &mut qp.stages {
        st.A = [[1.0, 0.1], [0.0, 1.0]];
        st.B = [[0.005], [0.1]];
        st.Q = [[1.0, 0.0], [0.0, 0.1]];
        st.R = [[0.01]];
        st.u_lb = [-1.0];
        st.u_ub = [1.0];
        st.x_lb = [-10.0, -0.6];
        st.x_ub = [10.0, 0.6];
        st.C = [[1.0, 1.0]];
        st.g_lb = [-2.0];
    }
    qp.terminal.Q = [[10.0, 0.0], [0.0, 10.0]];
    qp
}

#[test]
fn qp_warm_start_from_solution_converges_fast() {
    let qp = double_integrator();
    let mut s = solver();
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::Solved);
    let cold_iters = s.info().iterations;
    let u_cold = s.iterate().u;
    let obj = s.info().objective;
    assert_eq!(s.solve(&qp, WarmStart::PrimalDual), QpStatus::Solved);
    let warm_iters = s.info().iterations;
    assert!(
        warm_iters <= 2,
        "primal-dual warm start took {warm_iters} iterations (cold {cold_iters})"
    );
    assert_close(s.info().objective, obj, 1e-8);
    for (a, b) in s.iterate().u.iter().zip(&u_cold) {
        assert_close(a[0], b[0], 1e-6);
    }
    // A primal warm start also works (its multipliers start from mu0 / s).
    assert_eq!(s.solve(&qp, WarmStart::Primal), QpStatus::Solved);
    assert_close(s.info().objective, obj, 1e-7);
    // A cold start forgets the previous solution entirely.
    assert_eq!(s.solve(&qp, WarmStart::Cold), QpStatus::Solved);
    assert_eq!(s.info().iterations, cold_iters);
}

#[test]
fn qp_warm_start_with_nan_iterate_falls_back_to_cold() {
    let qp = double_integrator();
    let mut s = solver();
    s.iterate_mut().u[3][0] = f64::NAN;
    assert_eq!(s.solve(&qp, WarmStart::PrimalDual), QpStatus::Solved);
}

#[test]
fn qp_settings_validate() {
    assert!(QpSettings::default().validate().is_ok());
    let bad = QpSettings::default().with_step_fraction(1.0);
    let err = bad.validate().expect_err("step fraction 1 is invalid");
    assert_eq!(err.field, "step_fraction");
    assert!(QpSolver::<1, 1, 1, 0, 0>::new(QpSettings::default().with_tol(f64::NAN)).is_err());
    let mut s = solver::<1, 1, 1, 0, 0>();
    assert!(s.set_settings(bad).is_err());
    assert_eq!(s.settings(), &QpSettings::default());
}

#[test]
fn workspace_sizes_are_documented() {
    use core::mem::size_of;
    use runtime::qp::QpIterate;
    // The dock QP: N = 40, nx = 3, nu = 3 (v, w, slack), 9 general constraints per stage.
    // These figures are quoted in the docs of `OcpQp` and `QpSolver`.
    eprintln!(
        "{} {} {}",
        size_of::<OcpQp<40, 3, 3, 9, 0>>(),
        size_of::<QpSolver<40, 3, 3, 9, 0>>(),
        size_of::<QpIterate<40, 3, 3, 9, 0>>()
    );
    assert_eq!(size_of::<OcpQp<40, 3, 3, 9, 0>>(), 44_328);
    assert_eq!(size_of::<QpSolver<40, 3, 3, 9, 0>>(), 144_872);
    assert_eq!(size_of::<QpIterate<40, 3, 3, 9, 0>>(), 27_024);
}
