//! Solves every instance of an instance file (default: the shared reference set) with the SQP
//! from the reference cold start, and prints status, iterations, objective against the
//! references, KKT error and time per instance, then medians per stage:
//!
//! ```text
//! cargo run --release -p integration-tests --example solve_instances [-- FILE] [OPTIONS]
//! ```
//!
//! Options: `--n20` (the N = 20 problems and references), `--approach` / `--dock` (one stage),
//! `--hessian project|mirror|gn`, `--full-step` (no line search), `--qp-warm` (warm-started
//! QPs after the first SQP iteration), `--memory K` (non-monotone line-search memory), `--repeats K` (best of K timed cold solves, default 5).

use std::time::Instant;

use generated::{Approach, ApproachN20, Dock, DockN20, approach_parameters, dock_parameters};
use robot::instances::{Instance, Stage, load, reference_path};
use runtime::OcpProblem;
use runtime::qp::WarmStart;
use runtime::sqp::{HessianApproximation, Sqp, SqpSettings, SqpStart};

thread_local! {
    static REPEATS: std::cell::Cell<usize> = const { std::cell::Cell::new(5) };
}

struct Row {
    stage: Stage,
    time_us: f64,
    iterations: u32,
    converged: bool,
}

fn solve<P: OcpProblem, const N: usize, const NX: usize, const NU: usize, const NG: usize>(
    sqp: &mut Sqp<P, N, NX, NU, NG, 0>,
    inst: &Instance,
    p: &[f64],
    reference: Option<(f64, f64)>,
) -> Row {
    let x0: [f64; NX] = std::array::from_fn(|i| inst.x0[i]);
    // Repeat to get a stable time; every solve is a full cold start.
    let repeats = REPEATS.with(std::cell::Cell::get);
    let mut best = f64::INFINITY;
    for _ in 0..repeats {
        let t = Instant::now();
        sqp.solve(&x0, p, SqpStart::Cold);
        best = best.min(t.elapsed().as_secs_f64());
    }
    let info = *sqp.info();
    let (ipopt, best_known) = reference.unwrap_or((f64::NAN, f64::NAN));
    println!(
        "{:<14} {:<13?} it {:>3} qp_it {:>4} obj {:>12.6} ipopt {:>12.6} best {:>12.6} rel {:>9.2e} kkt {:>8.1e} viol {:>8.1e} ls_fail {:>2} {:>9.1} us",
        inst.name,
        info.status,
        info.iterations,
        info.qp_iterations,
        info.objective,
        ipopt,
        best_known,
        (info.objective - best_known) / best_known.abs().max(1.0),
        info.residuals.max(),
        info.max_violation,
        info.line_search_failures,
        best * 1e6
    );
    Row {
        stage: inst.stage,
        time_us: best * 1e6,
        iterations: info.iterations,
        converged: info.status.is_converged(),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else if v.len() % 2 == 1 {
        v[v.len() / 2]
    } else {
        0.5 * (v[v.len() / 2 - 1] + v[v.len() / 2])
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let n20 = args.iter().any(|a| a == "--n20");
    let path = args
        .iter()
        .enumerate()
        .find(|(i, a)| {
            !a.starts_with("--")
                && (*i == 0
                    || !matches!(
                        args[i - 1].as_str(),
                        "--hessian" | "--repeats" | "--memory" | "--ws-floor"
                    ))
        })
        .map(|(_, a)| a)
        .map_or_else(reference_path, std::path::PathBuf::from);
    let set = match load(&path) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let mut settings = SqpSettings::default();
    let mut only: Option<Stage> = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--hessian" => {
                settings = settings.with_hessian(match it.next().map(String::as_str) {
                    Some("mirror") => HessianApproximation::ExactMirror,
                    Some("gn") => HessianApproximation::GaussNewton,
                    _ => HessianApproximation::ExactProject,
                });
            }
            "--memory" => {
                let m = it.next().and_then(|r| r.parse().ok()).unwrap_or(8);
                settings = settings.with_nonmonotone_memory(m);
            }
            "--full-step" => settings = settings.with_line_search(false),
            "--qp-warm" => settings = settings.with_qp_warm_start(WarmStart::PrimalDual),
            "--qp-cold" => settings = settings.with_qp_warm_start(WarmStart::Cold),
            "--ws-floor" => {
                let f = it.next().and_then(|r| r.parse().ok()).unwrap_or(1e-10);
                settings = settings.with_qp(settings.qp.with_warm_start_floor(f));
            }
            "--repeats" => {
                let r = it.next().and_then(|r| r.parse().ok()).unwrap_or(5);
                REPEATS.with(|c| c.set(r));
            }
            "--approach" => only = Some(Stage::Approach),
            "--dock" => only = Some(Stage::Dock),
            _ => {}
        }
    }
    let mut approach = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).expect("sqp"));
    let mut dock = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).expect("sqp"));
    let mut approach20 = Box::new(Sqp::<ApproachN20, 20, 3, 2, 8, 0>::new(settings).expect("sqp"));
    let mut dock20 = Box::new(Sqp::<DockN20, 20, 3, 3, 9, 0>::new(settings).expect("sqp"));
    let mut rows = Vec::new();
    for inst in &set.instances {
        if only.is_some_and(|s| s != inst.stage) {
            continue;
        }
        let refs = if n20 { inst.n20 } else { inst.reference };
        let refs = refs.map(|r| (r.ipopt_objective, r.best_known_objective));
        let row = match (inst.stage, n20) {
            (Stage::Approach, false) => {
                let p = approach_parameters(inst.goal, &inst.obstacles);
                solve(&mut approach, inst, &p, refs)
            }
            (Stage::Dock, false) => {
                let p = dock_parameters(inst.goal, &inst.obstacles, inst.target);
                solve(&mut dock, inst, &p, refs)
            }
            (Stage::Approach, true) => {
                let p = approach_parameters(inst.goal, &inst.obstacles);
                solve(&mut approach20, inst, &p, refs)
            }
            (Stage::Dock, true) => {
                let p = dock_parameters(inst.goal, &inst.obstacles, inst.target);
                solve(&mut dock20, inst, &p, refs)
            }
        };
        rows.push(row);
    }
    println!(
        "size_of Sqp: approach {} B, dock {} B, approach N=20 {} B, dock N=20 {} B",
        std::mem::size_of::<Sqp<Approach, 40, 3, 2, 8, 0>>(),
        std::mem::size_of::<Sqp<Dock, 40, 3, 3, 9, 0>>(),
        std::mem::size_of::<Sqp<ApproachN20, 20, 3, 2, 8, 0>>(),
        std::mem::size_of::<Sqp<DockN20, 20, 3, 3, 9, 0>>(),
    );
    for stage in [Stage::Approach, Stage::Dock] {
        let r: Vec<&Row> = rows.iter().filter(|r| r.stage == stage).collect();
        println!(
            "{stage:?}: converged {}/{}, median iterations {}, median time {:.1} us",
            r.iter().filter(|r| r.converged).count(),
            r.len(),
            median(r.iter().map(|r| f64::from(r.iterations)).collect()),
            median(r.iter().map(|r| r.time_us).collect()),
        );
    }
}
