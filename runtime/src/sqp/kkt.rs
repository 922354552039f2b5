//! KKT residuals of the NLP at a linearisation point.
//!
//! The stored QP holds the exact first-order data of the NLP at the iterate (gradients `q`, `r`,
//! Jacobians `A`, `B`, `C`, `D`, the dynamics defects `b`, and the bounds shifted by the iterate),
//! so the residuals are computed from it and the NLP multipliers:
//!
//! ```text
//! stat_u_k = r_k + B_k' pi_k + D_k' nu_g_k + nu_u_k                      (k < N)
//! stat_x_k = q_k + A_k' pi_k - pi_{k-1} + C_k' nu_g_k + nu_x_k            (1 <= k < N)
//! stat_x_N = q_N - pi_{N-1} + C_N' nu_gN + nu_xN
//! eq       = max |F(x_k, u_k) - x_{k+1}|
//! ineq     = max (lb - v, v - ub, 0) over all bounds and constraints
//! comp     = max |nu| (v - lb) for nu < 0, nu (ub - v) for nu > 0
//! ```
//!
//! with signed multipliers `nu` (positive where an upper side is active), as in the
//! Lagrangian `f + sum pi_k' (F(x_k, u_k) - x_{k+1}) + nu' v`.

use super::{KktResiduals, SqpIterate};
use crate::linalg::{gemv_t_add, max_acc};
use crate::qp::OcpQp;

/// Max of `acc` and `|v|`, propagating NaN.
#[inline]
fn amax(acc: f64, v: f64) -> f64 {
    let a = v.abs();
    // Two selects and no branch: a NaN `acc` (always `f64::NAN`) never loses `a > acc`, a NaN
    // `a` is caught by its own test.
    let max = if a > acc { a } else { acc };
    if a.is_nan() { f64::NAN } else { max }
}

/// Violation and complementarity of one row whose shifted bounds are `dl = lb - v`,
/// `du = ub - v` and whose signed multiplier is `nu`.
#[inline]
fn row(dl: f64, du: f64, nu: f64, ineq: &mut f64, comp: &mut f64) {
    // `ineq` starts at zero and is never NaN; a NaN side counts as no violation (`max_acc`
    // ignores it), so the violations need neither a floor at zero nor a NaN test.
    *ineq = max_acc(max_acc(*ineq, dl), -du);
    if nu < 0.0 {
        // Lower side: needs a finite lower bound.
        *comp = amax(*comp, if dl.is_finite() { nu * dl } else { nu });
    } else if nu > 0.0 {
        *comp = amax(*comp, if du.is_finite() { nu * du } else { nu });
    } else if nu.is_nan() {
        *comp = f64::NAN;
    }
}

/// [`row`] for every row of a block (inlined: three blocks per stage and linearisation).
#[inline(always)]
fn rows<const M: usize>(
    lb: &[f64; M],
    ub: &[f64; M],
    nu: &[f64; M],
    ineq: &mut f64,
    comp: &mut f64,
) {
    for i in 0..M {
        row(lb[i], ub[i], nu[i], ineq, comp);
    }
}

/// KKT residuals of the iterate `it` whose linearisation is `qp` (see the module documentation).
#[allow(clippy::needless_range_loop)]
pub(crate) fn residuals<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    qp: &OcpQp<N, NX, NU, NG, NGN>,
    it: &SqpIterate<N, NX, NU, NG, NGN>,
) -> KktResiduals {
    let mut stat: f64 = 0.0;
    let mut eq: f64 = 0.0;
    let mut ineq: f64 = 0.0;
    let mut comp: f64 = 0.0;
    for k in 0..N {
        let st = &qp.stages[k];
        // Stationarity in u_k; the transposed products add their terms to each entry in the
        // order of the rows, i.e. `((r + nu_u) + B_0j pi_0) + ...`.
        let mut v = [0.0; NU];
        for j in 0..NU {
            v[j] = st.r[j] + it.nu_u[k][j];
        }
        gemv_t_add(&st.B, &it.pi[k], &mut v);
        gemv_t_add(&st.D, &it.nu_g[k], &mut v);
        for &vj in &v {
            stat = amax(stat, vj);
        }
        // Stationarity in x_k (x_0 is fixed).
        if k > 0 {
            let mut v = [0.0; NX];
            for j in 0..NX {
                v[j] = st.q[j] + it.nu_x[k][j] - it.pi[k - 1][j];
            }
            gemv_t_add(&st.A, &it.pi[k], &mut v);
            gemv_t_add(&st.C, &it.nu_g[k], &mut v);
            for &vj in &v {
                stat = amax(stat, vj);
            }
            rows(&st.x_lb, &st.x_ub, &it.nu_x[k], &mut ineq, &mut comp);
        }
        for i in 0..NX {
            eq = amax(eq, st.b[i]);
        }
        rows(&st.u_lb, &st.u_ub, &it.nu_u[k], &mut ineq, &mut comp);
        rows(&st.g_lb, &st.g_ub, &it.nu_g[k], &mut ineq, &mut comp);
    }
    let t = &qp.terminal;
    let mut v = [0.0; NX];
    for j in 0..NX {
        v[j] = t.q[j] + it.nu_xn[j];
        if N > 0 {
            v[j] -= it.pi[N - 1][j];
        }
    }
    gemv_t_add(&t.C, &it.nu_gn, &mut v);
    for &vj in &v {
        stat = amax(stat, vj);
    }
    rows(&t.x_lb, &t.x_ub, &it.nu_xn, &mut ineq, &mut comp);
    rows(&t.g_lb, &t.g_ub, &it.nu_gn, &mut ineq, &mut comp);
    KktResiduals {
        stat,
        eq,
        ineq,
        comp,
    }
}
