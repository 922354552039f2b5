//! Times the Riccati IPM against Clarabel on random dock-shaped QPs (N = 40, nx = 3, nu = 3,
//! 9 one-sided general constraints per stage, two-sided bounds on 2 inputs), both at
//! tolerance 1e-6, in the same run:
//!
//! ```text
//! cargo run --release -p runtime --example qp_timing --features std
//! ```
//!
//! Prints the median solve times, the ratio, iteration counts and the warm-start time.
#![allow(clippy::needless_range_loop, non_snake_case)]

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use runtime::qp::{QpSettings, QpSolver, QpStatus, WarmStart};
use runtime::reference::solve_reference_with_tol;

const INSTANCES: usize = 50;
const REPEATS: usize = 20;
const TOL: f64 = 1e-6;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    // `--ipm-only` skips Clarabel (for profiling the Riccati IPM alone).
    let ipm_only = std::env::args().any(|a| a == "--ipm-only");
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let settings = QpSettings::default().with_tol(TOL);
    let mut solver = Box::new(QpSolver::<40, 3, 3, 9, 0>::new(settings).expect("valid settings"));
    let (mut t_ipm, mut t_warm, mut t_cl, mut t_cl_solve) = (vec![], vec![], vec![], vec![]);
    let (mut it_ipm, mut it_warm, mut it_cl, mut worst_obj) = (vec![], vec![], vec![], 0.0_f64);
    for _ in 0..INSTANCES {
        let qp = common::dock_qp(&mut rng);
        // Riccati IPM, cold: best of REPEATS runs (the solve is deterministic).
        let mut best = f64::INFINITY;
        for _ in 0..REPEATS {
            let t0 = Instant::now();
            let status = solver.solve(&qp, WarmStart::Cold);
            best = best.min(t0.elapsed().as_secs_f64());
            assert_eq!(status, QpStatus::Solved, "{:?}", solver.info());
        }
        t_ipm.push(best);
        it_ipm.push(f64::from(solver.info().iterations));
        let obj = solver.info().objective;
        // Warm start from the solution of a slightly perturbed QP.
        let mut perturbed = qp;
        for st in &mut perturbed.stages {
            for v in &mut st.r {
                *v *= 1.01;
            }
        }
        let mut best = f64::INFINITY;
        for _ in 0..REPEATS {
            solver.solve(&qp, WarmStart::Cold);
            let t0 = Instant::now();
            solver.solve(&perturbed, WarmStart::PrimalDual);
            best = best.min(t0.elapsed().as_secs_f64());
        }
        t_warm.push(best);
        it_warm.push(f64::from(solver.info().iterations));
        if ipm_only {
            continue;
        }
        // Clarabel: setup + solve, best of a few runs.
        let mut best = f64::INFINITY;
        let mut best_solve = f64::INFINITY;
        for _ in 0..5 {
            let t0 = Instant::now();
            let r = solve_reference_with_tol(&qp, TOL);
            best = best.min(t0.elapsed().as_secs_f64());
            best_solve = best_solve.min(r.solve_time);
            assert_eq!(r.status, QpStatus::Solved);
            it_cl.push(f64::from(r.iterations));
            worst_obj = worst_obj.max((r.objective - obj).abs() / r.objective.abs().max(1.0));
        }
        t_cl.push(best);
        t_cl_solve.push(best_solve);
    }
    if ipm_only {
        println!(
            "Riccati IPM cold median {:.1} us, warm median {:.1} us",
            median(&mut t_ipm) * 1e6,
            median(&mut t_warm) * 1e6
        );
        return;
    }
    let (ipm, warm, cl, cl_solve) = (
        median(&mut t_ipm),
        median(&mut t_warm),
        median(&mut t_cl),
        median(&mut t_cl_solve),
    );
    println!("dock-shaped QPs: N = 40, nx = 3, nu = 3, ng = 9, {INSTANCES} instances, tol {TOL:e}");
    println!(
        "Riccati IPM cold        median {:8.1} us  ({} iterations median)",
        ipm * 1e6,
        median(&mut it_ipm)
    );
    println!(
        "Riccati IPM warm (1%)   median {:8.1} us  ({} iterations median; primal-dual start from \
         the solution before a 1% change of r)",
        warm * 1e6,
        median(&mut it_warm)
    );
    println!(
        "Clarabel setup + solve  median {:8.1} us  ({} iterations median)",
        cl * 1e6,
        median(&mut it_cl)
    );
    println!("Clarabel solve only     median {:8.1} us", cl_solve * 1e6);
    println!(
        "ratio Clarabel / IPM: {:.1}x (setup + solve), {:.1}x (solve only)",
        cl / ipm,
        cl_solve / ipm
    );
    println!("largest objective difference (relative): {worst_obj:.1e}");
    println!(
        "size_of QpSolver<40, 3, 3, 9, 0> = {} bytes, OcpQp<40, 3, 3, 9, 0> = {} bytes",
        core::mem::size_of::<QpSolver<40, 3, 3, 9, 0>>(),
        core::mem::size_of::<runtime::qp::OcpQp<40, 3, 3, 9, 0>>()
    );
}
