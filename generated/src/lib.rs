//! The trolley-collection NMPC problems, compiled at build time from `defs/trolley.rs` by
//! `build.rs` (see `shared/bench/reference_problem.md`).
//!
//! Each module holds a problem's sizes, names, bounds and sparsity tables as consts, one
//! function per kernel on fixed-size arrays, and a unit type implementing
//! [`runtime::OcpProblem`]. `#![no_std]`, no heap.
#![no_std]
#![forbid(unsafe_code)]

macro_rules! problem {
    ($module:ident, $file:literal, $doc:literal) => {
        #[doc = $doc]
        #[allow(
            clippy::excessive_precision,
            clippy::approx_constant,
            clippy::too_many_lines,
            clippy::unreadable_literal,
            unused_parens
        )]
        pub mod $module {
            include!(concat!(env!("OUT_DIR"), "/", $file));
        }
    };
}

problem!(
    approach,
    "approach.rs",
    "Approach, N = 40: drive to the pose behind the trolley."
);
problem!(
    dock,
    "dock.rs",
    "Dock, N = 40: drive to the catch pose, trolley kept in view."
);
problem!(approach_n20, "approach_n20.rs", "Approach, N = 20.");
problem!(dock_n20, "dock_n20.rs", "Dock, N = 20.");
problem!(
    return_trolley_n20,
    "return_trolley_n20.rs",
    "Return, N = 20: carry the trolley to the return spot (two-disc footprint)."
);

problem!(
    approach_dist,
    "approach_dist.rs",
    "Approach, N = 40, with plain distance constraints instead of the obstacle CBFs (baseline)."
);
problem!(
    dock_dist,
    "dock_dist.rs",
    "Dock, N = 40, with plain distance constraints instead of the obstacle CBFs (baseline)."
);
problem!(
    return_trolley_dist_n20,
    "return_trolley_dist_n20.rs",
    "Return, N = 20, with plain distance constraints instead of the obstacle CBFs (baseline)."
);

pub use approach::Approach;
pub use approach_dist::ApproachDist;
pub use approach_n20::ApproachN20;
pub use dock::Dock;
pub use dock_dist::DockDist;
pub use dock_n20::DockN20;
pub use return_trolley_dist_n20::ReturnTrolleyDistN20;
pub use return_trolley_n20::ReturnTrolleyN20;

/// Number of obstacle slots of every trolley problem (unused slots are parked far away).
pub const OBSTACLES: usize = 8;

// The packing below must follow `defs/trolley.rs`; a changed definition stops the build here.
// The return problem packs like the approach problems (`approach_parameters`).
const _: () = assert!(
    approach::NP == 3 + 3 * OBSTACLES
        && dock::NP == approach::NP + 2
        && return_trolley_n20::NP == approach::NP
        && approach_dist::NP == approach::NP
        && dock_dist::NP == dock::NP
        && return_trolley_dist_n20::NP == approach::NP
);

/// An obstacle slot that no real obstacle uses: far away and tiny.
pub const PARKED_OBSTACLE: [f64; 3] = [1e3, 1e3, 0.1];

/// The parameter vector of the approach problems: the goal `(xg, yg, thg)`, then each
/// obstacle `(xo, yo, r)`, in the order of `approach::PARAMETER_NAMES`.
pub fn approach_parameters(
    goal: [f64; 3],
    obstacles: &[[f64; 3]; OBSTACLES],
) -> [f64; approach::NP] {
    let mut p = [0.0; approach::NP];
    p[..3].copy_from_slice(&goal);
    for (slot, o) in p[3..].chunks_exact_mut(3).zip(obstacles) {
        slot.copy_from_slice(o);
    }
    p
}

/// The parameter vector of the dock problems: as [`approach_parameters`], then the trolley
/// point `(xt, yt)` the field of view is kept on, in the order of `dock::PARAMETER_NAMES`.
pub fn dock_parameters(
    goal: [f64; 3],
    obstacles: &[[f64; 3]; OBSTACLES],
    target: [f64; 2],
) -> [f64; dock::NP] {
    let mut p = [0.0; dock::NP];
    p[..approach::NP].copy_from_slice(&approach_parameters(goal, obstacles));
    p[approach::NP..].copy_from_slice(&target);
    p
}
