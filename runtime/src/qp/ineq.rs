//! One block of `M` two-sided inequalities `lb <= v <= ub` of the interior-point method.
//!
//! Each side is written with a slack, `v - lb - s_l = 0`, `ub - v - s_u = 0`, `s, lam >= 0`.
//! An absent side (infinite bound) has mask 0, slack 1 and multiplier 0, which makes every
//! formula below branch-free: its residual, weight, step and complementarity are all zero.

/// Multipliers and slacks of a block of `M` inequalities `lb <= v <= ub`.
///
/// `lam_l` belongs to `v >= lb`, `lam_u` to `v <= ub`; both are `>= 0`, and `lam_u - lam_l` is the
/// signed multiplier of the row in the Lagrangian `f + (lam_u - lam_l)' v + ...`. The slacks are
/// `s_l ~ v - lb` and `s_u ~ ub - v`. Absent sides have `lam = 0` and `s = 1`.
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
        }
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
    /// Newton gradient terms (see [`IneqWork::newton_rhs`]).
    pub gm: [f64; M],
}

/// `lower > upper`, `lower = +inf` or `upper = -inf`: the block has no feasible point.
pub(crate) struct EmptyBox;

impl<const M: usize> IneqWork<M> {
    pub(crate) const fn new() -> Self {
        Self {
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
            gm: [0.0; M],
        }
    }

    /// Reads the bounds; `enabled = false` switches the whole block off. Returns the number of
    /// present sides.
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
            let has_l = enabled && l > f64::NEG_INFINITY;
            let has_u = enabled && u < f64::INFINITY;
            self.on_l[i] = if has_l { 1.0 } else { 0.0 };
            self.on_u[i] = if has_u { 1.0 } else { 0.0 };
            self.lb[i] = if has_l { l } else { 0.0 };
            self.ub[i] = if has_u { u } else { 0.0 };
            count += usize::from(has_l) + usize::from(has_u);
        }
        Ok(count)
    }

    /// Cold slacks and multipliers at the constraint values `v`.
    pub(crate) fn init_cold(&self, d: &mut IneqDuals<M>, v: &[f64; M], slack_min: f64, mu0: f64) {
        for i in 0..M {
            let sl = (v[i] - self.lb[i]).max(slack_min);
            let su = (self.ub[i] - v[i]).max(slack_min);
            d.s_l[i] = self.on_l[i] * sl + (1.0 - self.on_l[i]);
            d.s_u[i] = self.on_u[i] * su + (1.0 - self.on_u[i]);
            d.lam_l[i] = self.on_l[i] * mu0 / d.s_l[i];
            d.lam_u[i] = self.on_u[i] * mu0 / d.s_u[i];
        }
    }

    /// Warm slacks from the values `v` and the given multipliers, both floored.
    pub(crate) fn init_warm(&self, d: &mut IneqDuals<M>, v: &[f64; M], floor: f64) {
        for i in 0..M {
            let sl = (v[i] - self.lb[i]).max(floor);
            let su = (self.ub[i] - v[i]).max(floor);
            d.s_l[i] = self.on_l[i] * sl + (1.0 - self.on_l[i]);
            d.s_u[i] = self.on_u[i] * su + (1.0 - self.on_u[i]);
            // `max` also replaces a NaN multiplier by the floor.
            d.lam_l[i] = self.on_l[i] * d.lam_l[i].max(floor);
            d.lam_u[i] = self.on_u[i] * d.lam_u[i].max(floor);
        }
    }

    /// Residuals at the values `v`. Returns `(max |r|, sum s lam, max lam)`.
    pub(crate) fn residuals(&mut self, d: &IneqDuals<M>, v: &[f64; M]) -> (f64, f64, f64) {
        let mut rmax: f64 = 0.0;
        let mut comp = 0.0;
        let mut lmax: f64 = 0.0;
        for i in 0..M {
            self.r_l[i] = self.on_l[i] * (v[i] - self.lb[i] - d.s_l[i]);
            self.r_u[i] = self.on_u[i] * (self.ub[i] - v[i] - d.s_u[i]);
            rmax = rmax.max(self.r_l[i].abs()).max(self.r_u[i].abs());
            comp += d.s_l[i] * d.lam_l[i] + d.s_u[i] * d.lam_u[i];
            lmax = lmax.max(d.lam_l[i]).max(d.lam_u[i]);
        }
        (rmax, comp, lmax)
    }

    /// Newton weights `lam / s` of both sides.
    pub(crate) fn weights(&mut self, d: &IneqDuals<M>) {
        for i in 0..M {
            self.w[i] = d.lam_l[i] / d.s_l[i] + d.lam_u[i] / d.s_u[i];
        }
    }

    /// Complementarity right-hand side of the affine (predictor) step: `rc = s lam`.
    pub(crate) fn rc_predictor(&mut self, d: &IneqDuals<M>) {
        for i in 0..M {
            self.rc_l[i] = d.s_l[i] * d.lam_l[i];
            self.rc_u[i] = d.s_u[i] * d.lam_u[i];
        }
    }

    /// Complementarity right-hand side of the corrector: `rc = s lam + ds_aff dlam_aff - sigma mu`,
    /// with the affine step still stored in `ds`, `dlam`.
    pub(crate) fn rc_corrector(&mut self, d: &IneqDuals<M>, sigma_mu: f64) {
        for i in 0..M {
            self.rc_l[i] =
                d.s_l[i] * d.lam_l[i] + self.ds_l[i] * self.dlam_l[i] - self.on_l[i] * sigma_mu;
            self.rc_u[i] =
                d.s_u[i] * d.lam_u[i] + self.ds_u[i] * self.dlam_u[i] - self.on_u[i] * sigma_mu;
        }
    }

    /// Gradient terms of the reduced Newton system:
    /// `gm = (rc_l + lam_l r_l) / s_l - (rc_u + lam_u r_u) / s_u`.
    pub(crate) fn newton_rhs(&mut self, d: &IneqDuals<M>) {
        for i in 0..M {
            self.gm[i] = (self.rc_l[i] + d.lam_l[i] * self.r_l[i]) / d.s_l[i]
                - (self.rc_u[i] + d.lam_u[i] * self.r_u[i]) / d.s_u[i];
        }
    }

    /// Slack and multiplier steps from the step `dv` of the constraint values.
    pub(crate) fn recover(&mut self, d: &IneqDuals<M>, dv: &[f64; M]) {
        for i in 0..M {
            self.ds_l[i] = self.on_l[i] * dv[i] + self.r_l[i];
            self.ds_u[i] = self.r_u[i] - self.on_u[i] * dv[i];
            self.dlam_l[i] = -(self.rc_l[i] + d.lam_l[i] * self.ds_l[i]) / d.s_l[i];
            self.dlam_u[i] = -(self.rc_u[i] + d.lam_u[i] * self.ds_u[i]) / d.s_u[i];
        }
    }

    /// Largest `alpha <= alpha_max` keeping slacks and multipliers non-negative.
    pub(crate) fn max_step(&self, d: &IneqDuals<M>, mut alpha: f64) -> f64 {
        let limit = |alpha: f64, v: f64, dv: f64| {
            if dv < 0.0 && -v > alpha * dv {
                -v / dv
            } else {
                alpha
            }
        };
        for i in 0..M {
            alpha = limit(alpha, d.s_l[i], self.ds_l[i]);
            alpha = limit(alpha, d.s_u[i], self.ds_u[i]);
            alpha = limit(alpha, d.lam_l[i], self.dlam_l[i]);
            alpha = limit(alpha, d.lam_u[i], self.dlam_u[i]);
        }
        alpha
    }

    /// `sum (s + alpha ds)(lam + alpha dlam)` over present sides.
    pub(crate) fn comp_after(&self, d: &IneqDuals<M>, alpha: f64) -> f64 {
        let mut acc = 0.0;
        for i in 0..M {
            acc += (d.s_l[i] + alpha * self.ds_l[i]) * (d.lam_l[i] + alpha * self.dlam_l[i]);
            acc += (d.s_u[i] + alpha * self.ds_u[i]) * (d.lam_u[i] + alpha * self.dlam_u[i]);
        }
        acc
    }

    /// Takes the step.
    pub(crate) fn update(&self, d: &mut IneqDuals<M>, alpha: f64) {
        for i in 0..M {
            d.s_l[i] += alpha * self.ds_l[i];
            d.s_u[i] += alpha * self.ds_u[i];
            d.lam_l[i] += alpha * self.dlam_l[i];
            d.lam_u[i] += alpha * self.dlam_u[i];
        }
    }

    /// `sum lam_l lb - lam_u ub - (lam_l - lam_u)' offset`: this block's part of the value of a
    /// Farkas certificate (`offset` is a constant part of `v`, such as `C_0 x_0`).
    pub(crate) fn farkas_value(&self, d: &IneqDuals<M>, offset: &[f64; M]) -> f64 {
        let mut acc = 0.0;
        for i in 0..M {
            acc += d.lam_l[i] * (self.lb[i] - offset[i]) - d.lam_u[i] * (self.ub[i] - offset[i]);
        }
        acc
    }

    /// Largest violation of the recession cone by the direction `dv` (scaled by `1 / scale`):
    /// `max(-dv / scale)` over lower and `max(dv / scale)` over upper sides.
    pub(crate) fn recession_violation(&self, dv: &[f64; M], inv_scale: f64) -> f64 {
        let mut worst: f64 = 0.0;
        for i in 0..M {
            let t = dv[i] * inv_scale;
            worst = worst.max(-t * self.on_l[i]).max(t * self.on_u[i]);
        }
        worst
    }
}
