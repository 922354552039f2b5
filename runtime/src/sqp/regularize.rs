//! Convexification of the small dense stage blocks of the Hessian of the Lagrangian.
//!
//! The variables of a block fall into independent groups by the block's sparsity pattern
//! ([`BlockGroups`], computed once from the generated tables): a variable that shares no
//! non-zero with another (a penalised slack, say) is a group of its own. The eigenvalues of
//! the block are those of its groups, so each group is convexified on its own, at a fraction
//! of the cost of the whole block.
//!
//! A group is tested for `H >= eps I / 2` by a Cholesky factorisation; groups that pass are
//! left exactly as they are, so the exact Hessian is used wherever it is usable. A group that
//! is positive semidefinite up to `eps / 2` (no curvature in some directions, common when the
//! cost does not weigh the states) is shifted by `eps I`. Only a group with negative curvature
//! is decomposed by cyclic Jacobi rotations `H = V diag(lambda) V'` and rebuilt with the
//! eigenvalues projected (`max(lambda, eps)`) or mirrored (`max(|lambda|, eps)`). Groups of
//! up to [`SIZED_MAX`] variables run on arrays of their own size.

/// Largest block (`NX + NU`) the regularisation handles.
pub const MAX_BLOCK: usize = 16;

/// Largest group with its own fixed-size code path; larger groups use the `MAX_BLOCK` one.
pub const SIZED_MAX: usize = 8;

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

/// The independent groups of the variables of an `n x n` block: the connected components of
/// the graph whose edges are the block's off-diagonal structural non-zeros.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockGroups {
    /// The variables, group after group, each group in increasing order.
    order: [u8; MAX_BLOCK],
    /// `starts[g]..starts[g + 1]` are group `g`'s entries of `order`.
    starts: [u8; MAX_BLOCK + 1],
    /// Number of groups.
    count: usize,
}

impl BlockGroups {
    /// The groups of an `n x n` block (`n <= MAX_BLOCK`, larger `n` is cut) with the structural
    /// non-zeros `(rows[i], cols[i])`; entries outside the block are ignored.
    #[must_use]
    pub fn from_sparsity(n: usize, rows: &[u16], cols: &[u16]) -> Self {
        let n = n.min(MAX_BLOCK);
        // Label propagation: every variable ends with the smallest index of its component.
        let mut label = [0_usize; MAX_BLOCK];
        for (i, l) in label.iter_mut().enumerate() {
            *l = i;
        }
        let mut changed = true;
        while changed {
            changed = false;
            for (&r, &c) in rows.iter().zip(cols) {
                let (r, c) = (usize::from(r), usize::from(c));
                if r >= n || c >= n {
                    continue;
                }
                let low = label[r].min(label[c]);
                if label[r] != low || label[c] != low {
                    label[r] = low;
                    label[c] = low;
                    changed = true;
                }
            }
        }
        let mut groups = Self {
            order: [0; MAX_BLOCK],
            starts: [0; MAX_BLOCK + 1],
            count: 0,
        };
        let mut filled = 0;
        for root in 0..n {
            if label[root] != root {
                continue;
            }
            for (v, &l) in label.iter().enumerate().take(n) {
                if l == root {
                    groups.order[filled] = v as u8;
                    filled += 1;
                }
            }
            groups.count += 1;
            groups.starts[groups.count] = filled as u8;
        }
        groups
    }

    /// One group holding all `n` variables (a dense block).
    #[must_use]
    pub fn dense(n: usize) -> Self {
        let n = n.min(MAX_BLOCK);
        let mut groups = Self {
            order: [0; MAX_BLOCK],
            starts: [0; MAX_BLOCK + 1],
            count: usize::from(n > 0),
        };
        for (i, o) in groups.order.iter_mut().enumerate().take(n) {
            *o = i as u8;
        }
        groups.starts[1] = n as u8;
        groups
    }

    /// Number of groups.
    #[must_use]
    pub fn len(&self) -> usize {
        self.count
    }

    /// Whether there is no group (an empty block).
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// The variables of group `g` (empty for `g >= len()`).
    #[must_use]
    pub fn group(&self, g: usize) -> &[u8] {
        if g >= self.count {
            return &[];
        }
        &self.order[usize::from(self.starts[g])..usize::from(self.starts[g + 1])]
    }
}

/// `true` if `H - eps I` (leading `n x n` part) has a Cholesky factor with positive pivots.
#[inline(always)]
fn is_at_least<const M: usize>(h: &[[f64; M]; M], n: usize, eps: f64) -> bool {
    let mut l = [[0.0; M]; M];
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
        let inv = 1.0 / ljj;
        for i in (j + 1)..n {
            let mut v = h[i][j];
            for k in 0..j {
                v -= l[i][k] * l[j][k];
            }
            l[i][j] = v * inv;
        }
    }
    true
}

/// Eigen-decomposition of the symmetric leading `n x n` part of `a` by cyclic Jacobi rotations:
/// on return the diagonal of `a` holds the eigenvalues and the columns of `v` the eigenvectors.
#[inline(always)]
pub fn jacobi_eigen<const M: usize>(a: &mut [[f64; M]; M], n: usize, v: &mut [[f64; M]; M]) {
    let n = n.min(M);
    let mut vt = [[0.0; M]; M];
    jacobi_rotations(a, n, &mut vt);
    for (i, row) in v.iter_mut().enumerate().take(n) {
        for (j, e) in row.iter_mut().enumerate().take(n) {
            *e = vt[j][i];
        }
    }
}

/// Rows `p` and `q > p` of `m`.
#[inline(always)]
fn rows_mut<const M: usize>(
    m: &mut [[f64; M]; M],
    p: usize,
    q: usize,
) -> (&mut [f64; M], &mut [f64; M]) {
    let (head, tail) = m.split_at_mut(q);
    (&mut head[p], &mut tail[0])
}

/// `(x, y) <- (c x - s y, s x + c y)` entry by entry over the first `n` entries of two rows.
#[inline(always)]
fn rotate<const M: usize>(x: &mut [f64; M], y: &mut [f64; M], n: usize, c: f64, s: f64) {
    for (xk, yk) in x.iter_mut().zip(y.iter_mut()).take(n) {
        let (a, b) = (*xk, *yk);
        *xk = c * a - s * b;
        *yk = s * a + c * b;
    }
}

/// [`jacobi_eigen`] with the eigenvectors in the rows of `vt` (`n <= M`; the leading part of `a`
/// must be exactly symmetric, and stays so): the rotations of the eigenvectors, like those of
/// the rows of `a`, are then on whole rows, which the compiler vectorises, and each entry sees
/// the same operations as in the column form.
#[inline(always)]
fn jacobi_rotations<const M: usize>(a: &mut [[f64; M]; M], n: usize, vt: &mut [[f64; M]; M]) {
    for (i, row) in vt.iter_mut().enumerate().take(n) {
        for (j, e) in row.iter_mut().enumerate().take(n) {
            *e = if i == j { 1.0 } else { 0.0 };
        }
    }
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
                // Columns p and q, then rows p and q (which read the new columns' entries).
                // The columns are rotated in rows p and q only: in any other row k they take
                // `c a_kp - s a_kq` and `s a_kp + c a_kq`, which for the symmetric `a` are the
                // same operations on the same values as the rows' new entries `(p, k)` and
                // `(q, k)`, so they are copied from there.
                for k in [p, q] {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                let (ap, aq) = rows_mut(a, p, q);
                rotate(ap, aq, n, c, s);
                a[p][q] = 0.0;
                a[q][p] = 0.0;
                for k in 0..n {
                    (a[k][p], a[k][q]) = (a[p][k], a[q][k]);
                }
                let (vp, vq) = rows_mut(vt, p, q);
                rotate(vp, vq, n, c, s);
            }
        }
    }
}

/// Makes the symmetric leading `n x n` part of `h` satisfy `h >= eps I` (see the module
/// documentation). Returns `true` if it was changed.
#[inline(always)]
fn convexify_dense<const M: usize>(
    h: &mut [[f64; M]; M],
    n: usize,
    eps: f64,
    fix: EigenFix,
) -> bool {
    let n = n.min(M);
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
    let mut vt = [[0.0; M]; M];
    jacobi_rotations(h, n, &mut vt);
    let mut lambda = [0.0; M];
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
                acc += vt[k][i] * lambda[k] * vt[k][j];
            }
            h[i][j] = acc;
            h[j][i] = acc;
        }
    }
    true
}

/// Gathers the group `vars` of `h` into an `M x M` array, convexifies it and scatters it back.
fn convexify_group<const M: usize>(h: &mut Block, vars: &[u8], eps: f64, fix: EigenFix) -> bool {
    let n = vars.len().min(M);
    let mut g = [[0.0; M]; M];
    for (a, &va) in vars.iter().enumerate().take(n) {
        for (b, &vb) in vars.iter().enumerate().take(n) {
            g[a][b] = h[usize::from(va)][usize::from(vb)];
        }
    }
    if !convexify_dense(&mut g, n, eps, fix) {
        return false;
    }
    for (a, &va) in vars.iter().enumerate().take(n) {
        for (b, &vb) in vars.iter().enumerate().take(n) {
            h[usize::from(va)][usize::from(vb)] = g[a][b];
        }
    }
    true
}

/// Makes the block `h`, whose variables fall into `groups`, satisfy `h >= eps I` group by
/// group (see the module documentation). Entries between different groups must be zero.
/// Returns `true` if some group was changed.
pub fn convexify(h: &mut Block, groups: &BlockGroups, eps: f64, fix: EigenFix) -> bool {
    let mut changed = false;
    for g in 0..groups.len() {
        let vars = groups.group(g);
        changed |= match vars.len() {
            1 => convexify_group::<1>(h, vars, eps, fix),
            2 => convexify_group::<2>(h, vars, eps, fix),
            3 => convexify_group::<3>(h, vars, eps, fix),
            4 => convexify_group::<4>(h, vars, eps, fix),
            5 => convexify_group::<5>(h, vars, eps, fix),
            6 => convexify_group::<6>(h, vars, eps, fix),
            7 => convexify_group::<7>(h, vars, eps, fix),
            SIZED_MAX => convexify_group::<SIZED_MAX>(h, vars, eps, fix),
            _ => convexify_group::<MAX_BLOCK>(h, vars, eps, fix),
        };
    }
    changed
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

    /// Deterministic pseudo-random numbers in `[-1, 1)`.
    fn uniform(state: &mut u64) -> f64 {
        *state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((*state >> 11) as f64) / ((1_u64 << 53) as f64) * 2.0 - 1.0
    }

    fn smallest_eigenvalue(h: &Block, n: usize) -> f64 {
        let mut a = *h;
        let mut v: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
        jacobi_eigen(&mut a, n, &mut v);
        (0..n).map(|i| a[i][i]).fold(f64::INFINITY, f64::min)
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
        let dense = BlockGroups::dense(2);
        let mut h = block(&[&[1.0, 2.0], &[2.0, 1.0]]); // eigenvalues 3 and -1
        assert!(convexify(&mut h, &dense, 1e-8, EigenFix::Project));
        // Projected: 3 * vv' with v = (1, 1)/sqrt(2), plus 1e-8 on the other direction.
        assert!((h[0][0] - 1.5).abs() < 1e-7 && (h[0][1] - 1.5).abs() < 1e-7);
        let mut m = block(&[&[1.0, 2.0], &[2.0, 1.0]]);
        assert!(convexify(&mut m, &dense, 1e-8, EigenFix::Mirror));
        assert!((m[0][0] - 2.0).abs() < 1e-12 && (m[0][1] - 1.0).abs() < 1e-12);
        let convex = block(&[&[2.0, 0.5], &[0.5, 1.0]]);
        let mut c = convex;
        assert!(!convexify(&mut c, &dense, 1e-8, EigenFix::Project));
        assert_eq!(c, convex);
    }

    #[test]
    fn groups_are_the_components_of_the_sparsity_pattern() {
        // The dock stage pattern: (px, py, th, v, w) coupled, the slack on its own.
        let rows = [0, 1, 1, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4, 4, 5];
        let cols = [0, 0, 1, 0, 1, 2, 0, 1, 2, 3, 0, 1, 2, 3, 4, 5];
        let g = BlockGroups::from_sparsity(6, &rows, &cols);
        assert_eq!(g.len(), 2);
        assert_eq!(g.group(0), &[0, 1, 2, 3, 4]);
        assert_eq!(g.group(1), &[5]);
        assert!(g.group(2).is_empty());
        // A chain 0-3, 3-1 and an isolated 2 (no structural entry at all).
        let g = BlockGroups::from_sparsity(4, &[3, 3], &[0, 1]);
        assert_eq!(g.len(), 2);
        assert_eq!(g.group(0), &[0, 1, 3]);
        assert_eq!(g.group(1), &[2]);
        assert!(BlockGroups::from_sparsity(0, &[], &[]).is_empty());
        assert_eq!(BlockGroups::dense(3).group(0), &[0, 1, 2]);
    }

    #[test]
    fn convexifying_by_groups_equals_convexifying_the_whole_block() {
        let mut state = 7;
        for trial in 0..60 {
            let n = 2 + trial % 11;
            // Interleaved groups: variable i belongs to group i % parts.
            let parts = 1 + trial % 3;
            let mut h: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
            let (mut rows, mut cols) = ([0_u16; 128], [0_u16; 128]);
            let mut nnz = 0;
            for i in 0..n {
                for j in 0..=i {
                    if i % parts == j % parts {
                        let v = uniform(&mut state) + if i == j { 0.3 } else { 0.0 };
                        h[i][j] = v;
                        h[j][i] = v;
                        rows[nnz] = i as u16;
                        cols[nnz] = j as u16;
                        nnz += 1;
                    }
                }
            }
            // One group clearly indefinite, so the whole block takes the eigen path too.
            h[0][0] = -2.0;
            let groups = BlockGroups::from_sparsity(n, &rows[..nnz], &cols[..nnz]);
            assert_eq!(groups.len(), parts.min(n), "trial {trial}");
            for fix in [EigenFix::Project, EigenFix::Mirror] {
                let (mut by_groups, mut whole) = (h, h);
                assert!(convexify(&mut by_groups, &groups, 1e-8, fix));
                assert!(convexify(&mut whole, &BlockGroups::dense(n), 1e-8, fix));
                for i in 0..n {
                    for j in 0..n {
                        assert!(
                            (by_groups[i][j] - whole[i][j]).abs() < 1e-9,
                            "trial {trial} {fix:?} ({i}, {j}): {} vs {}",
                            by_groups[i][j],
                            whole[i][j]
                        );
                    }
                }
                assert!(
                    smallest_eigenvalue(&by_groups, n) > 1e-8 * 0.99,
                    "trial {trial}"
                );
            }
        }
    }

    #[test]
    fn a_semidefinite_group_is_shifted_and_the_others_kept() {
        // Group {0, 1}: rank one (eigenvalues 2 and 0); group {2}: 3.
        let mut h = block(&[&[1.0, 1.0, 0.0], &[1.0, 1.0, 0.0], &[0.0, 0.0, 3.0]]);
        let groups = BlockGroups::from_sparsity(3, &[0, 1, 1, 2], &[0, 0, 1, 2]);
        assert!(convexify(&mut h, &groups, 1e-8, EigenFix::Project));
        assert!((h[0][0] - (1.0 + 1e-8)).abs() < 1e-15 && h[0][1] == 1.0);
        assert_eq!(h[2][2], 3.0);
        assert!(smallest_eigenvalue(&h, 3) > 0.99e-8);
    }
}
