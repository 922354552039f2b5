//! Lowering: a kernel's output expressions become a flat list of scalar assignments in SSA
//! form. The hash-consed DAG already holds one node per distinct subexpression, so every
//! common subexpression of all outputs of a kernel is computed once; nodes the outputs do not
//! need are never visited; integer powers become multiplications.

use ocp_dsl::{BinaryOp, ExprGraph, Id, Kernel, Node, UnaryOp};

use crate::CodegenError;

/// A value an assignment reads.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Operand {
    /// The temporary `t<n>`.
    Temp(usize),
    /// Entry `index` of array argument `arg` of the kernel.
    Input {
        /// Position of the argument in [`Kernel::args`].
        arg: usize,
        /// Entry of that array.
        index: usize,
    },
    /// Scalar argument `n` of the kernel ([`Kernel::scalars`]).
    Scalar(usize),
    /// A finite constant.
    Const(f64),
}

/// The right-hand side of an assignment.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Op {
    /// A one-argument operator.
    Unary(UnaryOp, Operand),
    /// A two-argument operator.
    Binary(BinaryOp, Operand, Operand),
    /// `base^exponent` through `pow`, for integer exponents too large to unroll.
    Pow(Operand, f64),
}

/// A kernel as straight-line code: `t<i> = assignments[i]`, then `out[j] = outputs[j]`.
#[derive(Clone, Debug, PartialEq)]
pub struct LoweredKernel {
    /// Temporary `t<i>` is computed by `assignments[i]`; temporaries are numbered by first use.
    pub assignments: Vec<Op>,
    /// The value of each output, in written order.
    pub outputs: Vec<Operand>,
    /// Whether each array argument is read.
    pub uses_arg: Vec<bool>,
    /// Whether each scalar argument is read.
    pub uses_scalar: Vec<bool>,
}

/// Largest `|n|` for which `x^n` is unrolled into multiplications.
const MAX_UNROLLED_POWER: u32 = 16;

struct Lowering {
    assignments: Vec<Op>,
}

impl Lowering {
    fn push(&mut self, op: Op) -> Operand {
        self.assignments.push(op);
        Operand::Temp(self.assignments.len() - 1)
    }

    /// `base^n` by repeated squaring.
    fn power(&mut self, base: Operand, n: i32) -> Operand {
        let magnitude = n.unsigned_abs();
        if magnitude > MAX_UNROLLED_POWER {
            return self.push(Op::Pow(base, f64::from(n)));
        }
        let mut result: Option<Operand> = None;
        let mut square = base;
        let mut e = magnitude;
        while e > 0 {
            if e & 1 == 1 {
                result = Some(match result {
                    None => square,
                    Some(r) => self.push(Op::Binary(BinaryOp::Mul, r, square)),
                });
            }
            e >>= 1;
            if e > 0 {
                square = self.push(Op::Binary(BinaryOp::Mul, square, square));
            }
        }
        let positive = result.unwrap_or(Operand::Const(1.0));
        if n < 0 {
            self.push(Op::Binary(BinaryOp::Div, Operand::Const(1.0), positive))
        } else {
            positive
        }
    }
}

/// Lowers `kernel`, whose expressions live in `g`.
pub fn lower(g: &ExprGraph, kernel: &Kernel) -> Result<LoweredKernel, CodegenError> {
    let mut binding = vec![None; g.symbols().len()];
    for (a, arg) in kernel.args.iter().enumerate() {
        for (index, s) in arg.symbols.iter().enumerate() {
            binding[s.index()] = Some(Operand::Input { arg: a, index });
        }
    }
    for (n, (_, s)) in kernel.scalars.iter().enumerate() {
        binding[s.index()] = Some(Operand::Scalar(n));
    }
    let roots = kernel.output.exprs();
    let mask = g.reachable(roots);
    let mut value: Vec<Option<Operand>> = vec![None; mask.len()];
    let mut lowering = Lowering {
        assignments: Vec::new(),
    };
    let get = |value: &[Option<Operand>], id: Id| {
        value[id.index()].ok_or_else(|| {
            CodegenError::Internal(format!("node {id:?} used before it was lowered"))
        })
    };
    for (i, &needed) in mask.iter().enumerate() {
        if !needed {
            continue;
        }
        let id = Id::from_index(i);
        let operand = match g.node(id) {
            Node::Const(bits) => Operand::Const(f64::from_bits(bits)),
            Node::Symbol(s) => binding[s.index()].ok_or_else(|| CodegenError::UnboundSymbol {
                kernel: kernel.name.to_owned(),
                symbol: g.symbol(s).name.clone(),
            })?,
            Node::Unary(op, a) => {
                let a = get(&value, a)?;
                lowering.push(Op::Unary(op, a))
            }
            Node::Binary(op, a, b) => {
                let (a, b) = (get(&value, a)?, get(&value, b)?);
                lowering.push(Op::Binary(op, a, b))
            }
            Node::PowI(a, n) => {
                let a = get(&value, a)?;
                lowering.power(a, n)
            }
            Node::Invalid(_) => {
                let error = g
                    .error(id)
                    .map_or_else(|| "invalid expression".to_owned(), ToString::to_string);
                return Err(CodegenError::InvalidExpression {
                    kernel: kernel.name.to_owned(),
                    error,
                });
            }
        };
        value[i] = Some(operand);
    }
    let outputs = roots
        .iter()
        .map(|&r| get(&value, r))
        .collect::<Result<Vec<_>, _>>()?;
    let mut uses_arg = vec![false; kernel.args.len()];
    let mut uses_scalar = vec![false; kernel.scalars.len()];
    let mut mark = |o: &Operand| match *o {
        Operand::Input { arg, .. } => uses_arg[arg] = true,
        Operand::Scalar(n) => uses_scalar[n] = true,
        Operand::Temp(_) | Operand::Const(_) => {}
    };
    for op in &lowering.assignments {
        match op {
            Op::Unary(_, a) | Op::Pow(a, _) => mark(a),
            Op::Binary(_, a, b) => {
                mark(a);
                mark(b);
            }
        }
    }
    outputs.iter().for_each(&mut mark);
    Ok(LoweredKernel {
        assignments: lowering.assignments,
        outputs,
        uses_arg,
        uses_scalar,
    })
}
