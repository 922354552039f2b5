//! Riccati recursion for the reduced Newton system of the interior-point method.
//!
//! After the inequalities are eliminated, each Newton step solves the equality-constrained LQ
//! problem
//!
//! ```text
//! min  sum_k 1/2 [dx; du]' [Q~ S~'; S~ R~] [dx; du] + gx' dx + gu' du  + 1/2 dx_N' Q~_N dx_N + gx_N' dx_N
//! s.t. dx_{k+1} = A dx_k + B du_k + e_k,   dx_0 = 0,
//! ```
//!
//! with `Q~ = Q + C' W C + diag(w_x)`, `R~ = R + D' W D + diag(w_u)`, `S~ = S + D' W C`. Its
//! multipliers are the steps of the dynamics multipliers, `dpi_k = P_{k+1} dx_{k+1} + p_{k+1}`.
//!
//! [`factor`] is the matrix part (once per iteration): from `P_N = Q~_N` backwards,
//! `Rk = R~ + B' P B` (Cholesky), `K = -Rk^{-1} (S~ + B' P A)`, `P_k = Q~ + A' P A + (S~ + B' P A)' K`.
//! [`solve`] is the vector part (twice per iteration: predictor and corrector): backwards
//! `v = P e + p`, `kff = -Rk^{-1} (gu + B' v)`, `p_k = gx + A' v + K' (gu + B' v)`, then forwards
//! `du = K dx + kff`, `dx' = A dx + B du + e`. Stage 0 needs no `K` and no `P_0` since `dx_0 = 0`.
#![allow(non_snake_case)]
#![allow(clippy::needless_range_loop)]

use super::OcpQp;
use super::ipm::{QpIterate, Work};
use crate::linalg::{
    CholeskyError, Mat, gemm_nn, gemm_tda_add_lower, gemm_tdn_add, gemm_tn_add, gemm_tn_add_lower,
    gemv_add, gemv_t_add, ldlt, ldlt_solve, max_acc, mirror_lower, norm_inf, zeros,
};

/// Smallest accepted Cholesky pivot, relative to `1 + |diagonal|`.
const PIVOT_MIN: f64 = 1e-15;

/// Matrix part of the recursion; `reg (1 + |Rk_ii|)` is added to the diagonal of every `Rk`.
pub(crate) fn factor<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    qp: &OcpQp<N, NX, NU, NG, NGN>,
    work: &mut Work<N, NX, NU, NG, NGN>,
    reg: f64,
) -> Result<(), CholeskyError> {
    // Terminal: P_N = Q_N + C_N' W C_N + diag(w_x).
    let t = &qp.terminal;
    let tw = &mut work.term;
    let mut p_next = t.Q;
    gemm_tda_add_lower(&t.C, &tw.g.w, &mut p_next);
    for i in 0..NX {
        p_next[i][i] += tw.xb.w[i];
    }
    mirror_lower(&mut p_next);
    for k in (0..N).rev() {
        let st = &qp.stages[k];
        let sw = &mut work.stages[k];
        sw.p_next = p_next;
        // The inequality terms first: they do not depend on `P`, so they are not on the
        // recursion's chain from one stage to the next and overlap with it.
        // Rk = R + D' W D + diag(w_u) + B' P B, then + reg (1 + |Rk_ii|) on the diagonal.
        // Only the lower triangle is formed: the factorisation reads nothing else.
        let mut rk = st.R;
        gemm_tda_add_lower(&st.D, &sw.g.w, &mut rk);
        for i in 0..NU {
            rk[i][i] += sw.ub.w[i];
        }
        let mut pb: Mat<NX, NU> = zeros();
        gemm_nn(&p_next, &st.B, &mut pb);
        gemm_tn_add_lower(&st.B, &pb, &mut rk);
        for i in 0..NU {
            rk[i][i] += reg * (1.0 + rk[i][i].abs());
        }
        ldlt(&mut rk, &mut sw.inv_diag, PIVOT_MIN)?;
        sw.l = rk;
        if k == 0 {
            break;
        }
        // Sk = S + D' W C + B' P A
        let mut sk = st.S;
        gemm_tdn_add(&st.D, &sw.g.w, &st.C, &mut sk);
        // P_k = Q + C' W C + diag(w_x) + A' P A + Sk' K: lower triangle, then mirrored.
        let mut p = st.Q;
        gemm_tda_add_lower(&st.C, &sw.g.w, &mut p);
        for i in 0..NX {
            p[i][i] += sw.xb.w[i];
        }
        let mut pa: Mat<NX, NX> = zeros();
        gemm_nn(&p_next, &st.A, &mut pa);
        gemm_tn_add(&st.B, &pa, &mut sk);
        // K = -Rk^{-1} Sk, column by column.
        for j in 0..NX {
            let mut col = [0.0; NU];
            for i in 0..NU {
                col[i] = sk[i][j];
            }
            ldlt_solve(&sw.l, &sw.inv_diag, &mut col);
            for i in 0..NU {
                sw.k[i][j] = -col[i];
            }
        }
        gemm_tn_add_lower(&st.A, &pa, &mut p);
        gemm_tn_add_lower(&sk, &sw.k, &mut p);
        mirror_lower(&mut p);
        p_next = p;
    }
    Ok(())
}

/// Where the right-hand side of a vector solve comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Rhs {
    /// Affine-scaling (predictor) step: complementarity target 0.
    Predictor,
    /// Mehrotra corrector with centring term `sigma mu`.
    Corrector(f64),
    /// The Newton-system residual stored in `gx`, `gu`, `e` (iterative refinement; the
    /// inequality rows contribute nothing).
    Stored,
}

/// What the forward sweep learns about the step it produced.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct StepStats {
    /// Largest step length keeping slacks and multipliers non-negative.
    pub alpha_max: f64,
    /// `sum (s + a ds)(lam + a dlam) - sum s lam = a c1 + a^2 c2`.
    pub c1: f64,
    /// See `c1`.
    pub c2: f64,
    /// `||(dx, du)||_inf`.
    pub d_norm: f64,
}

impl StepStats {
    /// `sum (s + alpha ds)(lam + alpha dlam) - sum s lam`.
    pub(crate) fn comp_change(&self, alpha: f64) -> f64 {
        alpha * (self.c1 + alpha * self.c2)
    }
}

/// Vector part of the recursion, fused with the inequality algebra: the backward sweep forms
/// the gradients of the reduced system from the residuals (`rhs`), the forward sweep produces
/// `dx`, `du`, `dpi` and `dx_N` and recovers the slack and multiplier steps, starting the step
/// length from `alpha_max`. With `accumulate` the solution is added to the step already there
/// (iterative refinement).
#[allow(clippy::too_many_lines)]
pub(crate) fn solve<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    qp: &OcpQp<N, NX, NU, NG, NGN>,
    it: &QpIterate<N, NX, NU, NG, NGN>,
    work: &mut Work<N, NX, NU, NG, NGN>,
    rhs: Rhs,
    accumulate: bool,
    alpha_max: f64,
) -> StepStats {
    let sigma_mu = match rhs {
        Rhs::Predictor => Some(None),
        Rhs::Corrector(sm) => Some(Some(sm)),
        Rhs::Stored => None,
    };
    // Terminal gradient.
    let t = &qp.terminal;
    let tw = &mut work.term;
    let mut p_vec = match sigma_mu {
        Some(sm) => {
            let mut gm_x = [0.0; NX];
            let mut gm_g = [0.0; NGN];
            tw.xb.newton_rhs(&it.x_n_bounds, sm, &mut gm_x);
            tw.g.newton_rhs(&it.g_n, sm, &mut gm_g);
            let mut gx = tw.r_x;
            gemv_t_add(&t.C, &gm_g, &mut gx);
            for i in 0..NX {
                gx[i] += gm_x[i];
            }
            gx
        }
        None => tw.gx,
    };
    for k in (0..N).rev() {
        let st = &qp.stages[k];
        let sw = &mut work.stages[k];
        // Stage gradients of the reduced system.
        let (gu, gx) = match sigma_mu {
            Some(sm) => {
                let mut gm_u = [0.0; NU];
                let mut gm_g = [0.0; NG];
                sw.ub.newton_rhs(&it.u_bounds[k], sm, &mut gm_u);
                sw.g.newton_rhs(&it.g[k], sm, &mut gm_g);
                sw.e = sw.r_dyn;
                let mut gu = sw.r_u;
                gemv_t_add(&st.D, &gm_g, &mut gu);
                for i in 0..NU {
                    gu[i] += gm_u[i];
                }
                let mut gx = sw.r_x;
                if k > 0 {
                    let mut gm_x = [0.0; NX];
                    sw.xb.newton_rhs(&it.x_bounds[k], sm, &mut gm_x);
                    gemv_t_add(&st.C, &gm_g, &mut gx);
                    for i in 0..NX {
                        gx[i] += gm_x[i];
                    }
                }
                (gu, gx)
            }
            None => (sw.gu, sw.gx),
        };
        sw.p_vec_next = p_vec;
        // v = P e + p
        let mut v = p_vec;
        gemv_add(&sw.p_next, &sw.e, &mut v);
        // su = gu + B' v
        let mut su = gu;
        gemv_t_add(&st.B, &v, &mut su);
        let mut kff = su;
        ldlt_solve(&sw.l, &sw.inv_diag, &mut kff);
        for i in 0..NU {
            sw.kff[i] = -kff[i];
        }
        if k == 0 {
            break;
        }
        // p_k = gx + A' v + K' su
        let mut p = gx;
        gemv_t_add(&st.A, &v, &mut p);
        gemv_t_add(&sw.k, &su, &mut p);
        p_vec = p;
    }
    let mut stats = StepStats {
        alpha_max,
        ..StepStats::default()
    };
    let mut dx = [0.0; NX];
    for k in 0..N {
        let st = &qp.stages[k];
        let sw = &mut work.stages[k];
        let mut du = sw.kff;
        if k > 0 {
            gemv_add(&sw.k, &dx, &mut du);
        }
        let mut dxn = sw.e;
        gemv_add(&st.A, &dx, &mut dxn);
        gemv_add(&st.B, &du, &mut dxn);
        let mut dpi = sw.p_vec_next;
        gemv_add(&sw.p_next, &dxn, &mut dpi);
        if accumulate {
            for i in 0..NX {
                sw.dx[i] += dx[i];
                sw.dpi[i] += dpi[i];
            }
            for i in 0..NU {
                sw.du[i] += du[i];
            }
        } else {
            sw.dx = dx;
            sw.du = du;
            sw.dpi = dpi;
        }
        // Slack and multiplier steps of this stage, from the whole step. Without refinement
        // that is this sweep's, taken from the registers: a copy of the stored step would be
        // read back in pairs straddling its last element, which stalls the sweep.
        let (tdx, tdu) = if accumulate { (sw.dx, sw.du) } else { (dx, du) };
        let mut dv = [0.0; NG];
        gemv_add(&st.C, &tdx, &mut dv);
        gemv_add(&st.D, &tdu, &mut dv);
        sw.ub.recover(&it.u_bounds[k], &tdu, &mut stats);
        if k > 0 {
            sw.xb.recover(&it.x_bounds[k], &tdx, &mut stats);
        }
        sw.g.recover(&it.g[k], &dv, &mut stats);
        stats.d_norm = max_acc(max_acc(stats.d_norm, norm_inf(&tdx)), norm_inf(&tdu));
        dx = dxn;
    }
    let tw = &mut work.term;
    if accumulate {
        for i in 0..NX {
            tw.dx[i] += dx[i];
        }
    } else {
        tw.dx = dx;
    }
    let tdx = tw.dx;
    let mut dv = [0.0; NGN];
    gemv_add(&t.C, &tdx, &mut dv);
    tw.xb.recover(&it.x_n_bounds, &tdx, &mut stats);
    tw.g.recover(&it.g_n, &dv, &mut stats);
    stats.d_norm = max_acc(stats.d_norm, norm_inf(&tdx));
    stats
}
