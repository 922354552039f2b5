//! Structural sparsity of derived kernels: exactly the entries that are not identically zero,
//! and always within the dependency pattern.

use ocp_dsl::sparsity::dependency_pattern;
use ocp_dsl::{Integrator, Ocp, Softness};

fn unicycle_with_cbf() -> Ocp {
    let mut b = Ocp::builder("unicycle");
    let [px, py, th] = b.states(["px", "py", "th"]).unwrap();
    let [v, w] = b.controls(["v", "w"]).unwrap();
    let [xo, yo] = b.parameters(["xo", "yo"]).unwrap();
    b.horizon(2).unwrap().dt(0.1).unwrap();
    b.continuous_dynamics(
        &[&v * th.cos(), &v * th.sin(), w.clone()],
        Integrator::Euler { substeps: 1 },
    )
    .unwrap();
    b.stage_cost(&(v.powi(2) + w.powi(2))).unwrap();
    b.terminal_cost(&(px.powi(2) + py.powi(2))).unwrap();
    let h = ocp_dsl::cbf::obstacle_disc(&px, &py, &xo, &yo, &b.constant(0.5));
    b.cbf("pole", &h, 0.3, Softness::Hard).unwrap();
    b.build().unwrap()
}

#[test]
fn euler_unicycle_jacobian_has_the_known_pattern() {
    let ocp = unicycle_with_cbf();
    let k = ocp.kernel("dynamics_jacobian").unwrap();
    let p = k.output.pattern().unwrap();
    // x+ = px + dt v cos th, y+ = py + dt v sin th, th+ = th + dt w; columns px py th v w
    let expected = vec![
        (0, 0),
        (0, 2),
        (0, 3),
        (1, 1),
        (1, 2),
        (1, 3),
        (2, 2),
        (2, 4),
    ];
    assert_eq!(p.entries, expected);
}

#[test]
fn derived_patterns_lie_within_dependency_patterns() {
    let ocp = unicycle_with_cbf();
    let mut wrt = ocp.states().to_vec();
    wrt.extend(ocp.inputs());
    let deps = dependency_pattern(&ocp.graph(), ocp.dynamics(), &wrt);
    let jac = ocp
        .kernel("dynamics_jacobian")
        .unwrap()
        .output
        .pattern()
        .unwrap()
        .clone();
    assert!(jac.is_subset_of(&deps));
    let cons: Vec<_> = ocp.constraints().iter().map(|c| c.expr).collect();
    let deps = dependency_pattern(&ocp.graph(), &cons, &wrt);
    let jac = ocp
        .kernel("stage_constraints_jacobian")
        .unwrap()
        .output
        .pattern()
        .unwrap()
        .clone();
    assert!(jac.is_subset_of(&deps));
    // the CBF written through the dynamics depends on v (through x+) but not on w (Euler)
    assert!(jac.contains(0, 3) && !jac.contains(0, 4));
}

#[test]
fn hessian_pattern_is_the_lower_triangle_of_a_symmetric_pattern() {
    let ocp = unicycle_with_cbf();
    let p = ocp
        .kernel("stage_hessian_lagrangian")
        .unwrap()
        .output
        .pattern()
        .unwrap()
        .clone();
    assert!(p.entries.iter().all(|&(r, c)| r >= c));
    // v^2 + w^2 gives both diagonal input entries; no (w, v) coupling exists.
    assert!(p.contains(3, 3) && p.contains(4, 4) && !p.contains(4, 3));
}

#[test]
fn content_hash_is_reproducible_and_sensitive() {
    let a = unicycle_with_cbf().content_hash();
    let b = unicycle_with_cbf().content_hash();
    assert_eq!(a, b);
    let mut builder = Ocp::builder("unicycle");
    let [x] = builder.states(["px"]).unwrap();
    builder.horizon(2).unwrap().dt(0.1).unwrap();
    builder.discrete_dynamics(std::slice::from_ref(&x)).unwrap();
    assert_ne!(builder.build().unwrap().content_hash(), a);
}
