//! Random OCP-QP generators shared by the integration tests and the timing example.
#![allow(dead_code, non_snake_case, clippy::needless_range_loop)]

use rand::Rng;
use runtime::qp::OcpQp;

/// How a random QP is shaped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    /// Loose bounds, some absent.
    Plain,
    /// Tight bounds and strong linear terms: many bounds active at the solution.
    ManyActive,
    /// Duplicated rows and `lower == upper` rows.
    Degenerate,
    /// Only one-sided bounds.
    OneSided,
}

fn uniform<R: Rng>(rng: &mut R, lo: f64, hi: f64) -> f64 {
    rng.random_range(lo..hi)
}

/// A random symmetric positive-definite matrix of size `n` (`L L' / n + eps I`), dense row-major.
fn spd<R: Rng>(rng: &mut R, n: usize, eps: f64) -> Vec<Vec<f64>> {
    let l: Vec<Vec<f64>> = (0..n)
        .map(|_| (0..n).map(|_| uniform(rng, -1.0, 1.0)).collect())
        .collect();
    let mut h = vec![vec![0.0; n]; n];
    for i in 0..n {
        for j in 0..n {
            let mut acc = 0.0;
            for k in 0..n {
                acc += l[i][k] * l[j][k];
            }
            h[i][j] = acc / n as f64 + if i == j { eps } else { 0.0 };
        }
    }
    h
}

/// Bounds around a feasible value `v`: widths in `[0, width)`, each side absent with
/// probability `p_absent`.
fn bounds_around<R: Rng>(
    rng: &mut R,
    v: f64,
    width: f64,
    p_absent: f64,
    one_sided: bool,
) -> (f64, f64) {
    let mut lb = v - width * uniform(rng, 0.0, 1.0);
    let mut ub = v + width * uniform(rng, 0.0, 1.0);
    if one_sided {
        if rng.random_bool(0.5) {
            lb = f64::NEG_INFINITY;
        } else {
            ub = f64::INFINITY;
        }
    }
    if rng.random_bool(p_absent) {
        lb = f64::NEG_INFINITY;
    }
    if rng.random_bool(p_absent) {
        ub = f64::INFINITY;
    }
    (lb, ub)
}

/// A random feasible OCP-QP with a strictly convex objective, plus the feasible trajectory it
/// was built around.
pub fn random_qp<
    R: Rng,
    const N: usize,
    const NX: usize,
    const NU: usize,
    const NG: usize,
    const NGN: usize,
>(
    rng: &mut R,
    shape: Shape,
) -> OcpQp<N, NX, NU, NG, NGN> {
    let mut qp = OcpQp::<N, NX, NU, NG, NGN>::new();
    let (width, grad, p_absent) = match shape {
        Shape::Plain => (1.0, 1.0, 0.3),
        Shape::ManyActive => (0.1, 10.0, 0.1),
        Shape::Degenerate => (0.3, 3.0, 0.2),
        Shape::OneSided => (0.2, 5.0, 0.2),
    };
    let one_sided = shape == Shape::OneSided;
    for i in 0..NX {
        qp.x0[i] = uniform(rng, -1.0, 1.0);
    }
    let mut x = qp.x0;
    for k in 0..N {
        let st = &mut qp.stages[k];
        let h = spd(rng, NX + NU, 0.1);
        for i in 0..NX {
            for j in 0..NX {
                st.Q[i][j] = h[i][j];
                st.A[i][j] = if i == j { 1.0 } else { 0.0 } + 0.3 * uniform(rng, -1.0, 1.0);
            }
            for j in 0..NU {
                st.B[i][j] = uniform(rng, -1.0, 1.0);
            }
            st.q[i] = grad * uniform(rng, -1.0, 1.0);
            st.b[i] = 0.1 * uniform(rng, -1.0, 1.0);
        }
        for i in 0..NU {
            for j in 0..NU {
                st.R[i][j] = h[NX + i][NX + j];
            }
            for j in 0..NX {
                st.S[i][j] = h[NX + i][j];
            }
            st.r[i] = grad * uniform(rng, -1.0, 1.0);
        }
        let mut u = [0.0; NU];
        for i in 0..NU {
            u[i] = uniform(rng, -1.0, 1.0);
        }
        for i in 0..NU {
            (st.u_lb[i], st.u_ub[i]) = bounds_around(rng, u[i], width, p_absent, one_sided);
        }
        if k > 0 {
            for i in 0..NX {
                (st.x_lb[i], st.x_ub[i]) =
                    bounds_around(rng, x[i], 3.0 * width, p_absent, one_sided);
            }
        }
        for i in 0..NG {
            let mut v = 0.0;
            for j in 0..NX {
                st.C[i][j] = uniform(rng, -1.0, 1.0);
                v += st.C[i][j] * x[j];
            }
            for j in 0..NU {
                st.D[i][j] = uniform(rng, -1.0, 1.0);
                v += st.D[i][j] * u[j];
            }
            (st.g_lb[i], st.g_ub[i]) = bounds_around(rng, v, width, p_absent, one_sided);
        }
        if shape == Shape::Degenerate {
            // Duplicate row, an equality row, an equality input bound.
            if NG >= 2 {
                st.C[NG - 1] = st.C[0];
                st.D[NG - 1] = st.D[0];
                st.g_lb[NG - 1] = st.g_lb[0];
                st.g_ub[NG - 1] = st.g_ub[0];
            }
            if NG >= 3 && rng.random_bool(0.5) {
                let mut v = 0.0;
                for j in 0..NX {
                    v += st.C[1][j] * x[j];
                }
                for j in 0..NU {
                    v += st.D[1][j] * u[j];
                }
                st.g_lb[1] = v;
                st.g_ub[1] = v;
            }
            if NU >= 2 && rng.random_bool(0.3) {
                st.u_lb[NU - 1] = u[NU - 1];
                st.u_ub[NU - 1] = u[NU - 1];
            }
        }
        let mut xn = st.b;
        for i in 0..NX {
            for j in 0..NX {
                xn[i] += st.A[i][j] * x[j];
            }
            for j in 0..NU {
                xn[i] += st.B[i][j] * u[j];
            }
        }
        x = xn;
    }
    let t = &mut qp.terminal;
    let h = spd(rng, NX, 0.1);
    for i in 0..NX {
        for j in 0..NX {
            t.Q[i][j] = h[i][j];
        }
        t.q[i] = grad * uniform(rng, -1.0, 1.0);
        (t.x_lb[i], t.x_ub[i]) = bounds_around(rng, x[i], 3.0 * width, p_absent, one_sided);
    }
    for i in 0..NGN {
        let mut v = 0.0;
        for j in 0..NX {
            t.C[i][j] = uniform(rng, -1.0, 1.0);
            v += t.C[i][j] * x[j];
        }
        (t.g_lb[i], t.g_ub[i]) = bounds_around(rng, v, width, p_absent, one_sided);
    }
    if shape == Shape::Degenerate && NGN >= 1 && rng.random_bool(0.5) {
        let mut v = 0.0;
        for j in 0..NX {
            v += t.C[0][j] * x[j];
        }
        t.g_lb[0] = v;
        t.g_ub[0] = v;
    }
    qp
}

/// A random dock-shaped QP: N = 40, nx = 3 (px, py, th), nu = 3 (v, w, FoV slack), 9 one-sided
/// general constraints per stage (8 linearised obstacle CBFs and the FoV CBF with its slack),
/// two-sided bounds on v and w, terminal weight diag(100, 100, 50), slack weight 1000.
pub fn dock_qp<R: Rng>(rng: &mut R) -> OcpQp<40, 3, 3, 9, 0> {
    let mut qp = OcpQp::<40, 3, 3, 9, 0>::new();
    let dt = 0.1;
    qp.x0 = [
        uniform(rng, -1.0, 1.0),
        uniform(rng, -1.0, 1.0),
        uniform(rng, -0.5, 0.5),
    ];
    let mut x = qp.x0;
    for k in 0..40 {
        let st = &mut qp.stages[k];
        let th = x[2];
        let v = uniform(rng, -0.1, 0.3);
        let w = uniform(rng, -0.5, 0.5);
        // Linearised unicycle (explicit Euler for the data; the structure is what matters).
        st.A = [
            [1.0, 0.0, -dt * v * th.sin()],
            [0.0, 1.0, dt * v * th.cos()],
            [0.0, 0.0, 1.0],
        ];
        st.B = [
            [dt * th.cos(), 0.0, 0.0],
            [dt * th.sin(), 0.0, 0.0],
            [0.0, dt, 0.0],
        ];
        st.R = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1000.0]];
        st.Q = [[1e-6, 0.0, 0.0], [0.0, 1e-6, 0.0], [0.0, 0.0, 1e-6]];
        st.r = [
            0.1 * uniform(rng, -1.0, 1.0),
            0.1 * uniform(rng, -1.0, 1.0),
            0.0,
        ];
        st.u_lb = [-0.2, -1.0, f64::NEG_INFINITY];
        st.u_ub = [0.4, 1.0, f64::INFINITY];
        let u = [v, w, 0.0];
        for i in 0..9 {
            let mut val = 0.0;
            for j in 0..3 {
                st.C[i][j] = uniform(rng, -1.0, 1.0);
                val += st.C[i][j] * x[j];
            }
            st.D[i] = [uniform(rng, -0.5, 0.5), uniform(rng, -0.5, 0.5), 0.0];
            if i == 8 {
                // FoV: the slack enters with +1.
                st.D[i][2] = 1.0;
            }
            for j in 0..3 {
                val += st.D[i][j] * u[j];
            }
            // One-sided, several active near the feasible trajectory.
            st.g_lb[i] = val - 0.05 * uniform(rng, 0.0, 1.0);
        }
        let mut xn = [0.0; 3];
        for i in 0..3 {
            for j in 0..3 {
                xn[i] += st.A[i][j] * x[j] + st.B[i][j] * u[j];
            }
        }
        x = xn;
    }
    qp.terminal.Q = [[100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 50.0]];
    let goal = [
        x[0] + uniform(rng, -0.3, 0.3),
        x[1] + uniform(rng, -0.3, 0.3),
        x[2] + uniform(rng, -0.2, 0.2),
    ];
    for i in 0..3 {
        qp.terminal.q[i] = -qp.terminal.Q[i][i] * goal[i];
    }
    qp
}
