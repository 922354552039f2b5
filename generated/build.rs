//! Compiles the trolley problems of `defs/trolley.rs` into `$OUT_DIR/<problem>.rs`.

#[path = "defs/trolley.rs"]
#[allow(dead_code)]
mod trolley;

use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    println!("cargo::rerun-if-changed=defs/trolley.rs");
    println!("cargo::rerun-if-changed=build.rs");
    let Some(out_dir) = std::env::var_os("OUT_DIR").map(PathBuf::from) else {
        eprintln!("error: OUT_DIR environment variable is not set (run through cargo)");
        return ExitCode::FAILURE;
    };
    let problems = match trolley::all() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: trolley problem definition: {e}");
            return ExitCode::FAILURE;
        }
    };
    for ocp in &problems {
        let written = codegen::generate(ocp).and_then(|source| {
            codegen::write_if_changed(&out_dir.join(format!("{}.rs", ocp.name())), &source)
        });
        if let Err(e) = written {
            eprintln!("error: generating problem \"{}\": {e}", ocp.name());
            return ExitCode::FAILURE;
        }
    }
    ExitCode::SUCCESS
}
