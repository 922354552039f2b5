//! The interior-point loop: residuals, Mehrotra predictor-corrector, step, termination.
#![allow(non_snake_case)]
#![allow(clippy::needless_range_loop)]

use super::ineq::{BlockStats, IneqDuals, IneqWork};
use super::riccati::{self, Rhs};
use super::{OcpQp, QpInfo, QpResiduals, QpSettings, QpSettingsError, QpStatus, WarmStart};
use crate::linalg::{
    CholeskyError, Mat, all_finite, dot, gemv_add, gemv_t_add, max_acc, norm_inf, zeros,
};

/// Smallest primal step (infinity norm) examined as a direction of dual infeasibility.
const DUAL_INFEASIBLE_MIN_STEP: f64 = 1e3;

/// Refinement passes per iteration at most.
const REFINE_STEPS: usize = 2;
/// Refinement is considered only once some weight `lam / s` exceeds this.
const REFINE_W_MIN: f64 = 1e8;
/// Newton-system residual (relative to the tolerances) below which no refinement is done.
const REFINE_FRACTION: f64 = 0.1;

/// Shortest step after which the next residuals are carried from the last ones
/// ([`QpSolver::carried_residuals`]); after shorter ones (a stalling solve, such as one on an
/// infeasible problem) they are evaluated afresh, which the infeasibility certificate needs.
const CARRY_ALPHA_MIN: f64 = 0.1;

/// Largest fraction of the step to the boundary (see [`QpSettings::step_fraction`]). Without a
/// cap, the complementarity of degenerate QPs collapses to `1e-25` while their stationarity
/// residual is still `1e-6` (a random QP of `runtime/tests/qp_vs_clarabel.rs`); `1 - 1e-4`
/// leaves the warm-started real-time QPs more iterations.
const STEP_FRACTION_MAX: f64 = 1.0 - 1e-5;

/// Residual growth over the best iterate that ends a solve with [`QpStatus::NumericalError`].
const DIVERGENCE: f64 = 1e6;

/// The primal-dual iterate: the solution after a successful solve, the start of a warm one.
///
/// `x[0]` is always `x_0`. `pi[k]` multiplies the dynamics `A_k x_k + B_k u_k + b_k - x_{k+1} = 0`
/// in the Lagrangian `f + sum_k pi_k' (A_k x_k + B_k u_k + b_k - x_{k+1}) - ...`, so it is the
/// costate of `x_{k+1}`. Inequality multipliers are in [`IneqDuals`] blocks: `u_bounds[k]`,
/// `x_bounds[k]` (unused for `k = 0`) and `g[k]` for stage `k`, `x_n_bounds` and `g_n` for the
/// terminal stage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpIterate<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
> {
    /// States `x_0..x_{N-1}`.
    pub x: [[f64; NX]; N],
    /// Terminal state `x_N`.
    pub x_n: [f64; NX],
    /// Inputs `u_0..u_{N-1}`.
    pub u: [[f64; NU]; N],
    /// Dynamics multipliers (`pi[k]` belongs to the equation of `x_{k+1}`).
    pub pi: [[f64; NX]; N],
    /// Input bound multipliers per stage.
    pub u_bounds: [IneqDuals<NU>; N],
    /// State bound multipliers per stage (stage 0 is unused).
    pub x_bounds: [IneqDuals<NX>; N],
    /// General constraint multipliers per stage.
    pub g: [IneqDuals<NG>; N],
    /// Terminal state bound multipliers.
    pub x_n_bounds: IneqDuals<NX>,
    /// Terminal general constraint multipliers.
    pub g_n: IneqDuals<NGN>,
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize>
    QpIterate<N, NX, NU, NG, NGN>
{
    /// All zeros (slacks 1).
    #[must_use]
    pub const fn new() -> Self {
        Self {
            x: [[0.0; NX]; N],
            x_n: [0.0; NX],
            u: [[0.0; NU]; N],
            pi: [[0.0; NX]; N],
            u_bounds: [IneqDuals::new(); N],
            x_bounds: [IneqDuals::new(); N],
            g: [IneqDuals::new(); N],
            x_n_bounds: IneqDuals::new(),
            g_n: IneqDuals::new(),
        }
    }

    /// `x_k` for `k = 0..=N`, or `None` for `k > N`.
    #[must_use]
    pub fn state(&self, k: usize) -> Option<&[f64; NX]> {
        if k == N {
            Some(&self.x_n)
        } else {
            self.x.get(k)
        }
    }
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize> Default
    for QpIterate<N, NX, NU, NG, NGN>
{
    fn default() -> Self {
        Self::new()
    }
}

/// Working data of one stage.
#[derive(Clone, Copy, Debug)]
pub(crate) struct StageWork<const NX: usize, const NU: usize, const NG: usize> {
    pub ub: IneqWork<NU>,
    pub xb: IneqWork<NX>,
    pub g: IneqWork<NG>,
    /// Stationarity residuals.
    pub r_x: [f64; NX],
    pub r_u: [f64; NU],
    /// Dynamics residual `A x + B u + b - x_next`.
    pub r_dyn: [f64; NX],
    /// Offset of the linearised dynamics in the Newton system (`r_dyn`, or the residual of the
    /// Newton system during refinement).
    pub e: [f64; NX],
    /// Newton gradients.
    pub gx: [f64; NX],
    pub gu: [f64; NU],
    /// `L D L'` factor of `Rk` and the inverse of `D`.
    pub l: Mat<NU, NU>,
    pub inv_diag: [f64; NU],
    /// Feedback gain `K_k` and feedforward `kff`.
    pub k: Mat<NU, NX>,
    pub kff: [f64; NU],
    /// `P_{k+1}` and `p_{k+1}`.
    pub p_next: Mat<NX, NX>,
    pub p_vec_next: [f64; NX],
    /// Newton step.
    pub dx: [f64; NX],
    pub du: [f64; NU],
    pub dpi: [f64; NX],
}

impl<const NX: usize, const NU: usize, const NG: usize> StageWork<NX, NU, NG> {
    const fn new() -> Self {
        Self {
            ub: IneqWork::new(),
            xb: IneqWork::new(),
            g: IneqWork::new(),
            r_x: [0.0; NX],
            r_u: [0.0; NU],
            r_dyn: [0.0; NX],
            e: [0.0; NX],
            gx: [0.0; NX],
            gu: [0.0; NU],
            l: zeros(),
            inv_diag: [0.0; NU],
            k: zeros(),
            kff: [0.0; NU],
            p_next: zeros(),
            p_vec_next: [0.0; NX],
            dx: [0.0; NX],
            du: [0.0; NU],
            dpi: [0.0; NX],
        }
    }
}

/// Working data of the terminal stage.
#[derive(Clone, Copy, Debug)]
pub(crate) struct TermWork<const NX: usize, const NGN: usize> {
    pub xb: IneqWork<NX>,
    pub g: IneqWork<NGN>,
    pub r_x: [f64; NX],
    pub gx: [f64; NX],
    pub dx: [f64; NX],
}

/// All working data of a solve.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Work<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
> {
    pub stages: [StageWork<NX, NU, NG>; N],
    pub term: TermWork<NX, NGN>,
    /// Number of present inequality sides.
    pub m: usize,
}

/// Residual norms and certificate ingredients of one iterate.
#[derive(Clone, Copy, Debug, Default)]
struct Summary {
    stat: f64,
    /// `max(||H z + g||, ||E' pi + D' (lam_l - lam_u)||)`: the scale of the stationarity terms.
    stat_scale: f64,
    eq: f64,
    ineq: f64,
    comp: f64,
    /// `||E' pi + D' (lam_l - lam_u)||`: stationarity without the objective.
    mult_stat: f64,
    /// Largest Newton weight `lam / s`.
    w_max: f64,
}

impl Summary {
    /// Whether these residuals meet the tolerances of `set` (`inv_m`: one over the number of
    /// inequality sides, for the mean complementarity).
    fn meets(&self, set: &QpSettings, inv_m: f64) -> bool {
        self.eq <= set.tol_eq
            && self.ineq <= set.tol_ineq
            && self.stat <= set.tol_stat * self.stat_scale.max(1.0)
            && self.comp * inv_m <= set.tol_comp
    }

    fn absorb(&mut self, b: BlockStats) {
        self.ineq = max_acc(self.ineq, b.r_max);
        self.comp += b.comp;
        self.w_max = max_acc(self.w_max, b.w_max);
    }
}

/// Riccati-based primal-dual interior-point solver for [`OcpQp`], with all storage inline.
///
/// `size_of::<QpSolver<40, 3, 3, 9, 0>>()` (the dock QP) is 144 872 bytes (measured by the
/// test `workspace_sizes_are_documented`), of which [`QpIterate`] is 27 024. [`QpSolver::new`]
/// returns it by value: on a small stack, build it once into a `static` or a long-lived frame.
///
/// Typical use per QP: write the data into an [`OcpQp`] in place, optionally write a starting
/// point into [`QpSolver::iterate_mut`], call [`QpSolver::solve`], read [`QpSolver::iterate`]
/// and [`QpSolver::info`].
#[derive(Clone, Copy, Debug)]
pub struct QpSolver<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
> {
    settings: QpSettings,
    iterate: QpIterate<N, NX, NU, NG, NGN>,
    work: Work<N, NX, NU, NG, NGN>,
    info: QpInfo,
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize>
    QpSolver<N, NX, NU, NG, NGN>
{
    /// A solver with validated settings and a zero iterate.
    ///
    /// # Errors
    /// The first invalid settings field.
    pub fn new(settings: QpSettings) -> Result<Self, QpSettingsError> {
        settings.validate()?;
        Ok(Self {
            settings,
            iterate: QpIterate::new(),
            work: Work {
                stages: [StageWork::new(); N],
                term: TermWork {
                    xb: IneqWork::new(),
                    g: IneqWork::new(),
                    r_x: [0.0; NX],
                    gx: [0.0; NX],
                    dx: [0.0; NX],
                },
                m: 0,
            },
            info: QpInfo::default(),
        })
    }

    /// The settings in use.
    #[must_use]
    pub fn settings(&self) -> &QpSettings {
        &self.settings
    }

    /// Replaces the settings (the iterate is kept).
    ///
    /// # Errors
    /// The first invalid field; the old settings stay.
    pub fn set_settings(&mut self, settings: QpSettings) -> Result<(), QpSettingsError> {
        settings.validate()?;
        self.settings = settings;
        Ok(())
    }

    /// The current iterate (the solution after [`QpStatus::Solved`]).
    #[must_use]
    pub fn iterate(&self) -> &QpIterate<N, NX, NU, NG, NGN> {
        &self.iterate
    }

    /// The iterate, to be written before a warm start ([`WarmStart::Primal`],
    /// [`WarmStart::PrimalDual`]).
    pub fn iterate_mut(&mut self) -> &mut QpIterate<N, NX, NU, NG, NGN> {
        &mut self.iterate
    }

    /// What the last solve reported.
    #[must_use]
    pub fn info(&self) -> &QpInfo {
        &self.info
    }

    /// Solves `qp` from the start `start` and returns the status (also in [`QpSolver::info`]).
    /// Never panics and never allocates.
    pub fn solve(&mut self, qp: &OcpQp<N, NX, NU, NG, NGN>, start: WarmStart) -> QpStatus {
        self.info = QpInfo::default();
        let status = self.run(qp, start);
        self.info.status = status;
        let it = &self.iterate;
        self.info.objective = qp.objective(&it.x, &it.x_n, &it.u);
        status
    }

    fn run(&mut self, qp: &OcpQp<N, NX, NU, NG, NGN>, start: WarmStart) -> QpStatus {
        if let Err(status) = qp.check_finite() {
            return status;
        }
        if !self.setup(qp) {
            return QpStatus::PrimalInfeasible;
        }
        self.init(qp, start);
        let set = self.settings;
        let m = self.work.m;
        let inv_m = if m > 0 { 1.0 / m as f64 } else { 0.0 };
        let mut reg = 0.0;
        let mut iter = 0;
        let mut best_error = f64::INFINITY;
        // The last iterate's residuals and, when the step from it solved the linear rows
        // accurately, its length: the next residuals are then carried (`carried_residuals`).
        let mut last = Summary::default();
        let mut carry: Option<f64> = None;
        loop {
            let (sum, exact) = match carry.take() {
                Some(alpha) => {
                    let carried = self.carried_residuals(alpha, &last);
                    // Carried residuals end no solve: the Newton steps' rounding accumulates in
                    // them, so ones that meet the tolerances are evaluated afresh.
                    if carried.meets(&set, inv_m) {
                        (self.residuals(qp), true)
                    } else {
                        (carried, false)
                    }
                }
                None => (self.residuals(qp), true),
            };
            let mu = sum.comp * inv_m;
            self.info.iterations = iter;
            self.info.residuals = QpResiduals {
                stat: sum.stat,
                eq: sum.eq,
                ineq: sum.ineq,
                comp: mu,
            };
            self.info.regularisation = reg;
            let finite = sum.stat.is_finite()
                && sum.eq.is_finite()
                && sum.ineq.is_finite()
                && mu.is_finite();
            if !finite {
                return QpStatus::NumericalError;
            }
            if sum.meets(&set, inv_m) {
                return QpStatus::Solved;
            }
            let primal_ok = sum.eq <= set.tol_eq && sum.ineq <= set.tol_ineq;
            let tol_stat = set.tol_stat * sum.stat_scale.max(1.0);
            if exact && !primal_ok && self.farkas_certificate(qp, sum.mult_stat, set.tol_infeas) {
                return QpStatus::PrimalInfeasible;
            }
            // Residuals (not complementarity, which grows on infeasible problems) that grow far
            // beyond the best seen mean the Newton steps have lost their accuracy.
            let error = (sum.stat / tol_stat)
                .max(sum.eq / set.tol_eq)
                .max(sum.ineq / set.tol_ineq);
            best_error = best_error.min(error);
            if error > DIVERGENCE * best_error.max(1.0) {
                return QpStatus::NumericalError;
            }
            if iter >= set.max_iter {
                return QpStatus::MaxIterations;
            }
            // Regularisation decays between iterations.
            reg = if reg > 100.0 * set.reg_min {
                reg * 0.01
            } else {
                0.0
            };
            loop {
                match riccati::factor(qp, &mut self.work, reg) {
                    Ok(()) => break,
                    Err(CholeskyError::NotPositiveDefinite(_)) => {
                        reg = if reg == 0.0 { set.reg_min } else { reg * 100.0 };
                        if reg > set.reg_max {
                            return QpStatus::NotConvex;
                        }
                    }
                    Err(CholeskyError::NonFinite) => return QpStatus::NumericalError,
                }
            }
            self.info.regularisation = reg;
            // Predictor (affine scaling) step.
            let aff = riccati::solve(
                qp,
                &self.iterate,
                &mut self.work,
                Rhs::Predictor,
                false,
                1.0,
            );
            let (alpha, d_norm) = if m > 0 {
                let mu_aff = (sum.comp + aff.comp_change(aff.alpha_max)) * inv_m;
                let ratio = if mu > 0.0 { mu_aff / mu } else { 0.0 };
                let sigma = (ratio * ratio * ratio).clamp(0.0, 1.0);
                // Corrector with centring.
                // Fraction of the step to the boundary: nearer to it as the complementarity
                // falls (see `QpSettings::step_fraction`).
                let tau = set.step_fraction.max((1.0 - mu).min(STEP_FRACTION_MAX));
                let alpha_start = 1.0 / tau;
                let mut step = riccati::solve(
                    qp,
                    &self.iterate,
                    &mut self.work,
                    Rhs::Corrector(sigma * mu),
                    false,
                    alpha_start,
                );
                // Iterative refinement of the Newton step when the large weights near the
                // solution have cost accuracy (same factorisation, residual as right-hand side).
                let refine_steps = if sum.w_max > REFINE_W_MIN {
                    REFINE_STEPS
                } else {
                    0
                };
                for _ in 0..refine_steps {
                    let (rho_stat, rho_eq) = self.newton_residual(qp);
                    if rho_stat <= REFINE_FRACTION * set.tol_stat
                        && rho_eq <= REFINE_FRACTION * set.tol_eq
                    {
                        break;
                    }
                    step = riccati::solve(
                        qp,
                        &self.iterate,
                        &mut self.work,
                        Rhs::Stored,
                        true,
                        alpha_start,
                    );
                }
                ((tau * step.alpha_max).min(1.0), step.d_norm)
            } else {
                (1.0, aff.d_norm)
            };
            if sum.stat > tol_stat && self.dual_infeasible(qp, set.tol_infeas, d_norm) {
                return QpStatus::DualInfeasible;
            }
            self.update(alpha);
            iter += 1;
            // The residuals a solve stops on (at the iteration limit included) are evaluated.
            if reg == 0.0
                && sum.w_max <= REFINE_W_MIN
                && alpha >= CARRY_ALPHA_MIN
                && iter < set.max_iter
            {
                carry = Some(alpha);
            }
            last = sum;
        }
    }

    /// Reads the bounds into the masks. `false` if a bound pair is empty.
    fn setup(&mut self, qp: &OcpQp<N, NX, NU, NG, NGN>) -> bool {
        let mut m = 0;
        for k in 0..N {
            let st = &qp.stages[k];
            let w = &mut self.work.stages[k];
            let counts = (
                w.ub.setup(&st.u_lb, &st.u_ub, true),
                w.xb.setup(&st.x_lb, &st.x_ub, k > 0),
                w.g.setup(&st.g_lb, &st.g_ub, true),
            );
            match counts {
                (Ok(a), Ok(b), Ok(c)) => m += a + b + c,
                _ => return false,
            }
        }
        let t = &qp.terminal;
        let w = &mut self.work.term;
        match (
            w.xb.setup(&t.x_lb, &t.x_ub, true),
            w.g.setup(&t.g_lb, &t.g_ub, true),
        ) {
            (Ok(a), Ok(b)) => m += a + b,
            _ => return false,
        }
        self.work.m = m;
        true
    }

    /// Starting point.
    fn init(&mut self, qp: &OcpQp<N, NX, NU, NG, NGN>, start: WarmStart) {
        let set = self.settings;
        let it = &mut self.iterate;
        // A warm start with non-finite values is a cold start.
        let mut start = start;
        if start != WarmStart::Cold {
            let mut ok = all_finite(&it.x_n);
            for k in 0..N {
                ok &= all_finite(&it.x[k]) && all_finite(&it.u[k]);
                if start == WarmStart::PrimalDual {
                    ok &= all_finite(&it.pi[k]);
                }
            }
            if !ok {
                start = WarmStart::Cold;
            }
        }
        if start == WarmStart::Cold {
            it.x = [[0.0; NX]; N];
            it.x_n = [0.0; NX];
            it.u = [[0.0; NU]; N];
        }
        if start != WarmStart::PrimalDual {
            it.pi = [[0.0; NX]; N];
        }
        if let Some(x0) = it.x.first_mut() {
            *x0 = qp.x0;
        }
        let warm = start == WarmStart::PrimalDual;
        let floor = set.warm_start_floor;
        for k in 0..N {
            let st = &qp.stages[k];
            let w = &mut self.work.stages[k];
            let (x, u) = (&it.x[k], &it.u[k]);
            let mut vg = [0.0; NG];
            gemv_add(&st.C, x, &mut vg);
            gemv_add(&st.D, u, &mut vg);
            if warm {
                w.ub.init_warm(&mut it.u_bounds[k], u, floor);
                w.xb.init_warm(&mut it.x_bounds[k], x, floor);
                w.g.init_warm(&mut it.g[k], &vg, floor);
            } else {
                w.ub.init_cold(&mut it.u_bounds[k], u, set.slack_min, set.mu0);
                w.xb.init_cold(&mut it.x_bounds[k], x, set.slack_min, set.mu0);
                w.g.init_cold(&mut it.g[k], &vg, set.slack_min, set.mu0);
            }
        }
        let t = &qp.terminal;
        let w = &mut self.work.term;
        let mut vg = [0.0; NGN];
        gemv_add(&t.C, &it.x_n, &mut vg);
        if warm {
            w.xb.init_warm(&mut it.x_n_bounds, &it.x_n, floor);
            w.g.init_warm(&mut it.g_n, &vg, floor);
        } else {
            w.xb.init_cold(&mut it.x_n_bounds, &it.x_n, set.slack_min, set.mu0);
            w.g.init_cold(&mut it.g_n, &vg, set.slack_min, set.mu0);
        }
    }

    /// All residuals of the current iterate, stored in the work stages, and their norms.
    /// Whether the multipliers certify primal infeasibility (Farkas): with
    /// `mult_stat = ||E' pi + D' (lam_l - lam_u)||` from [`Self::residuals`], the value
    /// `e' pi + lb' lam_l - ub' lam_u` must be positive and `mult_stat <= tol * value`.
    fn farkas_certificate(&self, qp: &OcpQp<N, NX, NU, NG, NGN>, mult_stat: f64, tol: f64) -> bool {
        let it = &self.iterate;
        let mut value = 0.0;
        for k in 0..N {
            let st = &qp.stages[k];
            let w = &self.work.stages[k];
            let mut e = st.b;
            let mut offset = [0.0; NG];
            if k == 0 {
                gemv_add(&st.A, &qp.x0, &mut e);
                gemv_add(&st.C, &qp.x0, &mut offset);
            }
            value += dot(&it.pi[k], &e)
                + w.ub.farkas_value(&it.u_bounds[k], &[0.0; NU])
                + w.xb.farkas_value(&it.x_bounds[k], &[0.0; NX])
                + w.g.farkas_value(&it.g[k], &offset);
        }
        let w = &self.work.term;
        value +=
            w.xb.farkas_value(&it.x_n_bounds, &[0.0; NX]) + w.g.farkas_value(&it.g_n, &[0.0; NGN]);
        value > 0.0 && mult_stat <= tol * value
    }

    fn residuals(&mut self, qp: &OcpQp<N, NX, NU, NG, NGN>) -> Summary {
        let it = &self.iterate;
        let mut s = Summary::default();
        let mut pi_prev = [0.0; NX];
        for k in 0..N {
            let st = &qp.stages[k];
            let w = &mut self.work.stages[k];
            let (x, u, pi) = (&it.x[k], &it.u[k], &it.pi[k]);
            let mut vg = [0.0; NG];
            gemv_add(&st.C, x, &mut vg);
            gemv_add(&st.D, u, &mut vg);
            let blocks = [
                w.ub.residuals(&it.u_bounds[k], u),
                w.xb.residuals(&it.x_bounds[k], x),
                w.g.residuals(&it.g[k], &vg),
            ];
            for b in blocks {
                s.absorb(b);
            }
            // Signed multipliers (lam_l - lam_u) of each block.
            let lam_u = signed(&it.u_bounds[k]);
            let lam_x = signed(&it.x_bounds[k]);
            let lam_g = signed(&it.g[k]);
            // Stationarity in u: (R u + S x + r) + (B' pi - D' lam_g - lam_u).
            let mut mu_ = [0.0; NU];
            gemv_t_add(&st.B, pi, &mut mu_);
            let mut dl = [0.0; NU];
            gemv_t_add(&st.D, &lam_g, &mut dl);
            for i in 0..NU {
                mu_[i] -= dl[i] + lam_u[i];
            }
            let mut ru = st.r;
            gemv_add(&st.R, u, &mut ru);
            gemv_add(&st.S, x, &mut ru);
            s.stat_scale = max_acc(s.stat_scale, norm_inf(&ru));
            for i in 0..NU {
                ru[i] += mu_[i];
            }
            s.mult_stat = max_acc(s.mult_stat, norm_inf(&mu_));
            s.stat = max_acc(s.stat, norm_inf(&ru));
            w.r_u = ru;
            // Stationarity in x (k >= 1): (Q x + S' u + q) + (A' pi - pi_prev - C' lam_g - lam_x).
            if k > 0 {
                let mut mx = [0.0; NX];
                gemv_t_add(&st.A, pi, &mut mx);
                let mut cl = [0.0; NX];
                gemv_t_add(&st.C, &lam_g, &mut cl);
                for i in 0..NX {
                    mx[i] -= pi_prev[i] + cl[i] + lam_x[i];
                }
                let mut rx = st.q;
                gemv_add(&st.Q, x, &mut rx);
                gemv_t_add(&st.S, u, &mut rx);
                s.stat_scale = max_acc(s.stat_scale, norm_inf(&rx));
                for i in 0..NX {
                    rx[i] += mx[i];
                }
                s.mult_stat = max_acc(s.mult_stat, norm_inf(&mx));
                s.stat = max_acc(s.stat, norm_inf(&rx));
                w.r_x = rx;
            }
            // Dynamics A x + B u + b - x_next, and the certificate value.
            let x_next = it.x.get(k + 1).unwrap_or(&it.x_n);
            let mut rd = st.b;
            gemv_add(&st.A, x, &mut rd);
            gemv_add(&st.B, u, &mut rd);
            for i in 0..NX {
                rd[i] -= x_next[i];
            }
            s.eq = max_acc(s.eq, norm_inf(&rd));
            w.r_dyn = rd;
            pi_prev = *pi;
        }
        let t = &qp.terminal;
        let w = &mut self.work.term;
        let x = &it.x_n;
        let mut vg = [0.0; NGN];
        gemv_add(&t.C, x, &mut vg);
        for b in [
            w.xb.residuals(&it.x_n_bounds, x),
            w.g.residuals(&it.g_n, &vg),
        ] {
            s.absorb(b);
        }
        let lam_x = signed(&it.x_n_bounds);
        let lam_g = signed(&it.g_n);
        let mut cl = [0.0; NX];
        gemv_t_add(&t.C, &lam_g, &mut cl);
        let mut mx = [0.0; NX];
        for i in 0..NX {
            mx[i] = -(pi_prev[i] + cl[i] + lam_x[i]);
        }
        let mut rx = t.q;
        gemv_add(&t.Q, x, &mut rx);
        s.stat_scale = max_acc(s.stat_scale, norm_inf(&rx));
        for i in 0..NX {
            rx[i] += mx[i];
        }
        s.mult_stat = max_acc(s.mult_stat, norm_inf(&mx));
        s.stat_scale = max_acc(s.stat_scale, s.mult_stat);
        s.stat = max_acc(s.stat, norm_inf(&rx));
        w.r_x = rx;
        s
    }

    /// [`QpSolver::residuals`] after [`QpSolver::update`] with the step length `alpha`, from
    /// the residuals of the iterate before (`last`, which the work arrays still hold). The
    /// stationarity, dynamics and inequality rows are linear in the iterate and the Newton
    /// step solves them, so each residual is the old one times `1 - alpha`, without the
    /// matrix-vector products; only the complementarity, the inverses and the weights are
    /// evaluated. Valid when the step solved those rows: no regularisation of the
    /// factorisation, weights below the refinement range (see [`QpSolver::run`]). The
    /// stationarity scale and the multipliers' part are kept from `last`.
    fn carried_residuals(&mut self, alpha: f64, last: &Summary) -> Summary {
        let shrink = 1.0 - alpha;
        let it = &self.iterate;
        let mut s = Summary {
            stat: shrink * last.stat,
            stat_scale: last.stat_scale,
            eq: shrink * last.eq,
            mult_stat: last.mult_stat,
            ..Summary::default()
        };
        for k in 0..N {
            let w = &mut self.work.stages[k];
            for b in [
                w.ub.carried_residuals(&it.u_bounds[k], alpha),
                w.xb.carried_residuals(&it.x_bounds[k], alpha),
                w.g.carried_residuals(&it.g[k], alpha),
            ] {
                s.absorb(b);
            }
            for r in w
                .r_u
                .iter_mut()
                .chain(w.r_x.iter_mut())
                .chain(w.r_dyn.iter_mut())
            {
                *r *= shrink;
            }
        }
        let w = &mut self.work.term;
        for b in [
            w.xb.carried_residuals(&it.x_n_bounds, alpha),
            w.g.carried_residuals(&it.g_n, alpha),
        ] {
            s.absorb(b);
        }
        for r in &mut w.r_x {
            *r *= shrink;
        }
        s
    }

    /// Residual of the (unreduced) Newton system at the current step, written as the right-hand
    /// side of a refinement solve (`gx`, `gu`, `e`; the inequality and complementarity rows hold
    /// exactly by construction of [`IneqWork::recover`]). Returns the stationarity and dynamics
    /// norms.
    fn newton_residual(&mut self, qp: &OcpQp<N, NX, NU, NG, NGN>) -> (f64, f64) {
        let mut rho_stat: f64 = 0.0;
        let mut rho_eq: f64 = 0.0;
        let mut dpi_prev = [0.0; NX];
        for k in 0..N {
            let st = &qp.stages[k];
            let w = &mut self.work.stages[k];
            let dlam_u = signed_step(&w.ub);
            let dlam_x = signed_step(&w.xb);
            let dlam_g = signed_step(&w.g);
            // u rows: r_u + R du + S dx + B' dpi - D' dlam_g - dlam_u
            let mut gu = w.r_u;
            gemv_add(&st.R, &w.du, &mut gu);
            gemv_add(&st.S, &w.dx, &mut gu);
            gemv_t_add(&st.B, &w.dpi, &mut gu);
            let mut dl = [0.0; NU];
            gemv_t_add(&st.D, &dlam_g, &mut dl);
            for i in 0..NU {
                gu[i] -= dl[i] + dlam_u[i];
            }
            rho_stat = max_acc(rho_stat, norm_inf(&gu));
            w.gu = gu;
            if k > 0 {
                // x rows: r_x + Q dx + S' du + A' dpi - dpi_prev - C' dlam_g - dlam_x
                let mut gx = w.r_x;
                gemv_add(&st.Q, &w.dx, &mut gx);
                gemv_t_add(&st.S, &w.du, &mut gx);
                gemv_t_add(&st.A, &w.dpi, &mut gx);
                let mut cl = [0.0; NX];
                gemv_t_add(&st.C, &dlam_g, &mut cl);
                for i in 0..NX {
                    gx[i] -= dpi_prev[i] + cl[i] + dlam_x[i];
                }
                rho_stat = max_acc(rho_stat, norm_inf(&gx));
                w.gx = gx;
            }
            dpi_prev = w.dpi;
        }
        // Dynamics rows: r_dyn + A dx + B du - dx_next (needs the next stage's dx).
        for k in 0..N {
            let st = &qp.stages[k];
            let dx_next = match self.work.stages.get(k + 1) {
                Some(next) => next.dx,
                None => self.work.term.dx,
            };
            let w = &mut self.work.stages[k];
            let mut e = w.r_dyn;
            gemv_add(&st.A, &w.dx, &mut e);
            gemv_add(&st.B, &w.du, &mut e);
            for i in 0..NX {
                e[i] -= dx_next[i];
            }
            rho_eq = max_acc(rho_eq, norm_inf(&e));
            w.e = e;
        }
        let t = &qp.terminal;
        let w = &mut self.work.term;
        let dlam_x = signed_step(&w.xb);
        let dlam_g = signed_step(&w.g);
        let mut gx = w.r_x;
        gemv_add(&t.Q, &w.dx, &mut gx);
        let mut cl = [0.0; NX];
        gemv_t_add(&t.C, &dlam_g, &mut cl);
        for i in 0..NX {
            gx[i] -= dpi_prev[i] + cl[i] + dlam_x[i];
        }
        rho_stat = max_acc(rho_stat, norm_inf(&gx));
        w.gx = gx;
        (rho_stat, rho_eq)
    }

    fn update(&mut self, alpha: f64) {
        let it = &mut self.iterate;
        for k in 0..N {
            let w = &self.work.stages[k];
            if k > 0 {
                for i in 0..NX {
                    it.x[k][i] += alpha * w.dx[i];
                }
            }
            for i in 0..NU {
                it.u[k][i] += alpha * w.du[i];
            }
            for i in 0..NX {
                it.pi[k][i] += alpha * w.dpi[i];
            }
            w.ub.update(&mut it.u_bounds[k], alpha);
            w.xb.update(&mut it.x_bounds[k], alpha);
            w.g.update(&mut it.g[k], alpha);
        }
        let w = &self.work.term;
        for i in 0..NX {
            it.x_n[i] += alpha * w.dx[i];
        }
        w.xb.update(&mut it.x_n_bounds, alpha);
        w.g.update(&mut it.g_n, alpha);
    }

    /// Whether the current primal step is (numerically) a recession direction along which the
    /// objective decreases: `H d = 0`, `g' d < 0`, homogeneous dynamics, and `d` stays inside
    /// every present bound, all within `tol * (-g' d)` for `||d||_inf = 1`.
    fn dual_infeasible(&self, qp: &OcpQp<N, NX, NU, NG, NGN>, tol: f64, d_norm: f64) -> bool {
        // Only a step that is large and at least half the iterate (a diverging iterate) is
        // examined; this keeps the check off the normal path.
        if !(d_norm > DUAL_INFEASIBLE_MIN_STEP && d_norm.is_finite()) {
            return false;
        }
        let it = &self.iterate;
        let mut z_norm = norm_inf(&it.x_n);
        for k in 0..N {
            z_norm = z_norm.max(norm_inf(&it.x[k])).max(norm_inf(&it.u[k]));
        }
        if d_norm < 0.5 * z_norm {
            return false;
        }
        let inv = 1.0 / d_norm;
        let mut gd = 0.0;
        let mut worst: f64 = 0.0;
        for k in 0..N {
            let st = &qp.stages[k];
            let w = &self.work.stages[k];
            // Gradient of the objective in u_0 includes S_0 x_0.
            let mut gu = st.r;
            if k == 0 {
                gemv_add(&st.S, &qp.x0, &mut gu);
            } else {
                gd += dot(&st.q, &w.dx);
            }
            gd += dot(&gu, &w.du);
            let mut hu = [0.0; NU];
            gemv_add(&st.R, &w.du, &mut hu);
            gemv_add(&st.S, &w.dx, &mut hu);
            let mut hx = [0.0; NX];
            if k > 0 {
                gemv_add(&st.Q, &w.dx, &mut hx);
                gemv_t_add(&st.S, &w.du, &mut hx);
            }
            let mut dv = [0.0; NG];
            gemv_add(&st.C, &w.dx, &mut dv);
            gemv_add(&st.D, &w.du, &mut dv);
            worst = worst
                .max(norm_inf(&hu) * inv)
                .max(norm_inf(&hx) * inv)
                .max(norm_inf(&w.r_dyn) * inv)
                .max(w.ub.recession_violation(&w.du, inv))
                .max(w.xb.recession_violation(&w.dx, inv))
                .max(w.g.recession_violation(&dv, inv));
        }
        let t = &qp.terminal;
        let w = &self.work.term;
        gd += dot(&t.q, &w.dx);
        let mut hx = [0.0; NX];
        gemv_add(&t.Q, &w.dx, &mut hx);
        let mut dv = [0.0; NGN];
        gemv_add(&t.C, &w.dx, &mut dv);
        worst = worst
            .max(norm_inf(&hx) * inv)
            .max(w.xb.recession_violation(&w.dx, inv))
            .max(w.g.recession_violation(&dv, inv));
        let gd = gd * inv;
        gd < 0.0 && worst <= tol * (-gd)
    }
}

/// `dlam_l - dlam_u + dy` of a block.
fn signed_step<const M: usize>(w: &IneqWork<M>) -> [f64; M] {
    let mut out = [0.0; M];
    for i in 0..M {
        out[i] = w.dlam_l[i] - w.dlam_u[i] + w.dy[i];
    }
    out
}

/// `lam_l - lam_u + y` of a block: minus [`IneqDuals::signed`].
fn signed<const M: usize>(d: &IneqDuals<M>) -> [f64; M] {
    let mut out = [0.0; M];
    for i in 0..M {
        out[i] = d.lam_l[i] - d.lam_u[i] + d.y[i];
    }
    out
}
