//! `ocpc export` writes a standalone crate that builds with no dependency on `ocp-dsl` or
//! `codegen`: once on `libm` alone and once implementing the runtime's `OcpProblem`.

#[path = "../../generated/defs/trolley.rs"]
#[allow(dead_code)]
mod trolley;

use std::path::{Path, PathBuf};
use std::process::Command;

fn build(dir: &Path) {
    let target = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("export-target");
    let output = Command::new(env!("CARGO"))
        .args(["build", "--offline", "--quiet"])
        .arg("--manifest-path")
        .arg(dir.join("Cargo.toml"))
        .env("CARGO_TARGET_DIR", &target)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "building the exported crate in {} failed:\n{}",
        dir.display(),
        String::from_utf8_lossy(&output.stderr)
    );
}

fn dock() -> ocp_dsl::Ocp {
    trolley::problem(trolley::Stage::Dock, 20).unwrap()
}

#[test]
fn exported_crate_builds_on_libm_alone() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("export-libm");
    codegen::export::export(&dock(), &dir, "dock-ocp", None).unwrap();
    let manifest = std::fs::read_to_string(dir.join("Cargo.toml")).unwrap();
    assert!(
        manifest.contains("libm") && !manifest.contains("ocp-dsl") && !manifest.contains("codegen")
    );
    assert!(!manifest.contains("runtime"));
    // The kernels call the runtime's elementary functions, copied.
    let runtime_math = Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime/src/math.rs");
    assert_eq!(
        std::fs::read_to_string(dir.join("src/math.rs")).unwrap(),
        std::fs::read_to_string(runtime_math).unwrap()
    );
    assert!(
        std::fs::read_to_string(dir.join("README.md"))
            .unwrap()
            .contains("dock_n20")
    );
    build(&dir);
}

#[test]
fn exported_crate_with_runtime_implements_the_solver_boundary() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("export-runtime");
    let runtime = Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime");
    let runtime = runtime.to_str().unwrap();
    // A copy of the math left by an export without the runtime goes.
    std::fs::create_dir_all(dir.join("src")).unwrap();
    std::fs::write(
        dir.join("src/math.rs"),
        "// left by an export without the runtime\n",
    )
    .unwrap();
    codegen::export::export(&dock(), &dir, "dock-ocp-rt", Some(runtime)).unwrap();
    let lib = std::fs::read_to_string(dir.join("src/dock_n20.rs")).unwrap();
    assert!(lib.contains("impl runtime::OcpProblem for DockN20"));
    // With the runtime, its math is used and the crate itself has no `unsafe` at all.
    assert!(!dir.join("src/math.rs").exists());
    let root = std::fs::read_to_string(dir.join("src/lib.rs")).unwrap();
    assert!(root.contains("#![forbid(unsafe_code)]") && !root.contains("mod math"));
    build(&dir);
}
