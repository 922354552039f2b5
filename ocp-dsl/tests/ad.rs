//! Algorithmic differentiation against its oracles: forward mode against reverse mode, both
//! against central finite differences of the interpreter, on random expression graphs.

use ocp_dsl::ad::{forward, gradient, hessian, jacobian_forward, jacobian_reverse};
use ocp_dsl::eval::evaluate;
use ocp_dsl::{Expr, ExprGraph, Id, SymbolId};
use proptest::prelude::*;

/// A random expression over three variables, built only from operations that stay finite and
/// smooth on the whole real line (denominators and logarithm arguments kept positive).
#[derive(Clone, Debug)]
enum Tree {
    Var(usize),
    Const(f64),
    Add(Box<Tree>, Box<Tree>),
    Sub(Box<Tree>, Box<Tree>),
    Mul(Box<Tree>, Box<Tree>),
    Div(Box<Tree>, Box<Tree>),
    Atan2(Box<Tree>, Box<Tree>),
    Neg(Box<Tree>),
    Sin(Box<Tree>),
    Cos(Box<Tree>),
    Tan(Box<Tree>),
    Tanh(Box<Tree>),
    Exp(Box<Tree>),
    Log(Box<Tree>),
    Sqrt(Box<Tree>),
    PowI(Box<Tree>, i32),
}

fn tree() -> impl Strategy<Value = Tree> {
    let leaf = prop_oneof![
        (0usize..3).prop_map(Tree::Var),
        (-2.0f64..2.0).prop_map(Tree::Const)
    ];
    leaf.prop_recursive(5, 48, 2, |inner| {
        let b = |t: Tree| Box::new(t);
        prop_oneof![
            (inner.clone(), inner.clone()).prop_map(move |(x, y)| Tree::Add(b(x), b(y))),
            (inner.clone(), inner.clone()).prop_map(move |(x, y)| Tree::Sub(b(x), b(y))),
            (inner.clone(), inner.clone()).prop_map(move |(x, y)| Tree::Mul(b(x), b(y))),
            (inner.clone(), inner.clone()).prop_map(move |(x, y)| Tree::Div(b(x), b(y))),
            (inner.clone(), inner.clone()).prop_map(move |(x, y)| Tree::Atan2(b(x), b(y))),
            inner.clone().prop_map(move |x| Tree::Neg(b(x))),
            inner.clone().prop_map(move |x| Tree::Sin(b(x))),
            inner.clone().prop_map(move |x| Tree::Cos(b(x))),
            inner.clone().prop_map(move |x| Tree::Tan(b(x))),
            inner.clone().prop_map(move |x| Tree::Tanh(b(x))),
            inner.clone().prop_map(move |x| Tree::Exp(b(x))),
            inner.clone().prop_map(move |x| Tree::Log(b(x))),
            inner.clone().prop_map(move |x| Tree::Sqrt(b(x))),
            (inner, -3i32..5).prop_map(move |(x, n)| Tree::PowI(b(x), n)),
        ]
    })
}

/// `a^2 + c`: positive for `c > 0`.
fn positive(a: &Expr, c: f64) -> Expr {
    a.powi(2) + c
}

fn build(t: &Tree, vars: &[Expr; 3]) -> Expr {
    let v = &vars[0];
    match t {
        Tree::Var(i) => vars[*i].clone(),
        Tree::Const(c) => v.constant_like(*c),
        Tree::Add(a, b) => build(a, vars) + build(b, vars),
        Tree::Sub(a, b) => build(a, vars) - build(b, vars),
        Tree::Mul(a, b) => build(a, vars) * build(b, vars),
        Tree::Div(a, b) => build(a, vars) / positive(&build(b, vars), 0.5),
        Tree::Atan2(a, b) => build(a, vars).atan2(&positive(&build(b, vars), 0.3)),
        Tree::Neg(a) => -build(a, vars),
        Tree::Sin(a) => build(a, vars).sin(),
        Tree::Cos(a) => build(a, vars).cos(),
        Tree::Tan(a) => (0.5 * build(a, vars).tanh()).tan(),
        Tree::Tanh(a) => build(a, vars).tanh(),
        Tree::Exp(a) => build(a, vars).tanh().exp(),
        Tree::Log(a) => positive(&build(a, vars), 0.5).ln(),
        Tree::Sqrt(a) => positive(&build(a, vars), 0.1).sqrt(),
        Tree::PowI(a, n) if *n < 0 => positive(&build(a, vars), 0.5).powi(*n),
        Tree::PowI(a, n) => build(a, vars).tanh().powi(*n),
    }
}

struct Case {
    graph: ocp_dsl::SharedGraph,
    f: Id,
    wrt: Vec<SymbolId>,
}

fn case(t: &Tree) -> Case {
    let graph = Expr::new_graph("random");
    let vars = [
        Expr::symbol(&graph, "a").unwrap(),
        Expr::symbol(&graph, "b").unwrap(),
        Expr::symbol(&graph, "c").unwrap(),
    ];
    let f = build(t, &vars).id();
    let wrt = (0..3)
        .map(|i| graph.borrow().find_symbol(["a", "b", "c"][i]).unwrap())
        .collect();
    Case { graph, f, wrt }
}

fn eval1(g: &ExprGraph, ids: &[Id], at: &[f64]) -> Vec<f64> {
    evaluate(g, ids, at).unwrap()
}

#[track_caller]
fn assert_close(a: f64, b: f64, rel: f64, what: &str) {
    let scale = a.abs().max(b.abs()).max(1.0);
    assert!(
        (a - b).abs() <= rel * scale,
        "{what}: {a} vs {b} (rel {rel})"
    );
}

fn point() -> impl Strategy<Value = [f64; 3]> {
    [-1.5f64..1.5, -1.5f64..1.5, -1.5f64..1.5]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn forward_mode_equals_reverse_mode(t in tree(), at in point()) {
        let c = case(&t);
        let mut g = c.graph.borrow_mut();
        let rev = jacobian_reverse(&mut g, &[c.f], &c.wrt).remove(0);
        let fwd: Vec<Id> = jacobian_forward(&mut g, &[c.f], &c.wrt).remove(0);
        let r = eval1(&g, &rev, &at);
        let f = eval1(&g, &fwd, &at);
        for j in 0..3 {
            assert_close(r[j], f[j], 1e-12, "forward vs reverse");
        }
    }

    #[test]
    fn gradient_matches_central_differences(t in tree(), at in point()) {
        let c = case(&t);
        let mut g = c.graph.borrow_mut();
        let grad = gradient(&mut g, c.f, &c.wrt);
        let d = eval1(&g, &grad, &at);
        for j in 0..3 {
            let h = 1e-6;
            let (mut plus, mut minus) = (at, at);
            plus[j] += h;
            minus[j] -= h;
            let fd = (eval1(&g, &[c.f], &plus)[0] - eval1(&g, &[c.f], &minus)[0]) / (2.0 * h);
            assert_close(d[j], fd, 1e-5, "gradient vs finite differences");
        }
    }

    #[test]
    fn hessian_is_symmetric_and_matches_differences_of_the_gradient(t in tree(), at in point()) {
        let c = case(&t);
        let mut g = c.graph.borrow_mut();
        let grad = gradient(&mut g, c.f, &c.wrt);
        let hess = hessian(&mut g, c.f, &c.wrt);
        let flat: Vec<Id> = hess.iter().flatten().copied().collect();
        let hv = eval1(&g, &flat, &at);
        for i in 0..3 {
            for j in 0..3 {
                assert_close(hv[3 * i + j], hv[3 * j + i], 1e-10, "Hessian symmetry");
            }
            let h = 1e-6;
            let (mut plus, mut minus) = (at, at);
            plus[i] += h;
            minus[i] -= h;
            let gp = eval1(&g, &grad, &plus);
            let gm = eval1(&g, &grad, &minus);
            for j in 0..3 {
                let fd = (gp[j] - gm[j]) / (2.0 * h);
                assert_close(hv[3 * j + i], fd, 1e-5, "Hessian vs finite differences");
            }
        }
    }

    #[test]
    fn directional_derivative_is_the_gradient_projected(t in tree(), at in point(), dir in point()) {
        let c = case(&t);
        let mut g = c.graph.borrow_mut();
        let grad = gradient(&mut g, c.f, &c.wrt);
        let seeds: Vec<Id> = dir.iter().map(|&d| g.constant(d)).collect();
        let dd = forward(&mut g, &[c.f], &c.wrt, &seeds);
        let gv = eval1(&g, &grad, &at);
        let ddv = eval1(&g, &dd, &at)[0];
        let projected: f64 = gv.iter().zip(dir).map(|(a, b)| a * b).sum();
        assert_close(ddv, projected, 1e-12, "forward directional derivative");
    }
}
