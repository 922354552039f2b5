//! Globalisation: the l1 exact penalty merit function and the filter of the line searches.
//!
//! ```text
//! phi(z) = f(z) + rho ( sum_k |F(x_k, u_k) - x_{k+1}|_1 + sum |max(lb - v, v - ub, 0)|_1 )
//! ```
//!
//! With `d` the QP step (which satisfies the linearised constraints) the directional derivative
//! is `D = grad f' d - rho * viol(z)`; a step `alpha` is accepted when
//! `phi(z + alpha d) <= phi(z) + eta alpha D` (Armijo). The penalty `rho` only grows within a
//! solve: `rho >= penalty_factor * |lambda_QP|_inf + penalty_offset` makes `D < 0` for a convex QP.
//!
//! The filter (`Filter`, internal to this module) judges the same two terms, violation `theta` and
//! objective `f`, without a penalty (Waechter & Biegler 2006, section 2.3, with IPOPT's constants).
//! A trial point is acceptable when no filter entry `(theta_j, f_j)` dominates it
//! (`theta < theta_j` or `f < f_j`) and `theta <= theta_max`. It must also improve on the current
//! iterate: where the step is a descent direction of `f` that dominates the violation
//! (`grad f' d < 0` and `alpha (-grad f' d)^s_f > delta theta^s_theta`) and the iterate is nearly
//! feasible (`theta <= theta_min`), by Armijo on `f` alone; otherwise by
//! `theta' <= (1 - g_theta) theta` or `f' <= f - g_f theta`. Iterates accepted by the second rule
//! enter the filter, with the margins `((1 - g_theta) theta, f - g_f theta)`.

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
        // `F`, `l` and `g` in one kernel call.
        let out = scratch
            .get_mut(..NX + 1 + NG)
            .ok_or(SqpStatus::InvalidInput)?;
        P::stage_values(xk, &u[k], p, out).map_err(kernel)?;
        let (f, rest) = out.split_at(NX);
        let (cost, g) = rest.split_at(1);
        objective += cost[0];
        for i in 0..NX {
            violation += (f[i] - next[i]).abs();
        }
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

/// Number of entries the filter of [`super::Globalization::FilterLineSearch`] keeps; when it is
/// full, the entry with the largest violation (the least restrictive at small violations) gives
/// way.
pub const FILTER_CAPACITY: usize = 32;

/// Margin on the violation of filter entries and of the sufficient decrease.
const GAMMA_THETA: f64 = 1e-5;
/// Margin on the objective of filter entries and of the sufficient decrease.
const GAMMA_F: f64 = 1e-5;
/// Switching condition `alpha (-grad f' d)^S_F > DELTA theta^S_THETA`.
const SWITCH_DELTA: f64 = 1.0;
/// See [`SWITCH_DELTA`].
const SWITCH_S_THETA: f64 = 1.1;
/// See [`SWITCH_DELTA`].
const SWITCH_S_F: f64 = 2.3;
/// `theta_max = THETA_MAX_FACTOR max(1, theta_0)` with `theta_0` the first iterate's violation.
const THETA_MAX_FACTOR: f64 = 1e4;
/// `theta_min = THETA_MIN_FACTOR max(1, theta_0)`.
const THETA_MIN_FACTOR: f64 = 1e-4;

/// How a trial point satisfied the filter line search.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum FilterStep {
    /// Armijo decrease of the objective along a descent direction (the filter is unchanged).
    Objective,
    /// Sufficient decrease of the violation or of the objective (the current iterate enters
    /// the filter).
    Either,
}

/// The filter of one solve: `(violation, objective)` pairs that later iterates must not be
/// dominated by, with the bounds `theta_max`, `theta_min` fixed by the first iterate.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Filter {
    entries: [MeritTerms; FILTER_CAPACITY],
    len: usize,
    theta_max: f64,
    theta_min: f64,
}

impl Filter {
    /// An empty filter.
    pub(crate) const fn new() -> Self {
        Self {
            entries: [MeritTerms {
                objective: 0.0,
                violation: 0.0,
            }; FILTER_CAPACITY],
            len: 0,
            theta_max: f64::NAN,
            theta_min: f64::NAN,
        }
    }

    /// Empties the filter; the next [`Filter::judge`] fixes the violation bounds anew.
    pub(crate) fn clear(&mut self) {
        *self = Self::new();
    }

    /// Whether `trial`, reached with step length `alpha` from `current` along a step with
    /// objective slope `grad_d`, is acceptable, and by which rule (`None`: rejected).
    pub(crate) fn judge(
        &mut self,
        current: &MeritTerms,
        trial: &MeritTerms,
        alpha: f64,
        grad_d: f64,
        armijo: f64,
    ) -> Option<FilterStep> {
        if self.theta_max.is_nan() {
            let scale = current.violation.max(1.0);
            self.theta_max = THETA_MAX_FACTOR * scale;
            self.theta_min = THETA_MIN_FACTOR * scale;
        }
        let dominated = self.entries[..self.len]
            .iter()
            .any(|e| trial.violation >= e.violation && trial.objective >= e.objective);
        if dominated || trial.violation > self.theta_max {
            return None;
        }
        let theta = current.violation;
        let switching = grad_d < 0.0
            && alpha * libm::pow(-grad_d, SWITCH_S_F)
                > SWITCH_DELTA * libm::pow(theta, SWITCH_S_THETA);
        if switching && theta <= self.theta_min {
            let allowed = current.objective + armijo * alpha * grad_d;
            // Rounding: accept an objective change within a relative 1e-12.
            let rounding = 1e-12 * current.objective.abs().max(1.0);
            return (trial.objective <= allowed + rounding).then_some(FilterStep::Objective);
        }
        let better = trial.violation <= (1.0 - GAMMA_THETA) * theta
            || trial.objective <= current.objective - GAMMA_F * theta;
        better.then_some(FilterStep::Either)
    }

    /// Adds the iterate `current` (with the margins) and drops the entries it dominates.
    pub(crate) fn add(&mut self, current: &MeritTerms) {
        let entry = MeritTerms {
            objective: current.objective - GAMMA_F * current.violation,
            violation: (1.0 - GAMMA_THETA) * current.violation,
        };
        let mut kept = 0;
        for i in 0..self.len {
            let e = self.entries[i];
            if !(e.violation >= entry.violation && e.objective >= entry.objective) {
                self.entries[kept] = e;
                kept += 1;
            }
        }
        self.len = kept;
        if self.len == FILTER_CAPACITY {
            let mut widest = 0;
            for i in 1..self.len {
                if self.entries[i].violation > self.entries[widest].violation {
                    widest = i;
                }
            }
            self.entries[widest] = entry;
        } else {
            self.entries[self.len] = entry;
            self.len += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{FILTER_CAPACITY, Filter, FilterStep, MeritTerms};

    fn terms(violation: f64, objective: f64) -> MeritTerms {
        MeritTerms {
            objective,
            violation,
        }
    }

    #[test]
    fn a_point_dominated_by_a_filter_entry_is_rejected() {
        let mut filter = Filter::new();
        filter.add(&terms(1.0, 10.0));
        let current = terms(0.5, 12.0);
        // Worse in both than the entry (1, 10): rejected although it improves on `current`.
        assert_eq!(
            filter.judge(&current, &terms(1.2, 11.0), 1.0, 0.0, 1e-4),
            None
        );
        // Lower violation than the entry: accepted, by the violation rule.
        assert_eq!(
            filter.judge(&current, &terms(0.2, 11.0), 1.0, 0.0, 1e-4),
            Some(FilterStep::Either)
        );
        // Raises the violation but lowers the objective below the entry's: accepted.
        assert_eq!(
            filter.judge(&current, &terms(0.9, 9.0), 1.0, 0.0, 1e-4),
            Some(FilterStep::Either)
        );
        // Neither smaller violation nor smaller objective than `current`: rejected.
        assert_eq!(
            filter.judge(&current, &terms(0.6, 12.5), 1.0, 0.0, 1e-4),
            None
        );
    }

    #[test]
    fn a_nearly_feasible_descent_step_needs_armijo_decrease_of_the_objective() {
        let mut filter = Filter::new();
        let current = terms(0.0, 5.0);
        // Slope -1, full step: Armijo asks for f <= 5 - 1e-4.
        assert_eq!(
            filter.judge(&current, &terms(1e-9, 4.9), 1.0, -1.0, 1e-4),
            Some(FilterStep::Objective)
        );
        assert_eq!(
            filter.judge(&current, &terms(1e-9, 5.0), 1.0, -1.0, 1e-4),
            None
        );
    }

    #[test]
    fn the_violation_bound_comes_from_the_first_iterate() {
        let mut filter = Filter::new();
        let current = terms(2.0, 5.0);
        assert!(
            filter
                .judge(&current, &terms(1.0, 5.0), 1.0, 0.0, 1e-4)
                .is_some()
        );
        // theta_max = 1e4 * 2: a trial beyond it is rejected whatever its objective.
        assert_eq!(
            filter.judge(&current, &terms(2.1e4, -1e9), 1.0, 0.0, 1e-4),
            None
        );
        filter.clear();
        assert!(
            filter
                .judge(&terms(3e4, 5.0), &terms(2.1e4, 5.0), 1.0, 0.0, 1e-4)
                .is_some()
        );
    }

    #[test]
    fn entries_dominated_by_a_new_one_leave_and_a_full_filter_stays_bounded() {
        let mut filter = Filter::new();
        filter.add(&terms(1.0, 10.0));
        filter.add(&terms(2.0, 11.0));
        assert_eq!(filter.len, 2);
        // Dominates both (with its margins): they leave.
        filter.add(&terms(0.5, 9.0));
        assert_eq!(filter.len, 1);
        for i in 0..2 * FILTER_CAPACITY {
            // A Pareto front: each entry trades violation for objective.
            let v = 0.4 / (1.0 + i as f64);
            filter.add(&terms(v, 9.0 + i as f64));
        }
        assert_eq!(filter.len, FILTER_CAPACITY);
        // The newest entry is kept.
        let newest = 0.4 / (2.0 * FILTER_CAPACITY as f64);
        assert!(
            filter.entries[..filter.len]
                .iter()
                .any(|e| (e.violation - (1.0 - 1e-5) * newest).abs() < 1e-12)
        );
    }
}
