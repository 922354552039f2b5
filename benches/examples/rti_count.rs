//! Scratch: the RTI bench loop, counting interior-point iterations and time.
use benches::eval::step;
use benches::ours::parameters;
use generated::{Approach, Dock};
use robot::instances::{Instance, Stage, load, reference_path};
use runtime::OcpProblem;
use runtime::sqp::{Sqp, SqpSettings};
use std::time::Instant;

fn advance<P: OcpProblem>(x: &[f64; 3], u: &[f64], p: &[f64]) -> [f64; 3] {
    step::<P>(x, u, p)
        .and_then(|x| <[f64; 3]>::try_from(x).ok())
        .unwrap_or(*x)
}

fn run<P: OcpProblem, const NU: usize, const NG: usize>(
    name: &str,
    sqp: &mut Sqp<P, 40, 3, NU, NG, 0>,
    insts: &[&Instance],
    loops: usize,
    from: usize,
) {
    let mut qp_it = 0u64;
    let mut periods = 0u64;
    let mut t = 0.0;
    let mut per_period = vec![0u64; 80];
    let mut dist = 0.0;
    for inst in insts {
        let p = parameters(inst);
        for _ in 0..loops {
            let mut x = inst.x0;
            sqp.reset(&x);
            for k in 0..80 {
                let start = Instant::now();
                sqp.rti_preparation(&p, k > 0);
                let _ = sqp.rti_feedback(&x);
                let dt = start.elapsed().as_secs_f64();
                let it = u64::from(sqp.info().qp_iterations);
                per_period[k] += it;
                if k >= from {
                    t += dt;
                    qp_it += it;
                    periods += 1;
                }
                x = advance::<P>(&x, &sqp.first_input(), &p);
            }
            dist += ((x[0] - inst.goal[0]).powi(2) + (x[1] - inst.goal[1]).powi(2)).sqrt();
        }
    }
    println!(
        "  mean final distance {:.4} m",
        dist / (insts.len() * loops) as f64
    );
    println!(
        "{name}: periods {periods} qp_it/period {:.3} mean us {:.1}",
        qp_it as f64 / periods as f64,
        1e6 * t / periods as f64
    );
    let n = (insts.len() * loops) as f64;
    let s: Vec<String> = per_period
        .chunks(10)
        .map(|c| format!("{:.2}", c.iter().sum::<u64>() as f64 / n / 10.0))
        .collect();
    println!("  per-period qp_it by decade: {}", s.join(" "));
}

fn main() {
    let loops: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let from: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    let set = load(&reference_path()).expect("instances");
    let of = |stage: Stage| -> Vec<&Instance> {
        set.instances.iter().filter(|i| i.stage == stage).collect()
    };
    let f: f64 = std::env::var("QF")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1e-2);
    let mx: f64 = std::env::var("QM")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1e-4);
    let settings = SqpSettings::default().with_inexact_qp(f, mx);
    let mut a = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).expect("settings"));
    let mut d = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).expect("settings"));
    run("approach", &mut a, &of(Stage::Approach), loops, from);
    run("dock", &mut d, &of(Stage::Dock), loops, from);
}
