//! The trolley-collection robot program (perception, fork control, mission, simulator).
//!
//! - [`perception`]: the progressive perception chain of the paper: monocular keypoints → EPnP +
//!   Levenberg-Marquardt → planar trolley pose (3-8 m); solid-state LiDAR → RANSAC back plane →
//!   pose (0.3-2 m); the static-trolley filter and the camera/LiDAR hand-over.
//! - [`control`]: the fork controller (draw-wire encoder feedback, grasp / block / fault
//!   detection) and a simulated fork to test it against.
//! - [`eval`]: the evaluations behind `trolley eval-perception` and `trolley eval-fork`.
//! - [`sim`]: the closed-loop simulator behind `trolley sim` and `trolley batch`: world, base,
//!   sensors, fork, the mission and the NMPC planner in the loop; scenarios.
//! - [`instances`], [`solve`]: instance files and `trolley solve`, the generated NMPC solvers on
//!   every instance of a file.

#![forbid(unsafe_code)]

pub mod control;
pub mod eval;
pub mod instances;
pub mod localization;
pub mod mapping;
pub mod perception;
pub mod scan;
pub mod sim;
pub mod solve;
pub mod tracking;

mod noise;
