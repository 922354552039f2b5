//! The comparison harness on two reference instances, so that it cannot rot: this project's
//! solver always, CasADi + IPOPT when `casadi` is importable and OpEn when `opengen` is too
//! (skipped with a message otherwise; on CI both are required). OpEn generates its solvers and
//! builds them with cargo into the test's work directory: about 40 s the first time, which
//! needs crates.io, and seconds once built.

use std::path::PathBuf;
use std::process::Command;

fn importable(module: &str) -> bool {
    Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

#[test]
fn compare_runs_on_two_instances() {
    let work = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("compare-test");
    std::fs::create_dir_all(&work).expect("work dir");
    let json = work.join("compare.json");
    let svg = work.join("compare.svg");
    let with_ipopt = importable("casadi");
    // OpEn's problem definition is built with CasADi too.
    let with_open = with_ipopt && importable("opengen");
    // CI installs the Python peers (.ci/run), so there a missing peer is a failure, not a skip.
    assert!(
        with_open || std::env::var_os("CI").is_none(),
        "CI=true but python3 cannot import casadi and opengen: run benches/python/install.sh"
    );
    let mut skip = Vec::new();
    if !with_ipopt {
        eprintln!(
            "SKIPPED: CasADi + IPOPT (python3 cannot import casadi; run benches/python/install.sh)"
        );
        skip.push("ipopt");
    }
    if !with_open {
        eprintln!(
            "SKIPPED: OpEn (python3 cannot import casadi and opengen; run benches/python/install.sh)"
        );
        skip.push("open");
    }
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_compare"));
    cmd.arg("--instances")
        .arg(robot::instances::reference_path())
        .args(["--limit", "2", "--rounds", "2", "--closed-loop", "3"])
        .arg("--json")
        .arg(&json)
        .arg("--plot")
        .arg(&svg)
        .arg("--work-dir")
        .arg(&work);
    if !skip.is_empty() {
        cmd.arg("--skip").arg(skip.join(","));
    }
    let out = cmd.output().expect("run compare");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{}\n{stdout}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "compare failed");
    assert!(stdout.contains("| ours (SQP + Riccati IPM) | cold |"));

    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parse");
    let records = doc["records"].as_array().expect("records");
    let count = |solver: &str| records.iter().filter(|r| r["solver"] == solver).count();
    // 2 instances x (cold + warm step), the two rounds merged into one record each.
    assert_eq!(doc["rounds"], 2);
    assert_eq!(count("ours"), 4);
    assert_eq!(count("ipopt"), if with_ipopt { 4 } else { 0 });
    assert_eq!(count("open"), if with_open { 4 } else { 0 });
    for r in records {
        assert!(r["solve_time_us"].as_f64().is_some_and(|t| t > 0.0), "{r}");
        assert!(r["objective"].as_f64().is_some_and(f64::is_finite), "{r}");
        if r["solver"] == "ours" {
            assert_eq!(r["success"], true, "{r}");
        }
    }
    // The closed loop: the cold solve and 3 warm periods on each of the 2 instances per solver.
    let periods = doc["closed_loop"].as_array().expect("closed loop");
    let loop_count = |solver: &str| periods.iter().filter(|p| p["solver"] == solver).count();
    assert_eq!(loop_count("ours"), 8);
    assert_eq!(loop_count("ours-rti"), 8);
    assert_eq!(loop_count("ipopt"), if with_ipopt { 8 } else { 0 });
    assert_eq!(loop_count("open"), if with_open { 8 } else { 0 });
    for s in doc["closed_loop_summaries"]
        .as_array()
        .expect("loop summaries")
    {
        assert_eq!(s["periods"], 3, "{s}");
        assert_eq!(s["states_in_obstacle"], 0, "{s}");
        assert!(
            s["min_clearance_m"].as_f64().is_some_and(|c| c > 0.0),
            "{s}"
        );
    }
    assert!(stdout.contains("### closed loop (3 periods per instance"));
    assert!(stdout.contains("| ours (real-time iteration) | "));
    let svg = std::fs::read_to_string(&svg).expect("svg");
    assert!(svg.starts_with("<svg"));
}
