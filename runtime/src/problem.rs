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

    /// Everything the SQP evaluates at a stage per iteration, one part after the other in the
    /// layout of [`StageLinearization`]: `F`, the non-zeros of `dF/d[x; u]`, `l`, the non-zeros
    /// of `dl/d[x; u]`, `g`, the non-zeros of `dg/d[x; u]` and those of the Hessian of the
    /// Lagrangian. Generated problems compute it in one pass, sharing the subexpressions of
    /// the parts; this default calls the separate kernels.
    ///
    /// # Errors
    /// A slice of the wrong length; `out` must have [`StageLinearization::len`] entries.
    fn stage_linearization(
        x: &[f64],
        u: &[f64],
        p: &[f64],
        lam_dynamics: &[f64],
        lam_constraints: &[f64],
        sigma: f64,
        out: &mut [f64],
    ) -> Result<(), KernelError> {
        stage_linearization_by_parts::<Self>(x, u, p, lam_dynamics, lam_constraints, sigma, out)
    }

    /// The values the line search evaluates at a stage, one after the other: `F` (`NX`
    /// entries), `l` (one) and `g` (`NG`). Generated problems compute them in one pass, sharing
    /// the subexpressions of the parts; this default calls the separate kernels.
    ///
    /// # Errors
    /// A slice of the wrong length; `out` must have `NX + 1 + NG` entries.
    fn stage_values(x: &[f64], u: &[f64], p: &[f64], out: &mut [f64]) -> Result<(), KernelError> {
        stage_values_by_parts::<Self>(x, u, p, out)
    }
}

/// [`OcpProblem::stage_values`] from the separate kernels of `P`, each writing its part of
/// `out` (the default of the method).
///
/// # Errors
/// A slice of the wrong length.
pub fn stage_values_by_parts<P: OcpProblem + ?Sized>(
    x: &[f64],
    u: &[f64],
    p: &[f64],
    out: &mut [f64],
) -> Result<(), KernelError> {
    let expected = P::NX + 1 + P::NG;
    if out.len() != expected {
        return Err(KernelError::Dimension {
            argument: "out",
            expected,
            got: out.len(),
        });
    }
    let (f, rest) = out.split_at_mut(P::NX);
    let (cost, g) = rest.split_at_mut(1);
    P::dynamics(x, u, p, f)?;
    cost[0] = P::stage_cost(x, u, p)?;
    P::stage_constraints(x, u, p, g)
}

/// [`OcpProblem::stage_linearization`] from the separate kernels of `P`, each writing its part
/// of `out` in the layout of [`StageLinearization`] (the default of the method).
///
/// # Errors
/// A slice of the wrong length.
pub fn stage_linearization_by_parts<P: OcpProblem + ?Sized>(
    x: &[f64],
    u: &[f64],
    p: &[f64],
    lam_dynamics: &[f64],
    lam_constraints: &[f64],
    sigma: f64,
    out: &mut [f64],
) -> Result<(), KernelError> {
    let layout = StageLinearization::of::<P>();
    let expected = layout.len();
    if out.len() != expected {
        return Err(KernelError::Dimension {
            argument: "out",
            expected,
            got: out.len(),
        });
    }
    let (f, rest) = out.split_at_mut(layout.jac_dynamics.start);
    let (jac_f, rest) = rest.split_at_mut(layout.jac_dynamics.len());
    let (cost, rest) = rest.split_at_mut(1);
    let (grad, rest) = rest.split_at_mut(layout.grad_cost.len());
    let (g, rest) = rest.split_at_mut(layout.constraints.len());
    let (jac_g, hess) = rest.split_at_mut(layout.jac_constraints.len());
    P::dynamics(x, u, p, f)?;
    P::dynamics_jacobian(x, u, p, jac_f)?;
    cost[0] = P::stage_cost(x, u, p)?;
    P::stage_cost_gradient(x, u, p, grad)?;
    P::stage_constraints(x, u, p, g)?;
    P::stage_constraints_jacobian(x, u, p, jac_g)?;
    P::stage_hessian_lagrangian(x, u, p, lam_dynamics, lam_constraints, sigma, hess)
}

/// Where each part of [`OcpProblem::stage_linearization`]'s output lies.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StageLinearization {
    /// `F(x, u, p)`.
    pub dynamics: core::ops::Range<usize>,
    /// Non-zeros of `dF/d[x; u]`.
    pub jac_dynamics: core::ops::Range<usize>,
    /// The stage cost (one entry).
    pub cost: usize,
    /// Non-zeros of `dl/d[x; u]`.
    pub grad_cost: core::ops::Range<usize>,
    /// `g(x, u, p)`.
    pub constraints: core::ops::Range<usize>,
    /// Non-zeros of `dg/d[x; u]`.
    pub jac_constraints: core::ops::Range<usize>,
    /// Non-zeros of the Hessian of the Lagrangian.
    pub hessian: core::ops::Range<usize>,
}

impl StageLinearization {
    /// The layout of problem `P`, from its sizes and sparsity tables.
    #[must_use]
    pub fn of<P: OcpProblem + ?Sized>() -> Self {
        let dynamics = 0..P::NX;
        let jac_dynamics = dynamics.end..dynamics.end + P::JAC_DYNAMICS_ROWS.len();
        let cost = jac_dynamics.end;
        let grad_cost = cost + 1..cost + 1 + P::GRAD_STAGE_COST_ROWS.len();
        let constraints = grad_cost.end..grad_cost.end + P::NG;
        let jac_constraints =
            constraints.end..constraints.end + P::JAC_STAGE_CONSTRAINTS_ROWS.len();
        let hessian = jac_constraints.end..jac_constraints.end + P::HESS_STAGE_ROWS.len();
        Self {
            dynamics,
            jac_dynamics,
            cost,
            grad_cost,
            constraints,
            jac_constraints,
            hessian,
        }
    }

    /// Length of the whole output.
    #[must_use]
    pub fn len(&self) -> usize {
        self.hessian.end
    }

    /// Whether the output is empty (never, for a problem with states).
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
