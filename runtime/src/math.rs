//! Elementary functions for generated code, routed through `libm` so they work without `std`.
//!
//! Generated kernels call `runtime::math::sin(..)` and friends; nothing else in them needs a
//! dependency.

pub use libm::{atan2, cos, exp, log, pow, sin, sqrt, tan, tanh};

/// `(sin x, cos x)` with one argument reduction; generated kernels use it wherever both appear.
#[inline]
#[must_use]
pub fn sin_cos(x: f64) -> (f64, f64) {
    libm::sincos(x)
}
