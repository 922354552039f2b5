//! Property test of the whole compiler on random expression graphs: `build.rs` compiled
//! `RANDOM_PROBLEMS` problems whose every expression is random; each generated kernel
//! (values, Jacobians, gradients, Hessians of the Lagrangian) equals the interpreter at random
//! points.

use integration_tests::random_problem::{RANDOM_PROBLEMS, random_problem};
use integration_tests::{Point, SplitMix, check_generated_equals_interpreted};
use runtime::OcpProblem;

macro_rules! random_modules {
    ($($module:ident),*) => {
        $(
            #[allow(clippy::excessive_precision, clippy::approx_constant, clippy::unreadable_literal, dead_code)]
            mod $module {
                include!(concat!(env!("OUT_DIR"), "/", stringify!($module), ".rs"));
            }
        )*
    };
}

random_modules!(
    random_0, random_1, random_2, random_3, random_4, random_5, random_6, random_7, random_8,
    random_9, random_10, random_11, random_12, random_13, random_14, random_15
);

fn check<P: OcpProblem>(seed: u64) -> f64 {
    let ocp = random_problem(seed).unwrap();
    assert_eq!(P::NAME, ocp.name());
    let mut rng = SplitMix::new(1000 + seed);
    let mut worst = 0.0f64;
    for _ in 0..50 {
        let mut v = |n: usize| (0..n).map(|_| rng.uniform(-2.0, 2.0)).collect::<Vec<_>>();
        let pt = Point {
            x: v(3),
            u: v(2),
            p: v(2),
            lam_dynamics: v(3),
            lam_constraints: v(3),
            lam_terminal: v(1),
            sigma: 1.5,
        };
        worst = worst.max(check_generated_equals_interpreted::<P>(&ocp, &pt));
    }
    worst
}

#[test]
fn generated_code_equals_interpreter_on_random_graphs() {
    let worst = [
        check::<random_0::Random0>(0),
        check::<random_1::Random1>(1),
        check::<random_2::Random2>(2),
        check::<random_3::Random3>(3),
        check::<random_4::Random4>(4),
        check::<random_5::Random5>(5),
        check::<random_6::Random6>(6),
        check::<random_7::Random7>(7),
        check::<random_8::Random8>(8),
        check::<random_9::Random9>(9),
        check::<random_10::Random10>(10),
        check::<random_11::Random11>(11),
        check::<random_12::Random12>(12),
        check::<random_13::Random13>(13),
        check::<random_14::Random14>(14),
        check::<random_15::Random15>(15),
    ];
    assert_eq!(
        worst.len() as u64,
        RANDOM_PROBLEMS,
        "every compiled problem is checked"
    );
    eprintln!(
        "worst relative difference {:e}",
        worst.iter().fold(0.0f64, |a, &b| a.max(b))
    );
}
