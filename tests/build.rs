//! Compiles the random test problems of `src/random_problem.rs` into `$OUT_DIR/random_<i>.rs`.

#[path = "src/random_problem.rs"]
#[allow(dead_code)]
mod random_problem;

use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    println!("cargo::rerun-if-changed=src/random_problem.rs");
    let Some(out_dir) = std::env::var_os("OUT_DIR").map(PathBuf::from) else {
        eprintln!("error: OUT_DIR environment variable is not set (run through cargo)");
        return ExitCode::FAILURE;
    };
    for seed in 0..random_problem::RANDOM_PROBLEMS {
        let written = random_problem::random_problem(seed)
            .map_err(codegen::CodegenError::from)
            .and_then(|ocp| codegen::generate(&ocp))
            .and_then(|source| {
                codegen::write_if_changed(&out_dir.join(format!("random_{seed}.rs")), &source)
            });
        if let Err(e) = written {
            eprintln!("error: random problem {seed}: {e}");
            return ExitCode::FAILURE;
        }
    }
    ExitCode::SUCCESS
}
