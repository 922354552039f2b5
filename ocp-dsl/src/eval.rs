//! The numeric interpreter: evaluates expressions of a graph at `f64` points. It is the oracle
//! that generated code is tested against, so it is kept obviously correct rather than fast.

use crate::error::OcpError;
use crate::graph::ExprGraph;
use crate::node::{Id, Node};

/// Evaluates `roots` with `values[s]` the value of symbol `s` (one value per symbol of the graph).
pub fn evaluate(g: &ExprGraph, roots: &[Id], values: &[f64]) -> Result<Vec<f64>, OcpError> {
    if values.len() != g.symbols().len() {
        return Err(OcpError::DimensionMismatch {
            what: format!("symbol values for problem \"{}\"", g.name()),
            expected: g.symbols().len(),
            got: values.len(),
        });
    }
    if let Some(e) = g.first_error(roots) {
        return Err(e.clone());
    }
    let mask = g.reachable(roots);
    let mut v = vec![0.0; mask.len()];
    for i in 0..mask.len() {
        if !mask[i] {
            continue;
        }
        v[i] = match g.node(Id(i as u32)) {
            Node::Const(bits) => f64::from_bits(bits),
            Node::Symbol(s) => values[s.index()],
            Node::Unary(op, a) => op.apply(v[a.index()]),
            Node::Binary(op, a, b) => op.apply(v[a.index()], v[b.index()]),
            Node::PowI(a, n) => v[a.index()].powi(n),
            Node::Invalid(_) => f64::NAN,
        };
    }
    Ok(roots.iter().map(|r| v[r.index()]).collect())
}
