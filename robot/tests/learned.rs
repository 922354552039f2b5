//! The shipped networks on small fixed held-out sets (CI never trains), and bad inputs.
#![cfg(feature = "learned")]

use robot::perception::PinholeCamera;
use robot::perception::learned::candle_core::Device;
use robot::perception::learned::train::{
    HELD_OUT_SEED, detector_samples, evaluate_detector, evaluate_keypoints, keypoint_samples,
};
use robot::perception::learned::{
    DETECTOR_FILE, KEYPOINTS_FILE, LearnedChain, LearnedError, load_detector, load_keypoint_net,
    shipped_weights_dir,
};
use robot::perception::model::SensorMount;
use robot::perception::render::{Image, Scene, SceneSampler};

// The shipped networks' held-out level (README "Learned keypoints"), with a margin for the
// smaller set here.
const KP_MEAN_PX: f64 = 2.0;
const KP_WITHIN_3PX: f64 = 0.95;
const DET_RECALL: f64 = 0.98;

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("robot-learned-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn shipped_keypoint_network_is_accurate_on_held_out_crops() {
    let chain = LearnedChain::shipped().unwrap();
    let sampler = SceneSampler {
        range: [1.5, 10.0],
        ..SceneSampler::default()
    };
    let set = keypoint_samples(&sampler, HELD_OUT_SEED, 24, true, 2);
    let m = evaluate_keypoints(&chain.keypoints, &set).unwrap();
    assert!(m.keypoints >= 100, "{m:?}");
    assert!(m.mean_px <= KP_MEAN_PX, "{m:?}");
    assert!(m.within_3px >= KP_WITHIN_3PX, "{m:?}");
}

#[test]
fn shipped_detector_finds_held_out_trolleys() {
    let chain = LearnedChain::shipped().unwrap();
    let set = detector_samples(&SceneSampler::default(), HELD_OUT_SEED, 32, 2);
    let m = evaluate_detector(
        &chain.detector,
        &set,
        [1.0, 8.0],
        chain.config.min_detection,
    )
    .unwrap();
    assert!(m.positives >= 15, "{m:?}");
    assert!(m.recall >= DET_RECALL, "{m:?}");
}

#[test]
fn an_image_without_a_trolley_gives_no_trolley() {
    let chain = LearnedChain::shipped().unwrap();
    let look = SceneSampler::default().sample(11).look;
    let mut found = 0;
    for seed in 0..6u64 {
        let look = robot::perception::render::Look {
            hash: look.hash ^ seed,
            ..look
        };
        let scene = Scene::new(
            None,
            look,
            Vec::new(),
            PinholeCamera::REFERENCE,
            SensorMount::CAMERA,
            seed,
        );
        if chain.run(&scene).unwrap().is_some() {
            found += 1;
        }
    }
    assert_eq!(found, 0);
}

#[test]
fn missing_weights_are_an_error() {
    let err = LearnedChain::load(&tmp("nowhere"), Default::default()).unwrap_err();
    assert!(matches!(err, LearnedError::Io { .. }), "{err}");
}

#[test]
fn corrupt_weights_are_an_error() {
    let path = tmp("corrupt.safetensors");
    std::fs::write(&path, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all").unwrap();
    let err = load_detector(&path, &Device::Cpu).unwrap_err();
    assert!(matches!(err, LearnedError::Weights { .. }), "{err}");
    // a truncated copy of the real file
    let real = std::fs::read(shipped_weights_dir().join(KEYPOINTS_FILE)).unwrap();
    std::fs::write(&path, &real[..real.len() / 2]).unwrap();
    let err = load_keypoint_net(&path, &Device::Cpu).unwrap_err();
    assert!(matches!(err, LearnedError::Weights { .. }), "{err}");
}

#[test]
fn weights_of_the_other_network_are_an_error() {
    let err = load_detector(&shipped_weights_dir().join(KEYPOINTS_FILE), &Device::Cpu).unwrap_err();
    assert!(matches!(err, LearnedError::Weights { .. }), "{err}");
    let err =
        load_keypoint_net(&shipped_weights_dir().join(DETECTOR_FILE), &Device::Cpu).unwrap_err();
    assert!(matches!(err, LearnedError::Weights { .. }), "{err}");
}

#[test]
fn images_of_the_wrong_size_are_an_error() {
    let chain = LearnedChain::shipped().unwrap();
    let err = chain.detect(&Image::new(64, 64)).unwrap_err();
    assert!(matches!(err, LearnedError::Input(_)), "{err}");
    let vp = robot::perception::render::DETECTOR_VIEWPORT;
    let err = chain.keypoints_in(&Image::new(160, 96), &vp).unwrap_err();
    assert!(matches!(err, LearnedError::Input(_)), "{err}");
}
