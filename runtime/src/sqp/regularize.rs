//! Convexification of the small dense stage blocks of the Hessian of the Lagrangian.
//!
//! A block (at most [`MAX_BLOCK`] rows) is tested for `H >= eps I / 2` by a Cholesky
//! factorisation; blocks that pass are left exactly as they are, so the exact Hessian is used
//! wherever it is usable. A block that is positive semidefinite up to `eps / 2` (no curvature
//! in some directions, common when the cost does not weigh the states) is shifted by `eps I`.
//! Only a block with negative curvature is decomposed by cyclic Jacobi rotations
//! `H = V diag(lambda) V'` and rebuilt with the eigenvalues projected (`max(lambda, eps)`) or
//! mirrored (`max(|lambda|, eps)`).

/// Largest block (`NX + NU`) the regularisation handles.
pub const MAX_BLOCK: usize = 16;

/// A dense symmetric block; only the leading `n x n` part is used.
pub type Block = [[f64; MAX_BLOCK]; MAX_BLOCK];

/// Jacobi sweeps at most (convergence is quadratic; small blocks need 5 to 8).
const MAX_SWEEPS: usize = 50;

/// How eigenvalues below the floor are replaced.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EigenFix {
    /// `max(lambda, eps)`.
    Project,
    /// `max(|lambda|, eps)`.
    Mirror,
}

/// `true` if `H - eps I` (leading `n x n` part) has a Cholesky factor with positive pivots.
fn is_at_least(h: &Block, n: usize, eps: f64) -> bool {
    let mut l: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
    for j in 0..n {
        let mut d = h[j][j] - eps;
        for k in 0..j {
            d -= l[j][k] * l[j][k];
        }
        if !d.is_finite() || d <= 0.0 {
            return false;
        }
        let ljj = libm::sqrt(d);
        l[j][j] = ljj;
        for i in (j + 1)..n {
            let mut v = h[i][j];
            for k in 0..j {
                v -= l[i][k] * l[j][k];
            }
            l[i][j] = v / ljj;
        }
    }
    true
}

/// Eigen-decomposition of the symmetric leading `n x n` part of `a` by cyclic Jacobi rotations:
/// on return the diagonal of `a` holds the eigenvalues and the columns of `v` the eigenvectors.
pub fn jacobi_eigen(a: &mut Block, n: usize, v: &mut Block) {
    // The stage sizes get their own copies with constant loop bounds (same arithmetic).
    match n.min(MAX_BLOCK) {
        2 => jacobi_sized::<2>(a, v),
        3 => jacobi_sized::<3>(a, v),
        4 => jacobi_sized::<4>(a, v),
        5 => jacobi_sized::<5>(a, v),
        6 => jacobi_sized::<6>(a, v),
        7 => jacobi_sized::<7>(a, v),
        8 => jacobi_sized::<8>(a, v),
        n => jacobi_body(a, n, v),
    }
}

fn jacobi_sized<const M: usize>(a: &mut Block, v: &mut Block) {
    jacobi_body(a, M, v);
}

#[inline(always)]
fn jacobi_body(a: &mut Block, n: usize, v: &mut Block) {
    for (i, row) in v.iter_mut().enumerate() {
        for (j, e) in row.iter_mut().enumerate() {
            *e = if i == j { 1.0 } else { 0.0 };
        }
    }
    let n = n.min(MAX_BLOCK);
    let mut total = 0.0;
    for row in a.iter().take(n) {
        for e in row.iter().take(n) {
            total += e * e;
        }
    }
    for _ in 0..MAX_SWEEPS {
        let mut off = 0.0;
        for p in 0..n {
            for q in (p + 1)..n {
                off += a[p][q] * a[p][q];
            }
        }
        if off.is_nan() || off <= 1e-24 * total {
            return;
        }
        for p in 0..n {
            for q in (p + 1)..n {
                let apq = a[p][q];
                if apq.abs() <= 1e-300 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * apq);
                let t = if theta >= 0.0 {
                    1.0 / (theta + libm::sqrt(theta * theta + 1.0))
                } else {
                    -1.0 / (-theta + libm::sqrt(theta * theta + 1.0))
                };
                let c = 1.0 / libm::sqrt(t * t + 1.0);
                let s = t * c;
                for k in 0..n {
                    let akp = a[k][p];
                    let akq = a[k][q];
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let apk = a[p][k];
                    let aqk = a[q][k];
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                a[p][q] = 0.0;
                a[q][p] = 0.0;
                for k in 0..n {
                    let vkp = v[k][p];
                    let vkq = v[k][q];
                    v[k][p] = c * vkp - s * vkq;
                    v[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
}

/// Makes the leading `n x n` part of the symmetric `h` satisfy `h >= eps I` (see the module
/// documentation). Returns `true` if the block was changed.
pub fn convexify(h: &mut Block, n: usize, eps: f64, fix: EigenFix) -> bool {
    let n = n.min(MAX_BLOCK);
    if is_at_least(h, n, eps * 0.5) {
        return false;
    }
    // Positive semidefinite up to `eps / 2` (typically a block without curvature in some
    // directions): the shift `+ eps I` gives the same floor as the projection, without the
    // eigen-decomposition.
    if is_at_least(h, n, -eps * 0.5) {
        for (i, row) in h.iter_mut().enumerate().take(n) {
            row[i] += eps;
        }
        return true;
    }
    let mut v: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
    jacobi_eigen(h, n, &mut v);
    let mut lambda = [0.0; MAX_BLOCK];
    for (i, l) in lambda.iter_mut().enumerate().take(n) {
        let e = h[i][i];
        *l = match fix {
            EigenFix::Project => e.max(eps),
            EigenFix::Mirror => e.abs().max(eps),
        };
    }
    for i in 0..n {
        for j in 0..=i {
            let mut acc = 0.0;
            for k in 0..n {
                acc += v[i][k] * lambda[k] * v[j][k];
            }
            h[i][j] = acc;
            h[j][i] = acc;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(rows: &[&[f64]]) -> Block {
        let mut b: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
        for (i, r) in rows.iter().enumerate() {
            for (j, v) in r.iter().enumerate() {
                b[i][j] = *v;
            }
        }
        b
    }

    #[test]
    fn jacobi_reconstructs_and_orders_nothing() {
        let a0 = block(&[
            &[4.0, 1.0, -2.0, 0.5],
            &[1.0, -3.0, 0.0, 1.0],
            &[-2.0, 0.0, 1.0, 2.0],
            &[0.5, 1.0, 2.0, 0.0],
        ]);
        let mut a = a0;
        let mut v: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
        jacobi_eigen(&mut a, 4, &mut v);
        for i in 0..4 {
            for j in 0..4 {
                let mut acc = 0.0;
                for k in 0..4 {
                    acc += v[i][k] * a[k][k] * v[j][k];
                }
                assert!(
                    (acc - a0[i][j]).abs() < 1e-12,
                    "{i} {j}: {acc} vs {}",
                    a0[i][j]
                );
            }
        }
        let trace: f64 = (0..4).map(|i| a[i][i]).sum();
        assert!((trace - 2.0).abs() < 1e-12);
    }

    #[test]
    fn projection_floors_the_spectrum_and_keeps_convex_blocks() {
        let mut h = block(&[&[1.0, 2.0], &[2.0, 1.0]]); // eigenvalues 3 and -1
        assert!(convexify(&mut h, 2, 1e-8, EigenFix::Project));
        // Projected: 3 * vv' with v = (1, 1)/sqrt(2), plus 1e-8 on the other direction.
        assert!((h[0][0] - 1.5).abs() < 1e-7 && (h[0][1] - 1.5).abs() < 1e-7);
        let mut m = block(&[&[1.0, 2.0], &[2.0, 1.0]]);
        assert!(convexify(&mut m, 2, 1e-8, EigenFix::Mirror));
        assert!((m[0][0] - 2.0).abs() < 1e-12 && (m[0][1] - 1.0).abs() < 1e-12);
        let convex = block(&[&[2.0, 0.5], &[0.5, 1.0]]);
        let mut c = convex;
        assert!(!convexify(&mut c, 2, 1e-8, EigenFix::Project));
        assert_eq!(c, convex);
    }
}
