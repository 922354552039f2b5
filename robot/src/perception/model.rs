//! The trolley model and the frames shared by the sensors (`shared/bench/perception.md`).
//!
//! Frames:
//! - *floor-aligned* frames (world, robot, trolley, LiDAR): x forward, y left, z up;
//! - the *camera* frame (OpenCV): x right, y down, z forward. From floor-aligned axes to camera
//!   axes the rotation is [`floor_to_camera`].

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Number of trolley keypoints.
pub const KEYPOINT_COUNT: usize = 6;

/// The six keypoints in the trolley frame (metres): rear-left, rear-right, front-left and
/// front-right wheel hubs, then the left and right ends of the handle.
pub const TROLLEY_KEYPOINTS: [[f64; 3]; KEYPOINT_COUNT] = [
    [-0.45, 0.30, 0.10],
    [-0.45, -0.30, 0.10],
    [0.45, 0.25, 0.10],
    [0.45, -0.25, 0.10],
    [-0.50, 0.30, 1.00],
    [-0.50, -0.30, 1.00],
];

/// Wheel radius (m); the hubs sit at this height, the wheels roll along the trolley's x axis.
pub const WHEEL_RADIUS: f64 = 0.10;
/// The back plane's x coordinate in the trolley frame (m).
pub const BACK_PLANE_X: f64 = -0.45;
/// Half the width of the back mesh panel, post centre to post centre (m).
pub const BACK_PLANE_HALF_WIDTH: f64 = 0.30;
/// Lower edge of the back mesh panel (m above the floor).
pub const BACK_PLANE_Z_MIN: f64 = 0.15;
/// Upper edge of the back mesh panel (m above the floor).
pub const BACK_PLANE_Z_MAX: f64 = 0.95;
/// Radius of the two vertical rear posts (m); they stand at the panel's side edges.
pub const POST_RADIUS: f64 = 0.015;
/// Height of the rear posts (m); they carry the handle.
pub const POST_HEIGHT: f64 = 1.0;
/// Handle bar: x in the trolley frame (m).
pub const HANDLE_X: f64 = -0.50;
/// Handle bar: height (m).
pub const HANDLE_Z: f64 = 1.00;
/// Handle bar radius (m).
pub const HANDLE_RADIUS: f64 = 0.015;
/// Share of LiDAR rays that pass through the wire-mesh panel.
pub const MESH_PASS_THROUGH: f64 = 0.40;
/// Lateral half-extent of the back frame including the posts (m): what the LiDAR sees edge to edge.
pub const BACK_FRAME_HALF_WIDTH: f64 = BACK_PLANE_HALF_WIDTH + POST_RADIUS;

/// The keypoints as points of the trolley frame.
#[must_use]
pub fn trolley_keypoints() -> [Point3<f64>; KEYPOINT_COUNT] {
    TROLLEY_KEYPOINTS.map(|[x, y, z]| Point3::new(x, y, z))
}

/// Rotation from floor-aligned axes (x forward, y left, z up) to camera axes (x right, y down,
/// z forward): `[[0, -1, 0], [0, 0, -1], [1, 0, 0]]`.
#[must_use]
pub fn floor_to_camera() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, -1.0, 0.0, //
        0.0, 0.0, -1.0, //
        1.0, 0.0, 0.0,
    ))
}

/// Wraps an angle to `(-pi, pi]`.
#[must_use]
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI {
        w -= two_pi;
    }
    w
}

/// A pose in the floor plane: position `(x, y)` in metres and heading `theta` in radians.
#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct PlanarPose {
    /// x (m).
    pub x: f64,
    /// y (m).
    pub y: f64,
    /// Heading about z (rad).
    pub theta: f64,
}

impl PlanarPose {
    /// A pose from its parts.
    #[must_use]
    pub const fn new(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta }
    }

    /// `self ⊕ other`: `other` is expressed in the frame `self` places.
    #[must_use]
    pub fn compose(&self, other: &PlanarPose) -> PlanarPose {
        let (s, c) = self.theta.sin_cos();
        PlanarPose {
            x: self.x + c * other.x - s * other.y,
            y: self.y + s * other.x + c * other.y,
            theta: wrap_angle(self.theta + other.theta),
        }
    }

    /// The inverse pose.
    #[must_use]
    pub fn inverse(&self) -> PlanarPose {
        let (s, c) = self.theta.sin_cos();
        PlanarPose {
            x: -(c * self.x + s * self.y),
            y: s * self.x - c * self.y,
            theta: wrap_angle(-self.theta),
        }
    }

    /// A point of this pose's frame expressed in the parent frame.
    #[must_use]
    pub fn transform_point(&self, x: f64, y: f64) -> (f64, f64) {
        let (s, c) = self.theta.sin_cos();
        (self.x + c * x - s * y, self.y + s * x + c * y)
    }

    /// The 3D isometry of this pose (on the floor, z = 0).
    #[must_use]
    pub fn to_isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x, self.y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.theta),
        )
    }

    /// The planar part of a floor-aligned isometry: its origin's `(x, y)` and the heading of its
    /// x axis projected on the floor.
    #[must_use]
    pub fn from_isometry(iso: &Isometry3<f64>) -> PlanarPose {
        let x_axis = iso.rotation * Vector3::x();
        PlanarPose {
            x: iso.translation.vector.x,
            y: iso.translation.vector.y,
            theta: x_axis.y.atan2(x_axis.x),
        }
    }

    /// Euclidean distance between the positions.
    #[must_use]
    pub fn distance(&self, other: &PlanarPose) -> f64 {
        (self.x - other.x).hypot(self.y - other.y)
    }

    /// Absolute heading difference, wrapped to `[0, pi]`.
    #[must_use]
    pub fn heading_error(&self, other: &PlanarPose) -> f64 {
        wrap_angle(self.theta - other.theta).abs()
    }

    /// Whether all fields are finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }
}

/// Where a sensor sits on the robot: position of its optical centre in the robot frame (floor
/// aligned, origin on the floor under the robot's centre) and its heading. Sensors are mounted
/// level.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorMount {
    /// Forward offset (m).
    pub x: f64,
    /// Left offset (m).
    pub y: f64,
    /// Height above the floor (m).
    pub z: f64,
    /// Heading relative to the robot (rad).
    pub yaw: f64,
}

impl SensorMount {
    /// The reference camera mount: level, 0.8 m high, facing forward, 0.2 m ahead of the centre.
    pub const CAMERA: SensorMount = SensorMount {
        x: 0.2,
        y: 0.0,
        z: 0.8,
        yaw: 0.0,
    };
    /// The reference LiDAR mount: level, 0.4 m high, facing forward, 0.2 m ahead of the centre.
    pub const LIDAR: SensorMount = SensorMount {
        x: 0.2,
        y: 0.0,
        z: 0.4,
        yaw: 0.0,
    };

    /// The sensor's floor-aligned frame in the robot frame (x along the sensor's optical axis).
    #[must_use]
    pub fn robot_from_sensor(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x, self.y, self.z),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }

    /// The camera frame (OpenCV axes) in the robot frame.
    #[must_use]
    pub fn robot_from_camera(&self) -> Isometry3<f64> {
        let axes = UnitQuaternion::from_rotation_matrix(&floor_to_camera().inverse());
        let mut iso = self.robot_from_sensor();
        iso.rotation *= axes;
        iso
    }

    /// Maps robot-frame coordinates to camera coordinates.
    #[must_use]
    pub fn camera_from_robot(&self) -> Isometry3<f64> {
        self.robot_from_camera().inverse()
    }

    /// The trolley frame expressed in the camera frame, for a trolley at `trolley` (planar pose in
    /// the robot frame).
    #[must_use]
    pub fn camera_from_trolley(&self, trolley: &PlanarPose) -> Isometry3<f64> {
        self.camera_from_robot() * trolley.to_isometry()
    }

    /// The planar trolley pose in the robot frame from a trolley-to-camera isometry (e.g. a PnP
    /// result). The heading is that of the trolley's x axis projected on the floor.
    #[must_use]
    pub fn trolley_in_robot(&self, camera_from_trolley: &Isometry3<f64>) -> PlanarPose {
        PlanarPose::from_isometry(&(self.robot_from_camera() * camera_from_trolley))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_axes_match_the_spec() {
        let r = floor_to_camera();
        // forward (floor x) is camera z, left (floor y) is camera -x, up (floor z) is camera -y
        assert!((r * Vector3::x() - Vector3::z()).norm() < 1e-15);
        assert!((r * Vector3::y() + Vector3::x()).norm() < 1e-15);
        assert!((r * Vector3::z() + Vector3::y()).norm() < 1e-15);
    }

    #[test]
    fn planar_pose_round_trips_through_the_camera() {
        let mount = SensorMount::CAMERA;
        let trolley = PlanarPose::new(5.0, -1.0, 2.5);
        let iso = mount.camera_from_trolley(&trolley);
        let back = mount.trolley_in_robot(&iso);
        assert!(back.distance(&trolley) < 1e-12);
        assert!(back.heading_error(&trolley) < 1e-12);
        // the trolley origin is 0.8 m below the camera: camera y (down) = +0.8
        assert!((iso.translation.vector.y - 0.8).abs() < 1e-12);
    }

    #[test]
    fn compose_and_inverse_are_consistent() {
        let a = PlanarPose::new(1.0, 2.0, 0.7);
        let b = PlanarPose::new(-0.5, 0.3, -2.0);
        let ab = a.compose(&b);
        let back = a.inverse().compose(&ab);
        assert!(back.distance(&b) < 1e-12 && back.heading_error(&b) < 1e-12);
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
    }
}
