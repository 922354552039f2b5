//! The DAG: hash-consing, constant folding and the trivial identities, the node budget of long
//! chains, and the interpreter on hand-checked values.

use ocp_dsl::eval::evaluate;
use ocp_dsl::{Expr, Integrator, discretize};

fn vars() -> (ocp_dsl::SharedGraph, Expr, Expr) {
    let g = Expr::new_graph("t");
    let x = Expr::symbol(&g, "x").unwrap();
    let y = Expr::symbol(&g, "y").unwrap();
    (g, x, y)
}

#[test]
fn equal_subexpressions_are_one_node() {
    let (g, x, y) = vars();
    let a = (&x * &y).sin();
    let before = g.borrow().len();
    let b = (&x * &y).sin();
    assert_eq!(a.id(), b.id());
    assert_eq!(g.borrow().len(), before);
    // commutative operands are put in canonical order
    assert_eq!((&x + &y).id(), (&y + &x).id());
    assert_eq!((&x * &y).id(), (&y * &x).id());
    assert_ne!((&x - &y).id(), (&y - &x).id());
}

#[test]
fn trivial_identities_simplify() {
    let (_, x, y) = vars();
    assert_eq!((&x + 0.0).id(), x.id());
    assert_eq!((0.0 + &x).id(), x.id());
    assert_eq!((&x - 0.0).id(), x.id());
    assert_eq!((&x * 1.0).id(), x.id());
    assert_eq!((1.0 * &x).id(), x.id());
    assert_eq!((&x / 1.0).id(), x.id());
    assert_eq!((&x * 0.0).as_const(), Some(0.0));
    assert_eq!((0.0 / &x).as_const(), Some(0.0));
    assert_eq!((-(-&x)).id(), x.id());
    assert_eq!((&x - &x).as_const(), Some(0.0));
    assert_eq!((&x + (-&y)).id(), (&x - &y).id());
    assert_eq!((-(&x - &y)).id(), (&y - &x).id());
    assert_eq!((&x * &x).id(), x.powi(2).id());
    assert_eq!(x.powi(1).id(), x.id());
    assert_eq!(x.powi(0).as_const(), Some(1.0));
    assert_eq!(x.powi(2).powi(3).id(), x.powi(6).id());
}

#[test]
fn constants_fold() {
    let (_, x, _) = vars();
    let c = (x.constant_like(2.0) + 3.0) * 4.0;
    assert_eq!(c.as_const(), Some(20.0));
    assert_eq!(x.constant_like(0.0).cos().as_const(), Some(1.0));
    assert_eq!(x.constant_like(2.0).powi(-2).as_const(), Some(0.25));
    assert_eq!(x.constant_like(-0.0).id(), x.constant_like(0.0).id());
}

#[test]
fn interpreter_matches_hand_computed_values() {
    let (g, x, y) = vars();
    let e = [
        (&x * &y).sin() + x.exp() / &y,
        x.atan2(&y),
        x.hypot(&y),
        x.hypot_smooth(&y, 1.0),
        ocp_dsl::norm2(&[x.clone(), y.clone()], 0.0).unwrap(),
        x.powi(-3),
        y.tanh() + y.tan() - y.ln() + y.sqrt(),
    ];
    let ids: Vec<_> = e.iter().map(Expr::id).collect();
    let (xv, yv) = (0.7f64, 1.9f64);
    let v = evaluate(&g.borrow(), &ids, &[xv, yv]).unwrap();
    let expected = [
        (xv * yv).sin() + xv.exp() / yv,
        xv.atan2(yv),
        xv.hypot(yv),
        (xv * xv + yv * yv + 1.0).sqrt(),
        xv.hypot(yv),
        xv.powi(-3),
        yv.tanh() + yv.tan() - yv.ln() + yv.sqrt(),
    ];
    for (a, b) in v.iter().zip(expected) {
        assert!((a - b).abs() <= 1e-15 * b.abs().max(1.0), "{a} vs {b}");
    }
    assert!(
        evaluate(&g.borrow(), &ids, &[1.0]).is_err(),
        "wrong number of values"
    );
}

#[test]
fn smooth_norm_is_differentiable_at_zero() {
    let (g, x, y) = vars();
    let n = x.hypot_smooth(&y, 1e-3);
    let wrt = [
        g.borrow().find_symbol("x").unwrap(),
        g.borrow().find_symbol("y").unwrap(),
    ];
    let grad = ocp_dsl::ad::gradient(&mut g.borrow_mut(), n.id(), &wrt);
    let d = evaluate(&g.borrow(), &grad, &[0.0, 0.0]).unwrap();
    assert_eq!(d, vec![0.0, 0.0]);
    let plain = x.hypot(&y);
    let grad = ocp_dsl::ad::gradient(&mut g.borrow_mut(), plain.id(), &wrt);
    let d = evaluate(&g.borrow(), &grad, &[0.0, 0.0]).unwrap();
    assert!(
        d[0].is_nan(),
        "the plain hypot is not differentiable at the origin"
    );
}

/// 200 chained RK4 steps of the unicycle: hash-consing keeps the graph linear in the number of
/// steps, while the same expressions written out as trees grow quadratically.
#[test]
fn chained_rk4_steps_stay_within_the_node_budget() {
    const STEPS: usize = 200;
    const BUDGET_PER_STEP: usize = 60;
    let g = Expr::new_graph("unicycle");
    let s: Vec<Expr> = ["px", "py", "th", "v", "w"]
        .iter()
        .map(|n| Expr::symbol(&g, n).unwrap())
        .collect();
    let rhs = [&s[3] * s[2].cos(), &s[3] * s[2].sin(), s[4].clone()];
    let states: Vec<_> = ["px", "py", "th"]
        .iter()
        .map(|n| g.borrow().find_symbol(n).unwrap())
        .collect();
    let rhs_ids: Vec<_> = rhs.iter().map(Expr::id).collect();
    let mut gr = g.borrow_mut();
    let step = discretize(
        &mut gr,
        &rhs_ids,
        &states,
        0.1,
        Integrator::Rk4 { substeps: 1 },
    );
    let mut x: Vec<_> = step.clone();
    let start = gr.len();
    for _ in 1..STEPS {
        let mut map = vec![None; gr.symbols().len()];
        for (st, xi) in states.iter().zip(&x) {
            map[st.index()] = Some(*xi);
        }
        x = gr.substitute(&step, &map);
    }
    let grown = gr.len() - start;
    assert!(
        grown <= BUDGET_PER_STEP * STEPS,
        "{grown} nodes for {STEPS} steps"
    );
    let (tree, dag) = (gr.tree_size(&x), gr.dag_size(&x));
    assert!(
        tree > 20 * dag as u64,
        "written out as trees: {tree} nodes, shared: {dag}"
    );
    let v = evaluate(&gr, &x, &[0.0, 0.0, 0.0, 1.0, 0.0]).unwrap();
    assert!(
        (v[0] - 0.1 * STEPS as f64).abs() < 1e-9,
        "straight line at 1 m/s: {}",
        v[0]
    );
}
