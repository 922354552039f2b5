//! Progressive perception: monocular keypoints → EPnP → pose at long range, LiDAR back plane →
//! pose at short range, the static-trolley filter and the hand-over between the two.
//!
//! Shared definitions (trolley keypoints, frames, sensor models) follow
//! `shared/bench/perception.md`; [`model`] holds them.

pub mod camera;
pub mod epnp;
pub mod filter;
pub mod handover;
#[cfg(feature = "learned")]
pub mod learned;
pub mod lidar;
pub mod model;
pub mod mono;
pub mod plane;
pub mod render;

pub use camera::{
    BoundingBox, CameraError, Keypoint, KeypointFrame, KeypointNoise, KeypointSource,
    PinholeCamera, SimulatedKeypoints, SimulatedObservation,
};
pub use epnp::{
    LmConfig, PnpError, PnpSolution, RobustPnpConfig, RobustPnpSolution, epnp, refine_lm,
    solve_pnp, solve_pnp_robust,
};
pub use filter::{
    FilterConfig, FilterError, FilterStatus, FilterUpdate, FilteredPose, PoseFilter,
    PoseMeasurement,
};
pub use handover::{FusedEstimate, HandoverConfig, Source, SourceEstimate, fuse};
pub use lidar::{LidarModel, LidarScene, Obstacle, SimulatedLidar};
pub use model::{KEYPOINT_COUNT, PlanarPose, SensorMount, TROLLEY_KEYPOINTS};
pub use mono::{MonoConfig, MonoEstimate, MonoEstimator};
pub use plane::{
    BackPlaneConfig, BackPlaneEstimate, EdgeState, Plane, PlaneError, RansacConfig, Roi,
    fit_back_plane,
};
