//! One solve of one instance by one solver, as compared and written to JSON.

use serde::{Deserialize, Serialize};

/// The solvers of the comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Solver {
    /// This project's generated SQP on the Riccati interior-point QP.
    Ours,
    /// The same SQP with its QP subproblems solved by Clarabel (no QP warm start).
    #[serde(rename = "ours-clarabel")]
    OursClarabel,
    /// CasADi + IPOPT (multiple shooting, exact Hessian, MUMPS).
    Ipopt,
    /// OpEn (single shooting, PANOC + augmented Lagrangian, generated Rust).
    Open,
    /// This project's SQP as real-time iterations: one linearisation and one QP per period
    /// (closed loop only).
    #[serde(rename = "ours-rti")]
    OursRti,
}

impl Solver {
    /// All solvers, in table order.
    pub const ALL: [Solver; 5] = [
        Solver::Ours,
        Solver::OursRti,
        Solver::OursClarabel,
        Solver::Ipopt,
        Solver::Open,
    ];

    /// Short label used in tables and plots.
    pub const fn label(self) -> &'static str {
        match self {
            Solver::Ours => "ours (SQP + Riccati IPM)",
            Solver::OursClarabel => "ours (SQP + Clarabel QP)",
            Solver::Ipopt => "CasADi + IPOPT",
            Solver::Open => "OpEn (PANOC + ALM)",
            Solver::OursRti => "ours (real-time iteration)",
        }
    }

    /// Name used on the command line (`--skip`).
    pub const fn key(self) -> &'static str {
        match self {
            Solver::Ours => "ours",
            Solver::OursClarabel => "clarabel",
            Solver::Ipopt => "ipopt",
            Solver::Open => "open",
            Solver::OursRti => "rti",
        }
    }
}

/// Which start a solve used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The reference cold start (`x_k = x0`, `u_k = 0`, multipliers 0).
    Cold,
    /// The closed-loop step: `x0` advanced one step on the exact model with this project's first
    /// control, warm-started from the solver's own cold solution shifted by one stage.
    Warm,
}

impl Mode {
    /// Both modes, in table order.
    pub const ALL: [Mode; 2] = [Mode::Cold, Mode::Warm];

    /// Label used in tables and plots.
    pub const fn label(self) -> &'static str {
        match self {
            Mode::Cold => "cold",
            Mode::Warm => "warm",
        }
    }
}

/// One solve.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Record {
    /// The solver.
    pub solver: Solver,
    /// Instance name.
    pub name: String,
    /// `approach` or `dock`.
    pub stage: String,
    /// Cold start or warm-started step.
    pub mode: Mode,
    /// The solver's own status text.
    pub status: String,
    /// The solver reported convergence.
    pub success: bool,
    /// Iterations (SQP iterations; IPOPT iterations; OpEn outer ALM iterations).
    pub iterations: u32,
    /// Inner iterations where the solver has them (QP interior-point iterations; PANOC).
    pub inner_iterations: Option<u32>,
    /// Wall time of the solve call in microseconds.
    pub solve_time_us: f64,
    /// Objective as the solver reported it.
    pub reported_objective: Option<f64>,
    /// Objective of the returned inputs, evaluated by the harness (forward simulation with the
    /// generated kernels; see [`crate::eval`]).
    pub objective: f64,
    /// Largest constraint violation of the returned inputs, evaluated by the harness.
    pub max_violation: f64,
    /// Relative objective gap to the best objective any solver reached on this instance and
    /// mode: `(objective - best) / max(1, |best|)` (set after all solvers ran).
    pub gap: Option<f64>,
    /// Returned stage inputs `[v, w]` (dock: then the slack).
    pub u: Vec<Vec<f64>>,
}
