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
//!
//! [`convexify_blocks`] convexifies all stage blocks of a QP at once and decomposes the groups
//! that need it [`LANES`] blocks at a time, interleaved: the rotations of one decomposition
//! form a chain of divisions and square roots, so four of them side by side take little more
//! time than one. Every block ends exactly as [`convexify`] alone would leave it.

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
        let ljj = crate::math::sqrt(d);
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

/// Blocks whose eigen-decompositions run interleaved, one per lane. A Jacobi rotation is a
/// chain of three divisions and two square roots, each waiting for the last, and the next
/// rotation waits for this one: a single decomposition leaves the divider idle most of the
/// time, four independent ones keep it busy (measured 2026-12-22: the convexification's share
/// of a cold approach solve's time went from 14 % to 7 %, see docs/solver.md).
pub const LANES: usize = 4;

/// One value per lane.
type Lanes = [f64; LANES];

/// The blocks that [`convexify_blocks`] convexifies: the stage blocks of a QP, say.
pub trait Blocks {
    /// Number of blocks.
    fn count(&self) -> usize;
    /// Writes block `k` into the leading part of `h`.
    fn read(&self, k: usize, h: &mut Block);
    /// Stores the leading part of `h` as block `k`. Called for every block that the
    /// convexification changed (for a block with several changed groups, once per group) and
    /// for no other.
    fn write(&mut self, k: usize, h: &Block);
}

/// A single block.
struct Single<'a>(&'a mut Block, bool);

impl Blocks for Single<'_> {
    fn count(&self) -> usize {
        1
    }
    fn read(&self, _: usize, h: &mut Block) {
        *h = *self.0;
    }
    fn write(&mut self, _: usize, h: &Block) {
        *self.0 = *h;
        self.1 = true;
    }
}

/// Cyclic Jacobi rotations of the symmetric `live` lanes of `a` (each must be exactly
/// symmetric, and stays so): on return their diagonals hold the eigenvalues and the rows of
/// `vt` the eigenvectors. Each lane sees exactly the operations of a decomposition of its own,
/// in the same order, and stops when its own off-diagonal part has converged: a lane's result
/// does not depend on the others. A smaller matrix padded with zeros to `M` is rotated exactly
/// as it would be on its own (the padding's rotations are skipped and its sums add nothing),
/// so the loops run over the compile-time `M`, which the compiler unrolls.
///
/// The eigenvectors are rotated on whole rows, like the rows of `a`; the columns of `a` are
/// rotated in rows `p` and `q` only and copied elsewhere from its rows, which for the symmetric
/// `a` are the same operations on the same values.
#[allow(clippy::too_many_lines)]
fn jacobi_rotations<const M: usize>(
    a: &mut [[Lanes; M]; M],
    vt: &mut [[Lanes; M]; M],
    live: [bool; LANES],
) {
    for (i, row) in vt.iter_mut().enumerate() {
        for (j, e) in row.iter_mut().enumerate() {
            *e = [if i == j { 1.0 } else { 0.0 }; LANES];
        }
    }
    let mut total = [0.0; LANES];
    for row in a.iter() {
        for e in row.iter() {
            for l in 0..LANES {
                total[l] += e[l] * e[l];
            }
        }
    }
    let mut active = live;
    for _ in 0..MAX_SWEEPS {
        let mut off = [0.0; LANES];
        for p in 0..M {
            for q in (p + 1)..M {
                for l in 0..LANES {
                    off[l] += a[p][q][l] * a[p][q][l];
                }
            }
        }
        for l in 0..LANES {
            if off[l].is_nan() || off[l] <= 1e-24 * total[l] {
                active[l] = false;
            }
        }
        if !active.contains(&true) {
            return;
        }

        for p in 0..M {
            for q in (p + 1)..M {
                // The rotation of each lane whose entry (p, q) is not negligible.
                let mut rot = [false; LANES];
                let (mut c, mut s) = ([1.0; LANES], [0.0; LANES]);
                let mut theta = [0.0; LANES];
                for l in 0..LANES {
                    let apq = a[p][q][l];
                    // A NaN entry is rotated, so its NaN reaches the rebuilt block.
                    rot[l] = active[l] && (apq.abs() > 1e-300 || apq.is_nan());
                    theta[l] = (a[q][q][l] - a[p][p][l]) / (2.0 * apq);
                }
                let root = theta.map(|th| crate::math::sqrt(th * th + 1.0));
                let mut t = [0.0; LANES];
                for l in 0..LANES {
                    // `1 / (theta + root)` for `theta >= 0`, else `-1 / (-theta + root)`: the
                    // same roundings without a branch on the sign.
                    let sign = if theta[l] >= 0.0 { 1.0 } else { -1.0 };
                    t[l] = sign / (theta[l].abs() + root[l]);
                }
                let norm = t.map(|t| crate::math::sqrt(t * t + 1.0));
                for l in 0..LANES {
                    c[l] = 1.0 / norm[l];
                    s[l] = t[l] * c[l];
                }
                if !rot.contains(&true) {
                    continue;
                }
                if rot.contains(&false) {
                    rotate::<M, false>(a, vt, (p, q), (&c, &s), &rot);
                } else {
                    rotate::<M, true>(a, vt, (p, q), (&c, &s), &rot);
                }
            }
        }
    }
}

/// The rotation `(c, s)` of rows and columns `p` and `q` of `a` and of rows `p` and `q` of `vt`
/// in the lanes `rot`, or with `ALL` in every lane (without the selects).
#[inline(always)]
fn rotate<const M: usize, const ALL: bool>(
    a: &mut [[Lanes; M]; M],
    vt: &mut [[Lanes; M]; M],
    (p, q): (usize, usize),
    (c, s): (&Lanes, &Lanes),
    rot: &[bool; LANES],
) {
    // `(x, y) <- (c x - s y, s x + c y)` in the rotated lanes.
    let turn = |x: &mut Lanes, y: &mut Lanes| {
        for l in 0..LANES {
            let (xl, yl) = (x[l], y[l]);
            let (xn, yn) = (c[l] * xl - s[l] * yl, s[l] * xl + c[l] * yl);
            x[l] = if ALL || rot[l] { xn } else { xl };
            y[l] = if ALL || rot[l] { yn } else { yl };
        }
    };
    for k in [p, q] {
        let (mut kp, mut kq) = (a[k][p], a[k][q]);
        turn(&mut kp, &mut kq);
        (a[k][p], a[k][q]) = (kp, kq);
    }
    for k in 0..M {
        let (mut pk, mut qk) = (a[p][k], a[q][k]);
        turn(&mut pk, &mut qk);
        (a[p][k], a[q][k]) = (pk, qk);
    }
    for l in 0..LANES {
        if ALL || rot[l] {
            a[p][q][l] = 0.0;
            a[q][p][l] = 0.0;
        }
    }
    for k in 0..M {
        let (pk, qk) = (a[p][k], a[q][k]);
        for l in 0..LANES {
            if ALL || rot[l] {
                a[k][p][l] = pk[l];
                a[k][q][l] = qk[l];
            }
        }
    }
    for k in 0..M {
        let (mut pk, mut qk) = (vt[p][k], vt[q][k]);
        turn(&mut pk, &mut qk);
        (vt[p][k], vt[q][k]) = (pk, qk);
    }
}

/// Makes every block of `blocks` (its symmetric leading part) satisfy `h >= eps I`, group by
/// group (see the module documentation; entries between different groups must be
/// zero). Each block comes out as a convexification of its own would leave it, bit for bit;
/// the blocks that need an eigen-decomposition are decomposed [`LANES`] at a time.
pub fn convexify_blocks<B: Blocks + ?Sized>(
    blocks: &mut B,
    groups: &BlockGroups,
    eps: f64,
    fix: EigenFix,
) {
    for g in 0..groups.len() {
        let vars = groups.group(g);
        match vars.len() {
            1 => convexify_group::<1, B>(blocks, vars, eps, fix),
            2 => convexify_group::<2, B>(blocks, vars, eps, fix),
            3 => convexify_group::<3, B>(blocks, vars, eps, fix),
            4 => convexify_group::<4, B>(blocks, vars, eps, fix),
            5 => convexify_group::<5, B>(blocks, vars, eps, fix),
            6 => convexify_group::<6, B>(blocks, vars, eps, fix),
            7 => convexify_group::<7, B>(blocks, vars, eps, fix),
            SIZED_MAX => convexify_group::<SIZED_MAX, B>(blocks, vars, eps, fix),
            _ => convexify_group::<MAX_BLOCK, B>(blocks, vars, eps, fix),
        }
    }
}

/// Makes the block `h`, whose variables fall into `groups`, satisfy `h >= eps I` group by
/// group (see [`convexify_blocks`]). Returns `true` if some group was changed.
pub fn convexify(h: &mut Block, groups: &BlockGroups, eps: f64, fix: EigenFix) -> bool {
    let mut single = Single(h, false);
    convexify_blocks(&mut single, groups, eps, fix);
    single.1
}

/// The group `vars` (at most `M` variables) of `h`.
fn gather<const M: usize>(h: &Block, vars: &[u8]) -> [[f64; M]; M] {
    let mut g = [[0.0; M]; M];
    for (row, &va) in g.iter_mut().zip(vars) {
        for (e, &vb) in row.iter_mut().zip(vars) {
            *e = h[usize::from(va)][usize::from(vb)];
        }
    }
    g
}

/// Convexifies the group `vars` of every block: a group that passes the Cholesky test is
/// kept, one that is semidefinite up to `eps / 2` shifted by `eps I` (the floor of the
/// projection, without an eigen-decomposition), the others are queued and decomposed
/// [`LANES`] at a time.
fn convexify_group<const M: usize, B: Blocks + ?Sized>(
    blocks: &mut B,
    vars: &[u8],
    eps: f64,
    fix: EigenFix,
) {
    let n = vars.len().min(M);
    let mut h: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
    let mut queue = [0_usize; LANES];
    let mut queued = 0;
    for k in 0..blocks.count() {
        blocks.read(k, &mut h);
        let g = gather::<M>(&h, vars);
        if is_at_least(&g, n, eps * 0.5) {
            continue;
        }
        if is_at_least(&g, n, -eps * 0.5) {
            for &v in &vars[..n] {
                let v = usize::from(v);
                h[v][v] += eps;
            }
            blocks.write(k, &h);
            continue;
        }
        queue[queued] = k;
        queued += 1;
        if queued == LANES {
            project_spectra::<M, B>(blocks, vars, &queue, eps, fix);
            queued = 0;
        }
    }
    project_spectra::<M, B>(blocks, vars, &queue[..queued], eps, fix);
}

/// Decomposes the group `vars` of the blocks `ks` (at most [`LANES`]) together and rebuilds
/// each with its eigenvalues projected or mirrored at `eps`.
fn project_spectra<const M: usize, B: Blocks + ?Sized>(
    blocks: &mut B,
    vars: &[u8],
    ks: &[usize],
    eps: f64,
    fix: EigenFix,
) {
    if ks.is_empty() {
        return;
    }
    let n = vars.len().min(M);

    let mut h: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
    let mut a = [[[0.0; LANES]; M]; M];
    let mut live = [false; LANES];
    for (l, &k) in ks.iter().enumerate() {
        blocks.read(k, &mut h);
        let g = gather::<M>(&h, vars);
        for i in 0..n {
            for j in 0..n {
                a[i][j][l] = g[i][j];
            }
        }
        live[l] = true;
    }
    let mut vt = [[[0.0; LANES]; M]; M];
    jacobi_rotations(&mut a, &mut vt, live);
    let mut lambda = [[0.0; LANES]; M];
    for (i, li) in lambda.iter_mut().enumerate().take(n) {
        for l in 0..LANES {
            let e = a[i][i][l];
            li[l] = match fix {
                EigenFix::Project => e.max(eps),
                EigenFix::Mirror => e.abs().max(eps),
            };
        }
    }
    for (l, &k) in ks.iter().enumerate() {
        blocks.read(k, &mut h);
        for i in 0..n {
            let vi = usize::from(vars[i]);
            for j in 0..=i {
                let vj = usize::from(vars[j]);
                let mut acc = 0.0;
                for m in 0..n {
                    acc += vt[m][i][l] * lambda[m][l] * vt[m][j][l];
                }
                h[vi][vj] = acc;
                h[vj][vi] = acc;
            }
        }
        blocks.write(k, &h);
    }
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

    /// Eigen-decomposition of the symmetric leading `n x n` part of `a` in one lane of
    /// [`jacobi_rotations`]: on return the diagonal of `a` holds the eigenvalues and the columns
    /// of `v` the eigenvectors.
    fn jacobi_eigen<const M: usize>(a: &mut [[f64; M]; M], n: usize, v: &mut [[f64; M]; M]) {
        let n = n.min(M);
        let mut lanes = [[[0.0; LANES]; M]; M];
        for i in 0..n {
            for j in 0..n {
                lanes[i][j][0] = a[i][j];
            }
        }
        let mut vt = [[[0.0; LANES]; M]; M];
        let mut live = [false; LANES];
        live[0] = true;
        jacobi_rotations(&mut lanes, &mut vt, live);
        for i in 0..n {
            for j in 0..n {
                a[i][j] = lanes[i][j][0];
                v[i][j] = vt[j][i][0];
            }
        }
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

    /// Blocks of a test, with the blocks written.
    struct TestBlocks {
        blocks: [Block; 11],
        written: [bool; 11],
    }

    impl Blocks for TestBlocks {
        fn count(&self) -> usize {
            self.blocks.len()
        }
        fn read(&self, k: usize, h: &mut Block) {
            *h = self.blocks[k];
        }
        fn write(&mut self, k: usize, h: &Block) {
            self.blocks[k] = *h;
            self.written[k] = true;
        }
    }

    #[test]
    fn blocks_convexified_together_equal_each_convexified_alone_bit_for_bit() {
        // The dock's pattern: (px, py, th, v, w) coupled, the slack on its own. Blocks of every
        // kind, in batches that do not fill the last group of lanes (11 = 2 x 4 + 3).
        let n = 6;
        let (mut rows, mut cols) = ([0_u16; 16], [0_u16; 16]);
        let mut nnz = 0;
        for i in 0..5_u16 {
            for j in 0..=i {
                (rows[nnz], cols[nnz]) = (i, j);
                nnz += 1;
            }
        }
        (rows[nnz], cols[nnz]) = (5, 5);
        let groups = BlockGroups::from_sparsity(n, &rows, &cols);
        let mut state = 11;
        for fix in [EigenFix::Project, EigenFix::Mirror] {
            let mut blocks = [[[0.0; MAX_BLOCK]; MAX_BLOCK]; 11];
            for (b, block) in blocks.iter_mut().enumerate() {
                let mut h: Block = [[0.0; MAX_BLOCK]; MAX_BLOCK];
                for (&i, &j) in rows.iter().zip(&cols) {
                    let v = uniform(&mut state);
                    h[usize::from(i)][usize::from(j)] = v;
                    h[usize::from(j)][usize::from(i)] = v;
                }
                match b % 4 {
                    // Strictly convex: kept.
                    0 => (0..n).for_each(|i| h[i][i] += 10.0),
                    // Rank one plus a convex slack: shifted.
                    1 => {
                        for i in 0..5 {
                            for j in 0..5 {
                                h[i][j] = 0.5 * (i + 1) as f64 * (j + 1) as f64;
                            }
                        }
                        h[5][5] = 2.0;
                    }
                    // Indefinite, and a negative slack: both groups decomposed.
                    2 => h[5][5] = -1.0,
                    // Indefinite coupled group, convex slack.
                    _ => h[5][5] = 1.0,
                }
                *block = h;
            }
            let mut together = TestBlocks {
                written: [false; 11],
                blocks,
            };
            convexify_blocks(&mut together, &groups, 1e-8, fix);
            for (k, h) in blocks.iter().enumerate() {
                let mut alone = *h;
                let changed = convexify(&mut alone, &groups, 1e-8, fix);
                assert_eq!(together.written[k], changed, "block {k} {fix:?}");
                for i in 0..n {
                    for j in 0..n {
                        assert_eq!(
                            together.blocks[k][i][j].to_bits(),
                            alone[i][j].to_bits(),
                            "block {k} {fix:?} ({i}, {j})"
                        );
                    }
                }
                assert!(smallest_eigenvalue(&alone, n) > 0.99e-8, "block {k}");
            }
            assert!(together.written.iter().filter(|&&w| w).count() >= 8);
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
