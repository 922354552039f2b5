//! Criterion benchmarks of the solver on the 40 reference instances:
//!
//! - `cold-riccati-<stage>/<instance>`: SQP on the Riccati interior point from the reference
//!   cold start;
//! - `cold-clarabel-<stage>/<instance>`: the same SQP with Clarabel solving the QPs;
//! - `rti-<stage>/<instance>`: one real-time iteration (preparation + feedback) of the closed
//!   loop on the exact model, after 10 warm-up periods from the cold start;
//! - `rti-loose-<stage>/<instance>`: the same with the real-time iterations' QPs loosened to
//!   `1e-2` (`SqpSettings::rti_qp_tol_max`).
//!
//! `cargo bench -p benches --bench solver`, then
//! `cargo run --release -p benches --bin bench-summary` prints median and p90 over the
//! instances with the ratios (the README's figures).

use std::hint::black_box;
use std::time::{Duration, Instant};

use benches::eval::step;
use benches::ours::parameters;
use criterion::{Criterion, criterion_group, criterion_main};
use generated::{Approach, Dock};
use robot::instances::{Instance, Stage, load, reference_path};
use runtime::OcpProblem;
use runtime::qp::QpBackend;
use runtime::reference::ClarabelQp;
use runtime::sqp::{Sqp, SqpSettings, SqpStart};

/// Periods of the closed loop before an RTI step is timed, and after which it restarts.
const RTI_WARM_UP: usize = 10;
const RTI_PERIODS: usize = 80;

fn config() -> Criterion {
    Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(200))
        .measurement_time(Duration::from_millis(600))
}

fn cold<P: OcpProblem, const NU: usize, const NG: usize, Q>(
    c: &mut Criterion,
    group: &str,
    sqp: &mut Sqp<P, 40, 3, NU, NG, 0, Q>,
    instances: &[&Instance],
) where
    Q: QpBackend<40, 3, NU, NG, 0>,
{
    let mut g = c.benchmark_group(group);
    for inst in instances {
        let p = parameters(inst);
        g.bench_function(inst.name.as_str(), |b| {
            b.iter(|| black_box(sqp.solve(&inst.x0, &p, SqpStart::Cold)));
        });
    }
    g.finish();
}

/// The plant: one step of the exact model with the first input.
fn advance<P: OcpProblem>(x: &[f64; 3], u: &[f64], p: &[f64]) -> [f64; 3] {
    step::<P>(x, u, p)
        .and_then(|x| <[f64; 3]>::try_from(x).ok())
        .unwrap_or(*x)
}

fn rti<P: OcpProblem, const NU: usize, const NG: usize>(
    c: &mut Criterion,
    group: &str,
    sqp: &mut Sqp<P, 40, 3, NU, NG, 0>,
    instances: &[&Instance],
) {
    let mut g = c.benchmark_group(group);
    for inst in instances {
        let p = parameters(inst);
        let mut x = inst.x0;
        let mut period = RTI_PERIODS;
        g.bench_function(inst.name.as_str(), |b| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    if period >= RTI_PERIODS {
                        x = inst.x0;
                        sqp.reset(&x);
                        for k in 0..RTI_WARM_UP {
                            sqp.rti_preparation(&p, k > 0);
                            sqp.rti_feedback(&x);
                            x = advance::<P>(&x, &sqp.first_input(), &p);
                        }
                        period = RTI_WARM_UP;
                    }
                    let start = Instant::now();
                    sqp.rti_preparation(&p, true);
                    black_box(sqp.rti_feedback(&x));
                    total += start.elapsed();
                    x = advance::<P>(&x, &sqp.first_input(), &p);
                    period += 1;
                }
                total
            });
        });
    }
    g.finish();
}

fn solver(c: &mut Criterion) {
    let set = load(&reference_path()).expect("the reference instances");
    let of = |stage: Stage| -> Vec<&Instance> {
        set.instances.iter().filter(|i| i.stage == stage).collect()
    };
    let (approach, dock) = (of(Stage::Approach), of(Stage::Dock));
    let settings = SqpSettings::default();
    let mut a = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).expect("settings"));
    let mut d = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).expect("settings"));
    cold(c, "cold-riccati-approach", &mut a, &approach);
    cold(c, "cold-riccati-dock", &mut d, &dock);
    rti(c, "rti-approach", &mut a, &approach);
    rti(c, "rti-dock", &mut d, &dock);
    // The real-time iterations' QPs loosened to 1e-2 (`SqpSettings::rti_qp_tol_max`).
    let loose = settings.with_rti_qp_tol_max(1e-2);
    a.set_settings(loose).expect("settings");
    d.set_settings(loose).expect("settings");
    rti(c, "rti-loose-approach", &mut a, &approach);
    rti(c, "rti-loose-dock", &mut d, &dock);
    let mut ac = Box::new(
        Sqp::<Approach, 40, 3, 2, 8, 0, ClarabelQp<40, 3, 2, 8, 0>>::new(settings)
            .expect("settings"),
    );
    let mut dc = Box::new(
        Sqp::<Dock, 40, 3, 3, 9, 0, ClarabelQp<40, 3, 3, 9, 0>>::new(settings).expect("settings"),
    );
    cold(c, "cold-clarabel-approach", &mut ac, &approach);
    cold(c, "cold-clarabel-dock", &mut dc, &dock);
}

criterion_group! {
    name = benches;
    config = config();
    targets = solver
}
criterion_main!(benches);
