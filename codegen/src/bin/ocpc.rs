//! `ocpc`: the optimal-control compiler's command line. Compiles the trolley problems of
//! `generated/defs/trolley.rs`, prints what it made, and exports standalone crates.

#[path = "../../../generated/defs/trolley.rs"]
#[allow(dead_code)]
mod trolley;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use codegen::{Config, Stats};
use ocp_dsl::Ocp;

#[derive(Parser)]
#[command(
    name = "ocpc",
    version,
    about = "Compile optimal-control problems into no_std Rust"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the problems this build knows.
    List,
    /// Generate code for problems (all when none is named) and print what was made.
    Compile {
        /// Problems to compile, by name (`approach`, `dock`, `approach_n20`, `dock_n20`).
        problems: Vec<String>,
        /// Write `<problem>.rs` files into this directory.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also print the figures of every kernel.
        #[arg(long)]
        kernels: bool,
    },
    /// Write a standalone no_std crate for one problem.
    Export {
        /// The problem to export.
        problem: String,
        /// Directory of the crate (created if needed).
        #[arg(long)]
        out: PathBuf,
        /// Package name of the crate (default: `<problem>-ocp`).
        #[arg(long)]
        crate_name: Option<String>,
        /// Path to the `runtime` crate; the problem type then implements `runtime::OcpProblem`.
        #[arg(long)]
        runtime_path: Option<String>,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("error: {message}");
            ExitCode::FAILURE
        }
    }
}

/// The named problems (all when `names` is empty), each with the time its definition and
/// derivation (AD, sparsity) took in milliseconds.
fn select(names: &[String]) -> Result<Vec<(Ocp, f64)>, String> {
    let known: Vec<String> = trolley::VARIANTS
        .iter()
        .map(|&(stage, n, safety)| stage.variant_name(n, safety))
        .collect();
    if let Some(unknown) = names.iter().find(|n| !known.contains(n)) {
        return Err(format!(
            "unknown problem `{unknown}` (known: {})",
            known.join(", ")
        ));
    }
    let mut chosen = Vec::new();
    for (&(stage, n, safety), name) in trolley::VARIANTS.iter().zip(&known) {
        if !names.is_empty() && !names.contains(name) {
            continue;
        }
        let start = Instant::now();
        let ocp =
            trolley::variant(stage, n, safety).map_err(|e| format!("problem `{name}`: {e}"))?;
        chosen.push((ocp, start.elapsed().as_secs_f64() * 1e3));
    }
    Ok(chosen)
}

fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::List => {
            for (p, _) in select(&[])? {
                println!(
                    "{:<14} N = {:<3} NX = {} NU = {} NP = {:<3} NG = {}",
                    p.name(),
                    p.horizon(),
                    p.states().len(),
                    p.inputs().len(),
                    p.parameters().len(),
                    p.constraints().len()
                );
            }
            Ok(())
        }
        Command::Compile {
            problems,
            out,
            kernels,
        } => {
            if let Some(dir) = &out {
                std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            }
            let selected = select(&problems)?;
            println!(
                "{:<14} {:>12} {:>10} {:>7} {:>12} {:>12}",
                "problem", "nodes(tree)", "nodes(CSE)", "lines", "derive ms", "codegen ms"
            );
            for (ocp, derive_ms) in selected {
                let (source, stats) = Config::default()
                    .generate_with_stats(&ocp)
                    .map_err(|e| e.to_string())?;
                print_summary(&stats, derive_ms);
                if kernels {
                    print_kernels(&stats);
                }
                if let Some(dir) = &out {
                    let path = dir.join(format!("{}.rs", ocp.name()));
                    codegen::write_if_changed(&path, &source).map_err(|e| e.to_string())?;
                    println!("  wrote {}", path.display());
                }
            }
            Ok(())
        }
        Command::Export {
            problem,
            out,
            crate_name,
            runtime_path,
        } => {
            let (ocp, _) = select(std::slice::from_ref(&problem))?
                .pop()
                .ok_or_else(|| format!("unknown problem `{problem}`"))?;
            let crate_name =
                crate_name.unwrap_or_else(|| format!("{}-ocp", problem.replace('_', "-")));
            codegen::export::export(&ocp, &out, &crate_name, runtime_path.as_deref())
                .map_err(|e| e.to_string())?;
            println!(
                "exported \"{problem}\" as crate `{crate_name}` in {}",
                out.display()
            );
            Ok(())
        }
    }
}

fn print_summary(stats: &Stats, derive_ms: f64) {
    println!(
        "{:<14} {:>12} {:>10} {:>7} {:>12.1} {:>12.1}",
        stats.problem,
        stats.tree_nodes(),
        stats.dag_nodes(),
        stats.lines,
        derive_ms,
        stats.codegen_time.as_secs_f64() * 1e3
    );
}

fn print_kernels(stats: &Stats) {
    println!(
        "  {:<30} {:>9} {:>8} {:>12} {:>10}",
        "kernel", "shape", "written", "nodes(tree)", "nodes(CSE)"
    );
    for k in &stats.kernels {
        let shape = k
            .shape
            .map_or_else(|| "-".to_owned(), |(r, c)| format!("{r}x{c}"));
        println!(
            "  {:<30} {:>9} {:>8} {:>12} {:>10}",
            k.name, shape, k.written, k.tree_nodes, k.dag_nodes
        );
    }
}
