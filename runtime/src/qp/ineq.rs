//! One block of `M` two-sided inequalities `lb <= v <= ub` of the interior-point method.
//!
//! Each side is written with a slack, `v - lb - s_l = 0`, `ub - v - s_u = 0`, `s, lam >= 0`.
//! An absent side (infinite bound) has mask 0, slack 1 and multiplier 0, which makes every
//! formula below branch-free: its residual, weight, step and complementarity are all zero.
//!
//! A row with `lower == upper` is an equality `v = lb` with a free multiplier `y` and no slack.
//! Written as two inequalities it would drive both slacks to zero and the weights `lam / s`
//! past `1e20`, where the reduced Newton system loses all accuracy; instead its Newton row is
//! regularised, `dv + EQ_REG dy = -(v - lb)`, which adds the bounded weight `1 / EQ_REG` and
//! converges like the proximal method of multipliers.

use super::riccati::StepStats;
use crate::linalg::max_acc;

/// Regularisation `EQ_REG` of the Newton rows of equality constraints (see the module docs).
const EQ_REG: f64 = 1e-8;
/// `1 / EQ_REG`.
const INV_EQ_REG: f64 = 1.0 / EQ_REG;

/// Multipliers and slacks of a block of `M` inequalities `lb <= v <= ub`.
///
/// `lam_l` belongs to `v >= lb`, `lam_u` to `v <= ub`; both are `>= 0`. A row with
/// `lower == upper` has instead the free-sign multiplier `y` (and `lam_l = lam_u = 0`). The
/// signed multiplier of a row in the Lagrangian `f + (lam_u - lam_l - y)' v + ...` is
/// [`IneqDuals::signed`]. The slacks are `s_l ~ v - lb` and `s_u ~ ub - v`. Absent sides have
/// `lam = 0` and `s = 1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IneqDuals<const M: usize> {
    /// Multipliers of the lower bounds.
    pub lam_l: [f64; M],
    /// Multipliers of the upper bounds.
    pub lam_u: [f64; M],
    /// Slacks of the lower bounds.
    pub s_l: [f64; M],
    /// Slacks of the upper bounds.
    pub s_u: [f64; M],
    /// Multipliers of the rows with `lower == upper` (free sign, 0 elsewhere).
    pub y: [f64; M],
}

impl<const M: usize> IneqDuals<M> {
    /// All multipliers 0, all slacks 1.
    #[must_use]
    pub const fn new() -> Self {
        Self {
            lam_l: [0.0; M],
            lam_u: [0.0; M],
            s_l: [1.0; M],
            s_u: [1.0; M],
            y: [0.0; M],
        }
    }
}

impl<const M: usize> IneqDuals<M> {
    /// `lam_u - lam_l - y`: the signed multiplier of each row, as it enters the Lagrangian
    /// `f + (lam_u - lam_l - y)' v + ...` (positive when the upper bound is active).
    #[must_use]
    pub fn signed(&self) -> [f64; M] {
        let mut out = [0.0; M];
        for i in 0..M {
            out[i] = self.lam_u[i] - self.lam_l[i] - self.y[i];
        }
        out
    }
}

impl<const M: usize> Default for IneqDuals<M> {
    fn default() -> Self {
        Self::new()
    }
}

/// Working data of one block: masks, finite bounds, residuals and the Newton step.
#[derive(Clone, Copy, Debug)]
pub(crate) struct IneqWork<const M: usize> {
    /// Whether a lower side is present in some row; if not, every pass skips the lower sides.
    pub any_l: bool,
    /// Whether an upper side is present in some row.
    pub any_u: bool,
    /// Whether some row is an equality (`lower == upper`).
    pub any_e: bool,
    /// 1 where the row is an equality, else 0.
    pub on_e: [f64; M],
    /// `v - lb` of the equality rows (0 elsewhere).
    pub r_e: [f64; M],
    /// Steps of the equality multipliers.
    pub dy: [f64; M],
    /// 1 where the lower bound is present, else 0.
    pub on_l: [f64; M],
    /// 1 where the upper bound is present, else 0.
    pub on_u: [f64; M],
    /// Lower bounds (0 where absent).
    pub lb: [f64; M],
    /// Upper bounds (0 where absent).
    pub ub: [f64; M],
    /// `v - lb - s_l` (masked).
    pub r_l: [f64; M],
    /// `ub - v - s_u` (masked).
    pub r_u: [f64; M],
    /// Right-hand sides of the complementarity equations.
    pub rc_l: [f64; M],
    /// Right-hand sides of the complementarity equations.
    pub rc_u: [f64; M],
    /// Slack steps.
    pub ds_l: [f64; M],
    /// Slack steps.
    pub ds_u: [f64; M],
    /// Multiplier steps.
    pub dlam_l: [f64; M],
    /// Multiplier steps.
    pub dlam_u: [f64; M],
    /// Newton weights `lam_l / s_l + lam_u / s_u`.
    pub w: [f64; M],
    /// `1 / s_l` of the current iterate.
    pub inv_s_l: [f64; M],
    /// `1 / s_u` of the current iterate.
    pub inv_s_u: [f64; M],
    /// `1 / lam_l` of the current iterate (`inf` for an absent side).
    pub inv_lam_l: [f64; M],
    /// `1 / lam_u` of the current iterate (`inf` for an absent side).
    pub inv_lam_u: [f64; M],
}

/// What [`IneqWork::residuals`] reports about a block.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct BlockStats {
    /// Largest absolute residual.
    pub r_max: f64,
    /// `sum s lam`.
    pub comp: f64,
    /// Largest weight `lam / s`.
    pub w_max: f64,
}

/// `lower > upper`, `lower = +inf` or `upper = -inf`: the block has no feasible point.
pub(crate) struct EmptyBox;

impl<const M: usize> IneqWork<M> {
    pub(crate) const fn new() -> Self {
        Self {
            any_l: false,
            any_u: false,
            any_e: false,
            on_e: [0.0; M],
            r_e: [0.0; M],
            dy: [0.0; M],
            on_l: [0.0; M],
            on_u: [0.0; M],
            lb: [0.0; M],
            ub: [0.0; M],
            r_l: [0.0; M],
            r_u: [0.0; M],
            rc_l: [0.0; M],
            rc_u: [0.0; M],
            ds_l: [0.0; M],
            ds_u: [0.0; M],
            dlam_l: [0.0; M],
            dlam_u: [0.0; M],
            w: [0.0; M],
            inv_s_l: [1.0; M],
            inv_s_u: [1.0; M],
            inv_lam_l: [f64::INFINITY; M],
            inv_lam_u: [f64::INFINITY; M],
        }
    }

    /// Reads the bounds; `enabled = false` switches the whole block off. Returns the number of
    /// present inequality sides (equality rows are not counted: they have no complementarity).
    pub(crate) fn setup(
        &mut self,
        lb: &[f64; M],
        ub: &[f64; M],
        enabled: bool,
    ) -> Result<usize, EmptyBox> {
        let mut count = 0;
        for i in 0..M {
            let (l, u) = (lb[i], ub[i]);
            if enabled && (l > u || l == f64::INFINITY || u == f64::NEG_INFINITY) {
                return Err(EmptyBox);
            }
            // Finite `l == u` (the infinite cases were rejected above) is an equality.
            let is_e = enabled && l == u;
            let has_l = enabled && !is_e && l > f64::NEG_INFINITY;
            let has_u = enabled && !is_e && u < f64::INFINITY;
            self.on_e[i] = if is_e { 1.0 } else { 0.0 };
            self.on_l[i] = if has_l { 1.0 } else { 0.0 };
            self.on_u[i] = if has_u { 1.0 } else { 0.0 };
            self.lb[i] = if has_l || is_e { l } else { 0.0 };
            self.ub[i] = if has_u { u } else { 0.0 };
            count += usize::from(has_l) + usize::from(has_u);
        }
        self.any_e = self.on_e.iter().any(|&o| o > 0.0);
        if !self.any_e {
            self.r_e = [0.0; M];
            self.dy = [0.0; M];
        }
        // Sides absent in every row are never touched again in this solve: give their arrays
        // the neutral values (residual, steps 0, inverse slack 1, inverse multiplier inf).
        let any_l = self.on_l.iter().any(|&o| o > 0.0);
        let any_u = self.on_u.iter().any(|&o| o > 0.0);
        let fresh = Self::new();
        if !any_l {
            (self.r_l, self.rc_l, self.ds_l, self.dlam_l) =
                (fresh.r_l, fresh.rc_l, fresh.ds_l, fresh.dlam_l);
            (self.inv_s_l, self.inv_lam_l) = (fresh.inv_s_l, fresh.inv_lam_l);
        }
        if !any_u {
            (self.r_u, self.rc_u, self.ds_u, self.dlam_u) =
                (fresh.r_u, fresh.rc_u, fresh.ds_u, fresh.dlam_u);
            (self.inv_s_u, self.inv_lam_u) = (fresh.inv_s_u, fresh.inv_lam_u);
        }
        if !(any_l || any_u) {
            self.w = fresh.w;
        }
        self.any_l = any_l;
        self.any_u = any_u;
        Ok(count)
    }

    /// Cold slacks and multipliers at the constraint values `v`.
    pub(crate) fn init_cold(&self, d: &mut IneqDuals<M>, v: &[f64; M], slack_min: f64, mu0: f64) {
        for i in 0..M {
            let sl = max_acc(slack_min, v[i] - self.lb[i]);
            let su = max_acc(slack_min, self.ub[i] - v[i]);
            d.s_l[i] = self.on_l[i] * sl + (1.0 - self.on_l[i]);
            d.s_u[i] = self.on_u[i] * su + (1.0 - self.on_u[i]);
            d.lam_l[i] = self.on_l[i] * mu0 / d.s_l[i];
            d.lam_u[i] = self.on_u[i] * mu0 / d.s_u[i];
            d.y[i] = 0.0;
        }
    }

    /// Warm slacks at the distance of the values `v` to their bounds, and the given
    /// multipliers, both floored. A side that `v` violates gets its violation as the slack,
    /// not the floor: under a large multiplier the floor would be a Newton weight `lam / s` of
    /// order `1e12` that holds the first steps of the QP to a fraction of their length.
    pub(crate) fn init_warm(&self, d: &mut IneqDuals<M>, v: &[f64; M], floor: f64) {
        for i in 0..M {
            let sl = max_acc(floor, (v[i] - self.lb[i]).abs());
            let su = max_acc(floor, (self.ub[i] - v[i]).abs());
            d.s_l[i] = self.on_l[i] * sl + (1.0 - self.on_l[i]);
            d.s_u[i] = self.on_u[i] * su + (1.0 - self.on_u[i]);
            // The maximum also replaces a NaN multiplier by the floor.
            d.lam_l[i] = self.on_l[i] * max_acc(floor, d.lam_l[i]);
            d.lam_u[i] = self.on_u[i] * max_acc(floor, d.lam_u[i]);
            let y = if d.y[i].is_finite() { d.y[i] } else { 0.0 };
            d.y[i] = self.on_e[i] * y;
        }
    }

    /// Residuals at the values `v` and the Newton weights `lam / s` of both sides.
    pub(crate) fn residuals(&mut self, d: &IneqDuals<M>, v: &[f64; M]) -> BlockStats {
        let mut st = self.weights::<false>(d, v, 0.0);
        if self.any_e {
            for i in 0..M {
                let e = self.on_e[i];
                let r = e * (v[i] - self.lb[i]);
                self.r_e[i] = r;
                st.r_max = max_acc(st.r_max, r.abs());
                // NaN in the residual or the multiplier still reaches `comp`.
                st.comp += (r + d.y[i]) * 0.0;
                self.w[i] = e * INV_EQ_REG + (1.0 - e) * self.w[i];
            }
        }
        st
    }

    /// [`IneqWork::residuals`] after a step of length `alpha` from the iterate whose residuals
    /// are stored, without the values `v`: the residual rows are linear and the Newton step
    /// solves them, so `v - lb - s` and `ub - v - s` shrink by exactly `1 - alpha`, and an
    /// equality row's `v - lb` becomes `(1 - alpha) (v - lb) - alpha EQ_REG dy` (its regularised
    /// Newton row). Exact up to the rounding of the Newton step.
    pub(crate) fn carried_residuals(&mut self, d: &IneqDuals<M>, alpha: f64) -> BlockStats {
        let shrink = 1.0 - alpha;
        let mut st = self.weights::<true>(d, &[0.0; M], shrink);
        if self.any_e {
            for i in 0..M {
                let r = shrink * self.r_e[i] - alpha * EQ_REG * self.on_e[i] * self.dy[i];
                self.r_e[i] = r;
                st.r_max = max_acc(st.r_max, r.abs());
                st.comp += (r + d.y[i]) * 0.0;
                self.w[i] = self.on_e[i] * INV_EQ_REG + (1.0 - self.on_e[i]) * self.w[i];
            }
        }
        st
    }

    /// The inequality sides' residuals (from the values `v`, or with `CARRIED` the stored
    /// ones times `shrink`), inverses and weights.
    fn weights<const CARRIED: bool>(
        &mut self,
        d: &IneqDuals<M>,
        v: &[f64; M],
        shrink: f64,
    ) -> BlockStats {
        match (self.any_l, self.any_u) {
            (true, true) => self.residuals_sides::<true, true, CARRIED>(d, v, shrink),
            (true, false) => self.residuals_sides::<true, false, CARRIED>(d, v, shrink),
            (false, true) => self.residuals_sides::<false, true, CARRIED>(d, v, shrink),
            (false, false) => BlockStats::default(),
        }
    }

    /// [`IneqWork::weights`] for a block whose lower (`L`) / upper (`U`) sides are present
    /// in at least one row; the other side's arrays keep their neutral values.
    #[inline(always)]
    fn residuals_sides<const L: bool, const U: bool, const CARRIED: bool>(
        &mut self,
        d: &IneqDuals<M>,
        v: &[f64; M],
        shrink: f64,
    ) -> BlockStats {
        let mut st = BlockStats::default();
        // `if b > a` maxima (a NaN never wins them; `comp` still carries it).
        let up = |acc: &mut f64, b: f64| {
            if b > *acc {
                *acc = b;
            }
        };
        for i in 0..M {
            let mut w = 0.0;
            if L {
                let r_l = if CARRIED {
                    shrink * self.r_l[i]
                } else {
                    self.on_l[i] * (v[i] - self.lb[i] - d.s_l[i])
                };
                self.r_l[i] = r_l;
                up(&mut st.r_max, r_l.abs());
                st.comp += d.s_l[i] * d.lam_l[i] + r_l * 0.0;
                let inv = 1.0 / d.s_l[i];
                self.inv_s_l[i] = inv;
                self.inv_lam_l[i] = 1.0 / d.lam_l[i];
                w += d.lam_l[i] * inv;
            }
            if U {
                let r_u = if CARRIED {
                    shrink * self.r_u[i]
                } else {
                    self.on_u[i] * (self.ub[i] - v[i] - d.s_u[i])
                };
                self.r_u[i] = r_u;
                up(&mut st.r_max, r_u.abs());
                st.comp += d.s_u[i] * d.lam_u[i] + r_u * 0.0;
                let inv = 1.0 / d.s_u[i];
                self.inv_s_u[i] = inv;
                self.inv_lam_u[i] = 1.0 / d.lam_u[i];
                w += d.lam_u[i] * inv;
            }
            self.w[i] = w;
            up(&mut st.w_max, w);
        }
        st
    }

    /// Complementarity right-hand sides and the gradient terms `gm` of the reduced Newton
    /// system, `gm = (rc_l + lam_l r_l) / s_l - (rc_u + lam_u r_u) / s_u`.
    ///
    /// Predictor (`sigma_mu = None`): `rc = s lam`. Corrector: `rc = s lam + ds_aff dlam_aff -
    /// sigma mu`, with the affine step still stored in `ds`, `dlam`.
    pub(crate) fn newton_rhs(
        &mut self,
        d: &IneqDuals<M>,
        sigma_mu: Option<f64>,
        gm: &mut [f64; M],
    ) {
        let (corr, sm) = match sigma_mu {
            Some(sm) => (true, sm),
            None => (false, 0.0),
        };
        match (self.any_l, self.any_u) {
            (true, true) => self.newton_rhs_sides::<true, true>(d, corr, sm, gm),
            (true, false) => self.newton_rhs_sides::<true, false>(d, corr, sm, gm),
            (false, true) => self.newton_rhs_sides::<false, true>(d, corr, sm, gm),
            (false, false) => {}
        }
        if self.any_e {
            for i in 0..M {
                gm[i] += self.r_e[i] * INV_EQ_REG;
            }
        }
    }

    #[inline(always)]
    fn newton_rhs_sides<const L: bool, const U: bool>(
        &mut self,
        d: &IneqDuals<M>,
        corrector: bool,
        sigma_mu: f64,
        gm: &mut [f64; M],
    ) {
        // The corrector terms are multiplied in rather than branched on.
        let c = if corrector { 1.0 } else { 0.0 };
        for i in 0..M {
            let mut g = 0.0;
            if L {
                let rc = d.s_l[i] * d.lam_l[i]
                    + c * (self.ds_l[i] * self.dlam_l[i] - self.on_l[i] * sigma_mu);
                self.rc_l[i] = rc;
                g += (rc + d.lam_l[i] * self.r_l[i]) * self.inv_s_l[i];
            }
            if U {
                let rc = d.s_u[i] * d.lam_u[i]
                    + c * (self.ds_u[i] * self.dlam_u[i] - self.on_u[i] * sigma_mu);
                self.rc_u[i] = rc;
                g -= (rc + d.lam_u[i] * self.r_u[i]) * self.inv_s_u[i];
            }
            gm[i] = g;
        }
    }

    /// Slack and multiplier steps from the step `dv` of the constraint values. Lowers
    /// `stats.alpha_max` to the largest step keeping slacks and multipliers non-negative and
    /// accumulates the change of complementarity `sum (s + a ds)(lam + a dlam) - sum s lam`.
    pub(crate) fn recover(&mut self, d: &IneqDuals<M>, dv: &[f64; M], stats: &mut StepStats) {
        match (self.any_l, self.any_u) {
            (true, true) => self.recover_sides::<true, true>(d, dv, stats),
            (true, false) => self.recover_sides::<true, false>(d, dv, stats),
            (false, true) => self.recover_sides::<false, true>(d, dv, stats),
            (false, false) => {}
        }
        if self.any_e {
            // dv + EQ_REG dy = -(v - lb); the free multiplier does not limit the step.
            for i in 0..M {
                self.dy[i] = -self.on_e[i] * (self.r_e[i] + dv[i]) * INV_EQ_REG;
            }
        }
    }

    #[inline(always)]
    fn recover_sides<const L: bool, const U: bool>(
        &mut self,
        d: &IneqDuals<M>,
        dv: &[f64; M],
        stats: &mut StepStats,
    ) {
        // The step to the boundary is `1 / max rate` with `rate = -dv / v` (positive for a
        // decreasing entry): multiplications by the stored inverses, and independent maxima.
        // An absent side in a present block has rate `-0 * inf = NaN`, which never wins
        // `rate > acc`.
        let mut rate = [0.0_f64; 4];
        let (mut c1, mut c2) = (0.0, 0.0);
        let up = |acc: &mut f64, r: f64| {
            if r > *acc {
                *acc = r;
            }
        };
        for i in 0..M {
            if L {
                let ds = self.on_l[i] * dv[i] + self.r_l[i];
                let dlam = -(self.rc_l[i] + d.lam_l[i] * ds) * self.inv_s_l[i];
                self.ds_l[i] = ds;
                self.dlam_l[i] = dlam;
                up(&mut rate[0], -ds * self.inv_s_l[i]);
                up(&mut rate[2], -dlam * self.inv_lam_l[i]);
                c1 += d.s_l[i] * dlam + d.lam_l[i] * ds;
                c2 += ds * dlam;
            }
            if U {
                let ds = self.r_u[i] - self.on_u[i] * dv[i];
                let dlam = -(self.rc_u[i] + d.lam_u[i] * ds) * self.inv_s_u[i];
                self.ds_u[i] = ds;
                self.dlam_u[i] = dlam;
                up(&mut rate[1], -ds * self.inv_s_u[i]);
                up(&mut rate[3], -dlam * self.inv_lam_u[i]);
                c1 += d.s_u[i] * dlam + d.lam_u[i] * ds;
                c2 += ds * dlam;
            }
        }
        let r = max_acc(max_acc(rate[0], rate[1]), max_acc(rate[2], rate[3]));
        if r * stats.alpha_max > 1.0 {
            stats.alpha_max = 1.0 / r;
        }
        stats.c1 += c1;
        stats.c2 += c2;
    }

    /// Takes the step.
    pub(crate) fn update(&self, d: &mut IneqDuals<M>, alpha: f64) {
        if self.any_l {
            for i in 0..M {
                d.s_l[i] += alpha * self.ds_l[i];
                d.lam_l[i] += alpha * self.dlam_l[i];
            }
        }
        if self.any_u {
            for i in 0..M {
                d.s_u[i] += alpha * self.ds_u[i];
                d.lam_u[i] += alpha * self.dlam_u[i];
            }
        }
        if self.any_e {
            for i in 0..M {
                d.y[i] += alpha * self.dy[i];
            }
        }
    }

    /// `sum lam_l lb - lam_u ub - (lam_l - lam_u)' offset`: this block's part of the value of a
    /// Farkas certificate (`offset` is a constant part of `v`, such as `C_0 x_0`).
    pub(crate) fn farkas_value(&self, d: &IneqDuals<M>, offset: &[f64; M]) -> f64 {
        let mut acc = 0.0;
        for i in 0..M {
            acc += (d.lam_l[i] + d.y[i]) * (self.lb[i] - offset[i])
                - d.lam_u[i] * (self.ub[i] - offset[i]);
        }
        acc
    }

    /// Largest violation of the recession cone by the direction `dv` (scaled by `1 / scale`):
    /// `max(-dv / scale)` over lower, `max(dv / scale)` over upper sides and `|dv| / scale` over
    /// equality rows.
    pub(crate) fn recession_violation(&self, dv: &[f64; M], inv_scale: f64) -> f64 {
        let mut worst: f64 = 0.0;
        for i in 0..M {
            let t = dv[i] * inv_scale;
            worst = worst
                .max(-t * self.on_l[i])
                .max(t * self.on_u[i])
                .max(t.abs() * self.on_e[i]);
        }
        worst
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warm_slacks_are_the_distances_to_the_bounds_also_for_a_violated_side() {
        let mut work = IneqWork::<3>::new();
        let (lb, ub) = ([0.0, 0.0, f64::NEG_INFINITY], [1.0, 1.0, 2.0]);
        assert!(work.setup(&lb, &ub, true).is_ok());
        let mut d = IneqDuals::<3>::new();
        d.lam_l = [1e2, f64::NAN, 0.0];
        d.lam_u = [0.0, 3.0, 5.0];
        // row 0 inside, row 1 violating its lower bound by 0.25, row 2 violating its upper
        // bound (the only side) by 0.5
        work.init_warm(&mut d, &[0.25, -0.25, 2.5], 1e-10);
        assert_eq!(
            d.s_l,
            [0.25, 0.25, 1.0],
            "lower slacks (row 2 has no lower side)"
        );
        assert_eq!(d.s_u, [0.75, 1.25, 0.5], "upper slacks");
        assert_eq!(
            d.lam_l,
            [1e2, 1e-10, 0.0],
            "a NaN multiplier becomes the floor"
        );
        assert_eq!(d.lam_u, [1e-10, 3.0, 5.0], "multipliers floored");
        // a value on the bound gets the floor
        work.init_warm(&mut d, &[0.0, 1.0, 2.0], 1e-10);
        assert_eq!((d.s_l[0], d.s_u[1], d.s_u[2]), (1e-10, 1e-10, 1e-10));
    }
}
