//! Elementary functions for generated code, on `libm` and `core` so they work without `std`.
//!
//! Generated kernels call `math::sin(..)` and friends (`runtime::math`, or `crate::math` in a
//! crate that `ocpc export` writes without the runtime: it copies this file), and nothing else
//! that needs a dependency.

pub use libm::{atan2, cos, exp, log, pow, sin, tan, tanh};

/// `(sin x, cos x)` with one argument reduction; generated kernels use it wherever both appear.
#[inline]
#[must_use]
pub fn sin_cos(x: f64) -> (f64, f64) {
    libm::sincos(x)
}

/// Square root, correctly rounded as IEEE 754 requires (so equal to `libm::sqrt` bit for bit).
///
/// With SSE2 on x86-64 it is the SSE2 intrinsic, which the compiler encodes like the code
/// around it. `libm::sqrt` is an inline-assembly `sqrtsd` there, a legacy-SSE instruction that
/// the compiler cannot re-encode: amid the VEX-encoded code of an AVX build
/// (`-C target-cpu=x86-64-v3` or `native`) it made the solver 1.3x-1.9x slower instead of faster
/// (the mixed encodings cost a state transition or a dependency on the registers' upper halves).
#[inline]
#[must_use]
pub fn sqrt(x: f64) -> f64 {
    #[cfg(all(target_arch = "x86_64", target_feature = "sse2"))]
    {
        use core::arch::x86_64::{_mm_cvtsd_f64, _mm_set_sd, _mm_sqrt_pd};
        // SAFETY: the intrinsics need SSE2, which this branch is compiled for; they take and
        // return values only.
        #[allow(unsafe_code)]
        unsafe {
            _mm_cvtsd_f64(_mm_sqrt_pd(_mm_set_sd(x)))
        }
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "sse2")))]
    {
        libm::sqrt(x)
    }
}

#[cfg(test)]
mod tests {
    use super::sqrt;

    #[test]
    fn sqrt_agrees_with_libm_bit_for_bit_also_at_the_special_values() {
        let special = [
            0.0,
            -0.0,
            1.0,
            2.0,
            f64::MIN_POSITIVE,
            f64::MIN_POSITIVE / 3.0,
            f64::from_bits(1),
            f64::MAX,
            f64::INFINITY,
            f64::EPSILON,
            1.0 + f64::EPSILON,
        ];
        let mut x = 0.0123_f64;
        let spread = (0..2000).map(|_| {
            x = (x * 7.31 + 0.17) % 1e6;
            x * x
        });
        for v in special.into_iter().chain(spread) {
            assert_eq!(sqrt(v).to_bits(), libm::sqrt(v).to_bits(), "sqrt({v:e})");
        }
        assert_eq!(sqrt(-0.0).to_bits(), (-0.0_f64).to_bits());
        for v in [-1.0, -f64::MIN_POSITIVE, f64::NEG_INFINITY, f64::NAN] {
            assert!(sqrt(v).is_nan(), "sqrt({v:e}) must be NaN");
        }
    }
}
