//! `bench-summary`: median and p90 over the instances of every group of the `solver` criterion
//! bench, with the ratio of each group to the Riccati cold solve of its stage.
//!
//! ```text
//! cargo bench -p benches --bench solver
//! cargo run --release -p benches --bin bench-summary [-- --criterion DIR]
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Parser;
use robot::solve::{median, quantile};

/// Summarises the criterion results of the `solver` bench.
#[derive(Parser, Debug)]
#[command(name = "bench-summary")]
struct Args {
    /// Criterion's output directory (`target/criterion` of the workspace by default).
    #[arg(long)]
    criterion: Option<PathBuf>,
}

const GROUPS: [&str; 8] = [
    "cold-riccati-approach",
    "cold-riccati-dock",
    "rti-approach",
    "rti-dock",
    "rti-loose-approach",
    "rti-loose-dock",
    "cold-clarabel-approach",
    "cold-clarabel-dock",
];

/// The median estimate (ns) of one benchmark.
fn point_estimate(dir: &Path) -> Result<f64, String> {
    let path = dir.join("new").join("estimates.json");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    doc["median"]["point_estimate"]
        .as_f64()
        .ok_or_else(|| format!("{}: no median.point_estimate", path.display()))
}

fn group_times(root: &Path, group: &str) -> Result<Vec<f64>, String> {
    let dir = root.join(group);
    let entries = std::fs::read_dir(&dir).map_err(|e| {
        format!(
            "{}: {e} (run `cargo bench -p benches --bench solver` first)",
            dir.display()
        )
    })?;
    let mut out = Vec::new();
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() && path.file_name().is_some_and(|n| n != "report") {
            out.push(point_estimate(&path)? / 1e3);
        }
    }
    if out.is_empty() {
        return Err(format!("{}: no benchmarks", dir.display()));
    }
    Ok(out)
}

fn default_root() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR").map_or_else(
        || {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("..")
                .join("target")
        },
        PathBuf::from,
    );
    target.join("criterion")
}

fn run(args: &Args) -> Result<(), String> {
    let root = args.criterion.clone().unwrap_or_else(default_root);
    let mut medians: BTreeMap<&str, f64> = BTreeMap::new();
    println!("| group | instances | median us | p90 us | ratio to cold-riccati |");
    println!("|---|---|---|---|---|");
    for group in GROUPS {
        let mut times = match group_times(&root, group) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("bench-summary: {e}");
                continue;
            }
        };
        let m = median(&mut times);
        medians.insert(group, m);
        let stage = if group.ends_with("approach") {
            "approach"
        } else {
            "dock"
        };
        let base = medians
            .get(format!("cold-riccati-{stage}").as_str())
            .copied();
        let ratio = base.map_or_else(|| "-".to_owned(), |b| format!("{:.2}x", m / b));
        println!(
            "| {group} | {} | {m:.1} | {:.1} | {ratio} |",
            times.len(),
            quantile(&mut times, 0.9)
        );
    }
    if medians.is_empty() {
        return Err(format!("no results under {}", root.display()));
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(&Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("bench-summary: {e}");
            ExitCode::FAILURE
        }
    }
}
