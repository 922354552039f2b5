//! Reference solve of an [`OcpQp`] with Clarabel (feature `std`): the oracle of the tests and
//! the comparison point of the benchmarks. Never on the embedded path.
//!
//! The QP is written as one sparse problem in `z = [u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N]`
//! (`x_0` is data): `min 1/2 z' P z + c' z` with the dynamics and every `lower == upper` bound as
//! equalities (`ZeroCone`) and each present side of the other bounds as one row of a
//! `NonnegativeCone`. Absent (infinite) sides produce no row.
#![allow(non_snake_case)]
#![allow(clippy::needless_range_loop)]

use std::vec::Vec;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

use crate::qp::{
    IneqDuals, OcpQp, QpBackend, QpInfo, QpIterate, QpResiduals, QpSettings, QpSettingsError,
    QpStatus, WarmStart,
};

/// Result of [`solve_reference`].
#[derive(Clone, Debug)]
pub struct ReferenceSolution<const N: usize, const NX: usize, const NU: usize> {
    /// Clarabel's status mapped onto [`QpStatus`] (`AlmostSolved` counts as `Solved`, see
    /// [`ReferenceSolution::clarabel_status`]).
    pub status: QpStatus,
    /// Clarabel's own status.
    pub clarabel_status: SolverStatus,
    /// States `x_0..x_{N-1}` (`x[0] = x0`).
    pub x: [[f64; NX]; N],
    /// Terminal state.
    pub x_n: [f64; NX],
    /// Inputs.
    pub u: [[f64; NU]; N],
    /// Dynamics multipliers in the sign convention of [`crate::qp::QpIterate::pi`].
    pub pi: [[f64; NX]; N],
    /// Objective of the OCP-QP at the solution (including the constant terms in `x_0`).
    pub objective: f64,
    /// Clarabel iterations.
    pub iterations: u32,
    /// Clarabel's solve time in seconds.
    pub solve_time: f64,
}

/// Tolerances passed to Clarabel by [`solve_reference`] (gap and feasibility, absolute and
/// relative).
pub const REFERENCE_TOL: f64 = 1e-10;

/// The inequality block a bounded row belongs to, and its index there.
#[derive(Clone, Copy, Debug)]
enum Slot {
    /// `u_bounds[k][i]`.
    U(usize, usize),
    /// `x_bounds[k][i]`.
    X(usize, usize),
    /// `g[k][i]`.
    G(usize, usize),
    /// `x_n_bounds[i]`.
    Xn(usize),
    /// `g_n[i]`.
    Gn(usize),
}

/// Which side of a bounded row a Clarabel row is.
#[derive(Clone, Copy, Debug)]
enum Side {
    Lower,
    Upper,
    Equal,
}

/// One linear row `sum v_j z_j + offset` with its bounds (`slot` is `None` for the dynamics).
struct Row {
    entries: Vec<(usize, f64)>,
    offset: f64,
    lb: f64,
    ub: f64,
    slot: Option<Slot>,
}

/// Solves `qp` with Clarabel (tolerances [`REFERENCE_TOL`], at most 500 iterations).
///
/// Non-finite data gives [`QpStatus::NonFiniteData`] and an empty bound pair
/// [`QpStatus::PrimalInfeasible`] without calling Clarabel; a Clarabel setup error gives
/// [`QpStatus::NumericalError`].
#[must_use]
pub fn solve_reference<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    qp: &OcpQp<N, NX, NU, NG, NGN>,
) -> ReferenceSolution<N, NX, NU> {
    solve_reference_with_tol(qp, REFERENCE_TOL)
}

/// [`solve_reference`] with Clarabel's gap and feasibility tolerances set to `tol` (for timing
/// comparisons at the tolerance of the embedded solver).
#[must_use]
pub fn solve_reference_with_tol<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    qp: &OcpQp<N, NX, NU, NG, NGN>,
    tol: f64,
) -> ReferenceSolution<N, NX, NU> {
    solve_clarabel(qp, tol, tol, 500, None)
}

/// The Clarabel solve behind [`solve_reference_with_tol`]; with `duals`, the inequality
/// multipliers and slacks of the solution are written into it in the convention of
/// [`IneqDuals`] (absent sides: multiplier 0, slack 1).
fn solve_clarabel<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    qp: &OcpQp<N, NX, NU, NG, NGN>,
    tol_feas: f64,
    tol_gap: f64,
    max_iter: u32,
    duals: Option<&mut QpIterate<N, NX, NU, NG, NGN>>,
) -> ReferenceSolution<N, NX, NU> {
    let mut out = ReferenceSolution {
        status: QpStatus::Unsolved,
        clarabel_status: SolverStatus::Unsolved,
        x: [[0.0; NX]; N],
        x_n: [0.0; NX],
        u: [[0.0; NU]; N],
        pi: [[0.0; NX]; N],
        objective: f64::NAN,
        iterations: 0,
        solve_time: 0.0,
    };
    if let Some(x0) = out.x.first_mut() {
        *x0 = qp.x0;
    }
    if let Err(status) = qp.check_finite() {
        out.status = status;
        return out;
    }
    let block = NU + NX;
    let n = N * block;
    let iu = |k: usize| k * block;
    // x_k for k >= 1 sits after u_{k-1}.
    let ix = |k: usize| (k - 1) * block + NU;

    // Objective: upper triangle of P, and c.
    let (mut pi_, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
    let mut push_p = |i: usize, j: usize, v: f64| {
        if v != 0.0 && i <= j {
            pi_.push(i);
            pj.push(j);
            pv.push(v);
        }
    };
    let mut c = std::vec![0.0; n];
    for k in 0..N {
        let st = &qp.stages[k];
        for a in 0..NU {
            for b in 0..NU {
                push_p(iu(k) + a, iu(k) + b, st.R[a][b]);
            }
            c[iu(k) + a] += st.r[a];
        }
        if k == 0 {
            for a in 0..NU {
                for b in 0..NX {
                    c[iu(0) + a] += st.S[a][b] * qp.x0[b];
                }
            }
        } else {
            for a in 0..NX {
                for b in 0..NX {
                    push_p(ix(k) + a, ix(k) + b, st.Q[a][b]);
                }
                c[ix(k) + a] += st.q[a];
            }
            for a in 0..NU {
                for b in 0..NX {
                    push_p(ix(k) + b, iu(k) + a, st.S[a][b]);
                }
            }
        }
    }
    for a in 0..NX {
        for b in 0..NX {
            push_p(ix(N) + a, ix(N) + b, qp.terminal.Q[a][b]);
        }
        c[ix(N) + a] += qp.terminal.q[a];
    }
    let P = CscMatrix::new_from_triplets(n, n, pi_, pj, pv);

    // Constraint rows.
    let mut eq: Vec<Row> = Vec::new();
    let mut ineq: Vec<Row> = Vec::new();
    for k in 0..N {
        let st = &qp.stages[k];
        // x_{k+1} - A x_k - B u_k = b_k (+ A_0 x_0 for k = 0).
        for i in 0..NX {
            let mut entries = std::vec![(ix(k + 1) + i, 1.0)];
            let mut rhs = st.b[i];
            for j in 0..NX {
                if k == 0 {
                    rhs += st.A[i][j] * qp.x0[j];
                } else {
                    entries.push((ix(k) + j, -st.A[i][j]));
                }
            }
            for j in 0..NU {
                entries.push((iu(k) + j, -st.B[i][j]));
            }
            eq.push(Row {
                entries,
                offset: 0.0,
                lb: rhs,
                ub: rhs,
                slot: None,
            });
        }
    }
    let mut bounded: Vec<Row> = Vec::new();
    for k in 0..N {
        let st = &qp.stages[k];
        for i in 0..NU {
            bounded.push(Row {
                entries: std::vec![(iu(k) + i, 1.0)],
                offset: 0.0,
                lb: st.u_lb[i],
                ub: st.u_ub[i],
                slot: Some(Slot::U(k, i)),
            });
        }
        if k > 0 {
            for i in 0..NX {
                bounded.push(Row {
                    entries: std::vec![(ix(k) + i, 1.0)],
                    offset: 0.0,
                    lb: st.x_lb[i],
                    ub: st.x_ub[i],
                    slot: Some(Slot::X(k, i)),
                });
            }
        }
        for i in 0..NG {
            let mut entries = Vec::new();
            let mut offset = 0.0;
            for j in 0..NX {
                if k == 0 {
                    offset += st.C[i][j] * qp.x0[j];
                } else {
                    entries.push((ix(k) + j, st.C[i][j]));
                }
            }
            for j in 0..NU {
                entries.push((iu(k) + j, st.D[i][j]));
            }
            bounded.push(Row {
                entries,
                offset,
                lb: st.g_lb[i],
                ub: st.g_ub[i],
                slot: Some(Slot::G(k, i)),
            });
        }
    }
    let t = &qp.terminal;
    for i in 0..NX {
        bounded.push(Row {
            entries: std::vec![(ix(N) + i, 1.0)],
            offset: 0.0,
            lb: t.x_lb[i],
            ub: t.x_ub[i],
            slot: Some(Slot::Xn(i)),
        });
    }
    for i in 0..NGN {
        bounded.push(Row {
            entries: (0..NX).map(|j| (ix(N) + j, t.C[i][j])).collect(),
            offset: 0.0,
            lb: t.g_lb[i],
            ub: t.g_ub[i],
            slot: Some(Slot::Gn(i)),
        });
    }
    for row in bounded {
        if row.lb > row.ub || row.lb == f64::INFINITY || row.ub == f64::NEG_INFINITY {
            out.status = QpStatus::PrimalInfeasible;
            return out;
        }
        if row.lb == row.ub {
            eq.push(row);
        } else {
            ineq.push(row);
        }
    }

    // A z + s = b: equalities (s = 0), then upper sides (row z + s = ub - offset) and lower
    // sides (-row z + s = offset - lb).
    let (mut ai, mut aj, mut av, mut rhs) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    // The bounded row and side behind each Clarabel row (`None`: dynamics).
    let mut sides: Vec<Option<(Slot, Side)>> = Vec::new();
    let mut m = 0;
    for row in &eq {
        for &(j, v) in &row.entries {
            ai.push(m);
            aj.push(j);
            av.push(v);
        }
        rhs.push(row.lb - row.offset);
        sides.push(row.slot.map(|s| (s, Side::Equal)));
        m += 1;
    }
    let n_eq = m;
    for row in &ineq {
        if row.ub < f64::INFINITY {
            for &(j, v) in &row.entries {
                ai.push(m);
                aj.push(j);
                av.push(v);
            }
            rhs.push(row.ub - row.offset);
            sides.push(row.slot.map(|s| (s, Side::Upper)));
            m += 1;
        }
        if row.lb > f64::NEG_INFINITY {
            for &(j, v) in &row.entries {
                ai.push(m);
                aj.push(j);
                av.push(-v);
            }
            rhs.push(row.offset - row.lb);
            sides.push(row.slot.map(|s| (s, Side::Lower)));
            m += 1;
        }
    }
    let A = CscMatrix::new_from_triplets(m, n, ai, aj, av);
    let mut cones = Vec::new();
    if n_eq > 0 {
        cones.push(SupportedConeT::ZeroConeT(n_eq));
    }
    if m > n_eq {
        cones.push(SupportedConeT::NonnegativeConeT(m - n_eq));
    }
    let settings = DefaultSettings::<f64> {
        verbose: false,
        max_iter,
        tol_gap_abs: tol_gap,
        tol_gap_rel: tol_gap,
        tol_feas,
        tol_ktratio: 1e-8,
        ..DefaultSettings::default()
    };
    let Ok(mut solver) = DefaultSolver::new(&P, &c, &A, &rhs, &cones, settings) else {
        out.status = QpStatus::NumericalError;
        return out;
    };
    solver.solve();
    let sol = &solver.solution;
    out.clarabel_status = sol.status;
    out.iterations = sol.iterations;
    out.solve_time = sol.solve_time;
    out.status = match sol.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => QpStatus::Solved,
        SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
            QpStatus::PrimalInfeasible
        }
        SolverStatus::DualInfeasible | SolverStatus::AlmostDualInfeasible => {
            QpStatus::DualInfeasible
        }
        SolverStatus::MaxIterations | SolverStatus::MaxTime => QpStatus::MaxIterations,
        _ => QpStatus::NumericalError,
    };
    for k in 0..N {
        for a in 0..NU {
            out.u[k][a] = sol.x[iu(k) + a];
        }
        for a in 0..NX {
            let v = sol.x[ix(k + 1) + a];
            if k + 1 < N {
                out.x[k + 1][a] = v;
            } else {
                out.x_n[a] = v;
            }
            // Dynamics row k * NX + a: Clarabel's dual z enters as + A' z, ours as - E' pi.
            out.pi[k][a] = -sol.z[k * NX + a];
        }
    }
    out.objective = qp.objective(&out.x, &out.x_n, &out.u);
    if let Some(it) = duals {
        write_duals(it, &out, &sides, &sol.z, &sol.s);
    }
    out
}

/// Writes the primal solution and every multiplier of a Clarabel solution into `it`.
fn write_duals<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    it: &mut QpIterate<N, NX, NU, NG, NGN>,
    out: &ReferenceSolution<N, NX, NU>,
    sides: &[Option<(Slot, Side)>],
    z: &[f64],
    s: &[f64],
) {
    *it = QpIterate::new();
    it.x = out.x;
    it.x_n = out.x_n;
    it.u = out.u;
    it.pi = out.pi;
    for ((row, &z), &s) in sides.iter().zip(z).zip(s) {
        let Some((slot, side)) = *row else {
            continue;
        };
        match slot {
            Slot::U(k, i) => set_dual(&mut it.u_bounds[k], i, side, z, s),
            Slot::X(k, i) => set_dual(&mut it.x_bounds[k], i, side, z, s),
            Slot::G(k, i) => set_dual(&mut it.g[k], i, side, z, s),
            Slot::Xn(i) => set_dual(&mut it.x_n_bounds, i, side, z, s),
            Slot::Gn(i) => set_dual(&mut it.g_n, i, side, z, s),
        }
    }
}

/// One row's multiplier and slack. Clarabel's `P z + c + A' y = 0` with an upper row
/// `v + s = ub` and a lower row `-v + s = -lb` gives `lam_u = y`, `lam_l = y`; an equality row
/// `v = lb` enters `+ y v` where [`IneqDuals`] has `- y v`.
fn set_dual<const M: usize>(d: &mut IneqDuals<M>, i: usize, side: Side, z: f64, s: f64) {
    match side {
        Side::Upper => {
            d.lam_u[i] = z;
            d.s_u[i] = s;
        }
        Side::Lower => {
            d.lam_l[i] = z;
            d.s_l[i] = s;
        }
        Side::Equal => d.y[i] = -z,
    }
}

/// The SQP's QP subproblems solved by Clarabel: a [`QpBackend`] for
/// `Sqp<P, N, NX, NU, NG, NGN, ClarabelQp<N, NX, NU, NG, NGN>>`, the comparison point of the
/// benchmarks for the Riccati interior point. Clarabel has no warm start, so every solve is
/// cold; it allocates, so it never enters the embedded build.
///
/// The tolerances: Clarabel's feasibility tolerance is the smallest of
/// [`QpSettings::tol_stat`], [`QpSettings::tol_eq`] and [`QpSettings::tol_ineq`], its gap
/// tolerances (absolute and relative) [`QpSettings::tol_comp`]; [`QpSettings::max_iter`] is its
/// iteration limit. Its [`QpInfo`] carries status, iterations and objective; the residual
/// fields stay zero (Clarabel measures its residuals on its own scaled problem, not ours).
#[derive(Clone, Debug)]
pub struct ClarabelQp<
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
> {
    settings: QpSettings,
    iterate: QpIterate<N, NX, NU, NG, NGN>,
    info: QpInfo,
}

impl<const N: usize, const NX: usize, const NU: usize, const NG: usize, const NGN: usize>
    QpBackend<N, NX, NU, NG, NGN> for ClarabelQp<N, NX, NU, NG, NGN>
{
    fn new(settings: QpSettings) -> Result<Self, QpSettingsError> {
        settings.validate()?;
        Ok(Self {
            settings,
            iterate: QpIterate::new(),
            info: QpInfo::default(),
        })
    }

    fn set_settings(&mut self, settings: QpSettings) -> Result<(), QpSettingsError> {
        settings.validate()?;
        self.settings = settings;
        Ok(())
    }

    fn settings(&self) -> &QpSettings {
        &self.settings
    }

    fn solve(&mut self, qp: &OcpQp<N, NX, NU, NG, NGN>, _start: WarmStart) -> QpStatus {
        let set = &self.settings;
        let tol_feas = set.tol_stat.min(set.tol_eq).min(set.tol_ineq);
        let mut iterate = QpIterate::new();
        let sol = solve_clarabel(qp, tol_feas, set.tol_comp, set.max_iter, Some(&mut iterate));
        self.iterate = iterate;
        self.info = QpInfo {
            status: sol.status,
            iterations: sol.iterations,
            objective: sol.objective,
            residuals: QpResiduals::default(),
            regularisation: 0.0,
        };
        sol.status
    }

    fn iterate(&self) -> &QpIterate<N, NX, NU, NG, NGN> {
        &self.iterate
    }

    fn iterate_mut(&mut self) -> &mut QpIterate<N, NX, NU, NG, NGN> {
        &mut self.iterate
    }

    fn info(&self) -> &QpInfo {
        &self.info
    }
}
