//! OCP-structured convex QP and its Riccati-based primal-dual interior-point solver.
//!
//! The problem ([`OcpQp`]), with `N` stages, `NX` states, `NU` inputs, `NG` general stage
//! constraints and `NGN` general terminal constraints:
//!
//! ```text
//! min  sum_{k<N} 1/2 [x_k; u_k]' [Q_k S_k'; S_k R_k] [x_k; u_k] + q_k' x_k + r_k' u_k
//!      + 1/2 x_N' Q_N x_N + q_N' x_N
//! s.t. x_{k+1} = A_k x_k + B_k u_k + b_k           k = 0..N-1,   x_0 given,
//!      x_lb_k <= x_k <= x_ub_k                       k = 1..N,
//!      u_lb_k <= u_k <= u_ub_k                       k = 0..N-1,
//!      g_lb_k <= C_k x_k + D_k u_k <= g_ub_k         k = 0..N-1,
//!      g_lb_N <= C_N x_N <= g_ub_N.
//! ```
//!
//! Bounds may be `-inf` / `+inf` (absent) and `lower == upper` is allowed (an equality). The
//! state bounds of stage 0 are ignored because `x_0` is fixed. Hessian blocks must be symmetric
//! (both triangles are read).
//!
//! [`QpSolver`] runs a Mehrotra predictor-corrector interior-point method (infeasible start,
//! one step length for primal and dual). Slacks and multipliers of the inequalities are
//! eliminated stage by stage into `H + C' diag(lam / s) C`, and the remaining equality-constrained
//! Newton system is solved by a Riccati recursion with explicit feedback gains, so one
//! iteration costs `O(N (NX + NU)^3)`: one factorisation and two vector sweeps (Frison & Diehl,
//! HPIPM, 2020). A solve never panics, never allocates and always ends in a [`QpStatus`].
//!
//! Details that matter in use:
//! - The factorisation is `L D L'` of each reduced input Hessian `Rk = R~ + B' P B`; a
//!   non-positive pivot is retried with a proportional regularisation `reg (1 + |Rk_ii|)` that
//!   grows from [`QpSettings::reg_min`] to [`QpSettings::reg_max`], after which the QP is
//!   reported [`QpStatus::NotConvex`].
//! - The inequality algebra is fused into the two Riccati sweeps (gradients in the backward
//!   sweep, slack and multiplier steps, step length and the affine complementarity in the
//!   forward sweep). Blocks with no lower (or no upper) side skip that side's arithmetic.
//! - Near the solution, where the weights `lam / s` exceed `1e8`, the corrector step is
//!   refined (residual of the unreduced Newton system, same factorisation, at most two passes).
//! - A row with `lower == upper` is an equality with a free multiplier (`IneqDuals::y`) and a
//!   regularised Newton row (weight `1e8`), not two inequalities whose slacks would both vanish.
//! - Primal infeasibility is a Farkas certificate in the multipliers, dual infeasibility a
//!   recession direction in a diverging step; a millionfold growth of the residuals over the
//!   best iterate stops with [`QpStatus::NumericalError`].
//! - Stationarity is measured relative to the size of its terms, the other residuals
//!   absolutely; the complementarity default is `1e-10` because on degenerate QPs the primal
//!   error decays like `sqrt(mu)`.
//!
//! Measured (`cargo run --release -p runtime --example qp_timing --features std`): random
//! dock-shaped QPs (`N = 40`, 3 states, 3 inputs, 9 one-sided rows) to `1e-6` in a median of 10
//! iterations, 0.25-0.35 ms cold on the shared 2-core development machine (the spread is its
//! load), 11-16x faster than Clarabel at the same tolerance in the same run.
//!
//! # How an SQP uses it
//! ```
//! use runtime::qp::{OcpQp, QpSettings, QpSolver, QpStatus, WarmStart};
//!
//! // N = 2 stages, 1 state, 1 input, no general constraints.
//! let mut qp = OcpQp::<2, 1, 1, 0, 0>::new();
//! qp.x0 = [1.0];
//! for stage in &mut qp.stages {
//!     stage.A = [[1.0]];
//!     stage.B = [[1.0]];
//!     stage.Q = [[1.0]];
//!     stage.R = [[1.0]];
//!     stage.u_lb = [-0.4];
//!     stage.u_ub = [0.4];
//! }
//! qp.terminal.Q = [[1.0]];
//! let mut solver = QpSolver::new(QpSettings::default()).expect("valid settings");
//! assert_eq!(solver.solve(&qp, WarmStart::Cold), QpStatus::Solved);
//! let u0 = solver.iterate().u[0][0];
//! assert!((u0 + 0.4).abs() < 1e-6); // the bound is active
//! // Next QP (SQP iteration): change the data in place and start from the previous solution.
//! qp.stages[0].r = [0.1];
//! assert_eq!(solver.solve(&qp, WarmStart::PrimalDual), QpStatus::Solved);
//! ```
#![allow(non_snake_case)]
#![allow(clippy::needless_range_loop)]

mod backend;
mod ineq;
mod ipm;
mod riccati;

pub use backend::QpBackend;
pub use ineq::IneqDuals;
pub use ipm::{QpIterate, QpSolver};

use crate::linalg::{Mat, all_finite, all_finite_mat, zeros};

/// Data of one stage `k < N`: cost, dynamics `x_{k+1} = A x_k + B u_k + b` and constraints.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpStage<const NX: usize, const NU: usize, const NG: usize> {
    /// State Hessian block `Q_k` (symmetric, `NX x NX`).
    pub Q: Mat<NX, NX>,
    /// Cross term `S_k` (`NU x NX`): the cost contains `u' S x`.
    pub S: Mat<NU, NX>,
    /// Input Hessian block `R_k` (symmetric, `NU x NU`).
    pub R: Mat<NU, NU>,
    /// State gradient `q_k`.
    pub q: [f64; NX],
    /// Input gradient `r_k`.
    pub r: [f64; NU],
    /// Dynamics matrix `A_k` (`NX x NX`).
    pub A: Mat<NX, NX>,
    /// Input matrix `B_k` (`NX x NU`).
    pub B: Mat<NX, NU>,
    /// Dynamics offset `b_k`.
    pub b: [f64; NX],
    /// Lower state bounds on `x_k` (ignored for `k = 0`; `-inf` where absent).
    pub x_lb: [f64; NX],
    /// Upper state bounds on `x_k` (ignored for `k = 0`; `+inf` where absent).
    pub x_ub: [f64; NX],
    /// Lower input bounds (`-inf` where absent).
    pub u_lb: [f64; NU],
    /// Upper input bounds (`+inf` where absent).
    pub u_ub: [f64; NU],
    /// State part `C_k` of the general constraints (`NG x NX`).
    pub C: Mat<NG, NX>,
    /// Input part `D_k` of the general constraints (`NG x NU`).
    pub D: Mat<NG, NU>,
    /// Lower bounds of `C x + D u` (`-inf` where absent).
    pub g_lb: [f64; NG],
    /// Upper bounds of `C x + D u` (`+inf` where absent).
    pub g_ub: [f64; NG],
}

impl<const NX: usize, const NU: usize, const NG: usize> QpStage<NX, NU, NG> {
    /// A stage with zero cost, zero dynamics matrices and no constraints (all bounds infinite).
    #[must_use]
    pub const fn new() -> Self {
        Self {
            Q: zeros(),
            S: zeros(),
            R: zeros(),
            q: [0.0; NX],
            r: [0.0; NU],
            A: zeros(),
            B: zeros(),
            b: [0.0; NX],
            x_lb: [f64::NEG_INFINITY; NX],
            x_ub: [f64::INFINITY; NX],
            u_lb: [f64::NEG_INFINITY; NU],
            u_ub: [f64::INFINITY; NU],
            C: zeros(),
            D: zeros(),
            g_lb: [f64::NEG_INFINITY; NG],
            g_ub: [f64::INFINITY; NG],
        }
    }
}

impl<const NX: usize, const NU: usize, const NG: usize> Default for QpStage<NX, NU, NG> {
    fn default() -> Self {
        Self::new()
    }
}

/// Data of the terminal stage `N`: cost `1/2 x' Q x + q' x`, bounds and general constraints.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpTerminal<const NX: usize, const NGN: usize> {
    /// Terminal Hessian `Q_N` (symmetric).
    pub Q: Mat<NX, NX>,
    /// Terminal gradient `q_N`.
    pub q: [f64; NX],
    /// Lower bounds on `x_N`.
    pub x_lb: [f64; NX],
    /// Upper bounds on `x_N`.
    pub x_ub: [f64; NX],
    /// Terminal general constraint matrix `C_N` (`NGN x NX`).
    pub C: Mat<NGN, NX>,
    /// Lower bounds of `C_N x_N`.
    pub g_lb: [f64; NGN],
    /// Upper bounds of `C_N x_N`.
    pub g_ub: [f64; NGN],
}

impl<const NX: usize, const NGN: usize> QpTerminal<NX, NGN> {
    /// A terminal stage with zero cost and no constraints.
    #[must_use]
    pub const fn new() -> Self {
        Self {
            Q: zeros(),
            q: [0.0; NX],
            x_lb: [f64::NEG_INFINITY; NX],
            x_ub: [f64::INFINITY; NX],
            C: zeros(),
            g_lb: [f64::NEG_INFINITY; NGN],
            g_ub: [f64::INFINITY; NGN],
        }
    }
}

impl<const NX: usize, const NGN: usize> Default for QpTerminal<NX, NGN> {
    fn default() -> Self {
        Self::new()
    }
}

/// An OCP-structured QP (see the [module documentation](self) for the formula).
///
/// All storage is inline: `size_of::<OcpQp<40, 3, 3, 9, 0>>()` is 44 328 bytes (measured by the
/// test `workspace_sizes_are_documented`). Fill it in place, stage by stage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OcpQp<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
> {
    /// The fixed initial state `x_0`.
    pub x0: [f64; NX],
    /// Stages `0..N`.
    pub stages: [QpStage<NX, NU, NG>; N],
    /// Terminal stage `N`.
    pub terminal: QpTerminal<NX, NGN>,
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize>
    OcpQp<N, NX, NU, NG, NGN>
{
    /// A QP with all data zero and no constraints.
    #[must_use]
    pub const fn new() -> Self {
        Self {
            x0: [0.0; NX],
            stages: [QpStage::new(); N],
            terminal: QpTerminal::new(),
        }
    }

    /// Objective value at a trajectory (`x[0]` is taken as given, `x_n` is `x_N`).
    #[must_use]
    pub fn objective(&self, x: &[[f64; NX]; N], x_n: &[f64; NX], u: &[[f64; NU]; N]) -> f64 {
        let mut obj = 0.0;
        for k in 0..N {
            let st = &self.stages[k];
            obj += stage_cost(st, &x[k], &u[k]);
        }
        let t = &self.terminal;
        let mut qx = [0.0; NX];
        crate::linalg::gemv_add(&t.Q, x_n, &mut qx);
        obj + 0.5 * crate::linalg::dot(x_n, &qx) + crate::linalg::dot(&t.q, x_n)
    }

    /// Checks the data: `Ok` if every matrix, vector and `x0` entry is finite and no bound is NaN.
    ///
    /// # Errors
    /// [`QpStatus::NonFiniteData`] otherwise.
    pub fn check_finite(&self) -> Result<(), QpStatus> {
        let no_nan = |v: &[f64]| v.iter().all(|x| !x.is_nan());
        let mut ok = all_finite(&self.x0);
        for st in &self.stages {
            ok &= all_finite_mat(&st.Q)
                && all_finite_mat(&st.S)
                && all_finite_mat(&st.R)
                && all_finite(&st.q)
                && all_finite(&st.r)
                && all_finite_mat(&st.A)
                && all_finite_mat(&st.B)
                && all_finite(&st.b)
                && all_finite_mat(&st.C)
                && all_finite_mat(&st.D)
                && no_nan(&st.x_lb)
                && no_nan(&st.x_ub)
                && no_nan(&st.u_lb)
                && no_nan(&st.u_ub)
                && no_nan(&st.g_lb)
                && no_nan(&st.g_ub);
        }
        let t = &self.terminal;
        ok &= all_finite_mat(&t.Q)
            && all_finite(&t.q)
            && all_finite_mat(&t.C)
            && no_nan(&t.x_lb)
            && no_nan(&t.x_ub)
            && no_nan(&t.g_lb)
            && no_nan(&t.g_ub);
        if ok {
            Ok(())
        } else {
            Err(QpStatus::NonFiniteData)
        }
    }
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize> Default
    for OcpQp<N, NX, NU, NG, NGN>
{
    fn default() -> Self {
        Self::new()
    }
}

fn stage_cost<const NX: usize, const NU: usize, const NG: usize>(
    st: &QpStage<NX, NU, NG>,
    x: &[f64; NX],
    u: &[f64; NU],
) -> f64 {
    use crate::linalg::{dot, gemv_add};
    let mut qx = [0.0; NX];
    gemv_add(&st.Q, x, &mut qx);
    let mut ru = [0.0; NU];
    gemv_add(&st.R, u, &mut ru);
    let mut sx = [0.0; NU];
    gemv_add(&st.S, x, &mut sx);
    0.5 * dot(x, &qx) + 0.5 * dot(u, &ru) + dot(u, &sx) + dot(&st.q, x) + dot(&st.r, u)
}

/// How a QP ended. A solve never panics; it always returns one of these.
#[repr(u8)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum QpStatus {
    /// No solve has run yet.
    #[default]
    Unsolved = 0,
    /// All residuals are within the tolerances of [`QpSettings`].
    Solved,
    /// The iteration limit was reached first; the last iterate is kept.
    MaxIterations,
    /// The constraints have no common point (a Farkas certificate was found, or a bound has
    /// `lower > upper`).
    PrimalInfeasible,
    /// The objective is unbounded below on the feasible set (a recession direction was found).
    DualInfeasible,
    /// A data entry is NaN or infinite (only bounds may be infinite, and never NaN).
    NonFiniteData,
    /// The reduced Hessian of the Newton system stayed indefinite even after the largest
    /// allowed regularisation: the QP is not convex.
    NotConvex,
    /// The iterate became non-finite, or the residuals grew a millionfold over the best
    /// iterate (the Newton steps lost accuracy, as on a QP that is infeasible by a rounding
    /// error); the last iterate is kept.
    NumericalError,
}

impl QpStatus {
    /// `true` for [`QpStatus::Solved`].
    #[must_use]
    pub const fn is_solved(self) -> bool {
        matches!(self, QpStatus::Solved)
    }

    /// `true` for primal or dual infeasibility.
    #[must_use]
    pub const fn is_infeasible(self) -> bool {
        matches!(self, QpStatus::PrimalInfeasible | QpStatus::DualInfeasible)
    }
}

/// What the solver starts from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum WarmStart {
    /// Forget every previous value: `x_k = 0` (`k >= 1`), `u_k = 0`, `pi = 0`, slacks from the
    /// constraint values pushed away from zero, multipliers `mu0 / s`.
    #[default]
    Cold,
    /// Start from the primal trajectory in [`QpSolver::iterate_mut`] (`x`, `x_n`, `u`); slacks
    /// and multipliers as in a cold start.
    Primal,
    /// Start from the whole iterate: `x`, `x_n`, `u`, `pi` and the inequality multipliers
    /// `lam_l` / `lam_u`. Slacks are recomputed from the primal values; slacks and multipliers are
    /// floored at [`QpSettings::warm_start_floor`].
    PrimalDual,
}

/// Settings of [`QpSolver`]. Build with [`QpSettings::default`] and the `with_*` setters;
/// [`QpSolver::new`] validates them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpSettings {
    /// Iteration limit (Newton steps).
    pub max_iter: u32,
    /// Tolerance on the stationarity residual (infinity norm), relative to
    /// `max(1, ||H z + g||, ||E' pi + D' (lam_l - lam_u)||)` (the size of the terms that cancel).
    pub tol_stat: f64,
    /// Tolerance on the dynamics residual (infinity norm).
    pub tol_eq: f64,
    /// Tolerance on the inequality residual `C x + D u - lb - s` (infinity norm); it bounds the
    /// constraint violation.
    pub tol_ineq: f64,
    /// Tolerance on the complementarity measure `mu = s' lam / m`. Its default is tighter than
    /// the others because on degenerate problems (constraints active with zero multiplier) the
    /// primal error behaves like `sqrt(mu)`.
    pub tol_comp: f64,
    /// Initial barrier parameter of a cold (or primal) start: multipliers start at `mu0 / s`.
    pub mu0: f64,
    /// Lower limit of cold-start slacks.
    pub slack_min: f64,
    /// Smallest fraction of the step to the boundary that is taken (in `(0, 1)`). The fraction is
    /// `max(step_fraction, 1 - mu)` for the mean complementarity `mu`, at most `1 - 1e-5`: close
    /// to a solution the iterates may go nearer to the boundary (as IPOPT's `tau = max(tau_min,
    /// 1 - mu)`), so a well warm-started QP is solved in one step.
    pub step_fraction: f64,
    /// Floor for slacks and multipliers of a [`WarmStart::PrimalDual`] start.
    pub warm_start_floor: f64,
    /// First relative regularisation when a pivot of the Riccati recursion is not positive:
    /// `reg (1 + |Rk_ii|)` is added to the diagonal of each reduced input Hessian `Rk`. It grows
    /// by 100x per retry and shrinks by 100x per iteration.
    pub reg_min: f64,
    /// Largest relative regularisation tried before giving [`QpStatus::NotConvex`].
    pub reg_max: f64,
    /// Tolerance of the infeasibility certificates (relative to the certificate's norm).
    pub tol_infeas: f64,
}

impl QpSettings {
    /// Defaults: 100 iterations, residual tolerances `1e-8`, complementarity `1e-10`, `mu0 = 1`.
    #[must_use]
    pub const fn default() -> Self {
        Self {
            max_iter: 100,
            tol_stat: 1e-8,
            tol_eq: 1e-8,
            tol_ineq: 1e-8,
            tol_comp: 1e-10,
            mu0: 1.0,
            slack_min: 1.0,
            step_fraction: 0.995,
            warm_start_floor: 1e-10,
            reg_min: 1e-10,
            reg_max: 1e-4,
            tol_infeas: 1e-8,
        }
    }

    /// Sets [`QpSettings::max_iter`].
    #[must_use]
    pub const fn with_max_iter(mut self, max_iter: u32) -> Self {
        self.max_iter = max_iter;
        self
    }

    /// Sets all four residual tolerances to `tol`.
    #[must_use]
    pub const fn with_tol(mut self, tol: f64) -> Self {
        self.tol_stat = tol;
        self.tol_eq = tol;
        self.tol_ineq = tol;
        self.tol_comp = tol;
        self
    }

    /// Sets [`QpSettings::tol_stat`].
    #[must_use]
    pub const fn with_tol_stat(mut self, tol: f64) -> Self {
        self.tol_stat = tol;
        self
    }

    /// Sets [`QpSettings::tol_eq`].
    #[must_use]
    pub const fn with_tol_eq(mut self, tol: f64) -> Self {
        self.tol_eq = tol;
        self
    }

    /// Sets [`QpSettings::tol_ineq`].
    #[must_use]
    pub const fn with_tol_ineq(mut self, tol: f64) -> Self {
        self.tol_ineq = tol;
        self
    }

    /// Sets [`QpSettings::tol_comp`].
    #[must_use]
    pub const fn with_tol_comp(mut self, tol: f64) -> Self {
        self.tol_comp = tol;
        self
    }

    /// Sets [`QpSettings::mu0`].
    #[must_use]
    pub const fn with_mu0(mut self, mu0: f64) -> Self {
        self.mu0 = mu0;
        self
    }

    /// Sets [`QpSettings::slack_min`].
    #[must_use]
    pub const fn with_slack_min(mut self, slack_min: f64) -> Self {
        self.slack_min = slack_min;
        self
    }

    /// Sets [`QpSettings::step_fraction`].
    #[must_use]
    pub const fn with_step_fraction(mut self, step_fraction: f64) -> Self {
        self.step_fraction = step_fraction;
        self
    }

    /// Sets [`QpSettings::warm_start_floor`].
    #[must_use]
    pub const fn with_warm_start_floor(mut self, floor: f64) -> Self {
        self.warm_start_floor = floor;
        self
    }

    /// Sets [`QpSettings::reg_min`] and [`QpSettings::reg_max`].
    #[must_use]
    pub const fn with_regularisation(mut self, reg_min: f64, reg_max: f64) -> Self {
        self.reg_min = reg_min;
        self.reg_max = reg_max;
        self
    }

    /// Sets [`QpSettings::tol_infeas`].
    #[must_use]
    pub const fn with_tol_infeas(mut self, tol: f64) -> Self {
        self.tol_infeas = tol;
        self
    }

    /// Checks every field.
    ///
    /// # Errors
    /// The first field that is out of its range.
    pub fn validate(&self) -> Result<(), QpSettingsError> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let checks: [(bool, &'static str, &'static str); 11] = [
            (positive(self.tol_stat), "tol_stat", "finite and > 0"),
            (positive(self.tol_eq), "tol_eq", "finite and > 0"),
            (positive(self.tol_ineq), "tol_ineq", "finite and > 0"),
            (positive(self.tol_comp), "tol_comp", "finite and > 0"),
            (positive(self.mu0), "mu0", "finite and > 0"),
            (positive(self.slack_min), "slack_min", "finite and > 0"),
            (
                self.step_fraction > 0.0 && self.step_fraction < 1.0,
                "step_fraction",
                "in (0, 1)",
            ),
            (
                positive(self.warm_start_floor),
                "warm_start_floor",
                "finite and > 0",
            ),
            (positive(self.reg_min), "reg_min", "finite and > 0"),
            (
                positive(self.reg_max) && self.reg_max >= self.reg_min,
                "reg_max",
                "finite and >= reg_min",
            ),
            (positive(self.tol_infeas), "tol_infeas", "finite and > 0"),
        ];
        for (ok, field, requirement) in checks {
            if !ok {
                return Err(QpSettingsError { field, requirement });
            }
        }
        Ok(())
    }
}

impl Default for QpSettings {
    fn default() -> Self {
        QpSettings::default()
    }
}

/// A [`QpSettings`] field is out of range.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct QpSettingsError {
    /// Name of the field.
    pub field: &'static str,
    /// What the field must satisfy.
    pub requirement: &'static str,
}

impl core::fmt::Display for QpSettingsError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "QP setting `{}` must be {}",
            self.field, self.requirement
        )
    }
}

/// Residuals of an iterate (infinity norms, unscaled).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct QpResiduals {
    /// Stationarity of the Lagrangian with respect to `x_1..x_N`, `u_0..u_{N-1}`.
    pub stat: f64,
    /// Dynamics `A x + B u + b - x_next`.
    pub eq: f64,
    /// Inequalities with their slacks, `C x + D u - lb - s_l` and `ub - C x - D u - s_u`; this
    /// bounds the constraint violation.
    pub ineq: f64,
    /// Complementarity `mu = s' lam / m` (0 without inequalities).
    pub comp: f64,
}

/// What a solve reports besides its status.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct QpInfo {
    /// Final status.
    pub status: QpStatus,
    /// Newton iterations taken.
    pub iterations: u32,
    /// Objective value at the final iterate.
    pub objective: f64,
    /// Residuals at the final iterate: evaluated afresh when the solve ends `Solved` or at the
    /// iteration limit; after another failure they may be the ones carried from the step before
    /// (the interior point scales the linear rows' residuals by `1 - alpha` between evaluations).
    pub residuals: QpResiduals,
    /// Regularisation that was added to the input Hessian in the last factorisation (0 if none).
    pub regularisation: f64,
}
