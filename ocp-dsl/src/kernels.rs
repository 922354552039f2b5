//! The kernels of a problem: the functions code generation emits, each with its arguments and
//! its outputs as expressions (values, exact Jacobians, gradients and Hessians of the
//! Lagrangian, the latter two with structural sparsity). The interpreter evaluates the same
//! kernels, which makes it the oracle for the generated code.

use crate::ad::{gradient, hessian, jacobian_reverse};
use crate::error::OcpError;
use crate::eval::evaluate;
use crate::graph::{ExprGraph, SymbolKind};
use crate::node::{Id, Node, SymbolId};
use crate::ocp::Ocp;
use crate::sparsity::{SparseExprs, SparsityPattern};

/// One array argument of a kernel: slot `i` holds the value of `symbols[i]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct KernelArg {
    /// Argument name in generated code (`x`, `u`, `p`, `lam_dynamics`, ...).
    pub name: &'static str,
    /// The symbol of each slot.
    pub symbols: Vec<SymbolId>,
}

/// What a kernel computes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum KernelOutput {
    /// One number, returned.
    Scalar(Id),
    /// A vector written to `out`, one entry per expression.
    Dense(Vec<Id>),
    /// The structural non-zeros of a matrix written to `out`, in pattern order.
    Sparse(SparseExprs),
}

impl KernelOutput {
    /// The output expressions, in the order they are written.
    pub fn exprs(&self) -> &[Id] {
        match self {
            KernelOutput::Scalar(id) => std::slice::from_ref(id),
            KernelOutput::Dense(v) => v,
            KernelOutput::Sparse(s) => &s.values,
        }
    }

    /// The sparsity pattern of a sparse output.
    pub fn pattern(&self) -> Option<&SparsityPattern> {
        match self {
            KernelOutput::Sparse(s) => Some(&s.pattern),
            _ => None,
        }
    }
}

/// A function of the problem to be emitted: `name(args..) -> output`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Kernel {
    /// Function name (`dynamics`, `stage_hessian_lagrangian`, ...).
    pub name: &'static str,
    /// What it computes, for the doc comment of the generated function.
    pub doc: String,
    /// Array arguments in order.
    pub args: Vec<KernelArg>,
    /// Scalar arguments (`sigma`), each one symbol.
    pub scalars: Vec<(&'static str, SymbolId)>,
    /// The result.
    pub output: KernelOutput,
    /// Prefix of the sparsity tables of a sparse output (`JAC_DYNAMICS` gives
    /// `JAC_DYNAMICS_ROWS`, `JAC_DYNAMICS_COLS`, `NNZ_JAC_DYNAMICS`).
    pub pattern_name: Option<&'static str>,
}

impl Kernel {
    /// Evaluates the kernel with the interpreter: `args` in the order of [`Kernel::args`],
    /// `scalars` in the order of [`Kernel::scalars`]. Returns the outputs in written order.
    pub fn evaluate(
        &self,
        ocp: &Ocp,
        args: &[&[f64]],
        scalars: &[f64],
    ) -> Result<Vec<f64>, OcpError> {
        let g = ocp.graph();
        let mut values = vec![0.0; g.symbols().len()];
        if args.len() != self.args.len() || scalars.len() != self.scalars.len() {
            return Err(OcpError::DimensionMismatch {
                what: format!("arguments of kernel `{}`", self.name),
                expected: self.args.len() + self.scalars.len(),
                got: args.len() + scalars.len(),
            });
        }
        for (arg, given) in self.args.iter().zip(args) {
            if arg.symbols.len() != given.len() {
                return Err(OcpError::DimensionMismatch {
                    what: format!("argument `{}` of kernel `{}`", arg.name, self.name),
                    expected: arg.symbols.len(),
                    got: given.len(),
                });
            }
            for (s, &v) in arg.symbols.iter().zip(given.iter()) {
                values[s.index()] = v;
            }
        }
        for ((_, s), &v) in self.scalars.iter().zip(scalars) {
            values[s.index()] = v;
        }
        evaluate(&g, self.output.exprs(), &values)
    }

    /// Number of values written (or 1 for a scalar).
    pub fn output_len(&self) -> usize {
        self.output.exprs().len()
    }
}

fn multipliers(g: &mut ExprGraph, prefix: &str, n: usize) -> Vec<SymbolId> {
    (0..n)
        .map(|i| {
            let name = format!("${prefix}[{i}]");
            match g.find_symbol(&name) {
                Some(s) => s,
                None => g
                    .add_symbol(&name, SymbolKind::Multiplier)
                    .unwrap_or_else(|_| unreachable!("reserved multiplier names are unique")),
            }
        })
        .collect()
}

/// `sum_i lam[i] * exprs[i]`
fn weighted_sum(g: &mut ExprGraph, lam: &[SymbolId], exprs: &[Id]) -> Id {
    let terms: Vec<Id> = lam
        .iter()
        .zip(exprs)
        .map(|(&l, &e)| {
            let l = g.symbol_node(l);
            g.mul(l, e)
        })
        .collect();
    g.sum(terms)
}

fn sparse_jacobian(g: &mut ExprGraph, outputs: &[Id], wrt: &[SymbolId]) -> KernelOutput {
    let rows = jacobian_reverse(g, outputs, wrt);
    KernelOutput::Sparse(SparseExprs::from_dense(g, &rows, wrt.len(), false))
}

fn sparse_gradient(g: &mut ExprGraph, f: Id, wrt: &[SymbolId]) -> KernelOutput {
    let column: Vec<Vec<Id>> = gradient(g, f, wrt).into_iter().map(|d| vec![d]).collect();
    KernelOutput::Sparse(SparseExprs::from_dense(g, &column, 1, false))
}

fn sparse_hessian(g: &mut ExprGraph, f: Id, wrt: &[SymbolId]) -> KernelOutput {
    let rows = hessian(g, f, wrt);
    KernelOutput::Sparse(SparseExprs::from_dense(g, &rows, wrt.len(), true))
}

/// The kernels whose outputs `stage_linearization` writes, in this order (all take the stage
/// arguments; the Hessian also the multipliers and `sigma`).
pub const STAGE_LINEARIZATION_PARTS: [&str; 7] = [
    "dynamics",
    "dynamics_jacobian",
    "stage_cost",
    "stage_cost_gradient",
    "stage_constraints",
    "stage_constraints_jacobian",
    "stage_hessian_lagrangian",
];

/// The kernels whose outputs `stage_values` writes, in this order (all take the stage
/// arguments).
pub const STAGE_VALUES_PARTS: [&str; 3] = ["dynamics", "stage_cost", "stage_constraints"];

/// Derives all kernels of `ocp`.
pub(crate) fn derive(ocp: &Ocp) -> Vec<Kernel> {
    let graph = ocp.shared_graph().clone();
    let mut g = graph.borrow_mut();
    let x = ocp.states().to_vec();
    let u = ocp.inputs().to_vec();
    let p = ocp.parameters().to_vec();
    let xu: Vec<SymbolId> = x.iter().chain(&u).copied().collect();
    let stage_g: Vec<Id> = ocp.constraints().iter().map(|c| c.expr).collect();
    let terminal_g: Vec<Id> = ocp.terminal_constraints().iter().map(|c| c.expr).collect();
    let arg = |name, symbols: &[SymbolId]| KernelArg {
        name,
        symbols: symbols.to_vec(),
    };
    let stage_args = || vec![arg("x", &x), arg("u", &u), arg("p", &p)];
    let terminal_args = || vec![arg("x", &x), arg("p", &p)];
    let kernel = |name, doc: &str, args, output, pattern_name| Kernel {
        name,
        doc: doc.to_owned(),
        args,
        scalars: Vec::new(),
        output,
        pattern_name,
    };

    let mut kernels = vec![
        kernel(
            "dynamics",
            "The state after one stage, `x+ = F(x, u, p)`.",
            stage_args(),
            KernelOutput::Dense(ocp.dynamics().to_vec()),
            None,
        ),
        kernel(
            "dynamics_jacobian",
            "Non-zeros of `dF/d[x; u]`.",
            stage_args(),
            sparse_jacobian(&mut g, ocp.dynamics(), &xu),
            Some("JAC_DYNAMICS"),
        ),
        kernel(
            "stage_cost",
            "The stage cost `l(x, u, p)`.",
            stage_args(),
            KernelOutput::Scalar(ocp.stage_cost()),
            None,
        ),
        kernel(
            "stage_cost_gradient",
            "Non-zeros of `dl/d[x; u]`.",
            stage_args(),
            sparse_gradient(&mut g, ocp.stage_cost(), &xu),
            Some("GRAD_STAGE_COST"),
        ),
        kernel(
            "terminal_cost",
            "The terminal cost `l_N(x, p)`.",
            terminal_args(),
            KernelOutput::Scalar(ocp.terminal_cost()),
            None,
        ),
        kernel(
            "terminal_cost_gradient",
            "Non-zeros of `dl_N/dx`.",
            terminal_args(),
            sparse_gradient(&mut g, ocp.terminal_cost(), &x),
            Some("GRAD_TERMINAL_COST"),
        ),
        kernel(
            "stage_constraints",
            "The stage constraints `g(x, u, p)`.",
            stage_args(),
            KernelOutput::Dense(stage_g.clone()),
            None,
        ),
        kernel(
            "stage_constraints_jacobian",
            "Non-zeros of `dg/d[x; u]`.",
            stage_args(),
            sparse_jacobian(&mut g, &stage_g, &xu),
            Some("JAC_STAGE_CONSTRAINTS"),
        ),
        kernel(
            "terminal_constraints",
            "The terminal constraints `g_N(x, p)`.",
            terminal_args(),
            KernelOutput::Dense(terminal_g.clone()),
            None,
        ),
        kernel(
            "terminal_constraints_jacobian",
            "Non-zeros of `dg_N/dx`.",
            terminal_args(),
            sparse_jacobian(&mut g, &terminal_g, &x),
            Some("JAC_TERMINAL_CONSTRAINTS"),
        ),
    ];

    let sigma = multipliers(&mut g, "sigma", 1)[0];
    let sigma_node = g.symbol_node(sigma);
    let lam_f = multipliers(&mut g, "lam_dynamics", x.len());
    let lam_g = multipliers(&mut g, "lam_constraints", stage_g.len());
    let lam_gn = multipliers(&mut g, "lam_terminal_constraints", terminal_g.len());

    let scaled_cost = g.mul(sigma_node, ocp.stage_cost());
    let dyn_part = weighted_sum(&mut g, &lam_f, ocp.dynamics());
    let con_part = weighted_sum(&mut g, &lam_g, &stage_g);
    let lagrangian = g.sum([scaled_cost, dyn_part, con_part]);
    let mut stage_hess_args = stage_args();
    stage_hess_args.push(arg("lam_dynamics", &lam_f));
    stage_hess_args.push(arg("lam_constraints", &lam_g));
    kernels.push(Kernel {
        name: "stage_hessian_lagrangian",
        doc: "Non-zeros (lower triangle) of the Hessian of \
              `sigma * l + lam_dynamics' F + lam_constraints' g` with respect to `[x; u]`."
            .to_owned(),
        args: stage_hess_args.clone(),
        scalars: vec![("sigma", sigma)],
        output: sparse_hessian(&mut g, lagrangian, &xu),
        pattern_name: Some("HESS_STAGE"),
    });

    // Everything the SQP evaluates at a stage in one iteration, in one kernel: the values,
    // Jacobians and the Hessian share most of their subexpressions (the integrator's stages,
    // their sines and cosines), which the DAG then computes once instead of once per kernel.
    let linearization: Vec<Id> = STAGE_LINEARIZATION_PARTS
        .iter()
        .filter_map(|name| kernels.iter().find(|k| k.name == *name))
        .flat_map(|k| k.output.exprs().iter().copied())
        .collect();
    kernels.push(Kernel {
        name: "stage_linearization",
        doc: format!(
            "The outputs of `{}`, one after the other, computed in one pass that shares \
             their common subexpressions.",
            STAGE_LINEARIZATION_PARTS.join("`, `")
        ),
        args: stage_hess_args,
        scalars: vec![("sigma", sigma)],
        output: KernelOutput::Dense(linearization),
        pattern_name: None,
    });

    // The values the line search evaluates at a stage, in one kernel: constraints written
    // through the integrator (the CBFs) repeat the dynamics' stages and their sines and cosines.
    let values: Vec<Id> = STAGE_VALUES_PARTS
        .iter()
        .filter_map(|name| kernels.iter().find(|k| k.name == *name))
        .flat_map(|k| k.output.exprs().iter().copied())
        .collect();
    kernels.push(kernel(
        "stage_values",
        &format!(
            "The outputs of `{}`, one after the other, computed in one pass that shares \
             their common subexpressions.",
            STAGE_VALUES_PARTS.join("`, `")
        ),
        stage_args(),
        KernelOutput::Dense(values),
        None,
    ));

    let scaled_terminal = g.mul(sigma_node, ocp.terminal_cost());
    let terminal_con_part = weighted_sum(&mut g, &lam_gn, &terminal_g);
    let terminal_lagrangian = g.add(scaled_terminal, terminal_con_part);
    let mut terminal_hess_args = terminal_args();
    terminal_hess_args.push(arg("lam_constraints", &lam_gn));
    kernels.push(Kernel {
        name: "terminal_hessian_lagrangian",
        doc: "Non-zeros (lower triangle) of the Hessian of \
              `sigma * l_N + lam_constraints' g_N` with respect to `x`."
            .to_owned(),
        args: terminal_hess_args,
        scalars: vec![("sigma", sigma)],
        output: sparse_hessian(&mut g, terminal_lagrangian, &x),
        pattern_name: Some("HESS_TERMINAL"),
    });
    kernels
}

/// FNV-1a, 64 bit: a stable hash that does not depend on the process or platform.
#[derive(Clone, Copy)]
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    fn bytes(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
}

impl Ocp {
    /// A hash of the problem's content (names, sizes, bounds and the structure of every
    /// kernel), independent of node numbering: the same problem always gives the same hash.
    pub fn content_hash(&self) -> u64 {
        let g = self.graph();
        let roots: Vec<Id> = self
            .kernels()
            .iter()
            .flat_map(|k| k.output.exprs().iter().copied())
            .collect();
        let mask = g.reachable(&roots);
        let mut node_hash = vec![0u64; mask.len()];
        for i in 0..mask.len() {
            if !mask[i] {
                continue;
            }
            let mut h = Fnv::new();
            match g.node(Id(i as u32)) {
                Node::Const(bits) => {
                    h.bytes(b"c");
                    h.u64(bits);
                }
                Node::Symbol(s) => {
                    h.bytes(b"s");
                    h.bytes(g.symbol(s).name.as_bytes());
                }
                Node::Unary(op, a) => {
                    h.bytes(op.name().as_bytes());
                    h.u64(node_hash[a.index()]);
                }
                Node::Binary(op, a, b) => {
                    h.bytes(op.name().as_bytes());
                    h.u64(node_hash[a.index()]);
                    h.u64(node_hash[b.index()]);
                }
                Node::PowI(a, n) => {
                    h.bytes(b"powi");
                    h.u64(node_hash[a.index()]);
                    h.u64(u64::from(n as u32));
                }
                Node::Invalid(e) => {
                    h.bytes(b"invalid");
                    h.u64(u64::from(e));
                }
            }
            node_hash[i] = h.0;
        }
        let mut h = Fnv::new();
        h.bytes(self.name().as_bytes());
        h.u64(self.horizon() as u64);
        h.u64(self.dt().to_bits());
        for s in self
            .states()
            .iter()
            .chain(self.inputs())
            .chain(self.parameters())
        {
            h.bytes(g.symbol(*s).name.as_bytes());
            h.bytes(b";");
        }
        for b in self.state_bounds().iter().chain(self.input_bounds()) {
            h.u64(b.lb.to_bits());
            h.u64(b.ub.to_bits());
        }
        for c in self.constraints().iter().chain(self.terminal_constraints()) {
            h.bytes(c.name.as_bytes());
            h.u64(c.bounds.lb.to_bits());
            h.u64(c.bounds.ub.to_bits());
        }
        for k in self.kernels() {
            h.bytes(k.name.as_bytes());
            if let Some(p) = k.output.pattern() {
                for &(r, c) in &p.entries {
                    h.u64(r as u64);
                    h.u64(c as u64);
                }
            }
            for e in k.output.exprs() {
                h.u64(node_hash[e.index()]);
            }
        }
        h.0
    }
}
