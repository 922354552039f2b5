//! Structural sparsity patterns of Jacobians and Hessians.
//!
//! The pattern of a derivative matrix is read off its entries: an entry is a structural
//! non-zero unless the differentiation simplified it to the constant `0`. A dependency analysis
//! ([`dependency_pattern`]) gives the conservative superset, used to check the former.

use crate::graph::ExprGraph;
use crate::node::{Id, SymbolId};

/// The positions of the structural non-zeros of an `nrows x ncols` matrix, row-major.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct SparsityPattern {
    /// Number of rows.
    pub nrows: usize,
    /// Number of columns.
    pub ncols: usize,
    /// `(row, col)` of each non-zero, sorted by row then column.
    pub entries: Vec<(usize, usize)>,
}

impl SparsityPattern {
    /// Number of structural non-zeros.
    pub fn nnz(&self) -> usize {
        self.entries.len()
    }

    /// Whether `(row, col)` is a structural non-zero.
    pub fn contains(&self, row: usize, col: usize) -> bool {
        self.entries.binary_search(&(row, col)).is_ok()
    }

    /// Whether every non-zero of `self` is also one of `other`.
    pub fn is_subset_of(&self, other: &SparsityPattern) -> bool {
        self.entries.iter().all(|&(r, c)| other.contains(r, c))
    }
}

/// A sparse matrix of expressions: the pattern and the expression of each non-zero.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SparseExprs {
    /// Where the non-zeros are.
    pub pattern: SparsityPattern,
    /// One expression per entry of `pattern.entries`.
    pub values: Vec<Id>,
}

impl SparseExprs {
    /// Keeps the entries of a dense matrix (rows of expressions) that are not the constant 0;
    /// with `lower_only`, only entries with `row >= col` (the lower triangle of a symmetric matrix).
    pub fn from_dense(g: &ExprGraph, rows: &[Vec<Id>], ncols: usize, lower_only: bool) -> Self {
        let mut entries = Vec::new();
        let mut values = Vec::new();
        for (r, row) in rows.iter().enumerate() {
            for (c, &e) in row.iter().enumerate() {
                if (lower_only && c > r) || g.is_const(e, 0.0) {
                    continue;
                }
                entries.push((r, c));
                values.push(e);
            }
        }
        SparseExprs {
            pattern: SparsityPattern {
                nrows: rows.len(),
                ncols,
                entries,
            },
            values,
        }
    }
}

/// The Jacobian pattern implied by which symbols each output depends on (a superset of the
/// structural pattern: a dependency whose derivative cancels to zero is still listed).
pub fn dependency_pattern(g: &ExprGraph, outputs: &[Id], wrt: &[SymbolId]) -> SparsityPattern {
    let mut entries = Vec::new();
    for (r, &out) in outputs.iter().enumerate() {
        let used = g.symbols_used(&[out]);
        for (c, s) in wrt.iter().enumerate() {
            if used.binary_search(s).is_ok() {
                entries.push((r, c));
            }
        }
    }
    SparsityPattern {
        nrows: outputs.len(),
        ncols: wrt.len(),
        entries,
    }
}
