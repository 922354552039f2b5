//! The shipped networks on small fixed held-out sets (CI never trains), and bad inputs.
#![cfg(feature = "learned")]

use robot::perception::camera::{BoundingBox, Keypoint, KeypointFrame};
use robot::perception::learned::candle_core::Device;
use robot::perception::learned::nets::{REFINE_SIZE, REFINE_SIZES};
use robot::perception::learned::train::{
    HELD_OUT_SEED, chain_detections, coarse_detections, detector_samples, evaluate_detections,
    evaluate_detector, evaluate_keypoints, keypoint_samples,
};
use robot::perception::learned::{
    DETECTOR_FILE, KEYPOINTS_FILE, LearnedChain, LearnedError, REFINER_FILE, load_detector,
    load_keypoint_net, load_refiner, shipped_weights_dir,
};
use robot::perception::model::{PlanarPose, SensorMount};
use robot::perception::render::{
    CROP_MARGIN, DETECTOR_RAYS, DETECTOR_VIEWPORT, Image, Scene, SceneSampler, crop_viewport,
};
use robot::perception::{MonoConfig, MonoEstimator, PinholeCamera};

// Regression floors a little below the shipped networks' level on these small fixed sets
// (measured with the test-time flip: 0.98 px mean (0.75 px visible) and 93.8 % within 3 px over
// 144 keypoints; the coarse detector of round ten 22 of 24 trolleys (0.917; round nine's 21),
// 1 false positive in 24 empty images; on the
// README's 500-sample held-out sets the figures there). The recall is below the target
// (98 %), which the detector trained in the time box does not reach; the keypoints' share within
// 3 px meets its 95 % only on the larger sets. The previous keypoint network (round four:
// 1.14 px, 0.80 px visible, 93.1 % here) fails the mean floor, round three's (1.37 px, 0.82 px
// visible, 92.4 %) the mean floor, the one before it (2.35 px, 87.5 % here without the flip)
// the mean and the share floors, a chance-level one (about 25 px, 1-2 % within 3 px,
// recall 0) far off.
const KP_MEAN_PX: f64 = 1.1;
const KP_VISIBLE_MEAN_PX: f64 = 0.8;
const KP_WITHIN_3PX: f64 = 0.92;
const DET_RECALL: f64 = 0.85;
const DET_FALSE_POSITIVES: f64 = 0.05;
// The whole detection stage (coarse detector, refiner on its best candidates) on the first 64
// held-out images: round ten's chain (the 1/4-scale detector, two candidates) 46 of the 48
// trolleys (0.958), mean IoU 0.822; round nine's (round six's 64 x 64 refiner, one candidate,
// the keypoints' verification) 45 (0.938), mean IoU 0.784, so it fails both floors; round
// five's (48 x 48 refiner) 44 (0.917), mean IoU 0.756. On the README's 500-image set recall
// 0.977 (round nine's 0.963).
const STAGE_IMAGES: usize = 64;
const STAGE_RECALL: f64 = 0.95;
const STAGE_MEAN_IOU: f64 = 0.80;
const STAGE_FALSE_POSITIVES: f64 = 0.05;

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("robot-learned-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn shipped_keypoint_network_holds_its_held_out_level() {
    let chain = LearnedChain::shipped().unwrap();
    let sampler = SceneSampler {
        range: [1.5, 10.0],
        ..SceneSampler::default()
    };
    let set = keypoint_samples(&sampler, HELD_OUT_SEED, 24, true, 2);
    let m = evaluate_keypoints(
        &chain.keypoints,
        &set,
        chain.config.min_keypoint,
        chain.config.flip_test,
    )
    .unwrap();
    assert!(m.keypoints >= 100, "{m:?}");
    assert!(m.mean_px <= KP_MEAN_PX, "{m:?}");
    assert!(m.within_3px >= KP_WITHIN_3PX, "{m:?}");
    assert!(m.mean_visible_px <= KP_VISIBLE_MEAN_PX, "{m:?}");
    // the confidence ranks the keypoints: those within 3 px are the more confident ones
    assert!(m.confidence[0] > m.confidence[1] + 0.1, "{m:?}");
}

#[test]
fn side_views_are_not_mistaken_for_their_mirror_image() {
    // a side view and its mirror image differ in where the front is (the basket slopes down to
    // the nose); the previous trolley model differed only by the handle's 5 cm bend and the
    // previous network (on the previous model) put a wheel on the diagonal one for 54 of the
    // 323 held-out keypoints seen from the side, and fails this test (a wheel 40 crop px off
    // at 4 m)
    let chain = LearnedChain::shipped().unwrap();
    let look = SceneSampler::default().sample(11).look;
    let mount = SensorMount::CAMERA;
    for (range, theta) in [(4.0, 1.5), (4.0, -1.6), (6.5, 1.6), (6.5, -1.5)] {
        let trolley = PlanarPose::new(mount.x + range, 0.0, theta);
        let scene = Scene::new(
            Some(trolley),
            look,
            Vec::new(),
            PinholeCamera::REFERENCE,
            mount,
            1,
        );
        let ann = scene.annotate();
        let crop = crop_viewport(&ann.bbox.unwrap(), CROP_MARGIN);
        let image = scene.render(&crop, crop.samples(2));
        let kps = chain.keypoints_in(&image, &crop).unwrap();
        for (k, (kp, truth)) in kps.iter().zip(&ann.keypoints).take(4).enumerate() {
            let (p, q) = (crop.from_full(kp.uv), crop.from_full(*truth));
            let e = (p[0] - q[0]).hypot(p[1] - q[1]);
            assert!(
                e <= 4.0,
                "range {range} yaw {theta}: wheel {k} {e:.1} crop px off"
            );
        }
    }
}

#[test]
fn shipped_detector_holds_its_held_out_recall() {
    let chain = LearnedChain::shipped().unwrap();
    let set = detector_samples(&SceneSampler::default(), HELD_OUT_SEED, 32);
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
fn shipped_detection_stage_holds_its_held_out_recall() {
    let chain = LearnedChain::shipped().unwrap();
    assert!(chain.refining(), "the shipped chain refines its boxes");
    let set = detector_samples(&SceneSampler::default(), HELD_OUT_SEED, STAGE_IMAGES);
    let stage = evaluate_detections(
        &set,
        &chain_detections(&chain, &set).unwrap(),
        [1.0, 8.0],
        chain.threshold(),
    );
    let coarse = evaluate_detections(
        &set,
        &coarse_detections(&chain.detector, &set).unwrap(),
        [1.0, 8.0],
        chain.config.min_detection,
    );
    assert!(stage.positives >= 40, "{stage:?}");
    assert!(stage.recall >= STAGE_RECALL, "{stage:?}");
    assert!(stage.mean_iou >= STAGE_MEAN_IOU, "{stage:?}");
    assert!(stage.recall >= coarse.recall, "{stage:?} {coarse:?}");
    // the refined boxes fit better than the coarse ones
    assert!(stage.mean_iou > coarse.mean_iou, "{stage:?} {coarse:?}");
}

#[test]
fn shipped_detection_stage_mostly_answers_no_trolley_on_empty_images() {
    let chain = LearnedChain::shipped().unwrap();
    let sampler = SceneSampler {
        empty_rate: 1.0,
        ..SceneSampler::default()
    };
    let set = detector_samples(&sampler, HELD_OUT_SEED, 24);
    let m = evaluate_detections(
        &set,
        &chain_detections(&chain, &set).unwrap(),
        [1.0, 8.0],
        chain.threshold(),
    );
    assert_eq!((m.empties, m.positives), (24, 0), "{m:?}");
    assert!(m.false_positive_rate <= STAGE_FALSE_POSITIVES, "{m:?}");
}

#[test]
fn the_refined_box_fits_better_than_the_coarse_one() {
    // one frame through LearnedChain::detect_stage, as the robot runs it
    let chain = LearnedChain::shipped().unwrap();
    let scene = SceneSampler {
        range: [6.0, 8.0],
        empty_rate: 0.0,
        ..SceneSampler::default()
    }
    .sample(HELD_OUT_SEED + 2);
    let truth = scene.annotate().bbox.unwrap();
    let small = scene.render(&DETECTOR_VIEWPORT, DETECTOR_RAYS);
    let coarse = chain.detect(&small).unwrap();
    let mut crops = 0;
    let refined = chain
        .detect_stage(&small, &mut |vp| {
            crops += 1;
            scene.render(vp, vp.samples(2))
        })
        .unwrap();
    assert!(
        (1..=chain.config.candidates).contains(&crops),
        "{crops} crops"
    );
    // and the whole chain (with the keypoints' verification) takes that detection
    let out = chain
        .run_on(&small, &mut |vp| scene.render(vp, vp.samples(2)))
        .unwrap()
        .expect("the chain detects the trolley");
    assert!(out.detection.confidence >= chain.threshold(), "{out:?}");
    assert_eq!(out.detection.bbox, refined.bbox);
    let (qc, qr) = (
        robot::perception::learned::iou(&coarse.bbox, &truth),
        robot::perception::learned::iou(&refined.bbox, &truth),
    );
    // measured: the coarse box 0.637 (the 1/4-scale detector of round ten; the 1/8-scale one
    // missed, 0.485), the refined one 0.826 (0.744 on round six's coarse box)
    assert!(
        qr >= 0.7 && qr > qc + 0.1,
        "coarse IoU {qc:.3}, refined {qr:.3}"
    );
    // without the refiner the stage is the coarse detector
    let mut plain = LearnedChain::shipped().unwrap();
    plain.config.refine = false;
    assert!(!plain.refining());
    let d = plain
        .detect_stage(&small, &mut |_| unreachable!("no crop without the refiner"))
        .unwrap();
    assert_eq!(d, coarse);
    assert_eq!(plain.threshold(), plain.config.min_detection);
}

#[test]
fn a_chain_without_refiner_weights_uses_the_coarse_box() {
    let dir = tmp("no-refiner");
    std::fs::create_dir_all(&dir).unwrap();
    for f in [DETECTOR_FILE, KEYPOINTS_FILE] {
        std::fs::copy(shipped_weights_dir().join(f), dir.join(f)).unwrap();
    }
    let chain = LearnedChain::load(&dir, Default::default()).unwrap();
    assert!(chain.refiner.is_none() && !chain.refining());
    assert_eq!(chain.threshold(), chain.config.min_detection);
    let image = Image::new(REFINE_SIZE, REFINE_SIZE);
    let err = chain.refine(&[&image], &[CANDIDATE_BOX]).unwrap_err();
    assert!(matches!(err, LearnedError::Input(_)), "{err}");
    // a corrupt refiner file beside them is an error, not a silent fallback
    std::fs::write(dir.join(REFINER_FILE), b"not safetensors").unwrap();
    let err = LearnedChain::load(&dir, Default::default()).unwrap_err();
    assert!(matches!(err, LearnedError::Weights { .. }), "{err}");
}

const CANDIDATE_BOX: BoundingBox = BoundingBox {
    u_min: 100.0,
    v_min: 100.0,
    u_max: 200.0,
    v_max: 180.0,
};

#[test]
fn the_stage_score_weighs_the_coarse_confidence_and_the_verification() {
    use robot::perception::learned::stage_score;
    assert_eq!(stage_score(0.2, 0.9, 0.0), 0.9);
    assert_eq!(stage_score(0.2, 0.9, 1.0), 0.2);
    assert!((stage_score(0.25, 0.64, 0.5) - 0.4).abs() < 1e-12);
    // weights outside [0, 1] are clamped, negative inputs count as 0
    assert_eq!(stage_score(0.2, 0.9, -1.0), 0.9);
    assert_eq!(stage_score(0.2, 0.9, 3.0), 0.2);
    assert_eq!(stage_score(-0.1, 0.9, 0.5), 0.0);
}

#[test]
fn the_verified_score_weighs_the_stage_and_the_mean_keypoint_confidence() {
    use robot::perception::learned::verified_score;
    assert_eq!(verified_score(0.3, &[0.5, 0.7], 0.0), 0.3);
    assert!((verified_score(0.3, &[0.5, 0.7], 1.0) - 0.6).abs() < 1e-12);
    assert!((verified_score(0.25, &[0.64], 0.5) - 0.4).abs() < 1e-12);
    // no keypoints count as confidence 0, weights are clamped to [0, 1]
    assert_eq!(verified_score(0.3, &[], 0.5), 0.0);
    assert_eq!(verified_score(0.3, &[0.9], -2.0), 0.3);
    assert!((verified_score(0.3, &[0.9], 4.0) - 0.9).abs() < 1e-12);
}

#[test]
fn the_keypoints_verify_the_chains_detection() {
    // LearnedChain::run_on: the detection's confidence is the stage's score verified by the
    // mean keypoint confidence; with keypoint weight 0 (the shipped chain's since round ten)
    // it is the stage's score itself
    use robot::perception::learned::verified_score;
    let mut chain = LearnedChain::shipped().unwrap();
    chain.config.keypoint_weight = 0.4;
    assert!(chain.verifying());
    let scene = SceneSampler {
        range: [3.0, 6.0],
        empty_rate: 0.0,
        ..SceneSampler::default()
    }
    .sample(HELD_OUT_SEED + 3);
    let small = scene.render(&DETECTOR_VIEWPORT, DETECTOR_RAYS);
    let mut render = |vp: &robot::perception::render::Viewport| scene.render(vp, vp.samples(2));
    let stage = chain.detect_stage(&small, &mut render).unwrap();
    let out = chain.run_on(&small, &mut render).unwrap().unwrap();
    let confidences = out.keypoints.map(|k| k.confidence);
    let expected = verified_score(stage.confidence, &confidences, chain.config.keypoint_weight);
    assert!(
        (out.detection.confidence - expected).abs() < 1e-9,
        "{out:?} {stage:?}"
    );
    assert_eq!(out.detection.bbox, stage.bbox);
    chain.config.keypoint_weight = 0.0;
    assert!(!chain.verifying());
    let plain = chain.run_on(&small, &mut render).unwrap().unwrap();
    assert!((plain.detection.confidence - stage.confidence).abs() < 1e-9);
    // a stage score that no keypoint confidence could lift to the threshold: no keypoint crop
    chain.config.keypoint_weight = 0.5;
    chain.config.min_refined = stage.confidence.sqrt() + 1e-6;
    let mut crops = 0;
    let none = chain
        .run_on(&small, &mut |vp| {
            crops += 1;
            scene.render(vp, vp.samples(2))
        })
        .unwrap();
    assert!(none.is_none());
    assert_eq!(crops, chain.config.candidates, "only the refiner's crops");
}

#[test]
fn a_refiner_of_either_crop_side_loads_with_its_side() {
    use robot::perception::learned::candle_core::DType;
    use robot::perception::learned::nets::RefineNet;
    let dir = tmp("refiner-sides");
    std::fs::create_dir_all(&dir).unwrap();
    for size in REFINE_SIZES {
        let varmap = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let net = RefineNet::with_size(&vb, size).unwrap();
        assert_eq!(net.size(), size);
        let path = dir.join(format!("refiner{size}.safetensors"));
        varmap.save(&path).unwrap();
        let loaded = load_refiner(&path, &Device::Cpu).unwrap();
        assert_eq!(loaded.size(), size);
        // it runs on crops of its side only
        let x = robot::perception::learned::nets::batch(&[&Image::new(size, size)], &Device::Cpu)
            .unwrap();
        let prior = robot::perception::learned::nets::refine_priors(&[CANDIDATE_BOX], &Device::Cpu)
            .unwrap();
        assert_eq!(loaded.forward(&x, &prior).unwrap().dims(), &[1, 5]);
        let other = if size == 64 { 48 } else { 64 };
        let y = robot::perception::learned::nets::batch(&[&Image::new(other, other)], &Device::Cpu)
            .unwrap();
        assert!(loaded.forward(&y, &prior).is_err());
    }
    // a crop side that no refiner has is an error
    let varmap = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    assert!(RefineNet::with_size(&vb, 40).is_err());
    // the keypoint network's file is no refiner (no fc.weight)
    let err = load_refiner(&shipped_weights_dir().join(KEYPOINTS_FILE), &Device::Cpu).unwrap_err();
    assert!(matches!(err, LearnedError::Weights { .. }), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn refiner_crops_of_the_wrong_size_are_an_error() {
    let chain = LearnedChain::shipped().unwrap();
    let vp = CANDIDATE_BOX;
    let size = chain.refiner.as_ref().unwrap().size();
    let wrong = if size == 64 { 48 } else { 64 };
    let err = chain
        .refine(&[&Image::new(wrong, wrong)], &[vp])
        .unwrap_err();
    assert!(matches!(err, LearnedError::Input(_)), "{err}");
    // as many crops as viewports
    let image = Image::new(size, size);
    let err = chain.refine(&[&image], &[vp, vp]).unwrap_err();
    assert!(matches!(err, LearnedError::Input(_)), "{err}");
    assert!(chain.refine(&[], &[]).is_err());
    assert_eq!(chain.refine(&[&image], &[vp]).unwrap().len(), 1);
    let err = load_refiner(&shipped_weights_dir().join(DETECTOR_FILE), &Device::Cpu).unwrap_err();
    assert!(matches!(err, LearnedError::Weights { .. }), "{err}");
}

#[test]
fn shipped_detector_mostly_answers_no_trolley_on_empty_images() {
    let chain = LearnedChain::shipped().unwrap();
    let sampler = SceneSampler {
        empty_rate: 1.0,
        ..SceneSampler::default()
    };
    let set = detector_samples(&sampler, HELD_OUT_SEED, 24);
    let m = evaluate_detector(
        &chain.detector,
        &set,
        [1.0, 8.0],
        chain.config.min_detection,
    )
    .unwrap();
    assert_eq!((m.empties, m.positives), (24, 0), "{m:?}");
    assert!(m.false_positive_rate <= DET_FALSE_POSITIVES, "{m:?}");
}

#[test]
fn images_without_a_trolley_score_lower_than_images_with_one() {
    let chain = LearnedChain::shipped().unwrap();
    let look = SceneSampler::default().sample(11).look;
    let sampler = SceneSampler {
        range: [1.0, 8.0],
        empty_rate: 0.0,
        ..SceneSampler::default()
    };
    let (mut empty, mut full) = (0.0, 0.0);
    let n = 8;
    for seed in 0..n as u64 {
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
        empty += chain
            .detect(&scene.render(&DETECTOR_VIEWPORT, DETECTOR_RAYS))
            .unwrap()
            .confidence;
        let with = sampler.sample(HELD_OUT_SEED + seed);
        full += chain
            .detect(&with.render(&DETECTOR_VIEWPORT, DETECTOR_RAYS))
            .unwrap()
            .confidence;
    }
    assert!(
        empty < full,
        "mean confidence without {} with {}",
        empty / n as f64,
        full / n as f64
    );
}

#[test]
fn below_the_detection_threshold_the_answer_is_no_trolley() {
    let mut chain = LearnedChain::shipped().unwrap();
    let scene = SceneSampler::default().sample(3);
    assert!(scene.annotate().bbox.is_some());
    assert!(chain.run(&scene).unwrap().is_some());
    chain.config.min_refined = 1.01;
    assert!(chain.run(&scene).unwrap().is_none());
    // without the refiner the coarse threshold decides
    chain.config.refine = false;
    assert!(chain.run(&scene).unwrap().is_some());
    chain.config.min_detection = 1.01;
    assert!(chain.run(&scene).unwrap().is_none());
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
    let err = chain
        .keypoints_in(
            &Image::new(DETECTOR_VIEWPORT.width, DETECTOR_VIEWPORT.height),
            &DETECTOR_VIEWPORT,
        )
        .unwrap_err();
    assert!(matches!(err, LearnedError::Input(_)), "{err}");
}

#[test]
fn the_test_time_flip_is_mirror_symmetric() {
    // averaging a crop's heatmaps with those of its mirror image makes the prediction
    // equivariant: the mirrored crop gives the mirrored keypoints, left and right swapped
    use robot::perception::learned::nets::{FLIP_PARTNER, batch, predict_keypoints};
    let chain = LearnedChain::shipped().unwrap();
    let scene = SceneSampler {
        range: [3.0, 6.0],
        empty_rate: 0.0,
        ..SceneSampler::default()
    }
    .sample(HELD_OUT_SEED + 5);
    let crop = crop_viewport(&scene.annotate().bbox.unwrap(), CROP_MARGIN);
    let image = scene.render(&crop, crop.samples(2));
    let mirror = image.flipped();
    let both = batch(&[&image, &mirror], &Device::Cpu).unwrap();
    let kps = predict_keypoints(&chain.keypoints, &both, true).unwrap();
    let size = image.width as f64;
    for (k, &p) in FLIP_PARTNER.iter().enumerate() {
        let (a, b) = (kps[0][k], kps[1][p]);
        assert!(
            (a.xy[0] - (size - b.xy[0])).abs() < 1e-3,
            "{k}: {a:?} {b:?}"
        );
        assert!((a.xy[1] - b.xy[1]).abs() < 1e-3, "{k}: {a:?} {b:?}");
        assert!(
            (a.confidence - b.confidence).abs() < 1e-4,
            "{k}: {a:?} {b:?}"
        );
    }
    // without the flip the network alone is not exactly symmetric
    let plain = predict_keypoints(&chain.keypoints, &both, false).unwrap();
    let asym = FLIP_PARTNER
        .iter()
        .enumerate()
        .map(|(k, &p)| (plain[0][k].xy[0] - (size - plain[1][p].xy[0])).abs())
        .fold(0.0, f64::max);
    assert!(asym > 1e-3, "{asym}");
}

#[test]
fn the_refiners_test_time_flip_is_mirror_symmetric() {
    // the refiner with the flip: a crop and its mirror image get the same verification and
    // size corrections and opposite horizontal shifts (the candidate is the crop's centre)
    use robot::perception::learned::nets::{batch, refine_priors, refine_viewport};
    let chain = LearnedChain::shipped().unwrap();
    let refiner = chain.refiner.as_ref().unwrap();
    let scene = SceneSampler {
        range: [4.0, 7.0],
        empty_rate: 0.0,
        ..SceneSampler::default()
    }
    .sample(HELD_OUT_SEED + 7);
    let cand = scene.annotate().bbox.unwrap();
    let vp = refine_viewport(&cand, refiner.size());
    let image = scene.render(&vp, vp.samples(2));
    let x = batch(&[&image, &image.flipped()], &Device::Cpu).unwrap();
    let prior = refine_priors(&[cand, cand], &Device::Cpu).unwrap();
    let flip: Vec<Vec<f32>> = refiner
        .forward_flip(&x, &prior, true)
        .unwrap()
        .to_vec2()
        .unwrap();
    for k in 0..5 {
        let sign = if k == 1 { -1.0 } else { 1.0 };
        assert!(
            (flip[0][k] - sign * flip[1][k]).abs() < 1e-5,
            "{k}: {:?}",
            flip
        );
    }
    // without it the network alone is not exactly symmetric, and forward_flip(false) is it
    let plain: Vec<Vec<f32>> = refiner
        .forward_flip(&x, &prior, false)
        .unwrap()
        .to_vec2()
        .unwrap();
    let direct: Vec<Vec<f32>> = refiner.forward(&x, &prior).unwrap().to_vec2().unwrap();
    assert_eq!(plain, direct);
    let asym = (0..5)
        .map(|k| {
            let sign = if k == 1 { -1.0 } else { 1.0 };
            (plain[0][k] - sign * plain[1][k]).abs()
        })
        .fold(0.0, f32::max);
    assert!(asym > 1e-4, "{asym}");
}

/// The frame of exactly projected keypoints and the true box of a trolley at `(x, y, theta)`.
fn exact_frame(x: f64, y: f64, theta: f64) -> (PlanarPose, KeypointFrame) {
    let look = SceneSampler::default().sample(11).look;
    let trolley = PlanarPose::new(SensorMount::CAMERA.x + x, y, theta);
    let ann = Scene::new(
        Some(trolley),
        look,
        Vec::new(),
        PinholeCamera::REFERENCE,
        SensorMount::CAMERA,
        1,
    )
    .annotate();
    let frame = KeypointFrame {
        bbox: ann.bbox.unwrap(),
        keypoints: std::array::from_fn(|k| {
            ann.in_image[k].then_some(Keypoint {
                uv: ann.keypoints[k],
                confidence: 1.0,
            })
        }),
    };
    (trolley, frame)
}

#[test]
fn the_pose_estimator_noise_model_grows_with_the_crop() {
    let mut chain = LearnedChain::shipped().unwrap();
    chain.config.crop_sigma = 1.0;
    let defaults = MonoConfig::default();
    // far: a small crop (at most 64 full-image px: one full px per crop px) keeps the defaults
    let (_, far) = exact_frame(9.5, 0.0, 0.0);
    let scale = crop_viewport(&far.bbox, chain.config.crop_margin).scale;
    assert!(scale < 2.0, "{scale}");
    assert_eq!(chain.mono_config(&far), defaults);
    // near: the noise and the inlier threshold in full-image px are the crop's scale times
    // the crop px
    let (_, near) = exact_frame(3.0, 0.0, 0.0);
    let scale = crop_viewport(&near.bbox, chain.config.crop_margin).scale;
    assert!(scale > 3.0, "{scale}");
    let cfg = chain.mono_config(&near);
    assert!((cfg.pixel_sigma - scale).abs() < 1e-9, "{cfg:?}");
    assert!(
        (cfg.robust.inlier_threshold_px - 4.0 * scale).abs() < 1e-9,
        "{cfg:?}"
    );
    chain.config.crop_sigma = 0.0;
    assert_eq!(chain.mono_config(&near), defaults);
}

#[test]
fn an_estimate_that_does_not_explain_the_detected_box_is_rejected() {
    let mut chain = LearnedChain::shipped().unwrap();
    chain.config.min_box_iou = 0.5;
    let mono = MonoEstimator::new(
        PinholeCamera::REFERENCE,
        SensorMount::CAMERA,
        MonoConfig::default(),
    );
    let (truth, frame) = exact_frame(5.0, 0.4, 0.7);
    let est = chain.estimate(&mono, &frame).unwrap();
    assert!(est.trolley.distance(&truth) < 0.01, "{:?}", est.trolley);
    // the same keypoints with a box elsewhere (a wrong pose would project there)
    let w = frame.bbox.width();
    let shifted = KeypointFrame {
        bbox: BoundingBox {
            u_min: frame.bbox.u_min + w,
            u_max: frame.bbox.u_max + w,
            ..frame.bbox
        },
        ..frame
    };
    assert!(chain.estimate(&mono, &shifted).is_none());
    chain.config.min_box_iou = 0.0;
    assert!(chain.estimate(&mono, &shifted).is_some());
}

/// The largest difference between two tensors of one shape, relative to the first's largest
/// magnitude.
fn relative_difference(
    a: &robot::perception::learned::candle_core::Tensor,
    b: &robot::perception::learned::candle_core::Tensor,
) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    let scale = a.iter().fold(0f32, |m, v| m.max(v.abs()));
    let diff = a
        .iter()
        .zip(&b)
        .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    diff / scale.max(1e-12)
}

#[test]
fn the_frozen_networks_compute_what_candle_computes() {
    // the robot runs the inference forms; candle's forward passes are their oracle, on a
    // rendered image (and crops) and on noise, two to a batch
    use robot::perception::learned::candle_core::Tensor;
    use robot::perception::learned::nets::{
        FrozenDetector, FrozenKeypoints, FrozenRefiner, batch, refine_priors, refine_viewport,
    };
    let chain = LearnedChain::shipped().unwrap();
    let scene = SceneSampler {
        range: [3.0, 7.0],
        empty_rate: 0.0,
        ..SceneSampler::default()
    }
    .sample(HELD_OUT_SEED + 11);
    let noise = |shape: (usize, usize, usize, usize)| {
        Tensor::rand(-0.5f32, 0.5, shape, &Device::Cpu).unwrap()
    };
    let pair = |image: &Image| {
        let x = batch(&[image], &Device::Cpu).unwrap();
        let (_, c, h, w) = x.dims4().unwrap();
        Tensor::cat(&[&x, &noise((1, c, h, w))], 0).unwrap()
    };

    let small = scene.render(&DETECTOR_VIEWPORT, DETECTOR_RAYS);
    let x = pair(&small);
    let frozen = FrozenDetector::new(&chain.detector).unwrap();
    let d = relative_difference(
        &chain.detector.forward(&x).unwrap(),
        &frozen.forward(&x).unwrap(),
    );
    assert!(d < 1e-5, "detector {d}");

    let refiner = chain.refiner.as_ref().unwrap();
    let frozen = FrozenRefiner::new(refiner).unwrap();
    let cand = scene.annotate().bbox.unwrap();
    let vp = refine_viewport(&cand, refiner.size());
    let x = pair(&scene.render(&vp, vp.samples(2)));
    let prior = refine_priors(&[cand, cand], &Device::Cpu).unwrap();
    for flip in [false, true] {
        let d = relative_difference(
            &refiner.forward_flip(&x, &prior, flip).unwrap(),
            &frozen.forward_flip(&x, &prior, flip).unwrap(),
        );
        assert!(d < 1e-5, "refiner (flip {flip}) {d}");
    }

    let frozen = FrozenKeypoints::new(&chain.keypoints).unwrap();
    let crop = crop_viewport(&cand, CROP_MARGIN);
    let x = pair(&scene.render(&crop, crop.samples(2)));
    let d = relative_difference(
        &chain.keypoints.forward(&x).unwrap(),
        &frozen.forward(&x).unwrap(),
    );
    assert!(d < 1e-5, "keypoints {d}");

    // and they refuse inputs of the wrong shape
    assert!(frozen.forward(&noise((1, 3, 32, 32))).is_err());
    assert!(frozen.forward(&noise((1, 4, 64, 64))).is_err());
    let detector = FrozenDetector::new(&chain.detector).unwrap();
    assert!(detector.forward(&noise((1, 3, 192, 300))).is_err());
    assert!(detector.forward(&noise((1, 1, 192, 320))).is_err());
    let refiner = FrozenRefiner::new(refiner).unwrap();
    assert!(
        refiner
            .forward_flip(&noise((1, 3, 32, 32)), &prior, false)
            .is_err()
    );
    let one_prior = refine_priors(&[cand], &Device::Cpu).unwrap();
    assert!(
        refiner.forward_flip(&x, &one_prior, false).is_err(),
        "two crops, one prior"
    );
}
