//! Shared pieces of the cross-crate tests (`tests/tests/`): random problems and points, the
//! two ways of evaluating a kernel (generated code through `runtime::OcpProblem`, and the
//! interpreter), and tolerance checks. The trolley problem definition itself is
//! `generated/defs/trolley.rs`.

pub mod random_problem;

use ocp_dsl::Ocp;
pub use random_problem::SplitMix;
use runtime::{KernelError, OcpProblem};

/// `|a - b| / max(|a|, |b|)`, and 0 when both are 0.
pub fn relative_difference(a: f64, b: f64) -> f64 {
    let scale = a.abs().max(b.abs());
    if scale == 0.0 {
        0.0
    } else {
        (a - b).abs() / scale
    }
}

/// Where a kernel is evaluated: state, stage input, parameters and multipliers.
#[derive(Clone, Debug)]
pub struct Point {
    /// State.
    pub x: Vec<f64>,
    /// Stage input (controls, then slacks).
    pub u: Vec<f64>,
    /// Parameters.
    pub p: Vec<f64>,
    /// Multipliers of the dynamics.
    pub lam_dynamics: Vec<f64>,
    /// Multipliers of the stage constraints.
    pub lam_constraints: Vec<f64>,
    /// Multipliers of the terminal constraints.
    pub lam_terminal: Vec<f64>,
    /// Cost scale of the Lagrangian.
    pub sigma: f64,
}

/// Calls the generated kernel `name` through the `OcpProblem` boundary.
pub fn call_generated<P: OcpProblem>(
    name: &str,
    pt: &Point,
    len: usize,
) -> Result<Vec<f64>, KernelError> {
    let mut out = vec![0.0; len];
    let (x, u, p) = (&pt.x[..], &pt.u[..], &pt.p[..]);
    match name {
        "dynamics" => P::dynamics(x, u, p, &mut out)?,
        "dynamics_jacobian" => P::dynamics_jacobian(x, u, p, &mut out)?,
        "stage_cost" => out[0] = P::stage_cost(x, u, p)?,
        "stage_cost_gradient" => P::stage_cost_gradient(x, u, p, &mut out)?,
        "terminal_cost" => out[0] = P::terminal_cost(x, p)?,
        "terminal_cost_gradient" => P::terminal_cost_gradient(x, p, &mut out)?,
        "stage_constraints" => P::stage_constraints(x, u, p, &mut out)?,
        "stage_constraints_jacobian" => P::stage_constraints_jacobian(x, u, p, &mut out)?,
        "terminal_constraints" => P::terminal_constraints(x, p, &mut out)?,
        "terminal_constraints_jacobian" => P::terminal_constraints_jacobian(x, p, &mut out)?,
        "stage_hessian_lagrangian" => P::stage_hessian_lagrangian(
            x,
            u,
            p,
            &pt.lam_dynamics,
            &pt.lam_constraints,
            pt.sigma,
            &mut out,
        )?,
        "stage_linearization" => P::stage_linearization(
            x,
            u,
            p,
            &pt.lam_dynamics,
            &pt.lam_constraints,
            pt.sigma,
            &mut out,
        )?,
        "stage_values" => P::stage_values(x, u, p, &mut out)?,
        "terminal_hessian_lagrangian" => {
            P::terminal_hessian_lagrangian(x, p, &pt.lam_terminal, pt.sigma, &mut out)?
        }
        other => panic!("kernel `{other}` has no generated counterpart in this test"),
    }
    Ok(out)
}

/// Evaluates kernel `name` of `ocp` with the interpreter.
pub fn call_interpreted(ocp: &Ocp, name: &str, pt: &Point) -> Vec<f64> {
    let k = ocp.kernel(name).unwrap();
    let args: Vec<&[f64]> = k
        .args
        .iter()
        .map(|a| match a.name {
            "x" => &pt.x[..],
            "u" => &pt.u[..],
            "p" => &pt.p[..],
            "lam_dynamics" => &pt.lam_dynamics[..],
            "lam_constraints" if name.starts_with("terminal") => &pt.lam_terminal[..],
            "lam_constraints" => &pt.lam_constraints[..],
            other => panic!("unexpected argument {other}"),
        })
        .collect();
    let scalars: Vec<f64> = k.scalars.iter().map(|_| pt.sigma).collect();
    k.evaluate(ocp, &args, &scalars).unwrap()
}

/// Checks that every generated kernel of `P` equals the interpreter on `ocp` at `pt`
/// (relative 1e-12); returns the worst relative difference seen.
pub fn check_generated_equals_interpreted<P: OcpProblem>(ocp: &Ocp, pt: &Point) -> f64 {
    let mut worst = 0.0f64;
    for k in ocp.kernels() {
        let want = call_interpreted(ocp, k.name, pt);
        let got = call_generated::<P>(k.name, pt, k.output_len()).unwrap();
        assert_eq!(want.len(), got.len(), "{}: {}", ocp.name(), k.name);
        for (i, (&w, &g)) in want.iter().zip(&got).enumerate() {
            let d = relative_difference(w, g);
            worst = worst.max(d);
            assert!(
                d <= 1e-12,
                "{}: {}[{i}] generated {g}, interpreted {w}",
                ocp.name(),
                k.name
            );
        }
    }
    worst
}
