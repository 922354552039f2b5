//! Benchmarks and side-by-side solver comparisons on the reference instances (the instance
//! files are read with `robot::instances`).
//!
//! The `compare` binary solves every instance of a file with this project's SQP, CasADi + IPOPT
//! ([`peers::run_ipopt`]) and OpEn ([`peers::run_open`]), evaluates every solver's returned
//! inputs with the generated kernels ([`eval`]), and writes a table ([`table`]), a JSON file of
//! every per-instance figure and a box plot ([`plot`]); with `--closed-loop S` every solver
//! also runs the MPC for `S` periods per instance ([`closed_loop`]).
#![forbid(unsafe_code)]

pub mod closed_loop;
pub mod eval;
pub mod ours;
pub mod peers;
pub mod plot;
pub mod record;
pub mod table;

pub use record::{Mode, Record, Solver};

/// Why a comparison could not be run.
#[derive(Debug, thiserror::Error)]
pub enum CompareError {
    /// The instance file could not be used.
    #[error(transparent)]
    Instances(#[from] robot::instances::InstanceError),
    /// The SQP could not be built.
    #[error("SQP setup: {0:?}")]
    Sqp(runtime::sqp::SqpError),
    /// The horizon of the instance file has no generated problem.
    #[error("instance file horizon N = {0}: only N = 40 and N = 20 are generated")]
    Horizon(usize),
    /// A peer could not be run (the message says what is missing and how to skip it).
    #[error("{solver}: {message}")]
    Peer {
        /// The peer.
        solver: &'static str,
        /// What went wrong.
        message: String,
    },
    /// A file could not be written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// JSON could not be written or parsed.
    #[error("{what}: {source}")]
    Json {
        /// What was being read or written.
        what: String,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// The plot could not be drawn.
    #[error("plot: {0}")]
    Plot(String),
}
