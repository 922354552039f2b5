//! The nodes of the expression DAG. Fixed arity, `Eq + Hash`, so that a node is its own
//! hash-consing key.

/// Index of a node in an [`ExprGraph`](crate::ExprGraph). Ids are handed out in creation order,
/// so the arena is topologically sorted: every child has a smaller id than its parent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Id(pub(crate) u32);

impl Id {
    /// The id of the node at position `index` of an arena.
    pub fn from_index(index: usize) -> Id {
        Id(index as u32)
    }

    /// Position of the node in the arena.
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// Index of a symbol (state, input, parameter, multiplier) of a graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SymbolId(pub(crate) u32);

impl SymbolId {
    /// Position of the symbol in the graph's symbol table.
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// One-argument operators.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum UnaryOp {
    /// `-a`
    Neg,
    /// `sqrt(a)`
    Sqrt,
    /// `exp(a)`
    Exp,
    /// Natural logarithm.
    Log,
    /// `sin(a)`
    Sin,
    /// `cos(a)`
    Cos,
    /// `tan(a)`
    Tan,
    /// `tanh(a)`
    Tanh,
}

impl UnaryOp {
    /// Applies the operator to a number.
    pub fn apply(self, a: f64) -> f64 {
        match self {
            UnaryOp::Neg => -a,
            UnaryOp::Sqrt => a.sqrt(),
            UnaryOp::Exp => a.exp(),
            UnaryOp::Log => a.ln(),
            UnaryOp::Sin => a.sin(),
            UnaryOp::Cos => a.cos(),
            UnaryOp::Tan => a.tan(),
            UnaryOp::Tanh => a.tanh(),
        }
    }

    /// Name used in messages and in generated code (`runtime::math::<name>`).
    pub fn name(self) -> &'static str {
        match self {
            UnaryOp::Neg => "neg",
            UnaryOp::Sqrt => "sqrt",
            UnaryOp::Exp => "exp",
            UnaryOp::Log => "log",
            UnaryOp::Sin => "sin",
            UnaryOp::Cos => "cos",
            UnaryOp::Tan => "tan",
            UnaryOp::Tanh => "tanh",
        }
    }
}

/// Two-argument operators.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum BinaryOp {
    /// `a + b`
    Add,
    /// `a - b`
    Sub,
    /// `a * b`
    Mul,
    /// `a / b`
    Div,
    /// `atan2(a, b)`: the angle of the point `(b, a)`.
    Atan2,
}

impl BinaryOp {
    /// Applies the operator to two numbers.
    pub fn apply(self, a: f64, b: f64) -> f64 {
        match self {
            BinaryOp::Add => a + b,
            BinaryOp::Sub => a - b,
            BinaryOp::Mul => a * b,
            BinaryOp::Div => a / b,
            BinaryOp::Atan2 => a.atan2(b),
        }
    }

    /// Whether `a op b == b op a`, so operands can be put in a canonical order.
    pub fn is_commutative(self) -> bool {
        matches!(self, BinaryOp::Add | BinaryOp::Mul)
    }

    /// Name used in messages.
    pub fn name(self) -> &'static str {
        match self {
            BinaryOp::Add => "add",
            BinaryOp::Sub => "sub",
            BinaryOp::Mul => "mul",
            BinaryOp::Div => "div",
            BinaryOp::Atan2 => "atan2",
        }
    }
}

/// A node of the DAG.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Node {
    /// A finite constant, stored as its bits (with `-0.0` normalised to `0.0`).
    Const(u64),
    /// A named input of the graph.
    Symbol(SymbolId),
    /// A one-argument operator.
    Unary(UnaryOp, Id),
    /// A two-argument operator.
    Binary(BinaryOp, Id, Id),
    /// `a^n` for an integer `n`.
    PowI(Id, i32),
    /// An expression that could not be built; the index points into the graph's error list.
    /// It propagates through every operator and is reported when the expression is used.
    Invalid(u32),
}

impl Node {
    /// The constant value, if this is a constant.
    pub fn as_const(&self) -> Option<f64> {
        match *self {
            Node::Const(bits) => Some(f64::from_bits(bits)),
            _ => None,
        }
    }

    /// Children of the node, in operand order.
    pub fn children(&self) -> impl Iterator<Item = Id> {
        let (a, b) = match *self {
            Node::Const(_) | Node::Symbol(_) | Node::Invalid(_) => (None, None),
            Node::Unary(_, a) | Node::PowI(a, _) => (Some(a), None),
            Node::Binary(_, a, b) => (Some(a), Some(b)),
        };
        a.into_iter().chain(b)
    }
}
