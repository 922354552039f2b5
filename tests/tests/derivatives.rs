//! Every generated kernel of every trolley problem equals the interpreter at random points, and
//! every generated derivative matches central finite differences of the interpreter.

#[path = "../../generated/defs/trolley.rs"]
#[allow(dead_code)]
mod trolley;

use integration_tests::{Point, SplitMix, call_interpreted, check_generated_equals_interpreted};
use ocp_dsl::{Kernel, Ocp};
use runtime::{
    KernelError, OcpProblem, StageLinearization, stage_linearization_by_parts,
    stage_values_by_parts,
};

const POINTS: usize = 100;

fn random_point(rng: &mut SplitMix, ocp: &Ocp) -> Point {
    let x = vec![
        rng.uniform(-3.0, 8.0),
        rng.uniform(-3.0, 8.0),
        rng.uniform(-3.2, 3.2),
    ];
    let mut u = vec![rng.uniform(-0.3, 1.0), rng.uniform(-1.0, 1.0)];
    u.extend((0..ocp.n_slacks()).map(|_| rng.uniform(-1.0, 1.0)));
    let mut p = vec![
        rng.uniform(-3.0, 8.0),
        rng.uniform(-3.0, 8.0),
        rng.uniform(-3.2, 3.2),
    ];
    for i in 0..trolley::OBSTACLES {
        if i % 2 == 0 {
            p.extend([
                rng.uniform(-3.0, 8.0),
                rng.uniform(-3.0, 8.0),
                rng.uniform(0.3, 0.8),
            ]);
        } else {
            p.extend([1000.0, 1000.0, 0.1]);
        }
    }
    while p.len() < ocp.parameters().len() {
        p.push(rng.uniform(-3.0, 8.0));
    }
    Point {
        x,
        u,
        p,
        lam_dynamics: (0..ocp.states().len())
            .map(|_| rng.uniform(-2.0, 2.0))
            .collect(),
        lam_constraints: (0..ocp.constraints().len())
            .map(|_| rng.uniform(0.0, 2.0))
            .collect(),
        lam_terminal: Vec::new(),
        sigma: rng.uniform(0.5, 2.0),
    }
}

/// Dense `rows x cols` matrix from a sparse kernel's values.
fn dense(k: &Kernel, values: &[f64]) -> Vec<Vec<f64>> {
    let p = k.output.pattern().unwrap();
    let mut m = vec![vec![0.0; p.ncols]; p.nrows];
    for (&(r, c), &v) in p.entries.iter().zip(values) {
        m[r][c] = v;
    }
    m
}

/// Central differences of `f` with respect to the stage variables `[x; u]` (or `x` alone), with
/// the noise floor of each entry: the rounding error of `f` divided by the step.
struct Differences {
    values: Vec<Vec<f64>>,
    noise: Vec<Vec<f64>>,
}

fn central_differences(pt: &Point, ncols: usize, f: impl Fn(&Point) -> Vec<f64>) -> Differences {
    let nx = pt.x.len();
    let columns: Vec<(Vec<f64>, Vec<f64>)> = (0..ncols)
        .map(|c| {
            let shifted = |delta: f64| {
                let mut q = Point {
                    x: pt.x.clone(),
                    u: pt.u.clone(),
                    p: pt.p.clone(),
                    lam_dynamics: pt.lam_dynamics.clone(),
                    lam_constraints: pt.lam_constraints.clone(),
                    lam_terminal: pt.lam_terminal.clone(),
                    sigma: pt.sigma,
                };
                if c < nx {
                    q.x[c] += delta
                } else {
                    q.u[c - nx] += delta
                }
                f(&q)
            };
            let z = if c < nx { pt.x[c] } else { pt.u[c - nx] };
            let h = 1e-5 * z.abs().max(1.0);
            let (plus, minus) = (shifted(h), shifted(-h));
            plus.iter()
                .zip(&minus)
                .map(|(a, b)| {
                    (
                        (a - b) / (2.0 * h),
                        8.0 * f64::EPSILON * a.abs().max(b.abs()) / h,
                    )
                })
                .unzip()
        })
        .collect();
    let rows = columns.first().map_or(0, |c| c.0.len());
    Differences {
        values: (0..rows)
            .map(|r| columns.iter().map(|col| col.0[r]).collect())
            .collect(),
        noise: (0..rows)
            .map(|r| columns.iter().map(|col| col.1[r]).collect())
            .collect(),
    }
}

/// Exact derivatives agree with central differences to 1e-6 relative, above the differences'
/// own rounding noise.
#[track_caller]
fn assert_fd(problem: &str, what: &str, exact: &[Vec<f64>], fd: &Differences) {
    for (r, er) in exact.iter().enumerate() {
        for (c, &e) in er.iter().enumerate() {
            let (f, noise) = (fd.values[r][c], fd.noise[r][c]);
            let tol = 1e-6 * e.abs().max(f.abs()).max(1.0) + noise;
            assert!(
                (e - f).abs() <= tol,
                "{problem}: {what}[{r}][{c}] = {e}, finite differences {f} (noise {noise:e})"
            );
        }
    }
}

/// The gradient of the stage Lagrangian `sigma l + lam_F' F + lam_g' g` with respect to `[x; u]`,
/// assembled from interpreted first-derivative kernels.
fn lagrangian_gradient(ocp: &Ocp, pt: &Point, terminal: bool) -> Vec<f64> {
    let (grad, jacs): (&str, Vec<(&str, &[f64])>) = if terminal {
        ("terminal_cost_gradient", vec![])
    } else {
        (
            "stage_cost_gradient",
            vec![
                ("dynamics_jacobian", &pt.lam_dynamics[..]),
                ("stage_constraints_jacobian", &pt.lam_constraints[..]),
            ],
        )
    };
    let k = ocp.kernel(grad).unwrap();
    let g = dense(k, &call_interpreted(ocp, grad, pt));
    let mut out: Vec<f64> = g.iter().map(|row| pt.sigma * row[0]).collect();
    for (name, lam) in jacs {
        let k = ocp.kernel(name).unwrap();
        let j = dense(k, &call_interpreted(ocp, name, pt));
        for (r, row) in j.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                out[c] += lam[r] * v;
            }
        }
    }
    out
}

/// The fused `stage_linearization` writes what the separate generated kernels write, where
/// [`StageLinearization`] says the solver reads it; a short output is an error.
fn assert_linearization_is_the_separate_kernels<P: OcpProblem>(pt: &Point) {
    let len = StageLinearization::of::<P>().len();
    let (x, u, p) = (&pt.x[..], &pt.u[..], &pt.p[..]);
    let (lam_f, lam_g) = (&pt.lam_dynamics[..], &pt.lam_constraints[..]);
    let mut fused = vec![f64::NAN; len];
    P::stage_linearization(x, u, p, lam_f, lam_g, pt.sigma, &mut fused).unwrap();
    let mut parts = vec![f64::NAN; len];
    stage_linearization_by_parts::<P>(x, u, p, lam_f, lam_g, pt.sigma, &mut parts).unwrap();
    for (i, (f, s)) in fused.iter().zip(&parts).enumerate() {
        let close = (f - s).abs() <= 1e-12 * (1.0 + s.abs());
        assert!(
            close,
            "{}: stage_linearization[{i}] {f}, by parts {s}",
            P::NAME
        );
    }
    for wrong in [len - 1, len + 1] {
        let mut out = vec![0.0; wrong];
        let err = P::stage_linearization(x, u, p, lam_f, lam_g, pt.sigma, &mut out).unwrap_err();
        assert!(matches!(
            err,
            KernelError::Dimension {
                argument: "out",
                ..
            }
        ));
        let err = stage_linearization_by_parts::<P>(x, u, p, lam_f, lam_g, pt.sigma, &mut out)
            .unwrap_err();
        assert!(matches!(
            err,
            KernelError::Dimension {
                argument: "out",
                ..
            }
        ));
    }
}

/// The fused `stage_values` writes, to the last bit, what the separate generated kernels write
/// (the line search relies on it: its iterates must not depend on the fusion); a short output
/// is an error.
fn assert_values_are_the_separate_kernels<P: OcpProblem>(pt: &Point) {
    let len = P::NX + 1 + P::NG;
    let (x, u, p) = (&pt.x[..], &pt.u[..], &pt.p[..]);
    let mut fused = vec![f64::NAN; len];
    P::stage_values(x, u, p, &mut fused).unwrap();
    let mut parts = vec![f64::NAN; len];
    stage_values_by_parts::<P>(x, u, p, &mut parts).unwrap();
    for (i, (f, s)) in fused.iter().zip(&parts).enumerate() {
        assert_eq!(
            f.to_bits(),
            s.to_bits(),
            "{}: stage_values[{i}] {f}, by parts {s}",
            P::NAME
        );
    }
    for wrong in [len - 1, len + 1] {
        let mut out = vec![0.0; wrong];
        for err in [
            P::stage_values(x, u, p, &mut out).unwrap_err(),
            stage_values_by_parts::<P>(x, u, p, &mut out).unwrap_err(),
        ] {
            assert!(matches!(
                err,
                KernelError::Dimension {
                    argument: "out",
                    ..
                }
            ));
        }
    }
}

fn check_problem<P: OcpProblem>(ocp: &Ocp, seed: u64) {
    assert_eq!(P::NAME, ocp.name());
    assert_eq!(
        (P::NX, P::NU, P::NP, P::N),
        (
            ocp.states().len(),
            ocp.inputs().len(),
            ocp.parameters().len(),
            ocp.horizon()
        )
    );
    let mut rng = SplitMix::new(seed);
    let mut worst = 0.0f64;
    let nxu = P::NX + P::NU;
    for _ in 0..POINTS {
        let pt = random_point(&mut rng, ocp);
        worst = worst.max(check_generated_equals_interpreted::<P>(ocp, &pt));
        assert_linearization_is_the_separate_kernels::<P>(&pt);
        assert_values_are_the_separate_kernels::<P>(&pt);
        // first derivatives against differences of values
        for (jac, value, ncols) in [
            ("dynamics_jacobian", "dynamics", nxu),
            ("stage_cost_gradient", "stage_cost", nxu),
            ("stage_constraints_jacobian", "stage_constraints", nxu),
            ("terminal_cost_gradient", "terminal_cost", P::NX),
        ] {
            let k = ocp.kernel(jac).unwrap();
            let mut exact = dense(k, &call_interpreted(ocp, jac, &pt));
            if k.output.pattern().unwrap().ncols == 1 {
                exact = vec![exact.iter().map(|r| r[0]).collect()];
            }
            let fd = central_differences(&pt, ncols, |q| call_interpreted(ocp, value, q));
            assert_fd(ocp.name(), jac, &exact, &fd);
        }
        // Hessians of the Lagrangian against differences of its gradient
        for (hess, terminal, n) in [
            ("stage_hessian_lagrangian", false, nxu),
            ("terminal_hessian_lagrangian", true, P::NX),
        ] {
            let k = ocp.kernel(hess).unwrap();
            let lower = dense(k, &call_interpreted(ocp, hess, &pt));
            let full: Vec<Vec<f64>> = (0..n)
                .map(|r| {
                    (0..n)
                        .map(|c| if r >= c { lower[r][c] } else { lower[c][r] })
                        .collect()
                })
                .collect();
            let fd = central_differences(&pt, n, |q| lagrangian_gradient(ocp, q, terminal));
            assert_fd(ocp.name(), hess, &full, &fd);
        }
    }
    eprintln!(
        "{}: worst relative difference generated vs interpreted {worst:e}",
        ocp.name()
    );
}

#[test]
fn approach_kernels_match_interpreter_and_finite_differences() {
    check_problem::<generated::Approach>(
        &trolley::problem(trolley::Stage::Approach, 40).unwrap(),
        1,
    );
}

#[test]
fn dock_kernels_match_interpreter_and_finite_differences() {
    check_problem::<generated::Dock>(&trolley::problem(trolley::Stage::Dock, 40).unwrap(), 2);
}

#[test]
fn approach_n20_kernels_match_interpreter_and_finite_differences() {
    check_problem::<generated::ApproachN20>(
        &trolley::problem(trolley::Stage::Approach, 20).unwrap(),
        3,
    );
}

#[test]
fn dock_n20_kernels_match_interpreter_and_finite_differences() {
    check_problem::<generated::DockN20>(&trolley::problem(trolley::Stage::Dock, 20).unwrap(), 4);
}

#[test]
fn dock_distance_kernels_match_interpreter_and_finite_differences() {
    check_problem::<generated::DockDist>(
        &trolley::variant(trolley::Stage::Dock, 40, trolley::Safety::Distance).unwrap(),
        5,
    );
}

#[test]
fn wrong_slice_length_is_an_error_not_a_panic() {
    let x = [0.0; 3];
    let u = [0.0; 3];
    let p = [0.0; 29];
    let mut out = [0.0; 3];
    let err = generated::Dock::dynamics(&x[..2], &u, &p, &mut out).unwrap_err();
    assert_eq!(
        err,
        KernelError::Dimension {
            argument: "x",
            expected: 3,
            got: 2
        }
    );
    let err = generated::Dock::dynamics(&x, &u, &p, &mut out[..1]).unwrap_err();
    assert_eq!(
        err,
        KernelError::Dimension {
            argument: "out",
            expected: 3,
            got: 1
        }
    );
    assert!(generated::Dock::stage_cost(&x, &u, &p[..3]).is_err());
}
