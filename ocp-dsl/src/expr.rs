//! [`Expr`]: a handle to a node of a shared graph, with operator overloading and the elementary
//! functions. Expressions of one problem share one graph; combining expressions of two problems
//! gives an invalid expression that is reported (naming the foreign symbol) when it is used.

use std::cell::RefCell;
use std::fmt;
use std::ops::{Add, Div, Mul, Neg, Sub};
use std::rc::Rc;

use crate::error::OcpError;
use crate::graph::{ExprGraph, SymbolKind};
use crate::node::{BinaryOp, Id, Node, SymbolId, UnaryOp};

/// A graph shared by the expressions of one problem.
pub type SharedGraph = Rc<RefCell<ExprGraph>>;

/// A symbolic scalar expression.
#[derive(Clone)]
pub struct Expr {
    graph: SharedGraph,
    id: Id,
}

impl fmt::Debug for Expr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Expr({})", self.to_infix())
    }
}

impl Expr {
    pub(crate) fn from_parts(graph: SharedGraph, id: Id) -> Self {
        Expr { graph, id }
    }

    /// A fresh graph for stand-alone expressions (outside an [`OcpBuilder`](crate::OcpBuilder)).
    pub fn new_graph(name: &str) -> SharedGraph {
        Rc::new(RefCell::new(ExprGraph::new(name)))
    }

    /// Declares a free symbol in `graph` (for stand-alone expressions and tests).
    pub fn symbol(graph: &SharedGraph, name: &str) -> Result<Expr, OcpError> {
        let s = graph.borrow_mut().add_symbol(name, SymbolKind::Free)?;
        Ok(Self::of_symbol(graph, s))
    }

    pub(crate) fn of_symbol(graph: &SharedGraph, s: SymbolId) -> Expr {
        let id = graph.borrow().symbol_node(s);
        Expr::from_parts(graph.clone(), id)
    }

    /// A constant in the same graph as `self`.
    pub fn constant_like(&self, value: f64) -> Expr {
        let id = self.graph.borrow_mut().constant(value);
        self.with_id(id)
    }

    /// A constant in `graph`.
    pub fn constant(graph: &SharedGraph, value: f64) -> Expr {
        let id = graph.borrow_mut().constant(value);
        Expr::from_parts(graph.clone(), id)
    }

    /// The node id within the graph.
    pub fn id(&self) -> Id {
        self.id
    }

    /// The graph the expression lives in.
    pub fn graph(&self) -> &SharedGraph {
        &self.graph
    }

    /// Whether both expressions live in the same graph.
    pub fn same_graph(&self, other: &Expr) -> bool {
        Rc::ptr_eq(&self.graph, &other.graph)
    }

    /// The constant value, if the expression folded to a constant.
    pub fn as_const(&self) -> Option<f64> {
        self.graph.borrow().as_const(self.id)
    }

    /// The error carried by the expression, if it could not be built.
    pub fn error(&self) -> Option<OcpError> {
        self.graph.borrow().error(self.id).cloned()
    }

    fn with_id(&self, id: Id) -> Expr {
        Expr::from_parts(self.graph.clone(), id)
    }

    fn unary(&self, op: UnaryOp) -> Expr {
        let id = self.graph.borrow_mut().unary(op, self.id);
        self.with_id(id)
    }

    /// The id of `other` in `self`'s graph, or an invalid node naming a foreign symbol.
    fn operand(&self, other: &Expr) -> Id {
        if self.same_graph(other) {
            return other.id;
        }
        let foreign = other.graph.borrow();
        let symbol = foreign.symbols_used(&[other.id]).first().map_or_else(
            || "<constant>".to_owned(),
            |&s| foreign.symbol(s).name.clone(),
        );
        let error = OcpError::ForeignExpression {
            expected: self.graph.borrow().name().to_owned(),
            found: foreign.name().to_owned(),
            symbol,
        };
        drop(foreign);
        self.graph.borrow_mut().invalid(error)
    }

    fn binary(&self, op: BinaryOp, other: &Expr) -> Expr {
        let b = self.operand(other);
        let id = self.graph.borrow_mut().binary(op, self.id, b);
        self.with_id(id)
    }

    /// `sqrt(self)`
    pub fn sqrt(&self) -> Expr {
        self.unary(UnaryOp::Sqrt)
    }
    /// `exp(self)`
    pub fn exp(&self) -> Expr {
        self.unary(UnaryOp::Exp)
    }
    /// Natural logarithm.
    pub fn ln(&self) -> Expr {
        self.unary(UnaryOp::Log)
    }
    /// `sin(self)`
    pub fn sin(&self) -> Expr {
        self.unary(UnaryOp::Sin)
    }
    /// `cos(self)`
    pub fn cos(&self) -> Expr {
        self.unary(UnaryOp::Cos)
    }
    /// `tan(self)`
    pub fn tan(&self) -> Expr {
        self.unary(UnaryOp::Tan)
    }
    /// `tanh(self)`
    pub fn tanh(&self) -> Expr {
        self.unary(UnaryOp::Tanh)
    }
    /// `self^n` for an integer `n`.
    pub fn powi(&self, n: i32) -> Expr {
        let id = self.graph.borrow_mut().powi(self.id, n);
        self.with_id(id)
    }
    /// `atan2(self, x)`: the angle of the point `(x, self)`.
    pub fn atan2(&self, x: &Expr) -> Expr {
        self.binary(BinaryOp::Atan2, x)
    }
    /// `sqrt(self^2 + other^2)`; its derivative is undefined at the origin (see [`Expr::hypot_smooth`]).
    pub fn hypot(&self, other: &Expr) -> Expr {
        (self.powi(2) + other.powi(2)).sqrt()
    }
    /// `sqrt(self^2 + other^2 + eps^2)`: smooth everywhere, safe at the origin for `eps > 0`.
    pub fn hypot_smooth(&self, other: &Expr, eps: f64) -> Expr {
        (self.powi(2) + other.powi(2) + eps * eps).sqrt()
    }

    /// Writes the expression in infix form (shared subexpressions repeated; for messages and tests).
    pub fn to_infix(&self) -> String {
        let g = self.graph.borrow();
        infix(&g, self.id)
    }
}

fn infix(g: &ExprGraph, id: Id) -> String {
    match g.node(id) {
        Node::Const(bits) => format!("{}", f64::from_bits(bits)),
        Node::Symbol(s) => g.symbol(s).name.clone(),
        Node::Unary(UnaryOp::Neg, a) => format!("(-{})", infix(g, a)),
        Node::Unary(op, a) => format!("{}({})", op.name(), infix(g, a)),
        Node::Binary(BinaryOp::Atan2, a, b) => format!("atan2({}, {})", infix(g, a), infix(g, b)),
        Node::Binary(op, a, b) => {
            let sign = match op {
                BinaryOp::Add => "+",
                BinaryOp::Sub => "-",
                BinaryOp::Mul => "*",
                _ => "/",
            };
            format!("({} {sign} {})", infix(g, a), infix(g, b))
        }
        Node::PowI(a, n) => format!("{}^{n}", infix(g, a)),
        Node::Invalid(_) => "<invalid>".to_owned(),
    }
}

/// `sqrt(sum v_i^2 + eps^2)`: the Euclidean norm, smooth at zero when `eps > 0`.
/// Returns `None` for an empty slice (there is no graph to put the result in).
pub fn norm2(v: &[Expr], eps: f64) -> Option<Expr> {
    let (first, rest) = v.split_first()?;
    let squares = rest.iter().fold(first.powi(2), |acc, e| acc + e.powi(2));
    Some(if eps == 0.0 {
        squares.sqrt()
    } else {
        (squares + eps * eps).sqrt()
    })
}

macro_rules! binary_operator {
    ($trait:ident, $method:ident, $op:expr) => {
        impl $trait<&Expr> for &Expr {
            type Output = Expr;
            fn $method(self, rhs: &Expr) -> Expr {
                self.binary($op, rhs)
            }
        }
        impl $trait<Expr> for Expr {
            type Output = Expr;
            fn $method(self, rhs: Expr) -> Expr {
                (&self).binary($op, &rhs)
            }
        }
        impl $trait<&Expr> for Expr {
            type Output = Expr;
            fn $method(self, rhs: &Expr) -> Expr {
                (&self).binary($op, rhs)
            }
        }
        impl $trait<Expr> for &Expr {
            type Output = Expr;
            fn $method(self, rhs: Expr) -> Expr {
                self.binary($op, &rhs)
            }
        }
        impl $trait<f64> for &Expr {
            type Output = Expr;
            fn $method(self, rhs: f64) -> Expr {
                let c = self.constant_like(rhs);
                self.binary($op, &c)
            }
        }
        impl $trait<f64> for Expr {
            type Output = Expr;
            fn $method(self, rhs: f64) -> Expr {
                let c = self.constant_like(rhs);
                (&self).binary($op, &c)
            }
        }
        impl $trait<&Expr> for f64 {
            type Output = Expr;
            fn $method(self, rhs: &Expr) -> Expr {
                rhs.constant_like(self).binary($op, rhs)
            }
        }
        impl $trait<Expr> for f64 {
            type Output = Expr;
            fn $method(self, rhs: Expr) -> Expr {
                rhs.constant_like(self).binary($op, &rhs)
            }
        }
    };
}

binary_operator!(Add, add, BinaryOp::Add);
binary_operator!(Sub, sub, BinaryOp::Sub);
binary_operator!(Mul, mul, BinaryOp::Mul);
binary_operator!(Div, div, BinaryOp::Div);

impl Neg for &Expr {
    type Output = Expr;
    fn neg(self) -> Expr {
        self.unary(UnaryOp::Neg)
    }
}

impl Neg for Expr {
    type Output = Expr;
    fn neg(self) -> Expr {
        self.unary(UnaryOp::Neg)
    }
}
