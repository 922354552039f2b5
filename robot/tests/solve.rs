//! `trolley solve` solves instance files with the generated solvers and writes one record per
//! instance; a malformed file is an error naming the problem.

use std::process::Command;

use robot::instances::{InstanceSet, load, reference_path};
use robot::solve::{Horizon, median, quantile, solve_instances};
use runtime::sqp::SqpSettings;

fn first_two() -> InstanceSet {
    let mut set = load(&reference_path()).unwrap();
    set.instances.truncate(2);
    set
}

/// `trolley solve --trace`: each record logs every SQP iteration of its solve, and the log adds
/// up to the record's counts; without it the records carry no log.
#[test]
fn traced_records_log_every_sqp_iteration() {
    let set = first_two();
    let plain = solve_instances(&set, Horizon::N40, SqpSettings::default(), 1, false).unwrap();
    let traced = solve_instances(&set, Horizon::N40, SqpSettings::default(), 1, true).unwrap();
    for (a, b) in plain.iter().zip(&traced) {
        assert!(a.iteration_log.is_empty());
        assert_eq!(
            (a.iterations, a.qp_iterations),
            (b.iterations, b.qp_iterations)
        );
        assert_eq!(a.u, b.u, "{}", a.name);
        assert_eq!(b.iteration_log.len(), b.iterations as usize, "{}", b.name);
        let qp: u32 = b.iteration_log.iter().map(|r| r.qp_iterations).sum();
        assert_eq!(qp, b.qp_iterations, "{}", b.name);
        assert!(
            b.iteration_log
                .iter()
                .all(|r| r.kkt > 1e-6 && r.step > 0.0 && r.qp_status == "Solved")
        );
    }
}

#[test]
fn first_approach_and_dock_instances_converge() {
    let set = first_two();
    for horizon in [Horizon::N40, Horizon::N20] {
        let records = solve_instances(&set, horizon, SqpSettings::default(), 1, false).unwrap();
        assert_eq!(records.len(), 2);
        for r in &records {
            assert_eq!(r.status, "Converged", "{}", r.name);
            assert!(
                r.max_violation <= 1e-6 && r.kkt_residual <= 1e-6,
                "{}",
                r.name
            );
            assert_eq!(r.u.len(), if horizon == Horizon::N40 { 40 } else { 20 });
        }
        let dock = &records[1];
        let best = dock.best_known_objective.unwrap();
        assert!(
            (dock.objective - best).abs() <= 1e-4 * best.abs(),
            "{} vs {best}",
            dock.objective
        );
    }
}

#[test]
fn command_writes_records_and_rejects_bad_files() {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let text = std::fs::read_to_string(reference_path()).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["instances"].as_array_mut().unwrap().truncate(2);
    let input = dir.join("two_instances.json");
    std::fs::write(&input, json.to_string()).unwrap();
    let output = dir.join("two_records.json");
    let run = Command::new(env!("CARGO_BIN_EXE_trolley"))
        .args(["solve", "--instances"])
        .arg(&input)
        .arg("--json")
        .arg(&output)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("dock: converged 1/1"), "{stdout}");
    let records: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&output).unwrap()).unwrap();
    for field in [
        "name",
        "status",
        "iterations",
        "objective",
        "max_violation",
        "solve_time_us",
        "u",
    ] {
        assert!(records[0].get(field).is_some(), "record lacks `{field}`");
    }

    let bad = dir.join("bad_instances.json");
    std::fs::write(
        &bad,
        text.replacen("\"stage\": \"dock\"", "\"stage\": \"hover\"", 1),
    )
    .unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_trolley"))
        .args(["solve", "--instances"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("hover"));
}

#[test]
fn median_and_quantiles() {
    assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
    assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
    assert!(median(&mut []).is_nan());
    let mut v: Vec<f64> = (1..=10).map(f64::from).collect();
    assert_eq!(quantile(&mut v, 0.9), 9.0);
    assert_eq!(quantile(&mut v, 1.0), 10.0);
}

#[test]
fn every_globalization_and_convexification_converges_and_unknown_names_are_rejected() {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let text = std::fs::read_to_string(reference_path()).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["instances"].as_array_mut().unwrap().truncate(2);
    let input = dir.join("two_instances_globalization.json");
    std::fs::write(&input, json.to_string()).unwrap();
    let solve = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_trolley"))
            .args(["solve", "--instances"])
            .arg(&input)
            .args(extra)
            .output()
            .unwrap()
    };
    for g in [
        &["--globalization", "filter"][..],
        &["--globalization", "merit"],
        &["--globalization", "full-step"],
        &["--convexify", "always"],
    ] {
        let run = solve(g);
        let stdout = String::from_utf8_lossy(&run.stdout);
        assert!(
            run.status.success(),
            "{g:?}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        assert!(
            stdout.contains("approach: converged 1/1") && stdout.contains("dock: converged 1/1"),
            "{g:?}: {stdout}"
        );
    }
    for (flag, value) in [
        ("--globalization", "trust-region"),
        ("--hessian", "bfgs"),
        ("--convexify", "sometimes"),
    ] {
        let run = solve(&[flag, value]);
        assert!(!run.status.success());
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(
            stderr.contains(value) && !stderr.contains("panicked"),
            "{stderr}"
        );
    }
}

#[test]
fn a_closed_output_pipe_ends_the_command_quietly() {
    // The reader goes away before the command writes (as `trolley solve ... | head -0`
    // would): the command stops without a panic.
    let mut child = Command::new(env!("CARGO_BIN_EXE_trolley"))
        .args(["solve", "--instances"])
        .arg(reference_path())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{:?}: {stderr}", out.status);
    assert!(!stderr.contains("panicked"), "{stderr}");
}
