//! Control-barrier functions of the reference problems. Each returns the barrier `h(x)` (safe
//! where `h >= 0`); [`OcpBuilder::cbf`](crate::OcpBuilder::cbf) turns it into the discrete-time
//! constraint `h(x_{k+1}) - h(x_k) + rate * h(x_k) >= 0` written through the dynamics.

use crate::expr::Expr;

/// The obstacle disc: `(px - xo)^2 + (py - yo)^2 - r^2`, where `r` already includes the robot's
/// radius and margin.
pub fn obstacle_disc(px: &Expr, py: &Expr, xo: &Expr, yo: &Expr, r: &Expr) -> Expr {
    (px - xo).powi(2) + (py - yo).powi(2) - r.powi(2)
}

/// The field of view towards the point `(xt, yt)`:
/// `((p_t - p) . (cos th, sin th)) / sqrt(|p_t - p|^2 + eps^2) - cos(theta_max)`,
/// positive while the point lies within `theta_max` of the heading. `eps > 0` keeps it smooth
/// where the robot stands on the point.
pub fn field_of_view(
    px: &Expr,
    py: &Expr,
    th: &Expr,
    xt: &Expr,
    yt: &Expr,
    theta_max: f64,
    eps: f64,
) -> Expr {
    let dx = xt - px;
    let dy = yt - py;
    let along = &dx * th.cos() + &dy * th.sin();
    along / dx.hypot_smooth(&dy, eps) - theta_max.cos()
}
