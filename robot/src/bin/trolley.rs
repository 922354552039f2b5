//! `trolley`: the robot program's command line.

use std::fs;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use robot::eval::{
    BinStats, EstimatorStats, ForkReport, PerceptionEvalOptions, PerceptionReport, dump_json,
    eval_fork, eval_perception,
};
use robot::solve::{Horizon, SolveRecord, median, quantile, solve_instances};
use runtime::sqp::SqpSettings;

/// The trolley-collection robot program.
#[derive(Debug, Parser)]
#[command(name = "trolley", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the simulated camera and LiDAR over random trolley poses and report the pose errors
    /// per range bin for both pipelines, with the time per estimate.
    EvalPerception {
        /// Random seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Trials per monocular scenario.
        #[arg(long, default_value_t = 2000)]
        trials: usize,
        /// Keypoint noise (px).
        #[arg(long, default_value_t = 2.0)]
        sigma: f64,
        /// Share of frames with one outlier keypoint in the outlier scenario.
        #[arg(long, default_value_t = 0.2)]
        outlier_rate: f64,
        /// LiDAR trials (default: a quarter of --trials).
        #[arg(long)]
        lidar_trials: Option<usize>,
        /// Write the full report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write every monocular case (inputs, truth, estimates) as JSON here.
        #[arg(long)]
        dump: Option<PathBuf>,
    },
    /// Solve every instance of an instance file (the format of `shared/bench/instances.json`)
    /// with the generated NMPC solvers from the reference cold start.
    Solve {
        /// The instance file.
        #[arg(long)]
        instances: PathBuf,
        /// Use the N = 20 problems (and the files' `n20` references).
        #[arg(long)]
        n20: bool,
        /// Write one record per instance (status, iterations, objective, violation, time, u) here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Run randomised lift trials (with and without a trolley) and jam trials on the simulated fork.
    EvalFork {
        /// Random seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Lift trials (and as many jam trials).
        #[arg(long, default_value_t = 200)]
        trials: usize,
        /// Write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("trolley: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(command: Command) -> Result<(), String> {
    match command {
        Command::EvalPerception {
            seed,
            trials,
            sigma,
            outlier_rate,
            lidar_trials,
            json,
            dump,
        } => {
            if !(sigma.is_finite() && sigma >= 0.0) {
                return Err(format!(
                    "--sigma must be a non-negative number, got {sigma}"
                ));
            }
            if !(0.0..=1.0).contains(&outlier_rate) {
                return Err(format!(
                    "--outlier-rate must be in [0, 1], got {outlier_rate}"
                ));
            }
            let opts = PerceptionEvalOptions {
                seed,
                trials,
                sigma_px: sigma,
                outlier_rate,
                lidar_trials: lidar_trials.unwrap_or((trials / 4).max(1)),
            };
            let mut cases = Vec::new();
            let report = eval_perception(&opts, &mut cases);
            print_perception(&report);
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
                fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
            }
            if let Some(path) = dump {
                let text = serde_json::to_string(&dump_json(&cases)).map_err(|e| e.to_string())?;
                fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
                println!("wrote {} mono cases to {}", cases.len(), path.display());
            }
            Ok(())
        }
        Command::Solve {
            instances,
            n20,
            json,
        } => {
            let set = robot::instances::load(&instances).map_err(|e| e.to_string())?;
            let horizon = if n20 { Horizon::N20 } else { Horizon::N40 };
            let records = solve_instances(&set, horizon, SqpSettings::default())
                .map_err(|e| format!("solver setup: {e:?}"))?;
            print_solve(&records);
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&records).map_err(|e| e.to_string())?;
                fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
            }
            Ok(())
        }
        Command::EvalFork { seed, trials, json } => {
            let report = eval_fork(seed, trials);
            print_fork(&report);
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
                fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
            }
            Ok(())
        }
    }
}

fn print_solve(records: &[SolveRecord]) {
    println!(
        "{:<14} {:<14} {:>4} {:>6} {:>14} {:>14} {:>9} {:>9} {:>10}",
        "instance", "status", "it", "qp_it", "objective", "ipopt", "viol", "kkt", "time us"
    );
    for r in records {
        println!(
            "{:<14} {:<14} {:>4} {:>6} {:>14.8} {:>14.8} {:>9.1e} {:>9.1e} {:>10.1}",
            r.name,
            r.status,
            r.iterations,
            r.qp_iterations,
            r.objective,
            r.ipopt_objective.unwrap_or(f64::NAN),
            r.max_violation,
            r.kkt_residual,
            r.solve_time_us
        );
    }
    for stage in ["approach", "dock"] {
        let rows: Vec<&SolveRecord> = records.iter().filter(|r| r.stage == stage).collect();
        if rows.is_empty() {
            continue;
        }
        let converged = rows.iter().filter(|r| r.status == "Converged").count();
        let no_worse = rows
            .iter()
            .filter(|r| {
                r.ipopt_objective
                    .is_some_and(|i| r.objective <= i + 1e-4 * i.abs().max(1.0))
            })
            .count();
        let mut times: Vec<f64> = rows.iter().map(|r| r.solve_time_us).collect();
        let mut iterations: Vec<f64> = rows.iter().map(|r| f64::from(r.iterations)).collect();
        println!(
            "{stage}: converged {converged}/{n}, objective no worse than IPOPT on {no_worse}/{n}, \
             median iterations {:.1}, time median {:.1} us, p90 {:.1} us, max {:.1} us",
            median(&mut iterations),
            median(&mut times),
            quantile(&mut times, 0.9),
            quantile(&mut times, 1.0),
            n = rows.len(),
        );
    }
}

fn bin_line(label: &str, b: &BinStats) -> String {
    let est = b.trials - b.failures;
    format!(
        "  {label:<12} n={:<5} pos {:.4} m (var {:.2e}, p95 {:.3}, max {:.3})  yaw {:.4} rad (var {:.2e})  fail {} ({:.1} %)  gross {} ({:.1} %)",
        b.trials,
        b.mean_pos,
        b.var_pos,
        b.p95_pos,
        b.max_pos,
        b.mean_yaw,
        b.var_yaw,
        b.failures,
        100.0 * b.failures as f64 / b.trials.max(1) as f64,
        b.gross,
        100.0 * b.gross as f64 / est.max(1) as f64,
    )
}

fn print_estimator(e: &EstimatorStats, unit: &str) {
    if e.mean_cpu_us > 0.0 {
        println!(
            " {} ({:.1} us CPU, {:.1} us wall per estimate)",
            e.name, e.mean_cpu_us, e.mean_time_us
        );
    } else if e.mean_time_us > 0.0 {
        println!(" {} ({:.1} us wall per estimate)", e.name, e.mean_time_us);
    } else {
        println!(" {}", e.name);
    }
    println!("{}", bin_line("all", &e.overall));
    for b in &e.bins {
        println!(
            "{}",
            bin_line(&format!("{:.1}-{:.1} {unit}", b.range[0], b.range[1]), b)
        );
    }
}

fn print_perception(r: &PerceptionReport) {
    println!(
        "eval-perception: seed {}, {} trials per mono scenario, {} LiDAR trials",
        r.options.seed, r.options.trials, r.options.lidar_trials
    );
    for s in &r.mono {
        println!();
        println!(
            "MONO, 3-8 m, {} | keypoints 4/5/6: {}/{}/{}, fewer than 4: {}",
            s.name,
            s.keypoint_counts[0],
            s.keypoint_counts[1],
            s.keypoint_counts[2],
            s.too_few_keypoints
        );
        for e in &s.estimators {
            print_estimator(e, "m");
        }
    }
    println!();
    println!(
        "LIDAR, 0.3-2 m, 2 cm noise, clutter | {:.0} points per frame, {:.0} in the ROI | edges both/one/none: {}/{}/{}",
        r.lidar.mean_points[0],
        r.lidar.mean_points[1],
        r.lidar.edges[0],
        r.lidar.edges[1],
        r.lidar.edges[2]
    );
    print_estimator(&r.lidar.estimator, "m");
    println!("{}", bin_line("both edges", &r.lidar.both_edges));
    println!();
    println!(
        "DOCKING SEQUENCES, 2 m -> 0.3 m in {} frames, LiDAR tracked with the filter and 1 % odometry | {} sequences",
        r.docking.frames, r.docking.sequences
    );
    print_estimator(&r.docking.tracked, "m");
    println!("{}", bin_line("at catch", &r.docking.at_catch));
    println!();
    println!(
        "errors: mono = distance between trolley origins; LiDAR = back-plane centre on the floor; yaw about the floor normal."
    );
    println!(
        "gross: position error > max({} m, {} x range) or yaw error > {} rad; fail: no estimate (an error returned).",
        robot::eval::GROSS_POSITION,
        robot::eval::GROSS_POSITION_SHARE,
        robot::eval::GROSS_YAW
    );
}

fn print_fork(r: &ForkReport) {
    println!("eval-fork: seed {}", r.seed);
    println!(
        "  lift trials {} ({} with a trolley): confirmed correctly {}, refused correctly {}, wrong or faulted {}",
        r.lift_trials, r.with_trolley, r.confirmed_correctly, r.refused_correctly, r.wrong
    );
    println!(
        "  decision time after the lift command: mean {:.3} s, max {:.3} s",
        r.decision_time[0], r.decision_time[1]
    );
    println!(
        "  jam trials {}: detected {}, latency mean {:.3} s, max {:.3} s",
        r.jam_trials, r.jams_detected, r.jam_latency[0], r.jam_latency[1]
    );
}
