//! Sequential quadratic programming for [`OcpProblem`]s on the Riccati interior-point QP solver.
//!
//! [`Sqp`] solves
//!
//! ```text
//! min  sum_{k<N} l(x_k, u_k, p) + l_N(x_N, p)
//! s.t. x_{k+1} = F(x_k, u_k, p), x_0 given, bounds on x_k (k >= 1) and u_k,
//!      G_LB <= g(x_k, u_k, p) <= G_UB, G_TERMINAL_LB <= g_N(x_N, p) <= G_TERMINAL_UB
//! ```
//!
//! Each iteration linearises the problem at the iterate with the generated kernels, forms the
//! exact Hessian of the Lagrangian `l + pi_k' F + nu_k' g` per stage (or the Gauss-Newton
//! Hessian of the cost alone, plus an optional Levenberg-Marquardt term), solves the QP in the
//! step `(dx, du)` with [`QpSolver`], and takes a step along it chosen by a backtracking filter
//! line search on objective and constraint violation, or on the l1 merit function
//! ([`Globalization`], [`globalization`]). It stops when the KKT residuals of the NLP ([`kkt`]) are within
//! the tolerances. The QP must be convex: by default ([`Convexification::WhenNeeded`]) it is
//! first solved with the exact Hessian blocks, which suffices whenever the QP is convex on the
//! null space of the dynamics (the Riccati factorisation tells); otherwise every stage block is
//! made positive definite (eigenvalue projection or mirroring of the `(NX + NU)` block, only
//! where the block is not already convex enough, [`regularize`]) and the QP solved again.
//!
//! Multipliers follow the QP's sign convention: the Lagrangian is
//! `f + sum_k pi_k' (F(x_k, u_k) - x_{k+1}) + nu' v` with signed `nu` (positive where the upper
//! side of a row `v` is active, negative where the lower side is).
//!
//! Modes:
//! - [`Sqp::solve`] / [`Sqp::solve_with_clock`]: a full solve from a cold, warm or shifted
//!   start ([`SqpStart`]), with iteration and wall-time limits (the time source is injected
//!   through [`Clock`], so the solver stays `no_std`).
//! - Real-time iterations: [`Sqp::rti_preparation`] (shift, linearise, build the QP:
//!   everything that does not need the new `x_0`) then [`Sqp::rti_feedback`] (embed `x_0`,
//!   solve the QP, take the full step). The interior-point factorisations depend on the QP's
//!   own iterates, so they are not part of the preparation; nor is the convexification under
//!   [`Convexification::WhenNeeded`], which only the failed solve of a non-convex QP needs.
//!
//! The solver never allocates and never panics: every outcome is an [`SqpStatus`]; when a solve
//! does not converge, the iterate with the smallest KKT error seen is restored.
#![cfg_attr(
    not(test),
    deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)
)]
#![allow(clippy::needless_range_loop)]

pub mod globalization;
pub mod kkt;
pub mod regularize;

use core::marker::PhantomData;

use crate::linalg::{all_finite_mat, all_finite_slice};
use crate::qp::{
    OcpQp, QpBackend, QpSettings, QpSettingsError, QpSolver, QpStage, QpStatus, WarmStart,
};
use crate::{OcpProblem, StageLinearization};
use globalization::{Filter, FilterStep, MeritTerms, merit_terms};
use regularize::{Block, BlockGroups, Blocks, EigenFix, MAX_BLOCK, convexify, convexify_blocks};

/// Capacity (number of `f64`) of the scratch buffers that receive the kernel outputs; every
/// `*_ROWS` table of the problem, `NG`, `NGN` and the whole output of
/// [`OcpProblem::stage_linearization`] must fit ([`Sqp::new`] checks); the output of
/// [`OcpProblem::stage_values`] (`F`, `l`, `g`) is a part of that, so it fits too.
pub const KERNEL_CAPACITY: usize = 512;

/// Largest [`SqpSettings::nonmonotone_memory`].
pub const NONMONOTONE_CAPACITY: usize = 32;

/// How the Hessian of each QP is formed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HessianApproximation {
    /// Exact Hessian of the Lagrangian; stage blocks with an eigenvalue below
    /// [`SqpSettings::min_eigenvalue`] get those eigenvalues raised to it.
    ExactProject,
    /// Exact Hessian of the Lagrangian; small or negative eigenvalues are replaced by their
    /// absolute value (at least [`SqpSettings::min_eigenvalue`]).
    ExactMirror,
    /// Hessian of the cost alone (the multipliers are left out), then projected as
    /// [`HessianApproximation::ExactProject`].
    GaussNewton,
}

/// When the stage blocks of the Hessian are convexified (see [`regularize`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Convexification {
    /// Before every QP: each stage block is made positive definite.
    Always,
    /// Only when the QP needs it: every QP of [`Sqp::solve`] is first tried with the
    /// unmodified blocks, which the Riccati interior point accepts whenever the reduced input
    /// Hessians `R + B' P B` of its factorisations stay positive definite, that is whenever the
    /// QP is strictly convex on the null space of the dynamics and of the constraints its
    /// barrier weights as active. If a factorisation meets negative curvature
    /// (a pivot that the smallest regularisation does not make positive: [`QpStatus::NotConvex`])
    /// or the solve fails otherwise (short of a certificate of
    /// primal infeasibility), the blocks are convexified and the QP is solved again. This
    /// keeps the exact Hessian, and with it the fast local convergence of the SQP, wherever
    /// the problem allows. Backends with [`QpBackend::NEEDS_CONVEX_BLOCKS`] always get convex
    /// blocks. In a real-time iteration the second solve, when needed, falls into the feedback
    /// phase; [`Convexification::Always`] convexifies in the preparation instead.
    WhenNeeded,
}

/// How the SQP chooses the step length along each QP step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Globalization {
    /// Backtracking on the l1 exact penalty merit function, non-monotone over
    /// [`SqpSettings::nonmonotone_memory`] iterates ([`globalization`]).
    MeritLineSearch,
    /// Backtracking filter line search (Fletcher & Leyffer; in the form of Waechter &
    /// Biegler's IPOPT, 2006): a trial point is accepted when no earlier iterate of the filter
    /// dominates it in both objective and constraint violation and it improves one of them
    /// sufficiently on the current iterate (the objective by Armijo where the step is a descent
    /// direction and the iterate nearly feasible). It needs no penalty parameter and accepts
    /// steps that raise the violation while they lower the objective, so it follows the
    /// QP steps more closely than the merit function. If no step length down to
    /// [`SqpSettings::min_step`] is acceptable, the iteration falls back to the merit line
    /// search.
    FilterLineSearch,
    /// Full steps (`alpha = 1`), no globalisation.
    FullStep,
}

/// What a solve starts from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SqpStart {
    /// The reference cold start: `x_k = x_0`, `u_k = 0` (slacks 0), all multipliers 0, and
    /// every other piece of solver state reset.
    #[default]
    Cold,
    /// The stored iterate (for example the previous solution) as it is, with `x_0` replaced.
    Warm,
    /// The stored iterate shifted by one stage (MPC warm start): `z_k <- z_{k+1}`, the last
    /// input repeated, `x_N <- F(x_N, u_{N-1})`, multipliers shifted alike.
    Shifted,
}

/// How a solve ended. A solve never panics; it always returns one of these.
#[repr(u8)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum SqpStatus {
    /// Nothing has run yet.
    #[default]
    Unsolved = 0,
    /// All KKT residuals are within the tolerances.
    Converged,
    /// The iteration limit was reached; the best iterate is kept.
    MaxIterations,
    /// The wall-time limit was (or would have been, by the last iteration's duration) reached;
    /// the best iterate is kept.
    TimeLimit,
    /// A QP could not be solved (iteration limit, not convex, numerical error); the best iterate
    /// is kept.
    QpFailure,
    /// A QP subproblem was primal infeasible: the linearised constraints have no common point.
    Infeasible,
    /// A parameter, `x_0` or a kernel value is NaN or infinite; the best iterate is kept.
    NonFinite,
    /// The parameter slice has the wrong length (no iterate was changed).
    InvalidInput,
    /// [`Sqp::rti_feedback`] took one real-time step; the residuals in [`SqpInfo`] are those of
    /// the linearisation point.
    RealTimeStep,
}

impl SqpStatus {
    /// `true` for [`SqpStatus::Converged`].
    #[must_use]
    pub const fn is_converged(self) -> bool {
        matches!(self, SqpStatus::Converged)
    }

    /// The status a solve ends with when its QP ended `qp` (not solved): infeasible, non-finite
    /// data, or a QP failure.
    const fn of_failed_qp(qp: QpStatus) -> Self {
        match qp {
            QpStatus::PrimalInfeasible => SqpStatus::Infeasible,
            QpStatus::NonFiniteData => SqpStatus::NonFinite,
            _ => SqpStatus::QpFailure,
        }
    }
}

/// Infinity norms of the KKT residuals of the NLP (see [`kkt`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct KktResiduals {
    /// Stationarity of the Lagrangian in `x_1..x_N`, `u_0..u_{N-1}`.
    pub stat: f64,
    /// Dynamics defects `F(x_k, u_k) - x_{k+1}`.
    pub eq: f64,
    /// Violation of bounds and constraints.
    pub ineq: f64,
    /// Complementarity (and sign errors of multipliers).
    pub comp: f64,
}

impl KktResiduals {
    /// Largest of the four (NaN if any is NaN).
    #[must_use]
    pub fn max(&self) -> f64 {
        let v = [self.stat, self.eq, self.ineq, self.comp];
        if v.iter().any(|r| r.is_nan()) {
            return f64::NAN;
        }
        v.iter().fold(0.0, |a: f64, &b| a.max(b))
    }
}

/// What a solve reports besides its status.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SqpInfo {
    /// Final status.
    pub status: SqpStatus,
    /// SQP iterations (QPs solved).
    pub iterations: u32,
    /// Interior-point iterations over all QPs.
    pub qp_iterations: u32,
    /// Objective at the returned iterate.
    pub objective: f64,
    /// KKT residuals at the returned iterate.
    pub residuals: KktResiduals,
    /// Largest constraint violation (dynamics, bounds, constraints) at the returned iterate.
    pub max_violation: f64,
    /// Final l1 penalty parameter of the merit function.
    pub penalty: f64,
    /// Step length of the last iteration.
    pub last_step: f64,
    /// Iterations whose line search hit the smallest step without sufficient decrease.
    pub line_search_failures: u32,
    /// QPs solved a second time with convexified blocks after the attempt with the exact
    /// blocks failed ([`Convexification::WhenNeeded`]).
    pub qp_resolves: u32,
    /// Stage blocks changed by the convexification in the last iteration.
    pub regularized_blocks: u32,
    /// Wall time of the solve in seconds as measured by the [`Clock`] (0 without one).
    pub solve_time: f64,
}

/// Which kind of step a QP's solution becomes; it sets how far the QP's tolerances are
/// loosened at an iterate with KKT error `e` (see [`SqpSettings::qp_tol_factor`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum QpUse {
    /// An iteration of a full solve: the residual tolerances capped at
    /// [`SqpSettings::qp_tol_max`], the mean complementarity tolerance kept in the proportion
    /// of [`SqpSettings::qp`]'s. Loosened alike, a warm QP could stop on its mean complementarity
    /// at the zero step while the largest product of the SQP's complementarity residual is not
    /// met, and the solve would stand still (2026-12-22, `compare --closed-loop 80`: 3 of the
    /// 1 600 approach periods and 1 warm step at the iteration limit).
    FullSolve,
    /// A real-time iteration, whose step is taken in full and corrected at the next period's
    /// linearisation: capped at [`SqpSettings::rti_qp_tol_max`], the mean complementarity
    /// tolerance loosened to the same value (an active row's slack is `mu / lam`, an error of
    /// that size).
    RealTime,
    /// A full solve's QP solved again with convexified blocks after the exact ones failed:
    /// the exact Hessian is indefinite there, so the iterate is far from a solution where the
    /// SQP would converge fast, and its step only has to be a good model step. Loosened with
    /// [`SqpSettings::qp_tol_factor`] times [`SqpSettings::convexified_qp_tol_ratio`] and no
    /// cap, the complementarity as in [`QpUse::FullSolve`].
    ConvexifiedRetry,
}

/// Settings of [`Sqp`]. Build with [`SqpSettings::default`] and the `with_*` setters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SqpSettings {
    /// SQP iteration limit.
    pub max_iter: u32,
    /// Wall-time limit in seconds (`inf`: none); needs a [`Clock`].
    pub max_time: f64,
    /// Tolerance on stationarity (absolute, infinity norm).
    pub tol_stat: f64,
    /// Tolerance on the dynamics defects.
    pub tol_eq: f64,
    /// Tolerance on the constraint violation.
    pub tol_ineq: f64,
    /// Tolerance on complementarity.
    pub tol_comp: f64,
    /// Hessian approximation.
    pub hessian: HessianApproximation,
    /// When the stage blocks are convexified.
    pub convexification: Convexification,
    /// Floor of the eigenvalues of every stage block after convexification.
    pub min_eigenvalue: f64,
    /// Levenberg-Marquardt term added to the diagonal of every Hessian block (0: none).
    pub levenberg_marquardt: f64,
    /// How the step length is chosen.
    pub globalization: Globalization,
    /// Armijo constant `eta` in `(0, 1/2)`.
    pub armijo: f64,
    /// Backtracking factor in `(0, 1)`.
    pub backtrack: f64,
    /// Smallest step length tried; if it fails too, it is taken anyway.
    pub min_step: f64,
    /// The penalty is kept at least `penalty_factor * |lambda|_inf + penalty_offset`.
    pub penalty_factor: f64,
    /// See [`SqpSettings::penalty_factor`].
    pub penalty_offset: f64,
    /// Non-monotone line search: a step is compared with the largest merit value of the last
    /// `nonmonotone_memory` accepted iterates (each re-evaluated with the current penalty), so
    /// the merit may rise temporarily. `1` is the classic monotone Armijo search; at most
    /// [`NONMONOTONE_CAPACITY`].
    pub nonmonotone_memory: usize,
    /// Settings of the QP solver. Its tolerances are the tightest used; see
    /// [`SqpSettings::qp_tol_factor`]. Cold QPs start at the barrier parameter `mu0 = 0.1`
    /// rather than the QP solver's default `1`: the first QP of a cold dock solve then takes 5.3
    /// instead of 7.2 interior-point iterations (mean over the 20 reference dock instances).
    pub qp: QpSettings,
    /// Inexact QP solves far from the solution: the QP of an iterate with KKT error `e` is
    /// solved to `max(qp.tol, min(qp_tol_factor * e, qp_tol_max))` (the complementarity
    /// tolerance in proportion; the stationarity tolerance, which the QP measures relative to
    /// the size of its gradient, divided by that size), so the early QPs stop sooner while the
    /// last ones, near the solution, are exact. `0` solves every QP to [`SqpSettings::qp`]'s
    /// tolerances. After a step that the line search refused, the next QP is solved to those
    /// tolerances too: the inexact solution would otherwise be found again from its own warm
    /// start, and the solve would stand still.
    pub qp_tol_factor: f64,
    /// See [`SqpSettings::qp_tol_factor`]. Default `1e-3`.
    pub qp_tol_max: f64,
    /// A full solve's QP that is solved again with convexified blocks, after the exact blocks
    /// failed (see [`Convexification::WhenNeeded`]), is loosened with `qp_tol_factor *
    /// convexified_qp_tol_ratio` and without the cap [`SqpSettings::qp_tol_max`]: the exact
    /// Hessian is indefinite there, so the iterate is far from a solution. Default `10`
    /// (`0.1 e`): 1 255 interior-point iterations over the 20 approach instances, against 1 533
    /// with `1` (`0.01 e`, no cap), at the same local minima; 1 269 against 1 550, and 1 954
    /// with those QPs treated like the others (`0.01 e`, capped), before the cold QPs started at
    /// `mu0 = 0.1` (2026-12-22). `qp_tol_factor *
    /// convexified_qp_tol_ratio` must stay below 1.
    pub convexified_qp_tol_ratio: f64,
    /// The cap that replaces [`SqpSettings::qp_tol_max`] in the QP of a real-time iteration,
    /// whose step is taken in full and corrected at the next period's linearisation; there the
    /// complementarity tolerance is loosened to the same value, not in proportion. Default
    /// `1e-4`; `1e-2` takes 16 % fewer interior-point iterations on the reference closed loops
    /// (`tests/tests/sqp_closed_loop.rs`) with the same final distances.
    pub rti_qp_tol_max: f64,
    /// Whether the first QP of a shifted or warm solve, and the QP of every real-time
    /// iteration, start from the last QP solution (its multipliers, shifted with the
    /// trajectory, and a zero step) instead of a cold start.
    pub reuse_qp_solution: bool,
    /// How the QP of every SQP iteration after the first is started. A warm start begins at
    /// the part `(1 - alpha) d` of the previous QP step not yet taken, with the previous QP
    /// multipliers (slacks recomputed, both floored at [`QpSettings::warm_start_floor`]); if the
    /// warm-started QP fails (other than by infeasibility), it is solved again from a cold start.
    /// Default [`WarmStart::PrimalDual`]: about 40 % fewer interior-point iterations than cold on
    /// the reference instances, with the same SQP iterates.
    pub qp_warm_start: WarmStart,
    /// Iteration limit of a warm-started QP. A warm start that needs more iterations than
    /// this is far from the QP's solution (typically after the active set changed); the QP is
    /// then solved again from a cold start, which takes about 11 iterations on the approach
    /// instances, instead of running on to [`QpSettings::max_iter`].
    pub qp_warm_max_iter: u32,
}

impl SqpSettings {
    /// Defaults: 200 iterations, no time limit, tolerances `1e-6`, exact Hessian with
    /// projection to `1e-8`, filter line search, warm-started QPs (at most 30 iterations, then
    /// cold), QP tolerances `1e-9` (complementarity `1e-11`), cold QPs started at `mu0 = 0.1`.
    #[must_use]
    pub const fn default() -> Self {
        Self {
            max_iter: 200,
            max_time: f64::INFINITY,
            tol_stat: 1e-6,
            tol_eq: 1e-6,
            tol_ineq: 1e-6,
            tol_comp: 1e-6,
            hessian: HessianApproximation::ExactProject,
            convexification: Convexification::WhenNeeded,
            min_eigenvalue: 1e-8,
            levenberg_marquardt: 0.0,
            globalization: Globalization::FilterLineSearch,
            armijo: 1e-4,
            backtrack: 0.5,
            min_step: 1e-4,
            penalty_factor: 1.5,
            penalty_offset: 1.0,
            nonmonotone_memory: 8,
            qp: QpSettings::default()
                .with_tol(1e-9)
                .with_tol_comp(1e-11)
                .with_max_iter(100)
                .with_mu0(0.1),
            qp_tol_factor: 1e-2,
            qp_tol_max: 1e-3,
            convexified_qp_tol_ratio: 10.0,
            rti_qp_tol_max: 1e-4,
            reuse_qp_solution: true,
            qp_warm_start: WarmStart::PrimalDual,
            qp_warm_max_iter: 30,
        }
    }

    /// Sets [`SqpSettings::max_iter`].
    #[must_use]
    pub const fn with_max_iter(mut self, max_iter: u32) -> Self {
        self.max_iter = max_iter;
        self
    }

    /// Sets [`SqpSettings::max_time`] (seconds).
    #[must_use]
    pub const fn with_max_time(mut self, seconds: f64) -> Self {
        self.max_time = seconds;
        self
    }

    /// Sets all four KKT tolerances.
    #[must_use]
    pub const fn with_tol(mut self, tol: f64) -> Self {
        self.tol_stat = tol;
        self.tol_eq = tol;
        self.tol_ineq = tol;
        self.tol_comp = tol;
        self
    }

    /// Sets [`SqpSettings::hessian`].
    #[must_use]
    pub const fn with_hessian(mut self, hessian: HessianApproximation) -> Self {
        self.hessian = hessian;
        self
    }

    /// Sets [`SqpSettings::convexification`].
    #[must_use]
    pub const fn with_convexification(mut self, convexification: Convexification) -> Self {
        self.convexification = convexification;
        self
    }

    /// Sets [`SqpSettings::qp_tol_factor`] and [`SqpSettings::qp_tol_max`].
    #[must_use]
    pub const fn with_inexact_qp(mut self, factor: f64, max: f64) -> Self {
        self.qp_tol_factor = factor;
        self.qp_tol_max = max;
        self
    }

    /// Sets [`SqpSettings::convexified_qp_tol_ratio`].
    #[must_use]
    pub const fn with_convexified_qp_tol_ratio(mut self, ratio: f64) -> Self {
        self.convexified_qp_tol_ratio = ratio;
        self
    }

    /// Sets [`SqpSettings::rti_qp_tol_max`].
    #[must_use]
    pub const fn with_rti_qp_tol_max(mut self, max: f64) -> Self {
        self.rti_qp_tol_max = max;
        self
    }

    /// Sets [`SqpSettings::reuse_qp_solution`].
    #[must_use]
    pub const fn with_reuse_qp_solution(mut self, reuse: bool) -> Self {
        self.reuse_qp_solution = reuse;
        self
    }

    /// Sets [`SqpSettings::min_eigenvalue`].
    #[must_use]
    pub const fn with_min_eigenvalue(mut self, eps: f64) -> Self {
        self.min_eigenvalue = eps;
        self
    }

    /// Sets [`SqpSettings::levenberg_marquardt`].
    #[must_use]
    pub const fn with_levenberg_marquardt(mut self, lm: f64) -> Self {
        self.levenberg_marquardt = lm;
        self
    }

    /// Sets [`SqpSettings::globalization`].
    #[must_use]
    pub const fn with_globalization(mut self, globalization: Globalization) -> Self {
        self.globalization = globalization;
        self
    }

    /// Sets [`SqpSettings::nonmonotone_memory`].
    #[must_use]
    pub const fn with_nonmonotone_memory(mut self, memory: usize) -> Self {
        self.nonmonotone_memory = memory;
        self
    }

    /// Sets [`SqpSettings::qp`].
    #[must_use]
    pub const fn with_qp(mut self, qp: QpSettings) -> Self {
        self.qp = qp;
        self
    }

    /// Sets [`SqpSettings::qp_warm_start`].
    #[must_use]
    pub const fn with_qp_warm_start(mut self, start: WarmStart) -> Self {
        self.qp_warm_start = start;
        self
    }

    /// Sets [`SqpSettings::qp_warm_max_iter`].
    #[must_use]
    pub const fn with_qp_warm_max_iter(mut self, max_iter: u32) -> Self {
        self.qp_warm_max_iter = max_iter;
        self
    }

    /// Checks every field (and the QP settings).
    ///
    /// # Errors
    /// The first field out of range.
    pub fn validate(&self) -> Result<(), SqpError> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let checks: [(bool, &'static str, &'static str); 17] = [
            (
                self.nonmonotone_memory >= 1 && self.nonmonotone_memory <= NONMONOTONE_CAPACITY,
                "nonmonotone_memory",
                "in 1..=NONMONOTONE_CAPACITY",
            ),
            (self.max_iter > 0, "max_iter", "> 0"),
            (self.qp_warm_max_iter > 0, "qp_warm_max_iter", "> 0"),
            (
                self.max_time > 0.0 && !self.max_time.is_nan(),
                "max_time",
                "> 0 (inf for none)",
            ),
            (positive(self.tol_stat), "tol_stat", "finite and > 0"),
            (positive(self.tol_eq), "tol_eq", "finite and > 0"),
            (positive(self.tol_ineq), "tol_ineq", "finite and > 0"),
            (positive(self.tol_comp), "tol_comp", "finite and > 0"),
            (
                positive(self.min_eigenvalue),
                "min_eigenvalue",
                "finite and > 0",
            ),
            (
                self.levenberg_marquardt.is_finite() && self.levenberg_marquardt >= 0.0,
                "levenberg_marquardt",
                "finite and >= 0",
            ),
            (
                self.armijo > 0.0 && self.armijo < 0.5,
                "armijo",
                "in (0, 1/2)",
            ),
            (
                self.backtrack > 0.0 && self.backtrack < 1.0,
                "backtrack",
                "in (0, 1)",
            ),
            (
                self.min_step > 0.0 && self.min_step <= 1.0,
                "min_step",
                "in (0, 1]",
            ),
            (
                positive(self.penalty_factor)
                    && self.penalty_factor >= 1.0
                    && self.penalty_offset.is_finite()
                    && self.penalty_offset >= 0.0,
                "penalty_factor",
                ">= 1, with penalty_offset finite and >= 0",
            ),
            (
                self.qp_tol_factor.is_finite()
                    && self.qp_tol_factor >= 0.0
                    && self.qp_tol_max.is_finite()
                    && self.qp_tol_max >= 0.0,
                "qp_tol_factor",
                "finite and >= 0, with qp_tol_max finite and >= 0",
            ),
            (
                self.rti_qp_tol_max.is_finite() && self.rti_qp_tol_max >= 0.0,
                "rti_qp_tol_max",
                "finite and >= 0",
            ),
            (
                self.convexified_qp_tol_ratio >= 1.0
                    && self.qp_tol_factor * self.convexified_qp_tol_ratio < 1.0,
                "convexified_qp_tol_ratio",
                ">= 1, with qp_tol_factor * convexified_qp_tol_ratio < 1",
            ),
        ];
        for (ok, field, requirement) in checks {
            if !ok {
                return Err(SqpError::Settings { field, requirement });
            }
        }
        self.qp.validate().map_err(SqpError::QpSettings)
    }
}

impl Default for SqpSettings {
    fn default() -> Self {
        SqpSettings::default()
    }
}

/// Why an [`Sqp`] could not be built.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SqpError {
    /// A const generic differs from the problem's constant.
    Dimension {
        /// Which size (`"N"`, `"NX"`, ...).
        what: &'static str,
        /// The problem's value.
        problem: usize,
        /// The const generic.
        solver: usize,
    },
    /// A table or bound slice of the problem has the wrong length.
    Table {
        /// The table.
        what: &'static str,
    },
    /// A sparsity index is out of range.
    SparsityIndex {
        /// The table.
        what: &'static str,
    },
    /// A kernel output does not fit [`KERNEL_CAPACITY`], or `NX + NU` exceeds
    /// [`regularize::MAX_BLOCK`].
    Capacity {
        /// The table.
        what: &'static str,
        /// Needed size.
        needed: usize,
        /// Available size.
        capacity: usize,
    },
    /// A settings field is out of range.
    Settings {
        /// The field.
        field: &'static str,
        /// What it must satisfy.
        requirement: &'static str,
    },
    /// A QP settings field is out of range.
    QpSettings(QpSettingsError),
}

impl core::fmt::Display for SqpError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            SqpError::Dimension {
                what,
                problem,
                solver,
            } => write!(
                f,
                "{what} is {problem} in the problem but {solver} in the solver"
            ),
            SqpError::Table { what } => write!(f, "problem table `{what}` has the wrong length"),
            SqpError::SparsityIndex { what } => {
                write!(f, "problem table `{what}` has an index out of range")
            }
            SqpError::Capacity {
                what,
                needed,
                capacity,
            } => write!(f, "`{what}` needs {needed} entries, capacity is {capacity}"),
            SqpError::Settings { field, requirement } => {
                write!(f, "SQP setting `{field}` must be {requirement}")
            }
            SqpError::QpSettings(e) => e.fmt(f),
        }
    }
}

/// A monotonic time source in seconds, injected so that the solver stays `no_std`.
pub trait Clock {
    /// Seconds since an arbitrary fixed origin.
    fn now(&mut self) -> f64;
}

impl<F: FnMut() -> f64> Clock for F {
    fn now(&mut self) -> f64 {
        self()
    }
}

/// A clock that always reads 0: no time limit can trigger.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoClock;

impl Clock for NoClock {
    fn now(&mut self) -> f64 {
        0.0
    }
}

/// One iteration of a full solve, as [`Sqp::solve_observed`] reports it after the iteration's
/// QP and step: where the QP was built, what solving it took and how far the step went.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SqpIterationRecord {
    /// Iteration number, from 1 ([`SqpInfo::iterations`] for the last one).
    pub iteration: u32,
    /// KKT residuals at the iterate the QP was built at.
    pub residuals: KktResiduals,
    /// Objective at that iterate.
    pub objective: f64,
    /// How the iteration's QP ended (after a retry, if there was one). An iteration whose QP
    /// or step failed ends the solve; its record is the last, with step length 0.
    pub qp_status: QpStatus,
    /// Interior-point iterations of this iteration's QP solves (a failed attempt with the exact
    /// blocks and a cold retry of a warm start included).
    pub qp_iterations: u32,
    /// Whether the QP was solved again with convexified blocks after the exact ones failed.
    pub qp_resolved: bool,
    /// Hessian blocks (stages and terminal) the convexification changed (0 when the exact
    /// blocks were used).
    pub convexified_blocks: u32,
    /// Step length taken (0 when the QP or the step failed).
    pub step: f64,
    /// Whether the line search found no acceptable step length.
    pub line_search_failed: bool,
}

/// Receives one [`SqpIterationRecord`] per iteration of [`Sqp::solve_observed`]; any
/// `FnMut(&SqpIterationRecord)` is one.
pub trait SqpObserver {
    /// Called after each iteration's QP and step; the observer's time counts toward
    /// [`SqpSettings::max_time`].
    fn iteration(&mut self, record: &SqpIterationRecord);
}

impl<F: FnMut(&SqpIterationRecord)> SqpObserver for F {
    fn iteration(&mut self, record: &SqpIterationRecord) {
        self(record);
    }
}

/// An observer that ignores every iteration.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoObserver;

impl SqpObserver for NoObserver {
    fn iteration(&mut self, _: &SqpIterationRecord) {}
}

/// The primal-dual NLP iterate (signs as in the [module documentation](self)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SqpIterate<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
> {
    /// States `x_0..x_{N-1}` (`x[0]` is the fixed initial state).
    pub x: [[f64; NX]; N],
    /// Terminal state `x_N`.
    pub x_n: [f64; NX],
    /// Stage inputs (controls, then slacks).
    pub u: [[f64; NU]; N],
    /// Dynamics multipliers: `pi[k]` belongs to `x_{k+1} = F(x_k, u_k)`.
    pub pi: [[f64; NX]; N],
    /// Signed multipliers of the stage constraints.
    pub nu_g: [[f64; NG]; N],
    /// Signed multipliers of the input bounds.
    pub nu_u: [[f64; NU]; N],
    /// Signed multipliers of the state bounds (`nu_x[0]` unused).
    pub nu_x: [[f64; NX]; N],
    /// Signed multipliers of the terminal state bounds.
    pub nu_xn: [f64; NX],
    /// Signed multipliers of the terminal constraints.
    pub nu_gn: [f64; NGN],
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize>
    SqpIterate<N, NX, NU, NG, NGN>
{
    /// All zeros.
    #[must_use]
    pub const fn new() -> Self {
        Self {
            x: [[0.0; NX]; N],
            x_n: [0.0; NX],
            u: [[0.0; NU]; N],
            pi: [[0.0; NX]; N],
            nu_g: [[0.0; NG]; N],
            nu_u: [[0.0; NU]; N],
            nu_x: [[0.0; NX]; N],
            nu_xn: [0.0; NX],
            nu_gn: [0.0; NGN],
        }
    }

    /// The reference cold start from `x0`: every state `x0`, inputs and multipliers 0.
    pub fn cold(&mut self, x0: &[f64; NX]) {
        *self = Self::new();
        for x in &mut self.x {
            *x = *x0;
        }
        self.x_n = *x0;
    }

    /// `x_k` for `k = 0..=N`.
    #[must_use]
    pub fn state(&self, k: usize) -> Option<&[f64; NX]> {
        if k == N {
            Some(&self.x_n)
        } else {
            self.x.get(k)
        }
    }

    fn shift_multipliers(&mut self) {
        if N == 0 {
            return;
        }
        for k in 0..N - 1 {
            self.pi[k] = self.pi[k + 1];
            self.nu_g[k] = self.nu_g[k + 1];
            self.nu_u[k] = self.nu_u[k + 1];
            self.nu_x[k] = self.nu_x[k + 1];
        }
        self.nu_x[N - 1] = self.nu_xn;
    }
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize> Default
    for SqpIterate<N, NX, NU, NG, NGN>
{
    fn default() -> Self {
        Self::new()
    }
}

fn check_dim(what: &'static str, problem: usize, solver: usize) -> Result<(), SqpError> {
    if problem == solver {
        Ok(())
    } else {
        Err(SqpError::Dimension {
            what,
            problem,
            solver,
        })
    }
}

fn check_len(what: &'static str, len: usize, expected: usize) -> Result<(), SqpError> {
    if len == expected {
        Ok(())
    } else {
        Err(SqpError::Table { what })
    }
}

fn check_sparse(
    what: &'static str,
    rows: &[u16],
    cols: Option<&[u16]>,
    nrows: usize,
    ncols: usize,
    lower: bool,
) -> Result<(), SqpError> {
    if rows.len() > KERNEL_CAPACITY {
        return Err(SqpError::Capacity {
            what,
            needed: rows.len(),
            capacity: KERNEL_CAPACITY,
        });
    }
    if let Some(cols) = cols {
        check_len(what, cols.len(), rows.len())?;
        for (&r, &c) in rows.iter().zip(cols) {
            if usize::from(r) >= nrows || usize::from(c) >= ncols || (lower && c > r) {
                return Err(SqpError::SparsityIndex { what });
            }
        }
    } else if rows.iter().any(|&r| usize::from(r) >= nrows) {
        return Err(SqpError::SparsityIndex { what });
    }
    Ok(())
}

/// Writes the non-zeros of a stage Jacobian with respect to `[x; u]` (rows, columns, values
/// in table order) into its state block `dx` and input block `du`, zeroing the rest. Indices
/// were checked against the block sizes when the solver was built.
fn scatter_stage_jacobian<const R: usize, const NX: usize, const NU: usize>(
    rows: &[u16],
    cols: &[u16],
    values: &[f64],
    dx: &mut [[f64; NX]; R],
    du: &mut [[f64; NU]; R],
) {
    *dx = [[0.0; NX]; R];
    *du = [[0.0; NU]; R];
    for ((&r, &c), &v) in rows.iter().zip(cols).zip(values) {
        let (r, c) = (usize::from(r), usize::from(c));
        if c < NX {
            dx[r][c] = v;
        } else {
            du[r][c - NX] = v;
        }
    }
}

/// The larger of `acc` (not NaN) and the largest `|v|` over a slice (NaN propagates as
/// infinity).
fn max_abs(v: &[f64], acc: f64) -> f64 {
    let (mut max, mut nan) = (acc, false);
    for &b in v {
        let b = b.abs();
        // A NaN never wins `b > max`; the flag reports it (and needs no branch).
        nan |= b.is_nan();
        max = if b > max { b } else { max };
    }
    if nan { f64::INFINITY } else { max }
}

/// Writes the non-zeros of the symmetric Hessian block `[Q S'; S R]` with respect to `[x; u]`
/// (one triangle: rows, columns, values in table order) into `q`, `s` and `r`, mirrored and
/// with the rest zero, and adds `shift` to the diagonal. Indices were checked against the block
/// size when the solver was built; `s` and `r` have `NU` rows.
fn scatter_stage_hessian<const NX: usize, const NU: usize>(
    rows: &[u16],
    cols: &[u16],
    values: &[f64],
    shift: f64,
    q: &mut [[f64; NX]; NX],
    s: &mut [[f64; NX]; NU],
    r: &mut [[f64; NU]; NU],
) {
    *q = [[0.0; NX]; NX];
    *s = [[0.0; NX]; NU];
    *r = [[0.0; NU]; NU];
    // Entry (i, j) of the block; the upper right S' is not stored (its mirror is).
    let mut set = |i: usize, j: usize, v: f64| match (i.checked_sub(NX), j.checked_sub(NX)) {
        (None, None) => q[i][j] = v,
        (Some(i), None) => s[i][j] = v,
        (Some(i), Some(j)) => r[i][j] = v,
        (None, Some(_)) => {}
    };
    for ((&i, &j), &v) in rows.iter().zip(cols).zip(values) {
        let (i, j) = (usize::from(i), usize::from(j));
        set(i, j, v);
        set(j, i, v);
    }
    for (i, row) in q.iter_mut().enumerate() {
        row[i] += shift;
    }
    for (i, row) in r.iter_mut().enumerate() {
        row[i] += shift;
    }
}

/// The stage blocks `[Q S'; S R]` of a QP as [`Blocks`] for the convexification, with the
/// stages it changed.
struct StageBlocks<'a, const N: usize, const NX: usize, const NU: usize, const NG: usize> {
    stages: &'a mut [QpStage<NX, NU, NG>; N],
    changed: [bool; N],
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize> Blocks
    for StageBlocks<'_, N, NX, NU, NG>
{
    fn count(&self) -> usize {
        N
    }

    fn read(&self, k: usize, h: &mut Block) {
        let st = &self.stages[k];
        for i in 0..NX {
            h[i][..NX].copy_from_slice(&st.Q[i]);
        }
        for i in 0..NU {
            h[NX + i][..NX].copy_from_slice(&st.S[i]);
            h[NX + i][NX..NX + NU].copy_from_slice(&st.R[i]);
            for j in 0..NX {
                h[j][NX + i] = st.S[i][j];
            }
        }
    }

    fn write(&mut self, k: usize, h: &Block) {
        let st = &mut self.stages[k];
        for i in 0..NX {
            st.Q[i].copy_from_slice(&h[i][..NX]);
        }
        for i in 0..NU {
            st.S[i].copy_from_slice(&h[NX + i][..NX]);
            st.R[i].copy_from_slice(&h[NX + i][NX..NX + NU]);
        }
        self.changed[k] = true;
    }
}

/// SQP solver for the problem `P` with all storage inline (see the [module documentation](self)).
///
/// The const generics must equal `P::N`, `P::NX`, `P::NU`, `P::NG`, `P::NG_TERMINAL`
/// ([`Sqp::new`] checks). `Q` solves the QP subproblems: the Riccati interior point
/// [`QpSolver`] by default, any [`QpBackend`] otherwise (the Clarabel reference path,
/// `reference::ClarabelQp`, with the feature `std`). The value is large (it holds an
/// [`OcpQp`] and a [`QpSolver`]); build it once, in a long-lived frame or a `static`.
pub struct Sqp<
    P: OcpProblem,
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
    Q = QpSolver<N, NX, NU, NG, NGN>,
> {
    settings: SqpSettings,
    qp: OcpQp<N, NX, NU, NG, NGN>,
    qp_solver: Q,
    iterate: SqpIterate<N, NX, NU, NG, NGN>,
    best: SqpIterate<N, NX, NU, NG, NGN>,
    trial_x: [[f64; NX]; N],
    trial_xn: [f64; NX],
    trial_u: [[f64; NU]; N],
    scratch: [f64; KERNEL_CAPACITY],
    /// Independent variable groups of the stage and terminal Hessian blocks.
    stage_groups: BlockGroups,
    terminal_groups: BlockGroups,
    info: SqpInfo,
    best_info: SqpInfo,
    residuals: KktResiduals,
    objective: f64,
    penalty: f64,
    regularized: u32,
    /// Objective and violation of the last accepted iterates (ring buffer).
    history: [MeritTerms; NONMONOTONE_CAPACITY],
    history_len: usize,
    history_next: usize,
    /// The filter of [`Globalization::FilterLineSearch`], emptied at the start of a solve.
    filter: Filter,
    prepared: bool,
    /// The merit terms of the current iterate when the line search evaluated them (the
    /// accepted trial point), so the next line search need not evaluate them again.
    current_merit: Option<MeritTerms>,
    /// Whether the QP solver's iterate holds the solution of a QP of the current trajectory,
    /// so that the next QP (also the first of a warm or shifted solve) can start from it.
    qp_solution_valid: bool,
    problem: PhantomData<P>,
}

impl<
    P: OcpProblem,
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
    Q: QpBackend<N, NX, NU, NG, NGN>,
> Sqp<P, N, NX, NU, NG, NGN, Q>
{
    /// A solver for `P` with validated settings.
    ///
    /// # Errors
    /// A const generic that differs from `P`'s sizes, a malformed problem table, a kernel output
    /// larger than [`KERNEL_CAPACITY`], `NX + NU > MAX_BLOCK`, or an invalid setting.
    pub fn new(settings: SqpSettings) -> Result<Self, SqpError> {
        check_dim("N", P::N, N)?;
        check_dim("NX", P::NX, NX)?;
        check_dim("NU", P::NU, NU)?;
        check_dim("NG", P::NG, NG)?;
        check_dim("NG_TERMINAL", P::NG_TERMINAL, NGN)?;
        if NX + NU > MAX_BLOCK {
            return Err(SqpError::Capacity {
                what: "NX + NU",
                needed: NX + NU,
                capacity: MAX_BLOCK,
            });
        }
        for (what, len) in [
            ("NG", NG),
            ("NG_TERMINAL", NGN),
            ("NX", NX),
            ("NU", NU),
            ("stage_linearization", StageLinearization::of::<P>().len()),
        ] {
            if len > KERNEL_CAPACITY {
                return Err(SqpError::Capacity {
                    what,
                    needed: len,
                    capacity: KERNEL_CAPACITY,
                });
            }
        }
        check_len("X_LB", P::X_LB.len(), NX)?;
        check_len("X_UB", P::X_UB.len(), NX)?;
        check_len("U_LB", P::U_LB.len(), NU)?;
        check_len("U_UB", P::U_UB.len(), NU)?;
        check_len("G_LB", P::G_LB.len(), NG)?;
        check_len("G_UB", P::G_UB.len(), NG)?;
        check_len("G_TERMINAL_LB", P::G_TERMINAL_LB.len(), NGN)?;
        check_len("G_TERMINAL_UB", P::G_TERMINAL_UB.len(), NGN)?;
        let nz = NX + NU;
        check_sparse(
            "JAC_DYNAMICS",
            P::JAC_DYNAMICS_ROWS,
            Some(P::JAC_DYNAMICS_COLS),
            NX,
            nz,
            false,
        )?;
        check_sparse(
            "JAC_STAGE_CONSTRAINTS",
            P::JAC_STAGE_CONSTRAINTS_ROWS,
            Some(P::JAC_STAGE_CONSTRAINTS_COLS),
            NG,
            nz,
            false,
        )?;
        check_sparse(
            "JAC_TERMINAL_CONSTRAINTS",
            P::JAC_TERMINAL_CONSTRAINTS_ROWS,
            Some(P::JAC_TERMINAL_CONSTRAINTS_COLS),
            NGN,
            NX,
            false,
        )?;
        check_sparse(
            "GRAD_STAGE_COST",
            P::GRAD_STAGE_COST_ROWS,
            None,
            nz,
            1,
            false,
        )?;
        check_sparse(
            "GRAD_TERMINAL_COST",
            P::GRAD_TERMINAL_COST_ROWS,
            None,
            NX,
            1,
            false,
        )?;
        check_sparse(
            "HESS_STAGE",
            P::HESS_STAGE_ROWS,
            Some(P::HESS_STAGE_COLS),
            nz,
            nz,
            true,
        )?;
        check_sparse(
            "HESS_TERMINAL",
            P::HESS_TERMINAL_ROWS,
            Some(P::HESS_TERMINAL_COLS),
            NX,
            NX,
            true,
        )?;
        settings.validate()?;
        let qp_solver = Q::new(settings.qp).map_err(SqpError::QpSettings)?;
        Ok(Self {
            settings,
            qp: OcpQp::new(),
            qp_solver,
            iterate: SqpIterate::new(),
            best: SqpIterate::new(),
            trial_x: [[0.0; NX]; N],
            trial_xn: [0.0; NX],
            trial_u: [[0.0; NU]; N],
            scratch: [0.0; KERNEL_CAPACITY],
            stage_groups: BlockGroups::from_sparsity(
                NX + NU,
                P::HESS_STAGE_ROWS,
                P::HESS_STAGE_COLS,
            ),
            terminal_groups: BlockGroups::from_sparsity(
                NX,
                P::HESS_TERMINAL_ROWS,
                P::HESS_TERMINAL_COLS,
            ),
            info: SqpInfo::default(),
            best_info: SqpInfo::default(),
            residuals: KktResiduals::default(),
            objective: 0.0,
            penalty: 0.0,
            regularized: 0,
            history: [MeritTerms::default(); NONMONOTONE_CAPACITY],
            history_len: 0,
            history_next: 0,
            filter: Filter::new(),
            prepared: false,
            qp_solution_valid: false,
            current_merit: None,
            problem: PhantomData,
        })
    }

    /// The settings in use.
    #[must_use]
    pub fn settings(&self) -> &SqpSettings {
        &self.settings
    }

    /// Replaces the settings (the iterate is kept). A prepared real-time iteration was prepared
    /// for the old settings (its convexification, its QP tolerances) and must be prepared
    /// again: until then [`Sqp::rti_feedback`] returns [`SqpStatus::Unsolved`].
    ///
    /// # Errors
    /// The first invalid field; the old settings stay.
    pub fn set_settings(&mut self, settings: SqpSettings) -> Result<(), SqpError> {
        settings.validate()?;
        self.qp_solver
            .set_settings(settings.qp)
            .map_err(SqpError::QpSettings)?;
        self.settings = settings;
        self.prepared = false;
        Ok(())
    }

    /// The current iterate: the solution after [`SqpStatus::Converged`], otherwise the best
    /// iterate seen.
    #[must_use]
    pub fn iterate(&self) -> &SqpIterate<N, NX, NU, NG, NGN> {
        &self.iterate
    }

    /// The iterate, to be written before a [`SqpStart::Warm`] solve.
    pub fn iterate_mut(&mut self) -> &mut SqpIterate<N, NX, NU, NG, NGN> {
        self.prepared = false;
        &mut self.iterate
    }

    /// What the last solve or real-time step reported.
    #[must_use]
    pub fn info(&self) -> &SqpInfo {
        &self.info
    }

    /// The first input `u_0` of the current iterate (the MPC command).
    #[must_use]
    pub fn first_input(&self) -> [f64; NU] {
        self.iterate.u.first().copied().unwrap_or([0.0; NU])
    }

    /// Resets every piece of solver state and sets the iterate to the reference cold start
    /// from `x0`.
    pub fn reset(&mut self, x0: &[f64; NX]) {
        self.iterate.cold(x0);
        self.best = self.iterate;
        self.penalty = 0.0;
        self.prepared = false;
        self.info = SqpInfo::default();
        self.qp_solver
            .iterate_mut()
            .clone_from(&crate::qp::QpIterate::new());
        self.qp_solution_valid = false;
    }

    /// Solves from `start` for the initial state `x0` and parameters `p`, without a time source
    /// (so [`SqpSettings::max_time`] cannot trigger). See [`Sqp::solve_with_clock`].
    pub fn solve(&mut self, x0: &[f64; NX], p: &[f64], start: SqpStart) -> SqpStatus {
        self.solve_with_clock(x0, p, start, &mut NoClock)
    }

    /// Solves from `start` for the initial state `x0` and parameters `p` (length `P::NP`),
    /// measuring time with `clock`. Never panics and never allocates; the status is also in
    /// [`Sqp::info`], the solution (or best iterate) in [`Sqp::iterate`].
    pub fn solve_with_clock<C: Clock>(
        &mut self,
        x0: &[f64; NX],
        p: &[f64],
        start: SqpStart,
        clock: &mut C,
    ) -> SqpStatus {
        self.solve_observed(x0, p, start, clock, &mut NoObserver)
    }

    /// [`Sqp::solve_with_clock`], reporting every iteration to `observer` after its QP and step
    /// (an iteration log; the same iterates as without it, unless the observer's own time
    /// makes a finite [`SqpSettings::max_time`] run out sooner).
    pub fn solve_observed<C: Clock, O: SqpObserver>(
        &mut self,
        x0: &[f64; NX],
        p: &[f64],
        start: SqpStart,
        clock: &mut C,
        observer: &mut O,
    ) -> SqpStatus {
        let t0 = clock.now();
        self.prepared = false;
        self.current_merit = None;
        self.info = SqpInfo::default();
        if p.len() != P::NP {
            self.info.status = SqpStatus::InvalidInput;
            return SqpStatus::InvalidInput;
        }
        if !all_finite_slice(x0) || !all_finite_slice(p) {
            self.info.status = SqpStatus::NonFinite;
            return SqpStatus::NonFinite;
        }
        match start {
            SqpStart::Cold => self.reset(x0),
            SqpStart::Warm => {}
            SqpStart::Shifted => {
                self.shift(p);
                self.shift_qp_solution();
            }
        }
        if let Some(x) = self.iterate.x.first_mut() {
            *x = *x0;
        }
        if !self.iterate_is_finite() {
            self.reset(x0);
        }
        let mut first_qp_warm = self.start_qp_from_last_solution();
        let mut exact_qp_next = false;
        self.best = self.iterate;
        self.best_info = SqpInfo {
            objective: f64::NAN,
            residuals: KktResiduals {
                stat: f64::INFINITY,
                eq: f64::INFINITY,
                ineq: f64::INFINITY,
                comp: f64::INFINITY,
            },
            max_violation: f64::INFINITY,
            ..SqpInfo::default()
        };
        self.history_len = 0;
        self.history_next = 0;
        self.filter.clear();
        let mut best_error = f64::INFINITY;
        let mut have_best = false;
        let mut last_duration: f64 = 0.0;
        let status: SqpStatus;
        let mut iter: u32 = 0;
        loop {
            let t_iter = clock.now();
            if let Err(s) = self.linearize(p) {
                status = s;
                break;
            }
            let err = self.residuals.max();
            if err.is_finite() && err < best_error {
                best_error = err;
                have_best = true;
                self.best = self.iterate;
                self.best_info.objective = self.objective;
                self.best_info.residuals = self.residuals;
                self.best_info.max_violation = self.residuals.eq.max(self.residuals.ineq);
            }
            if self.converged() {
                status = SqpStatus::Converged;
                break;
            }
            if iter >= self.settings.max_iter {
                status = SqpStatus::MaxIterations;
                break;
            }
            if self.settings.max_time.is_finite() {
                let elapsed = clock.now() - t0;
                if elapsed + last_duration >= self.settings.max_time {
                    status = SqpStatus::TimeLimit;
                    break;
                }
            }
            self.qp.x0 = [0.0; NX];
            let qp_start = if iter > 0 {
                if self.settings.qp_warm_start != WarmStart::Cold {
                    self.prepare_qp_warm_start();
                }
                self.settings.qp_warm_start
            } else if core::mem::take(&mut first_qp_warm) {
                self.settings.qp_warm_start
            } else {
                WarmStart::Cold
            };
            let (residuals_at, objective_at) = (self.residuals, self.objective);
            let (qp_iterations_before, resolves_before) =
                (self.info.qp_iterations, self.info.qp_resolves);
            let exact_first = self.exact_blocks_first();
            // After a refused step the QP is solved to the tightest tolerances: an inexact
            // solution that the line search refused would otherwise be found again from its
            // own warm start, and the solve would stand still.
            let qp_err = if core::mem::take(&mut exact_qp_next) {
                0.0
            } else {
                err
            };
            self.set_qp_settings(qp_err, exact_first);
            let qp_status = if exact_first {
                self.solve_qp_exact_first(qp_err, QpUse::FullSolve, qp_start)
            } else {
                self.convexify_qp();
                self.solve_qp(qp_start)
            };
            self.qp_solution_valid = qp_status.is_solved();
            iter += 1;
            self.info.iterations = iter;
            // The step, unless the QP failed; a failed QP or step ends the solve.
            let refused_before = self.info.line_search_failures;
            let stop = if qp_status.is_solved() {
                self.step(p).err()
            } else {
                Some(SqpStatus::of_failed_qp(qp_status))
            };
            exact_qp_next = self.info.line_search_failures > refused_before;
            // The observer's own time is not the iteration's: it stays out of the duration
            // that predicts whether the next iteration fits in `max_time`.
            last_duration = clock.now() - t_iter;
            observer.iteration(&SqpIterationRecord {
                iteration: iter,
                residuals: residuals_at,
                objective: objective_at,
                qp_status,
                qp_iterations: self.info.qp_iterations - qp_iterations_before,
                qp_resolved: self.info.qp_resolves > resolves_before,
                convexified_blocks: self.regularized,
                step: if stop.is_some() {
                    0.0
                } else {
                    self.info.last_step
                },
                line_search_failed: exact_qp_next,
            });
            if let Some(s) = stop {
                status = s;
                break;
            }
        }
        if status == SqpStatus::Converged {
            self.info.objective = self.objective;
            self.info.residuals = self.residuals;
            self.info.max_violation = self.residuals.eq.max(self.residuals.ineq);
        } else if have_best {
            self.iterate = self.best;
            self.info.objective = self.best_info.objective;
            self.info.residuals = self.best_info.residuals;
            self.info.max_violation = self.best_info.max_violation;
        } else {
            self.info.objective = f64::NAN;
            self.info.residuals = self.best_info.residuals;
            self.info.max_violation = f64::INFINITY;
        }
        self.info.status = status;
        self.info.penalty = self.penalty;
        self.info.regularized_blocks = self.regularized;
        self.info.solve_time = clock.now() - t0;
        status
    }

    /// Real-time iteration, preparation phase: optionally shifts the iterate (MPC), linearises
    /// the problem at it and builds the QP (with [`Convexification::Always`], or a backend that
    /// needs convex blocks, also convexifies its Hessian blocks); everything except the new
    /// initial state. Returns [`SqpStatus::Unsolved`] when the QP is ready, otherwise the reason
    /// it is not ([`SqpStatus::InvalidInput`], [`SqpStatus::NonFinite`]). Before the first call,
    /// [`Sqp::reset`] sets the cold start.
    pub fn rti_preparation(&mut self, p: &[f64], shift: bool) -> SqpStatus {
        self.prepared = false;
        if p.len() != P::NP {
            return SqpStatus::InvalidInput;
        }
        if !all_finite_slice(p) {
            return SqpStatus::NonFinite;
        }
        if shift {
            self.shift(p);
            self.shift_qp_solution();
        }
        if !self.iterate_is_finite() {
            let x0 = self.iterate.x.first().copied().unwrap_or([0.0; NX]);
            self.reset(&x0);
        }
        match self.linearize(p) {
            Ok(()) => {
                let exact_first = self.exact_blocks_first();
                if !exact_first {
                    self.convexify_qp();
                }
                // Solved as inexactly as a full solve's QP at this KKT error (see
                // `SqpSettings::qp_tol_factor`), not to the tolerances a previous solve left.
                self.set_qp_settings_for(self.residuals.max(), exact_first, QpUse::RealTime);
                self.prepared = true;
                SqpStatus::Unsolved
            }
            Err(s) => s,
        }
    }

    /// Real-time iteration, feedback phase: embeds the measured `x0` into the prepared QP, solves
    /// it and takes the full step. Under [`Convexification::WhenNeeded`] the QP is solved with
    /// the exact Hessian blocks first and, if that fails short of an infeasibility certificate,
    /// convexified and solved again, as in [`Sqp::solve`]. Returns [`SqpStatus::RealTimeStep`] on success; without a
    /// preceding successful [`Sqp::rti_preparation`] it returns [`SqpStatus::Unsolved`] and does
    /// nothing.
    pub fn rti_feedback(&mut self, x0: &[f64; NX]) -> SqpStatus {
        let status = self.rti_feedback_inner(x0);
        self.info.status = status;
        status
    }

    fn rti_feedback_inner(&mut self, x0: &[f64; NX]) -> SqpStatus {
        self.info = SqpInfo {
            objective: self.objective,
            residuals: self.residuals,
            max_violation: self.residuals.eq.max(self.residuals.ineq),
            penalty: self.penalty,
            regularized_blocks: self.regularized,
            ..SqpInfo::default()
        };
        if !self.prepared {
            return SqpStatus::Unsolved;
        }
        if !all_finite_slice(x0) {
            return SqpStatus::NonFinite;
        }
        self.prepared = false;
        let x_lin = self.iterate.x.first().copied().unwrap_or([0.0; NX]);
        for i in 0..NX {
            self.qp.x0[i] = x0[i] - x_lin[i];
        }
        let start = if self.start_qp_from_last_solution() {
            self.settings.qp_warm_start
        } else {
            WarmStart::Cold
        };
        // The preparation convexified the blocks unless they are to be tried exact first.
        let qp_status = if self.exact_blocks_first() {
            self.solve_qp_exact_first(self.residuals.max(), QpUse::RealTime, start)
        } else {
            self.solve_qp(start)
        };
        self.info.regularized_blocks = self.regularized;
        self.qp_solution_valid = qp_status.is_solved();
        self.info.iterations = 1;
        if !matches!(qp_status, QpStatus::Solved | QpStatus::MaxIterations) {
            return SqpStatus::of_failed_qp(qp_status);
        }
        let d = self.qp_solver.iterate();
        let it = &mut self.iterate;
        let mut finite = true;
        for k in 0..N {
            for i in 0..NX {
                it.x[k][i] += d.x[k][i];
            }
            for j in 0..NU {
                it.u[k][j] += d.u[k][j];
            }
            finite &= all_finite_slice(&it.x[k]) && all_finite_slice(&it.u[k]);
        }
        for i in 0..NX {
            it.x_n[i] += d.x_n[i];
        }
        finite &= all_finite_slice(&it.x_n);
        if let Some(x) = it.x.first_mut() {
            *x = *x0;
        }
        Self::take_duals(it, d, 1.0);
        self.info.last_step = 1.0;
        if finite {
            SqpStatus::RealTimeStep
        } else {
            let x0 = *x0;
            self.reset(&x0);
            SqpStatus::NonFinite
        }
    }

    fn iterate_is_finite(&self) -> bool {
        let it = &self.iterate;
        it.x.iter().all(|v| all_finite_slice(v))
            && it.u.iter().all(|v| all_finite_slice(v))
            && all_finite_slice(&it.x_n)
            && it.pi.iter().all(|v| all_finite_slice(v))
            && it.nu_g.iter().all(|v| all_finite_slice(v))
            && it.nu_u.iter().all(|v| all_finite_slice(v))
            && it.nu_x.iter().all(|v| all_finite_slice(v))
            && all_finite_slice(&it.nu_xn)
            && all_finite_slice(&it.nu_gn)
    }

    fn converged(&self) -> bool {
        let r = &self.residuals;
        let s = &self.settings;
        r.stat <= s.tol_stat && r.eq <= s.tol_eq && r.ineq <= s.tol_ineq && r.comp <= s.tol_comp
    }

    /// Shifts the iterate by one stage (see [`SqpStart::Shifted`]).
    fn shift(&mut self, p: &[f64]) {
        let it = &mut self.iterate;
        if N == 0 {
            return;
        }
        for k in 0..N - 1 {
            it.x[k] = it.x[k + 1];
            it.u[k] = it.u[k + 1];
        }
        it.x[N - 1] = it.x_n;
        let mut next = [0.0; NX];
        if P::dynamics(&it.x_n, &it.u[N - 1], p, &mut next).is_ok() && all_finite_slice(&next) {
            it.x_n = next;
        }
        it.shift_multipliers();
    }

    /// Solves the QP from `start`, adding its iterations to the info; a warm start that went
    /// wrong (short of an infeasibility certificate) is retried from the cold start.
    fn solve_qp(&mut self, start: WarmStart) -> QpStatus {
        let mut status = self.solve_qp_once(start);
        if start != WarmStart::Cold && !status.is_solved() && !status.is_infeasible() {
            status = self.solve_qp_once(WarmStart::Cold);
        }
        status
    }

    /// Solves the QP with the exact Hessian blocks from `start` (the QP settings already set
    /// for the KKT error `err` and the use `used`); if that fails short of a certificate of
    /// primal infeasibility (negative curvature on the null space of the dynamics, or a solve
    /// that went wrong on the way), convexifies the blocks and solves again.
    fn solve_qp_exact_first(&mut self, err: f64, used: QpUse, start: WarmStart) -> QpStatus {
        let status = self.solve_qp_once(start);
        if status.is_solved() || status == QpStatus::PrimalInfeasible {
            return status;
        }
        self.info.qp_resolves += 1;
        self.convexify_qp();
        let retry = match used {
            QpUse::FullSolve | QpUse::ConvexifiedRetry => QpUse::ConvexifiedRetry,
            QpUse::RealTime => QpUse::RealTime,
        };
        self.set_qp_settings_for(err, false, retry);
        self.solve_qp(start)
    }

    /// One QP solve from `start`, a warm one limited to [`SqpSettings::qp_warm_max_iter`]
    /// iterations.
    fn solve_qp_once(&mut self, start: WarmStart) -> QpStatus {
        let settings = *self.qp_solver.settings();
        let capped = start != WarmStart::Cold && self.settings.qp_warm_max_iter < settings.max_iter;
        if capped {
            // Valid settings with a smaller positive limit stay valid.
            let _ = self.qp_solver.set_settings(QpSettings {
                max_iter: self.settings.qp_warm_max_iter,
                ..settings
            });
        }
        let status = self.qp_solver.solve(&self.qp, start);
        self.info.qp_iterations += self.qp_solver.info().iterations;
        if capped {
            let _ = self.qp_solver.set_settings(settings);
        }
        status
    }

    /// Moves the multipliers of the last QP solution one stage earlier, as [`Sqp::shift`] does
    /// with the iterate (the last stage takes the terminal ones).
    fn shift_qp_solution(&mut self) {
        if !self.qp_solution_valid || N == 0 {
            return;
        }
        let d = self.qp_solver.iterate_mut();
        for k in 0..N - 1 {
            d.pi[k] = d.pi[k + 1];
            d.u_bounds[k] = d.u_bounds[k + 1];
            d.x_bounds[k] = d.x_bounds[k + 1];
            d.g[k] = d.g[k + 1];
        }
        d.x_bounds[N - 1] = d.x_n_bounds;
    }

    /// Whether the first QP at a new iterate starts from the last QP solution: its multipliers
    /// (shifted with the iterate when it was) and a zero step. `false` after a reset or a failed
    /// QP, without [`SqpSettings::reuse_qp_solution`], or when [`SqpSettings::qp_warm_start`]
    /// is cold.
    fn start_qp_from_last_solution(&mut self) -> bool {
        if !self.qp_solution_valid
            || !self.settings.reuse_qp_solution
            || self.settings.qp_warm_start == WarmStart::Cold
        {
            return false;
        }
        let d = self.qp_solver.iterate_mut();
        d.x = [[0.0; NX]; N];
        d.u = [[0.0; NU]; N];
        d.x_n = [0.0; NX];
        true
    }

    /// Turns the previous QP solution into the start of the next QP: the primal step is the
    /// part `(1 - alpha) d` not yet taken, the multipliers are kept.
    fn prepare_qp_warm_start(&mut self) {
        let keep = 1.0 - self.info.last_step;
        let d = self.qp_solver.iterate_mut();
        for k in 0..N {
            for i in 0..NX {
                d.x[k][i] *= keep;
            }
            for j in 0..NU {
                d.u[k][j] *= keep;
            }
        }
        for i in 0..NX {
            d.x_n[i] *= keep;
        }
    }

    /// Copies the QP multipliers into the NLP iterate: `nu <- nu + alpha (nu_QP - nu)`.
    fn take_duals(
        it: &mut SqpIterate<N, NX, NU, NG, NGN>,
        d: &crate::qp::QpIterate<N, NX, NU, NG, NGN>,
        alpha: f64,
    ) {
        fn mix<const M: usize>(a: &mut [f64; M], b: &[f64; M], alpha: f64) {
            for i in 0..M {
                a[i] += alpha * (b[i] - a[i]);
            }
        }
        for k in 0..N {
            mix(&mut it.pi[k], &d.pi[k], alpha);
            mix(&mut it.nu_g[k], &d.g[k].signed(), alpha);
            mix(&mut it.nu_u[k], &d.u_bounds[k].signed(), alpha);
            if k > 0 {
                mix(&mut it.nu_x[k], &d.x_bounds[k].signed(), alpha);
            }
        }
        mix(&mut it.nu_xn, &d.x_n_bounds.signed(), alpha);
        mix(&mut it.nu_gn, &d.g_n.signed(), alpha);
    }

    /// Line search along the QP step and the update of the iterate.
    fn step(&mut self, p: &[f64]) -> Result<(), SqpStatus> {
        let d = self.qp_solver.iterate();
        // Penalty: at least a margin above the largest QP multiplier.
        let mut lam_max: f64 = 0.0;
        for k in 0..N {
            lam_max = max_abs(&d.pi[k], lam_max);
            lam_max = max_abs(&d.g[k].signed(), lam_max);
            lam_max = max_abs(&d.u_bounds[k].signed(), lam_max);
            if k > 0 {
                lam_max = max_abs(&d.x_bounds[k].signed(), lam_max);
            }
        }
        lam_max = max_abs(&d.x_n_bounds.signed(), lam_max);
        lam_max = max_abs(&d.g_n.signed(), lam_max);
        if !lam_max.is_finite() {
            return Err(SqpStatus::QpFailure);
        }
        let needed = self.settings.penalty_factor * lam_max + self.settings.penalty_offset;
        if needed > self.penalty {
            self.penalty = needed;
        }
        let rho = self.penalty;

        // Directional derivative of the merit function.
        let mut grad_d = 0.0;
        for k in 1..N {
            grad_d += crate::linalg::dot(&self.qp.stages[k].q, &d.x[k]);
        }
        for k in 0..N {
            grad_d += crate::linalg::dot(&self.qp.stages[k].r, &d.u[k]);
        }
        grad_d += crate::linalg::dot(&self.qp.terminal.q, &d.x_n);

        let current: MeritTerms = match self.current_merit.take() {
            Some(m) => m,
            None => merit_terms::<P, N, NX, NU, NG, NGN>(
                &self.iterate.x,
                &self.iterate.x_n,
                &self.iterate.u,
                p,
                &mut self.scratch,
            )?,
        };
        let phi0 = current.merit(rho);
        // Non-monotone reference: the largest merit of the remembered iterates.
        let mut phi_ref = phi0;
        let memory = self.settings.nonmonotone_memory.min(NONMONOTONE_CAPACITY);
        for h in self
            .history
            .iter()
            .take(self.history_len.min(memory.saturating_sub(1)))
        {
            phi_ref = phi_ref.max(h.merit(rho));
        }
        if let Some(slot) = self.history.get_mut(self.history_next) {
            *slot = current;
        }
        self.history_next = (self.history_next + 1) % memory.max(1);
        self.history_len = (self.history_len + 1).min(memory);
        let slope = (grad_d - rho * current.violation).min(0.0);

        let (alpha, taken_merit) = match self.settings.globalization {
            Globalization::FullStep => (1.0, None),
            Globalization::MeritLineSearch => self.merit_search(p, phi0, phi_ref, slope, rho),
            Globalization::FilterLineSearch => match self.filter_search(p, &current, grad_d) {
                Some(found) => found,
                None => self.merit_search(p, phi0, phi_ref, slope, rho),
            },
        };
        // The new iterate below is computed exactly as the last trial point was.
        self.current_merit = taken_merit;
        let d = self.qp_solver.iterate();
        let it = &mut self.iterate;
        for k in 1..N {
            for i in 0..NX {
                it.x[k][i] += alpha * d.x[k][i];
            }
        }
        for k in 0..N {
            for j in 0..NU {
                it.u[k][j] += alpha * d.u[k][j];
            }
        }
        for i in 0..NX {
            it.x_n[i] += alpha * d.x_n[i];
        }
        Self::take_duals(it, d, alpha);
        self.info.last_step = alpha;
        Ok(())
    }

    /// The merit terms of the trial point `z + alpha d` (`d` the QP step), written into the
    /// trial arrays.
    fn trial_merit(&mut self, alpha: f64, p: &[f64]) -> Result<MeritTerms, SqpStatus> {
        let d = self.qp_solver.iterate();
        for k in 0..N {
            for i in 0..NX {
                self.trial_x[k][i] = self.iterate.x[k][i] + alpha * d.x[k][i];
            }
            for j in 0..NU {
                self.trial_u[k][j] = self.iterate.u[k][j] + alpha * d.u[k][j];
            }
        }
        if let (Some(t), Some(x)) = (self.trial_x.first_mut(), self.iterate.x.first()) {
            *t = *x;
        }
        for i in 0..NX {
            self.trial_xn[i] = self.iterate.x_n[i] + alpha * d.x_n[i];
        }
        merit_terms::<P, N, NX, NU, NG, NGN>(
            &self.trial_x,
            &self.trial_xn,
            &self.trial_u,
            p,
            &mut self.scratch,
        )
    }

    /// Backtracking on the merit function from `alpha = 1` against the non-monotone reference
    /// `phi_ref` with the slope `slope`. Returns the step length and the merit terms there
    /// (if they could be evaluated); when no step length down to `min_step` is acceptable,
    /// the smallest is taken and counted as a line-search failure.
    fn merit_search(
        &mut self,
        p: &[f64],
        phi0: f64,
        phi_ref: f64,
        slope: f64,
        rho: f64,
    ) -> (f64, Option<MeritTerms>) {
        let mut alpha = 1.0;
        loop {
            let trial = self.trial_merit(alpha, p).ok();
            if let Some(t) = trial {
                let allowed = phi_ref + self.settings.armijo * alpha * slope;
                // Rounding: accept a merit change within a relative 1e-12 of phi0.
                if t.merit(rho) <= allowed + 1e-12 * phi0.abs().max(1.0) {
                    return (alpha, trial);
                }
            }
            let next = alpha * self.settings.backtrack;
            if next < self.settings.min_step {
                self.info.line_search_failures += 1;
                return (alpha, trial);
            }
            alpha = next;
        }
    }

    /// Backtracking filter line search from `alpha = 1` ([`globalization::Filter`]); `None`
    /// when no step length down to `min_step` is acceptable (the current iterate then enters
    /// the filter).
    fn filter_search(
        &mut self,
        p: &[f64],
        current: &MeritTerms,
        grad_d: f64,
    ) -> Option<(f64, Option<MeritTerms>)> {
        let mut alpha = 1.0;
        loop {
            if let Ok(t) = self.trial_merit(alpha, p) {
                let verdict = self
                    .filter
                    .judge(current, &t, alpha, grad_d, self.settings.armijo);
                if let Some(kind) = verdict {
                    if kind == FilterStep::Either {
                        self.filter.add(current);
                    }
                    return Some((alpha, Some(t)));
                }
            }
            let next = alpha * self.settings.backtrack;
            if next < self.settings.min_step {
                self.filter.add(current);
                return None;
            }
            alpha = next;
        }
    }

    /// Convexifies the Hessian blocks of the QP in place (every stage block `[Q S'; S R]` and
    /// the terminal `Q_N`, see [`regularize`]) and records how many were changed.
    fn convexify_qp(&mut self) {
        let eps = self.settings.min_eigenvalue;
        let fix = match self.settings.hessian {
            HessianApproximation::ExactMirror => EigenFix::Mirror,
            HessianApproximation::ExactProject | HessianApproximation::GaussNewton => {
                EigenFix::Project
            }
        };
        let mut stages = StageBlocks {
            stages: &mut self.qp.stages,
            changed: [false; N],
        };
        convexify_blocks(&mut stages, &self.stage_groups, eps, fix);
        let mut changed = stages.changed.iter().filter(|&&c| c).count() as u32;
        let t = &mut self.qp.terminal;
        let mut h: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
        for i in 0..NX {
            h[i][..NX].copy_from_slice(&t.Q[i]);
        }
        if convexify(&mut h, &self.terminal_groups, eps, fix) {
            changed += 1;
            for i in 0..NX {
                t.Q[i].copy_from_slice(&h[i][..NX]);
            }
        }
        self.regularized = changed;
    }

    /// The settings for a full solve's QP at an iterate with KKT error `err` (see
    /// [`Sqp::set_qp_settings_for`]).
    fn set_qp_settings(&mut self, err: f64, exact_blocks: bool) {
        self.set_qp_settings_for(err, exact_blocks, QpUse::FullSolve);
    }

    /// The QP settings for an iterate with KKT error `err`: those of [`SqpSettings::qp`], with
    /// the tolerances loosened to `min(factor * err, cap)`, the factor and the cap those of
    /// `used` (see [`QpUse`], which also says how far the complementarity tolerance follows).
    /// A QP with the exact blocks (`exact_blocks`) gets no regularisation beyond the first
    /// retry: a pivot that needs more means negative curvature, which the convexification
    /// handles better than a regularised Newton step.
    fn set_qp_settings_for(&mut self, err: f64, exact_blocks: bool, used: QpUse) {
        let base = self.settings.qp;
        let (factor, cap) = match used {
            QpUse::FullSolve => (self.settings.qp_tol_factor, self.settings.qp_tol_max),
            QpUse::ConvexifiedRetry => (
                self.settings.qp_tol_factor * self.settings.convexified_qp_tol_ratio,
                f64::INFINITY,
            ),
            QpUse::RealTime => (self.settings.qp_tol_factor, self.settings.rti_qp_tol_max),
        };
        let loose = (factor * err).min(cap);
        // The QP's stationarity tolerance is relative to the size of its gradient (among other
        // terms); the KKT error `err` is absolute. Divided by that size, the loosened tolerance
        // stays below `err`, so a QP is never solved by the zero step while the iterate is not.
        let mut grad: f64 = 1.0;
        for st in &self.qp.stages {
            grad = max_abs(&st.q, max_abs(&st.r, grad));
        }
        grad = max_abs(&self.qp.terminal.q, grad);
        let loose_stat = loose / grad;
        let mut q = base;
        if loose_stat > base.tol_stat && loose_stat.is_finite() {
            q.tol_stat = loose_stat;
            q.tol_eq = base.tol_eq.max(loose);
            q.tol_ineq = base.tol_ineq.max(loose);
            q.tol_comp = base.tol_comp.max(match used {
                QpUse::FullSolve | QpUse::ConvexifiedRetry => loose * base.tol_comp / base.tol_stat,
                QpUse::RealTime => loose,
            });
        }
        if exact_blocks {
            q.reg_max = q.reg_min;
        }
        // The settings were validated with `qp`; loosened tolerances stay valid.
        let _ = self.qp_solver.set_settings(q);
    }

    /// Whether the next QP is tried with the unmodified Hessian blocks first.
    fn exact_blocks_first(&self) -> bool {
        self.settings.convexification == Convexification::WhenNeeded && !Q::NEEDS_CONVEX_BLOCKS
    }

    /// Evaluates every kernel at the iterate and writes the QP in the step (Hessian blocks
    /// unmodified, see [`Sqp::convexify_qp`]); computes the objective and the KKT residuals.
    fn linearize(&mut self, p: &[f64]) -> Result<(), SqpStatus> {
        let kernel = |_| SqpStatus::InvalidInput;
        let lm = self.settings.levenberg_marquardt;
        let gauss_newton = self.settings.hessian == HessianApproximation::GaussNewton;
        let zero_x = [0.0; NX];
        let zero_g = [0.0; NG];
        let zero_gn = [0.0; NGN];
        let mut objective = 0.0;
        let mut finite = true;
        let layout = StageLinearization::of::<P>();
        let buf = &mut self.scratch;
        let it = &self.iterate;
        for k in 0..N {
            let st = &mut self.qp.stages[k];
            let xk = &it.x[k];
            let uk = &it.u[k];
            let next = it.x.get(k + 1).unwrap_or(&it.x_n);

            // Values, Jacobians and the Hessian of the Lagrangian in one kernel call.
            let out = buf.get_mut(..layout.len()).ok_or(SqpStatus::InvalidInput)?;
            if gauss_newton {
                P::stage_linearization(xk, uk, p, &zero_x, &zero_g, 1.0, out)
            } else {
                P::stage_linearization(xk, uk, p, &it.pi[k], &it.nu_g[k], 1.0, out)
            }
            .map_err(kernel)?;
            let out = &*out;

            // Dynamics and Jacobian.
            let f = &out[layout.dynamics.clone()];
            for i in 0..NX {
                st.b[i] = f[i] - next[i];
            }
            scatter_stage_jacobian(
                P::JAC_DYNAMICS_ROWS,
                P::JAC_DYNAMICS_COLS,
                &out[layout.jac_dynamics.clone()],
                &mut st.A,
                &mut st.B,
            );

            // Cost and gradient.
            objective += out[layout.cost];
            st.q = [0.0; NX];
            st.r = [0.0; NU];
            for (&r, &v) in P::GRAD_STAGE_COST_ROWS
                .iter()
                .zip(&out[layout.grad_cost.clone()])
            {
                let r = usize::from(r);
                if r < NX {
                    st.q[r] = v;
                } else {
                    st.r[r - NX] = v;
                }
            }

            // Constraints and Jacobian.
            let g = &out[layout.constraints.clone()];
            for i in 0..NG {
                st.g_lb[i] = P::G_LB[i] - g[i];
                st.g_ub[i] = P::G_UB[i] - g[i];
            }
            scatter_stage_jacobian(
                P::JAC_STAGE_CONSTRAINTS_ROWS,
                P::JAC_STAGE_CONSTRAINTS_COLS,
                &out[layout.jac_constraints.clone()],
                &mut st.C,
                &mut st.D,
            );

            // Bounds, shifted to the step.
            for i in 0..NU {
                st.u_lb[i] = P::U_LB[i] - uk[i];
                st.u_ub[i] = P::U_UB[i] - uk[i];
            }
            for i in 0..NX {
                st.x_lb[i] = P::X_LB[i] - xk[i];
                st.x_ub[i] = P::X_UB[i] - xk[i];
            }

            // Hessian of the Lagrangian (convexified later, see `convexify_qp`).
            let hess = &out[layout.hessian.clone()];
            scatter_stage_hessian(
                P::HESS_STAGE_ROWS,
                P::HESS_STAGE_COLS,
                hess,
                lm,
                &mut st.Q,
                &mut st.S,
                &mut st.R,
            );
            finite &= all_finite_slice(&st.b) && all_finite_slice(&st.q) && all_finite_slice(&st.r);
            finite &= all_finite_slice(g)
                && all_finite_mat(&st.Q)
                && all_finite_mat(&st.S)
                && all_finite_mat(&st.R);
            finite &= all_finite_mat(&st.A) && all_finite_mat(&st.C);
            finite &= all_finite_mat(&st.B) && all_finite_mat(&st.D);
        }

        // Terminal stage.
        let t = &mut self.qp.terminal;
        let xn = &it.x_n;
        objective += P::terminal_cost(xn, p).map_err(kernel)?;
        let grad = buf
            .get_mut(..P::GRAD_TERMINAL_COST_ROWS.len())
            .ok_or(SqpStatus::InvalidInput)?;
        P::terminal_cost_gradient(xn, p, grad).map_err(kernel)?;
        t.q = [0.0; NX];
        for (&r, &v) in P::GRAD_TERMINAL_COST_ROWS.iter().zip(grad.iter()) {
            t.q[usize::from(r)] = v;
        }
        let mut g = [0.0; NGN];
        P::terminal_constraints(xn, p, &mut g).map_err(kernel)?;
        for i in 0..NGN {
            t.g_lb[i] = P::G_TERMINAL_LB[i] - g[i];
            t.g_ub[i] = P::G_TERMINAL_UB[i] - g[i];
        }
        let jac = buf
            .get_mut(..P::JAC_TERMINAL_CONSTRAINTS_ROWS.len())
            .ok_or(SqpStatus::InvalidInput)?;
        P::terminal_constraints_jacobian(xn, p, jac).map_err(kernel)?;
        t.C = [[0.0; NX]; NGN];
        for ((&r, &c), &v) in P::JAC_TERMINAL_CONSTRAINTS_ROWS
            .iter()
            .zip(P::JAC_TERMINAL_CONSTRAINTS_COLS)
            .zip(jac.iter())
        {
            t.C[usize::from(r)][usize::from(c)] = v;
        }
        for i in 0..NX {
            t.x_lb[i] = P::X_LB[i] - xn[i];
            t.x_ub[i] = P::X_UB[i] - xn[i];
        }
        let hess = buf
            .get_mut(..P::HESS_TERMINAL_ROWS.len())
            .ok_or(SqpStatus::InvalidInput)?;
        if gauss_newton {
            P::terminal_hessian_lagrangian(xn, p, &zero_gn, 1.0, hess)
        } else {
            P::terminal_hessian_lagrangian(xn, p, &it.nu_gn, 1.0, hess)
        }
        .map_err(kernel)?;
        let mut no_input = [[0.0; NX]; 0];
        scatter_stage_hessian(
            P::HESS_TERMINAL_ROWS,
            P::HESS_TERMINAL_COLS,
            hess,
            lm,
            &mut t.Q,
            &mut no_input,
            &mut [],
        );
        finite &= all_finite_slice(&t.q) && all_finite_slice(&g) && objective.is_finite();
        finite &= all_finite_mat(&t.Q) && all_finite_mat(&t.C);

        self.regularized = 0;
        if !finite {
            return Err(SqpStatus::NonFinite);
        }
        self.objective = objective;
        self.residuals = kkt::residuals(&self.qp, &self.iterate);
        Ok(())
    }
}
