//! Golden files: the exact code emitted for three tiny problems. A change to the emitted code
//! shows up here as a readable diff. Bless intended changes with `UPDATE_GOLDEN=1 cargo test -p
//! codegen --test golden`; CI never blesses.

use std::path::PathBuf;

use ocp_dsl::{Integrator, Ocp, Softness, cbf};

fn scalar_quadratic() -> Ocp {
    let mut b = Ocp::builder("scalar_quadratic");
    let [x] = b.states(["x"]).unwrap();
    let [u] = b.controls(["u"]).unwrap();
    b.horizon(2).unwrap().dt(0.5).unwrap();
    b.discrete_dynamics(&[&x + &u]).unwrap();
    b.stage_cost(&(0.5 * (x.powi(2) + u.powi(2)))).unwrap();
    b.terminal_cost(&(2.0 * x.powi(2))).unwrap();
    b.bounds("u", -1.0, 1.0).unwrap();
    b.build().unwrap()
}

fn unicycle_n2() -> Ocp {
    let mut b = Ocp::builder("unicycle_n2");
    let [px, py, th] = b.states(["px", "py", "th"]).unwrap();
    let [v, w] = b.controls(["v", "w"]).unwrap();
    let [xg, yg] = b.parameters(["xg", "yg"]).unwrap();
    b.horizon(2).unwrap().dt(0.1).unwrap();
    b.continuous_dynamics(
        &[&v * th.cos(), &v * th.sin(), w.clone()],
        Integrator::Rk4 { substeps: 1 },
    )
    .unwrap();
    b.stage_cost(&(0.5 * (v.powi(2) + w.powi(2)))).unwrap();
    b.terminal_cost(&(50.0 * ((&px - &xg).powi(2) + (&py - &yg).powi(2))))
        .unwrap();
    b.bounds("v", -0.2, 0.4)
        .unwrap()
        .bounds("w", -1.0, 1.0)
        .unwrap();
    b.build().unwrap()
}

fn disc_cbf_n2() -> Ocp {
    let mut b = Ocp::builder("disc_cbf_n2");
    let [px, py, th] = b.states(["px", "py", "th"]).unwrap();
    let [v, w] = b.controls(["v", "w"]).unwrap();
    let [xo, yo, r] = b.parameters(["xo", "yo", "r"]).unwrap();
    b.horizon(2).unwrap().dt(0.1).unwrap();
    b.continuous_dynamics(
        &[&v * th.cos(), &v * th.sin(), w.clone()],
        Integrator::Euler { substeps: 1 },
    )
    .unwrap();
    b.stage_cost(&(v.powi(2) + w.powi(2))).unwrap();
    b.terminal_cost(&(px.powi(2) + py.powi(2))).unwrap();
    b.cbf(
        "obstacle",
        &cbf::obstacle_disc(&px, &py, &xo, &yo, &r),
        0.3,
        Softness::Hard,
    )
    .unwrap();
    b.cbf("heading", &th.cos(), 0.5, Softness::Soft { weight: 10.0 })
        .unwrap();
    b.terminal_constraint("stop_left", &px, f64::NEG_INFINITY, 0.0)
        .unwrap();
    b.build().unwrap()
}

#[track_caller]
fn check(case: &str, ocp: &Ocp) {
    let actual = codegen::generate(ocp).unwrap();
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("tests/fixtures/{case}/expected.rs"));
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &actual).unwrap();
        return;
    }
    let expected = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; run `UPDATE_GOLDEN=1 cargo test -p codegen --test golden`",
            path.display()
        )
    });
    if expected != actual {
        let line = expected
            .lines()
            .zip(actual.lines())
            .position(|(a, b)| a != b)
            .unwrap_or_else(|| expected.lines().count().min(actual.lines().count()));
        panic!(
            "generated code for `{case}` differs from {} at line {}:\n  expected: {:?}\n  actual:   {:?}\n\
             if the change is intended, run `UPDATE_GOLDEN=1 cargo test -p codegen --test golden` and commit",
            path.display(),
            line + 1,
            expected.lines().nth(line).unwrap_or(""),
            actual.lines().nth(line).unwrap_or(""),
        );
    }
}

#[test]
fn scalar_quadratic_matches_golden() {
    check("scalar_quadratic", &scalar_quadratic());
}

#[test]
fn unicycle_n2_matches_golden() {
    check("unicycle_n2", &unicycle_n2());
}

#[test]
fn disc_cbf_n2_matches_golden() {
    check("disc_cbf_n2", &disc_cbf_n2());
}

#[test]
fn output_is_byte_identical_across_builds() {
    for build in [scalar_quadratic, unicycle_n2, disc_cbf_n2] {
        let first = codegen::generate(&build()).unwrap();
        let second = codegen::generate(&build()).unwrap();
        assert_eq!(first, second);
    }
}
