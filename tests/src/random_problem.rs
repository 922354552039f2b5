//! Random problems for testing the compiler end to end: every expression of the dynamics,
//! costs and constraints is a random expression graph over the states, controls and parameters,
//! drawn from a seed. `build.rs` compiles them; the tests rebuild the same problems from the
//! same seeds and compare the generated code with the interpreter.
//!
//! Shared by `build.rs` and the library through `#[path]`, so it depends on `ocp_dsl` only.

use ocp_dsl::{Expr, Ocp, OcpError};

/// Number of random problems compiled by `build.rs`.
pub const RANDOM_PROBLEMS: u64 = 16;

/// SplitMix64: a tiny, seedable, platform-independent random source.
#[derive(Clone, Debug)]
pub struct SplitMix(u64);

impl SplitMix {
    /// A generator with the given seed.
    pub fn new(seed: u64) -> Self {
        SplitMix(seed)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let unit = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        lo + (hi - lo) * unit
    }

    /// Uniform in `0..n`.
    pub fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n
    }
}

/// A random expression over `leaves`, finite and smooth everywhere (denominators and logarithm
/// arguments are kept positive).
pub fn random_expr(rng: &mut SplitMix, leaves: &[Expr], depth: u32) -> Expr {
    if depth == 0 || rng.below(4) == 0 {
        return if rng.below(5) == 0 {
            leaves[0].constant_like((rng.uniform(-2.0, 2.0) * 8.0).round() / 8.0)
        } else {
            leaves[rng.below(leaves.len() as u64) as usize].clone()
        };
    }
    let sub = |rng: &mut SplitMix| random_expr(rng, leaves, depth - 1);
    let positive = |e: Expr, c: f64| e.powi(2) + c;
    match rng.below(15) {
        0 => sub(rng) + sub(rng),
        1 => sub(rng) - sub(rng),
        2 => sub(rng) * sub(rng),
        3 => sub(rng) / positive(sub(rng), 0.5),
        4 => sub(rng).atan2(&positive(sub(rng), 0.3)),
        5 => -sub(rng),
        6 => sub(rng).sin(),
        7 => sub(rng).cos(),
        8 => (0.5 * sub(rng).tanh()).tan(),
        9 => sub(rng).tanh(),
        10 => sub(rng).tanh().exp(),
        11 => positive(sub(rng), 0.5).ln(),
        12 => positive(sub(rng), 0.1).sqrt(),
        13 => positive(sub(rng), 0.5).powi(-(rng.below(3) as i32) - 1),
        _ => sub(rng).tanh().powi(rng.below(5) as i32 + 2),
    }
}

/// The random problem of `seed`: 3 states, 2 controls, 2 parameters, discrete dynamics, costs,
/// 3 stage constraints and 1 terminal constraint, all random.
pub fn random_problem(seed: u64) -> Result<Ocp, OcpError> {
    let mut rng = SplitMix::new(seed);
    let mut b = Ocp::builder(&format!("random_{seed}"));
    let x = b.states(["x0", "x1", "x2"])?;
    let u = b.controls(["u0", "u1"])?;
    let p = b.parameters(["p0", "p1"])?;
    let stage: Vec<Expr> = x.iter().chain(&u).chain(&p).cloned().collect();
    let terminal: Vec<Expr> = x.iter().chain(&p).cloned().collect();
    b.horizon(2)?.dt(0.1)?;
    let next: Vec<Expr> = (0..3).map(|_| random_expr(&mut rng, &stage, 5)).collect();
    b.discrete_dynamics(&next)?;
    b.stage_cost(&random_expr(&mut rng, &stage, 5))?;
    b.terminal_cost(&random_expr(&mut rng, &terminal, 5))?;
    for i in 0..3 {
        b.constraint(
            &format!("g{i}"),
            &random_expr(&mut rng, &stage, 5),
            -1.0,
            1.0,
        )?;
    }
    b.terminal_constraint(
        "g_terminal",
        &random_expr(&mut rng, &terminal, 5),
        0.0,
        f64::INFINITY,
    )?;
    b.build()
}
