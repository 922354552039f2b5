//! Bad input is rejected with a specific error that names the offending symbol or constraint.

use ocp_dsl::{Expr, Integrator, Ocp, OcpBuilder, OcpError, Softness};

/// A valid unicycle problem, with hooks to break it.
fn unicycle() -> (OcpBuilder, [Expr; 3], [Expr; 2]) {
    let mut b = Ocp::builder("unicycle");
    let x = b.states(["px", "py", "th"]).unwrap();
    let u = b.controls(["v", "w"]).unwrap();
    b.horizon(4).unwrap().dt(0.1).unwrap();
    (b, x, u)
}

fn with_dynamics() -> (OcpBuilder, [Expr; 3], [Expr; 2]) {
    let (mut b, x, u) = unicycle();
    let [_, _, th] = &x;
    let [v, w] = &u;
    b.continuous_dynamics(
        &[v * th.cos(), v * th.sin(), w.clone()],
        Integrator::Rk4 { substeps: 1 },
    )
    .unwrap();
    (b, x, u)
}

#[track_caller]
fn assert_message(err: &OcpError, fragments: &[&str]) {
    let message = err.to_string();
    for f in fragments {
        assert!(
            message.contains(f),
            "message `{message}` should mention `{f}`"
        );
    }
}

#[test]
fn valid_problem_builds() {
    let (mut b, [px, ..], [v, _]) = with_dynamics();
    b.stage_cost(&v.powi(2)).unwrap();
    b.terminal_cost(&px.powi(2)).unwrap();
    let ocp = b.build().unwrap();
    assert_eq!(ocp.states().len(), 3);
    assert_eq!(ocp.inputs().len(), 2);
}

#[test]
fn dynamics_of_wrong_length_is_a_dimension_mismatch() {
    let (mut b, _, [v, w]) = unicycle();
    let err = b
        .continuous_dynamics(&[v, w], Integrator::Euler { substeps: 1 })
        .unwrap_err();
    assert!(
        matches!(
            err,
            OcpError::DimensionMismatch {
                expected: 3,
                got: 2,
                ..
            }
        ),
        "{err}"
    );
    assert_message(&err, &["dynamics", "unicycle"]);
}

#[test]
fn bounds_on_an_unknown_name_are_rejected() {
    let (mut b, _, _) = unicycle();
    let err = b.bounds("speed", 0.0, 1.0).unwrap_err();
    assert!(matches!(err, OcpError::UnknownSymbol { .. }), "{err}");
    assert_message(&err, &["speed", "unicycle"]);
    let err = b.symbol("omega").unwrap_err();
    assert_message(&err, &["omega"]);
}

#[test]
fn duplicate_state_name_is_rejected() {
    let (mut b, _, _) = unicycle();
    let err = b.state("px").unwrap_err();
    assert!(matches!(err, OcpError::DuplicateName { .. }), "{err}");
    assert_message(&err, &["px", "state"]);
}

#[test]
fn constraint_named_like_a_symbol_or_another_constraint_is_rejected() {
    let (mut b, [px, ..], _) = with_dynamics();
    let err = b.constraint("v", &px, 0.0, 1.0).unwrap_err();
    assert_message(&err, &["`v`", "control"]);
    b.constraint("corridor", &px, -1.0, 1.0).unwrap();
    let err = b.cbf("corridor", &px, 0.5, Softness::Hard).unwrap_err();
    assert!(matches!(err, OcpError::DuplicateName { .. }), "{err}");
    assert_message(&err, &["corridor", "constraint"]);
}

#[test]
fn names_must_be_identifiers() {
    let (mut b, _, _) = unicycle();
    let err = b.parameter("x goal").unwrap_err();
    assert!(matches!(err, OcpError::InvalidName { .. }), "{err}");
    assert!(b.parameter("").is_err());
    assert!(b.parameter("1st").is_err());
}

#[test]
fn expression_of_another_problem_is_rejected() {
    let (mut b, _, _) = with_dynamics();
    let mut other = Ocp::builder("other");
    let foreign = other.state("z").unwrap();
    let err = b.stage_cost(&foreign.powi(2)).unwrap_err();
    assert!(matches!(err, OcpError::ForeignExpression { .. }), "{err}");
    assert_message(&err, &["`z`", "\"other\"", "\"unicycle\""]);
}

#[test]
fn mixing_problems_inside_an_expression_is_reported_when_used() {
    let (mut b, [px, ..], _) = with_dynamics();
    let mut other = Ocp::builder("other");
    let foreign = other.state("z").unwrap();
    let mixed = &px + &foreign;
    assert!(mixed.error().is_some());
    let err = b.terminal_cost(&mixed).unwrap_err();
    assert!(matches!(err, OcpError::ForeignExpression { .. }), "{err}");
    assert_message(&err, &["`z`", "\"other\""]);
}

#[test]
fn non_finite_constants_are_rejected() {
    let (mut b, [px, ..], _) = with_dynamics();
    let err = b.terminal_cost(&(&px * f64::NAN)).unwrap_err();
    assert!(matches!(err, OcpError::NonFiniteConstant { .. }), "{err}");
    assert_message(&err, &["NaN"]);
    let folded = b.constant(0.0).ln();
    let err = b.stage_cost(&(&px + folded)).unwrap_err();
    assert_message(&err, &["log(0)"]);
    let err = b.constraint("wall", &px, f64::NAN, 1.0).unwrap_err();
    assert!(matches!(err, OcpError::NanBound { .. }), "{err}");
}

#[test]
fn zero_horizon_is_rejected() {
    let mut b = Ocp::builder("h0");
    let err = b.horizon(0).err().unwrap();
    assert!(matches!(err, OcpError::ZeroHorizon { .. }), "{err}");
    assert_message(&err, &["h0"]);
}

#[test]
fn non_positive_or_non_finite_dt_is_rejected() {
    let mut b = Ocp::builder("dt");
    assert!(matches!(
        b.dt(0.0).err().unwrap(),
        OcpError::NonPositiveDt { .. }
    ));
    assert!(matches!(
        b.dt(-0.1).err().unwrap(),
        OcpError::NonPositiveDt { .. }
    ));
    assert!(matches!(
        b.dt(f64::INFINITY).err().unwrap(),
        OcpError::NonFiniteValue { .. }
    ));
}

#[test]
fn cbf_rate_outside_unit_interval_is_rejected() {
    let (mut b, [px, ..], _) = with_dynamics();
    for rate in [0.0, -0.3, 1.5, f64::NAN] {
        let err = b.cbf("wall", &px, rate, Softness::Hard).unwrap_err();
        assert!(matches!(err, OcpError::CbfRateOutOfRange { .. }), "{err}");
        assert_message(&err, &["wall"]);
    }
    b.cbf("wall", &px, 1.0, Softness::Hard).unwrap();
}

#[test]
fn soft_cbf_needs_a_positive_weight() {
    let (mut b, [px, ..], _) = with_dynamics();
    let err = b
        .cbf("view", &px, 0.3, Softness::Soft { weight: 0.0 })
        .unwrap_err();
    assert!(
        matches!(err, OcpError::NonPositiveSlackWeight { .. }),
        "{err}"
    );
    assert_message(&err, &["view"]);
}

#[test]
fn cbf_barrier_may_not_depend_on_controls() {
    let (mut b, _, [v, _]) = with_dynamics();
    let err = b.cbf("bad", &v, 0.3, Softness::Hard).unwrap_err();
    assert!(matches!(err, OcpError::SymbolNotAllowed { .. }), "{err}");
    assert_message(&err, &["bad", "control", "`v`"]);
}

#[test]
fn lower_bound_above_upper_bound_is_rejected() {
    let (mut b, _, _) = unicycle();
    let err = b.bounds("v", 1.0, -1.0).unwrap_err();
    assert!(matches!(err, OcpError::InvertedBounds { .. }), "{err}");
    assert_message(&err, &["`v`", "1", "-1"]);
}

#[test]
fn parameter_used_but_never_declared_is_rejected() {
    let (mut b, [px, ..], _) = with_dynamics();
    let xo = b.parameter_ref("xo").unwrap();
    b.cbf("pole", &(&px - &xo).powi(2), 0.3, Softness::Hard)
        .unwrap();
    let err = b.build().err().unwrap();
    assert!(matches!(err, OcpError::UndeclaredParameter { .. }), "{err}");
    assert_message(&err, &["`xo`", "pole"]);
}

#[test]
fn parameter_referenced_then_declared_is_accepted() {
    let (mut b, [px, ..], _) = with_dynamics();
    let xo = b.parameter_ref("xo").unwrap();
    b.terminal_cost(&(&px - &xo).powi(2)).unwrap();
    b.parameter("xo").unwrap();
    let ocp = b.build().unwrap();
    assert_eq!(ocp.parameters().len(), 1);
}

#[test]
fn control_in_terminal_cost_is_rejected() {
    let (mut b, _, [v, _]) = with_dynamics();
    let err = b.terminal_cost(&v).unwrap_err();
    assert!(matches!(err, OcpError::SymbolNotAllowed { .. }), "{err}");
    assert_message(&err, &["terminal cost", "control", "`v`"]);
}

#[test]
fn missing_dynamics_horizon_or_dt_is_reported() {
    let (b, _, _) = unicycle();
    assert_message(&b.build().err().unwrap(), &["dynamics"]);
    let mut b = Ocp::builder("nohorizon");
    b.state("x").unwrap();
    assert_message(&b.build().err().unwrap(), &["horizon"]);
}

#[test]
fn dynamics_given_twice_is_rejected() {
    let (mut b, [px, py, th], _) = with_dynamics();
    let err = b.discrete_dynamics(&[px, py, th]).unwrap_err();
    assert!(matches!(err, OcpError::GivenTwice { .. }), "{err}");
}

#[test]
fn integrator_needs_a_substep() {
    let (mut b, [_, _, th], [v, w]) = unicycle();
    let err = b
        .continuous_dynamics(
            &[&v * th.cos(), &v * th.sin(), w],
            Integrator::Rk4 { substeps: 0 },
        )
        .unwrap_err();
    assert!(matches!(err, OcpError::ZeroSubsteps { .. }), "{err}");
}

#[test]
fn soft_cbf_adds_a_free_slack_with_its_penalty() {
    let (mut b, [px, ..], _) = with_dynamics();
    b.cbf("view", &px, 0.3, Softness::Soft { weight: 10.0 })
        .unwrap();
    let ocp = b.build().unwrap();
    assert_eq!(ocp.n_slacks(), 1);
    let g = ocp.graph();
    let slack = ocp.inputs()[2];
    assert_eq!(g.symbol(slack).name, "view_slack");
    assert!(ocp.input_bounds()[2].lb.is_infinite() && ocp.input_bounds()[2].ub.is_infinite());
    drop(g);
    // stage cost 10 delta^2 at delta = 0.5 is 2.5; the constraint is lowered by delta.
    let x = [1.0, 0.0, 0.0];
    let u = [0.0, 0.0, 0.5];
    let cost = ocp
        .kernel("stage_cost")
        .unwrap()
        .evaluate(&ocp, &[&x, &u, &[]], &[])
        .unwrap();
    assert!((cost[0] - 2.5).abs() < 1e-15);
    let g = ocp
        .kernel("stage_constraints")
        .unwrap()
        .evaluate(&ocp, &[&x, &u, &[]], &[])
        .unwrap();
    // h = px = 1 is unchanged by v = 0: h+ - h + 0.3 h - delta = 0.3 - 0.5.
    assert!((g[0] - (0.3 - 0.5)).abs() < 1e-15);
}
