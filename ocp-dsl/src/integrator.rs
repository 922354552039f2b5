//! Discretisation of continuous dynamics `dx/dt = f(x, u, p)` as graph transforms: the
//! discrete map `x+ = F(x, u, p)` is an expression built by substituting stages into `f`.
//! The input is held constant over the interval (zero-order hold).

use crate::graph::ExprGraph;
use crate::node::{Id, SymbolId};

/// How continuous dynamics are turned into one step of length `dt`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Integrator {
    /// Explicit Euler with `substeps` equal sub-steps.
    Euler {
        /// Number of sub-steps per interval (at least 1).
        substeps: usize,
    },
    /// The classical fourth-order Runge-Kutta method with `substeps` equal sub-steps.
    Rk4 {
        /// Number of sub-steps per interval (at least 1).
        substeps: usize,
    },
}

impl Integrator {
    /// Number of sub-steps.
    pub fn substeps(self) -> usize {
        match self {
            Integrator::Euler { substeps } | Integrator::Rk4 { substeps } => substeps,
        }
    }
}

/// `f` evaluated at the state `x` (the states replaced by the expressions `x`).
fn rhs_at(g: &mut ExprGraph, rhs: &[Id], states: &[SymbolId], x: &[Id]) -> Vec<Id> {
    let mut map = vec![None; g.symbols().len()];
    for (s, &xi) in states.iter().zip(x) {
        map[s.index()] = Some(xi);
    }
    g.substitute(rhs, &map)
}

/// `x + h * k`, entry-wise.
fn axpy(g: &mut ExprGraph, x: &[Id], h: f64, k: &[Id]) -> Vec<Id> {
    x.iter()
        .zip(k)
        .map(|(&xi, &ki)| {
            let hk = g.scale(h, ki);
            g.add(xi, hk)
        })
        .collect()
}

/// The discrete map of one interval of length `dt`: `substeps` steps of the method.
pub fn discretize(
    g: &mut ExprGraph,
    rhs: &[Id],
    states: &[SymbolId],
    dt: f64,
    integrator: Integrator,
) -> Vec<Id> {
    let substeps = integrator.substeps().max(1);
    let h = dt / substeps as f64;
    let mut x: Vec<Id> = states.iter().map(|&s| g.symbol_node(s)).collect();
    for _ in 0..substeps {
        x = match integrator {
            Integrator::Euler { .. } => {
                let k = rhs_at(g, rhs, states, &x);
                axpy(g, &x, h, &k)
            }
            Integrator::Rk4 { .. } => {
                let k1 = rhs_at(g, rhs, states, &x);
                let x2 = axpy(g, &x, h / 2.0, &k1);
                let k2 = rhs_at(g, rhs, states, &x2);
                let x3 = axpy(g, &x, h / 2.0, &k2);
                let k3 = rhs_at(g, rhs, states, &x3);
                let x4 = axpy(g, &x, h, &k3);
                let k4 = rhs_at(g, rhs, states, &x4);
                // x + h/6 (k1 + 2 k2 + 2 k3 + k4)
                (0..x.len())
                    .map(|i| {
                        let k2i = g.scale(2.0, k2[i]);
                        let k3i = g.scale(2.0, k3[i]);
                        let s = g.sum([k1[i], k2i, k3i, k4[i]]);
                        let hs = g.scale(h / 6.0, s);
                        g.add(x[i], hs)
                    })
                    .collect()
            }
        };
    }
    x
}
