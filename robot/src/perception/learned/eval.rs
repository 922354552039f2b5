//! The whole mono chain with either keypoint source on identical rendered scenes.

use serde::Serialize;

use super::{LearnedChain, LearnedError, train};
use crate::perception::camera::{KeypointNoise, SimulatedKeypoints};
use crate::perception::mono::{MonoConfig, MonoEstimator};
use crate::perception::render::SceneSampler;

/// Pose errors of one keypoint source over the scenes.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ChainStats {
    /// The source.
    pub name: String,
    /// Scenes.
    pub trials: usize,
    /// Scenes without an estimate (no detection, fewer than 4 keypoints, no consensus).
    pub failures: usize,
    /// Mean position error over the estimates (m).
    pub mean_pos: f64,
    /// Median position error (m).
    pub median_pos: f64,
    /// Mean yaw error (rad).
    pub mean_yaw: f64,
    /// Median yaw error (rad).
    pub median_yaw: f64,
    /// Mean keypoints used per estimate.
    pub mean_keypoints: f64,
    /// Mean wall time per frame (ms): rendering excluded for the learned source, whose
    /// detector + refiner + keypoint inference alone is timed.
    pub mean_ms: f64,
    /// Estimates with a yaw error above [`GROSS_YAW`].
    pub gross_yaw: usize,
    /// Of those, the ones turned by about π (yaw error above π - [`GROSS_YAW`]): front and back
    /// swapped.
    pub flipped_yaw: usize,
    /// Estimates with a yaw error above [`GROSS_YAW`] per view-yaw sector of the truth
    /// ([`train::view_bin`]: 0 the back, 4 the front).
    pub gross_per_view: [usize; train::VIEW_BINS],
}

/// A yaw error above this (rad) is a gross one.
pub const GROSS_YAW: f64 = 0.3;

/// One estimate's position error (m), yaw error (rad), keypoints used and the true view yaw.
type Err4 = (f64, f64, usize, f64);

fn stats(name: &str, trials: usize, errs: &mut [Err4], ms: f64) -> ChainStats {
    let n = errs.len();
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        if v.is_empty() { 0.0 } else { v[v.len() / 2] }
    };
    let mut pos: Vec<f64> = errs.iter().map(|e| e.0).collect();
    let mut yaw: Vec<f64> = errs.iter().map(|e| e.1).collect();
    ChainStats {
        name: name.to_owned(),
        trials,
        failures: trials - n,
        mean_pos: pos.iter().sum::<f64>() / n.max(1) as f64,
        median_pos: median(&mut pos),
        mean_yaw: yaw.iter().sum::<f64>() / n.max(1) as f64,
        median_yaw: median(&mut yaw),
        mean_keypoints: errs.iter().map(|e| e.2 as f64).sum::<f64>() / n.max(1) as f64,
        mean_ms: ms,
        gross_yaw: errs.iter().filter(|e| e.1 > GROSS_YAW).count(),
        flipped_yaw: errs
            .iter()
            .filter(|e| e.1 > std::f64::consts::PI - GROSS_YAW)
            .count(),
        gross_per_view: std::array::from_fn(|b| {
            errs.iter()
                .filter(|e| e.1 > GROSS_YAW && train::view_bin(e.3) == b)
                .count()
        }),
    }
}

/// Runs `trials` rendered scenes at `range` (random yaw, people and boxes around, occluders on
/// the line of sight as [`SceneSampler::default`]) through the learned chain and, on the same
/// poses, through the geometric simulated keypoints (2 px noise, self-occlusion); both feed the
/// same [`MonoEstimator`].
///
/// # Errors
/// A tensor error.
pub fn compare_sources(
    chain: &LearnedChain,
    seed: u64,
    trials: usize,
    range: [f64; 2],
) -> Result<[ChainStats; 2], LearnedError> {
    let sampler = SceneSampler {
        range,
        empty_rate: 0.0,
        ..SceneSampler::default()
    };
    let mono = MonoEstimator::new(
        crate::perception::PinholeCamera::REFERENCE,
        crate::perception::SensorMount::CAMERA,
        MonoConfig::default(),
    );
    let mut geo = SimulatedKeypoints::new(
        crate::perception::PinholeCamera::REFERENCE,
        KeypointNoise::default(),
        seed,
    );
    let (mut learned, mut geometric) = (Vec::new(), Vec::new());
    let mut infer_s = 0.0;
    for i in 0..trials as u64 {
        let scene = sampler.sample(seed.wrapping_mul(1_000_003).wrapping_add(i));
        let Some(truth) = scene.trolley else { continue };
        let view = train::view_yaw_of(&scene);
        let small = scene.render(&super::DETECTOR_VIEWPORT, chain.config.detector_samples);
        let t0 = std::time::Instant::now();
        let mut render_s = 0.0;
        let samples = chain.config.crop_samples;
        let frame = chain
            .run_on(&small, &mut |vp| {
                let t = std::time::Instant::now();
                let image = scene.render(vp, vp.samples(samples));
                render_s += t.elapsed().as_secs_f64();
                image
            })?
            .map(|out| out.frame(chain.config.min_keypoint));
        infer_s += t0.elapsed().as_secs_f64() - render_s;
        if let Some(f) = frame
            && let Some(e) = chain.estimate(&mono, &f)
        {
            learned.push((
                e.trolley.distance(&truth),
                e.trolley.heading_error(&truth),
                e.used.iter().filter(|u| **u).count(),
                view,
            ));
        }
        let cam = crate::perception::SensorMount::CAMERA.camera_from_trolley(&truth);
        if let Some(obs) = geo.observe(&cam)
            && let Ok(e) = mono.estimate(&obs.frame)
        {
            geometric.push((
                e.trolley.distance(&truth),
                e.trolley.heading_error(&truth),
                e.used.iter().filter(|u| **u).count(),
                view,
            ));
        }
    }
    Ok([
        stats(
            "learned (detector + hourglass keypoints)",
            trials,
            &mut learned,
            1e3 * infer_s / trials.max(1) as f64,
        ),
        stats(
            "geometric (projected model, 2 px noise)",
            trials,
            &mut geometric,
            0.0,
        ),
    ])
}
