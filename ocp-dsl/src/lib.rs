//! Symbolic core of the optimal-control compiler.
//!
//! Problems are written once with [`OcpBuilder`]: named states, controls and parameters,
//! continuous dynamics with an [`Integrator`] (or discrete dynamics), stage and terminal costs,
//! bounds, path constraints and discrete-time control-barrier-function constraints (hard, or
//! soft with a penalised slack). [`OcpBuilder::build`] validates the problem, returning an
//! [`OcpError`] that names the offending symbol or constraint, and derives every [`Kernel`]
//! with exact derivatives: expressions live in a hash-consed DAG ([`ExprGraph`]), and forward-
//! and reverse-mode AD ([`ad`]) are graph-to-graph transforms. The interpreter ([`eval`])
//! evaluates any expression at `f64` points; it is the oracle for generated code.
//!
//! ```
//! use ocp_dsl::{Integrator, Ocp, OcpError};
//!
//! # fn main() -> Result<(), OcpError> {
//! let mut b = Ocp::builder("unicycle");
//! let [px, py, th] = b.states(["px", "py", "th"])?;
//! let [v, w] = b.controls(["v", "w"])?;
//! let [xg, yg] = b.parameters(["xg", "yg"])?;
//! b.horizon(3)?.dt(0.1)?;
//! b.continuous_dynamics(&[&v * th.cos(), &v * th.sin(), w.clone()], Integrator::Rk4 { substeps: 1 })?;
//! b.stage_cost(&(0.5 * (v.powi(2) + w.powi(2))))?;
//! b.terminal_cost(&(50.0 * ((&px - &xg).powi(2) + (&py - &yg).powi(2))))?;
//! b.bounds("v", -0.2, 0.4)?;
//! let ocp = b.build()?;
//!
//! // The interpreter evaluates any kernel: one RK4 step from the origin at v = 1.
//! let next = ocp.kernel("dynamics").unwrap().evaluate(&ocp, &[&[0.0, 0.0, 0.0], &[1.0, 0.0], &[1.0, 2.0]], &[])?;
//! assert!((next[0] - 0.1).abs() < 1e-15);
//! # Ok(())
//! # }
//! ```

#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::panic))]
#![forbid(unsafe_code)]

pub mod ad;
pub mod cbf;
mod error;
pub mod eval;
mod expr;
mod graph;
mod integrator;
mod kernels;
mod node;
mod ocp;
pub mod sparsity;

pub use error::OcpError;
pub use expr::{Expr, SharedGraph, norm2};
pub use graph::{ExprGraph, Symbol, SymbolKind};
pub use integrator::{Integrator, discretize};
pub use kernels::{Kernel, KernelArg, KernelOutput, STAGE_LINEARIZATION_PARTS, STAGE_VALUES_PARTS};
pub use node::{BinaryOp, Id, Node, SymbolId, UnaryOp};
pub use ocp::{Bounds, Constraint, Ocp, OcpBuilder, Softness};
