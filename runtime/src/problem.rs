//! The boundary between generated problems and the solver: [`OcpProblem`].
//!
//! A problem has `N` stages with state `x` (`NX`), stage input `u` (`NU`: the controls followed by
//! `NS` slack variables of soft constraints) and one parameter vector `p` (`NP`) per solve:
//!
//! ```text
//! min  sum_{k<N} l(x_k, u_k, p) + l_N(x_N, p)
//! s.t. x_{k+1} = F(x_k, u_k, p),      x_0 given,
//!      X_LB <= x_k <= X_UB (k = 1..N),   U_LB <= u_k <= U_UB (k < N),
//!      G_LB <= g(x_k, u_k, p) <= G_UB (k < N),   G_TERMINAL_LB <= g_N(x_N, p) <= G_TERMINAL_UB.
//! ```
//!
//! Derivative kernels write only structural non-zeros, in the order of the `*_ROWS` / `*_COLS`
//! tables. Jacobians are taken with respect to `[x; u]` (stage) or `x` (terminal); Hessians are the
//! lower triangle (`row >= col`) of the Hessian of the Lagrangian
//! `sigma * l + lam_f' F + lam_g' g` with respect to `[x; u]`.

/// Why a kernel could not be evaluated: the only failure is a slice of the wrong length.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelError {
    /// A slice argument did not have the length the problem was generated for.
    Dimension {
        /// Name of the kernel argument (`"x"`, `"u"`, `"p"`, `"out"`, ...).
        argument: &'static str,
        /// Length the kernel was generated for.
        expected: usize,
        /// Length that was passed.
        got: usize,
    },
}

impl core::fmt::Display for KernelError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            KernelError::Dimension {
                argument,
                expected,
                got,
            } => write!(
                f,
                "argument `{argument}` has length {got}, the problem expects {expected}"
            ),
        }
    }
}

/// Views a slice as a fixed-size array, or says which argument had the wrong length.
pub fn as_array<'a, const K: usize>(
    values: &'a [f64],
    argument: &'static str,
) -> Result<&'a [f64; K], KernelError> {
    let got = values.len();
    values.try_into().map_err(|_| KernelError::Dimension {
        argument,
        expected: K,
        got,
    })
}

/// Mutable counterpart of [`as_array`].
pub fn as_array_mut<'a, const K: usize>(
    values: &'a mut [f64],
    argument: &'static str,
) -> Result<&'a mut [f64; K], KernelError> {
    let got = values.len();
    values.try_into().map_err(|_| KernelError::Dimension {
        argument,
        expected: K,
        got,
    })
}

/// A discrete-time optimal-control problem with exact first and second derivatives, as emitted
/// by `codegen`. All kernels are allocation-free and check only slice lengths.
pub trait OcpProblem {
    /// Problem name as given to the DSL.
    const NAME: &'static str;
    /// Number of states.
    const NX: usize;
    /// Number of stage inputs: controls followed by slacks.
    const NU: usize;
    /// Number of slack variables (the last `NS` stage inputs).
    const NS: usize;
    /// Number of parameters.
    const NP: usize;
    /// Horizon length (number of stages with an input).
    const N: usize;
    /// Sampling time of one stage in seconds.
    const DT: f64;
    /// Number of stage constraints `g`.
    const NG: usize;
    /// Number of terminal constraints `g_N`.
    const NG_TERMINAL: usize;

    /// State names, in order.
    const STATE_NAMES: &'static [&'static str];
    /// Stage input names (controls, then slacks), in order.
    const INPUT_NAMES: &'static [&'static str];
    /// Parameter names, in order.
    const PARAMETER_NAMES: &'static [&'static str];
    /// Stage constraint names, in order.
    const STAGE_CONSTRAINT_NAMES: &'static [&'static str];
    /// Terminal constraint names, in order.
    const TERMINAL_CONSTRAINT_NAMES: &'static [&'static str];

    /// Lower state bounds (`-inf` where unbounded).
    const X_LB: &'static [f64];
    /// Upper state bounds (`+inf` where unbounded).
    const X_UB: &'static [f64];
    /// Lower input bounds.
    const U_LB: &'static [f64];
    /// Upper input bounds.
    const U_UB: &'static [f64];
    /// Lower stage-constraint bounds.
    const G_LB: &'static [f64];
    /// Upper stage-constraint bounds.
    const G_UB: &'static [f64];
    /// Lower terminal-constraint bounds.
    const G_TERMINAL_LB: &'static [f64];
    /// Upper terminal-constraint bounds.
    const G_TERMINAL_UB: &'static [f64];

    /// Rows of the dynamics Jacobian non-zeros (`NX x (NX + NU)`).
    const JAC_DYNAMICS_ROWS: &'static [u16];
    /// Columns of the dynamics Jacobian non-zeros.
    const JAC_DYNAMICS_COLS: &'static [u16];
    /// Rows of the stage-constraint Jacobian non-zeros (`NG x (NX + NU)`).
    const JAC_STAGE_CONSTRAINTS_ROWS: &'static [u16];
    /// Columns of the stage-constraint Jacobian non-zeros.
    const JAC_STAGE_CONSTRAINTS_COLS: &'static [u16];
    /// Rows of the terminal-constraint Jacobian non-zeros (`NG_TERMINAL x NX`).
    const JAC_TERMINAL_CONSTRAINTS_ROWS: &'static [u16];
    /// Columns of the terminal-constraint Jacobian non-zeros.
    const JAC_TERMINAL_CONSTRAINTS_COLS: &'static [u16];
    /// Rows of the stage-cost gradient non-zeros (indices into `[x; u]`).
    const GRAD_STAGE_COST_ROWS: &'static [u16];
    /// Rows of the terminal-cost gradient non-zeros (indices into `x`).
    const GRAD_TERMINAL_COST_ROWS: &'static [u16];
    /// Rows of the stage Hessian-of-the-Lagrangian non-zeros (lower triangle).
    const HESS_STAGE_ROWS: &'static [u16];
    /// Columns of the stage Hessian-of-the-Lagrangian non-zeros.
    const HESS_STAGE_COLS: &'static [u16];
    /// Rows of the terminal Hessian-of-the-Lagrangian non-zeros (lower triangle).
    const HESS_TERMINAL_ROWS: &'static [u16];
    /// Columns of the terminal Hessian-of-the-Lagrangian non-zeros.
    const HESS_TERMINAL_COLS: &'static [u16];

    /// `out = F(x, u, p)`, the state after one stage.
    fn dynamics(x: &[f64], u: &[f64], p: &[f64], out: &mut [f64]) -> Result<(), KernelError>;
    /// Non-zeros of `dF/d[x; u]`.
    fn dynamics_jacobian(
        x: &[f64],
        u: &[f64],
        p: &[f64],
        out: &mut [f64],
    ) -> Result<(), KernelError>;
    /// Stage cost `l(x, u, p)`.
    fn stage_cost(x: &[f64], u: &[f64], p: &[f64]) -> Result<f64, KernelError>;
    /// Non-zeros of `dl/d[x; u]`.
    fn stage_cost_gradient(
        x: &[f64],
        u: &[f64],
        p: &[f64],
        out: &mut [f64],
    ) -> Result<(), KernelError>;
    /// Terminal cost `l_N(x, p)`.
    fn terminal_cost(x: &[f64], p: &[f64]) -> Result<f64, KernelError>;
    /// Non-zeros of `dl_N/dx`.
    fn terminal_cost_gradient(x: &[f64], p: &[f64], out: &mut [f64]) -> Result<(), KernelError>;
    /// Stage constraints `g(x, u, p)`.
    fn stage_constraints(
        x: &[f64],
        u: &[f64],
        p: &[f64],
        out: &mut [f64],
    ) -> Result<(), KernelError>;
    /// Non-zeros of `dg/d[x; u]`.
    fn stage_constraints_jacobian(
        x: &[f64],
        u: &[f64],
        p: &[f64],
        out: &mut [f64],
    ) -> Result<(), KernelError>;
    /// Terminal constraints `g_N(x, p)`.
    fn terminal_constraints(x: &[f64], p: &[f64], out: &mut [f64]) -> Result<(), KernelError>;
    /// Non-zeros of `dg_N/dx`.
    fn terminal_constraints_jacobian(
        x: &[f64],
        p: &[f64],
        out: &mut [f64],
    ) -> Result<(), KernelError>;
    /// Non-zeros (lower triangle) of the Hessian of
    /// `sigma * l + lam_dynamics' F + lam_constraints' g` with respect to `[x; u]`.
    fn stage_hessian_lagrangian(
        x: &[f64],
        u: &[f64],
        p: &[f64],
        lam_dynamics: &[f64],
        lam_constraints: &[f64],
        sigma: f64,
        out: &mut [f64],
    ) -> Result<(), KernelError>;
    /// Non-zeros (lower triangle) of the Hessian of `sigma * l_N + lam_constraints' g_N`
    /// with respect to `x`.
    fn terminal_hessian_lagrangian(
        x: &[f64],
        p: &[f64],
        lam_constraints: &[f64],
        sigma: f64,
        out: &mut [f64],
    ) -> Result<(), KernelError>;
}
