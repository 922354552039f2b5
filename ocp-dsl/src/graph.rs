//! The expression arena: hash-consed nodes in topological order, a symbol table, and the
//! simplifying constructors (constant folding and the trivial identities).

use indexmap::IndexMap;

use crate::error::OcpError;
use crate::node::{BinaryOp, Id, Node, SymbolId, UnaryOp};

/// What a symbol stands for. The kind decides where a symbol may be used and which kernel
/// argument it becomes in generated code.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SymbolKind {
    /// A state `x`.
    State,
    /// A control `u`.
    Control,
    /// A slack of a soft constraint (a stage input after the controls).
    Slack,
    /// A parameter `p`, the same for every stage of one solve.
    Parameter,
    /// A multiplier or cost scale of a Hessian-of-the-Lagrangian kernel.
    Multiplier,
    /// A symbol with no role in a problem (for stand-alone expressions and tests).
    Free,
}

impl SymbolKind {
    /// Lower-case name used in messages.
    pub fn describe(self) -> &'static str {
        match self {
            SymbolKind::State => "state",
            SymbolKind::Control => "control",
            SymbolKind::Slack => "slack",
            SymbolKind::Parameter => "parameter",
            SymbolKind::Multiplier => "multiplier",
            SymbolKind::Free => "symbol",
        }
    }
}

/// A named input of a graph.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Symbol {
    /// Its name, unique within the graph.
    pub name: String,
    /// What it stands for.
    pub kind: SymbolKind,
}

/// A hash-consed expression DAG: one node per distinct subexpression.
///
/// Node ids are assigned in creation order, so they are deterministic for a deterministic
/// sequence of constructions and every child precedes its parent.
#[derive(Clone, Debug)]
pub struct ExprGraph {
    name: String,
    nodes: Vec<Node>,
    memo: IndexMap<Node, Id>,
    symbols: Vec<Symbol>,
    symbol_nodes: Vec<Id>,
    errors: Vec<OcpError>,
}

impl ExprGraph {
    /// An empty graph; `name` is the problem it belongs to (used in messages).
    pub fn new(name: impl Into<String>) -> Self {
        ExprGraph {
            name: name.into(),
            nodes: Vec::new(),
            memo: IndexMap::new(),
            symbols: Vec::new(),
            symbol_nodes: Vec::new(),
            errors: Vec::new(),
        }
    }

    /// Name of the problem the graph belongs to.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Whether the graph has no nodes.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// The node with id `id`.
    pub fn node(&self, id: Id) -> Node {
        self.nodes[id.index()]
    }

    /// All symbols, in declaration order.
    pub fn symbols(&self) -> &[Symbol] {
        &self.symbols
    }

    /// The symbol `s`.
    pub fn symbol(&self, s: SymbolId) -> &Symbol {
        &self.symbols[s.index()]
    }

    /// The node that stands for symbol `s`.
    pub fn symbol_node(&self, s: SymbolId) -> Id {
        self.symbol_nodes[s.index()]
    }

    /// Looks a symbol up by name.
    pub fn find_symbol(&self, name: &str) -> Option<SymbolId> {
        self.symbols
            .iter()
            .position(|s| s.name == name)
            .map(|i| SymbolId(i as u32))
    }

    /// Declares a new symbol. Names must be unique and usable as identifiers in messages.
    pub fn add_symbol(&mut self, name: &str, kind: SymbolKind) -> Result<SymbolId, OcpError> {
        if name.is_empty() || name.chars().any(char::is_whitespace) {
            return Err(OcpError::InvalidName {
                name: name.to_owned(),
                reason: "names must be non-empty and contain no whitespace".to_owned(),
            });
        }
        if let Some(existing) = self.find_symbol(name) {
            return Err(OcpError::DuplicateName {
                name: name.to_owned(),
                problem: self.name.clone(),
                existing: self.symbol(existing).kind.describe().to_owned(),
            });
        }
        let s = SymbolId(self.symbols.len() as u32);
        self.symbols.push(Symbol {
            name: name.to_owned(),
            kind,
        });
        let id = self.intern(Node::Symbol(s));
        self.symbol_nodes.push(id);
        Ok(s)
    }

    /// The error carried by an invalid node.
    pub fn error(&self, id: Id) -> Option<&OcpError> {
        match self.node(id) {
            Node::Invalid(e) => self.errors.get(e as usize),
            _ => None,
        }
    }

    /// A node standing for `error`; it propagates through every operator built on it.
    pub fn invalid(&mut self, error: OcpError) -> Id {
        let index = self.errors.len() as u32;
        self.errors.push(error);
        self.intern(Node::Invalid(index))
    }

    fn intern(&mut self, node: Node) -> Id {
        if let Some(&id) = self.memo.get(&node) {
            return id;
        }
        let id = Id(self.nodes.len() as u32);
        self.nodes.push(node);
        let _ = self.memo.insert(node, id);
        id
    }

    /// A constant; NaN and infinities give an invalid node naming the constant.
    pub fn constant(&mut self, value: f64) -> Id {
        self.constant_in(value, || format!("the literal {value}"))
    }

    fn constant_in(&mut self, value: f64, context: impl FnOnce() -> String) -> Id {
        if !value.is_finite() {
            let context = format!("{} of problem \"{}\"", context(), self.name);
            return self.invalid(OcpError::NonFiniteConstant { context });
        }
        // -0.0 and 0.0 are one node: x * 0 and 0 must share.
        let value = if value == 0.0 { 0.0 } else { value };
        self.intern(Node::Const(value.to_bits()))
    }

    /// The constant value of `id`, if it is a constant.
    pub fn as_const(&self, id: Id) -> Option<f64> {
        self.node(id).as_const()
    }

    /// Whether `id` is the constant `value`.
    pub fn is_const(&self, id: Id, value: f64) -> bool {
        self.as_const(id) == Some(value)
    }

    fn is_invalid(&self, id: Id) -> bool {
        matches!(self.node(id), Node::Invalid(_))
    }

    /// `op(a)`, simplified.
    pub fn unary(&mut self, op: UnaryOp, a: Id) -> Id {
        if self.is_invalid(a) {
            return a;
        }
        if let Some(c) = self.as_const(a) {
            return self.constant_in(op.apply(c), || {
                format!("constant folding of {}({c})", op.name())
            });
        }
        match (op, self.node(a)) {
            (UnaryOp::Neg, Node::Unary(UnaryOp::Neg, inner)) => inner,
            (UnaryOp::Neg, Node::Binary(BinaryOp::Sub, l, r)) => self.binary(BinaryOp::Sub, r, l),
            _ => self.intern(Node::Unary(op, a)),
        }
    }

    /// `op(a, b)`, simplified, with commutative operands in canonical (id) order.
    pub fn binary(&mut self, op: BinaryOp, a: Id, b: Id) -> Id {
        if self.is_invalid(a) {
            return a;
        }
        if self.is_invalid(b) {
            return b;
        }
        if let (Some(x), Some(y)) = (self.as_const(a), self.as_const(b)) {
            return self.constant_in(op.apply(x, y), || {
                format!("constant folding of {}({x}, {y})", op.name())
            });
        }
        let neg_inner = |g: &Self, id: Id| match g.node(id) {
            Node::Unary(UnaryOp::Neg, inner) => Some(inner),
            _ => None,
        };
        match op {
            BinaryOp::Add => {
                if self.is_const(a, 0.0) {
                    return b;
                }
                if self.is_const(b, 0.0) {
                    return a;
                }
                if let Some(nb) = neg_inner(self, b) {
                    return self.binary(BinaryOp::Sub, a, nb);
                }
                if let Some(na) = neg_inner(self, a) {
                    return self.binary(BinaryOp::Sub, b, na);
                }
            }
            BinaryOp::Sub => {
                if self.is_const(b, 0.0) {
                    return a;
                }
                if self.is_const(a, 0.0) {
                    return self.unary(UnaryOp::Neg, b);
                }
                if a == b {
                    return self.constant(0.0);
                }
                if let Some(nb) = neg_inner(self, b) {
                    return self.binary(BinaryOp::Add, a, nb);
                }
            }
            BinaryOp::Mul => {
                if self.is_const(a, 0.0) || self.is_const(b, 0.0) {
                    return self.constant(0.0);
                }
                if self.is_const(a, 1.0) {
                    return b;
                }
                if self.is_const(b, 1.0) {
                    return a;
                }
                if self.is_const(a, -1.0) {
                    return self.unary(UnaryOp::Neg, b);
                }
                if self.is_const(b, -1.0) {
                    return self.unary(UnaryOp::Neg, a);
                }
                if a == b {
                    return self.powi(a, 2);
                }
                if let (Some(na), Some(nb)) = (neg_inner(self, a), neg_inner(self, b)) {
                    return self.binary(BinaryOp::Mul, na, nb);
                }
                // c1 * (c2 * y) = (c1 c2) * y, so chains of constant factors fold.
                for (c, other) in [(a, b), (b, a)] {
                    if let (Some(c1), Some((c2, y))) =
                        (self.as_const(c), self.constant_factor(other))
                    {
                        let k = self.constant(c1 * c2);
                        return self.mul(k, y);
                    }
                }
            }
            BinaryOp::Div => {
                if self.is_const(b, 1.0) {
                    return a;
                }
                if self.is_const(b, -1.0) {
                    return self.unary(UnaryOp::Neg, a);
                }
                if self.is_const(a, 0.0) && self.as_const(b).is_none() {
                    return self.constant(0.0);
                }
            }
            BinaryOp::Atan2 => {}
        }
        let (a, b) = if op.is_commutative() && b < a {
            (b, a)
        } else {
            (a, b)
        };
        self.intern(Node::Binary(op, a, b))
    }

    /// `(c, y)` if `id` is the product `c * y` of a constant and another expression.
    fn constant_factor(&self, id: Id) -> Option<(f64, Id)> {
        match self.node(id) {
            Node::Binary(BinaryOp::Mul, p, q) => match (self.as_const(p), self.as_const(q)) {
                (Some(c), None) => Some((c, q)),
                (None, Some(c)) => Some((c, p)),
                _ => None,
            },
            _ => None,
        }
    }

    /// `a^n` for an integer `n`, simplified.
    pub fn powi(&mut self, a: Id, n: i32) -> Id {
        if self.is_invalid(a) {
            return a;
        }
        match n {
            0 => return self.constant(1.0),
            1 => return a,
            _ => {}
        }
        if let Some(c) = self.as_const(a) {
            return self.constant_in(c.powi(n), || format!("constant folding of powi({c}, {n})"));
        }
        if let Node::PowI(inner, m) = self.node(a)
            && let Some(mn) = m.checked_mul(n)
        {
            return self.powi(inner, mn);
        }
        self.intern(Node::PowI(a, n))
    }

    /// `a + b`
    pub fn add(&mut self, a: Id, b: Id) -> Id {
        self.binary(BinaryOp::Add, a, b)
    }

    /// `a - b`
    pub fn sub(&mut self, a: Id, b: Id) -> Id {
        self.binary(BinaryOp::Sub, a, b)
    }

    /// `a * b`
    pub fn mul(&mut self, a: Id, b: Id) -> Id {
        self.binary(BinaryOp::Mul, a, b)
    }

    /// `a / b`
    pub fn div(&mut self, a: Id, b: Id) -> Id {
        self.binary(BinaryOp::Div, a, b)
    }

    /// `-a`
    pub fn neg(&mut self, a: Id) -> Id {
        self.unary(UnaryOp::Neg, a)
    }

    /// `c * a` for a constant `c`.
    pub fn scale(&mut self, c: f64, a: Id) -> Id {
        let c = self.constant(c);
        self.mul(c, a)
    }

    /// The sum of `terms` (0 when empty), added left to right.
    pub fn sum(&mut self, terms: impl IntoIterator<Item = Id>) -> Id {
        let zero = self.constant(0.0);
        terms.into_iter().fold(zero, |acc, t| self.add(acc, t))
    }

    /// Marks every node that `roots` depend on; `mask[id]` is true for reachable nodes.
    pub fn reachable(&self, roots: &[Id]) -> Vec<bool> {
        let mut mask = vec![false; self.nodes.len()];
        let mut stack: Vec<Id> = roots.to_vec();
        while let Some(id) = stack.pop() {
            if std::mem::replace(&mut mask[id.index()], true) {
                continue;
            }
            stack.extend(self.node(id).children());
        }
        mask
    }

    /// The first error carried by any of `roots`, if one of them is invalid.
    pub fn first_error(&self, roots: &[Id]) -> Option<&OcpError> {
        roots.iter().find_map(|&r| self.error(r))
    }

    /// The symbols that `roots` depend on, in symbol order.
    pub fn symbols_used(&self, roots: &[Id]) -> Vec<SymbolId> {
        let mask = self.reachable(roots);
        let mut used: Vec<SymbolId> = mask
            .iter()
            .enumerate()
            .filter(|&(_, &m)| m)
            .filter_map(|(i, _)| match self.nodes[i] {
                Node::Symbol(s) => Some(s),
                _ => None,
            })
            .collect();
        used.sort();
        used
    }

    /// Replaces symbols by expressions: `map[s]` is the replacement of symbol `s`, `None` keeps it.
    pub fn substitute(&mut self, roots: &[Id], map: &[Option<Id>]) -> Vec<Id> {
        let mask = self.reachable(roots);
        let mut image: Vec<Option<Id>> = vec![None; mask.len()];
        for i in 0..mask.len() {
            if !mask[i] {
                continue;
            }
            let id = Id(i as u32);
            let get = |image: &[Option<Id>], c: Id| image[c.index()].unwrap_or(c);
            let new = match self.node(id) {
                Node::Const(_) | Node::Invalid(_) => id,
                Node::Symbol(s) => map.get(s.index()).copied().flatten().unwrap_or(id),
                Node::Unary(op, a) => {
                    let a = get(&image, a);
                    self.unary(op, a)
                }
                Node::Binary(op, a, b) => {
                    let (a, b) = (get(&image, a), get(&image, b));
                    self.binary(op, a, b)
                }
                Node::PowI(a, n) => {
                    let a = get(&image, a);
                    self.powi(a, n)
                }
            };
            image[i] = Some(new);
        }
        roots
            .iter()
            .map(|r| image[r.index()].unwrap_or(*r))
            .collect()
    }

    /// Number of nodes of `roots` if every shared subexpression were written out again
    /// (the size of the expression trees before common-subexpression elimination), saturating.
    pub fn tree_size(&self, roots: &[Id]) -> u64 {
        let mask = self.reachable(roots);
        let mut size = vec![0u64; mask.len()];
        for i in 0..mask.len() {
            if mask[i] {
                size[i] = self.nodes[i]
                    .children()
                    .fold(1u64, |acc, c| acc.saturating_add(size[c.index()]));
            }
        }
        roots
            .iter()
            .fold(0u64, |acc, r| acc.saturating_add(size[r.index()]))
    }

    /// Number of distinct nodes that `roots` depend on (the DAG after CSE).
    pub fn dag_size(&self, roots: &[Id]) -> usize {
        self.reachable(roots).iter().filter(|&&m| m).count()
    }
}
