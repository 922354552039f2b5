//! Proves that the generated problems and the runtime build without `std`: this crate is
//! `#![no_std]` and brings its own panic handler, which would clash with `std`'s.
#![no_std]
#![forbid(unsafe_code)]

use runtime::OcpProblem;

/// One step of the dock dynamics through the solver boundary (keeps the kernels linked in).
pub fn dock_step(x: &[f64], u: &[f64], p: &[f64], out: &mut [f64]) -> bool {
    generated::Dock::dynamics(x, u, p, out).is_ok()
}

/// The approach Hessian of the Lagrangian on fixed-size arrays.
pub fn approach_hessian(
    x: &[f64; generated::approach::NX],
    u: &[f64; generated::approach::NU],
    p: &[f64; generated::approach::NP],
    lam_f: &[f64; generated::approach::NX],
    lam_g: &[f64; generated::approach::NG],
    out: &mut [f64; generated::approach::NNZ_HESS_STAGE],
) {
    generated::approach::stage_hessian_lagrangian(x, u, p, lam_f, lam_g, 1.0, out);
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    loop {}
}
