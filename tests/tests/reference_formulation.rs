//! The problem definition is the reference formulation: along IPOPT's solutions of reference
//! instances (`tests/fixtures/ipopt_solutions.json`, from `benches/python/casadi_ipopt.py`),
//! the generated kernels give IPOPT's objective, no dynamics defect, and feasible constraints.

use generated::{Approach, Dock, OBSTACLES};
use runtime::OcpProblem;
use serde::Deserialize;

#[derive(Deserialize)]
struct Record {
    name: String,
    stage: String,
    objective: f64,
    goal: [f64; 3],
    obstacles: [[f64; 3]; OBSTACLES],
    target: [f64; 2],
    x: Vec<[f64; 3]>,
    u: Vec<[f64; 2]>,
    slack: Vec<f64>,
}

#[derive(Deserialize)]
struct Fixture {
    records: Vec<Record>,
}

/// Objective, worst dynamics defect and worst constraint violation of `r` under problem `P`.
fn evaluate<P: OcpProblem>(r: &Record, p: &[f64]) -> (f64, f64, f64) {
    let mut objective = 0.0;
    let mut defect = 0.0f64;
    let mut violation = 0.0f64;
    let mut g = vec![0.0; P::NG];
    let mut next = [0.0; 3];
    for k in 0..P::N {
        let mut u = r.u[k].to_vec();
        u.extend(r.slack.get(k));
        objective += P::stage_cost(&r.x[k], &u, p).unwrap();
        P::dynamics(&r.x[k], &u, p, &mut next).unwrap();
        for (n, x) in next.iter().zip(&r.x[k + 1]) {
            defect = defect.max((n - x).abs());
        }
        P::stage_constraints(&r.x[k], &u, p, &mut g).unwrap();
        for (i, gi) in g.iter().enumerate() {
            violation = violation.max(P::G_LB[i] - gi).max(gi - P::G_UB[i]);
        }
        for (i, ui) in u.iter().enumerate() {
            violation = violation.max(P::U_LB[i] - ui).max(ui - P::U_UB[i]);
        }
    }
    objective += P::terminal_cost(&r.x[P::N], p).unwrap();
    (objective, defect, violation)
}

#[test]
fn generated_problems_reproduce_ipopt_objectives() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/ipopt_solutions.json");
    let fixture: Fixture = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert_eq!(fixture.records.len(), 4);
    for r in &fixture.records {
        let (objective, defect, violation) = match r.stage.as_str() {
            "approach" => {
                evaluate::<Approach>(r, &generated::approach_parameters(r.goal, &r.obstacles))
            }
            "dock" => evaluate::<Dock>(
                r,
                &generated::dock_parameters(r.goal, &r.obstacles, r.target),
            ),
            other => panic!("unknown stage {other}"),
        };
        let rel = (objective - r.objective).abs() / r.objective.abs();
        assert!(
            rel <= 1e-9,
            "{}: objective {objective} vs IPOPT {}",
            r.name,
            r.objective
        );
        assert!(defect <= 1e-8, "{}: dynamics defect {defect:e}", r.name);
        assert!(
            violation <= 1e-8,
            "{}: constraint violation {violation:e}",
            r.name
        );
    }
}
