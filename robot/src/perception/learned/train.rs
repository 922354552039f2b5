//! Data sets, augmentation, training and held-out evaluation of the two networks.
//!
//! Every sample is rendered from a seeded [`Scene`]; the held-out sets use seeds of their own
//! ([`HELD_OUT_SEED`]), disjoint from any training seed below 2^40.

use candle_core::{D, DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::nets::{
    self, BOX_REF, CropKeypoint, Detection, DetectorNet, DetectorPass, GRID_H, GRID_STRIDE, GRID_W,
    HEATMAP, KeypointNet, KeypointPass, REFINE_SIZE, REFINE_SIZES, RefineNet, RefinerPass,
    crop_to_heatmap, decode_candidates, decode_detections, decode_refinements, predict_keypoints,
    refine_priors, refine_target, refine_viewport, spatial_softmax_loss,
};
use super::{LearnedError, iou};
use crate::noise::{standard_normal, uniform};
use crate::perception::camera::{BoundingBox, PinholeCamera};
use crate::perception::model::KEYPOINT_COUNT;
use crate::perception::render::{
    CROP_MARGIN, CROP_SIZE, DETECTOR_RAYS, DETECTOR_VIEWPORT, Image, Scene, SceneSampler, Viewport,
    crop_viewport,
};

/// Base seed of the held-out sets.
pub const HELD_OUT_SEED: u64 = 1 << 41;
/// Base seed of the detector's calibration set (threshold choice), disjoint from the held-out
/// and training seeds.
pub const CALIBRATION_SEED: u64 = 3 << 41;

/// Base seed of the keypoint network's validation set, on which `trolley train keypoints`
/// chooses the checkpoint it keeps; disjoint from the held-out set, which is never used to
/// choose (rounds one to three validated on the held-out set's first crops).
pub const KEYPOINT_VALIDATION_SEED: u64 = 5 << 41;

/// Offset of the base seed of the detector's extra close-range training images.
pub const CLOSE_RANGE_SEED: u64 = 1 << 40;

/// Offset of the base seed of the extra far-range training scenes ([`TrainConfig::far`]).
pub const FAR_RANGE_SEED: u64 = 7 << 40;

/// Range of the extra far-range training scenes (m): where the detection stage misses most
/// after the close range.
pub const FAR_RANGE: [f64; 2] = [5.0, 8.5];

/// The far-range training scenes' sampler.
fn far_sampler() -> SceneSampler {
    SceneSampler {
        range: FAR_RANGE,
        empty_rate: 0.0,
        ..SceneSampler::default()
    }
}

/// Offset of the base seed of the refiner's training scenes (disjoint from the detector's).
pub const REFINER_SEED: u64 = 5 << 40;

pub use super::nets::FLIP_PARTNER;

/// A detector sample: the downsampled image and the true box (full-image pixels).
#[derive(Clone, Debug)]
pub struct DetectorSample {
    /// The 160 x 96 image.
    pub image: Image,
    /// The true box, `None` without a trolley in view.
    pub bbox: Option<BoundingBox>,
    /// Camera-to-trolley distance (m), 0 without a trolley.
    pub range: f64,
    /// The scene (for the refiner's full-resolution crops).
    pub scene: Scene,
}

/// A keypoint sample: the crop and the true keypoints in crop pixels.
#[derive(Clone, Debug)]
pub struct KeypointSample {
    /// The 64 x 64 crop.
    pub image: Image,
    /// Where the crop lies in the full image.
    pub crop: Viewport,
    /// True keypoints (crop pixels).
    pub keypoints: [[f64; 2]; KEYPOINT_COUNT],
    /// Per keypoint: inside the crop.
    pub in_crop: [bool; KEYPOINT_COUNT],
    /// Per keypoint: not hidden by a solid object.
    pub visible: [bool; KEYPOINT_COUNT],
    /// Camera-to-trolley distance (m).
    pub range: f64,
    /// The trolley's heading relative to the line of sight from the camera, in `(-pi, pi]`:
    /// 0 shows its back (handle side), ±pi its front, ±pi/2 a side.
    pub view_yaw: f64,
}

fn scene_seed(base: u64, i: u64) -> u64 {
    base.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(i.wrapping_mul(0x2545_f491_4f6c_dd1d))
}

/// Runs `f(i)` for `i` in `0..n` on as many threads as candle uses (`RAYON_NUM_THREADS`, at
/// most 2), in order.
fn par_map<T: Send, F: Fn(u64) -> T + Sync>(n: usize, f: F) -> Vec<T> {
    let threads = candle_core::utils::get_num_threads().clamp(1, 2);
    let mut parts: Vec<Vec<(usize, T)>> = Vec::new();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let f = &f;
                s.spawn(move || {
                    (t..n)
                        .step_by(threads)
                        .map(|i| (i, f(i as u64)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for h in handles {
            if let Ok(p) = h.join() {
                parts.push(p);
            }
        }
    });
    let mut all: Vec<(usize, T)> = parts.into_iter().flatten().collect();
    all.sort_by_key(|(i, _)| *i);
    all.into_iter().map(|(_, t)| t).collect()
}

pub(crate) fn view_yaw_of(scene: &crate::perception::render::Scene) -> f64 {
    scene.trolley.map_or(0.0, |t| {
        crate::perception::model::wrap_angle(
            t.theta - (t.y - scene.mount.y).atan2(t.x - scene.mount.x),
        )
    })
}

fn range_of(scene: &crate::perception::render::Scene) -> f64 {
    scene
        .trolley
        .map_or(0.0, |t| (t.x - scene.mount.x).hypot(t.y - scene.mount.y))
}

/// `n` detector samples from the scenes of `sampler` seeded by `base`, rendered with
/// [`DETECTOR_RAYS`].
#[must_use]
pub fn detector_samples(sampler: &SceneSampler, base: u64, n: usize) -> Vec<DetectorSample> {
    par_map(n, |i| {
        let scene = sampler.sample(scene_seed(base, i));
        let ann = scene.annotate();
        DetectorSample {
            image: scene.render(&DETECTOR_VIEWPORT, DETECTOR_RAYS),
            bbox: ann.bbox,
            range: if ann.bbox.is_some() {
                range_of(&scene)
            } else {
                0.0
            },
            scene,
        }
    })
}

/// `n` keypoint samples: scenes of `sampler` with a trolley in view, the crop around the true
/// box; with `jitter` the crop's centre and size are perturbed as a detector would (scale and
/// crop augmentation).
#[must_use]
pub fn keypoint_samples(
    sampler: &SceneSampler,
    base: u64,
    n: usize,
    jitter: bool,
    cap: usize,
) -> Vec<KeypointSample> {
    keypoint_samples_where(sampler, base, n, jitter, cap, |_| true)
}

/// View-yaw sectors ([`view_bin`]) of the keypoint network's focused training crops
/// ([`KeypointEmphasis::focus_share`]): the back (0°), the sides (90°, 270°) and the front
/// (180°), where the held-out errors were largest (a side and its mirror image are one view to
/// the flip augmentation).
pub const FOCUS_VIEWS: [usize; 4] = [0, 2, 4, 6];

/// Camera-to-trolley distances (m) of the focused training crops.
pub const FOCUS_RANGE: [f64; 2] = [4.0, 8.0];

/// Offset of the base seed of the focused training crops (disjoint from the uniform ones).
pub const FOCUS_SEED: u64 = 7 << 40;

/// `n` keypoint samples as [`keypoint_samples`] but with the trolley at [`FOCUS_RANGE`] and
/// its view in one of the [`FOCUS_VIEWS`] sectors (other scenes are drawn again).
#[must_use]
pub fn focused_keypoint_samples(
    sampler: &SceneSampler,
    base: u64,
    n: usize,
    cap: usize,
) -> Vec<KeypointSample> {
    let sampler = SceneSampler {
        range: FOCUS_RANGE,
        ..*sampler
    };
    keypoint_samples_where(&sampler, base, n, true, cap, |scene| {
        FOCUS_VIEWS.contains(&view_bin(view_yaw_of(scene)))
    })
}

/// [`keypoint_samples`] of the scenes `accept` takes (the others are drawn again).
fn keypoint_samples_where(
    sampler: &SceneSampler,
    base: u64,
    n: usize,
    jitter: bool,
    cap: usize,
    accept: impl Fn(&Scene) -> bool + Sync,
) -> Vec<KeypointSample> {
    let sampler = SceneSampler {
        empty_rate: 0.0,
        ..*sampler
    };
    par_map(n, |i| {
        let mut k = 0u64;
        loop {
            let seed = scene_seed(base, i).wrapping_add(k << 48);
            k += 1;
            let scene = sampler.sample(seed);
            if !accept(&scene) {
                continue;
            }
            let ann = scene.annotate();
            let Some(bbox) = ann.bbox else { continue };
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
            let (margin, bbox) = if jitter {
                let side = bbox.width().max(bbox.height());
                let (du, dv) = (
                    0.06 * side * uniform(&mut rng, -1.0, 1.0),
                    0.06 * side * uniform(&mut rng, -1.0, 1.0),
                );
                let s = uniform(&mut rng, 0.9, 1.1);
                let (cu, cv) = (
                    0.5 * (bbox.u_min + bbox.u_max) + du,
                    0.5 * (bbox.v_min + bbox.v_max) + dv,
                );
                let (hw, hh) = (0.5 * bbox.width() * s, 0.5 * bbox.height() * s);
                (
                    CROP_MARGIN * uniform(&mut rng, 0.9, 1.2),
                    BoundingBox {
                        u_min: cu - hw,
                        v_min: cv - hh,
                        u_max: cu + hw,
                        v_max: cv + hh,
                    },
                )
            } else {
                (CROP_MARGIN, bbox)
            };
            let crop = crop_viewport(&bbox, margin);
            let keypoints = ann.keypoints.map(|p| crop.from_full(p));
            let size = CROP_SIZE as f64;
            let in_crop = std::array::from_fn(|j| {
                ann.in_image[j]
                    && (0.0..size).contains(&keypoints[j][0])
                    && (0.0..size).contains(&keypoints[j][1])
            });
            return KeypointSample {
                image: scene.render(&crop, crop.samples(cap)),
                crop,
                keypoints,
                in_crop,
                visible: ann.visible,
                range: range_of(&scene),
                view_yaw: view_yaw_of(&scene),
            };
        }
    })
}

/// Random colour change: contrast, brightness, per-channel gain and a little noise.
fn colour_jitter(data: &mut [f32], plane: usize, rng: &mut ChaCha8Rng) {
    let contrast = uniform(rng, 0.7, 1.3) as f32;
    let bright = uniform(rng, -0.12, 0.12) as f32;
    for c in 0..3 {
        let gain = uniform(rng, 0.8, 1.2) as f32;
        for v in &mut data[c * plane..(c + 1) * plane] {
            *v = (((*v - 0.5) * contrast + 0.5) * gain + bright).clamp(0.0, 1.0);
        }
    }
}

/// Training settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainConfig {
    /// Optimiser steps.
    pub steps: usize,
    /// Samples per step.
    pub batch: usize,
    /// Rendered training samples (reused across steps with augmentation).
    pub samples: usize,
    /// Held-out samples for the validation printed during training.
    pub validation: usize,
    /// Peak learning rate (cosine decay to a twentieth of it).
    pub learning_rate: f64,
    /// Seed of the training data and the batches.
    pub seed: u64,
    /// Validate every this many steps.
    pub validate_every: usize,
    /// Detector: keep the checkpoint best on the calibration set instead of the last one
    /// (the refiner always does since round five).
    pub keep_best: bool,
    /// Detector and refiner: extra training scenes with the trolley at [`FAR_RANGE`] (0 before
    /// round five).
    pub far: usize,
    /// Refiner: the crop side of a refiner trained from scratch (one of [`REFINE_SIZES`];
    /// [`REFINE_SIZE`], 48, before round six); a fine-tune keeps its initial weights' side.
    pub refine_crop: usize,
    /// Detector: weight of the ranking term of the loss (see [`RANK_MARGIN`]): on an image
    /// with a trolley the responsible cell's objectness logit should exceed the most
    /// confident cell's away from it by the margin (0, off, before round seven).
    pub rank_weight: f64,
    /// Detector: share of every batch drawn from the training images whose best cell lies off
    /// the trolley ([`off_trolley_examples`]), refreshed at every validation (0 before round
    /// seven); the rest as before (every second image a hard example).
    pub off_share: f64,
    /// Detector: also save every validated checkpoint beside the output
    /// (`detector-step{N}.safetensors`), for a choice by the whole detection stage
    /// (`calibrate_stage`).
    pub save_checkpoints: bool,
}

impl TrainConfig {
    /// Defaults for the detector.
    #[must_use]
    pub fn detector() -> Self {
        Self {
            steps: 2000,
            batch: 16,
            samples: 4000,
            validation: 300,
            learning_rate: 2e-3,
            seed: 1,
            validate_every: 200,
            far: 0,
            keep_best: false,
            refine_crop: REFINE_SIZE,
            rank_weight: 0.0,
            off_share: 0.0,
            save_checkpoints: false,
        }
    }

    /// Defaults for the box refiner.
    #[must_use]
    pub fn refiner() -> Self {
        Self {
            steps: 3000,
            batch: 32,
            samples: 3000,
            validation: 300,
            learning_rate: 2e-3,
            seed: 1,
            validate_every: 250,
            far: 0,
            keep_best: false,
            refine_crop: REFINE_SIZE,
            rank_weight: 0.0,
            off_share: 0.0,
            save_checkpoints: false,
        }
    }

    /// Defaults for the keypoint network.
    #[must_use]
    pub fn keypoints() -> Self {
        Self {
            steps: 2400,
            batch: 32,
            samples: 6000,
            validation: 200,
            learning_rate: 2e-3,
            seed: 1,
            validate_every: 200,
            far: 0,
            keep_best: false,
            refine_crop: REFINE_SIZE,
            rank_weight: 0.0,
            off_share: 0.0,
            save_checkpoints: false,
        }
    }
}

/// What training reports to its caller (progress bar, log).
pub trait TrainMonitor {
    /// Phase messages (rendering, validation results).
    fn message(&mut self, text: &str);
    /// After each step: the step index and the loss.
    fn step(&mut self, step: usize, loss: f64);
}

fn learning_rate(cfg: &TrainConfig, step: usize) -> f64 {
    let warm = 50.min(cfg.steps / 10).max(1);
    if step < warm {
        return cfg.learning_rate * (step + 1) as f64 / warm as f64;
    }
    let p = (step - warm) as f64 / (cfg.steps - warm).max(1) as f64;
    let lo = cfg.learning_rate / 20.0;
    lo + 0.5 * (cfg.learning_rate - lo) * (1.0 + (std::f64::consts::PI * p).cos())
}

/// One optimiser step of every training loop: the scheduled learning rate, the backward step
/// of `loss`, the progress, and the time of the first steps since `t_start`.
fn optimizer_step(
    cfg: &TrainConfig,
    opt: &mut AdamW,
    monitor: &mut dyn TrainMonitor,
    step: usize,
    t_start: std::time::Instant,
    loss: &Tensor,
) -> Result<(), LearnedError> {
    opt.set_learning_rate(learning_rate(cfg, step));
    opt.backward_step(loss)?;
    monitor.step(step, f64::from(loss.to_scalar::<f32>()?));
    if step == 0 || step == 9 {
        monitor.message(&format!(
            "step {}: {:.1} s since the data was rendered",
            step + 1,
            t_start.elapsed().as_secs_f64()
        ));
    }
    Ok(())
}

/// Whether the training validates after `step`: every `validate_every` steps and after the
/// last.
fn validation_due(cfg: &TrainConfig, step: usize) -> bool {
    (step + 1).is_multiple_of(cfg.validate_every) || step + 1 == cfg.steps
}

/// Prints a detector's or the detection stage's validation: the threshold calibrated on the
/// calibration set (`calib`) and the held-out figures (`held_out`, of `what`) at it.
fn report_calibrated(
    monitor: &mut dyn TrainMonitor,
    step: usize,
    threshold: f64,
    calib: &DetectorMetrics,
    what: &str,
    held_out: &DetectorMetrics,
    kept: bool,
) {
    monitor.message(&format!(
        "step {step}: threshold {threshold:.2} (calibration recall {:.3}, false positives {:.3}); held-out {what}recall@IoU0.5 (1-8 m) {:.3}, mean IoU {:.3}, false positives {:.3}{}",
        calib.recall,
        calib.false_positive_rate,
        held_out.recall,
        held_out.mean_iou,
        held_out.false_positive_rate,
        if kept { " (kept)" } else { "" }
    ));
}

fn adamw(varmap: &VarMap, lr: f64) -> Result<AdamW, LearnedError> {
    Ok(AdamW::new(
        varmap.all_vars(),
        ParamsAdamW {
            lr,
            weight_decay: 1e-4,
            ..ParamsAdamW::default()
        },
    )?)
}

/// Overwrites the freshly initialised variables with the weights in `init`, if given, after
/// `prepare` has adapted the file's tensors to the network (it returns what it did, to report);
/// every variable must be in the file, in its shape.
///
/// # Errors
/// As [`super::load_detector`]: a file that cannot be read, is corrupt, or lacks one of the
/// network's tensors (or has it in another shape); an error of `prepare`.
fn load_init(
    varmap: &VarMap,
    init: Option<&std::path::Path>,
    monitor: &mut dyn TrainMonitor,
    prepare: impl FnOnce(
        &mut std::collections::HashMap<String, Tensor>,
    ) -> candle_core::Result<Option<String>>,
) -> Result<(), LearnedError> {
    let Some(path) = init else {
        return Ok(());
    };
    let bad = |message: String| LearnedError::Weights {
        path: path.to_owned(),
        message,
    };
    let mut tensors = super::load_tensors(path, &Device::Cpu)?;
    if let Some(done) = prepare(&mut tensors).map_err(|e| bad(e.to_string()))? {
        monitor.message(&done);
    }
    let mut varmap = varmap.clone();
    let names: Vec<String> = varmap
        .data()
        .lock()
        .map_err(|_| bad("the network's variables are poisoned".into()))?
        .keys()
        .cloned()
        .collect();
    for name in names {
        let t = tensors
            .get(&name)
            .ok_or_else(|| bad(format!("no tensor {name}")))?;
        varmap.set_one(&name, t).map_err(|e| bad(e.to_string()))?;
    }
    monitor.message(&format!("continuing from {}", path.display()));
    Ok(())
}

/// Starts a detector from `init`'s weights ([`load_init`]). A detector of the first rounds (on
/// the 1/8-scale image: `c1` takes 3 channels, 8 out) is lifted to the folded 1/4-scale input
/// ([`lift_first_detector`]), so that it computes what it computed on the 2 x 2 block means.
///
/// # Errors
/// As [`load_init`].
fn load_detector_init(
    varmap: &VarMap,
    init: Option<&std::path::Path>,
    seed: u64,
    monitor: &mut dyn TrainMonitor,
) -> Result<(), LearnedError> {
    load_init(varmap, init, monitor, |tensors| {
        let first_round = tensors
            .get("c1.weight")
            .is_some_and(|w| w.dims().get(1) == Some(&3));
        if !first_round {
            return Ok(None);
        }
        lift_first_detector(tensors, seed)?;
        Ok(Some(
            "lifted the 1/8-scale detector to the folded 1/4-scale input".into(),
        ))
    })
}

/// Lifts a first-round detector's `c1` (3 → 8 channels on the 1/8-scale image) and `c2` to
/// the folded input of [`DetectorNet`]: each input channel's weights spread over its
/// [`nets::DETECTOR_FOLD`]² sub-pixels divided by their count (the 2 x 2 mean), the added
/// output channels of `c1` small and random (seeded) with zero weights into `c2`, so the
/// lifted network computes the first one's function of the block means.
///
/// # Errors
/// Tensors missing or of other shapes than a first-round detector's.
pub fn lift_first_detector(
    tensors: &mut std::collections::HashMap<String, Tensor>,
    seed: u64,
) -> candle_core::Result<()> {
    let get = |name: &str| {
        tensors
            .get(name)
            .cloned()
            .ok_or_else(|| candle_core::Error::Msg(format!("no tensor {name}")))
    };
    let (w1, b1, w2) = (get("c1.weight")?, get("c1.bias")?, get("c2.weight")?);
    let (old_out, old_in, kh, kw) = w1.dims4()?;
    let (c2_out, c2_in, _, _) = w2.dims4()?;
    let f = nets::DETECTOR_FOLD;
    let new_in = old_in * f * f;
    let new_out = nets::DET_CH1;
    if old_in != 3 || c2_in != old_out || old_out > new_out {
        return Err(candle_core::Error::Msg(format!(
            "not a first-round detector: c1 {old_out}x{old_in}, c2 {c2_out}x{c2_in}"
        )));
    }
    let old = w1.flatten_all()?.to_vec1::<f32>()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x11f7);
    let spread = (2.0 / (new_in * kh * kw) as f64).sqrt() * 0.5;
    let mut lifted = vec![0f32; new_out * new_in * kh * kw];
    for o in 0..new_out {
        for i in 0..new_in {
            for t in 0..kh * kw {
                lifted[(o * new_in + i) * kh * kw + t] = if o < old_out {
                    old[(o * old_in + i / (f * f)) * kh * kw + t] / (f * f) as f32
                } else {
                    (spread * standard_normal(&mut rng)) as f32
                };
            }
        }
    }
    let mut bias = b1.to_vec1::<f32>()?;
    bias.resize(new_out, 0.0);
    let w2v = w2.flatten_all()?.to_vec1::<f32>()?;
    let mut w2_lifted = vec![0f32; c2_out * new_out * kh * kw];
    for o in 0..c2_out {
        for i in 0..old_out {
            for t in 0..kh * kw {
                w2_lifted[(o * new_out + i) * kh * kw + t] = w2v[(o * old_out + i) * kh * kw + t];
            }
        }
    }
    let device = w1.device();
    tensors.insert(
        "c1.weight".into(),
        Tensor::from_vec(lifted, (new_out, new_in, kh, kw), device)?,
    );
    tensors.insert("c1.bias".into(), Tensor::from_vec(bias, new_out, device)?);
    tensors.insert(
        "c2.weight".into(),
        Tensor::from_vec(w2_lifted, (c2_out, new_out, kh, kw), device)?,
    );
    Ok(())
}

fn save(varmap: &VarMap, path: &std::path::Path) -> Result<(), LearnedError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| LearnedError::Write {
            path: dir.to_owned(),
            message: e.to_string(),
        })?;
    }
    varmap.save(path).map_err(|e| LearnedError::Write {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

/// Held-out detector figures.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct DetectorMetrics {
    /// Images with a trolley in view in the range.
    pub positives: usize,
    /// Share of those detected (confidence above the threshold) with IoU >= 0.5.
    pub recall: f64,
    /// Mean IoU of the detections over the positives (0 for a miss).
    pub mean_iou: f64,
    /// Images without a trolley in view.
    pub empties: usize,
    /// Share of those with a detection above the threshold.
    pub false_positive_rate: f64,
}

/// Evaluates the detector on `samples`: recall at IoU >= 0.5 for trolleys at `range`, false
/// positives on empty images.
///
/// # Errors
/// A tensor error.
pub fn evaluate_detector(
    net: &DetectorNet,
    samples: &[DetectorSample],
    range: [f64; 2],
    threshold: f64,
) -> Result<DetectorMetrics, LearnedError> {
    Ok(metrics_at(&score_detector(net, samples, range)?, threshold))
}

/// The detector's held-out results on the trolleys of one range bin (see
/// [`detector_breakdown`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct DetectorBin {
    /// Lower end of the bin (m); the bin is one metre wide.
    pub from: f64,
    /// Trolleys in view in the bin.
    pub positives: usize,
    /// Detected with IoU >= 0.5.
    pub hits: usize,
    /// Missed: confidence below the threshold.
    pub low_confidence: usize,
    /// Missed: confident, but IoU < 0.5.
    pub poor_box: usize,
    /// Of the misses, trolleys whose true box touches the image's edge (truncated).
    pub truncated_misses: usize,
}

/// The detector's results on the trolleys of `samples` at 1-8 m per one-metre bin, with the
/// misses by cause; `dets` are the detections of the samples, in order ([`coarse_detections`]
/// or [`stage_detections`]).
#[must_use]
pub fn detector_breakdown(
    samples: &[DetectorSample],
    dets: &[Detection],
    threshold: f64,
) -> [DetectorBin; 7] {
    let mut bins: [DetectorBin; 7] = std::array::from_fn(|i| DetectorBin {
        from: 1.0 + i as f64,
        ..DetectorBin::default()
    });
    for (s, d) in samples.iter().zip(dets) {
        let Some(b) = s.bbox else { continue };
        if !(1.0..=8.0).contains(&s.range) {
            continue;
        }
        let bin = &mut bins[((s.range - 1.0) as usize).min(6)];
        bin.positives += 1;
        let q = iou(&b, &d.bbox);
        if d.confidence >= threshold && q >= 0.5 {
            bin.hits += 1;
            continue;
        }
        if d.confidence < threshold {
            bin.low_confidence += 1;
        } else {
            bin.poor_box += 1;
        }
        let (edge, cam) = (0.5, crate::perception::PinholeCamera::REFERENCE);
        if b.u_min <= edge
            || b.v_min <= edge
            || b.u_max >= cam.width - edge
            || b.v_max >= cam.height - edge
        {
            bin.truncated_misses += 1;
        }
    }
    bins
}

/// The coarse detector's best cell per sample.
///
/// # Errors
/// A tensor error.
pub fn coarse_detections(
    net: &impl DetectorPass,
    samples: &[DetectorSample],
) -> Result<Vec<Detection>, LearnedError> {
    let device = Device::Cpu;
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(32) {
        let imgs: Vec<&Image> = chunk.iter().map(|s| &s.image).collect();
        out.extend(decode_detections(
            &net.detector_pass(&nets::batch(&imgs, &device)?)?,
        )?);
    }
    Ok(out)
}

/// The whole detection stage per sample with `config`'s settings: the coarse detector's best
/// `candidates` cells of at least `min_candidate` confidence, each refined by `refiner` on its
/// crop (rendered from the sample's scene), the one with the best score ([`super::stage_score`],
/// as [`super::LearnedChain::detect_stage`]); the coarse box with confidence 0 without a
/// candidate.
///
/// # Errors
/// A tensor error.
pub fn stage_detections(
    detector: &impl DetectorPass,
    refiner: &impl RefinerPass,
    samples: &[DetectorSample],
    config: &super::ChainConfig,
) -> Result<Vec<Detection>, LearnedError> {
    let (candidates, min_candidate) = (config.candidates, config.min_candidate);
    let device = Device::Cpu;
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(32) {
        let imgs: Vec<&Image> = chunk.iter().map(|s| &s.image).collect();
        let raw = detector.detector_pass(&nets::batch(&imgs, &device)?)?;
        let coarse = decode_detections(&raw)?;
        let cands = decode_candidates(&raw, candidates, min_candidate)?;
        let jobs: Vec<(usize, BoundingBox, f64)> = cands
            .iter()
            .enumerate()
            .flat_map(|(i, c)| c.iter().map(move |d| (i, d.bbox, d.confidence)))
            .collect();
        let side = refiner.crop_size();
        let crops = par_map(jobs.len(), |j| {
            let (i, b, _) = jobs[j as usize];
            let vp = refine_viewport(&b, side);
            chunk[i].scene.render(&vp, vp.samples(2))
        });
        let mut best: Vec<Detection> = coarse
            .iter()
            .map(|d| Detection {
                confidence: 0.0,
                ..*d
            })
            .collect();
        if !jobs.is_empty() {
            let refs: Vec<&Image> = crops.iter().collect();
            let boxes: Vec<BoundingBox> = jobs.iter().map(|j| j.1).collect();
            let x = nets::batch(&refs, &device)?;
            let prior = refine_priors(&boxes, &device)?;
            let refined = decode_refinements(
                &refiner.refiner_pass(&x, &prior, config.refine_flip)?,
                &boxes,
            )?;
            let mut seen = vec![false; chunk.len()];
            for ((i, _, coarse), mut d) in jobs.iter().zip(refined) {
                d.confidence = super::stage_score(*coarse, d.confidence, config.coarse_weight);
                if !seen[*i] || d.confidence > best[*i].confidence {
                    best[*i] = d;
                    seen[*i] = true;
                }
            }
        }
        out.extend(best);
    }
    Ok(out)
}

/// The detections of `chain`'s detection stage on `samples`: [`stage_detections`] with its
/// settings when it refines (their confidences verified by the keypoints, see
/// [`super::verified_score`], when it [`super::LearnedChain::verifying`]),
/// [`coarse_detections`] otherwise; compare with [`super::LearnedChain::threshold`].
///
/// # Errors
/// A tensor error.
pub fn chain_detections(
    chain: &super::LearnedChain,
    samples: &[DetectorSample],
) -> Result<Vec<Detection>, LearnedError> {
    let frozen = chain.frozen();
    let mut dets = match &frozen.refiner {
        Some(r) if chain.refining() => {
            stage_detections(&frozen.detector, r, samples, &chain.config)?
        }
        _ => return coarse_detections(&frozen.detector, samples),
    };
    if chain.verifying() {
        // the keypoint verification (as LearnedChain::run_on, without its shortcut): every
        // detection with a candidate gets its keypoints' confidences in its score
        let cfg = &chain.config;
        let crops = par_map(samples.len(), |i| {
            let d = &dets[i as usize];
            (d.confidence > 0.0 && d.bbox.width() >= 2.0 && d.bbox.height() >= 2.0).then(|| {
                let crop = crop_viewport(&d.bbox, cfg.crop_margin);
                (
                    crop,
                    samples[i as usize]
                        .scene
                        .render(&crop, crop.samples(cfg.crop_samples)),
                )
            })
        });
        for (d, c) in dets.iter_mut().zip(crops) {
            if let Some((crop, image)) = c {
                let kps = chain.keypoints_in(&image, &crop)?;
                d.confidence = super::verified_score(
                    d.confidence,
                    &kps.map(|k| k.confidence),
                    cfg.keypoint_weight,
                );
            }
        }
    }
    Ok(dets)
}

/// The detection figures of `dets` (the detections of `samples`, in order) at `threshold` for
/// trolleys at `range`.
#[must_use]
pub fn evaluate_detections(
    samples: &[DetectorSample],
    dets: &[Detection],
    range: [f64; 2],
    threshold: f64,
) -> DetectorMetrics {
    metrics_at(&score_detections(samples, dets, range), threshold)
}

/// Held-out keypoint figures (over the keypoints inside their crops).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct KeypointMetrics {
    /// Keypoints evaluated.
    pub keypoints: usize,
    /// Mean error (crop px).
    pub mean_px: f64,
    /// Share within 3 crop px.
    pub within_3px: f64,
    /// Mean error over the visible keypoints only (crop px).
    pub mean_visible_px: f64,
    /// Mean error in full-image pixels.
    pub mean_full_px: f64,
    /// Mean confidence of the keypoints within 3 px / farther off.
    pub confidence: [f64; 2],
    /// Share of the keypoints kept by the confidence cut given to [`evaluate_keypoints`].
    pub kept: f64,
    /// Share of the kept keypoints within 3 crop px.
    pub kept_within_3px: f64,
    /// Mean error of the kept keypoints (crop px).
    pub kept_mean_px: f64,
}

/// Runs `net` on `samples` in batches and calls `f(sample, j, prediction, error)` for every
/// keypoint `j` inside its crop, with the error in crop pixels.
fn for_each_keypoint_error(
    net: &impl KeypointPass,
    samples: &[KeypointSample],
    flip_test: bool,
    mut f: impl FnMut(&KeypointSample, usize, &CropKeypoint, f64),
) -> Result<(), LearnedError> {
    let device = Device::Cpu;
    for chunk in samples.chunks(32) {
        let imgs: Vec<&Image> = chunk.iter().map(|s| &s.image).collect();
        let kps = predict_keypoints(net, &nets::batch(&imgs, &device)?, flip_test)?;
        for (s, k) in chunk.iter().zip(&kps) {
            for (j, kj) in k.iter().enumerate() {
                if s.in_crop[j] {
                    let e = (kj.xy[0] - s.keypoints[j][0]).hypot(kj.xy[1] - s.keypoints[j][1]);
                    f(s, j, kj, e);
                }
            }
        }
    }
    Ok(())
}

/// Evaluates the keypoint network on `samples` (with the test-time flip when `flip_test`, see
/// [`nets::keypoint_probabilities`]); the `kept_*` figures are over the keypoints whose
/// confidence reaches `min_confidence` (the cut before PnP).
///
/// # Errors
/// A tensor error.
pub fn evaluate_keypoints(
    net: &impl KeypointPass,
    samples: &[KeypointSample],
    min_confidence: f64,
    flip_test: bool,
) -> Result<KeypointMetrics, LearnedError> {
    let (mut kept, mut kept_within, mut kept_sum) = (0usize, 0usize, 0.0);
    let mut m = KeypointMetrics::default();
    let (mut sum, mut within, mut vis_sum, mut vis_n, mut full) = (0.0, 0usize, 0.0, 0usize, 0.0);
    let mut conf = [(0.0, 0usize); 2];
    for_each_keypoint_error(net, samples, flip_test, |s, j, kj, e| {
        m.keypoints += 1;
        sum += e;
        full += e * s.crop.scale;
        let near = usize::from(e > 3.0);
        conf[near].0 += kj.confidence;
        conf[near].1 += 1;
        if e <= 3.0 {
            within += 1;
        }
        if kj.confidence >= min_confidence {
            kept += 1;
            kept_sum += e;
            kept_within += usize::from(e <= 3.0);
        }
        if s.visible[j] {
            vis_sum += e;
            vis_n += 1;
        }
    })?;
    let n = m.keypoints.max(1) as f64;
    m.mean_px = sum / n;
    m.within_3px = within as f64 / n;
    m.mean_visible_px = vis_sum / vis_n.max(1) as f64;
    m.mean_full_px = full / n;
    m.confidence = conf.map(|(s, c)| s / c.max(1) as f64);
    m.kept = kept as f64 / n;
    m.kept_within_3px = kept_within as f64 / kept.max(1) as f64;
    m.kept_mean_px = kept_sum / kept.max(1) as f64;
    Ok(m)
}

/// Count, error sum and count within 3 px of a group of keypoints.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    /// Keypoints.
    pub n: usize,
    /// Sum of the errors (crop px).
    pub sum: f64,
    /// Keypoints within 3 crop px.
    pub within: usize,
}

impl ErrorStats {
    fn add(&mut self, e: f64) {
        self.n += 1;
        self.sum += e;
        self.within += usize::from(e <= 3.0);
    }

    /// Mean error (crop px), 0 for an empty group.
    #[must_use]
    pub fn mean(&self) -> f64 {
        self.sum / self.n.max(1) as f64
    }

    /// Share within 3 px, 0 for an empty group.
    #[must_use]
    pub fn within_share(&self) -> f64 {
        self.within as f64 / self.n.max(1) as f64
    }
}

/// Where a keypoint more than 3 px off landed: within 3 px of another true keypoint of the
/// crop (its left/right partner, its front/back counterpart, the diagonal wheel, another one)
/// or elsewhere.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct GrossErrors {
    /// On the left/right partner ([`FLIP_PARTNER`]).
    pub left_right: usize,
    /// On the front/back counterpart (wheels only: rear-left and front-left, ...).
    pub front_back: usize,
    /// On the diagonal wheel (rear-left and front-right, ...).
    pub diagonal: usize,
    /// On another keypoint (a wheel on a handle end, ...).
    pub other_keypoint: usize,
    /// Near no true keypoint.
    pub elsewhere: usize,
}

/// Bins of [`KeypointBreakdown::per_view`]: the view yaw in eight 45° sectors centred on 0
/// (the back), 45°, ..., 180° (the front), ..., -45°.
pub const VIEW_BINS: usize = 8;

/// The held-out keypoint errors broken down by keypoint, view and visibility, and the gross
/// errors by where they landed.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct KeypointBreakdown {
    /// All keypoints inside their crops.
    pub all: ErrorStats,
    /// Per keypoint (rear-left, rear-right, front-left, front-right, handle-left, handle-right).
    pub per_keypoint: [ErrorStats; KEYPOINT_COUNT],
    /// Per view-yaw sector ([`VIEW_BINS`]).
    pub per_view: [ErrorStats; VIEW_BINS],
    /// Keypoints not hidden by a solid object.
    pub visible: ErrorStats,
    /// Keypoints hidden by the trolley's own parts or by a person or box.
    pub hidden: ErrorStats,
    /// Where the visible keypoints more than 3 px off landed.
    pub gross_visible: GrossErrors,
    /// Where the hidden keypoints more than 3 px off landed.
    pub gross_hidden: GrossErrors,
    /// Where the keypoints more than 3 px off landed, per view-yaw sector.
    pub gross_per_view: [GrossErrors; VIEW_BINS],
}

/// The view-yaw sector of `view_yaw` (see [`VIEW_BINS`]).
#[must_use]
pub fn view_bin(view_yaw: f64) -> usize {
    let step = std::f64::consts::TAU / VIEW_BINS as f64;
    ((view_yaw / step).round().rem_euclid(VIEW_BINS as f64) as usize).min(VIEW_BINS - 1)
}

fn classify_gross(
    k: usize,
    pred: [f64; 2],
    truth: &[[f64; 2]; KEYPOINT_COUNT],
    in_crop: &[bool; KEYPOINT_COUNT],
    g: &mut GrossErrors,
) {
    let near = (0..KEYPOINT_COUNT)
        .filter(|&j| j != k && in_crop[j])
        .map(|j| (j, (pred[0] - truth[j][0]).hypot(pred[1] - truth[j][1])))
        .filter(|(_, d)| *d <= 3.0)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(j, _)| j);
    match near {
        Some(j) if j == FLIP_PARTNER[k] => g.left_right += 1,
        Some(j) if k < 4 && j == (k ^ 2) => g.front_back += 1,
        Some(j) if k < 4 && j == 3 - k => g.diagonal += 1,
        Some(_) => g.other_keypoint += 1,
        None => g.elsewhere += 1,
    }
}

/// The keypoint errors of `net` on `samples` broken down (see [`KeypointBreakdown`]), with the
/// test-time flip when `flip_test`.
///
/// # Errors
/// A tensor error.
pub fn keypoint_breakdown(
    net: &impl KeypointPass,
    samples: &[KeypointSample],
    flip_test: bool,
) -> Result<KeypointBreakdown, LearnedError> {
    let mut b = KeypointBreakdown::default();
    for_each_keypoint_error(net, samples, flip_test, |s, j, kj, e| {
        b.all.add(e);
        b.per_keypoint[j].add(e);
        b.per_view[view_bin(s.view_yaw)].add(e);
        let (group, gross) = if s.visible[j] {
            (&mut b.visible, &mut b.gross_visible)
        } else {
            (&mut b.hidden, &mut b.gross_hidden)
        };
        group.add(e);
        if e > 3.0 {
            classify_gross(j, kj.xy, &s.keypoints, &s.in_crop, gross);
            let per_view = &mut b.gross_per_view[view_bin(s.view_yaw)];
            classify_gross(j, kj.xy, &s.keypoints, &s.in_crop, per_view);
        }
    })?;
    Ok(b)
}

/// Indices of the `samples` the detector gets wrong at `threshold` (hard-example mining): a
/// trolley in view detected below it or with IoU < 0.5, an empty image with a detection at or
/// above it.
///
/// # Errors
/// A tensor error.
pub fn hard_examples(
    net: &DetectorNet,
    samples: &[DetectorSample],
    threshold: f64,
) -> Result<Vec<usize>, LearnedError> {
    Ok(mine_examples(net, samples, threshold)?.0)
}

/// Below this IoU with the true box the detector's best cell lies off the trolley: the
/// refiner, which corrects the box of the candidate it is given, cannot recover it.
pub const OFF_TROLLEY_IOU: f64 = 0.3;

/// The margin (objectness logits) by which the ranking term wants the responsible cell above
/// the most confident cell away from the trolley ([`TrainConfig::rank_weight`]).
pub const RANK_MARGIN: f64 = 1.0;

/// The indices of the samples with a trolley on which `net`'s best cell lies off it (IoU with
/// the true box below [`OFF_TROLLEY_IOU`], whatever its confidence).
///
/// # Errors
/// A tensor error.
pub fn off_trolley_examples(
    net: &DetectorNet,
    samples: &[DetectorSample],
) -> Result<Vec<usize>, LearnedError> {
    Ok(mine_examples(net, samples, 0.5)?.1)
}

/// [`hard_examples`] at `threshold` and [`off_trolley_examples`], in one pass.
fn mine_examples(
    net: &DetectorNet,
    samples: &[DetectorSample],
    threshold: f64,
) -> Result<(Vec<usize>, Vec<usize>), LearnedError> {
    let (mut hard, mut off) = (Vec::new(), Vec::new());
    for (i, (s, d)) in samples
        .iter()
        .zip(coarse_detections(net, samples)?)
        .enumerate()
    {
        let wrong = match s.bbox {
            Some(b) => {
                let q = iou(&b, &d.bbox);
                if q < OFF_TROLLEY_IOU {
                    off.push(i);
                }
                d.confidence < threshold || q < 0.5
            }
            None => d.confidence >= threshold,
        };
        if wrong {
            hard.push(i);
        }
    }
    Ok((hard, off))
}

/// The share of the samples with a trolley at `range` on which `net`'s best cell lies on it
/// (IoU with the true box at least [`OFF_TROLLEY_IOU`]), whatever its confidence: what the
/// refiner can start from.
///
/// # Errors
/// A tensor error.
pub fn on_trolley_share(
    net: &DetectorNet,
    samples: &[DetectorSample],
    range: [f64; 2],
) -> Result<f64, LearnedError> {
    let scored = score_detector(net, samples, range)?;
    let (on, all) = scored
        .iter()
        .filter_map(|(_, q)| *q)
        .fold((0usize, 0usize), |(on, all), q| {
            (on + usize::from(q >= OFF_TROLLEY_IOU), all + 1)
        });
    Ok(on as f64 / all.max(1) as f64)
}

/// The detector's training batch: images (augmented), objectness targets and weights, the box
/// targets and the one-hot of the responsible cell. Every second image is drawn from `hard`
/// (indices into `samples`, see [`hard_examples`]) when it is not empty, the others from all
/// of `samples`; with `off` (see [`off_trolley_examples`]) not empty, each image is drawn
/// from it instead with probability `off_share`.
fn detector_batch(
    samples: &[DetectorSample],
    hard: &[usize],
    off: &[usize],
    off_share: f64,
    rng: &mut ChaCha8Rng,
    batch: usize,
    device: &Device,
) -> Result<[Tensor; 5], LearnedError> {
    let (w, h) = (DETECTOR_VIEWPORT.width, DETECTOR_VIEWPORT.height);
    let image_rows = (PinholeCamera::REFERENCE.height / DETECTOR_VIEWPORT.scale) as usize;
    let plane = w * h;
    let cells = GRID_W * GRID_H;
    let mut x = Vec::with_capacity(batch * 3 * plane);
    let mut obj = vec![0f32; batch * cells];
    let mut weight = vec![0f32; batch * cells];
    let mut onehot = vec![0f32; batch * cells];
    let mut target = vec![0f32; batch * 4];
    for b in 0..batch {
        // (no draw without off-trolley examples: the batches of rounds one to six)
        let from_off = off_share > 0.0 && !off.is_empty() && rng.random::<f64>() < off_share;
        let drawn = if from_off {
            off.get(rng.random_range(0..off.len()))
                .copied()
                .filter(|&i| i < samples.len())
        } else {
            None
        };
        let i = match drawn {
            Some(i) => i,
            None => match hard.get(rng.random_range(0..hard.len().max(1))) {
                Some(&i) if b % 2 == 1 && i < samples.len() => i,
                _ => rng.random_range(0..samples.len()),
            },
        };
        let s = &samples[i];
        let flip = rng.random::<bool>();
        let img = if flip {
            s.image.flipped()
        } else {
            s.image.clone()
        };
        let mut data = img.data;
        colour_jitter(&mut data, plane, rng);
        // the rows below the image stay black
        for c in 0..3 {
            for y in image_rows..h {
                for xx in 0..w {
                    data[c * plane + y * w + xx] = 0.0;
                }
            }
        }
        x.extend(data.iter().map(|v| v - 0.5));
        for i in 0..cells {
            weight[b * cells + i] = 0.05;
        }
        if let Some(bb) = s.bbox {
            let sc = DETECTOR_VIEWPORT.scale;
            let (mut u0, mut u1) = (bb.u_min / sc, bb.u_max / sc);
            if flip {
                (u0, u1) = (w as f64 - u1, w as f64 - u0);
            }
            let (v0, v1) = (bb.v_min / sc, bb.v_max / sc);
            let g = GRID_STRIDE as f64;
            let (cx, cy) = (0.5 * (u0 + u1) / g, 0.5 * (v0 + v1) / g);
            let gx = (cx.floor() as usize).min(GRID_W - 1);
            let gy = (cy.floor() as usize).min(GRID_H - 1);
            for j in 0..GRID_H {
                for i in 0..GRID_W {
                    let d2 = (i as f64 + 0.5 - cx).powi(2) + (j as f64 + 0.5 - cy).powi(2);
                    let t = (-d2 / (2.0 * 0.6 * 0.6)).exp();
                    obj[b * cells + j * GRID_W + i] = t as f32;
                }
            }
            let c = gy * GRID_W + gx;
            obj[b * cells + c] = 1.0;
            weight[b * cells + c] = 1.0;
            onehot[b * cells + c] = 1.0;
            target[b * 4] = (cx - gx as f64).clamp(0.0, 1.0) as f32;
            target[b * 4 + 1] = (cy - gy as f64).clamp(0.0, 1.0) as f32;
            target[b * 4 + 2] = ((u1 - u0).max(0.5) / BOX_REF).ln() as f32;
            target[b * 4 + 3] = ((v1 - v0).max(0.5) / BOX_REF).ln() as f32;
        }
    }
    Ok([
        Tensor::from_vec(x, (batch, 3, h, w), device)?,
        Tensor::from_vec(obj, (batch, cells), device)?,
        Tensor::from_vec(weight, (batch, cells), device)?,
        Tensor::from_vec(onehot, (batch, 1, cells), device)?,
        Tensor::from_vec(target, (batch, 4), device)?,
    ])
}

fn detector_loss(
    net: &DetectorNet,
    t: &[Tensor; 5],
    rank_weight: f64,
) -> candle_core::Result<Tensor> {
    let [x, obj, weight, onehot, target] = t;
    let out = net.forward(x)?.flatten_from(2)?; // [B, 5, cells]
    let logit = out.narrow(1, 0, 1)?.squeeze(1)?;
    // binary cross-entropy with logits, weighted
    let bce = ((logit.relu()? - (&logit * obj)?)? + (logit.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    let b = logit.dim(0)? as f64;
    let obj_loss = ((bce * weight)?.sum_all()? / b)?;
    let reg = out.narrow(1, 1, 4)?.broadcast_mul(onehot)?.sum(D::Minus1)?; // [B, 4]
    let has = onehot.sum(D::Minus1)?; // [B, 1]
    let off = candle_nn::ops::sigmoid(&reg.narrow(1, 0, 2)?)?;
    let pred = Tensor::cat(&[off, reg.narrow(1, 2, 2)?], 1)?;
    let l1 = (pred - target)?.abs()?.broadcast_mul(&has)?;
    let npos = has.sum_all()?.maximum(1.0)?;
    let reg_loss = (l1.sum_all()? * 2.0)?.div(&npos)?;
    // the confidence is the best cell's: push the most confident cell away from the trolley
    // (every cell of an empty image) below zero
    let far = obj.lt(0.05)?.to_dtype(DType::F32)?;
    let hardest = (&logit + ((far - 1.0)? * 1e4)?)?.max(D::Minus1)?;
    let hard_bce = softplus(&hardest)?;
    let loss = (obj_loss + reg_loss + hard_bce.mean_all()?)?;
    if rank_weight <= 0.0 {
        return Ok(loss);
    }
    // the ranking term: on an image with a trolley the best cell should be the responsible
    // one, so its logit should exceed the most confident cell's away from the trolley by
    // the margin
    loss + (rank_loss(&logit, obj, onehot)? * rank_weight)?
}

/// The ranking term of the detector's loss: over the images with a trolley (`onehot`
/// `[B, 1, cells]` marks its responsible cell), the mean of `softplus(hardest - own +
/// RANK_MARGIN)`, `own` the responsible cell's objectness logit (`logit` `[B, cells]`) and
/// `hardest` the largest logit of the cells away from the trolley (objectness target `obj`
/// below 0.05); 0 without a trolley in the batch.
fn rank_loss(logit: &Tensor, obj: &Tensor, onehot: &Tensor) -> candle_core::Result<Tensor> {
    let far = obj.lt(0.05)?.to_dtype(DType::F32)?;
    let hardest = (logit + ((far - 1.0)? * 1e4)?)?.max(D::Minus1)?; // [B]
    let onehot = onehot.squeeze(1)?; // [B, cells]
    let has = onehot.sum(D::Minus1)?; // [B]
    let own = (logit * &onehot)?.sum(D::Minus1)?; // [B]
    let rank = (softplus(&((hardest - own)? + RANK_MARGIN)?)? * &has)?;
    rank.sum_all()?.div(&has.sum_all()?.maximum(1.0)?)
}

/// `ln(1 + e^x)`, computed stably.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// The detection threshold that best separates images with a trolley at `range` (detected with
/// IoU >= 0.5) from empty ones on `samples` (see [`best_threshold`]), with the figures at it.
///
/// # Errors
/// A tensor error.
pub fn calibrate_threshold(
    net: &DetectorNet,
    samples: &[DetectorSample],
    range: [f64; 2],
) -> Result<(f64, DetectorMetrics), LearnedError> {
    Ok(best_threshold(&score_detector(net, samples, range)?))
}

/// Of the candidate thresholds 0.05 to 0.95 (steps of 0.01), those that maximise recall minus
/// false-positive rate on `scored`; the middle one of them, with the figures at it.
#[must_use]
pub fn best_threshold(scored: &Scored) -> (f64, DetectorMetrics) {
    let cands: Vec<(f64, f64, DetectorMetrics)> = (5..=95)
        .map(|i| {
            let t = f64::from(i) / 100.0;
            let m = metrics_at(scored, t);
            (t, m.recall - m.false_positive_rate, m)
        })
        .collect();
    let best = cands.iter().map(|c| c.1).fold(f64::NEG_INFINITY, f64::max);
    let tied: Vec<&(f64, f64, DetectorMetrics)> =
        cands.iter().filter(|c| c.1 >= best - 1e-12).collect();
    tied.get(tied.len() / 2)
        .map_or((0.5, DetectorMetrics::default()), |c| (c.0, c.2))
}

/// Per sample: `Some((confidence, IoU))` for a trolley at the range, `None` with the
/// confidence for an empty image; trolleys outside the range are left out.
pub type Scored = Vec<(f64, Option<f64>)>;

fn score_detector(
    net: &DetectorNet,
    samples: &[DetectorSample],
    range: [f64; 2],
) -> Result<Scored, LearnedError> {
    Ok(score_detections(
        samples,
        &coarse_detections(net, samples)?,
        range,
    ))
}

/// [`Scored`] of the detections `dets` of `samples` (in order) for trolleys at `range`.
#[must_use]
pub fn score_detections(samples: &[DetectorSample], dets: &[Detection], range: [f64; 2]) -> Scored {
    let mut out = Vec::with_capacity(samples.len());
    for (s, d) in samples.iter().zip(dets) {
        match s.bbox {
            Some(b) if s.range >= range[0] && s.range <= range[1] => {
                out.push((d.confidence, Some(iou(&b, &d.bbox))));
            }
            Some(_) => {}
            None => out.push((d.confidence, None)),
        }
    }
    out
}

/// The detector figures of `scored` at `threshold`.
#[must_use]
pub fn metrics_at(scored: &Scored, threshold: f64) -> DetectorMetrics {
    let mut m = DetectorMetrics::default();
    let (mut hits, mut iou_sum, mut fp) = (0usize, 0.0, 0usize);
    for (conf, q) in scored {
        match q {
            Some(q) => {
                m.positives += 1;
                if *conf >= threshold {
                    iou_sum += q;
                    if *q >= 0.5 {
                        hits += 1;
                    }
                }
            }
            None => {
                m.empties += 1;
                if *conf >= threshold {
                    fp += 1;
                }
            }
        }
    }
    m.recall = hits as f64 / m.positives.max(1) as f64;
    m.mean_iou = iou_sum / m.positives.max(1) as f64;
    m.false_positive_rate = fp as f64 / m.empties.max(1) as f64;
    m
}

/// Trains the detector (from `init`'s weights when given); saves the weights to `out` (the last
/// ones, or with [`TrainConfig::keep_best`] the checkpoint best on the calibration set) and
/// returns their detection threshold calibrated on the calibration set and the held-out
/// figures (1-8 m) at it.
///
/// # Errors
/// A tensor error or an unwritable output.
pub fn train_detector(
    cfg: &TrainConfig,
    init: Option<&std::path::Path>,
    out: &std::path::Path,
    monitor: &mut dyn TrainMonitor,
) -> Result<(f64, DetectorMetrics), LearnedError> {
    let device = Device::Cpu;
    let sampler = SceneSampler::default();
    monitor.message(&format!(
        "rendering {} + {} close-range + {} far-range training, {} held-out and {} calibration images",
        cfg.samples,
        cfg.samples / 3,
        cfg.far,
        cfg.validation,
        cfg.validation
    ));
    let t_render = std::time::Instant::now();
    let mut train = detector_samples(&SceneSampler::detector_training(), cfg.seed, cfg.samples);
    // close up the trolley is cut by the image's edges and the detector misses most of it:
    // a third more images at 1-2.5 m
    let close = SceneSampler {
        range: [1.0, 2.5],
        empty_rate: 0.0,
        ..SceneSampler::default()
    };
    train.extend(detector_samples(
        &close,
        cfg.seed.wrapping_add(CLOSE_RANGE_SEED),
        cfg.samples / 3,
    ));
    train.extend(detector_samples(
        &far_sampler(),
        cfg.seed.wrapping_add(FAR_RANGE_SEED),
        cfg.far,
    ));
    let val = detector_samples(&sampler, HELD_OUT_SEED, cfg.validation);
    let calib = detector_samples(
        &SceneSampler::calibration(),
        CALIBRATION_SEED,
        cfg.validation,
    );
    monitor.message(&format!(
        "rendered in {:.1} s",
        t_render.elapsed().as_secs_f64()
    ));
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let net = DetectorNet::new(&vb)?;
    load_detector_init(&varmap, init, cfg.seed, monitor)?;
    let mut opt = adamw(&varmap, cfg.learning_rate)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xde7);
    let mut metrics = DetectorMetrics::default();
    let mut threshold = 0.5;
    // hard-example mining: half of every batch from the training images the current network
    // gets wrong, refreshed at every validation (from the start when fine-tuning)
    let (mut hard, mut off) = if init.is_some() {
        mine_examples(&net, &train, super::DETECTION_THRESHOLD)?
    } else {
        (Vec::new(), Vec::new())
    };
    // with keep_best the checkpoint kept is the one (of the validations, and the initial
    // weights when fine-tuning) with the best recall minus false-positive rate on the
    // calibration set; without it the last one (rounds one to three)
    let mut best = f64::NEG_INFINITY;
    if cfg.keep_best && init.is_some() {
        let (t, c) = calibrate_threshold(&net, &calib, [1.0, 8.0])?;
        best = c.recall - c.false_positive_rate;
        threshold = t;
        metrics = evaluate_detector(&net, &val, [1.0, 8.0], t)?;
        monitor.message(&format!(
            "initial: threshold {t:.2} (calibration recall {:.3}, false positives {:.3})",
            c.recall, c.false_positive_rate
        ));
        save(&varmap, out)?;
    }
    let mined = |hard: &[usize], off: &[usize]| {
        format!(
            "{} hard examples, {} with the best cell off the trolley, of {}",
            hard.len(),
            off.len(),
            train.len()
        )
    };
    monitor.message(&mined(&hard, &off));
    if init.is_some() && (cfg.rank_weight > 0.0 || cfg.off_share > 0.0) {
        monitor.message(&format!(
            "initial: best cell on the trolley (IoU >= {OFF_TROLLEY_IOU}) for {:.3} of the calibration trolleys",
            on_trolley_share(&net, &calib, [1.0, 8.0])?
        ));
    }
    let t_start = std::time::Instant::now();
    for step in 0..cfg.steps {
        let t = detector_batch(
            &train,
            &hard,
            &off,
            cfg.off_share,
            &mut rng,
            cfg.batch,
            &device,
        )?;
        let loss = detector_loss(&net, &t, cfg.rank_weight)?;
        optimizer_step(cfg, &mut opt, monitor, step, t_start, &loss)?;
        if validation_due(cfg, step) {
            let (t, c) = calibrate_threshold(&net, &calib, [1.0, 8.0])?;
            let m = evaluate_detector(&net, &val, [1.0, 8.0], t)?;
            let kept = !cfg.keep_best || c.recall - c.false_positive_rate > best;
            report_calibrated(monitor, step + 1, t, &c, "", &m, kept && cfg.keep_best);
            if cfg.rank_weight > 0.0 || cfg.off_share > 0.0 {
                monitor.message(&format!(
                    "step {}: best cell on the trolley for {:.3} of the calibration trolleys",
                    step + 1,
                    on_trolley_share(&net, &calib, [1.0, 8.0])?
                ));
            }
            if kept {
                best = c.recall - c.false_positive_rate;
                (threshold, metrics) = (t, m);
                save(&varmap, out)?;
            }
            if cfg.save_checkpoints {
                save(&varmap, &checkpoint_path(out, step + 1))?;
            }
            (hard, off) = mine_examples(&net, &train, t)?;
            monitor.message(&mined(&hard, &off));
        }
    }
    Ok((threshold, metrics))
}

/// Where [`TrainConfig::save_checkpoints`] saves the checkpoint of `step` beside `out`:
/// `out`'s stem, `-step{step}`, its extension (`detector.safetensors` →
/// `detector-step400.safetensors`).
#[must_use]
pub fn checkpoint_path(out: &std::path::Path, step: usize) -> std::path::PathBuf {
    let stem = out
        .file_stem()
        .map_or_else(|| "weights".into(), |s| s.to_string_lossy().into_owned());
    let name = match out.extension() {
        Some(e) => format!("{stem}-step{step}.{}", e.to_string_lossy()),
        None => format!("{stem}-step{step}"),
    };
    out.with_file_name(name)
}

/// What the keypoint network's training emphasises and whether it averages the weights (all
/// off in rounds one to three; round four set the hidden weight and the hard share, round five
/// all of them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeypointEmphasis {
    /// Loss weight of a keypoint hidden by a solid object (the trolley's own parts, a person,
    /// a box) relative to a visible one.
    pub hidden_weight: f64,
    /// Share of every batch drawn from the training crops the current network gets wrong (a
    /// keypoint inside the crop more than 3 px off, see [`hard_crops`]), refreshed at every
    /// validation; 0 draws every crop uniformly.
    pub hard_share: f64,
    /// Refresh the hard crops at the first validation at least this many steps after the
    /// last refresh; 0 at every validation.
    pub hard_every: usize,
    /// Share of the rendered training crops taken at the views and distances where the errors
    /// were largest ([`focused_keypoint_samples`]); 0 renders them all from the validation set's
    /// distribution.
    pub focus_share: f64,
    /// Decay per step of an exponential moving average of the weights (0: none). With it the
    /// validation, the checkpoint and the saved weights are those of the average; the
    /// optimiser and the hard crops keep working on the current weights.
    pub ema_decay: f64,
}

impl Default for KeypointEmphasis {
    fn default() -> Self {
        Self {
            hidden_weight: 1.0,
            hard_share: 0.0,
            hard_every: 0,
            focus_share: 0.0,
            ema_decay: 0.0,
        }
    }
}

impl KeypointEmphasis {
    /// Checks the settings.
    ///
    /// # Errors
    /// [`LearnedError::Input`] for a hidden weight that is not a positive number, a hard or
    /// focus share outside `[0, 1]` or a moving-average decay outside `[0, 1)`.
    pub fn validate(&self) -> Result<(), LearnedError> {
        if !(0.0..=1.0).contains(&self.focus_share) {
            return Err(LearnedError::Input(format!(
                "the share of focused training crops must be in [0, 1], got {}",
                self.focus_share
            )));
        }
        if !(0.0..1.0).contains(&self.ema_decay) {
            return Err(LearnedError::Input(format!(
                "the weights' moving-average decay must be in [0, 1), got {}",
                self.ema_decay
            )));
        }
        if !(self.hidden_weight.is_finite() && self.hidden_weight > 0.0) {
            return Err(LearnedError::Input(format!(
                "the hidden keypoints' loss weight must be a positive number, got {}",
                self.hidden_weight
            )));
        }
        if !(0.0..=1.0).contains(&self.hard_share) {
            return Err(LearnedError::Input(format!(
                "the share of hard crops must be in [0, 1], got {}",
                self.hard_share
            )));
        }
        Ok(())
    }
}

/// Indices of the `samples` on which `net` (without the test-time flip) puts some keypoint
/// inside the crop more than 3 px from the truth (hard-example mining for the keypoints).
///
/// # Errors
/// A tensor error.
pub fn hard_crops(
    net: &KeypointNet,
    samples: &[KeypointSample],
) -> Result<Vec<usize>, LearnedError> {
    let device = Device::Cpu;
    let mut hard = Vec::new();
    for (c, chunk) in samples.chunks(32).enumerate() {
        let imgs: Vec<&Image> = chunk.iter().map(|s| &s.image).collect();
        let kps = predict_keypoints(net, &nets::batch(&imgs, &device)?, false)?;
        for (i, (s, k)) in chunk.iter().zip(&kps).enumerate() {
            let wrong = (0..KEYPOINT_COUNT).any(|j| {
                s.in_crop[j]
                    && (k[j].xy[0] - s.keypoints[j][0]).hypot(k[j].xy[1] - s.keypoints[j][1]) > 3.0
            });
            if wrong {
                hard.push(32 * c + i);
            }
        }
    }
    Ok(hard)
}

/// A refiner sample: the crop around a candidate box and, when the candidate is the trolley,
/// the true box in the refiner's crop terms.
#[derive(Clone, Debug)]
pub struct RefineSample {
    /// The crop (48 x 48 or 64 x 64).
    pub image: Image,
    /// The candidate box the crop was taken around ([`nets::refine_viewport`]).
    pub cand: BoundingBox,
    /// [`nets::refine_target`] of the true box when the candidate overlaps it by at least
    /// [`REFINE_POSITIVE_IOU`] (verification target 1), `None` otherwise (target 0).
    pub target: Option<[f64; 4]>,
}

/// Crops around jittered true boxes per training scene with a trolley in view.
pub const REFINE_JITTERED: usize = 1;

/// A candidate overlapping the true box by at least this IoU is the trolley for the refiner.
pub const REFINE_POSITIVE_IOU: f64 = 0.3;

/// A true box perturbed as a coarse detector's box: the centre by 12 % of the larger side, the
/// width and height by a factor of about exp(±0.25) (normal, clamped at 2.5 sigma).
fn jittered_box(b: &BoundingBox, rng: &mut ChaCha8Rng) -> BoundingBox {
    let side = b.width().max(b.height());
    let mut n = || standard_normal(rng).clamp(-2.5, 2.5);
    let (cu, cv) = (
        0.5 * (b.u_min + b.u_max) + 0.12 * side * n(),
        0.5 * (b.v_min + b.v_max) + 0.12 * side * n(),
    );
    let (hw, hh) = (
        0.5 * b.width().max(2.0) * (0.25 * n()).exp(),
        0.5 * b.height().max(2.0) * (0.25 * n()).exp(),
    );
    BoundingBox {
        u_min: cu - hw,
        v_min: cv - hh,
        u_max: cu + hw,
        v_max: cv + hh,
    }
}

/// The refiner's training crops from `n` scenes of `sampler` seeded by `base`: around the best
/// `candidates` cells of `detector` on each scene's downsampled image (its own error
/// distribution, false positives included) and, with a trolley in view, around
/// [`REFINE_JITTERED`] jittered true boxes ([`jittered_box`]); the crops `size` x `size` px.
///
/// # Errors
/// A tensor error.
pub fn refine_samples(
    detector: &DetectorNet,
    sampler: &SceneSampler,
    base: u64,
    n: usize,
    candidates: usize,
    size: usize,
) -> Result<Vec<RefineSample>, LearnedError> {
    let scenes = detector_samples(sampler, base, n);
    let device = Device::Cpu;
    let mut jobs: Vec<(usize, BoundingBox)> = Vec::new();
    for (c, chunk) in scenes.chunks(32).enumerate() {
        let imgs: Vec<&Image> = chunk.iter().map(|s| &s.image).collect();
        let raw = detector.forward(&nets::batch(&imgs, &device)?)?;
        for (k, cands) in decode_candidates(&raw, candidates, 0.0)?.iter().enumerate() {
            let i = 32 * c + k;
            jobs.extend(cands.iter().map(|d| (i, d.bbox)));
            if let Some(b) = scenes[i].bbox {
                let mut rng = ChaCha8Rng::seed_from_u64(scene_seed(base, i as u64) ^ 0x7e1);
                for _ in 0..REFINE_JITTERED {
                    jobs.push((i, jittered_box(&b, &mut rng)));
                }
            }
        }
    }
    Ok(par_map(jobs.len(), |j| {
        let (i, bbox) = jobs[j as usize];
        let s = &scenes[i];
        let crop = refine_viewport(&bbox, size);
        let target = s
            .bbox
            .filter(|t| iou(t, &bbox) >= REFINE_POSITIVE_IOU)
            .map(|t| refine_target(&bbox, &t));
        RefineSample {
            image: s.scene.render(&crop, crop.samples(2)),
            cand: bbox,
            target,
        }
    }))
}

/// The refiner's training batch: crops (flipped, colour jittered), their candidates'
/// [`nets::refine_prior`], verification targets, box targets and the mask of the samples with a
/// box.
fn refine_batch(
    samples: &[RefineSample],
    rng: &mut ChaCha8Rng,
    batch: usize,
    device: &Device,
) -> Result<[Tensor; 5], LearnedError> {
    let size = samples.first().map_or(REFINE_SIZE, |s| s.image.width);
    let plane = size * size;
    let mut cands = Vec::with_capacity(batch);
    let mut x = Vec::with_capacity(batch * 3 * plane);
    let mut score = vec![0f32; batch];
    let mut target = vec![0f32; batch * 4];
    let mut mask = vec![0f32; batch];
    for b in 0..batch {
        let s = &samples[rng.random_range(0..samples.len())];
        let flip = rng.random::<bool>();
        let img = if flip {
            s.image.flipped()
        } else {
            s.image.clone()
        };
        let mut data = img.data;
        colour_jitter(&mut data, plane, rng);
        x.extend(data.iter().map(|v| v - 0.5));
        cands.push(s.cand);
        if let Some(t) = s.target {
            score[b] = 1.0;
            mask[b] = 1.0;
            let dx = if flip { -t[0] } else { t[0] };
            for (k, v) in [dx, t[1], t[2], t[3]].iter().enumerate() {
                target[b * 4 + k] = *v as f32;
            }
        }
    }
    Ok([
        Tensor::from_vec(x, (batch, 3, size, size), device)?,
        refine_priors(&cands, device)?,
        Tensor::from_vec(score, batch, device)?,
        Tensor::from_vec(target, (batch, 4), device)?,
        Tensor::from_vec(mask, (batch, 1), device)?,
    ])
}

/// Weight of the refiner's generalised-IoU loss ([`refine_giou`]) relative to the
/// verification's cross-entropy (0 in round four, which had the L1 term alone).
pub const REFINE_GIOU_WEIGHT: f64 = 2.0;

/// The generalised IoU (Rezatofighi et al. 2019) of the boxes that the refiner's deltas `d`
/// `[B, 4]` and the targets `t` `[B, 4]` ([`nets::refine_target`]) make of the candidates with
/// the [`nets::refine_prior`] `prior` `[B, 2]`, in crop sides around the candidate's centre:
/// `[B]`, 1 for equal boxes, towards -1 for distant ones.
///
/// # Errors
/// A candle error (wrong shapes).
pub fn refine_giou(d: &Tensor, t: &Tensor, prior: &Tensor) -> candle_core::Result<Tensor> {
    let corners = |x: &Tensor| -> candle_core::Result<[Tensor; 4]> {
        let c = x.narrow(1, 0, 2)?;
        let half = ((x.narrow(1, 2, 2)? + prior)?.exp()? * 0.5)?;
        let lo = (&c - &half)?;
        let hi = (&c + &half)?;
        Ok([
            lo.narrow(1, 0, 1)?.squeeze(1)?,
            lo.narrow(1, 1, 1)?.squeeze(1)?,
            hi.narrow(1, 0, 1)?.squeeze(1)?,
            hi.narrow(1, 1, 1)?.squeeze(1)?,
        ])
    };
    let [pu0, pv0, pu1, pv1] = corners(d)?;
    let [tu0, tv0, tu1, tv1] = corners(t)?;
    let iw = (pu1.minimum(&tu1)? - pu0.maximum(&tu0)?)?.relu()?;
    let ih = (pv1.minimum(&tv1)? - pv0.maximum(&tv0)?)?.relu()?;
    let inter = (iw * ih)?;
    let area_p = ((&pu1 - &pu0)? * (&pv1 - &pv0)?)?;
    let area_t = ((&tu1 - &tu0)? * (&tv1 - &tv0)?)?;
    let union = ((area_p + area_t)? - &inter)?;
    let cw = (pu1.maximum(&tu1)? - pu0.minimum(&tu0)?)?;
    let ch = (pv1.maximum(&tv1)? - pv0.minimum(&tv0)?)?;
    let enclosing = ((cw * ch)? + 1e-9)?;
    let iou = (inter / (&union + 1e-9)?)?;
    iou - ((&enclosing - &union)? / &enclosing)?
}

/// The refiner's loss: binary cross-entropy of the verification logit, plus twice the L1
/// error of the box (summed over its four terms) and [`REFINE_GIOU_WEIGHT`] times one minus
/// its generalised IoU ([`refine_giou`]), both means over the samples with a box.
fn refine_loss(net: &RefineNet, t: &[Tensor; 5]) -> candle_core::Result<Tensor> {
    let [x, prior, score, target, mask] = t;
    let out = net.forward(x, prior)?;
    let logit = out.narrow(1, 0, 1)?.squeeze(1)?;
    let bce =
        ((logit.relu()? - (&logit * score)?)? + (logit.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    let deltas = out.narrow(1, 1, 4)?;
    let l1 = (&deltas - target)?.abs()?.broadcast_mul(mask)?;
    let npos = mask.sum_all()?.maximum(1.0)?;
    let giou = refine_giou(&deltas.clamp(-4.0, 4.0)?, target, prior)?;
    let giou_loss = ((1.0 - giou)?.unsqueeze(1)? * mask)?.sum_all()?;
    let box_loss = ((l1.sum_all()? * 2.0)? + (giou_loss * REFINE_GIOU_WEIGHT)?)?;
    bce.mean_all()? + box_loss.div(&npos)?
}

/// Trains the box refiner (from `init`'s weights when given) on the candidates of `detector`;
/// saves to `out` the checkpoint (of the validations, and the initial weights when
/// fine-tuning) with the best recall minus false-positive rate of the whole detection stage on
/// the calibration set, and returns its calibrated threshold and the held-out figures of the
/// detection stage (1-8 m) at it (printed at every validation, never used to choose).
///
/// # Errors
/// A tensor error or an unwritable output.
pub fn train_refiner(
    cfg: &TrainConfig,
    detector: &DetectorNet,
    init: Option<&std::path::Path>,
    out: &std::path::Path,
    monitor: &mut dyn TrainMonitor,
) -> Result<(f64, DetectorMetrics), LearnedError> {
    let device = Device::Cpu;
    // a fine-tune keeps the crop side of its initial weights
    let size = match init {
        Some(path) => super::load_refiner(path, &device)?.size(),
        None => cfg.refine_crop,
    };
    if !REFINE_SIZES.contains(&size) {
        return Err(LearnedError::Input(format!(
            "refiner crop side {size} is not one of {REFINE_SIZES:?}"
        )));
    }
    // The stage the refiner completes, without the keypoint verification (whose network is
    // not trained here): round four's coarse weight and threshold.
    let stage = super::ChainConfig {
        coarse_weight: super::UNVERIFIED_COARSE_WEIGHT,
        min_refined: super::UNVERIFIED_THRESHOLD,
        keypoint_weight: 0.0,
        ..super::ChainConfig::default()
    };
    monitor.message(&format!(
        "rendering {} + {} close-range + {} far-range training scenes ({size} x {size} crops around 3 candidates and {REFINE_JITTERED} jittered true boxes each), {} held-out and {} calibration images",
        cfg.samples,
        cfg.samples / 3,
        cfg.far,
        cfg.validation,
        cfg.validation
    ));
    let t_render = std::time::Instant::now();
    let base = cfg.seed.wrapping_add(REFINER_SEED);
    let mut train = refine_samples(
        detector,
        &SceneSampler::detector_training(),
        base,
        cfg.samples,
        3,
        size,
    )?;
    let close = SceneSampler {
        range: [1.0, 2.5],
        empty_rate: 0.0,
        ..SceneSampler::default()
    };
    train.extend(refine_samples(
        detector,
        &close,
        base.wrapping_add(CLOSE_RANGE_SEED),
        cfg.samples / 3,
        3,
        size,
    )?);
    train.extend(refine_samples(
        detector,
        &far_sampler(),
        base.wrapping_add(FAR_RANGE_SEED),
        cfg.far,
        3,
        size,
    )?);
    let val = detector_samples(&SceneSampler::default(), HELD_OUT_SEED, cfg.validation);
    let calib = detector_samples(
        &SceneSampler::calibration(),
        CALIBRATION_SEED,
        cfg.validation,
    );
    let positives = train.iter().filter(|s| s.target.is_some()).count();
    monitor.message(&format!(
        "rendered {} crops ({positives} on the trolley) in {:.1} s",
        train.len(),
        t_render.elapsed().as_secs_f64()
    ));
    let coarse = evaluate_detections(
        &val,
        &coarse_detections(detector, &val)?,
        [1.0, 8.0],
        super::DETECTION_THRESHOLD,
    );
    monitor.message(&format!(
        "coarse detector alone: held-out recall@IoU0.5 (1-8 m) {:.3}, mean IoU {:.3}, false positives {:.3}",
        coarse.recall, coarse.mean_iou, coarse.false_positive_rate
    ));
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let net = RefineNet::with_size(&vb, size)?;
    load_init(&varmap, init, monitor, |_| Ok(None))?;
    let mut opt = adamw(&varmap, cfg.learning_rate)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x4ef);
    let mut metrics = DetectorMetrics::default();
    let mut threshold = 0.5;
    // the checkpoint kept: best recall minus false-positive rate on the calibration set (the
    // initial weights compete when fine-tuning)
    let mut best = f64::NEG_INFINITY;
    if init.is_some() {
        let dets = stage_detections(detector, &net, &calib, &stage)?;
        let (t, c) = best_threshold(&score_detections(&calib, &dets, [1.0, 8.0]));
        best = c.recall - c.false_positive_rate;
        threshold = t;
        let dets = stage_detections(detector, &net, &val, &stage)?;
        metrics = evaluate_detections(&val, &dets, [1.0, 8.0], t);
        monitor.message(&format!(
            "initial: threshold {t:.2} (calibration recall {:.3}, false positives {:.3})",
            c.recall, c.false_positive_rate
        ));
        save(&varmap, out)?;
    }
    let t_start = std::time::Instant::now();
    for step in 0..cfg.steps {
        let t = refine_batch(&train, &mut rng, cfg.batch, &device)?;
        let loss = refine_loss(&net, &t)?;
        optimizer_step(cfg, &mut opt, monitor, step, t_start, &loss)?;
        if validation_due(cfg, step) {
            let dets = stage_detections(detector, &net, &calib, &stage)?;
            let (t, c) = best_threshold(&score_detections(&calib, &dets, [1.0, 8.0]));
            let dets = stage_detections(detector, &net, &val, &stage)?;
            let m = evaluate_detections(&val, &dets, [1.0, 8.0], t);
            let kept = c.recall - c.false_positive_rate > best;
            report_calibrated(monitor, step + 1, t, &c, "detection stage ", &m, kept);
            if kept {
                best = c.recall - c.false_positive_rate;
                (threshold, metrics) = (t, m);
                save(&varmap, out)?;
            }
        }
    }
    Ok((threshold, metrics))
}

/// The keypoint network's training batch: crops (flipped with the left/right swap, colour
/// jittered), target distributions and the loss weights: 0 for a keypoint outside the crop,
/// [`KeypointEmphasis::hidden_weight`] for a hidden one, 1 for a visible one. With
/// [`KeypointEmphasis::hard_share`] above 0 that share of the crops comes from `hard`
/// (indices into `samples`) when it is not empty.
fn keypoint_batch(
    samples: &[KeypointSample],
    hard: &[usize],
    emphasis: &KeypointEmphasis,
    rng: &mut ChaCha8Rng,
    batch: usize,
    device: &Device,
) -> Result<[Tensor; 3], LearnedError> {
    let plane = CROP_SIZE * CROP_SIZE;
    let cells = HEATMAP * HEATMAP;
    let mut x = Vec::with_capacity(batch * 3 * plane);
    let mut target = vec![0f32; batch * KEYPOINT_COUNT * cells];
    let mut mask = vec![0f32; batch * KEYPOINT_COUNT];
    let sigma = 1.0;
    for b in 0..batch {
        let from_hard = emphasis.hard_share > 0.0
            && !hard.is_empty()
            && rng.random::<f64>() < emphasis.hard_share;
        let i = if from_hard {
            hard[rng.random_range(0..hard.len())]
        } else {
            rng.random_range(0..samples.len())
        };
        let Some(s) = samples.get(i) else {
            return Err(LearnedError::Input(format!(
                "hard crop {i} of {} training crops",
                samples.len()
            )));
        };
        let flip = rng.random::<bool>();
        let img = if flip {
            s.image.flipped()
        } else {
            s.image.clone()
        };
        let mut data = img.data;
        colour_jitter(&mut data, plane, rng);
        x.extend(data.iter().map(|v| v - 0.5));
        for k in 0..KEYPOINT_COUNT {
            let src = if flip { FLIP_PARTNER[k] } else { k };
            if !s.in_crop[src] {
                continue;
            }
            let mut p = s.keypoints[src];
            if flip {
                p[0] = CROP_SIZE as f64 - p[0];
            }
            let (hx, hy) = (crop_to_heatmap(p[0]), crop_to_heatmap(p[1]));
            let base = (b * KEYPOINT_COUNT + k) * cells;
            let mut total = 0.0;
            for j in 0..HEATMAP {
                for i in 0..HEATMAP {
                    let d2 = (i as f64 - hx).powi(2) + (j as f64 - hy).powi(2);
                    let v = (-d2 / (2.0 * sigma * sigma)).exp();
                    target[base + j * HEATMAP + i] = v as f32;
                    total += v;
                }
            }
            if total > 0.0 {
                for v in &mut target[base..base + cells] {
                    *v /= total as f32;
                }
                mask[b * KEYPOINT_COUNT + k] = if s.visible[src] {
                    1.0
                } else {
                    emphasis.hidden_weight as f32
                };
            }
        }
    }
    Ok([
        Tensor::from_vec(x, (batch, 3, CROP_SIZE, CROP_SIZE), device)?,
        Tensor::from_vec(target, (batch, KEYPOINT_COUNT, cells), device)?,
        Tensor::from_vec(mask, (batch, KEYPOINT_COUNT), device)?,
    ])
}

/// An exponential moving average of a network's weights (Polyak averaging), updated after
/// every optimiser step: `average = decay * average + (1 - decay) * weights`.
struct WeightAverage {
    vars: Vec<candle_core::Var>,
    average: Vec<Tensor>,
    decay: f64,
}

impl WeightAverage {
    /// Starts the average at the current weights of `varmap`.
    fn new(varmap: &VarMap, decay: f64) -> Result<Self, LearnedError> {
        let vars = varmap.all_vars();
        let average = vars
            .iter()
            .map(|v| v.as_tensor().detach().copy())
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            vars,
            average,
            decay,
        })
    }

    /// Moves the average towards the current weights.
    fn update(&mut self) -> Result<(), LearnedError> {
        for (v, a) in self.vars.iter().zip(self.average.iter_mut()) {
            *a = ((&*a * self.decay)? + (v.as_tensor().detach() * (1.0 - self.decay))?)?;
        }
        Ok(())
    }

    /// Puts the average into the variables and returns the weights it replaced.
    fn swap_in(&self) -> Result<Vec<Tensor>, LearnedError> {
        let mut current = Vec::with_capacity(self.vars.len());
        for (v, a) in self.vars.iter().zip(&self.average) {
            current.push(v.as_tensor().detach().copy()?);
            v.set(a)?;
        }
        Ok(current)
    }

    /// Puts `weights` (from [`WeightAverage::swap_in`]) back into the variables.
    fn restore(&self, weights: &[Tensor]) -> Result<(), LearnedError> {
        for (v, w) in self.vars.iter().zip(weights) {
            v.set(w)?;
        }
        Ok(())
    }
}

/// Whether validation figures `a` beat `b`: more keypoints within 3 px, then (equal shares) a
/// lower mean error.
fn better_keypoints(a: &KeypointMetrics, b: &KeypointMetrics) -> bool {
    a.within_3px > b.within_3px || (a.within_3px == b.within_3px && a.mean_px < b.mean_px)
}

/// Trains the keypoint network (from `init`'s weights when given) with `emphasis`; validates
/// every [`TrainConfig::validate_every`] steps on the validation set
/// ([`KEYPOINT_VALIDATION_SEED`], with the test-time flip), keeps in `out` the checkpoint best
/// on it ([`KeypointMetrics::within_3px`], then the mean; when fine-tuning, the initial weights
/// compete too) and returns its figures with the step it was taken at (0: the initial weights).
///
/// # Errors
/// Invalid `emphasis`, a tensor error or an unwritable output.
pub fn train_keypoints(
    cfg: &TrainConfig,
    emphasis: &KeypointEmphasis,
    init: Option<&std::path::Path>,
    out: &std::path::Path,
    monitor: &mut dyn TrainMonitor,
) -> Result<(usize, KeypointMetrics), LearnedError> {
    emphasis.validate()?;
    let device = Device::Cpu;
    let sampler = SceneSampler {
        range: [1.5, 10.0],
        ..SceneSampler::default()
    };
    monitor.message(&format!(
        "rendering {} training and {} validation crops",
        cfg.samples, cfg.validation
    ));
    let t_render = std::time::Instant::now();
    let focused = ((cfg.samples as f64 * emphasis.focus_share).round() as usize).min(cfg.samples);
    let mut train = keypoint_samples(&sampler, cfg.seed, cfg.samples - focused, true, 2);
    train.extend(focused_keypoint_samples(
        &sampler,
        cfg.seed ^ FOCUS_SEED,
        focused,
        2,
    ));
    let val = keypoint_samples(&sampler, KEYPOINT_VALIDATION_SEED, cfg.validation, true, 2);
    monitor.message(&format!(
        "rendered in {:.1} s",
        t_render.elapsed().as_secs_f64()
    ));
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &device);
    let net = KeypointNet::new(&vb)?;
    load_init(&varmap, init, monitor, |_| Ok(None))?;
    let mut opt = adamw(&varmap, cfg.learning_rate)?;
    let mut ema = (emphasis.ema_decay > 0.0)
        .then(|| WeightAverage::new(&varmap, emphasis.ema_decay))
        .transpose()?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xce7);
    let report = |monitor: &mut dyn TrainMonitor, step: usize, m: &KeypointMetrics, tag: &str| {
        monitor.message(&format!(
            "step {step}: validation mean error {:.2} px ({:.2} px visible, {:.1} full-image px), {:.1} % within 3 px; confidence >= {}: {:.1} % kept, {:.2} px, {:.1} % within 3 px{tag}",
            m.mean_px,
            m.mean_visible_px,
            m.mean_full_px,
            100.0 * m.within_3px,
            super::KEYPOINT_THRESHOLD,
            100.0 * m.kept,
            m.kept_mean_px,
            100.0 * m.kept_within_3px
        ));
    };
    let mut best: Option<(usize, KeypointMetrics)> = None;
    let mut hard = Vec::new();
    // The step after which the hard crops were last found (0: at the start or never).
    let mut hard_found_at = 0;
    if init.is_some() {
        let m = evaluate_keypoints(&net, &val, super::KEYPOINT_THRESHOLD, super::FLIP_TEST)?;
        report(monitor, 0, &m, " (initial weights)");
        save(&varmap, out)?;
        best = Some((0, m));
        if emphasis.hard_share > 0.0 {
            hard = hard_crops(&net, &train)?;
            monitor.message(&format!("{} hard crops of {}", hard.len(), train.len()));
        }
    }
    let t_start = std::time::Instant::now();
    for step in 0..cfg.steps {
        let [x, target, mask] =
            keypoint_batch(&train, &hard, emphasis, &mut rng, cfg.batch, &device)?;
        let loss = spatial_softmax_loss(&net.forward(&x)?, &target, &mask)?;
        optimizer_step(cfg, &mut opt, monitor, step, t_start, &loss)?;
        if let Some(ema) = ema.as_mut() {
            ema.update()?;
        }
        if validation_due(cfg, step) {
            // With the moving average, the average's weights are validated (and saved) in
            // place of the current ones, which come back afterwards.
            let current = ema.as_ref().map(WeightAverage::swap_in).transpose()?;
            let m = evaluate_keypoints(&net, &val, super::KEYPOINT_THRESHOLD, super::FLIP_TEST)?;
            let improved = best.as_ref().is_none_or(|(_, b)| better_keypoints(&m, b));
            report(
                monitor,
                step + 1,
                &m,
                if improved {
                    " (best so far, saved)"
                } else {
                    ""
                },
            );
            if improved {
                save(&varmap, out)?;
                best = Some((step + 1, m));
            }
            if let (Some(ema), Some(current)) = (ema.as_ref(), current) {
                ema.restore(&current)?;
            }
            let refresh = step + 1 - hard_found_at >= emphasis.hard_every;
            if emphasis.hard_share > 0.0 && refresh && step + 1 < cfg.steps {
                hard = hard_crops(&net, &train)?;
                hard_found_at = step + 1;
                monitor.message(&format!("{} hard crops of {}", hard.len(), train.len()));
            }
        }
    }
    best.ok_or_else(|| LearnedError::Input("no training step and no initial weights".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `trolleys` detector images with a trolley, then `empty` without, from scene seed `base`.
    fn trolleys_then_empty(base: u64, trolleys: usize, empty: usize) -> Vec<DetectorSample> {
        let with = |empty_rate| SceneSampler {
            empty_rate,
            ..SceneSampler::default()
        };
        let mut set = detector_samples(&with(0.0), base, trolleys);
        set.extend(detector_samples(&with(1.0), base, empty));
        set
    }

    #[test]
    fn the_flip_partner_is_the_keypoint_of_the_mirrored_pose() {
        // the camera looks along the robot's x axis with its principal point at the image's
        // centre: the mirror image of a trolley at (x, y, θ) is the trolley at (x, -y, -θ), its
        // keypoints relabelled by FLIP_PARTNER, with the same visibility
        use crate::perception::model::{PlanarPose, SensorMount};
        use crate::perception::{PinholeCamera, render::Scene};
        let cam = PinholeCamera::REFERENCE;
        assert_eq!(cam.cx, 0.5 * cam.width);
        let look = SceneSampler::default().sample(1).look;
        let scene = |x, y, th| {
            Scene::new(
                Some(PlanarPose::new(x, y, th)),
                look,
                Vec::new(),
                cam,
                SensorMount::CAMERA,
                0,
            )
            .annotate()
        };
        for (x, y, th) in [
            (5.0, 0.7, 0.4),
            (4.0, -1.0, 2.5),
            (7.0, 0.2, -1.6),
            (3.0, 0.0, 0.0),
        ] {
            let (a, b) = (scene(x, y, th), scene(x, -y, -th));
            let mut hidden = 0;
            for (k, &partner) in FLIP_PARTNER.iter().enumerate() {
                let (p, q) = (a.keypoints[k], b.keypoints[partner]);
                assert!((p[0] - (cam.width - q[0])).abs() < 1e-9, "{k}: {p:?} {q:?}");
                assert!((p[1] - q[1]).abs() < 1e-9, "{k}: {p:?} {q:?}");
                assert_eq!(a.visible[k], b.visible[partner], "{k}");
                hidden += usize::from(!a.visible[k]);
            }
            assert!(hidden < KEYPOINT_COUNT);
        }
    }

    #[test]
    fn refine_giou_is_the_iou_of_the_decoded_boxes_less_the_enclosing_term() {
        let dev = Device::Cpu;
        let cand = BoundingBox {
            u_min: 400.0,
            v_min: 200.0,
            u_max: 520.0,
            v_max: 380.0,
        };
        let truth = BoundingBox {
            u_min: 430.0,
            v_min: 190.0,
            u_max: 560.0,
            v_max: 400.0,
        };
        let far = BoundingBox {
            u_min: 700.0,
            v_min: 500.0,
            u_max: 760.0,
            v_max: 560.0,
        };
        let prior = refine_priors(&[cand, cand, cand], &dev).unwrap();
        let t = refine_target(&cand, &truth);
        let zero = [0.0; 4];
        let f = |v: &[[f64; 4]]| {
            let flat: Vec<f32> = v.iter().flatten().map(|x| *x as f32).collect();
            Tensor::from_vec(flat, (v.len(), 4), &dev).unwrap()
        };
        // predictions: the truth itself, the candidate unchanged, a distant box
        let d = f(&[t, zero, refine_target(&cand, &far)]);
        let g: Vec<f32> = refine_giou(&d, &f(&[t, t, t]), &prior)
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!((g[0] - 1.0).abs() < 1e-5, "{g:?}");
        // no overlap: IoU 0, the enclosing term makes it negative
        assert!(g[2] < 0.0, "{g:?}");
        // the candidate against the truth: IoU minus (enclosing - union) / enclosing
        let q = iou(&cand, &truth);
        let inter = q / (1.0 + q) * (cand.width() * cand.height() + truth.width() * truth.height());
        let union = cand.width() * cand.height() + truth.width() * truth.height() - inter;
        let enclosing = (truth.u_max - cand.u_min) * (truth.v_max - truth.v_min);
        let expected = q - (enclosing - union) / enclosing;
        assert!(
            (f64::from(g[1]) - expected).abs() < 1e-4,
            "{g:?} against {expected}"
        );
    }

    fn tiny_keypoint_set() -> Vec<KeypointSample> {
        let sampler = SceneSampler {
            range: [3.0, 8.0],
            ..SceneSampler::default()
        };
        keypoint_samples(&sampler, 17, 12, true, 1)
    }

    #[test]
    fn hidden_keypoints_get_their_loss_weight_and_outside_ones_none() {
        let set = tiny_keypoint_set();
        // the set has hidden keypoints inside their crops (the trolley's own parts hide some)
        assert!(
            set.iter()
                .any(|s| (0..KEYPOINT_COUNT).any(|k| s.in_crop[k] && !s.visible[k]))
        );
        let emphasis = KeypointEmphasis {
            hidden_weight: 3.0,
            ..KeypointEmphasis::default()
        };
        // one crop per batch, drawn and flipped as the batch does: the same seed replays it
        for seed in 0..24 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let [_, _, mask] =
                keypoint_batch(&set, &[], &emphasis, &mut rng, 1, &Device::Cpu).unwrap();
            let mask: Vec<f32> = mask.flatten_all().unwrap().to_vec1().unwrap();
            let mut replay = ChaCha8Rng::seed_from_u64(seed);
            let s = &set[replay.random_range(0..set.len())];
            let flip = replay.random::<bool>();
            for (k, m) in mask.iter().enumerate() {
                let src = if flip { FLIP_PARTNER[k] } else { k };
                let expected = match (s.in_crop[src], s.visible[src]) {
                    (false, _) => 0.0,
                    (true, true) => 1.0,
                    (true, false) => 3.0,
                };
                assert_eq!(*m, expected, "seed {seed} keypoint {k}");
            }
        }
    }

    #[test]
    fn hard_crops_are_those_with_a_keypoint_off_and_fill_their_share_of_a_batch() {
        let set = tiny_keypoint_set();
        let varmap = VarMap::new();
        let net =
            KeypointNet::new(&VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        let hard = hard_crops(&net, &set).unwrap();
        let mut worst = vec![0.0f64; set.len()];
        for (i, chunk) in set.chunks(1).enumerate() {
            for_each_keypoint_error(&net, chunk, false, |_, _, _, e| {
                worst[i] = worst[i].max(e);
            })
            .unwrap();
        }
        let expected: Vec<usize> = (0..set.len()).filter(|&i| worst[i] > 3.0).collect();
        assert_eq!(hard, expected);
        // an untrained network is off on every crop
        assert_eq!(hard.len(), set.len());
        // with a share of 1 every crop of a batch is a hard one: a batch drawn from the one hard
        // crop [2] equals that crop (up to the flip and the colour jitter, so compare the
        // targets, which only the flip changes)
        let one = KeypointEmphasis {
            hard_share: 1.0,
            ..KeypointEmphasis::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let [_, target, _] = keypoint_batch(&set, &[2], &one, &mut rng, 8, &Device::Cpu).unwrap();
        let alone = KeypointEmphasis::default();
        let only = vec![set[2].clone()];
        let (mut plain, mut flipped) = (None, None);
        for seed in 0..16 {
            let mut r = ChaCha8Rng::seed_from_u64(seed);
            let [_, t, _] = keypoint_batch(&only, &[], &alone, &mut r, 1, &Device::Cpu).unwrap();
            let mut replay = ChaCha8Rng::seed_from_u64(seed);
            let _ = replay.random_range(0..1usize);
            let t: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            if replay.random::<bool>() {
                flipped = Some(t);
            } else {
                plain = Some(t);
            }
        }
        let (plain, flipped) = (plain.unwrap(), flipped.unwrap());
        for b in 0..8 {
            let t: Vec<f32> = target
                .get(b)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert!(
                t == plain || t == flipped,
                "batch crop {b} is not the hard crop"
            );
        }
        // an index past the training set is an error, not a panic
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        assert!(keypoint_batch(&set, &[99], &one, &mut rng, 2, &Device::Cpu).is_err());
    }

    #[test]
    fn bad_keypoint_emphasis_is_rejected() {
        assert!(KeypointEmphasis::default().validate().is_ok());
        for (w, h) in [
            (0.0, 0.0),
            (-1.0, 0.0),
            (f64::NAN, 0.0),
            (1.0, -0.1),
            (1.0, 1.5),
        ] {
            let e = KeypointEmphasis {
                hidden_weight: w,
                hard_share: h,
                ..KeypointEmphasis::default()
            };
            assert!(matches!(e.validate(), Err(LearnedError::Input(_))), "{e:?}");
        }
        let e = KeypointEmphasis {
            hidden_weight: f64::INFINITY,
            hard_share: 0.5,
            ..KeypointEmphasis::default()
        };
        assert!(e.validate().is_err());
        for (focus_share, ema_decay) in [
            (-0.1, 0.0),
            (1.5, 0.0),
            (f64::NAN, 0.0),
            (0.5, 1.0),
            (0.5, -0.5),
            (0.5, f64::NAN),
        ] {
            let e = KeypointEmphasis {
                focus_share,
                ema_decay,
                ..KeypointEmphasis::default()
            };
            assert!(matches!(e.validate(), Err(LearnedError::Input(_))), "{e:?}");
        }
        let e = KeypointEmphasis {
            focus_share: 1.0,
            ema_decay: 0.998,
            hard_every: 400,
            ..KeypointEmphasis::default()
        };
        assert!(e.validate().is_ok());
    }

    #[test]
    fn focused_crops_are_at_the_focus_views_and_distances() {
        let sampler = SceneSampler {
            range: [1.5, 10.0],
            ..SceneSampler::default()
        };
        let set = focused_keypoint_samples(&sampler, 23, 6, 1);
        assert_eq!(set.len(), 6);
        for s in &set {
            assert!(
                FOCUS_VIEWS.contains(&view_bin(s.view_yaw)),
                "{}",
                s.view_yaw
            );
            assert!(
                (FOCUS_RANGE[0]..=FOCUS_RANGE[1]).contains(&s.range),
                "{}",
                s.range
            );
            assert!(s.in_crop.iter().any(|&c| c));
        }
        // deterministic for a seed, and other crops than the uniform ones of the same seed
        let again = focused_keypoint_samples(&sampler, 23, 6, 1);
        assert!(
            set.iter()
                .zip(&again)
                .all(|(a, b)| a.keypoints == b.keypoints)
        );
        let uniform = keypoint_samples(&sampler, 23, 6, true, 1);
        assert!(
            set.iter()
                .zip(&uniform)
                .any(|(a, b)| a.keypoints != b.keypoints)
        );
    }

    #[test]
    fn the_weight_average_follows_the_weights_and_swaps_back() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let w = vb
            .get_with_hints(3, "w", candle_nn::Init::Const(1.0))
            .unwrap();
        let vars = varmap.all_vars();
        let values = |t: &Tensor| t.to_vec1::<f32>().unwrap();
        let mut ema = WeightAverage::new(&varmap, 0.75).unwrap();
        vars[0]
            .set(&Tensor::new(&[5f32, 1.0, -3.0], &Device::Cpu).unwrap())
            .unwrap();
        ema.update().unwrap();
        // 0.75 * 1 + 0.25 * new
        let expected = [2.0f32, 1.0, 0.0];
        assert_eq!(values(&ema.average[0]), expected);
        let current = ema.swap_in().unwrap();
        assert_eq!(values(&w), expected);
        assert_eq!(values(&current[0]), [5.0, 1.0, -3.0]);
        ema.restore(&current).unwrap();
        assert_eq!(values(&w), [5.0, 1.0, -3.0]);
        // the average is not changed by the swaps
        assert_eq!(values(&ema.average[0]), expected);
    }

    #[test]
    fn the_keypoint_validation_set_is_not_the_held_out_set() {
        let sampler = SceneSampler {
            range: [1.5, 10.0],
            ..SceneSampler::default()
        };
        let val = keypoint_samples(&sampler, KEYPOINT_VALIDATION_SEED, 4, false, 1);
        let held = keypoint_samples(&sampler, HELD_OUT_SEED, 4, false, 1);
        for v in &val {
            assert!(held.iter().all(|h| h.keypoints != v.keypoints));
        }
    }

    #[test]
    fn a_checkpoint_is_better_with_more_within_3px_then_a_lower_mean() {
        let m = |w, e| KeypointMetrics {
            within_3px: w,
            mean_px: e,
            ..KeypointMetrics::default()
        };
        assert!(better_keypoints(&m(0.95, 1.6), &m(0.94, 1.4)));
        assert!(!better_keypoints(&m(0.94, 1.4), &m(0.95, 1.6)));
        assert!(better_keypoints(&m(0.95, 1.4), &m(0.95, 1.5)));
        assert!(!better_keypoints(&m(0.95, 1.5), &m(0.95, 1.5)));
    }

    #[test]
    fn view_sectors_are_centred_on_the_back_the_sides_and_the_front() {
        let deg = f64::to_radians;
        assert_eq!(view_bin(deg(0.0)), 0);
        assert_eq!(view_bin(deg(-20.0)), 0);
        assert_eq!(view_bin(deg(30.0)), 1);
        assert_eq!(view_bin(deg(90.0)), 2);
        assert_eq!(view_bin(deg(179.0)), 4);
        assert_eq!(view_bin(deg(-179.0)), 4);
        assert_eq!(view_bin(deg(-90.0)), 6);
        assert_eq!(view_bin(deg(-40.0)), 7);
    }

    #[test]
    fn a_gross_error_is_classified_by_the_keypoint_it_landed_on() {
        let truth = [
            [10.0, 50.0],
            [30.0, 50.0],
            [15.0, 40.0],
            [25.0, 40.0],
            [10.0, 10.0],
            [30.0, 10.0],
        ];
        let all = [true; KEYPOINT_COUNT];
        let mut g = GrossErrors::default();
        classify_gross(0, [29.0, 51.0], &truth, &all, &mut g); // on rear-right
        classify_gross(0, [15.5, 41.0], &truth, &all, &mut g); // on front-left
        classify_gross(1, [15.0, 39.0], &truth, &all, &mut g); // rear-right on front-left
        classify_gross(4, [10.0, 48.0], &truth, &all, &mut g); // handle on a wheel
        classify_gross(4, [20.0, 25.0], &truth, &all, &mut g); // near nothing
        let mut outside = all;
        outside[1] = false;
        classify_gross(0, [30.0, 50.0], &truth, &outside, &mut g); // partner not in the crop
        assert_eq!(
            g,
            GrossErrors {
                left_right: 1,
                front_back: 1,
                diagonal: 1,
                other_keypoint: 1,
                elsewhere: 2,
            }
        );
    }

    #[test]
    fn the_threshold_lies_between_empty_and_trolley_confidences() {
        // trolleys found at 0.9 with a good box, empties at 0.3: every threshold in (0.3, 0.9]
        // separates them, the middle one is chosen
        let mut scored: Scored = vec![(0.9, Some(0.8)); 10];
        scored.extend(vec![(0.3, None); 10]);
        let (t, m) = best_threshold(&scored);
        assert!(t > 0.5 && t < 0.7, "{t}");
        assert_eq!(m.recall, 1.0);
        assert_eq!(m.false_positive_rate, 0.0);
        assert_eq!((m.positives, m.empties), (10, 10));
    }

    #[test]
    fn a_lifted_first_round_detector_computes_its_function_of_the_block_means() {
        use candle_core::Module;
        use candle_nn::{Conv2d, Conv2dConfig};
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut randn = |shape: &[usize]| {
            let n = shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|_| 0.3 * standard_normal(&mut rng) as f32)
                .collect();
            Tensor::from_vec(v, shape, &dev).unwrap()
        };
        let mut tensors = std::collections::HashMap::new();
        tensors.insert("c1.weight".to_string(), randn(&[8, 3, 3, 3]));
        tensors.insert("c1.bias".to_string(), randn(&[8]));
        tensors.insert("c2.weight".to_string(), randn(&[16, 8, 3, 3]));
        tensors.insert("c2.bias".to_string(), randn(&[16]));
        let x = randn(&[2, 3, 64, 96]);
        let cfg = Conv2dConfig {
            padding: 1,
            stride: 2,
            ..Conv2dConfig::default()
        };
        let first_two = |t: &std::collections::HashMap<String, Tensor>, x: &Tensor| {
            let conv = |n: &str| {
                Conv2d::new(
                    t[&format!("{n}.weight")].clone(),
                    Some(t[&format!("{n}.bias")].clone()),
                    cfg,
                )
            };
            conv("c2")
                .forward(&conv("c1").forward(x).unwrap().relu().unwrap())
                .unwrap()
        };
        let old = first_two(&tensors, &x.avg_pool2d(2).unwrap());
        let mut lifted = tensors.clone();
        lift_first_detector(&mut lifted, 5).unwrap();
        assert_eq!(lifted["c1.weight"].dims(), &[nets::DET_CH1, 12, 3, 3]);
        assert_eq!(lifted["c2.weight"].dims(), &[16, nets::DET_CH1, 3, 3]);
        let new = first_two(
            &lifted,
            &nets::space_to_depth(&x, nets::DETECTOR_FOLD).unwrap(),
        );
        let diff = (old - new)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-5, "{diff}");
        // the added channels are not all zero: they have something to learn from
        let added = lifted["c1.weight"].narrow(0, 8, nets::DET_CH1 - 8).unwrap();
        let norm = added
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(norm > 0.0);
        // a lifted detector (or any other) is not lifted again
        assert!(lift_first_detector(&mut lifted, 5).is_err());
        let mut missing = tensors.clone();
        missing.remove("c2.weight");
        assert!(lift_first_detector(&mut missing, 5).is_err());
    }

    #[test]
    fn a_detector_init_lacking_a_tensor_is_an_error() {
        let dir = std::env::temp_dir().join(format!("robot-detector-init-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let full = dir.join("full.safetensors");
        let partial = dir.join("partial.safetensors");
        let source = VarMap::new();
        DetectorNet::new(&VarBuilder::from_varmap(&source, DType::F32, &Device::Cpu)).unwrap();
        source.save(&full).unwrap();
        let mut tensors = super::super::load_tensors(&full, &Device::Cpu).unwrap();
        tensors.remove("head.weight");
        candle_core::safetensors::save(&tensors, &partial).unwrap();
        let fresh = || {
            let vm = VarMap::new();
            DetectorNet::new(&VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
            vm
        };
        struct Silent;
        impl TrainMonitor for Silent {
            fn message(&mut self, _: &str) {}
            fn step(&mut self, _: usize, _: f64) {}
        }
        let mut monitor = Silent;
        let vm = fresh();
        load_detector_init(&vm, Some(&full), 1, &mut monitor).unwrap();
        let loaded = vm.data().lock().unwrap()["c1.bias"]
            .as_tensor()
            .to_vec1::<f32>()
            .unwrap();
        let saved = source.data().lock().unwrap()["c1.bias"]
            .as_tensor()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(loaded, saved);
        let err = load_detector_init(&fresh(), Some(&partial), 1, &mut monitor).unwrap_err();
        assert!(err.to_string().contains("head.weight"), "{err}");
        let missing = dir.join("missing.safetensors");
        assert!(matches!(
            load_detector_init(&fresh(), Some(&missing), 1, &mut monitor),
            Err(LearnedError::Io { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn hard_examples_are_the_misses_and_the_false_positives() {
        let varmap = VarMap::new();
        let net =
            DetectorNet::new(&VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        let set = trolleys_then_empty(7, 2, 2);
        assert!(set[0].bbox.is_some() && set[1].bbox.is_some());
        assert!(set[2].bbox.is_none() && set[3].bbox.is_none());
        // above every confidence: every trolley is missed, no empty image is a false positive
        assert_eq!(hard_examples(&net, &set, 1.01).unwrap(), vec![0, 1]);
        // at 0 every empty image is a false positive, a trolley only with a poor box
        let dets = decode_detections(
            &net.forward(
                &nets::batch(
                    &set.iter().map(|s| &s.image).collect::<Vec<_>>(),
                    &Device::Cpu,
                )
                .unwrap(),
            )
            .unwrap(),
        )
        .unwrap();
        let mut expected: Vec<usize> = (0..2)
            .filter(|&i| iou(&set[i].bbox.unwrap(), &dets[i].bbox) < 0.5)
            .collect();
        expected.extend([2, 3]);
        assert_eq!(hard_examples(&net, &set, 0.0).unwrap(), expected);
    }

    #[test]
    fn off_trolley_examples_are_the_trolleys_whose_best_cell_misses_them() {
        let varmap = VarMap::new();
        let net =
            DetectorNet::new(&VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        let set = trolleys_then_empty(11, 4, 2);
        let dets = coarse_detections(&net, &set).unwrap();
        let expected: Vec<usize> = (0..4)
            .filter(|&i| iou(&set[i].bbox.unwrap(), &dets[i].bbox) < OFF_TROLLEY_IOU)
            .collect();
        let off = off_trolley_examples(&net, &set).unwrap();
        assert_eq!(off, expected);
        // never an empty image, and every one of them is also a hard example at any threshold
        assert!(off.iter().all(|&i| i < 4));
        for t in [0.0, 0.5, 1.01] {
            let hard = hard_examples(&net, &set, t).unwrap();
            assert!(off.iter().all(|i| hard.contains(i)), "{off:?} {hard:?}");
        }
        // the share on the trolley is the complement, over the trolleys at the range
        let share = on_trolley_share(&net, &set, [0.0, 100.0]).unwrap();
        assert!(
            (share - (4 - off.len()) as f64 / 4.0).abs() < 1e-12,
            "{share}"
        );
    }

    #[test]
    fn the_ranking_term_asks_the_trolleys_cell_to_outrank_the_cells_away_from_it() {
        let cells = GRID_W * GRID_H;
        let dev = Device::Cpu;
        // image 0 with a trolley at cell 10 (its neighbour 11 near it), image 1 empty
        let mut obj = vec![0f32; 2 * cells];
        let mut onehot = vec![0f32; 2 * cells];
        obj[10] = 1.0;
        obj[11] = 0.5;
        onehot[10] = 1.0;
        let obj = Tensor::from_vec(obj, (2, cells), &dev).unwrap();
        let onehot = Tensor::from_vec(onehot, (2, 1, cells), &dev).unwrap();
        let loss = |own: f32, near: f32, away: f32, empty: f32| {
            let mut l = vec![-5f32; 2 * cells];
            l[10] = own;
            l[11] = near;
            l[100] = away;
            l[cells + 7] = empty;
            let l = Tensor::from_vec(l, (2, cells), &dev).unwrap();
            f64::from(
                rank_loss(&l, &obj, &onehot)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap(),
            )
        };
        let softplus = |x: f64| x.exp().ln_1p();
        // the trolley's cell far above the best cell away from it: almost no loss
        assert!(loss(12.0, 0.0, -2.0, 0.0) < 1e-4);
        // a cell away from it on top: the loss of the logit gap plus the margin
        let l = loss(0.0, 0.0, 2.0, 0.0);
        assert!((l - softplus(2.0 + RANK_MARGIN)).abs() < 1e-5, "{l}");
        // a neighbour of the trolley's cell and the empty image do not count
        assert!((loss(0.0, 9.0, 2.0, 9.0) - l).abs() < 1e-6);
        // without a trolley in the batch the term is 0
        let none = Tensor::zeros((2, 1, cells), DType::F32, &dev).unwrap();
        let l0 = rank_loss(
            &Tensor::zeros((2, cells), DType::F32, &dev).unwrap(),
            &obj,
            &none,
        )
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
        assert_eq!(l0, 0.0);
    }

    #[test]
    fn off_trolley_images_fill_their_share_of_a_batch_and_none_keeps_the_old_batches() {
        let set = trolleys_then_empty(13, 3, 3);
        let dev = Device::Cpu;
        let draw = |off: &[usize], share: f64| {
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            detector_batch(&set, &[4], off, share, &mut rng, 12, &dev).unwrap()
        };
        let same = |a: &Tensor, b: &Tensor| {
            let d = (a - b).unwrap().abs().unwrap().sum_all().unwrap();
            d.to_scalar::<f32>().unwrap() == 0.0
        };
        // a share of 0 draws nothing from the list: the same batch as without one
        let (a, b) = (draw(&[], 0.0), draw(&[1], 0.0));
        assert!(a.iter().zip(&b).all(|(x, y)| same(x, y)));
        // a share of 1 draws every image from it: every image has sample 1's trolley (its box
        // targets, flipped or not, have its size)
        assert!(set[1].bbox.is_some());
        let [_, _, _, onehot, target] = draw(&[1], 1.0);
        assert_eq!(onehot.sum_all().unwrap().to_scalar::<f32>().unwrap(), 12.0);
        let sizes: Vec<Vec<f32>> = target.narrow(1, 2, 2).unwrap().to_vec2().unwrap();
        assert!(sizes.iter().all(|s| s == &sizes[0]), "{sizes:?}");
    }

    #[test]
    fn checkpoints_are_saved_beside_the_output() {
        let p = std::path::Path::new("w").join("detector.safetensors");
        assert_eq!(
            checkpoint_path(&p, 400),
            std::path::Path::new("w").join("detector-step400.safetensors")
        );
        assert_eq!(
            checkpoint_path(std::path::Path::new("net"), 2),
            std::path::Path::new("net-step2")
        );
    }

    #[test]
    fn a_confident_detection_with_a_wrong_box_is_a_miss() {
        let scored: Scored = vec![(0.9, Some(0.3)), (0.9, Some(0.7)), (0.2, Some(0.9))];
        let m = metrics_at(&scored, 0.5);
        assert!((m.recall - 1.0 / 3.0).abs() < 1e-12, "{m:?}");
        assert!((m.mean_iou - 1.0 / 3.0).abs() < 1e-12, "{m:?}");
    }
}
