//! Errors of the DSL. Every message names the offending symbol, constraint or problem.

use thiserror::Error;

/// What went wrong while building or validating an optimal-control problem.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum OcpError {
    /// A vector had the wrong length.
    #[error("{what}: expected {expected} entries, got {got}")]
    DimensionMismatch {
        /// What was being given (`"dynamics of problem \"dock\""`, ...).
        what: String,
        /// Length required.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// A name was looked up but never declared.
    #[error("unknown symbol `{name}` in problem \"{problem}\"")]
    UnknownSymbol {
        /// The name looked up.
        name: String,
        /// The problem it was looked up in.
        problem: String,
    },
    /// A symbol or constraint name was declared twice.
    #[error("duplicate name `{name}` in problem \"{problem}\" (already a {existing})")]
    DuplicateName {
        /// The repeated name.
        name: String,
        /// The problem.
        problem: String,
        /// What the name already denotes (`"state"`, `"constraint"`, ...).
        existing: String,
    },
    /// An empty or otherwise unusable name.
    #[error("invalid name `{name}`: {reason}")]
    InvalidName {
        /// The name given.
        name: String,
        /// Why it is not allowed.
        reason: String,
    },
    /// An expression built in one problem was used in another.
    #[error(
        "expression uses symbol `{symbol}` of problem \"{found}\" inside problem \"{expected}\""
    )]
    ForeignExpression {
        /// The problem the expression was given to.
        expected: String,
        /// The problem the symbol belongs to.
        found: String,
        /// A symbol of the foreign expression.
        symbol: String,
    },
    /// A NaN or infinite constant (or a constant expression that folds to one).
    #[error("non-finite constant in {context}")]
    NonFiniteConstant {
        /// Where the constant appeared.
        context: String,
    },
    /// A non-finite number where a finite one is required (time step, weight, rate, ...).
    #[error("{what} must be finite, got {value}")]
    NonFiniteValue {
        /// What was given.
        what: String,
        /// The value.
        value: f64,
    },
    /// The horizon must have at least one stage.
    #[error("problem \"{problem}\": horizon must be at least 1, got 0")]
    ZeroHorizon {
        /// The problem.
        problem: String,
    },
    /// The sampling time must be positive.
    #[error("problem \"{problem}\": dt must be > 0, got {dt}")]
    NonPositiveDt {
        /// The problem.
        problem: String,
        /// The value given.
        dt: f64,
    },
    /// A discrete-time CBF decay rate outside `(0, 1]`.
    #[error("CBF constraint `{constraint}`: rate must lie in (0, 1], got {rate}")]
    CbfRateOutOfRange {
        /// The constraint.
        constraint: String,
        /// The value given.
        rate: f64,
    },
    /// The weight of a soft constraint must be positive.
    #[error("soft constraint `{constraint}`: slack weight must be > 0, got {weight}")]
    NonPositiveSlackWeight {
        /// The constraint.
        constraint: String,
        /// The value given.
        weight: f64,
    },
    /// A lower bound above its upper bound.
    #[error("bounds of `{name}`: lower bound {lb} is above upper bound {ub}")]
    InvertedBounds {
        /// The bounded symbol or constraint.
        name: String,
        /// Lower bound.
        lb: f64,
        /// Upper bound.
        ub: f64,
    },
    /// A NaN bound.
    #[error("bounds of `{name}`: NaN is not a bound (use +-inf for none)")]
    NanBound {
        /// The bounded symbol or constraint.
        name: String,
    },
    /// A symbol was used where its kind is not allowed (a control in the terminal cost, ...).
    #[error("{context} may not depend on {kind} `{symbol}`")]
    SymbolNotAllowed {
        /// Where it was used.
        context: String,
        /// The kind of symbol (`"control"`, ...).
        kind: String,
        /// The symbol.
        symbol: String,
    },
    /// A parameter was referenced by name but never declared.
    #[error("parameter `{name}` is used in {used_in} but never declared")]
    UndeclaredParameter {
        /// The parameter.
        name: String,
        /// Where it is used.
        used_in: String,
    },
    /// Something the problem needs was not given.
    #[error("problem \"{problem}\": {what} not given")]
    Missing {
        /// The problem.
        problem: String,
        /// What is missing (`"dynamics"`, `"horizon"`, ...).
        what: String,
    },
    /// Something was given twice.
    #[error("problem \"{problem}\": {what} given twice")]
    GivenTwice {
        /// The problem.
        problem: String,
        /// What was repeated.
        what: String,
    },
    /// An integrator with zero sub-steps.
    #[error("integrator of problem \"{problem}\": at least one sub-step is needed")]
    ZeroSubsteps {
        /// The problem.
        problem: String,
    },
}
