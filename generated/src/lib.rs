//! The trolley-collection NMPC problems, compiled at build time from `defs/trolley.rs` by
//! `build.rs` (see `shared/bench/reference_problem.md`).
//!
//! Each module holds a problem's sizes, names, bounds and sparsity tables as consts, one
//! function per kernel on fixed-size arrays, and a unit type implementing
//! [`runtime::OcpProblem`]. `#![no_std]`, no heap.
#![no_std]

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

pub use approach::Approach;
pub use approach_n20::ApproachN20;
pub use dock::Dock;
pub use dock_n20::DockN20;
