//! `trolley`: the robot program's command line.

use std::fs;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use robot::eval::{
    BinStats, EstimatorStats, ForkReport, PerceptionEvalOptions, PerceptionReport, dump_json,
    eval_fork, eval_perception,
};
use robot::sim::estimation::LocalizationMode;
use robot::sim::method::Method;
use robot::sim::scenario::Scenario;
use robot::sim::{Metrics, SimConfig, Simulation};
use robot::solve::{Horizon, SolveRecord, median, quantile, solve_instances, workspace_sizes};
use runtime::qp::WarmStart;
use runtime::sqp::{Convexification, Globalization, HessianApproximation, SqpSettings};

/// `println!` for the command's output that ends the program quietly when stdout is closed
/// (the output piped into `head`), where `println!` would panic, and with a message when
/// writing fails otherwise.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        if let Err(e) = writeln!(std::io::stdout(), $($arg)*) {
            if e.kind() == std::io::ErrorKind::BrokenPipe {
                std::process::exit(0);
            }
            eprintln!("trolley: cannot write the output: {e}");
            std::process::exit(1);
        }
    }};
}

/// The trolley-collection robot program.
#[derive(Debug, Parser)]
#[command(name = "trolley", version, about)]
struct Cli {
    /// Without a subcommand: `sim` on the default airport hall.
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the whole mission closed loop on a scenario (a TOML file, a name from
    /// `robot/scenarios/`, or `random`): summary, metrics.json and a plot.
    Sim {
        /// Scenario file or name (default: the airport hall).
        #[arg(default_value = "airport_hall")]
        scenario: String,
        /// Random seed (noise; with `random`, also the scenario).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write metrics.json and trajectory.svg here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// One real-time iteration per step instead of the iteration-capped SQP.
        #[arg(long)]
        rti: bool,
        /// Apply the NMPC's commands as they are, without the braking-distance speed governor.
        #[arg(long)]
        no_governor: bool,
        /// Robot pose and obstacles from `truth` (noisy ground truth) or `amcl` (AMCL on the
        /// surveyed map, tracked obstacles from the simulated laser).
        #[arg(long, default_value = "truth")]
        localization: String,
        /// With `--localization amcl`: start AMCL from a uniform prior (global localisation;
        /// the robot stays stopped until it is localised).
        #[arg(long)]
        global_start: bool,
        /// Method: `cbf` (NMPC with obstacle CBFs), `distance` (NMPC with plain distance
        /// constraints) or `servo` (visual servoing, no obstacle model).
        #[arg(long, default_value = "cbf")]
        method: String,
        /// The camera's keypoint source: `geometric` (projected model + noise) or `learned`
        /// (rendered images through the shipped networks).
        #[arg(long, default_value = "geometric")]
        keypoints: String,
    },
    /// Monte Carlo over random scenarios: success rate, collisions, docking errors, solver times.
    Batch {
        /// Seeds `A..B` (B exclusive).
        #[arg(long, default_value = "1..51")]
        seeds: String,
        /// Write every run's metrics as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// One real-time iteration per step instead of the iteration-capped SQP.
        #[arg(long)]
        rti: bool,
        /// Apply the NMPC's commands as they are, without the braking-distance speed governor.
        #[arg(long)]
        no_governor: bool,
        /// Robot pose and obstacles from `truth` or `amcl` (see `sim`).
        #[arg(long, default_value = "truth")]
        localization: String,
        /// Also run the baselines (NMPC with distance constraints, visual servoing) on the same
        /// scenarios and seeds, and print the comparison.
        #[arg(long)]
        baselines: bool,
        /// Run only this method (`cbf`, `distance`, `servo`) instead.
        #[arg(long, conflicts_with = "baselines")]
        method: Option<String>,
        /// The camera's keypoint source: `geometric` (projected model + noise) or `learned`
        /// (rendered images through the shipped networks).
        #[arg(long, default_value = "geometric")]
        keypoints: String,
    },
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
        /// Rendered scenes (3-8 m) for the learned-versus-geometric mono chain, and the size of
        /// the held-out detector and keypoint sets (0: skip; feature `learned`).
        #[arg(long, default_value_t = 200)]
        learned_trials: usize,
        /// Keypoint confidence below which the learned chain drops a keypoint before PnP
        /// (default: the shipped `KEYPOINT_THRESHOLD`).
        #[arg(long)]
        min_keypoint: Option<f64>,
        /// Run the keypoint network without the test-time flip (the crop alone, not averaged
        /// with its mirror image).
        #[arg(long)]
        no_flip_test: bool,
        /// Directory of the learned chain's weights (default: the shipped `robot/weights`).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// The learned keypoints' noise in crop pixels for the pose estimator (0: the fixed
        /// full-image defaults; default: the shipped `CROP_SIGMA`).
        #[arg(long)]
        crop_sigma: Option<f64>,
        /// Reject a learned estimate whose projected box overlaps the detected one less than
        /// this IoU (0: accept all; default: the shipped `MIN_BOX_IOU`).
        #[arg(long)]
        min_box_iou: Option<f64>,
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
        /// Time the fastest of this many cold solves per instance.
        #[arg(long, default_value_t = 1)]
        repeats: usize,
        /// Hessian of the SQP: `project` (exact, eigenvalues projected), `mirror`, `gauss-newton`.
        #[arg(long, default_value = "project")]
        hessian: String,
        /// Step-length rule of the SQP: `filter` (filter line search), `merit` (l1 merit line
        /// search), `full-step` (none).
        #[arg(long, default_value = "filter")]
        globalization: String,
        /// When the Hessian blocks are convexified: `when-needed` (the exact blocks are tried
        /// first, a QP that fails with them is solved again convexified) or `always`.
        #[arg(long, default_value = "when-needed")]
        convexify: String,
        /// Start every QP cold instead of from the previous QP's solution.
        #[arg(long)]
        qp_cold: bool,
        /// Log every SQP iteration of one more (untimed) cold solve per instance: the KKT
        /// residuals and objective where its QP was built, the QP's interior-point iterations,
        /// the convexified blocks and the step (printed, and in the `--json` records).
        #[arg(long)]
        trace: bool,
    },
    /// Drive a route through a scenario's world with noisy odometry and the simulated laser,
    /// build the occupancy grid with scan matching and write it in the ROS map_server format
    /// (PGM + YAML) with a PNG preview; print the IoU against the ground truth and the drift.
    Map {
        /// Scenario file or name (default: the airport hall).
        #[arg(default_value = "airport_hall")]
        scenario: String,
        /// Write map.pgm, map.yaml and map.png here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Random seed (noise, odometry errors; with `random`, also the scenario).
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Train the learned detector, box refiner or keypoint network on freshly rendered
    /// synthetic images (feature `learned`); prints the held-out validation as it goes. The
    /// refiner learns on the candidates of the detector in `--out`.
    #[cfg(feature = "learned")]
    Train {
        /// `detector`, `refiner` or `keypoints`.
        network: String,
        #[command(flatten)]
        args: TrainArgs,
        /// Write `detector.safetensors` / `refiner.safetensors` / `keypoints.safetensors` here.
        #[arg(long, default_value = "robot/weights")]
        out: PathBuf,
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
    let command = cli.command.unwrap_or(Command::Sim {
        scenario: "airport_hall".to_owned(),
        seed: 1,
        out: None,
        rti: false,
        no_governor: false,
        localization: "truth".to_owned(),
        global_start: false,
        method: "cbf".to_owned(),
        keypoints: "geometric".to_owned(),
    });
    match run(command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("trolley: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(command: Command) -> Result<(), String> {
    match command {
        Command::Sim {
            scenario,
            seed,
            out,
            rti,
            no_governor,
            localization,
            global_start,
            method,
            keypoints,
        } => {
            let config = sim_config(rti, no_governor, &localization, &keypoints)?;
            let mut config = Method::parse(&method)?.configure(config);
            config.estimation.global_start = global_start;
            run_sim(&scenario, seed, out.as_deref(), config)
        }
        Command::Map {
            scenario,
            out,
            seed,
        } => run_map(&scenario, out.as_deref(), seed),
        Command::Batch {
            seeds,
            json,
            rti,
            no_governor,
            localization,
            baselines,
            method,
            keypoints,
        } => {
            let methods = match (baselines, method) {
                (_, Some(m)) => vec![Method::parse(&m)?],
                (true, None) => Method::ALL.to_vec(),
                (false, None) => vec![Method::Cbf],
            };
            run_batch(
                &seeds,
                json.as_deref(),
                sim_config(rti, no_governor, &localization, &keypoints)?,
                &methods,
            )
        }
        Command::EvalPerception {
            seed,
            trials,
            sigma,
            outlier_rate,
            lidar_trials,
            json,
            dump,
            learned_trials,
            min_keypoint,
            no_flip_test,
            weights,
            crop_sigma,
            min_box_iou,
        } => {
            if let Some(b) = min_box_iou
                && !(0.0..=1.0).contains(&b)
            {
                return Err(format!("--min-box-iou must be in [0, 1], got {b}"));
            }
            if let Some(c) = crop_sigma
                && !(c.is_finite() && c >= 0.0)
            {
                return Err(format!(
                    "--crop-sigma must be a non-negative number, got {c}"
                ));
            }
            if let Some(k) = min_keypoint
                && !(0.0..=1.0).contains(&k)
            {
                return Err(format!("--min-keypoint must be in [0, 1], got {k}"));
            }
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
            #[cfg(feature = "learned")]
            if learned_trials > 0 {
                print_learned(
                    seed,
                    learned_trials,
                    min_keypoint,
                    !no_flip_test,
                    weights.as_deref(),
                    crop_sigma,
                    min_box_iou,
                )?;
            }
            #[cfg(not(feature = "learned"))]
            let _ = (
                learned_trials,
                min_keypoint,
                no_flip_test,
                weights,
                crop_sigma,
            );
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
                fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
            }
            if let Some(path) = dump {
                let text = serde_json::to_string(&dump_json(&cases)).map_err(|e| e.to_string())?;
                fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
                say!("wrote {} mono cases to {}", cases.len(), path.display());
            }
            Ok(())
        }
        Command::Solve {
            instances,
            n20,
            json,
            repeats,
            hessian,
            globalization,
            convexify,
            qp_cold,
            trace,
        } => {
            let set = robot::instances::load(&instances).map_err(|e| e.to_string())?;
            let horizon = if n20 { Horizon::N20 } else { Horizon::N40 };
            let hessian = match hessian.as_str() {
                "project" => HessianApproximation::ExactProject,
                "mirror" => HessianApproximation::ExactMirror,
                "gauss-newton" => HessianApproximation::GaussNewton,
                other => {
                    return Err(format!(
                        "unknown --hessian `{other}` (project, mirror, gauss-newton)"
                    ));
                }
            };
            let globalization = match globalization.as_str() {
                "filter" => Globalization::FilterLineSearch,
                "merit" => Globalization::MeritLineSearch,
                "full-step" => Globalization::FullStep,
                other => {
                    return Err(format!(
                        "unknown --globalization `{other}` (filter, merit, full-step)"
                    ));
                }
            };
            let convexification = match convexify.as_str() {
                "when-needed" => Convexification::WhenNeeded,
                "always" => Convexification::Always,
                other => {
                    return Err(format!(
                        "unknown --convexify `{other}` (when-needed, always)"
                    ));
                }
            };
            let mut settings = SqpSettings::default()
                .with_hessian(hessian)
                .with_globalization(globalization)
                .with_convexification(convexification);
            if qp_cold {
                settings = settings.with_qp_warm_start(WarmStart::Cold);
            }
            let records = solve_instances(&set, horizon, settings, repeats, trace)
                .map_err(|e| format!("solver setup: {e:?}"))?;
            print_solve(&records);
            if trace {
                print_iteration_logs(&records);
            }
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&records).map_err(|e| e.to_string())?;
                fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
            }
            Ok(())
        }
        #[cfg(feature = "learned")]
        Command::Train { network, args, out } => run_train(&network, &args, &out),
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

fn print_iteration_logs(records: &[SolveRecord]) {
    for r in records {
        say!("{}: {} SQP iterations", r.name, r.iteration_log.len());
        say!(
            "{:>4} {:>9} {:>9} {:>9} {:>9} {:>9} {:>15} {:>6} {:>6} {:>6} {:>8}",
            "it",
            "kkt",
            "stat",
            "eq",
            "ineq",
            "comp",
            "objective",
            "qp_it",
            "resolv",
            "blocks",
            "step"
        );
        for row in &r.iteration_log {
            say!(
                "{:>4} {:>9.1e} {:>9.1e} {:>9.1e} {:>9.1e} {:>9.1e} {:>15.6} {:>6} {:>6} {:>6} {:>8.2e}{}",
                row.iteration,
                row.kkt,
                row.stationarity,
                row.dynamics,
                row.inequality,
                row.complementarity,
                row.objective,
                row.qp_iterations,
                if row.qp_resolved { "yes" } else { "no" },
                row.convexified_blocks,
                row.step,
                if row.line_search_failed {
                    "  (line search failed)"
                } else {
                    ""
                }
            );
            if row.qp_status != "Solved" {
                say!("     the QP ended {}: the solve stops here", row.qp_status);
            } else if row.step == 0.0 {
                say!("     the step failed: the solve stops here");
            }
        }
    }
}

fn print_solve(records: &[SolveRecord]) {
    let [a, d, a20, d20] = workspace_sizes();
    say!(
        "solver workspaces: approach {a} B, dock {d} B (N = 40); approach {a20} B, dock {d20} B (N = 20)"
    );
    say!(
        "{:<14} {:<14} {:>4} {:>6} {:>6} {:>14} {:>14} {:>9} {:>9} {:>10}",
        "instance",
        "status",
        "it",
        "qp_it",
        "resolv",
        "objective",
        "ipopt",
        "viol",
        "kkt",
        "time us"
    );
    for r in records {
        say!(
            "{:<14} {:<14} {:>4} {:>6} {:>6} {:>14.8} {:>14.8} {:>9.1e} {:>9.1e} {:>10.1}",
            r.name,
            r.status,
            r.iterations,
            r.qp_iterations,
            r.qp_resolves,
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
        say!(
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
        say!(
            " {} ({:.1} us CPU, {:.1} us wall per estimate)",
            e.name,
            e.mean_cpu_us,
            e.mean_time_us
        );
    } else if e.mean_time_us > 0.0 {
        say!(" {} ({:.1} us wall per estimate)", e.name, e.mean_time_us);
    } else {
        say!(" {}", e.name);
    }
    say!("{}", bin_line("all", &e.overall));
    for b in &e.bins {
        say!(
            "{}",
            bin_line(&format!("{:.1}-{:.1} {unit}", b.range[0], b.range[1]), b)
        );
    }
}

fn print_perception(r: &PerceptionReport) {
    say!(
        "eval-perception: seed {}, {} trials per mono scenario, {} LiDAR trials",
        r.options.seed,
        r.options.trials,
        r.options.lidar_trials
    );
    for s in &r.mono {
        say!();
        say!(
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
    say!();
    say!(
        "LIDAR, 0.3-2 m, 2 cm noise, clutter | {:.0} points per frame, {:.0} in the ROI | edges both/one/none: {}/{}/{}",
        r.lidar.mean_points[0],
        r.lidar.mean_points[1],
        r.lidar.edges[0],
        r.lidar.edges[1],
        r.lidar.edges[2]
    );
    print_estimator(&r.lidar.estimator, "m");
    say!("{}", bin_line("both edges", &r.lidar.both_edges));
    say!();
    say!(
        "DOCKING SEQUENCES, 2 m -> 0.3 m in {} frames, LiDAR tracked with the filter and 1 % odometry | {} sequences",
        r.docking.frames,
        r.docking.sequences
    );
    print_estimator(&r.docking.tracked, "m");
    say!("{}", bin_line("at catch", &r.docking.at_catch));
    say!();
    say!(
        "errors: mono = distance between trolley origins; LiDAR = back-plane centre on the floor; yaw about the floor normal."
    );
    say!(
        "gross: position error > max({} m, {} x range) or yaw error > {} rad; fail: no estimate (an error returned).",
        robot::eval::GROSS_POSITION,
        robot::eval::GROSS_POSITION_SHARE,
        robot::eval::GROSS_YAW
    );
}

fn print_fork(r: &ForkReport) {
    say!("eval-fork: seed {}", r.seed);
    say!(
        "  lift trials {} ({} with a trolley): confirmed correctly {}, refused correctly {}, wrong or faulted {}",
        r.lift_trials,
        r.with_trolley,
        r.confirmed_correctly,
        r.refused_correctly,
        r.wrong
    );
    say!(
        "  decision time after the lift command: mean {:.3} s, max {:.3} s",
        r.decision_time[0],
        r.decision_time[1]
    );
    say!(
        "  jam trials {}: detected {}, latency mean {:.3} s, max {:.3} s",
        r.jam_trials,
        r.jams_detected,
        r.jam_latency[0],
        r.jam_latency[1]
    );
}

fn run_map(name: &str, out: Option<&std::path::Path>, seed: u64) -> Result<(), String> {
    let scenario = load_scenario(name, seed)?;
    let params = robot::mapping::survey::SurveyParams::default();
    let t0 = std::time::Instant::now();
    let s = robot::mapping::survey::survey(&scenario, &params, seed);
    let g = s.map.geometry;
    say!(
        "map of {} (seed {seed}): {} x {} cells of {} m, {} scans over {:.1} m in {:.1} s{} ({:.1} s wall)",
        scenario.name,
        g.width,
        g.height,
        g.resolution,
        s.scans,
        s.distance,
        s.time,
        if s.completed {
            ""
        } else {
            " (route not completed)"
        },
        t0.elapsed().as_secs_f64()
    );
    say!(
        "  occupied-cell IoU against the ground truth: {:.3} ({} cells built, {} true)",
        s.iou,
        s.map.occupied_count(),
        s.truth.occupied_count()
    );
    say!(
        "  odometry drift corrected: {:.3} m at the end ({:.3} rad), {:.3} m at most",
        s.odometry_error[0],
        s.odometry_yaw_error,
        s.odometry_error[1]
    );
    say!(
        "  corrected pose error: {:.3} m at the end, {:.3} m at most; {} scans unmatched",
        s.corrected_error[0],
        s.corrected_error[1],
        s.unmatched
    );
    say!(
        "  after the final refinement: pose error of the integrated scans {:.4} m mean, {:.4} m at most",
        s.keyframe_error[0],
        s.keyframe_error[1]
    );
    if let Some(dir) = out {
        let yaml = robot::mapping::io::save(&s.map, dir, "map").map_err(|e| e.to_string())?;
        say!("wrote {} (+ map.pgm, map.png)", yaml.display());
    }
    Ok(())
}

fn load_scenario(name: &str, seed: u64) -> Result<Scenario, String> {
    if name == "random" {
        return Ok(Scenario::random(seed));
    }
    let path = std::path::Path::new(name);
    let candidates = [
        path.to_path_buf(),
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios"))
            .join(format!("{name}.toml")),
        PathBuf::from("robot/scenarios").join(format!("{name}.toml")),
    ];
    let found = candidates
        .iter()
        .find(|p| p.is_file())
        .ok_or_else(|| format!("scenario `{name}`: no such file (and not in robot/scenarios/)"))?;
    Scenario::load(found).map_err(|e| e.to_string())
}

fn progress_bar(len: u64, template: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    if let Ok(style) = indicatif::ProgressStyle::with_template(template) {
        bar.set_style(style);
    }
    bar
}

#[cfg(feature = "learned")]
fn print_learned(
    seed: u64,
    trials: usize,
    min_keypoint: Option<f64>,
    flip_test: bool,
    weights: Option<&std::path::Path>,
    crop_sigma: Option<f64>,
    min_box_iou: Option<f64>,
) -> Result<(), String> {
    use robot::perception::learned::{LearnedChain, eval::compare_sources, train};
    use robot::perception::render::SceneSampler;
    let mut chain = match weights {
        Some(dir) => LearnedChain::load(dir, Default::default()),
        None => LearnedChain::shipped(),
    }
    .map_err(|e| e.to_string())?;
    chain.config.flip_test = flip_test;
    if let Some(c) = crop_sigma {
        chain.config.crop_sigma = c;
    }
    if let Some(b) = min_box_iou {
        chain.config.min_box_iou = b;
    }
    if let Some(k) = min_keypoint {
        chain.config.min_keypoint = k;
    }
    let det_set = train::detector_samples(&SceneSampler::default(), train::HELD_OUT_SEED, trials);
    let coarse_dets =
        train::coarse_detections(&chain.frozen().detector, &det_set).map_err(|e| e.to_string())?;
    let coarse = train::evaluate_detections(
        &det_set,
        &coarse_dets,
        [1.0, 8.0],
        chain.config.min_detection,
    );
    let stage_dets = train::chain_detections(&chain, &det_set).map_err(|e| e.to_string())?;
    let det = train::evaluate_detections(&det_set, &stage_dets, [1.0, 8.0], chain.threshold());
    let kp_sampler = SceneSampler {
        range: [1.5, 10.0],
        ..SceneSampler::default()
    };
    let kp_set = train::keypoint_samples(&kp_sampler, train::HELD_OUT_SEED, trials, true, 2);
    let kp = train::evaluate_keypoints(
        &chain.frozen().keypoints,
        &kp_set,
        chain.config.min_keypoint,
        chain.config.flip_test,
    )
    .map_err(|e| e.to_string())?;
    say!();
    say!(
        "LEARNED, held-out synthetic sets of {trials} | detection stage ({}, threshold {:.2}) recall@IoU0.5 (1-8 m) {:.3} over {} images, mean IoU {:.3}, false positives {:.3} over {} empty images",
        if chain.refining() {
            format!(
                "coarse detector, refiner{} on its best {} candidates >= {}",
                if chain.config.refine_flip {
                    " with its test-time flip"
                } else {
                    ""
                },
                chain.config.candidates,
                chain.config.min_candidate
            )
        } else {
            "coarse detector alone".to_owned()
        },
        chain.threshold(),
        det.recall,
        det.positives,
        det.mean_iou,
        det.false_positive_rate,
        det.empties
    );
    if chain.refining() {
        say!(
            " coarse detector alone (threshold {:.2}): recall@IoU0.5 {:.3}, mean IoU {:.3}, false positives {:.3}",
            chain.config.min_detection,
            coarse.recall,
            coarse.mean_iou,
            coarse.false_positive_rate
        );
    }
    say!(
        " keypoints (crops 64x64{}): mean error {:.2} px, {:.1} % within 3 px, visible only {:.2} px, {:.1} full-image px over {} keypoints; confidence >= {}: {:.1} % kept, {:.2} px, {:.1} % within 3 px",
        if flip_test { ", test-time flip" } else { "" },
        kp.mean_px,
        100.0 * kp.within_3px,
        kp.mean_visible_px,
        kp.mean_full_px,
        kp.keypoints,
        chain.config.min_keypoint,
        100.0 * kp.kept,
        kp.kept_mean_px,
        100.0 * kp.kept_within_3px
    );
    let bins = train::detector_breakdown(&det_set, &stage_dets, chain.threshold());
    say!(
        " detection stage per range (hits / trolleys, misses: low confidence + poor box, of them truncated):{}",
        bins.iter()
            .map(|b| format!(
                " {}-{} m {}/{} ({}+{}, {})",
                b.from,
                b.from + 1.0,
                b.hits,
                b.positives,
                b.low_confidence,
                b.poor_box,
                b.truncated_misses
            ))
            .collect::<String>()
    );
    let kb = train::keypoint_breakdown(&chain.frozen().keypoints, &kp_set, chain.config.flip_test)
        .map_err(|e| e.to_string())?;
    let cell = |e: &train::ErrorStats| {
        format!(
            "{:.2} px / {:.1} % ({})",
            e.mean(),
            100.0 * e.within_share(),
            e.n
        )
    };
    say!(
        " keypoints (mean / within 3 px (count)): visible {}, hidden {}; per keypoint (RL RR FL FR HL HR):{}",
        cell(&kb.visible),
        cell(&kb.hidden),
        kb.per_keypoint
            .iter()
            .map(|e| format!(" {}", cell(e)))
            .collect::<String>()
    );
    say!(
        " keypoints per view yaw (0 = the back, 180 = the front):{}",
        kb.per_view
            .iter()
            .enumerate()
            .map(|(i, e)| format!(" {}°: {}", i * 360 / train::VIEW_BINS, cell(e)))
            .collect::<String>()
    );
    let g = |g: &train::GrossErrors| {
        format!(
            "left/right {}, front/back {}, diagonal {}, other keypoint {}, elsewhere {}",
            g.left_right, g.front_back, g.diagonal, g.other_keypoint, g.elsewhere
        )
    };
    say!(
        " keypoints > 3 px off, on the true position of: visible {}; hidden {}",
        g(&kb.gross_visible),
        g(&kb.gross_hidden)
    );
    let both = compare_sources(&chain, seed, trials, [3.0, 8.0]).map_err(|e| e.to_string())?;
    say!("MONO CHAIN on rendered scenes, 3-8 m, random yaw, people and boxes | {trials} scenes");
    for s in &both {
        say!(
            " {:<42} mean {:.3} m / {:.3} rad, median {:.3} m / {:.3} rad, failures {} ({:.1} %), {:.1} keypoints used{}",
            s.name,
            s.mean_pos,
            s.mean_yaw,
            s.median_pos,
            s.median_yaw,
            s.failures,
            100.0 * s.failures as f64 / s.trials.max(1) as f64,
            s.mean_keypoints,
            if s.mean_ms > 0.0 {
                format!(", inference {:.1} ms per frame", s.mean_ms)
            } else {
                String::new()
            }
        );
        say!(
            "   yaw error > {} rad: {} (turned by about pi: {}); per view yaw of the truth:{}",
            robot::perception::learned::eval::GROSS_YAW,
            s.gross_yaw,
            s.flipped_yaw,
            s.gross_per_view
                .iter()
                .enumerate()
                .map(|(i, n)| format!(" {}°: {n}", i * 360 / train::VIEW_BINS))
                .collect::<String>()
        );
    }
    Ok(())
}

#[cfg(feature = "learned")]
struct BarMonitor(indicatif::ProgressBar);

#[cfg(feature = "learned")]
impl robot::perception::learned::train::TrainMonitor for BarMonitor {
    fn message(&mut self, text: &str) {
        if self.0.is_hidden() {
            eprintln!("{text}");
        } else {
            self.0.println(text);
        }
    }
    fn step(&mut self, _step: usize, loss: f64) {
        self.0.set_message(format!("loss {loss:.4}"));
        self.0.inc(1);
    }
}

/// The options of `trolley train` (each network reads its own; see `run_train`).
#[cfg(feature = "learned")]
#[derive(Debug, clap::Args)]
struct TrainArgs {
    /// Optimiser steps (default: 800 for the detector, 900 for the keypoints).
    #[arg(long)]
    steps: Option<usize>,
    /// Seed of the training images and batches.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Rendered training samples (default: 1200 images / 1500 crops).
    #[arg(long)]
    samples: Option<usize>,
    /// Samples per step (default: 8 images / 12 crops).
    #[arg(long)]
    batch: Option<usize>,
    /// Held-out samples validated during training.
    #[arg(long)]
    validation: Option<usize>,
    /// Start from these weights instead of a random initialisation.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Peak learning rate (default 2e-3; lower to fine-tune from --init).
    #[arg(long)]
    learning_rate: Option<f64>,
    /// Validate (and save, and refresh the hard crops) every this many steps (default 200).
    #[arg(long)]
    validate_every: Option<usize>,
    /// Keypoints only: loss weight of a hidden keypoint relative to a visible one.
    #[arg(long)]
    hidden_weight: Option<f64>,
    /// Keypoints only: share of every batch drawn from the training crops the current
    /// network gets wrong (a keypoint more than 3 px off), refreshed at every validation.
    #[arg(long)]
    hard_share: Option<f64>,
    /// Keypoints only: share of the training crops rendered at the back, side and front
    /// views at 4-8 m, where the errors were largest.
    #[arg(long)]
    focus_share: Option<f64>,
    /// Keypoints only: refresh the hard crops at the first validation at least this many
    /// steps after the last refresh (default: at every validation).
    #[arg(long)]
    hard_every: Option<usize>,
    /// Keypoints only: validate and keep an exponential moving average of the weights
    /// with this decay per step (e.g. 0.998) instead of the current weights.
    #[arg(long)]
    ema: Option<f64>,
    /// Detector only: keep the checkpoint with the best recall minus false-positive rate
    /// on the calibration set instead of the last one.
    #[arg(long)]
    keep_best: bool,
    /// Detector and refiner only: this many extra training scenes with the trolley at
    /// 5-8.5 m (default 0).
    #[arg(long)]
    far: Option<usize>,
    /// Refiner only, from scratch: the side of its crop, 48 (default) or 64 px (a
    /// fine-tune keeps the side of its --init weights).
    #[arg(long)]
    refine_crop: Option<usize>,
    /// Detector only: weight of the ranking term (the trolley's own cell above the most
    /// confident cell away from it by a margin; default 0, off).
    #[arg(long)]
    rank_weight: Option<f64>,
    /// Detector only: share of every batch drawn from the training images whose best
    /// cell lies off the trolley (IoU < 0.3), refreshed at every validation (default 0).
    #[arg(long)]
    off_share: Option<f64>,
    /// Detector only: also save every validated checkpoint as
    /// `detector-step{N}.safetensors` beside the output.
    #[arg(long)]
    save_checkpoints: bool,
}

#[cfg(feature = "learned")]
fn run_train(network: &str, args: &TrainArgs, out: &std::path::Path) -> Result<(), String> {
    let TrainArgs {
        steps,
        seed,
        samples,
        batch,
        validation,
        ref init,
        learning_rate,
        validate_every,
        hidden_weight,
        hard_share,
        focus_share,
        hard_every,
        ema,
        far,
        keep_best,
        refine_crop,
        rank_weight,
        off_share,
        save_checkpoints,
    } = *args;
    use robot::perception::learned::{DETECTOR_FILE, KEYPOINTS_FILE, REFINER_FILE, train};
    let mut cfg = match network {
        "detector" => train::TrainConfig::detector(),
        "refiner" => train::TrainConfig::refiner(),
        "keypoints" => train::TrainConfig::keypoints(),
        other => {
            return Err(format!(
                "train: unknown network `{other}` (detector, refiner or keypoints)"
            ));
        }
    };
    cfg.seed = seed;
    if let Some(s) = steps {
        cfg.steps = s;
    }
    if let Some(s) = samples {
        cfg.samples = s;
    }
    if let Some(b) = batch {
        cfg.batch = b;
    }
    if let Some(v) = validation {
        cfg.validation = v;
    }
    if let Some(lr) = learning_rate {
        if !(lr.is_finite() && lr > 0.0) {
            return Err(format!(
                "train: --learning-rate must be a positive number, got {lr}"
            ));
        }
        cfg.learning_rate = lr;
    }
    let mut emphasis = train::KeypointEmphasis::default();
    let keypoint_options = [
        ("--hidden-weight", hidden_weight.is_some()),
        ("--hard-share", hard_share.is_some()),
        ("--focus-share", focus_share.is_some()),
        ("--hard-every", hard_every.is_some()),
        ("--ema", ema.is_some()),
    ];
    if network != "keypoints"
        && let Some((flag, _)) = keypoint_options.iter().find(|(_, given)| *given)
    {
        return Err(format!("train: {flag} is for the keypoints only"));
    }
    // Each given option is checked on its own by `KeypointEmphasis::validate` (the defaults
    // are valid), so the error names the flag.
    let mut set =
        |flag: &str, apply: &dyn Fn(&mut train::KeypointEmphasis)| -> Result<(), String> {
            apply(&mut emphasis);
            emphasis
                .validate()
                .map_err(|e| format!("train: {flag}: {e}"))
        };
    if let Some(w) = hidden_weight {
        set("--hidden-weight", &|e| e.hidden_weight = w)?;
    }
    if let Some(h) = hard_share {
        set("--hard-share", &|e| e.hard_share = h)?;
    }
    if let Some(h) = hard_every {
        set("--hard-every", &|e| e.hard_every = h)?;
    }
    if let Some(f) = focus_share {
        set("--focus-share", &|e| e.focus_share = f)?;
    }
    if let Some(d) = ema {
        set("--ema", &|e| e.ema_decay = d)?;
    }
    if let Some(f) = far {
        if network == "keypoints" {
            return Err("train: --far is for the detector and the refiner only".into());
        }
        cfg.far = f;
    }
    if let Some(c) = refine_crop {
        if network != "refiner" {
            return Err("train: --refine-crop is for the refiner only".into());
        }
        if init.is_some() {
            return Err(
                "train: --refine-crop is for a refiner from scratch (a fine-tune keeps the crop side of its --init weights)"
                    .into(),
            );
        }
        if !robot::perception::learned::nets::REFINE_SIZES.contains(&c) {
            return Err(format!(
                "train: --refine-crop must be one of {:?}, got {c}",
                robot::perception::learned::nets::REFINE_SIZES
            ));
        }
        cfg.refine_crop = c;
    }
    if keep_best {
        if network != "detector" {
            return Err("train: --keep-best is for the detector only (the refiner and the keypoints always keep their best checkpoint)".into());
        }
        cfg.keep_best = true;
    }
    let detector_options = [
        ("--rank-weight", rank_weight.is_some()),
        ("--off-share", off_share.is_some()),
        ("--save-checkpoints", save_checkpoints),
    ];
    if network != "detector"
        && let Some((flag, _)) = detector_options.iter().find(|(_, given)| *given)
    {
        return Err(format!("train: {flag} is for the detector only"));
    }
    if let Some(w) = rank_weight {
        if !(w.is_finite() && w >= 0.0) {
            return Err(format!(
                "train: --rank-weight must be a number of at least 0, got {w}"
            ));
        }
        cfg.rank_weight = w;
    }
    if let Some(f) = off_share {
        if !(0.0..=1.0).contains(&f) {
            return Err(format!("train: --off-share must be in [0, 1], got {f}"));
        }
        cfg.off_share = f;
    }
    cfg.save_checkpoints = save_checkpoints;
    if cfg.steps == 0 || cfg.samples == 0 || cfg.batch == 0 {
        return Err("train: --steps, --samples and --batch must be positive".into());
    }
    if let Some(v) = validate_every {
        if v == 0 {
            return Err("train: --validate-every must be positive".into());
        }
        cfg.validate_every = v;
    }
    cfg.validate_every = cfg.validate_every.min(cfg.steps);
    let bar = progress_bar(
        cfg.steps as u64,
        "{elapsed_precise} [{bar:40}] {pos}/{len} steps, {msg} (eta {eta})",
    );
    let mut monitor = BarMonitor(bar.clone());
    let start = std::time::Instant::now();
    if network == "refiner" || network == "detector" {
        let (path, trained) = if network == "refiner" {
            let detector = robot::perception::learned::load_detector(
                &out.join(DETECTOR_FILE),
                &robot::perception::learned::candle_core::Device::Cpu,
            )
            .map_err(|e| format!("train refiner: the detector beside it: {e}"))?;
            let path = out.join(REFINER_FILE);
            let trained =
                train::train_refiner(&cfg, &detector, init.as_deref(), &path, &mut monitor);
            (path, trained)
        } else {
            let path = out.join(DETECTOR_FILE);
            let trained = train::train_detector(&cfg, init.as_deref(), &path, &mut monitor);
            (path, trained)
        };
        let (threshold, m) = trained.map_err(|e| e.to_string())?;
        bar.finish();
        let measured = if network == "refiner" {
            "the detection stage's held-out"
        } else {
            "held-out"
        };
        say!(
            "{network}: {} steps in {:.0} s, calibrated threshold {threshold:.2}; at it {measured} recall@IoU0.5 (1-8 m) {:.3} over {} images, mean IoU {:.3}, false positives {:.3} over {} empty images -> {}",
            cfg.steps,
            start.elapsed().as_secs_f64(),
            m.recall,
            m.positives,
            m.mean_iou,
            m.false_positive_rate,
            m.empties,
            path.display()
        );
    } else {
        let path = out.join(KEYPOINTS_FILE);
        let (at, m) = train::train_keypoints(&cfg, &emphasis, init.as_deref(), &path, &mut monitor)
            .map_err(|e| e.to_string())?;
        bar.finish();
        say!(
            "keypoints: {} steps in {:.0} s, kept the checkpoint of step {at} (best on the validation set): mean error {:.2} crop px ({:.2} visible only, {:.1} full-image px), {:.1} % within 3 px over {} keypoints -> {}",
            cfg.steps,
            start.elapsed().as_secs_f64(),
            m.mean_px,
            m.mean_visible_px,
            m.mean_full_px,
            100.0 * m.within_3px,
            m.keypoints,
            path.display()
        );
    }
    Ok(())
}

fn sim_config(
    rti: bool,
    no_governor: bool,
    localization: &str,
    keypoints: &str,
) -> Result<SimConfig, String> {
    let mut config = SimConfig {
        keypoints: keypoints.parse()?,
        ..SimConfig::default()
    };
    if rti {
        config.planner.mode = robot::control::planner::SolveMode::Rti;
    }
    if no_governor {
        config.planner.governor = None;
    }
    config.localization_mode = match localization {
        "truth" => LocalizationMode::Truth,
        "amcl" => LocalizationMode::Amcl,
        other => return Err(format!("--localization: `truth` or `amcl`, got `{other}`")),
    };
    Ok(config)
}

fn print_estimation(e: &robot::sim::estimation::EstimationMetrics) {
    say!(
        "  AMCL: mean error {:.1} mm / {:.4} rad, max {:.1} mm, max while docking {:.1} mm; stopped (lost/blind) {} steps",
        e.mean_position_error * 1e3,
        e.mean_heading_error,
        e.max_position_error * 1e3,
        e.max_docking_error * 1e3,
        e.lost_steps
    );
    if let (Some(t), Some(err)) = (e.localized_at, e.localized_error) {
        say!(
            "  localised (covariance below the lost thresholds) at t = {t:.1} s, error then {:.1} mm",
            err * 1e3
        );
    }
    say!(
        "  people tracks >= 1 s old: {} samples, position error mean {:.1} mm (p95 {:.1}), velocity error mean {:.3} m/s (p95 {:.3})",
        e.track_samples,
        e.track_position_error * 1e3,
        e.track_position_p95 * 1e3,
        e.track_velocity_error,
        e.track_velocity_p95
    );
}

fn run_sim(
    name: &str,
    seed: u64,
    out: Option<&std::path::Path>,
    config: SimConfig,
) -> Result<(), String> {
    let scenario = load_scenario(name, seed)?;
    let mut sim = Simulation::new(&scenario, config, seed).map_err(|e| e.to_string())?;
    let bar = progress_bar(
        (scenario.duration * 10.0) as u64,
        "{spinner} [{elapsed_precise}] {bar:40} sim {pos}/{len} ticks {msg}",
    );
    let metrics = sim.run(|t| {
        bar.set_position((t * 10.0).round() as u64);
    });
    bar.finish_and_clear();
    print_metrics(&metrics);
    if let Some(dir) = out {
        fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let text = serde_json::to_string_pretty(&metrics).map_err(|e| e.to_string())?;
        let m = dir.join("metrics.json");
        fs::write(&m, text).map_err(|e| format!("{}: {e}", m.display()))?;
        let svg = dir.join("trajectory.svg");
        fs::write(&svg, robot::sim::plot::svg(&sim))
            .map_err(|e| format!("{}: {e}", svg.display()))?;
        say!("wrote {} and {}", m.display(), svg.display());
    }
    Ok(())
}

fn print_metrics(m: &Metrics) {
    say!(
        "scenario {} (seed {}): {} after {:.1} s, final stage {}{}",
        m.scenario,
        m.seed,
        if m.success { "SUCCESS" } else { "FAILURE" },
        m.time,
        m.final_stage,
        m.failure
            .as_ref()
            .map(|f| format!(" ({f})"))
            .unwrap_or_default()
    );
    let stages: Vec<String> = m
        .stage_time
        .iter()
        .map(|(k, v)| format!("{k} {v:.1} s"))
        .collect();
    say!("  time per stage: {}", stages.join(", "));
    match m.docking_error {
        Some([p, y]) => say!(
            "  final docking error: {:.1} mm, {:.4} rad ({} attempts)",
            p * 1e3,
            y,
            m.dock_attempts
        ),
        None => say!("  final docking error: - (no catch)"),
    }
    say!(
        "  minimum clearance {:.3} m; collisions: static {} / people {} (physics steps)",
        m.min_clearance,
        m.collisions_static,
        m.collisions_person
    );
    say!(
        "  trolley in the LiDAR field of view: {:.1} % of the docking time",
        100.0 * m.fov_kept
    );
    say!(
        "  solver time median {:.2} ms, p99 {:.2} ms, max {:.2} ms; statuses {:?}",
        m.solver_ms[0],
        m.solver_ms[1],
        m.solver_ms[2],
        m.solver_status
    );
    if !m.events.is_empty() {
        say!("  events {:?}", m.events);
    }
    if let Some(e) = &m.estimation {
        print_estimation(e);
    }
}

fn parse_seeds(s: &str) -> Result<std::ops::Range<u64>, String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("--seeds must look like A..B, got `{s}`"))?;
    let a: u64 = a
        .trim()
        .parse()
        .map_err(|_| format!("--seeds: bad start `{a}`"))?;
    let b: u64 = b
        .trim()
        .parse()
        .map_err(|_| format!("--seeds: bad end `{b}`"))?;
    if b <= a {
        return Err(format!("--seeds: empty range `{s}`"));
    }
    Ok(a..b)
}

fn run_batch(
    seeds: &str,
    json: Option<&std::path::Path>,
    config: SimConfig,
    methods: &[Method],
) -> Result<(), String> {
    let range = parse_seeds(seeds)?;
    let mut results = Vec::new();
    for &method in methods {
        let config = method.configure(config);
        let bar = progress_bar(
            range.end - range.start,
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} runs {msg}",
        );
        let mut runs = Vec::new();
        let mut all_times = Vec::new();
        for seed in range.clone() {
            let scenario = Scenario::random(seed);
            let mut sim = Simulation::new(&scenario, config, seed).map_err(|e| e.to_string())?;
            let m = sim.run(|_| {});
            all_times.extend(sim.solve_times().iter().map(|t| t * 1e3));
            bar.set_message(format!(
                "{}: last {} {}",
                method.name(),
                m.scenario,
                if m.success { "ok" } else { "FAILED" }
            ));
            bar.inc(1);
            runs.push(m);
        }
        bar.finish_and_clear();
        say!("== method {}", method.name());
        print_batch(seeds, &runs, &mut all_times);
        results.push((method, runs));
    }
    if results.len() > 1 {
        say!();
        print_comparison(&results);
    }
    if let Some(path) = json {
        let text = if let [(_, runs)] = results.as_slice() {
            serde_json::to_string_pretty(runs)
        } else {
            let by_method: std::collections::BTreeMap<&str, &Vec<Metrics>> =
                results.iter().map(|(m, r)| (m.name(), r)).collect();
            serde_json::to_string_pretty(&by_method)
        }
        .map_err(|e| e.to_string())?;
        fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(())
}

/// One row per method: success, collisions, clearance, docking error, mean time per stage.
fn print_comparison(results: &[(Method, Vec<Metrics>)]) {
    say!(
        "| method | success | runs with a collision | min clearance m (worst / median) | docking error mm, rad (median / max) | mean s: approach / dock / return (runs reaching it) |"
    );
    say!("|---|---|---|---|---|---|");
    for (method, runs) in results {
        let n = runs.len();
        let ok = runs.iter().filter(|m| m.success).count();
        let collided = runs
            .iter()
            .filter(|m| m.collisions_static + m.collisions_person > 0)
            .count();
        let mut clear: Vec<f64> = runs.iter().map(|m| m.min_clearance).collect();
        let mut dock_p: Vec<f64> = runs
            .iter()
            .filter_map(|m| m.docking_error.map(|d| d[0] * 1e3))
            .collect();
        let mut dock_y: Vec<f64> = runs
            .iter()
            .filter_map(|m| m.docking_error.map(|d| d[1]))
            .collect();
        let stage = |name: &str| {
            let t: Vec<f64> = runs
                .iter()
                .filter_map(|m| m.stage_time.get(name).copied())
                .collect();
            if t.is_empty() {
                "-".to_owned()
            } else {
                format!("{:.1}", t.iter().sum::<f64>() / t.len() as f64)
            }
        };
        let dock = if dock_p.is_empty() {
            "- (no catch)".to_owned()
        } else {
            format!(
                "{:.1} / {:.1}, {:.4} / {:.4} ({} catches)",
                median(&mut dock_p),
                quantile(&mut dock_p, 1.0),
                median(&mut dock_y),
                quantile(&mut dock_y, 1.0),
                dock_p.len()
            )
        };
        say!(
            "| {} | {ok}/{n} ({:.0} %) | {collided} | {:.3} / {:.3} | {dock} | {} / {} / {} |",
            method.name(),
            100.0 * ok as f64 / n.max(1) as f64,
            quantile(&mut clear, 0.0),
            median(&mut clear),
            stage("approach"),
            stage("dock"),
            stage("return"),
        );
    }
}

fn print_batch(seeds: &str, runs: &[Metrics], all_times: &mut [f64]) {
    say!(
        "{:<12} {:>7} {:>8} {:>6} {:>9} {:>9} {:>7} {:>8} {:>8}  failure",
        "scenario",
        "success",
        "time s",
        "coll",
        "dock mm",
        "dock rad",
        "fov %",
        "clear m",
        "p99 ms"
    );
    for m in runs {
        let (p, y) = m
            .docking_error
            .map_or((f64::NAN, f64::NAN), |[p, y]| (p * 1e3, y));
        say!(
            "{:<12} {:>7} {:>8.1} {:>6} {:>9.1} {:>9.4} {:>7.1} {:>8.3} {:>8.2}  {}",
            m.scenario,
            m.success,
            m.time,
            m.collisions_static + m.collisions_person,
            p,
            y,
            100.0 * m.fov_kept,
            m.min_clearance,
            m.solver_ms[1],
            m.failure.clone().unwrap_or_default()
        );
    }
    let n = runs.len();
    let ok = runs.iter().filter(|m| m.success).count();
    let collided = runs
        .iter()
        .filter(|m| m.collisions_static + m.collisions_person > 0)
        .count();
    let mut dock_p: Vec<f64> = runs
        .iter()
        .filter_map(|m| m.docking_error.map(|d| d[0] * 1e3))
        .collect();
    let mut dock_y: Vec<f64> = runs
        .iter()
        .filter_map(|m| m.docking_error.map(|d| d[1]))
        .collect();
    let within = runs
        .iter()
        .filter(|m| m.docking_error.is_some_and(|[p, y]| p <= 0.02 && y <= 0.02))
        .count();
    let fov: Vec<f64> = runs
        .iter()
        .map(|m| m.fov_kept)
        .filter(|f| f.is_finite())
        .collect();
    let fov_min = fov.iter().copied().fold(f64::INFINITY, f64::min);
    let fov_mean = fov.iter().sum::<f64>() / fov.len().max(1) as f64;
    let clear_min = runs
        .iter()
        .map(|m| m.min_clearance)
        .fold(f64::INFINITY, f64::min);
    say!();
    say!(
        "runs {n} (seeds {seeds}): success {ok} ({:.1} %), runs with a collision {collided}, min clearance {clear_min:.3} m",
        100.0 * ok as f64 / n.max(1) as f64
    );
    say!(
        "docking error: median {:.1} mm / {:.4} rad, max {:.1} mm / {:.4} rad; within 2 cm and 0.02 rad: {within}/{}",
        median(&mut dock_p),
        median(&mut dock_y),
        quantile(&mut dock_p, 1.0),
        quantile(&mut dock_y, 1.0),
        dock_p.len()
    );
    say!(
        "trolley in the LiDAR field of view while docking: mean {:.2} %, worst run {:.2} %",
        100.0 * fov_mean,
        100.0 * fov_min
    );
    say!(
        "solver time over all steps: median {:.2} ms, p99 {:.2} ms, max {:.2} ms (control period 100 ms)",
        median(all_times),
        quantile(all_times, 0.99),
        quantile(all_times, 1.0)
    );
    let mut failures: std::collections::BTreeMap<String, usize> = std::collections::BTreeMap::new();
    for m in runs {
        if let Some(f) = &m.failure {
            *failures.entry(f.clone()).or_default() += 1;
        }
    }
    if !failures.is_empty() {
        say!("failures: {failures:?}");
    }
    let est: Vec<&robot::sim::estimation::EstimationMetrics> =
        runs.iter().filter_map(|m| m.estimation.as_ref()).collect();
    if !est.is_empty() {
        let steps: usize = est.iter().map(|e| e.steps).sum();
        let w = |f: fn(&robot::sim::estimation::EstimationMetrics) -> f64| {
            est.iter().map(|e| f(e) * e.steps as f64).sum::<f64>() / steps.max(1) as f64
        };
        let samples: usize = est.iter().map(|e| e.track_samples).sum();
        let tw = |f: fn(&robot::sim::estimation::EstimationMetrics) -> f64| {
            est.iter()
                .map(|e| f(e) * e.track_samples as f64)
                .sum::<f64>()
                / samples.max(1) as f64
        };
        let max = |f: fn(&robot::sim::estimation::EstimationMetrics) -> f64| {
            est.iter().map(|e| f(e)).fold(0.0, f64::max)
        };
        say!(
            "AMCL over {steps} steps: mean error {:.1} mm / {:.4} rad, max {:.1} mm, max while docking {:.1} mm; stopped (lost/blind) {} steps",
            1e3 * w(|e| e.mean_position_error),
            w(|e| e.mean_heading_error),
            1e3 * max(|e| e.max_position_error),
            1e3 * max(|e| e.max_docking_error),
            est.iter().map(|e| e.lost_steps).sum::<usize>()
        );
        say!(
            "people tracks >= 1 s old: {samples} samples, position error mean {:.1} mm (worst run p95 {:.1}), velocity error mean {:.3} m/s (worst run p95 {:.3})",
            1e3 * tw(|e| e.track_position_error),
            1e3 * max(|e| e.track_position_p95),
            tw(|e| e.track_velocity_error),
            max(|e| e.track_velocity_p95)
        );
    }
}
