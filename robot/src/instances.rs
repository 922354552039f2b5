//! Loader for instance files in the format of `shared/bench/instances.json`: any file of that
//! shape is a valid instance set. A missing or malformed file is an error naming the field,
//! never a skipped benchmark.

use std::path::Path;

use serde::Deserialize;
use thiserror::Error;

/// Number of obstacle slots per instance.
pub const OBSTACLES: usize = 8;

/// Which problem an instance is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// The approach problem.
    Approach,
    /// The dock problem (with the field-of-view constraint).
    Dock,
}

impl Stage {
    /// The name used in instance files and records: `approach` or `dock`.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Stage::Approach => "approach",
            Stage::Dock => "dock",
        }
    }
}

/// Reference objectives reached by other solvers.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
pub struct Reference {
    /// Objective IPOPT reached from the cold start.
    pub ipopt_objective: f64,
    /// Lowest objective at a verified KKT point found by any solver.
    pub best_known_objective: f64,
}

/// One instance: the initial state, goal, obstacles and trolley point of one solve.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct Instance {
    /// Unique name.
    pub name: String,
    /// Which problem it is for.
    pub stage: Stage,
    /// Initial state `(px, py, th)`.
    pub x0: [f64; 3],
    /// Goal pose `(xg, yg, thg)`.
    pub goal: [f64; 3],
    /// Obstacles `(xo, yo, r)`, unused slots parked far away.
    pub obstacles: [[f64; 3]; OBSTACLES],
    /// Trolley point `(xt, yt)` of the field-of-view constraint (used by dock).
    pub target: [f64; 2],
    /// References for the file's horizon `N`.
    #[serde(flatten)]
    pub reference: Option<Reference>,
    /// References for `N = 20`.
    pub n20: Option<Reference>,
}

/// An instance file.
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct InstanceSet {
    /// Format version (1).
    pub format: u32,
    /// Horizon the references were computed for.
    #[serde(rename = "N")]
    pub n: usize,
    /// Sampling time in seconds.
    pub dt: f64,
    /// The instances.
    pub instances: Vec<Instance>,
}

/// Why an instance file could not be used.
#[derive(Debug, Error)]
pub enum InstanceError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not valid JSON of the instance format (the message names the field).
    #[error("{path}: {source}")]
    Format {
        /// The file.
        path: String,
        /// The parser's message, with line and column.
        source: serde_json::Error,
    },
    /// A value is out of range.
    #[error("{path}: instance `{instance}`: {problem}")]
    Invalid {
        /// The file.
        path: String,
        /// The instance.
        instance: String,
        /// What is wrong.
        problem: String,
    },
}

/// Parses an instance set from JSON text; `path` is used in messages.
pub fn parse(text: &str, path: &str) -> Result<InstanceSet, InstanceError> {
    let set: InstanceSet = serde_json::from_str(text).map_err(|source| InstanceError::Format {
        path: path.to_owned(),
        source,
    })?;
    let invalid = |instance: &str, problem: String| InstanceError::Invalid {
        path: path.to_owned(),
        instance: instance.to_owned(),
        problem,
    };
    if set.format != 1 {
        return Err(invalid("-", format!("unsupported format {}", set.format)));
    }
    if !(set.dt.is_finite() && set.dt > 0.0) || set.n == 0 {
        return Err(invalid(
            "-",
            format!("N = {} and dt = {} must be positive", set.n, set.dt),
        ));
    }
    for (i, inst) in set.instances.iter().enumerate() {
        if set.instances[..i].iter().any(|o| o.name == inst.name) {
            return Err(invalid(&inst.name, "duplicate name".to_owned()));
        }
        let numbers = inst
            .x0
            .iter()
            .chain(&inst.goal)
            .chain(inst.obstacles.iter().flatten())
            .chain(&inst.target);
        if numbers.clone().any(|v| !v.is_finite()) {
            return Err(invalid(&inst.name, "non-finite number".to_owned()));
        }
        if let Some(o) = inst.obstacles.iter().find(|o| o[2] <= 0.0) {
            return Err(invalid(
                &inst.name,
                format!("obstacle radius {} must be positive", o[2]),
            ));
        }
    }
    Ok(set)
}

/// Reads and checks an instance file.
pub fn load(path: &Path) -> Result<InstanceSet, InstanceError> {
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| InstanceError::Io {
        path: shown.clone(),
        source,
    })?;
    parse(&text, &shown)
}

/// The shared reference instances (`shared/bench/instances.json` beside the checkout).
pub fn reference_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/bench/instances.json")
}
