//! Closed loop: 80 MPC steps on the exact model (one RK4 step of the unicycle per period, as in
//! the reference problem) for 8 reference instances, warm-started by shifting the previous
//! solution. Every step reports a status, and the robot never enters an obstacle
//! (`h_ob >= 0` at every simulated state). Run with full SQP solves and with real-time
//! iterations.

use generated::{Approach, Dock, approach_parameters, dock_parameters};
use robot::instances::{Instance, Stage, load, reference_path};
use runtime::OcpProblem;
use runtime::sqp::{Convexification, Sqp, SqpSettings, SqpStart, SqpStatus};

const STEPS: usize = 80;
const DT: f64 = 0.1;

fn unicycle(x: [f64; 3], v: f64, w: f64) -> [f64; 3] {
    [v * x[2].cos(), v * x[2].sin(), w]
}

/// One RK4 step of the unicycle (the exact model of the reference problem).
fn rk4(x: [f64; 3], v: f64, w: f64) -> [f64; 3] {
    let add =
        |a: [f64; 3], b: [f64; 3], s: f64| [a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2]];
    let k1 = unicycle(x, v, w);
    let k2 = unicycle(add(x, k1, DT / 2.0), v, w);
    let k3 = unicycle(add(x, k2, DT / 2.0), v, w);
    let k4 = unicycle(add(x, k3, DT), v, w);
    std::array::from_fn(|i| x[i] + DT / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]))
}

fn min_obstacle_h(x: &[f64; 3], obstacles: &[[f64; 3]; 8]) -> f64 {
    obstacles
        .iter()
        .map(|o| (x[0] - o[0]).powi(2) + (x[1] - o[1]).powi(2) - o[2] * o[2])
        .fold(f64::INFINITY, f64::min)
}

#[derive(Debug, Default)]
struct Summary {
    converged: usize,
    other: Vec<SqpStatus>,
    min_h: f64,
    final_distance: f64,
    start_distance: f64,
    /// Interior-point iterations over all steps.
    qp_iterations: u32,
    /// QPs solved a second time with convexified blocks.
    qp_resolves: u32,
}

/// Runs the loop; `rti` selects one real-time iteration per period instead of a full solve.
fn run<P: OcpProblem, const NU: usize, const NG: usize>(
    sqp: &mut Sqp<P, 40, 3, NU, NG, 0>,
    inst: &Instance,
    p: &[f64],
    rti: bool,
) -> Summary {
    let mut x = inst.x0;
    let dist =
        |x: &[f64; 3]| ((x[0] - inst.goal[0]).powi(2) + (x[1] - inst.goal[1]).powi(2)).sqrt();
    let mut s = Summary {
        min_h: min_obstacle_h(&x, &inst.obstacles),
        start_distance: dist(&x),
        ..Summary::default()
    };
    if rti {
        sqp.reset(&x);
    }
    for step in 0..STEPS {
        let status = if rti {
            let prep = sqp.rti_preparation(p, step > 0);
            assert_eq!(
                prep,
                SqpStatus::Unsolved,
                "{}: preparation {prep:?}",
                inst.name
            );
            sqp.rti_feedback(&x)
        } else {
            let start = if step == 0 {
                SqpStart::Cold
            } else {
                SqpStart::Shifted
            };
            sqp.solve(&x, p, start)
        };
        assert_eq!(sqp.info().status, status);
        s.qp_iterations += sqp.info().qp_iterations;
        s.qp_resolves += sqp.info().qp_resolves;
        assert_ne!(status, SqpStatus::Unsolved);
        let ok = if rti {
            SqpStatus::RealTimeStep
        } else {
            SqpStatus::Converged
        };
        if status == ok {
            s.converged += 1;
        } else {
            s.other.push(status);
        }
        // The command: the first input, clamped to the bounds (the robot's safe handling of a
        // non-converged step would go here).
        let u = sqp.first_input();
        let v = u[0].clamp(P::U_LB[0], P::U_UB[0]);
        let w = u[1].clamp(P::U_LB[1], P::U_UB[1]);
        x = rk4(x, v, w);
        let h = min_obstacle_h(&x, &inst.obstacles);
        assert!(
            h >= 0.0,
            "{}: step {step}: entered an obstacle (h = {h}) at {x:?}",
            inst.name
        );
        s.min_h = s.min_h.min(h);
    }
    s.final_distance = dist(&x);
    s
}

/// Every fifth instance of each stage, and approach-004 and -038, whose loops lost convergence
/// in some periods when the early QPs were solved to 1e-3 instead of 1e-4 (`compare
/// --closed-loop 80`, 2026-12-15).
fn instances() -> Vec<Instance> {
    let set = load(&reference_path()).expect("reference instances");
    let pick = |stage: Stage| {
        set.instances
            .iter()
            .filter(move |i| i.stage == stage)
            .step_by(5)
            .cloned()
    };
    let hard = set
        .instances
        .iter()
        .filter(|i| i.name == "approach-004" || i.name == "approach-038")
        .cloned();
    pick(Stage::Approach)
        .chain(hard)
        .chain(pick(Stage::Dock))
        .collect()
}

/// Runs every instance and checks the statuses and the progress; returns the interior-point
/// iterations and the QPs solved again with convexified blocks of all steps.
fn closed_loop(rti: bool, settings: SqpSettings) -> (u32, u32) {
    let mut approach = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).unwrap());
    let mut dock = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).unwrap());
    let list = instances();
    assert_eq!(list.len(), 10);
    let (mut qp_iterations, mut qp_resolves) = (0, 0);
    for inst in &list {
        let s = match inst.stage {
            Stage::Approach => {
                let p = approach_parameters(inst.goal, &inst.obstacles);
                run(&mut approach, inst, &p, rti)
            }
            Stage::Dock => {
                let p = dock_parameters(inst.goal, &inst.obstacles, inst.target);
                run(&mut dock, inst, &p, rti)
            }
        };
        println!("{} rti={rti}: {s:?}", inst.name);
        assert_eq!(
            s.converged, STEPS,
            "{}: only {} of {STEPS} steps ended normally: {:?}",
            inst.name, s.converged, s.other
        );
        assert!(
            s.final_distance < s.start_distance,
            "{}: no progress to the goal: {s:?}",
            inst.name
        );
        qp_iterations += s.qp_iterations;
        qp_resolves += s.qp_resolves;
    }
    (qp_iterations, qp_resolves)
}

#[test]
fn mpc_with_shifted_warm_start_stays_out_of_obstacles() {
    closed_loop(false, SqpSettings::default().with_max_iter(50));
}

/// The QP of each real-time iteration starts from the previous one's solution, shifted with
/// the trajectory (measured: 4540 interior-point iterations over the 10 x 80 steps, 6143 with
/// every QP started cold; with every QP solved to the tightest tolerances instead of in
/// proportion to the KKT error and with convexified blocks, 6185 and 8043).
#[test]
fn real_time_iterations_stay_out_of_obstacles_with_warm_started_qps() {
    let settings = SqpSettings::default().with_max_iter(50);
    let (warm, _) = closed_loop(true, settings);
    let (cold, _) = closed_loop(true, settings.with_reuse_qp_solution(false));
    println!("interior-point iterations: {warm} warm-started, {cold} cold");
    assert!(10 * warm <= 9 * cold, "{warm} vs {cold} QP iterations");
}

/// Under `Convexification::WhenNeeded` (the default) a real-time iteration solves its QP with
/// the exact Hessian blocks and convexifies them only when that QP is not convex (measured:
/// 72 of the 800 periods); under `Always` the preparation convexifies and no QP is solved
/// twice. Both loops keep every period a real-time step outside the obstacles.
#[test]
fn real_time_iterations_convexify_only_when_the_exact_qp_fails() {
    let settings = SqpSettings::default().with_max_iter(50);
    let (_, when_needed) = closed_loop(true, settings);
    let (_, always) = closed_loop(true, settings.with_convexification(Convexification::Always));
    println!("QPs solved again: {when_needed} when needed, {always} always convexified");
    assert!(when_needed > 0, "no period met a non-convex exact QP");
    assert!(
        usize::try_from(when_needed).unwrap() < 10 * STEPS / 4,
        "{when_needed} of {} periods solved twice",
        10 * STEPS
    );
    assert_eq!(always, 0);
}

/// A feedback needs a preparation made with the current settings: without one, or after
/// `set_settings` (which may change the convexification the preparation did or skipped), it
/// returns `Unsolved` and leaves the iterate alone.
#[test]
fn real_time_feedback_needs_a_preparation_with_the_current_settings() {
    let set = load(&reference_path()).expect("reference instances");
    let inst = set
        .instances
        .iter()
        .find(|i| i.stage == Stage::Approach)
        .expect("an approach instance");
    let p = approach_parameters(inst.goal, &inst.obstacles);
    let settings = SqpSettings::default();
    let mut sqp = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).unwrap());
    sqp.reset(&inst.x0);
    assert_eq!(sqp.rti_feedback(&inst.x0), SqpStatus::Unsolved);
    assert_eq!(sqp.rti_preparation(&p, false), SqpStatus::Unsolved);
    sqp.set_settings(settings.with_convexification(Convexification::Always))
        .unwrap();
    let before = *sqp.iterate();
    assert_eq!(sqp.rti_feedback(&inst.x0), SqpStatus::Unsolved);
    assert_eq!(sqp.iterate(), &before);
    assert_eq!(sqp.rti_preparation(&p, false), SqpStatus::Unsolved);
    assert_eq!(sqp.rti_feedback(&inst.x0), SqpStatus::RealTimeStep);
}

/// `SqpSettings::rti_qp_tol_max` loosens only the real-time iterations' QPs: at `1e-2` they
/// take fewer interior-point iterations (measured: 2823 -> 2384 over the 10 x 80 steps since the
/// cold QPs start at `mu0 = 0.1`, 2756 -> 2328 before, since a real-time QP's complementarity
/// tolerance is loosened with its residuals, 2026-12-22;
/// 4540 -> 3507 when the dock's loops needed two iterations per period at the default cap),
/// every period still a real-time step outside the obstacles (`closed_loop` checks both).
#[test]
fn looser_real_time_qps_take_fewer_interior_point_iterations() {
    let settings = SqpSettings::default().with_max_iter(50);
    let (tight, _) = closed_loop(true, settings);
    let (loose, _) = closed_loop(true, settings.with_rti_qp_tol_max(1e-2));
    println!("interior-point iterations: {tight} at the default cap, {loose} at 1e-2");
    assert!(10 * loose <= 9 * tight, "{loose} vs {tight}");
}
