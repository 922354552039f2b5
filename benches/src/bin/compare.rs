//! `compare`: this project's SQP, CasADi + IPOPT and OpEn side by side on an instance file.
//!
//! ```text
//! cargo run --release -p benches --bin compare -- --instances FILE [--json OUT] [--plot OUT]
//!     [--limit K] [--skip ipopt,open,clarabel,rti] [--repeat R] [--rounds M] [--closed-loop S]
//! ```
//!
//! On a shared machine the load drifts while the solvers run one after the other; with
//! `--rounds M` the solvers take turns M times and every solve time is the median over the
//! rounds, so each solver is timed across the whole run. In every round every solver also runs
//! the closed loop of the reference protocol, `S` MPC periods per instance (default 80), whose
//! period times are reported as medians over the rounds too; this project's SQP runs it twice,
//! as a full solve every period and as real-time iterations.

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::ExitCode;

use benches::peers::{self, OpenSettings};
use benches::{CompareError, Mode, Record, Solver, closed_loop, ours, plot, table};
use clap::Parser;
use runtime::sqp::SqpSettings;

/// Solves every instance of a file with this project's SQP and the peers, in one run.
#[derive(Parser, Debug)]
#[command(name = "compare")]
struct Args {
    /// Instance file in the format of shared/bench/instances.json.
    #[arg(long)]
    instances: PathBuf,
    /// Write every per-instance figure and the summaries as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the box plot of solve times (SVG) here.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Write the Markdown table here (it is always printed).
    #[arg(long)]
    table: Option<PathBuf>,
    /// Solve only the first K instances.
    #[arg(long)]
    limit: Option<usize>,
    /// Peers to leave out (ipopt, open, clarabel: the SQP on Clarabel's QP path, rti: the
    /// real-time closed loop); a missing peer that is not skipped is an error.
    #[arg(long, value_delimiter = ',')]
    skip: Vec<String>,
    /// Python interpreter of the peers.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Build directory of the peers (OpEn's generated crates); default: `compare-work` beside
    /// this executable.
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Time every solve of every solver this many times and report the median (the warm step
    /// restarts from the cold solution each time).
    #[arg(long, default_value_t = 1)]
    repeat: usize,
    /// Run all solvers this many times in turn (ours, IPOPT, OpEn, ours, ...) and report each
    /// solve time, and each closed-loop period's, as the median over the rounds.
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// MPC periods of the closed loop per instance and solver (0: no closed loop).
    #[arg(long, default_value_t = 80)]
    closed_loop: usize,
    /// OpEn's tolerance (PANOC and ALM infeasibility).
    #[arg(long, default_value_t = 1e-6)]
    open_tol: f64,
}

fn work_dir(args: &Args) -> PathBuf {
    if let Some(d) = &args.work_dir {
        return d.clone();
    }
    std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(|p| p.join("compare-work")))
        .unwrap_or_else(|| PathBuf::from("compare-work"))
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    // The instruction set this binary, our solver with it, was compiled for.
    let built_for = if cfg!(target_feature = "avx2") {
        "built for AVX2"
    } else if cfg!(target_feature = "avx") {
        "built for AVX"
    } else {
        "built for the baseline instruction set"
    };
    format!(
        "{cpu}, {cores} cores available, {}, {built_for}",
        std::env::consts::ARCH
    )
}

/// The items of the first round, each time (`time_us`) replaced by the median over all rounds of
/// the items with the same `key`.
fn median_over_rounds<T, K: std::hash::Hash + Eq>(
    mut rounds: Vec<Vec<T>>,
    key: impl Fn(&T) -> K,
    time_us: impl Fn(&mut T) -> &mut f64,
) -> Vec<T> {
    let mut times: HashMap<K, Vec<f64>> = HashMap::new();
    for item in rounds.iter_mut().flatten() {
        let t = *time_us(item);
        times.entry(key(item)).or_default().push(t);
    }
    let mut first = rounds.into_iter().next().unwrap_or_default();
    for item in &mut first {
        if let Some(t) = times.get_mut(&key(item)) {
            *time_us(item) = robot::solve::median(t);
        }
    }
    first
}

fn run(args: &Args) -> Result<(), CompareError> {
    let mut set = robot::instances::load(&args.instances)?;
    if let Some(k) = args.limit {
        set.instances.truncate(k);
    }
    let skippable = [
        Solver::Ipopt,
        Solver::Open,
        Solver::OursClarabel,
        Solver::OursRti,
    ];
    for s in &args.skip {
        if !skippable.iter().any(|p| p.key() == s) {
            return Err(CompareError::Peer {
                solver: "--skip",
                message: format!("unknown peer `{s}` (use ipopt, open, clarabel, rti)"),
            });
        }
    }
    let work = work_dir(args);
    std::fs::create_dir_all(&work).map_err(|source| CompareError::Io {
        path: work.display().to_string(),
        source,
    })?;
    eprintln!(
        "{} instances (N = {}) from {}",
        set.instances.len(),
        set.n,
        args.instances.display()
    );

    let clarabel = !args.skip.iter().any(|s| s == Solver::OursClarabel.key());
    let real_time = !args.skip.iter().any(|s| s == Solver::OursRti.key());
    let peer_file = work.join("peer_instances.json");
    let mut skipped = Vec::new();
    for solver in [Solver::Ipopt, Solver::Open] {
        if args.skip.iter().any(|s| s == solver.key()) {
            eprintln!("{}: skipped (--skip {})", solver.label(), solver.key());
            skipped.push((solver, format!("--skip {} given", solver.key())));
        }
    }
    let mut rounds = Vec::with_capacity(args.rounds.max(1));
    let mut warm_x0 = Vec::new();
    let mut loop_rounds = Vec::with_capacity(args.rounds.max(1));
    for round in 0..args.rounds.max(1) {
        if args.rounds > 1 {
            eprintln!("round {} of {}", round + 1, args.rounds);
        }
        let mut periods = Vec::new();
        let out = ours::run_ours(&set, SqpSettings::default(), args.repeat, clarabel)?;
        let mut records = out.records;
        if args.closed_loop > 0 {
            periods.extend(closed_loop::run_ours(
                &set,
                SqpSettings::default(),
                args.closed_loop,
                real_time,
            )?);
        }
        // The cold solutions, hence the warm-step states, are the same in every round.
        warm_x0 = out.warm_x0;
        peers::write_peer_instances(&set, &warm_x0, &peer_file)?;
        for solver in [Solver::Ipopt, Solver::Open] {
            if skipped.iter().any(|(s, _)| *s == solver) {
                continue;
            }
            eprintln!("{}: running", solver.label());
            let (rs, steps) = match solver {
                Solver::Ipopt => peers::run_ipopt(
                    &args.python,
                    &peer_file,
                    &work.join("ipopt.json"),
                    args.repeat,
                    args.closed_loop,
                )?,
                _ => peers::run_open(
                    &args.python,
                    &set,
                    &warm_x0,
                    &work.join("open"),
                    OpenSettings {
                        horizon: set.n,
                        tol: args.open_tol,
                        repeat: args.repeat,
                        periods: args.closed_loop,
                    },
                )?,
            };
            records.extend(rs);
            periods.extend(steps);
        }
        rounds.push(records);
        loop_rounds.push(periods);
    }
    let periods = median_over_rounds(
        loop_rounds,
        |s: &closed_loop::LoopStep| (s.solver, s.name.clone(), s.t),
        |s| &mut s.solve_time_us,
    );
    let (mut records, peer_records): (Vec<Record>, Vec<Record>) = median_over_rounds(
        rounds,
        |r: &Record| (r.solver, r.name.clone(), r.mode),
        |r| &mut r.solve_time_us,
    )
    .into_iter()
    .partition(|r| matches!(r.solver, Solver::Ours | Solver::OursClarabel));

    let index: HashMap<&str, usize> = set
        .instances
        .iter()
        .enumerate()
        .map(|(i, inst)| (inst.name.as_str(), i))
        .collect();
    for mut r in peer_records {
        let Some(&i) = index.get(r.name.as_str()) else {
            continue;
        };
        let inst = &set.instances[i];
        let x0 = match r.mode {
            Mode::Cold => inst.x0,
            Mode::Warm => warm_x0[i],
        };
        let e = ours::evaluate_instance(inst, set.n, &x0, &r.u)?;
        r.objective = e.objective;
        r.max_violation = e.max_violation;
        records.push(r);
    }
    table::fill_gaps(&mut records);
    let summaries = table::summarize(&records);
    let loop_summaries = closed_loop::summarize(&set, &periods);
    let mut md = table::markdown(&summaries, &skipped);
    if !periods.is_empty() {
        md.push_str(&closed_loop::markdown(&loop_summaries, args.closed_loop));
    }
    println!("{md}");
    if let Some(path) = &args.table {
        std::fs::write(path, &md).map_err(|source| CompareError::Io {
            path: path.display().to_string(),
            source,
        })?;
    }
    if let Some(path) = &args.json {
        let doc = serde_json::json!({
            "instances": args.instances.file_name().map(|f| f.to_string_lossy().into_owned()),
            "N": set.n,
            "machine": machine(),
            "repeat": args.repeat,
            "rounds": args.rounds.max(1),
            "unix_time": std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            "skipped": skipped.iter().map(|(s, why)| serde_json::json!({"solver": s, "why": why})).collect::<Vec<_>>(),
            "notes": table::NOTES,
            "summaries": summaries,
            "records": records.iter().collect::<Vec<&Record>>(),
            "closed_loop_periods": args.closed_loop,
            "closed_loop_summaries": loop_summaries,
            "closed_loop": periods,
        });
        let text = serde_json::to_string_pretty(&doc).map_err(|source| CompareError::Json {
            what: path.display().to_string(),
            source,
        })?;
        std::fs::write(path, text).map_err(|source| CompareError::Io {
            path: path.display().to_string(),
            source,
        })?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(path) = &args.plot {
        plot::box_plot(&records, path)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("compare: {e}");
            ExitCode::FAILURE
        }
    }
}
