//! Objective gaps, per-stage summaries and the Markdown table of the comparison.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use robot::solve::{median, quantile};
use serde::Serialize;

use crate::{Mode, Record, Solver};

/// A record's returned point counts towards the best objective of its instance only when its
/// solver reported success and its evaluated violation is at most this.
pub const FEASIBLE_TOL: f64 = 1e-5;

/// A solve is "at the best" when its relative gap is at most this (the target).
pub const GAP_TOL: f64 = 1e-4;

/// Sets every record's [`Record::gap`] against the best objective reached on its instance and
/// mode by any solver (among successful, feasible records; all records when none is).
pub fn fill_gaps(records: &mut [Record]) {
    let mut best: BTreeMap<(String, Mode), f64> = BTreeMap::new();
    for pass in [true, false] {
        for r in records.iter() {
            let ok = r.success && r.max_violation <= FEASIBLE_TOL;
            let key = (r.name.clone(), r.mode);
            if !r.objective.is_finite() || (pass && !ok) || (!pass && best.contains_key(&key)) {
                continue;
            }
            let entry = best.entry(key).or_insert(f64::INFINITY);
            *entry = entry.min(r.objective);
        }
    }
    for r in records.iter_mut() {
        r.gap = best
            .get(&(r.name.clone(), r.mode))
            .map(|&b| (r.objective - b) / b.abs().max(1.0));
    }
}

/// The summary of one solver on one stage and mode.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// The solver.
    pub solver: Solver,
    /// `approach` or `dock`.
    pub stage: String,
    /// Cold start or warm-started step.
    pub mode: Mode,
    /// Number of instances.
    pub count: usize,
    /// Instances the solver reported as converged.
    pub solved: usize,
    /// Converged instances within [`GAP_TOL`] of the best objective.
    pub at_best: usize,
    /// Median solve time in milliseconds.
    pub median_ms: f64,
    /// 90th percentile (nearest rank) of the solve time in milliseconds.
    pub p90_ms: f64,
    /// Largest solve time in milliseconds.
    pub max_ms: f64,
    /// Median iterations.
    pub median_iterations: f64,
    /// Median relative objective gap to the best.
    pub median_gap: f64,
    /// Largest relative objective gap to the best.
    pub max_gap: f64,
    /// Largest evaluated constraint violation.
    pub max_violation: f64,
    /// This solver's median time over this project's median time (same stage and mode).
    pub ratio_to_ours: Option<f64>,
}

/// Summaries of `records` per stage, mode and solver (table order).
pub fn summarize(records: &[Record]) -> Vec<Summary> {
    let mut stages: Vec<String> = records.iter().map(|r| r.stage.clone()).collect();
    stages.sort();
    stages.dedup();
    let mut out = Vec::new();
    for stage in &stages {
        for mode in Mode::ALL {
            let mut ours_median = None;
            for solver in Solver::ALL {
                let rs: Vec<&Record> = records
                    .iter()
                    .filter(|r| r.solver == solver && r.mode == mode && &r.stage == stage)
                    .collect();
                if rs.is_empty() {
                    continue;
                }
                let mut times: Vec<f64> = rs.iter().map(|r| r.solve_time_us / 1e3).collect();
                let mut its: Vec<f64> = rs.iter().map(|r| f64::from(r.iterations)).collect();
                let mut gaps: Vec<f64> = rs.iter().filter_map(|r| r.gap).collect();
                let median_ms = median(&mut times);
                if solver == Solver::Ours {
                    ours_median = Some(median_ms);
                }
                out.push(Summary {
                    solver,
                    stage: stage.clone(),
                    mode,
                    count: rs.len(),
                    solved: rs.iter().filter(|r| r.success).count(),
                    at_best: rs
                        .iter()
                        .filter(|r| r.success && r.gap.is_some_and(|g| g <= GAP_TOL))
                        .count(),
                    median_ms,
                    p90_ms: quantile(&mut times, 0.9),
                    max_ms: times.iter().copied().fold(f64::NAN, f64::max),
                    median_iterations: median(&mut its),
                    median_gap: median(&mut gaps),
                    max_gap: gaps.iter().copied().fold(f64::NAN, f64::max),
                    max_violation: rs.iter().map(|r| r.max_violation).fold(0.0, f64::max),
                    ratio_to_ours: ours_median.map(|o| median_ms / o),
                });
            }
        }
    }
    out
}

fn ms(v: f64) -> String {
    if v >= 100.0 {
        format!("{v:.0}")
    } else if v >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// The notes printed under every table: how the figures are obtained and the differences
/// between the solvers that cannot be removed.
pub const NOTES: &[&str] = &[
    "Times are the solve call only (problem construction and code generation excluded), one solve per instance, all solvers in one run on the same machine.",
    "Objective and max violation are evaluated by the harness for every solver: the returned controls are simulated on the exact RK4 model with the generated kernels (same cost, same constraints). Gap = (objective - best) / max(1, |best|), best = lowest objective of a converged solve with violation <= 1e-5 by any solver on that instance and start; \"at best\" = converged and gap <= 1e-4.",
    "warm = the closed-loop step: x0 advanced one step on the exact model with this project's first control (the same state for every solver), each solver warm-started from its own cold solution shifted by one stage (ours: SqpStart::Shifted; IPOPT: shifted primal + multipliers, warm_start_init_point, mu_init 1e-4; OpEn: shifted controls + ALM multipliers).",
    "Tolerances: ours KKT residuals <= 1e-6; IPOPT tol 1e-6 (scaled NLP error); OpEn's 1e-6 is the PANOC fixed-point residual of the inner problem and the ALM infeasibility ||F1(u) - proj_C(F1(u) + y/c)|| (delta tolerance), not a KKT tolerance of the original problem: converged solves may violate constraints by about the tolerance.",
    "OpEn is single shooting (controls only; states are the rollout), the obstacle CBFs are augmented-Lagrangian constraints, and the dock field-of-view slack is a penalty 1000 min(0, c_k)^2 instead of a slack variable (the slack eliminated at its optimum; same optimum). Its iterations are outer ALM iterations.",
    "Iterations: ours SQP iterations, IPOPT interior-point iterations, OpEn outer ALM iterations; inner iterations are in the JSON.",
    "ratio = solver median time / ours median time on the same stage and start (above 1: ours faster).",
];

/// The Markdown table of `summaries`, with the skipped peers and the notes.
pub fn markdown(summaries: &[Summary], skipped: &[(Solver, String)]) -> String {
    let mut s = String::new();
    let mut stages: Vec<&str> = summaries.iter().map(|x| x.stage.as_str()).collect();
    stages.dedup();
    for stage in stages {
        let _ = writeln!(s, "\n### {stage}\n");
        let _ = writeln!(
            s,
            "| solver | start | solved | at best | median ms | p90 ms | max ms | median it | median gap | max gap | max viol | ratio |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|");
        for x in summaries.iter().filter(|x| x.stage == stage) {
            let _ = writeln!(
                s,
                "| {} | {} | {}/{} | {}/{} | {} | {} | {} | {} | {:.1e} | {:.1e} | {:.1e} | {} |",
                x.solver.label(),
                x.mode.label(),
                x.solved,
                x.count,
                x.at_best,
                x.count,
                ms(x.median_ms),
                ms(x.p90_ms),
                ms(x.max_ms),
                x.median_iterations,
                x.median_gap,
                x.max_gap,
                x.max_violation,
                x.ratio_to_ours
                    .map_or_else(|| "-".to_owned(), |r| format!("{r:.1}x")),
            );
        }
    }
    for (solver, why) in skipped {
        let _ = writeln!(s, "\n**{} skipped:** {why}", solver.label());
    }
    let _ = writeln!(s, "\nNotes");
    for n in NOTES {
        let _ = writeln!(s, "- {n}");
    }
    s
}
