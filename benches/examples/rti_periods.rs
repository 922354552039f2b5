//! Period-by-period figures of the real-time iteration on the reference closed loops: every
//! instance runs 80 periods (one preparation and one feedback each) on the exact model from
//! the reference cold start, as the criterion `rti-` groups do, and the last 70 periods of each
//! are counted: the interior-point iterations per period (mean, median, histogram), the QPs
//! solved a second time with convexified blocks, and the wall time per period (median, p90;
//! the machine's load moves these, the counts are deterministic).
//!
//! `cargo run --release -p benches --example rti_periods [-- RTI_QP_TOL_MAX]` (default: the
//! solver's default `SqpSettings::rti_qp_tol_max`).

use std::time::Instant;

use benches::eval::step;
use benches::ours::parameters;
use generated::{Approach, Dock};
use robot::instances::{Instance, Stage, load, reference_path};
use runtime::OcpProblem;
use runtime::sqp::{Sqp, SqpSettings};

/// Periods per instance, and how many of the first are left out of the figures.
const PERIODS: usize = 80;
const WARM_UP: usize = 10;
/// Histogram bins: 0..HIST-1 interior-point iterations, the last bin for HIST or more.
const HIST: usize = 12;

/// What the counted periods of one stage gave.
#[derive(Default)]
struct Periods {
    times_us: Vec<f64>,
    iterations: Vec<u32>,
    resolves: u32,
}

fn advance<P: OcpProblem>(x: &[f64; 3], u: &[f64], p: &[f64]) -> [f64; 3] {
    step::<P>(x, u, p)
        .and_then(|x| <[f64; 3]>::try_from(x).ok())
        .unwrap_or(*x)
}

fn run<P: OcpProblem, const NU: usize, const NG: usize>(
    sqp: &mut Sqp<P, 40, 3, NU, NG, 0>,
    instances: &[&Instance],
) -> Periods {
    let mut out = Periods::default();
    for inst in instances {
        let p = parameters(inst);
        let mut x = inst.x0;
        sqp.reset(&x);
        for k in 0..PERIODS {
            let start = Instant::now();
            sqp.rti_preparation(&p, k > 0);
            sqp.rti_feedback(&x);
            let elapsed = start.elapsed().as_secs_f64() * 1e6;
            if k >= WARM_UP {
                out.times_us.push(elapsed);
                out.iterations.push(sqp.info().qp_iterations);
                out.resolves += sqp.info().qp_resolves;
            }
            x = advance::<P>(&x, &sqp.first_input(), &p);
        }
    }
    out
}

fn report(stage: &str, mut periods: Periods) {
    let n = periods.iterations.len();
    if n == 0 {
        println!("{stage}: no periods");
        return;
    }
    periods.times_us.sort_by(f64::total_cmp);
    periods.iterations.sort_unstable();
    let at = |f: f64| periods.times_us[((n - 1) as f64 * f).round() as usize];
    let mean = f64::from(periods.iterations.iter().sum::<u32>()) / n as f64;
    let mut hist = [0_usize; HIST];
    for &i in &periods.iterations {
        hist[(i as usize).min(HIST - 1)] += 1;
    }
    println!(
        "{stage}: {n} periods; interior-point iterations per period mean {mean:.2}, median {}; \
         {} QPs solved again convexified; time per period median {:.1} us, p90 {:.1} us",
        periods.iterations[n / 2],
        periods.resolves,
        at(0.5),
        at(0.9),
    );
    let bins: Vec<String> = hist
        .iter()
        .enumerate()
        .map(|(i, c)| {
            if i == HIST - 1 {
                format!("{i}+: {c}")
            } else {
                format!("{i}: {c}")
            }
        })
        .collect();
    println!(
        "  periods by interior-point iterations: {}",
        bins.join(", ")
    );
}

/// The solver's default settings, with `rti_qp_tol_max` from the optional argument; a value
/// that is not a number or that the settings refuse is an error naming the argument.
fn settings_from(arg: Option<&str>) -> Result<SqpSettings, String> {
    let settings = SqpSettings::default();
    let Some(arg) = arg else {
        return Ok(settings);
    };
    let cap: f64 = arg
        .parse()
        .map_err(|e| format!("RTI_QP_TOL_MAX {arg:?}: {e}"))?;
    let settings = settings.with_rti_qp_tol_max(cap);
    settings
        .validate()
        .map_err(|e| format!("RTI_QP_TOL_MAX {arg:?}: {e}"))?;
    Ok(settings)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let settings = settings_from(std::env::args().nth(1).as_deref())?;
    let set = load(&reference_path())?;
    let of = |stage: Stage| -> Vec<&Instance> {
        set.instances.iter().filter(|i| i.stage == stage).collect()
    };
    let invalid = |e| format!("invalid settings: {e:?}");
    let mut approach = Box::new(Sqp::<Approach, 40, 3, 2, 8, 0>::new(settings).map_err(invalid)?);
    let mut dock = Box::new(Sqp::<Dock, 40, 3, 3, 9, 0>::new(settings).map_err(invalid)?);
    println!("rti_qp_tol_max {:e}", settings.rti_qp_tol_max);
    report("approach", run(&mut approach, &of(Stage::Approach)));
    report("dock", run(&mut dock, &of(Stage::Dock)));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_argument_sets_the_cap_and_bad_ones_are_named() {
        assert_eq!(
            settings_from(None).unwrap().rti_qp_tol_max,
            SqpSettings::default().rti_qp_tol_max
        );
        assert_eq!(settings_from(Some("1e-2")).unwrap().rti_qp_tol_max, 1e-2);
        for bad in ["abc", "-1", "NaN", "inf"] {
            let err = settings_from(Some(bad)).unwrap_err();
            assert!(err.starts_with("RTI_QP_TOL_MAX"), "{bad}: {err}");
        }
    }
}
