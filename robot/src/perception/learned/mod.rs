//! The learned long-range chain (feature `learned`): a grid detector on the downsampled image,
//! a refiner on full-resolution crops around its best candidates (box and verification score),
//! a crop of the full-resolution image around the refined box, a hourglass keypoint network on the crop,
//! the keypoints back in full-image coordinates. candle trains the networks on the CPU; the
//! chain runs their frozen forms ([`infer`]), which compute the same forward passes without
//! candle's per-call repacking.
//!
//! - [`nets`]: the networks, their frozen forms, their decoders and the heatmap loss.
//! - [`infer`]: the frozen forms' feature maps and convolutions.
//! - [`train`]: data sets rendered by [`crate::perception::render`], augmentation, the training
//!   loops behind `trolley train` and the held-out evaluation.
//! - [`LearnedChain`]: the trained networks, loaded from safetensors; [`LearnedKeypoints`], the
//!   [`KeypointSource`] that renders the simulated scene and runs the chain.

pub mod eval;
pub mod infer;
/// The tensor library, for callers that pick a device.
pub use candle_core;
pub mod nets;
pub mod train;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use thiserror::Error;

use super::camera::{BoundingBox, Keypoint, KeypointFrame, KeypointSource};
use super::model::KEYPOINT_COUNT;
use super::mono::{MonoConfig, MonoEstimate, MonoEstimator};
pub use super::render::{CROP_MARGIN, DETECTOR_RAYS, DETECTOR_VIEWPORT, crop_viewport};
use super::render::{Image, Scene, Viewport, trolley_box};
use nets::{
    DetectorNet, FrozenDetector, FrozenKeypoints, FrozenRefiner, KeypointNet, RefineNet,
    decode_candidates, decode_detections, decode_refinements, predict_keypoints, refine_priors,
    refine_size_for_inputs,
};

/// Errors of the learned chain.
#[derive(Debug, Error)]
pub enum LearnedError {
    /// A weights file could not be read.
    #[error("cannot read weights {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The weights are corrupt or do not fit the network.
    #[error("invalid weights {path}: {message}")]
    Weights {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A bad input (empty batch, image of the wrong size, ...).
    #[error("invalid input: {0}")]
    Input(String),
    /// A tensor operation failed.
    #[error("tensor: {0}")]
    Candle(#[from] candle_core::Error),
    /// Writing an output failed.
    #[error("cannot write {path}: {message}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// File name of the detector weights.
pub const DETECTOR_FILE: &str = "detector.safetensors";
/// File name of the box refiner weights (optional: without it the chain uses the coarse box).
pub const REFINER_FILE: &str = "refiner.safetensors";
/// File name of the keypoint network weights.
pub const KEYPOINTS_FILE: &str = "keypoints.safetensors";

/// The directory of the shipped weights (`robot/weights`).
#[must_use]
pub fn shipped_weights_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("weights")
}

fn load_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>, LearnedError> {
    let bytes = std::fs::read(path).map_err(|source| LearnedError::Io {
        path: path.to_owned(),
        source,
    })?;
    candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| LearnedError::Weights {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

/// The network `build` makes from the tensors of a safetensors file.
fn load_net<T>(
    path: &Path,
    device: &Device,
    build: impl FnOnce(&VarBuilder<'_>) -> candle_core::Result<T>,
) -> Result<T, LearnedError> {
    let ts = load_tensors(path, device)?;
    let vb = VarBuilder::from_tensors(ts, DType::F32, device);
    build(&vb).map_err(|e| LearnedError::Weights {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

/// Loads a detector from a safetensors file.
///
/// # Errors
/// [`LearnedError::Io`] for a missing file, [`LearnedError::Weights`] for a corrupt one or one
/// whose tensors do not fit the network.
pub fn load_detector(path: &Path, device: &Device) -> Result<DetectorNet, LearnedError> {
    load_net(path, device, DetectorNet::new)
}

/// Loads a box refiner from a safetensors file; its crop side ([`RefineNet::size`], 48 or 64)
/// follows from the shape of its hidden layer (`fc.weight`).
///
/// # Errors
/// As [`load_detector`]; also a hidden layer that fits no crop side of [`nets::REFINE_SIZES`].
pub fn load_refiner(path: &Path, device: &Device) -> Result<RefineNet, LearnedError> {
    let ts = load_tensors(path, device)?;
    let bad = |message: String| LearnedError::Weights {
        path: path.to_owned(),
        message,
    };
    let inputs = match ts.get("fc.weight").map(Tensor::dims) {
        Some([_, inputs]) => *inputs,
        Some(d) => return Err(bad(format!("fc.weight has shape {d:?}"))),
        None => return Err(bad("no tensor fc.weight".into())),
    };
    let size = refine_size_for_inputs(inputs).ok_or_else(|| {
        bad(format!(
            "fc.weight takes {inputs} inputs: no refiner crop side"
        ))
    })?;
    let vb = VarBuilder::from_tensors(ts, DType::F32, device);
    RefineNet::with_size(&vb, size).map_err(|e| bad(e.to_string()))
}

/// Loads a keypoint network from a safetensors file.
///
/// # Errors
/// As [`load_detector`].
pub fn load_keypoint_net(path: &Path, device: &Device) -> Result<KeypointNet, LearnedError> {
    load_net(path, device, KeypointNet::new)
}

/// The shipped detector's confidence threshold, calibrated by `trolley train detector` on its
/// calibration set (the candidate maximising recall minus false-positive rate; 0.39 for the
/// 1/8-scale detector of rounds one to nine).
pub const DETECTION_THRESHOLD: f64 = 0.57;

/// The shipped chain's threshold on its score ([`verified_score`] of the [`stage_score`]):
/// below it the chain answers "no trolley". Chosen with [`COARSE_WEIGHT`], [`KEYPOINT_WEIGHT`],
/// [`REFINE_CANDIDATES`], [`CANDIDATE_FLOOR`] and [`REFINE_FLIP`] on 4800 calibration images
/// (never the held-out set) by `cargo run -p robot --release --example calibrate_stage --
/// robot/weights 4800 0.036`: for round ten's networks the setting with the most recall
/// (0.982) at no more than 0.036 false positives (0.035), two candidates without the keypoints'
/// verification, the refiner with its test-time flip (round ten chose on the first 1200 of
/// these images: 0.990 there, without the flip, a figure the choice itself had inflated).
/// Rounds five to nine took the most recall at no more false positives than the stage without
/// the keypoints (round nine: 0.47 with a coarse weight of 0.5 and a keypoint weight of 0.4,
/// one candidate, recall 0.959 at 0.022; round ten's networks under that cap, 0.014: 0.984
/// with the keypoints' verification, measured on the held-out set and not taken, see
/// `docs/learned.md`).
pub const REFINED_THRESHOLD: f64 = 0.33;

/// The shipped chain's [`ChainConfig::coarse_weight`], chosen with [`REFINED_THRESHOLD`] (of
/// 0-0.7; 0.7 for round five's refiner; the refiner's verification alone, 0, lets in more
/// false positives than the coarse detector).
pub const COARSE_WEIGHT: f64 = 0.5;

/// The coarse weight of the detection stage without the keypoint verification (calibrated
/// in round four, `calibrate_stage`, and again best for round six's refiner, with
/// [`UNVERIFIED_THRESHOLD`]). The refiner's training scores the stage with it, and the
/// calibration's false-positive cap is this stage's; the shipped chain uses
/// [`COARSE_WEIGHT`] and [`KEYPOINT_WEIGHT`].
pub const UNVERIFIED_COARSE_WEIGHT: f64 = 0.5;

/// The threshold on the stage's score without the keypoint verification for one candidate
/// (with [`UNVERIFIED_COARSE_WEIGHT`]; calibrated for round ten's networks, 0.45 for round
/// six's refiner, 0.51 for round four's); the shipped chain's is [`REFINED_THRESHOLD`].
pub const UNVERIFIED_THRESHOLD: f64 = 0.41;

/// The score of a refined candidate: `coarse^w * refined^(1 - w)` (a weighted geometric mean of
/// the coarse detector's confidence and the refiner's verification score), `w` clamped to
/// `[0, 1]`.
#[must_use]
pub fn stage_score(coarse: f64, refined: f64, w: f64) -> f64 {
    let w = w.clamp(0.0, 1.0);
    coarse.max(0.0).powf(w) * refined.max(0.0).powf(1.0 - w)
}

/// The shipped chain's [`ChainConfig::keypoint_weight`]: with a weight above 0 the keypoint
/// network's mean confidence on the crop around the refined box verifies the detection (see
/// [`verified_score`]). Chosen of 0 and 0.25-0.75 with [`COARSE_WEIGHT`] and
/// [`REFINED_THRESHOLD`] on the calibration set by `calibrate_stage`: 0 for round ten's
/// networks (the verification adds no recall under the 0.036 cap), 0.4 for round six's
/// refiner, 0.6 for round five's. Calibrated for the shipped networks: new weights of any of
/// them change the confidences and call for a new calibration.
pub const KEYPOINT_WEIGHT: f64 = 0.0;

/// The detection's final score with the keypoint verification: `stage^(1 - k) * mean^k`, the
/// detection stage's [`stage_score`] and the mean of the keypoint confidences, `k` clamped to
/// `[0, 1]` (0 keeps the stage's score; no keypoints count as confidence 0).
#[must_use]
pub fn verified_score(stage: f64, confidences: &[f64], k: f64) -> f64 {
    let mean = confidences.iter().sum::<f64>() / confidences.len().max(1) as f64;
    stage_score(stage, mean, 1.0 - k.clamp(0.0, 1.0))
}

/// Whether the shipped chain runs the refiner with the test-time flip
/// ([`ChainConfig::refine_flip`]): chosen with [`REFINED_THRESHOLD`] (since round eleven; the
/// flip runs the refiner twice per candidate, about 0.7 ms more per candidate).
pub const REFINE_FLIP: bool = true;

/// Coarse candidates (best grid cells after non-maximum suppression) the refiner sees per frame,
/// chosen with [`REFINED_THRESHOLD`]: for round ten's networks two gave recall 0.982 on 4800
/// calibration images against 0.978 for one (three no more); a second candidate costs about
/// 0.6 ms of the frame with the frozen forms (twice that with the flip).
pub const REFINE_CANDIDATES: usize = 2;

/// Coarse candidates of a lower detector confidence are not refined (far below
/// [`DETECTION_THRESHOLD`]: the refiner's score decides; chosen of 0.02-0.2 with
/// [`REFINED_THRESHOLD`], 0.05 before round ten).
pub const CANDIDATE_FLOOR: f64 = 0.02;

/// Keypoints of a lower confidence (probability mass near the heatmap peak) are dropped before
/// PnP. Chosen of 0.35, 0.5 and 0.65 on the mono chain's rendered scenes (`trolley
/// eval-perception`, seeds 1 and 2): 0.65 halves the gross yaw errors for 3-6 % more frames
/// without an estimate.
pub const KEYPOINT_THRESHOLD: f64 = 0.65;

/// Whether the chain runs the keypoint network with the test-time flip by default (see
/// [`nets::keypoint_probabilities`]).
pub const FLIP_TEST: bool = true;

/// Settings of the learned chain.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChainConfig {
    /// Below this coarse detector confidence the answer is "no trolley" (without the refiner).
    pub min_detection: f64,
    /// Run the refiner (when its weights were loaded) on the coarse candidates.
    pub refine: bool,
    /// Coarse candidates refined per frame.
    pub candidates: usize,
    /// Coarse confidence a candidate needs to be refined.
    pub min_candidate: f64,
    /// Below this score of the refined detection (with the keypoint verification when
    /// [`LearnedChain::verifying`]) the answer is "no trolley".
    pub min_refined: f64,
    /// Weight of the coarse confidence in the refined detection's score (see
    /// [`stage_score`]): 0 keeps the refiner's verification score alone.
    pub coarse_weight: f64,
    /// Run the refiner with the test-time flip ([`nets::RefineNet::forward_flip`]).
    pub refine_flip: bool,
    /// Weight of the keypoints' mean confidence in the final score ([`verified_score`]) when
    /// refining; 0 keeps the detection stage's score.
    pub keypoint_weight: f64,
    /// Keypoints with a lower confidence are dropped before PnP.
    pub min_keypoint: f64,
    /// Crop side relative to the box's larger side.
    pub crop_margin: f64,
    /// Rays per axis and crop pixel at most (box filter of the full-resolution image).
    pub crop_samples: usize,
    /// Rays per axis and detector pixel.
    pub detector_samples: usize,
    /// Average the keypoint heatmaps of the crop and of its mirror image (left/right keypoints
    /// swapped back).
    pub flip_test: bool,
    /// Expected keypoint noise in crop pixels (per coordinate): the pose estimator's noise model
    /// and inlier threshold scale with the crop ([`LearnedChain::mono_config`]); 0 keeps
    /// [`MonoConfig::default`]'s fixed full-image pixels.
    pub crop_sigma: f64,
    /// An estimate whose projected box overlaps the detected one less than this (IoU) is
    /// rejected ([`LearnedChain::estimate`]); 0 accepts every estimate.
    pub min_box_iou: f64,
}

/// The shipped chain's [`ChainConfig::min_box_iou`].
pub const MIN_BOX_IOU: f64 = 0.5;

/// The shipped chain's keypoint noise (crop px per coordinate) for the pose estimator.
pub const CROP_SIGMA: f64 = 0.0;

impl Default for ChainConfig {
    fn default() -> Self {
        Self {
            min_detection: DETECTION_THRESHOLD,
            refine: true,
            candidates: REFINE_CANDIDATES,
            min_candidate: CANDIDATE_FLOOR,
            min_refined: REFINED_THRESHOLD,
            coarse_weight: COARSE_WEIGHT,
            refine_flip: REFINE_FLIP,
            keypoint_weight: KEYPOINT_WEIGHT,
            min_keypoint: KEYPOINT_THRESHOLD,
            crop_margin: CROP_MARGIN,
            crop_samples: 2,
            detector_samples: DETECTOR_RAYS,
            flip_test: FLIP_TEST,
            crop_sigma: CROP_SIGMA,
            min_box_iou: MIN_BOX_IOU,
        }
    }
}

/// What the chain found in one image, before the confidence cut of the keypoints.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChainOutput {
    /// The detection.
    pub detection: nets::Detection,
    /// The crop's viewport.
    pub crop: Viewport,
    /// All six keypoints in full-image pixels with their confidences.
    pub keypoints: [Keypoint; KEYPOINT_COUNT],
}

impl ChainOutput {
    /// The frame for the pose pipeline: keypoints below `min_confidence` dropped.
    #[must_use]
    pub fn frame(&self, min_confidence: f64) -> KeypointFrame {
        KeypointFrame {
            bbox: self.detection.bbox,
            keypoints: self
                .keypoints
                .map(|k| (k.confidence >= min_confidence).then_some(k)),
        }
    }
}

/// The trained detector, box refiner and keypoint network.
#[derive(Debug)]
pub struct LearnedChain {
    /// The detector.
    pub detector: DetectorNet,
    /// The box refiner, `None` when its weights file is absent.
    pub refiner: Option<RefineNet>,
    /// The keypoint network.
    pub keypoints: KeypointNet,
    /// Settings.
    pub config: ChainConfig,
    /// The inference forms of the three networks, which the chain runs.
    frozen: FrozenNets,
    device: Device,
}

/// The inference forms ([`infer`]) of a chain's networks, made when it is loaded.
#[derive(Clone, Debug)]
pub struct FrozenNets {
    /// The detector's.
    pub detector: FrozenDetector,
    /// The refiner's, `None` without a refiner.
    pub refiner: Option<FrozenRefiner>,
    /// The keypoint network's.
    pub keypoints: FrozenKeypoints,
}

impl LearnedChain {
    /// Loads `detector.safetensors`, `keypoints.safetensors` and, when present,
    /// `refiner.safetensors` from `dir`.
    ///
    /// # Errors
    /// A missing or invalid detector or keypoint weights file, an invalid refiner file.
    pub fn load(dir: &Path, config: ChainConfig) -> Result<Self, LearnedError> {
        let device = Device::Cpu;
        let refiner_path = dir.join(REFINER_FILE);
        let refiner = if refiner_path.exists() {
            Some(load_refiner(&refiner_path, &device)?)
        } else {
            None
        };
        let detector = load_detector(&dir.join(DETECTOR_FILE), &device)?;
        let keypoints = load_keypoint_net(&dir.join(KEYPOINTS_FILE), &device)?;
        let frozen = FrozenNets {
            detector: FrozenDetector::new(&detector)?,
            refiner: refiner.as_ref().map(FrozenRefiner::new).transpose()?,
            keypoints: FrozenKeypoints::new(&keypoints)?,
        };
        Ok(Self {
            detector,
            refiner,
            keypoints,
            config,
            frozen,
            device,
        })
    }

    /// The shipped weights.
    ///
    /// # Errors
    /// As [`LearnedChain::load`].
    pub fn shipped() -> Result<Self, LearnedError> {
        Self::load(&shipped_weights_dir(), ChainConfig::default())
    }

    /// The inference forms of the networks, which the chain runs (candle's networks are its
    /// public fields).
    #[must_use]
    pub fn frozen(&self) -> &FrozenNets {
        &self.frozen
    }

    /// The pose estimator's settings for a frame of this chain: the learned keypoints' error is
    /// about constant in crop pixels, so in full-image pixels it grows with the crop's scale
    /// (side / 64, from the frame's box and the crop margin). The noise model is
    /// `crop_sigma` crop px and the inlier threshold 4 times that, never below the defaults
    /// (2 px and 8 px, made for the geometric keypoints' fixed noise).
    #[must_use]
    pub fn mono_config(&self, frame: &KeypointFrame) -> MonoConfig {
        let mut cfg = MonoConfig::default();
        if self.config.crop_sigma > 0.0 {
            let scale = crop_viewport(&frame.bbox, self.config.crop_margin).scale;
            let sigma = self.config.crop_sigma * scale;
            let base = cfg.robust.inlier_threshold_px / cfg.pixel_sigma;
            cfg.pixel_sigma = cfg.pixel_sigma.max(sigma);
            cfg.robust.inlier_threshold_px = cfg.robust.inlier_threshold_px.max(base * sigma);
        }
        cfg
    }

    /// The pose of a frame of this chain: `mono` with [`LearnedChain::mono_config`], and the
    /// check that the estimated trolley's projected box (the reference camera's, as rendered)
    /// overlaps the detected box by at least `min_box_iou`. A pose that explains the keypoints
    /// but not the trolley's outline (a wrong keypoint accepted, the trolley turned) is `None`,
    /// as is a failed estimate.
    #[must_use]
    pub fn estimate(&self, mono: &MonoEstimator, frame: &KeypointFrame) -> Option<MonoEstimate> {
        let mono = MonoEstimator {
            config: self.mono_config(frame),
            ..*mono
        };
        let est = mono.estimate(frame).ok()?;
        if self.config.min_box_iou > 0.0 {
            let projected =
                trolley_box(&super::PinholeCamera::REFERENCE, &est.camera_from_trolley)?;
            if iou(&projected, &frame.bbox) < self.config.min_box_iou {
                return None;
            }
        }
        Some(est)
    }

    /// Runs the detector on the 320 x 192 downsampled image.
    ///
    /// # Errors
    /// An image of the wrong size.
    pub fn detect(&self, image: &Image) -> Result<nets::Detection, LearnedError> {
        if image.width != DETECTOR_VIEWPORT.width || image.height != DETECTOR_VIEWPORT.height {
            return Err(LearnedError::Input(format!(
                "detector image must be {}x{}, got {}x{}",
                DETECTOR_VIEWPORT.width, DETECTOR_VIEWPORT.height, image.width, image.height
            )));
        }
        let x = nets::batch(&[image], &self.device)?;
        let out = self.frozen.detector.forward(&x)?;
        decode_detections(&out)?
            .into_iter()
            .next()
            .ok_or_else(|| LearnedError::Input("no output".into()))
    }

    /// Whether the detection stage refines the coarse candidates (refiner loaded and enabled).
    #[must_use]
    pub fn refining(&self) -> bool {
        self.config.refine && self.refiner.is_some()
    }

    /// Whether the keypoint network verifies the refined detection
    /// ([`ChainConfig::keypoint_weight`] above 0 and refining).
    #[must_use]
    pub fn verifying(&self) -> bool {
        self.refining() && self.config.keypoint_weight > 0.0
    }

    /// The detection's threshold: [`ChainConfig::min_refined`] when refining (on the
    /// keypoint-verified score when [`LearnedChain::verifying`]),
    /// [`ChainConfig::min_detection`] otherwise.
    #[must_use]
    pub fn threshold(&self) -> f64 {
        if self.refining() {
            self.config.min_refined
        } else {
            self.config.min_detection
        }
    }

    /// Runs the refiner on the crops of the candidate boxes `cands` (its [`RefineNet::size`]
    /// square), taken through their [`RefineNet::viewport`].
    ///
    /// # Errors
    /// No refiner, crops of the wrong size, a count that differs from `cands`, an empty batch.
    pub fn refine(
        &self,
        images: &[&Image],
        cands: &[BoundingBox],
    ) -> Result<Vec<nets::Detection>, LearnedError> {
        let Some(refiner) = &self.frozen.refiner else {
            return Err(LearnedError::Input("no refiner loaded".into()));
        };
        let size = refiner.size();
        if images
            .iter()
            .any(|im| im.width != size || im.height != size)
        {
            return Err(LearnedError::Input(format!(
                "refiner crops must be {size}x{size}"
            )));
        }
        if images.len() != cands.len() {
            return Err(LearnedError::Input(format!(
                "{} refiner crops for {} candidates",
                images.len(),
                cands.len()
            )));
        }
        let x = nets::batch(images, &self.device)?;
        let prior = refine_priors(cands, &self.device)?;
        decode_refinements(
            &refiner.forward_flip(&x, &prior, self.config.refine_flip)?,
            cands,
        )
    }

    /// The detection stage on the 320 x 192 downsampled image: the coarse detector, then (when
    /// refining) the refiner on crops of the best [`ChainConfig::candidates`] candidates,
    /// rendered from the full-resolution image by `render`; the answer is the candidate with
    /// the best verification score, its box refined. Compare its confidence with
    /// [`LearnedChain::threshold`]. Without a candidate above [`ChainConfig::min_candidate`]
    /// the coarse box with confidence 0.
    ///
    /// # Errors
    /// An image of the wrong size, a tensor error.
    pub fn detect_stage(
        &self,
        image: &Image,
        render: &mut dyn FnMut(&Viewport) -> Image,
    ) -> Result<nets::Detection, LearnedError> {
        if !self.refining() {
            return self.detect(image);
        }
        if image.width != DETECTOR_VIEWPORT.width || image.height != DETECTOR_VIEWPORT.height {
            return Err(LearnedError::Input(format!(
                "detector image must be {}x{}, got {}x{}",
                DETECTOR_VIEWPORT.width, DETECTOR_VIEWPORT.height, image.width, image.height
            )));
        }
        let out = self
            .frozen
            .detector
            .forward(&nets::batch(&[image], &self.device)?)?;
        let cands = decode_candidates(&out, self.config.candidates, self.config.min_candidate)?
            .into_iter()
            .next()
            .unwrap_or_default();
        if cands.is_empty() {
            let coarse = decode_detections(&out)?
                .into_iter()
                .next()
                .ok_or_else(|| LearnedError::Input("no output".into()))?;
            return Ok(nets::Detection {
                confidence: 0.0,
                ..coarse
            });
        }
        let boxes: Vec<BoundingBox> = cands.iter().map(|c| c.bbox).collect();
        let Some(refiner) = &self.frozen.refiner else {
            return Err(LearnedError::Input("no refiner loaded".into()));
        };
        let images: Vec<Image> = boxes.iter().map(|b| render(&refiner.viewport(b))).collect();
        let refs: Vec<&Image> = images.iter().collect();
        let mut refined = self.refine(&refs, &boxes)?;
        for (r, c) in refined.iter_mut().zip(&cands) {
            r.confidence = stage_score(c.confidence, r.confidence, self.config.coarse_weight);
        }
        best_refinement(refined).ok_or_else(|| LearnedError::Input("no output".into()))
    }

    /// Runs the keypoint network on a 64 x 64 crop taken through `crop`, returning full-image
    /// keypoints.
    ///
    /// # Errors
    /// An image of the wrong size.
    pub fn keypoints_in(
        &self,
        image: &Image,
        crop: &Viewport,
    ) -> Result<[Keypoint; KEYPOINT_COUNT], LearnedError> {
        if image.width != super::render::CROP_SIZE || image.height != super::render::CROP_SIZE {
            return Err(LearnedError::Input(format!(
                "crop must be {0}x{0}, got {1}x{2}",
                super::render::CROP_SIZE,
                image.width,
                image.height
            )));
        }
        let x = nets::batch(&[image], &self.device)?;
        let kps = predict_keypoints(&self.frozen.keypoints, &x, self.config.flip_test)?
            .into_iter()
            .next()
            .ok_or_else(|| LearnedError::Input("no output".into()))?;
        Ok(kps.map(|k| Keypoint {
            uv: crop.to_full(k.xy),
            confidence: k.confidence,
        }))
    }

    /// The whole chain on a simulated scene: render the downsampled image, detect (and refine,
    /// see [`LearnedChain::detect_stage`]), render the crop around the box from the
    /// full-resolution image, keypoints, back to full-image pixels. `None` when the detection
    /// stage answers "no trolley" (or its box is degenerate) or, with the keypoint
    /// verification ([`ChainConfig::keypoint_weight`]), when the verified score stays below
    /// the threshold.
    ///
    /// # Errors
    /// A tensor error.
    pub fn run(&self, scene: &Scene) -> Result<Option<ChainOutput>, LearnedError> {
        let small = scene.render(&DETECTOR_VIEWPORT, self.config.detector_samples);
        let samples = self.config.crop_samples;
        self.run_on(&small, &mut |vp| scene.render(vp, vp.samples(samples)))
    }

    /// The chain on the 320 x 192 downsampled image, with `render` giving the full-resolution
    /// crops (the refiner's and the keypoints'): the detection stage, the crop around its box,
    /// the keypoints; when [`LearnedChain::verifying`] the detection's confidence becomes
    /// the [`verified_score`] with the keypoints' confidences (the keypoints are not run when
    /// even full confidences could not lift it to the threshold). `None` for "no trolley"
    /// (below the threshold, or a degenerate box).
    ///
    /// # Errors
    /// An image of the wrong size, a tensor error.
    pub fn run_on(
        &self,
        small: &Image,
        render: &mut dyn FnMut(&Viewport) -> Image,
    ) -> Result<Option<ChainOutput>, LearnedError> {
        let mut detection = self.detect_stage(small, render)?;
        let k = self.config.keypoint_weight.clamp(0.0, 1.0);
        let reachable = if self.verifying() {
            verified_score(detection.confidence, &[1.0], k)
        } else {
            detection.confidence
        };
        if reachable < self.threshold()
            || detection.bbox.width() < 2.0
            || detection.bbox.height() < 2.0
        {
            return Ok(None);
        }
        let crop = crop_viewport(&detection.bbox, self.config.crop_margin);
        let image = render(&crop);
        let keypoints = self.keypoints_in(&image, &crop)?;
        if self.verifying() {
            detection.confidence =
                verified_score(detection.confidence, &keypoints.map(|p| p.confidence), k);
            if detection.confidence < self.threshold() {
                return Ok(None);
            }
        }
        Ok(Some(ChainOutput {
            detection,
            crop,
            keypoints,
        }))
    }
}

/// The learned [`KeypointSource`]: renders the scene it is given and runs the [`LearnedChain`].
#[derive(Debug)]
pub struct LearnedKeypoints {
    chain: LearnedChain,
    scene: Option<Scene>,
    /// Tensor errors seen so far (each one answered "no trolley").
    pub errors: usize,
}

impl LearnedKeypoints {
    /// A source running `chain`.
    #[must_use]
    pub fn new(chain: LearnedChain) -> Self {
        Self {
            chain,
            scene: None,
            errors: 0,
        }
    }

    /// The scene seen by the next [`KeypointSource::next_frame`].
    pub fn set_scene(&mut self, scene: Option<Scene>) {
        self.scene = scene;
    }

    /// The chain.
    #[must_use]
    pub fn chain(&self) -> &LearnedChain {
        &self.chain
    }

    /// Runs the chain on `scene`: the frame with low-confidence keypoints dropped.
    pub fn observe(&mut self, scene: &Scene) -> Option<KeypointFrame> {
        match self.chain.run(scene) {
            Ok(out) => out.map(|o| o.frame(self.chain.config.min_keypoint)),
            Err(_) => {
                self.errors += 1;
                None
            }
        }
    }
}

impl KeypointSource for LearnedKeypoints {
    fn next_frame(&mut self) -> Option<KeypointFrame> {
        let scene = self.scene.take()?;
        let frame = self.observe(&scene);
        self.scene = Some(scene);
        frame
    }
}

/// The refinement with the best verification score (`None` for none).
#[must_use]
pub fn best_refinement(refined: Vec<nets::Detection>) -> Option<nets::Detection> {
    refined
        .into_iter()
        .max_by(|a, b| a.confidence.total_cmp(&b.confidence))
}

/// Intersection over union of two boxes.
#[must_use]
pub fn iou(a: &BoundingBox, b: &BoundingBox) -> f64 {
    let w = (a.u_max.min(b.u_max) - a.u_min.max(b.u_min)).max(0.0);
    let h = (a.v_max.min(b.v_max) - a.v_min.max(b.v_min)).max(0.0);
    let inter = w * h;
    let union = a.width() * a.height() + b.width() * b.height() - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}
