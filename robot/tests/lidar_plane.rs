//! The short-range pipeline against oracles: RANSAC with half the points outliers, the back-plane
//! pose from simulated scans, and one test per error.

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use robot::perception::lidar::{LidarModel, LidarScene, Obstacle, SimulatedLidar, cluttered_scene};
use robot::perception::model::{BACK_PLANE_X, PlanarPose};
use robot::perception::plane::{
    BackPlaneConfig, EdgeState, PlaneError, RansacConfig, Roi, fit_back_plane, ransac_plane,
};

/// A vertical plane through `(2, 0, 0)` with normal `(cos a, sin a, 0)`, sampled with noise, plus
/// as many uniform outliers in the surrounding box.
fn plane_with_outliers(seed: u64, n: usize, angle: f64) -> (Vec<Point3<f64>>, Vector3<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = Vector3::new(angle.cos(), angle.sin(), 0.0);
    let along = Vector3::new(-angle.sin(), angle.cos(), 0.0);
    let centre = Vector3::new(2.0, 0.0, 0.0);
    let mut pts = Vec::with_capacity(2 * n);
    for _ in 0..n {
        let a: f64 = rng.random_range(-0.3..0.3);
        let z: f64 = rng.random_range(-0.3..0.5);
        let noise: f64 = rng.random_range(-0.01..0.01);
        pts.push(Point3::from(
            centre + along * a + Vector3::z() * z + normal * noise,
        ));
    }
    for _ in 0..n {
        pts.push(Point3::new(
            rng.random_range(1.0..3.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-0.4..0.6),
        ));
    }
    (pts, normal)
}

#[test]
fn ransac_finds_the_plane_with_half_the_points_outliers() {
    for (seed, angle) in [(1u64, 0.0f64), (2, 0.3), (3, -0.5)] {
        let (pts, normal) = plane_with_outliers(seed, 500, angle);
        let fit = ransac_plane(&pts, &RansacConfig::default(), 100).unwrap();
        let err = fit.plane.normal.dot(&normal).abs().min(1.0).acos();
        assert!(err < 0.01, "seed {seed}: normal off by {err} rad");
        // the plane passes through (2, 0, 0)
        assert!(fit.plane.distance(&Point3::new(2.0, 0.0, 0.0)).abs() < 0.005);
        assert!((480..=560).contains(&fit.inliers), "{}", fit.inliers);
    }
}

#[test]
fn ransac_is_deterministic_for_a_seed() {
    let (pts, _) = plane_with_outliers(9, 300, 0.2);
    let a = ransac_plane(&pts, &RansacConfig::default(), 50).unwrap();
    let b = ransac_plane(&pts, &RansacConfig::default(), 50).unwrap();
    assert_eq!(a, b);
}

fn scan(trolley: PlanarPose, obstacles: Vec<Obstacle>, seed: u64) -> Vec<Point3<f64>> {
    let mut lidar = SimulatedLidar::new(LidarModel::REFERENCE, seed);
    lidar.scan(&LidarScene {
        trolley: Some(trolley),
        obstacles,
        floor: true,
    })
}

/// The trolley whose back-plane centre is `range` ahead of the sensor, `lateral` aside, at `yaw`
/// (robot frame), and the same pose in the sensor frame.
fn trolley_at(range: f64, lateral: f64, yaw: f64) -> (PlanarPose, PlanarPose) {
    let m = LidarModel::REFERENCE.mount;
    let in_sensor = PlanarPose::new(
        range - BACK_PLANE_X * yaw.cos(),
        lateral - BACK_PLANE_X * yaw.sin(),
        yaw,
    );
    (
        PlanarPose::new(m.x, m.y, m.yaw).compose(&in_sensor),
        in_sensor,
    )
}

fn config_for(prior: PlanarPose) -> BackPlaneConfig {
    BackPlaneConfig {
        roi: Some(Roi::around(&prior, 0.4, 0.35)),
        prior: Some(prior),
        ..BackPlaneConfig::default()
    }
}

#[test]
fn back_plane_pose_is_millimetre_accurate_when_both_posts_are_seen() {
    for (k, (range, lateral, yaw)) in [
        (1.0, 0.0, 0.0),
        (1.5, 0.08, 0.25),
        (0.7, -0.05, -0.2),
        (1.9, 0.1, 0.3),
    ]
    .into_iter()
    .enumerate()
    {
        let (robot_frame, sensor_frame) = trolley_at(range, lateral, yaw);
        let pts = scan(robot_frame, vec![], 10 + k as u64);
        let est = fit_back_plane(&pts, &config_for(sensor_frame)).unwrap();
        assert_eq!(est.edges, EdgeState::Both, "case {k}");
        let (cx, cy) = sensor_frame.transform_point(BACK_PLANE_X, 0.0);
        let centre_err = (est.centre[0] - cx).hypot(est.centre[1] - cy);
        assert!(centre_err < 0.006, "case {k}: centre off by {centre_err}");
        assert!(
            est.trolley.heading_error(&sensor_frame) < 0.01,
            "case {k}: {:?}",
            est.trolley
        );
        assert!(est.tilt < 0.02 && est.rms < 0.03 && est.inliers > 100);
    }
}

#[test]
fn clutter_beside_the_trolley_does_not_move_the_estimate() {
    let (robot_frame, sensor_frame) = trolley_at(1.2, 0.0, 0.1);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let scene = cluttered_scene(robot_frame, &mut rng);
    let mut obstacles = scene.obstacles;
    // a person just beside the trolley, at the same depth
    let (px, py) = robot_frame.transform_point(BACK_PLANE_X, 0.75);
    obstacles.push(Obstacle::Person {
        x: px,
        y: py,
        heading: 0.0,
    });
    let pts = scan(robot_frame, obstacles, 5);
    let est = fit_back_plane(&pts, &config_for(sensor_frame)).unwrap();
    let (cx, cy) = sensor_frame.transform_point(BACK_PLANE_X, 0.0);
    assert!(
        (est.centre[0] - cx).hypot(est.centre[1] - cy) < 0.006,
        "{est:?}"
    );
    // per-frame yaw noise is about 0.004 rad; a plane pulled towards the person would be off by
    // several hundredths
    assert!(
        est.trolley.heading_error(&sensor_frame) < 0.015,
        "{est:?} vs {sensor_frame:?}"
    );
}

#[test]
fn too_close_for_the_posts_falls_back_to_the_prior_lateral_position() {
    let (robot_frame, sensor_frame) = trolley_at(0.33, 0.04, 0.0);
    let pts = scan(robot_frame, vec![], 6);
    let est = fit_back_plane(&pts, &config_for(sensor_frame)).unwrap();
    assert_eq!(est.edges, EdgeState::Neither);
    assert!(!est.lateral_observable());
    // depth and yaw are still measured
    assert!(est.trolley.heading_error(&sensor_frame) < 0.01);
    let (cx, cy) = sensor_frame.transform_point(BACK_PLANE_X, 0.0);
    assert!((est.centre[0] - cx).hypot(est.centre[1] - cy) < 0.01);
}

#[test]
fn an_empty_cloud_is_an_error() {
    assert_eq!(
        fit_back_plane(&[], &BackPlaneConfig::default()),
        Err(PlaneError::EmptyCloud)
    );
    let nan = vec![Point3::new(f64::NAN, 0.0, 0.0); 10];
    assert_eq!(
        fit_back_plane(&nan, &BackPlaneConfig::default()),
        Err(PlaneError::EmptyCloud)
    );
}

#[test]
fn too_few_points_in_the_roi_is_an_error() {
    let (robot_frame, _) = trolley_at(1.0, 0.0, 0.0);
    let pts = scan(robot_frame, vec![], 7);
    // a region of interest where nothing is
    let roi = Roi {
        x: [5.0, 6.0],
        y: [-0.5, 0.5],
        z: [-0.3, 0.5],
    };
    let r = fit_back_plane(
        &pts,
        &BackPlaneConfig {
            roi: Some(roi),
            ..BackPlaneConfig::default()
        },
    );
    assert!(
        matches!(r, Err(PlaneError::TooFewPoints { got: 0, .. })),
        "{r:?}"
    );
}

#[test]
fn scattered_points_have_no_plane() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let pts: Vec<Point3<f64>> = (0..400)
        .map(|_| {
            Point3::new(
                rng.random_range(0.5..2.5),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.4..0.6),
            )
        })
        .collect();
    let config = BackPlaneConfig {
        min_inliers: 150,
        ..BackPlaneConfig::default()
    };
    let r = fit_back_plane(&pts, &config);
    assert!(matches!(r, Err(PlaneError::NoPlane { .. })), "{r:?}");
}

#[test]
fn a_tilted_plane_is_not_vertical() {
    // the floor alone, seen through a ROI that keeps it
    let mut lidar = SimulatedLidar::new(LidarModel::REFERENCE, 9);
    let pts = lidar.scan(&LidarScene {
        trolley: None,
        obstacles: vec![],
        floor: true,
    });
    let r = fit_back_plane(&pts, &BackPlaneConfig::default());
    assert!(
        matches!(r, Err(PlaneError::NotVertical { tilt_deg }) if tilt_deg > 80.0),
        "{r:?}"
    );
}

#[test]
fn a_wall_wider_than_the_trolley_is_rejected() {
    let wall = Obstacle::Wall {
        a: [1.5, -3.0],
        b: [1.5, 3.0],
        height: 2.5,
    };
    let mut lidar = SimulatedLidar::new(LidarModel::REFERENCE, 10);
    let pts = lidar.scan(&LidarScene {
        trolley: None,
        obstacles: vec![wall],
        floor: true,
    });
    let roi = Roi {
        x: [1.0, 2.0],
        y: [-1.0, 1.0],
        z: [-0.25, 0.5],
    };
    let r = fit_back_plane(
        &pts,
        &BackPlaneConfig {
            roi: Some(roi),
            ..BackPlaneConfig::default()
        },
    );
    assert!(
        matches!(r, Err(PlaneError::TooWide { width }) if width > 0.8),
        "{r:?}"
    );
}

#[test]
fn a_plane_far_from_the_expected_heading_is_rejected() {
    let (robot_frame, sensor_frame) = trolley_at(1.0, 0.0, 0.0);
    let pts = scan(robot_frame, vec![], 11);
    let wrong = PlanarPose::new(sensor_frame.x, sensor_frame.y, 0.6);
    let config = BackPlaneConfig {
        prior: Some(wrong),
        ..config_for(sensor_frame)
    };
    let r = fit_back_plane(&pts, &config);
    assert!(matches!(r, Err(PlaneError::PriorMismatch { .. })), "{r:?}");
}

#[test]
fn invalid_settings_are_errors() {
    let pts = vec![Point3::new(1.0, 0.0, 0.0); 10];
    let bad = BackPlaneConfig {
        cluster_gap: 0.0,
        ..BackPlaneConfig::default()
    };
    assert!(matches!(
        fit_back_plane(&pts, &bad),
        Err(PlaneError::InvalidConfig(_))
    ));
    let bad = RansacConfig {
        threshold: f64::NAN,
        ..RansacConfig::default()
    };
    assert!(matches!(
        ransac_plane(&pts, &bad, 3),
        Err(PlaneError::InvalidConfig(_))
    ));
}

#[test]
fn a_plane_far_from_the_expected_position_is_rejected() {
    let (robot_frame, sensor_frame) = trolley_at(1.0, 0.0, 0.0);
    let pts = scan(robot_frame, vec![], 12);
    // the ROI still covers the trolley, but the prior says it should be half a metre farther
    let far = PlanarPose::new(sensor_frame.x + 0.5, sensor_frame.y, 0.0);
    let config = BackPlaneConfig {
        prior: Some(far),
        ..config_for(sensor_frame)
    };
    let r = fit_back_plane(&pts, &config);
    assert!(
        matches!(r, Err(PlaneError::PriorMismatch { distance, .. }) if distance > 0.4),
        "{r:?}"
    );
}
