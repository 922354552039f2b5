//! Algorithmic differentiation as graph → graph transforms: derivatives are new expressions in
//! the same graph, simplified and hash-consed like any other, so they are compiled like the rest.
//!
//! Structural zeros come out as the constant `0` (the simplifier drops `x * 0`), which is what
//! the sparsity patterns are read from.

use crate::graph::ExprGraph;
use crate::node::{BinaryOp, Id, Node, SymbolId, UnaryOp};

/// Local partial derivatives of node `id` with respect to its operands.
fn partials(g: &mut ExprGraph, id: Id) -> [Option<Id>; 2] {
    match g.node(id) {
        Node::Const(_) | Node::Symbol(_) | Node::Invalid(_) => [None, None],
        Node::Unary(op, a) => {
            let d = match op {
                UnaryOp::Neg => g.constant(-1.0),
                UnaryOp::Sqrt => {
                    let half = g.constant(0.5);
                    g.div(half, id)
                }
                UnaryOp::Exp => id,
                UnaryOp::Log => {
                    let one = g.constant(1.0);
                    g.div(one, a)
                }
                UnaryOp::Sin => g.unary(UnaryOp::Cos, a),
                UnaryOp::Cos => {
                    let s = g.unary(UnaryOp::Sin, a);
                    g.neg(s)
                }
                UnaryOp::Tan => {
                    let one = g.constant(1.0);
                    let t2 = g.powi(id, 2);
                    g.add(one, t2)
                }
                UnaryOp::Tanh => {
                    let one = g.constant(1.0);
                    let t2 = g.powi(id, 2);
                    g.sub(one, t2)
                }
            };
            [Some(d), None]
        }
        Node::PowI(a, n) => {
            let p = g.powi(a, n - 1);
            [Some(g.scale(f64::from(n), p)), None]
        }
        Node::Binary(op, a, b) => match op {
            BinaryOp::Add => [Some(g.constant(1.0)), Some(g.constant(1.0))],
            BinaryOp::Sub => [Some(g.constant(1.0)), Some(g.constant(-1.0))],
            BinaryOp::Mul => [Some(b), Some(a)],
            BinaryOp::Div => {
                let one = g.constant(1.0);
                let inv = g.div(one, b);
                let q = g.div(id, b);
                [Some(inv), Some(g.neg(q))]
            }
            BinaryOp::Atan2 => {
                // d atan2(y, x) = (x dy - y dx) / (x^2 + y^2)
                let y2 = g.powi(a, 2);
                let x2 = g.powi(b, 2);
                let r2 = g.add(x2, y2);
                let dy = g.div(b, r2);
                let ydr = g.div(a, r2);
                [Some(dy), Some(g.neg(ydr))]
            }
        },
    }
}

fn accumulate(g: &mut ExprGraph, slot: &mut Option<Id>, term: Id) {
    if g.is_const(term, 0.0) {
        return;
    }
    *slot = Some(match *slot {
        Some(s) => g.add(s, term),
        None => term,
    });
}

/// Reverse mode: the gradient of `sum_i seeds[i] * outputs[i]` with respect to the symbols `wrt`.
pub fn reverse(g: &mut ExprGraph, outputs: &[Id], seeds: &[Id], wrt: &[SymbolId]) -> Vec<Id> {
    let mask = g.reachable(outputs);
    let mut adjoint: Vec<Option<Id>> = vec![None; mask.len()];
    for (&out, &seed) in outputs.iter().zip(seeds) {
        let mut slot = adjoint[out.index()];
        accumulate(g, &mut slot, seed);
        adjoint[out.index()] = slot;
    }
    for i in (0..mask.len()).rev() {
        let Some(bar) = adjoint[i].filter(|_| mask[i]) else {
            continue;
        };
        let id = Id(i as u32);
        let children: Vec<Id> = g.node(id).children().collect();
        let local = partials(g, id);
        for (child, d) in children.into_iter().zip(local) {
            if let Some(d) = d {
                let term = g.mul(bar, d);
                let mut slot = adjoint[child.index()];
                accumulate(g, &mut slot, term);
                adjoint[child.index()] = slot;
            }
        }
    }
    wrt.iter()
        .map(|&s| {
            let node = g.symbol_node(s);
            adjoint
                .get(node.index())
                .copied()
                .flatten()
                .unwrap_or_else(|| g.constant(0.0))
        })
        .collect()
}

/// Forward mode: the derivatives of `outputs` along the direction `d wrt[j] = tangents[j]`.
pub fn forward(g: &mut ExprGraph, outputs: &[Id], wrt: &[SymbolId], tangents: &[Id]) -> Vec<Id> {
    let mask = g.reachable(outputs);
    let mut tangent: Vec<Option<Id>> = vec![None; mask.len()];
    for (&s, &t) in wrt.iter().zip(tangents) {
        let node = g.symbol_node(s);
        if node.index() < tangent.len() && !g.is_const(t, 0.0) {
            tangent[node.index()] = Some(t);
        }
    }
    for i in 0..mask.len() {
        let id = Id(i as u32);
        if !mask[i] || matches!(g.node(id), Node::Symbol(_)) {
            continue;
        }
        let children: Vec<Id> = g.node(id).children().collect();
        if children.iter().all(|c| tangent[c.index()].is_none()) {
            continue;
        }
        let local = partials(g, id);
        let mut slot = None;
        for (child, d) in children.into_iter().zip(local) {
            if let (Some(dc), Some(d)) = (tangent[child.index()], d) {
                let term = g.mul(d, dc);
                accumulate(g, &mut slot, term);
            }
        }
        tangent[i] = slot;
    }
    outputs
        .iter()
        .map(|o| tangent[o.index()].unwrap_or_else(|| g.constant(0.0)))
        .collect()
}

/// The gradient of `f` with respect to `wrt` (reverse mode).
pub fn gradient(g: &mut ExprGraph, f: Id, wrt: &[SymbolId]) -> Vec<Id> {
    let one = g.constant(1.0);
    reverse(g, &[f], &[one], wrt)
}

/// The Jacobian `d outputs / d wrt` as rows, one reverse sweep per output.
pub fn jacobian_reverse(g: &mut ExprGraph, outputs: &[Id], wrt: &[SymbolId]) -> Vec<Vec<Id>> {
    outputs.iter().map(|&f| gradient(g, f, wrt)).collect()
}

/// The Jacobian `d outputs / d wrt` as rows, one forward sweep per column.
pub fn jacobian_forward(g: &mut ExprGraph, outputs: &[Id], wrt: &[SymbolId]) -> Vec<Vec<Id>> {
    let zero = g.constant(0.0);
    let one = g.constant(1.0);
    let columns: Vec<Vec<Id>> = (0..wrt.len())
        .map(|j| {
            let seed: Vec<Id> = (0..wrt.len())
                .map(|i| if i == j { one } else { zero })
                .collect();
            forward(g, outputs, wrt, &seed)
        })
        .collect();
    (0..outputs.len())
        .map(|i| columns.iter().map(|col| col[i]).collect())
        .collect()
}

/// The full (symmetric) Hessian of `f` with respect to `wrt`: a reverse sweep for the
/// gradient, then one forward sweep over it per column (forward-over-reverse).
pub fn hessian(g: &mut ExprGraph, f: Id, wrt: &[SymbolId]) -> Vec<Vec<Id>> {
    let grad = gradient(g, f, wrt);
    jacobian_forward(g, &grad, wrt)
}
