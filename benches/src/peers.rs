//! The peer solvers, run as subprocesses: CasADi + IPOPT (`python/casadi_ipopt.py`) and OpEn
//! (`python/open_problem.py` generates the solvers and a runner crate into a build directory;
//! the runner is built with cargo and times each `solve` call in-process).
//!
//! A peer whose tools are missing is an error that says how to install them or skip the peer
//! (`--skip ipopt`, `--skip open`), never a silently shorter table.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use robot::instances::InstanceSet;
use serde::Deserialize;

use crate::closed_loop::LoopStep;
use crate::{CompareError, Mode, Record, Solver};

/// The Python scripts of the comparison (`benches/python`).
pub fn python_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python")
}

fn peer_error(solver: Solver, message: String) -> CompareError {
    CompareError::Peer {
        solver: solver.label(),
        message,
    }
}

/// Checks that `python` can import `module`; the error says how to install it or skip `solver`.
pub fn check_module(python: &str, module: &str, solver: Solver) -> Result<(), CompareError> {
    let out = Command::new(python)
        .args(["-c", &format!("import {module}")])
        .output();
    let why = match out {
        Ok(o) if o.status.success() => return Ok(()),
        Ok(o) => String::from_utf8_lossy(&o.stderr)
            .lines()
            .last()
            .unwrap_or("")
            .to_owned(),
        Err(e) => format!("cannot run `{python}`: {e}"),
    };
    Err(peer_error(
        solver,
        format!(
            "Python module `{module}` is not importable ({why}); install the peers with \
             `benches/python/install.sh`, or pass `--skip {}` to leave this solver out",
            solver.key()
        ),
    ))
}

/// Writes the instances of `set` as JSON for the peers, each with `warm_x0` (the initial state
/// of the warm-started step).
pub fn write_peer_instances(
    set: &InstanceSet,
    warm_x0: &[[f64; 3]],
    path: &Path,
) -> Result<(), CompareError> {
    let instances: Vec<serde_json::Value> = set
        .instances
        .iter()
        .zip(warm_x0)
        .map(|(inst, w)| {
            serde_json::json!({
                "name": inst.name,
                "stage": inst.stage.name(),
                "x0": inst.x0,
                "goal": inst.goal,
                "obstacles": inst.obstacles,
                "target": inst.target,
                "warm_x0": w,
            })
        })
        .collect();
    let doc = serde_json::json!({
        "format": set.format, "N": set.n, "dt": set.dt, "instances": instances,
    });
    let text = serde_json::to_string(&doc).map_err(|source| CompareError::Json {
        what: path.display().to_string(),
        source,
    })?;
    std::fs::write(path, text).map_err(|source| CompareError::Io {
        path: path.display().to_string(),
        source,
    })
}

fn run(solver: Solver, cmd: &mut Command, what: &str) -> Result<Vec<u8>, CompareError> {
    let out = cmd
        .stderr(Stdio::inherit())
        .output()
        .map_err(|e| peer_error(solver, format!("cannot run {what}: {e}")))?;
    if !out.status.success() {
        return Err(peer_error(
            solver,
            format!("{what} failed ({}); its messages are above", out.status),
        ));
    }
    Ok(out.stdout)
}

#[derive(Deserialize)]
struct IpoptFile {
    records: Vec<IpoptRecord>,
    #[serde(default, rename = "loop")]
    periods: Vec<PeerPeriod>,
}

/// One closed-loop period as a peer writes it.
#[derive(Deserialize)]
struct PeerPeriod {
    name: String,
    stage: String,
    t: u32,
    status: String,
    success: bool,
    iterations: u32,
    solve_time_us: f64,
    /// `null` for a non-finite entry.
    #[serde(alias = "u")]
    u0: Vec<Option<f64>>,
}

impl PeerPeriod {
    fn into_step(self, solver: Solver) -> LoopStep {
        LoopStep {
            solver,
            name: self.name,
            stage: self.stage,
            t: self.t,
            status: self.status,
            success: self.success,
            iterations: self.iterations,
            solve_time_us: self.solve_time_us,
            u0: self.u0.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect(),
        }
    }
}

#[derive(Deserialize)]
struct IpoptRecord {
    name: String,
    stage: String,
    mode: Option<Mode>,
    status: String,
    success: bool,
    iterations: u32,
    /// `null` when IPOPT ended at a non-finite point, like the entries below.
    objective: Option<f64>,
    solve_time_us: f64,
    u: Vec<Vec<Option<f64>>>,
    slack: Vec<Option<f64>>,
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, CompareError> {
    let text = std::fs::read_to_string(path).map_err(|source| CompareError::Io {
        path: path.display().to_string(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| CompareError::Json {
        what: path.display().to_string(),
        source,
    })
}

/// Runs CasADi + IPOPT on the peer instance file `instances` (cold and warm step, and with
/// `periods > 0` the closed loop of that many periods); its raw output goes to `out_json`. The
/// records' objective and violation are left to the caller. Each cold and warm solve is timed
/// `repeat` times (median).
pub fn run_ipopt(
    python: &str,
    instances: &Path,
    out_json: &Path,
    repeat: usize,
    periods: usize,
) -> Result<(Vec<Record>, Vec<LoopStep>), CompareError> {
    check_module(python, "casadi", Solver::Ipopt)?;
    let script = python_dir().join("casadi_ipopt.py");
    run(
        Solver::Ipopt,
        Command::new(python)
            .arg(&script)
            .arg("--instances")
            .arg(instances)
            .arg("--json")
            .arg(out_json)
            .arg("--warm")
            .arg("--repeat")
            .arg(repeat.max(1).to_string())
            .arg("--closed-loop")
            .arg(periods.to_string()),
        "casadi_ipopt.py",
    )?;
    let file: IpoptFile = read_json(out_json)?;
    Ok(ipopt_results(file))
}

/// The records and closed-loop periods of IPOPT's output.
fn ipopt_results(file: IpoptFile) -> (Vec<Record>, Vec<LoopStep>) {
    let steps = file
        .periods
        .into_iter()
        .map(|p| p.into_step(Solver::Ipopt))
        .collect();
    let records = file
        .records
        .into_iter()
        .map(|r| {
            let u =
                r.u.iter()
                    .enumerate()
                    .map(|(k, u)| {
                        // A non-finite control replays as NaN, which the evaluation counts
                        // as an infinite violation.
                        let mut v: Vec<f64> = u.iter().map(|c| c.unwrap_or(f64::NAN)).collect();
                        if let Some(s) = r.slack.get(k) {
                            v.push(s.unwrap_or(f64::NAN));
                        }
                        v
                    })
                    .collect();
            Record {
                solver: Solver::Ipopt,
                name: r.name,
                stage: r.stage,
                mode: r.mode.unwrap_or(Mode::Cold),
                status: r.status,
                success: r.success,
                iterations: r.iterations,
                inner_iterations: None,
                solve_time_us: r.solve_time_us,
                reported_objective: r.objective,
                objective: f64::NAN,
                max_violation: f64::INFINITY,
                gap: None,
                u,
            }
        })
        .collect();
    (records, steps)
}

#[derive(Deserialize)]
struct OpenRecord {
    name: String,
    stage: String,
    mode: Mode,
    status: String,
    success: bool,
    iterations: u32,
    inner_iterations: u32,
    reported_objective: Option<f64>,
    solve_time_us: f64,
    /// `null` for a non-finite entry.
    u: Vec<Option<f64>>,
}

/// OpEn settings passed to the generator.
#[derive(Clone, Copy, Debug)]
pub struct OpenSettings {
    /// Horizon to generate for.
    pub horizon: usize,
    /// PANOC tolerance and ALM infeasibility (delta) tolerance.
    pub tol: f64,
    /// Times each cold and warm solve is repeated (the median is reported).
    pub repeat: usize,
    /// Periods of the closed loop per instance (0: none).
    pub periods: usize,
}

/// Generates the OpEn solvers and runner into `build_dir` (unless the stamp there shows the same
/// sources and settings), builds the runner with cargo, and runs it on the instances of `set`
/// with their warm-step states `warm_x0` (and the closed loop of `settings.periods`). The
/// records' objective and violation are left to the caller.
pub fn run_open(
    python: &str,
    set: &InstanceSet,
    warm_x0: &[[f64; 3]],
    build_dir: &Path,
    settings: OpenSettings,
) -> Result<(Vec<Record>, Vec<LoopStep>), CompareError> {
    check_module(python, "opengen", Solver::Open)?;
    check_module(python, "casadi", Solver::Open)?;
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |source| CompareError::Io { path, source }
    };
    let script = python_dir().join("open_problem.py");
    let runner_src = python_dir().join("open_runner.rs");
    let stamp_text = format!(
        "{}\n{}\nN={} tol={:e}\n",
        std::fs::read_to_string(&script).map_err(io(&script))?,
        std::fs::read_to_string(&runner_src).map_err(io(&runner_src))?,
        settings.horizon,
        settings.tol
    );
    std::fs::create_dir_all(build_dir).map_err(io(build_dir))?;
    let stamp = build_dir.join("stamp.txt");
    let manifest = build_dir.join("open_runner").join("Cargo.toml");
    let fresh = manifest.exists() && std::fs::read_to_string(&stamp).is_ok_and(|s| s == stamp_text);
    if !fresh {
        eprintln!(
            "OpEn: generating the solvers into {} (opengen)",
            build_dir.display()
        );
        run(
            Solver::Open,
            Command::new(python)
                .arg(&script)
                .arg("--build-dir")
                .arg(build_dir)
                .arg("--horizon")
                .arg(settings.horizon.to_string())
                .arg("--tol")
                .arg(format!("{:e}", settings.tol)),
            "open_problem.py",
        )?;
        std::fs::write(&stamp, &stamp_text).map_err(io(&stamp))?;
    }
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_owned());
    let target = build_dir.join("target");
    eprintln!("OpEn: building the runner (cargo build --release)");
    run(
        Solver::Open,
        Command::new(&cargo)
            .args(["build", "--release", "--quiet", "--manifest-path"])
            .arg(&manifest)
            .arg("--target-dir")
            .arg(&target),
        "cargo build of the OpEn runner",
    )?;
    let mut jobs = String::new();
    for (inst, w) in set.instances.iter().zip(warm_x0) {
        let p = crate::ours::parameters(inst);
        let mut line = format!(
            "{} {} 1 {} {:e} {:e} {:e} {}",
            inst.stage.name(),
            inst.name,
            settings.periods,
            w[0],
            w[1],
            w[2],
            p.len() + 3
        );
        for v in inst.x0.iter().chain(&p) {
            line.push_str(&format!(" {v:e}"));
        }
        jobs.push_str(&line);
        jobs.push('\n');
    }
    let jobs_path = build_dir.join("jobs.txt");
    std::fs::write(&jobs_path, jobs).map_err(io(&jobs_path))?;
    let mut text = String::new();
    for stage in ["approach", "dock"] {
        let exe = target.join("release").join(stage);
        let stdout = run(
            Solver::Open,
            Command::new(&exe)
                .arg(&jobs_path)
                .arg(settings.repeat.max(1).to_string()),
            "the OpEn runner",
        )?;
        text.push_str(&String::from_utf8_lossy(&stdout));
    }
    let mut records = Vec::new();
    let mut steps = Vec::new();
    let parse_error = |source| CompareError::Json {
        what: "OpEn runner output".to_owned(),
        source,
    };
    for line in text.lines().filter(|l| l.starts_with('{')) {
        if line.starts_with("{\"t\":") {
            let p: PeerPeriod = serde_json::from_str(line).map_err(parse_error)?;
            steps.push(p.into_step(Solver::Open));
            continue;
        }
        let r: OpenRecord = serde_json::from_str(line).map_err(parse_error)?;
        let u: Vec<f64> = r.u.iter().map(|v| v.unwrap_or(f64::NAN)).collect();
        let u = u.chunks(2).map(<[f64]>::to_vec).collect();
        records.push(Record {
            solver: Solver::Open,
            name: r.name,
            stage: r.stage,
            mode: r.mode,
            status: r.status,
            success: r.success,
            iterations: r.iterations,
            inner_iterations: Some(r.inner_iterations),
            solve_time_us: r.solve_time_us,
            reported_objective: r.reported_objective,
            objective: f64::NAN,
            max_violation: f64::INFINITY,
            gap: None,
            u,
        });
    }
    Ok((records, steps))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ipopt_output_with_non_finite_entries_as_null_is_read_as_a_failed_solve() {
        // What `casadi_ipopt.py` writes for a solve that ended at NaN (`finite_or_null`).
        let text = r#"{"solver": "CasADi + IPOPT", "N": 2, "records": [
            {"name": "dock-001", "stage": "dock", "mode": "cold", "status": "Invalid_Number_Detected",
             "success": false, "iterations": 3, "objective": null, "solve_time_us": 12.5,
             "u": [[0.1, null], [null, 0.2]], "slack": [null, 0.0]}],
            "loop": [{"name": "dock-001", "stage": "dock", "t": 0, "status": "x", "success": false,
                      "iterations": 1, "solve_time_us": 3.0, "u0": [null, 0.5]}]}"#;
        let file: IpoptFile = serde_json::from_str(text).unwrap();
        let (records, steps) = ipopt_results(file);
        assert_eq!(records.len(), 1);
        let r = &records[0];
        assert!(!r.success);
        assert_eq!(r.reported_objective, None);
        assert_eq!(r.u[0][0], 0.1);
        assert!(r.u[0][1].is_nan() && r.u[1][0].is_nan() && r.u[0][2].is_nan());
        assert_eq!(r.u[1][2], 0.0);
        assert_eq!(steps.len(), 1);
    }
}
