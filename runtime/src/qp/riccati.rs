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
use super::ipm::Work;
use crate::linalg::{
    CholeskyError, Mat, cholesky, cholesky_solve, gemm_nn, gemm_tdn_add, gemm_tn_add, gemv_add,
    gemv_t_add, symmetrize, zeros,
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
    gemm_tdn_add(&t.C, &tw.g.w, &t.C, &mut p_next);
    for i in 0..NX {
        p_next[i][i] += tw.xb.w[i];
    }
    for k in (0..N).rev() {
        let st = &qp.stages[k];
        let sw = &mut work.stages[k];
        sw.p_next = p_next;
        let mut pb: Mat<NX, NU> = zeros();
        gemm_nn(&p_next, &st.B, &mut pb);
        // Rk = R + B' P B + D' W D + diag(w_u), then + reg (1 + |Rk_ii|) on the diagonal.
        let mut rk = st.R;
        gemm_tn_add(&st.B, &pb, &mut rk);
        gemm_tdn_add(&st.D, &sw.g.w, &st.D, &mut rk);
        for i in 0..NU {
            rk[i][i] += sw.ub.w[i];
            rk[i][i] += reg * (1.0 + rk[i][i].abs());
        }
        cholesky(&mut rk, &mut sw.inv_diag, PIVOT_MIN)?;
        sw.l = rk;
        if k == 0 {
            break;
        }
        let mut pa: Mat<NX, NX> = zeros();
        gemm_nn(&p_next, &st.A, &mut pa);
        // Sk = S + B' P A + D' W C
        let mut sk = st.S;
        gemm_tn_add(&st.B, &pa, &mut sk);
        gemm_tdn_add(&st.D, &sw.g.w, &st.C, &mut sk);
        // K = -Rk^{-1} Sk, column by column.
        for j in 0..NX {
            let mut col = [0.0; NU];
            for i in 0..NU {
                col[i] = sk[i][j];
            }
            cholesky_solve(&sw.l, &sw.inv_diag, &mut col);
            for i in 0..NU {
                sw.k[i][j] = -col[i];
            }
        }
        // P_k = Q + A' P A + C' W C + diag(w_x) + Sk' K
        let mut p = st.Q;
        gemm_tn_add(&st.A, &pa, &mut p);
        gemm_tdn_add(&st.C, &sw.g.w, &st.C, &mut p);
        for i in 0..NX {
            p[i][i] += sw.xb.w[i];
        }
        gemm_tn_add(&sk, &sw.k, &mut p);
        symmetrize(&mut p);
        p_next = p;
    }
    Ok(())
}

/// Vector part: with the gradients `gx`, `gu`, `gx_N` and the offsets `e_k` in `work`,
/// computes `dx`, `du`, `dpi` of every stage and `dx_N`; with `accumulate` the solution is added
/// to the step already there (iterative refinement).
pub(crate) fn solve<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    qp: &OcpQp<N, NX, NU, NG, NGN>,
    work: &mut Work<N, NX, NU, NG, NGN>,
    accumulate: bool,
) {
    let mut p_vec = work.term.gx;
    for k in (0..N).rev() {
        let st = &qp.stages[k];
        let sw = &mut work.stages[k];
        sw.p_vec_next = p_vec;
        // v = P e + p
        let mut v = p_vec;
        gemv_add(&sw.p_next, &sw.e, &mut v);
        // su = gu + B' v
        let mut su = sw.gu;
        gemv_t_add(&st.B, &v, &mut su);
        let mut kff = su;
        cholesky_solve(&sw.l, &sw.inv_diag, &mut kff);
        for i in 0..NU {
            sw.kff[i] = -kff[i];
        }
        if k == 0 {
            break;
        }
        // p_k = gx + A' v + K' su
        let mut p = sw.gx;
        gemv_t_add(&st.A, &v, &mut p);
        gemv_t_add(&sw.k, &su, &mut p);
        p_vec = p;
    }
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
        dx = dxn;
    }
    if accumulate {
        for i in 0..NX {
            work.term.dx[i] += dx[i];
        }
    } else {
        work.term.dx = dx;
    }
}
