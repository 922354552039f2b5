//! One yardstick for every solver: the objective and constraint violation of a sequence of
//! stage inputs, by forward simulation with the generated kernels (exact RK4 model).
//!
//! Inputs may omit the trailing slacks (OpEn's formulation has none): a missing slack of a
//! constraint that is not an obstacle CBF is set to its optimal value `min(0, g - g_lb)`, the
//! value that eliminates it (the constraint is linear in its slack with coefficient -1).

use runtime::OcpProblem;

/// Objective and violation of one input sequence.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Evaluation {
    /// Objective `sum l(x_k, u_k) + l_N(x_N)`.
    pub objective: f64,
    /// Largest violation of input bounds, stage constraints and state bounds.
    pub max_violation: f64,
}

fn violation(v: f64, lb: f64, ub: f64) -> f64 {
    if v.is_nan() {
        return f64::INFINITY;
    }
    (lb - v).max(v - ub).max(0.0)
}

/// Evaluates `inputs` (one per stage, at least the controls) from `x0` with parameters `p`.
/// A kernel error, a missing stage or a NaN gives an infinite violation.
pub fn evaluate<P: OcpProblem>(x0: &[f64], p: &[f64], inputs: &[Vec<f64>]) -> Evaluation {
    let bad = Evaluation {
        objective: f64::NAN,
        max_violation: f64::INFINITY,
    };
    if inputs.len() != P::N || x0.len() != P::NX {
        return bad;
    }
    let nc = P::NU - P::NS;
    let mut x = x0.to_vec();
    let mut next = vec![0.0; P::NX];
    let mut g = vec![0.0; P::NG];
    let mut objective = 0.0;
    let mut worst: f64 = 0.0;
    for u_in in inputs {
        if u_in.len() < nc {
            return bad;
        }
        let mut u = vec![0.0; P::NU];
        let given = u_in.len().min(P::NU);
        u[..given].copy_from_slice(&u_in[..given]);
        if given < P::NU {
            // eliminate missing slacks at their optimum
            if P::stage_constraints(&x, &u, p, &mut g).is_err() {
                return bad;
            }
            let free: Vec<usize> = (0..P::NG)
                .filter(|&j| !P::STAGE_CONSTRAINT_NAMES[j].starts_with("obstacle"))
                .collect();
            for (s, &j) in (given..P::NU).zip(&free) {
                u[s] = (g[j] - P::G_LB[j]).min(0.0);
            }
        }
        for (i, &v) in u.iter().enumerate().take(nc) {
            worst = worst.max(violation(v, P::U_LB[i], P::U_UB[i]));
        }
        if P::stage_constraints(&x, &u, p, &mut g).is_err() {
            return bad;
        }
        for (j, &v) in g.iter().enumerate() {
            worst = worst.max(violation(v, P::G_LB[j], P::G_UB[j]));
        }
        match P::stage_cost(&x, &u, p) {
            Ok(c) => objective += c,
            Err(_) => return bad,
        }
        if P::dynamics(&x, &u, p, &mut next).is_err() {
            return bad;
        }
        std::mem::swap(&mut x, &mut next);
        for (i, &v) in x.iter().enumerate() {
            worst = worst.max(violation(v, P::X_LB[i], P::X_UB[i]));
        }
    }
    match P::terminal_cost(&x, p) {
        Ok(c) => objective += c,
        Err(_) => return bad,
    }
    if !objective.is_finite() {
        worst = f64::INFINITY;
    }
    Evaluation {
        objective,
        max_violation: worst,
    }
}

/// The state after one stage from `x0` with input `u` (the exact model), or `None` on a kernel
/// error.
pub fn step<P: OcpProblem>(x0: &[f64], u: &[f64], p: &[f64]) -> Option<Vec<f64>> {
    let mut out = vec![0.0; P::NX];
    P::dynamics(x0, u, p, &mut out).ok()?;
    Some(out)
}
