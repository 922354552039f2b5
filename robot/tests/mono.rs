//! The long-range pipeline on simulated detections: noise, outliers, missing keypoints, errors,
//! determinism, and the evaluation command's outputs.

use robot::perception::camera::{KeypointNoise, PinholeCamera, SimulatedKeypoints};
use robot::perception::epnp::{PnpError, RobustPnpConfig, solve_pnp_robust};
use robot::perception::model::{PlanarPose, SensorMount, trolley_keypoints};
use robot::perception::mono::{MonoConfig, MonoEstimator};

fn estimator() -> MonoEstimator {
    MonoEstimator::new(
        PinholeCamera::REFERENCE,
        SensorMount::CAMERA,
        MonoConfig::default(),
    )
}

#[test]
fn noisy_frames_give_centimetre_poses() {
    let est = estimator();
    let mut sim = SimulatedKeypoints::new(PinholeCamera::REFERENCE, KeypointNoise::default(), 21);
    let mut pos = 0.0;
    let mut yaw = 0.0;
    let mut n = 0.0;
    for k in 0..200 {
        let f = k as f64;
        let truth = PlanarPose::new(
            3.5 + (f * 0.37).sin().abs() * 3.0,
            (f * 0.7).sin(),
            (f * 1.3).sin() * 3.0,
        );
        let Some(obs) = sim.observe(&SensorMount::CAMERA.camera_from_trolley(&truth)) else {
            continue;
        };
        if obs.frame.visible() < 4 {
            continue;
        }
        let e = est.estimate(&obs.frame).unwrap();
        pos += e.trolley.distance(&truth);
        yaw += e.trolley.heading_error(&truth);
        n += 1.0;
    }
    assert!(n > 150.0);
    assert!(pos / n < 0.06, "mean position error {}", pos / n);
    assert!(yaw / n < 0.02, "mean yaw error {}", yaw / n);
}

#[test]
fn one_outlier_keypoint_is_found_and_dropped() {
    let est = estimator();
    let noise = KeypointNoise {
        outlier_frame_rate: 1.0,
        outliers_per_frame: 1,
        self_occlusion: false,
        ..KeypointNoise::default()
    };
    let mut sim = SimulatedKeypoints::new(PinholeCamera::REFERENCE, noise, 22);
    for k in 0..50 {
        let f = k as f64;
        let truth = PlanarPose::new(
            3.0 + (f * 0.31).sin().abs() * 3.0,
            0.3 * (f * 0.9).sin(),
            (f * 1.1).sin() * 3.0,
        );
        let obs = sim
            .observe(&SensorMount::CAMERA.camera_from_trolley(&truth))
            .unwrap();
        let e = est.estimate(&obs.frame).unwrap();
        assert!(
            e.trolley.distance(&truth) < 0.25,
            "frame {k}: {:?} vs {truth:?}",
            e.trolley
        );
        assert!(e.trolley.heading_error(&truth) < 0.1, "frame {k}");
        // a used keypoint is never an outlier that moved far
        for i in 0..6 {
            if obs.outlier[i] && e.used[i] {
                let clean = PinholeCamera::REFERENCE
                    .project(
                        &(SensorMount::CAMERA.camera_from_trolley(&truth) * trolley_keypoints()[i]),
                    )
                    .unwrap();
                let uv = obs.frame.keypoints[i].unwrap().uv;
                assert!(
                    (uv[0] - clean[0]).hypot(uv[1] - clean[1]) < 10.0,
                    "frame {k}: outlier {i} used"
                );
            }
        }
    }
}

#[test]
fn three_bad_keypoints_of_six_have_no_consensus() {
    let pts = trolley_keypoints();
    let truth = SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(5.0, 0.0, 0.4));
    let mut img: Vec<[f64; 2]> = pts
        .iter()
        .map(|p| PinholeCamera::REFERENCE.project(&(truth * p)).unwrap())
        .collect();
    for (k, i) in [0usize, 3, 4].iter().enumerate() {
        img[*i][0] += 60.0 + 25.0 * k as f64;
        img[*i][1] -= 40.0 * (k as f64 - 1.0);
    }
    let r = solve_pnp_robust(
        &pts,
        &img,
        &PinholeCamera::REFERENCE,
        &RobustPnpConfig::default(),
    );
    assert!(matches!(r, Err(PnpError::NoConsensus { .. })), "{r:?}");
    let mut sim = SimulatedKeypoints::new(
        PinholeCamera::REFERENCE,
        KeypointNoise {
            sigma_px: 0.0,
            ..KeypointNoise::default()
        },
        1,
    );
    let mut frame = sim.observe(&truth).unwrap().frame;
    for (kp, uv) in frame.keypoints.iter_mut().zip(&img) {
        if let Some(kp) = kp {
            kp.uv = *uv;
        }
    }
    assert!(matches!(
        estimator().estimate(&frame),
        Err(PnpError::NoConsensus { .. })
    ));
}

#[test]
fn a_nan_pixel_in_a_frame_is_an_error() {
    let truth = SensorMount::CAMERA.camera_from_trolley(&PlanarPose::new(4.0, 0.0, 0.0));
    let mut sim = SimulatedKeypoints::new(PinholeCamera::REFERENCE, KeypointNoise::default(), 2);
    let mut frame = sim.observe(&truth).unwrap().frame;
    if let Some(kp) = frame.keypoints[2].as_mut() {
        kp.uv[0] = f64::NAN;
    }
    assert_eq!(
        estimator().estimate(&frame),
        Err(PnpError::NonFinitePixel { index: 2 })
    );
}

#[test]
fn the_evaluation_is_deterministic_for_a_seed() {
    let opts = robot::eval::PerceptionEvalOptions {
        seed: 5,
        trials: 40,
        sigma_px: 2.0,
        outlier_rate: 0.2,
        lidar_trials: 10,
    };
    let (mut d1, mut d2) = (Vec::new(), Vec::new());
    let a = robot::eval::eval_perception(&opts, &mut d1);
    let b = robot::eval::eval_perception(&opts, &mut d2);
    let strip = |r: &robot::eval::PerceptionReport| {
        let mut v = serde_json::to_value(r).unwrap();
        // timings differ from run to run
        fn clear(v: &mut serde_json::Value) {
            match v {
                serde_json::Value::Object(m) => {
                    m.remove("mean_time_us");
                    m.remove("mean_cpu_us");
                    m.values_mut().for_each(clear);
                }
                serde_json::Value::Array(a) => a.iter_mut().for_each(clear),
                _ => {}
            }
        }
        clear(&mut v);
        v
    };
    assert_eq!(strip(&a), strip(&b));
    assert_eq!(robot::eval::dump_json(&d1), robot::eval::dump_json(&d2));
}

#[test]
fn all_keypoints_on_one_pixel_is_an_error() {
    // no pose at a finite distance puts six separated points on one pixel
    let pts = trolley_keypoints();
    let img = [[640.0, 360.0]; 6];
    let r = robot::perception::epnp::solve_pnp(
        &pts,
        &img,
        &PinholeCamera::REFERENCE,
        &Default::default(),
    );
    assert!(matches!(r, Err(PnpError::Degenerate(_))), "{r:?}");
    let r = robot::perception::epnp::epnp(&pts, &img, &PinholeCamera::REFERENCE);
    assert!(matches!(r, Err(PnpError::Degenerate(_))), "{r:?}");
}
