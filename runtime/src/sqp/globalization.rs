//! Globalisation: the l1 exact penalty merit function and its backtracking line search.
//!
//! ```text
//! phi(z) = f(z) + rho ( sum_k |F(x_k, u_k) - x_{k+1}|_1 + sum |max(lb - v, v - ub, 0)|_1 )
//! ```
//!
//! With `d` the QP step (which satisfies the linearised constraints) the directional derivative
//! is `D = grad f' d - rho * viol(z)`; a step `alpha` is accepted when
//! `phi(z + alpha d) <= phi(z) + eta alpha D` (Armijo). The penalty `rho` only grows within a
//! solve: `rho >= penalty_factor * |lambda_QP|_inf + penalty_offset` makes `D < 0` for a convex QP.

use crate::OcpProblem;

use super::{KERNEL_CAPACITY, SqpStatus};

/// Objective and l1 constraint violation of a trajectory.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MeritTerms {
    /// `f(z)`.
    pub objective: f64,
    /// l1 norm of the dynamics defects and of the bound and constraint violations.
    pub violation: f64,
}

impl MeritTerms {
    /// `f + rho * violation`.
    #[must_use]
    pub fn merit(&self, rho: f64) -> f64 {
        self.objective + rho * self.violation
    }
}

#[inline]
fn violation_l1(v: &[f64], lb: &[f64], ub: &[f64]) -> f64 {
    let mut acc = 0.0;
    for ((v, l), u) in v.iter().zip(lb).zip(ub) {
        acc += (l - v).max(0.0) + (v - u).max(0.0);
    }
    acc
}

/// Evaluates the objective and the l1 violation of the trajectory `x` (`x[0]` = `x_0`), `x_n`,
/// `u` with parameters `p`. Non-finite values give [`SqpStatus::NonFinite`].
pub(crate) fn merit_terms<
    P: OcpProblem,
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    x: &[[f64; NX]; N],
    x_n: &[f64; NX],
    u: &[[f64; NU]; N],
    p: &[f64],
    scratch: &mut [f64; KERNEL_CAPACITY],
) -> Result<MeritTerms, SqpStatus> {
    let mut objective = 0.0;
    let mut violation = 0.0;
    let kernel = |_| SqpStatus::InvalidInput;
    for k in 0..N {
        let xk = &x[k];
        let next = x.get(k + 1).unwrap_or(x_n);
        objective += P::stage_cost(xk, &u[k], p).map_err(kernel)?;
        let mut f = [0.0; NX];
        P::dynamics(xk, &u[k], p, &mut f).map_err(kernel)?;
        for i in 0..NX {
            violation += (f[i] - next[i]).abs();
        }
        let g = scratch.get_mut(..NG).ok_or(SqpStatus::InvalidInput)?;
        P::stage_constraints(xk, &u[k], p, g).map_err(kernel)?;
        violation += violation_l1(g, P::G_LB, P::G_UB);
        violation += violation_l1(&u[k], P::U_LB, P::U_UB);
        if k > 0 {
            violation += violation_l1(xk, P::X_LB, P::X_UB);
        }
    }
    objective += P::terminal_cost(x_n, p).map_err(kernel)?;
    violation += violation_l1(x_n, P::X_LB, P::X_UB);
    let g = scratch.get_mut(..NGN).ok_or(SqpStatus::InvalidInput)?;
    P::terminal_constraints(x_n, p, g).map_err(kernel)?;
    violation += violation_l1(g, P::G_TERMINAL_LB, P::G_TERMINAL_UB);
    if objective.is_finite() && violation.is_finite() {
        Ok(MeritTerms {
            objective,
            violation,
        })
    } else {
        Err(SqpStatus::NonFinite)
    }
}
