//! Small dense kernels on fixed-size row-major arrays, in place and allocation-free.
//!
//! A matrix with `R` rows and `C` columns is a `[[f64; C]; R]` ([`Mat`]): `a[i][j]` is row `i`,
//! column `j`. Every size is a const generic, so loops run over compile-time bounds, indices
//! cannot leave their arrays and the compiler unrolls the small cases. Outputs are written
//! through `&mut` out-parameters; `*_add` kernels accumulate into them.
#![allow(clippy::needless_range_loop)]

/// A row-major matrix with `R` rows and `C` columns.
pub type Mat<const R: usize, const C: usize> = [[f64; C]; R];

/// An `R x C` matrix of zeros.
#[must_use]
pub const fn zeros<const R: usize, const C: usize>() -> Mat<R, C> {
    [[0.0; C]; R]
}

/// `a' b`.
#[inline]
#[must_use]
pub fn dot<const M: usize>(a: &[f64; M], b: &[f64; M]) -> f64 {
    let mut acc = 0.0;
    for i in 0..M {
        acc += a[i] * b[i];
    }
    acc
}

/// The larger of `acc`, which must not be NaN (an accumulator, a floor), and `b`: `b` if
/// `b > acc`, else `acc`. Equal to `acc.max(b)` for such an `acc` (a NaN `b` is ignored, as by
/// [`f64::max`]) unless both are zeros of different signs, and a single `maxsd`, where
/// `f64::max` also has to handle a NaN `acc`.
#[inline]
#[must_use]
pub fn max_acc(acc: f64, b: f64) -> f64 {
    if b > acc { b } else { acc }
}

/// `max_i |a_i|` (0 for an empty vector). A NaN entry makes the result NaN.
#[inline]
#[must_use]
pub fn norm_inf<const M: usize>(a: &[f64; M]) -> f64 {
    let mut acc: f64 = 0.0;
    for &v in a {
        let v = v.abs();
        // A NaN entry must not be hidden by `max`, which would skip it.
        if v.is_nan() {
            return f64::NAN;
        }
        if v > acc {
            acc = v;
        }
    }
    acc
}

/// `true` if every entry is finite.
#[inline]
#[must_use]
pub fn all_finite<const M: usize>(a: &[f64; M]) -> bool {
    all_finite_slice(a)
}

/// `true` if every entry of the slice is finite.
#[inline]
#[must_use]
pub fn all_finite_slice(a: &[f64]) -> bool {
    // `v * 0` is `0` for a finite `v` and NaN otherwise: branch-free sums, which are NaN exactly
    // when some entry is not finite whatever the order of summation. Two of them, over the even
    // and the odd entries, run as one packed sum.
    let mut acc = [0.0; 2];
    let mut pairs = a.chunks_exact(2);
    for p in &mut pairs {
        acc[0] += p[0] * 0.0;
        acc[1] += p[1] * 0.0;
    }
    for &v in pairs.remainder() {
        acc[0] += v * 0.0;
    }
    acc[0] + acc[1] == 0.0
}

/// `true` if every entry of the matrix is finite.
#[inline]
#[must_use]
pub fn all_finite_mat<const R: usize, const C: usize>(a: &Mat<R, C>) -> bool {
    all_finite_slice(a.as_flattened())
}

/// `y += alpha * x`.
#[inline]
pub fn axpy<const M: usize>(alpha: f64, x: &[f64; M], y: &mut [f64; M]) {
    for i in 0..M {
        y[i] += alpha * x[i];
    }
}

/// `y += A x`.
#[inline]
pub fn gemv_add<const R: usize, const C: usize>(a: &Mat<R, C>, x: &[f64; C], y: &mut [f64; R]) {
    for i in 0..R {
        let mut acc = 0.0;
        for j in 0..C {
            acc += a[i][j] * x[j];
        }
        y[i] += acc;
    }
}

/// `y += A' x`.
#[inline]
pub fn gemv_t_add<const R: usize, const C: usize>(a: &Mat<R, C>, x: &[f64; R], y: &mut [f64; C]) {
    let mut acc = *y;
    for i in 0..R {
        let xi = x[i];
        for j in 0..C {
            acc[j] += a[i][j] * xi;
        }
    }
    *y = acc;
}

/// `out = A B` with `A` of size `R x K` and `B` of size `K x C`.
#[inline]
pub fn gemm_nn<const R: usize, const K: usize, const C: usize>(
    a: &Mat<R, K>,
    b: &Mat<K, C>,
    out: &mut Mat<R, C>,
) {
    for i in 0..R {
        let mut row = [0.0; C];
        for l in 0..K {
            let ail = a[i][l];
            for j in 0..C {
                row[j] += ail * b[l][j];
            }
        }
        out[i] = row;
    }
}

/// `out += A' B` with `A` of size `K x R` and `B` of size `K x C`.
#[inline]
pub fn gemm_tn_add<const K: usize, const R: usize, const C: usize>(
    a: &Mat<K, R>,
    b: &Mat<K, C>,
    out: &mut Mat<R, C>,
) {
    let mut acc = *out;
    for l in 0..K {
        for i in 0..R {
            let ali = a[l][i];
            for j in 0..C {
                acc[i][j] += ali * b[l][j];
            }
        }
    }
    *out = acc;
}

/// `out += A' diag(w) B` with `A` of size `K x R` and `B` of size `K x C`.
#[inline]
pub fn gemm_tdn_add<const K: usize, const R: usize, const C: usize>(
    a: &Mat<K, R>,
    w: &[f64; K],
    b: &Mat<K, C>,
    out: &mut Mat<R, C>,
) {
    let mut acc = *out;
    for l in 0..K {
        let wl = w[l];
        if wl == 0.0 {
            continue;
        }
        for i in 0..R {
            let ali = a[l][i] * wl;
            for j in 0..C {
                acc[i][j] += ali * b[l][j];
            }
        }
    }
    *out = acc;
}

/// Lower triangle (`j <= i`) of `out += A' B`, for a product known to be symmetric; the
/// strict upper triangle of `out` is not touched.
#[inline]
pub fn gemm_tn_add_lower<const K: usize, const R: usize>(
    a: &Mat<K, R>,
    b: &Mat<K, R>,
    out: &mut Mat<R, R>,
) {
    let mut acc = *out;
    for l in 0..K {
        for i in 0..R {
            let ali = a[l][i];
            for j in 0..=i {
                acc[i][j] += ali * b[l][j];
            }
        }
    }
    *out = acc;
}

/// Lower triangle (`j <= i`) of `out += A' diag(w) A`.
#[inline]
pub fn gemm_tda_add_lower<const K: usize, const R: usize>(
    a: &Mat<K, R>,
    w: &[f64; K],
    out: &mut Mat<R, R>,
) {
    let mut acc = *out;
    for l in 0..K {
        let wl = w[l];
        if wl == 0.0 {
            continue;
        }
        for i in 0..R {
            let ali = a[l][i] * wl;
            for j in 0..=i {
                acc[i][j] += ali * a[l][j];
            }
        }
    }
    *out = acc;
}

/// Copies the strict lower triangle of `a` onto its upper triangle.
#[inline]
pub fn mirror_lower<const M: usize>(a: &mut Mat<M, M>) {
    for i in 0..M {
        for j in 0..i {
            a[j][i] = a[i][j];
        }
    }
}

/// Why a Cholesky factorisation stopped.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CholeskyError {
    /// The pivot of this row was not positive (or too small): the matrix is not positive
    /// definite. Carries the offending pivot value.
    NotPositiveDefinite(f64),
    /// A pivot was NaN or infinite.
    NonFinite,
}

/// Cholesky factorisation `A = L L'` in place: the lower triangle of `a` is overwritten by `L`
/// (the strict upper triangle is not read and is left as it was), and `inv_diag[i] = 1 / L_ii`.
///
/// A pivot `d` is accepted when `d > pivot_min * (1 + |A_ii|)`.
///
/// # Errors
/// [`CholeskyError::NotPositiveDefinite`] on a too small pivot, [`CholeskyError::NonFinite`] on
/// a NaN or infinite pivot; `a` is then partly overwritten.
pub fn cholesky<const M: usize>(
    a: &mut Mat<M, M>,
    inv_diag: &mut [f64; M],
    pivot_min: f64,
) -> Result<(), CholeskyError> {
    for j in 0..M {
        let ajj = a[j][j];
        let mut d = ajj;
        for l in 0..j {
            d -= a[j][l] * a[j][l];
        }
        if !d.is_finite() {
            return Err(CholeskyError::NonFinite);
        }
        if d <= pivot_min * (1.0 + ajj.abs()) {
            return Err(CholeskyError::NotPositiveDefinite(d));
        }
        let ljj = crate::math::sqrt(d);
        let inv = 1.0 / ljj;
        a[j][j] = ljj;
        inv_diag[j] = inv;
        for i in (j + 1)..M {
            let mut v = a[i][j];
            for l in 0..j {
                v -= a[i][l] * a[j][l];
            }
            a[i][j] = v * inv;
        }
    }
    Ok(())
}

/// Solves `L L' x = b` in place (`b` becomes `x`) with the factor from [`cholesky`].
#[inline]
pub fn cholesky_solve<const M: usize>(l: &Mat<M, M>, inv_diag: &[f64; M], b: &mut [f64; M]) {
    // L y = b
    for i in 0..M {
        let mut v = b[i];
        for j in 0..i {
            v -= l[i][j] * b[j];
        }
        b[i] = v * inv_diag[i];
    }
    // L' x = y
    for i in (0..M).rev() {
        let mut v = b[i];
        for j in (i + 1)..M {
            v -= l[j][i] * b[j];
        }
        b[i] = v * inv_diag[i];
    }
}

/// Square-root-free factorisation `A = L D L'` in place: the strict lower triangle of `a` is
/// overwritten by the unit lower-triangular `L` (diagonal and upper triangle are not meaningful
/// afterwards), and `inv_diag[i] = 1 / D_ii`.
///
/// A pivot `d` is accepted when `d > pivot_min * (1 + |A_ii|)`, so this also tests positive
/// definiteness.
///
/// # Errors
/// As [`cholesky`].
pub fn ldlt<const M: usize>(
    a: &mut Mat<M, M>,
    inv_diag: &mut [f64; M],
    pivot_min: f64,
) -> Result<(), CholeskyError> {
    for j in 0..M {
        // Row j left of the diagonal holds L_jl D_l (unscaled); scale it to L_jl.
        let ajj = a[j][j];
        let mut d = ajj;
        for l in 0..j {
            let ljl_d = a[j][l];
            let ljl = ljl_d * inv_diag[l];
            a[j][l] = ljl;
            d -= ljl * ljl_d;
        }
        if !d.is_finite() {
            return Err(CholeskyError::NonFinite);
        }
        if d <= pivot_min * (1.0 + ajj.abs()) {
            return Err(CholeskyError::NotPositiveDefinite(d));
        }
        inv_diag[j] = 1.0 / d;
        a[j][j] = d;
        // Unscaled column j below the diagonal, L_ij D_j = A_ij - sum_l (L_il D_l) L_jl; rows
        // below j still hold their unscaled entries L_il D_l.
        for i in (j + 1)..M {
            let mut v = a[i][j];
            for l in 0..j {
                v -= a[i][l] * a[j][l];
            }
            a[i][j] = v;
        }
    }
    Ok(())
}

/// Solves `L D L' x = b` in place with the factor from [`ldlt`].
#[inline]
pub fn ldlt_solve<const M: usize>(l: &Mat<M, M>, inv_diag: &[f64; M], b: &mut [f64; M]) {
    for i in 0..M {
        let mut v = b[i];
        for j in 0..i {
            v -= l[i][j] * b[j];
        }
        b[i] = v;
    }
    for i in 0..M {
        b[i] *= inv_diag[i];
    }
    for i in (0..M).rev() {
        let mut v = b[i];
        for j in (i + 1)..M {
            v -= l[j][i] * b[j];
        }
        b[i] = v;
    }
}

/// Makes `a` symmetric by averaging it with its transpose.
#[inline]
pub fn symmetrize<const M: usize>(a: &mut Mat<M, M>) {
    for i in 0..M {
        for j in 0..i {
            let v = 0.5 * (a[i][j] + a[j][i]);
            a[i][j] = v;
            a[j][i] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_spd_system() {
        // A = [4 2 0; 2 5 1; 0 1 3], x = [1, -1, 2] gives b = A x = [2, -1, 5].
        let mut a = [[4.0, 2.0, 0.0], [2.0, 5.0, 1.0], [0.0, 1.0, 3.0]];
        let mut inv = [0.0; 3];
        assert!(cholesky(&mut a, &mut inv, 1e-14).is_ok());
        let mut b = [2.0, -1.0, 5.0];
        cholesky_solve(&a, &inv, &mut b);
        for (v, r) in b.iter().zip([1.0, -1.0, 2.0]) {
            assert!((v - r).abs() < 1e-14);
        }
    }

    #[test]
    fn ldlt_solves_spd_system_and_rejects_indefinite() {
        let mut a = [[4.0, 2.0, 0.0], [2.0, 5.0, 1.0], [0.0, 1.0, 3.0]];
        let mut inv = [0.0; 3];
        assert!(ldlt(&mut a, &mut inv, 1e-14).is_ok());
        let mut b = [2.0, -1.0, 5.0];
        ldlt_solve(&a, &inv, &mut b);
        for (v, r) in b.iter().zip([1.0, -1.0, 2.0]) {
            assert!((v - r).abs() < 1e-14);
        }
        let mut a = [[1.0, 2.0], [2.0, 1.0]];
        let mut inv = [0.0; 2];
        assert!(matches!(
            ldlt(&mut a, &mut inv, 1e-14),
            Err(CholeskyError::NotPositiveDefinite(_))
        ));
    }

    #[test]
    fn cholesky_rejects_indefinite_and_nan() {
        let mut a = [[1.0, 2.0], [2.0, 1.0]];
        let mut inv = [0.0; 2];
        assert!(matches!(
            cholesky(&mut a, &mut inv, 1e-14),
            Err(CholeskyError::NotPositiveDefinite(_))
        ));
        let mut a = [[f64::NAN, 0.0], [0.0, 1.0]];
        assert_eq!(
            cholesky(&mut a, &mut inv, 1e-14),
            Err(CholeskyError::NonFinite)
        );
    }

    #[test]
    fn gemm_and_gemv_agree() {
        let a = [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]];
        let b = [[1.0, -1.0], [0.5, 2.0]];
        let mut ab = zeros::<3, 2>();
        gemm_nn(&a, &b, &mut ab);
        assert_eq!(ab, [[2.0, 3.0], [5.0, 5.0], [8.0, 7.0]]);
        let mut ata = zeros::<2, 2>();
        gemm_tn_add(&a, &a, &mut ata);
        assert_eq!(ata, [[35.0, 44.0], [44.0, 56.0]]);
        let mut y = [0.0; 3];
        gemv_add(&a, &[1.0, 1.0], &mut y);
        assert_eq!(y, [3.0, 7.0, 11.0]);
        let mut z = [0.0; 2];
        gemv_t_add(&a, &[1.0, 0.0, 1.0], &mut z);
        assert_eq!(z, [6.0, 8.0]);
        assert_eq!(norm_inf(&[1.0, -3.0, 2.0]), 3.0);
        assert!(norm_inf(&[1.0, f64::NAN]).is_nan());
    }
}
