// OpEn runner of the compare harness (copied into the build directory by `open_problem.py`).
//
// Included by one binary per stage (`src/bin/approach.rs`, `src/bin/dock.rs`, written by
// `open_problem.py`: the generated C of two opengen solvers cannot be linked into one binary),
// which defines `solver` (the generated crate), `N1`, `N`, `STAGE` and `V_BOUNDS` (the speed
// bounds). Links the solver
// in-process and reads jobs of its stage from the file named by the first argument, one per
// line:
//
// ```text
// stage name warm(0|1) loop_steps wx wy wth np p_1 .. p_np
// ```
//
// where `p` starts with x0. For each job it solves from the reference cold start (u = 0, fresh
// cache, multipliers explicitly zero), and when `warm` is 1 solves again from x0 = (wx, wy, wth)
// with the controls and multipliers shifted by one stage. With `loop_steps` S > 0 it then runs
// the MPC for S periods from x0 on the exact model (one RK4 step with the first control), each
// solve warm-started alike from the previous period's solution, and prints one "loop" record per
// period t = 0..=S (0: the cold solution) with its first control, which (saturated to the input
// bounds, a non-finite one 0) moves x_t to x_{t+1}. Prints one JSON record per solve; the time is measured around the `solve` call only.
// An optional second argument R repeats every cold and warm solve R times from the same start
// and reports the median time.

use std::time::Instant;

use optimization_engine::alm::AlmOptimizerStatus;

/// A JSON number, or `null` for NaN and infinities (which JSON cannot write).
fn num(v: f64) -> String {
    if v.is_finite() { format!("{v:e}") } else { "null".to_owned() }
}

fn record(name: &str, stage: &str, mode: &str, result: &Result<AlmOptimizerStatus, optimization_engine::SolverError>, us: f64, u: &[f64]) -> String {
    let us_list: Vec<String> = u.iter().map(|&v| num(v)).collect();
    match result {
        Ok(s) => format!(
            "{{\"name\":\"{name}\",\"stage\":\"{stage}\",\"mode\":\"{mode}\",\"status\":\"{:?}\",\"success\":{},\"iterations\":{},\"inner_iterations\":{},\"reported_objective\":{},\"infeasibility\":{},\"fpr\":{},\"penalty\":{},\"solve_time_us\":{},\"u\":[{}]}}",
            s.exit_status(),
            s.exit_status() == optimization_engine::core::ExitStatus::Converged,
            s.num_outer_iterations(),
            s.num_inner_iterations(),
            num(s.cost()),
            num(s.delta_y_norm_over_c()),
            num(s.last_problem_norm_fpr()),
            num(s.penalty()),
            num(us),
            us_list.join(",")
        ),
        Err(e) => {
            // The error's text may hold quotes or backslashes: keep it a JSON string.
            let why: String = format!("{e:?}").chars().map(|c| if c == '"' || c == '\\' { '\'' } else { c }).collect();
            format!(
                "{{\"name\":\"{name}\",\"stage\":\"{stage}\",\"mode\":\"{mode}\",\"status\":\"Error {why}\",\"success\":false,\"iterations\":0,\"inner_iterations\":0,\"reported_objective\":null,\"infeasibility\":null,\"fpr\":null,\"penalty\":null,\"solve_time_us\":{},\"u\":[{}]}}",
                num(us),
                us_list.join(",")
            )
        }
    }
}

/// Period of the reference model (s).
const DT: f64 = 0.1;

/// One RK4 step of the differential drive `d/dt (px, py, th) = (v cos th, v sin th, w)`.
fn rk4(x: [f64; 3], v: f64, w: f64) -> [f64; 3] {
    let f = |z: [f64; 3]| [v * z[2].cos(), v * z[2].sin(), w];
    let add = |z: [f64; 3], k: [f64; 3], h: f64| [z[0] + h * k[0], z[1] + h * k[1], z[2] + h * k[2]];
    let k1 = f(x);
    let k2 = f(add(x, k1, DT / 2.0));
    let k3 = f(add(x, k2, DT / 2.0));
    let k4 = f(add(x, k3, DT));
    let mut out = x;
    for i in 0..3 {
        out[i] += DT / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    out
}

/// The controls and ALM multipliers shifted by one stage (the last repeated); without
/// multipliers of the last solve, `y0`.
fn shifted(
    u: &[f64],
    result: &Result<AlmOptimizerStatus, optimization_engine::SolverError>,
    y0: &Option<Vec<f64>>,
    nu: usize,
    n1: usize,
) -> (Vec<f64>, Option<Vec<f64>>) {
    let mut us_shift = u[nu..].to_vec();
    us_shift.extend_from_slice(&u[nu * (N - 1)..]);
    let per = n1 / N;
    let y = result
        .as_ref()
        .ok()
        .and_then(|s| s.lagrange_multipliers().clone())
        .map(|y| {
            let mut s = y[per..].to_vec();
            s.extend_from_slice(&y[per * (N - 1)..]);
            s
        })
        .or_else(|| y0.clone());
    (us_shift, y)
}

fn main() {
    let path = std::env::args().nth(1).expect("usage: open_runner JOBS");
    let text = std::fs::read_to_string(&path).expect("cannot read the jobs file");
    let repeat: usize = std::env::args()
        .nth(2)
        .map_or(1, |r| r.parse().expect("repeat count"))
        .max(1);
    let median = |t: &mut Vec<f64>| {
        t.sort_by(f64::total_cmp);
        let n = t.len();
        if n % 2 == 1 { t[n / 2] } else { 0.5 * (t[n / 2 - 1] + t[n / 2]) }
    };
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let f: Vec<&str> = line.split_whitespace().collect();
        let (stage, name, warm) = (f[0], f[1], f[2] == "1");
        if stage != STAGE {
            continue;
        }
        let loop_steps: usize = f[3].parse().expect("loop steps");
        let wx0: Vec<f64> = f[4..7].iter().map(|v| v.parse().expect("number")).collect();
        let np: usize = f[7].parse().expect("np");
        let mut p: Vec<f64> = f[8..8 + np].iter().map(|v| v.parse().expect("number")).collect();
        let p0 = p.clone();
        let (solve, init, n1) = (solver::solve, solver::initialize_solver, N1);
        let nu = 2;
        // cold start: fresh cache, u = 0, multipliers explicitly zero (never the last solve's)
        let y0 = Some(vec![0.0; n1]);
        let mut times = Vec::new();
        let (mut cache, mut u, mut result) = (init(), vec![0.0; nu * N], None);
        for _ in 0..repeat {
            cache = init();
            u = vec![0.0; nu * N];
            let start = Instant::now();
            result = Some(solve(&p, &mut cache, &mut u, &y0, &None));
            times.push(start.elapsed().as_secs_f64() * 1e6);
        }
        let result = result.expect("at least one solve");
        let us = median(&mut times);
        println!("{}", record(name, stage, "cold", &result, us, &u));
        let cold = (u.clone(), result);
        if warm {
            // warm step: x0 advanced, controls and multipliers shifted by one stage
            p[..3].copy_from_slice(&wx0);
            let (us_shift, y) = shifted(&cold.0, &cold.1, &y0, nu, n1);
            times.clear();
            let (mut u, mut result) = (us_shift.clone(), None);
            for _ in 0..repeat {
                u = us_shift.clone();
                let start = Instant::now();
                result = Some(solve(&p, &mut cache, &mut u, &y, &None));
                times.push(start.elapsed().as_secs_f64() * 1e6);
            }
            let result = result.expect("at least one solve");
            let us = median(&mut times);
            println!("{}", record(name, stage, "warm", &result, us, &u));
        }
        // closed loop from x0, starting from the cold solution (period 0)
        if loop_steps == 0 {
            continue;
        }
        let mut x = [p0[0], p0[1], p0[2]];
        let (mut u, mut result) = cold;
        println!("{{\"t\":0,{}", &record(name, stage, "loop", &result, us, &u[..nu])[1..]);
        p.copy_from_slice(&p0);
        for t in 1..=loop_steps {
            // the robot applies the first control saturated to the bounds (non-finite: stop)
            let sat = |v: f64, lo: f64, hi: f64| if v.is_finite() { v.clamp(lo, hi) } else { 0.0 };
            x = rk4(x, sat(u[0], V_BOUNDS.0, V_BOUNDS.1), sat(u[1], -1.0, 1.0));
            p[..3].copy_from_slice(&x);
            let (us_shift, y) = shifted(&u, &result, &y0, nu, n1);
            u = us_shift;
            let start = Instant::now();
            result = solve(&p, &mut cache, &mut u, &y, &None);
            let us = start.elapsed().as_secs_f64() * 1e6;
            let line = record(name, stage, "loop", &result, us, &u[..nu]);
            println!("{{\"t\":{t},{}", &line[1..]);
        }
    }
}
