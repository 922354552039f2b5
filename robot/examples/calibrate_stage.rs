//! The detection stage's settings on the calibration set (never the held-out set): the coarse
//! detector alone, then the stage (coarse candidates, the refiner) for a few candidate counts,
//! candidate floors and coarse weights, each with its calibrated threshold and the recall and
//! false-positive rate at a few fixed thresholds:
//! `cargo run -p robot --release --example calibrate_stage -- [WEIGHTS_DIR]`.

use robot::perception::learned::train::{
    CALIBRATION_SEED, best_threshold, coarse_detections, detector_samples, metrics_at,
    score_detections, stage_detections,
};
use robot::perception::learned::{
    ChainConfig, DETECTION_THRESHOLD, DETECTOR_FILE, REFINER_FILE, candle_core::Device,
    load_detector, load_refiner, shipped_weights_dir,
};
use robot::perception::render::SceneSampler;

fn main() -> Result<(), String> {
    let dir = std::env::args()
        .nth(1)
        .map_or_else(shipped_weights_dir, std::path::PathBuf::from);
    let dev = Device::Cpu;
    let det = load_detector(&dir.join(DETECTOR_FILE), &dev).map_err(|e| e.to_string())?;
    let refiner = load_refiner(&dir.join(REFINER_FILE), &dev).map_err(|e| e.to_string())?;
    let calib = detector_samples(&SceneSampler::calibration(), CALIBRATION_SEED, 300, 2);
    let coarse = score_detections(
        &calib,
        &coarse_detections(&det, &calib).map_err(|e| e.to_string())?,
        [1.0, 8.0],
    );
    let m = metrics_at(&coarse, DETECTION_THRESHOLD);
    println!(
        "coarse detector at {DETECTION_THRESHOLD}: recall@IoU0.5 {:.3}, mean IoU {:.3}, false positives {:.3} ({} trolleys at 1-8 m, {} empty images)",
        m.recall, m.mean_iou, m.false_positive_rate, m.positives, m.empties
    );
    for (candidates, min_candidate, coarse_weight) in [
        (2, 0.05, 0.0),
        (2, 0.05, 0.3),
        (2, 0.05, 0.5),
        (2, 0.05, 0.7),
        (1, 0.05, 0.5),
        (1, 0.05, 0.7),
        (3, 0.05, 0.7),
        (2, 0.02, 0.7),
    ] {
        let cfg = ChainConfig {
            candidates,
            min_candidate,
            coarse_weight,
            ..ChainConfig::default()
        };
        let d = stage_detections(&det, &refiner, &calib, &cfg).map_err(|e| e.to_string())?;
        let scored = score_detections(&calib, &d, [1.0, 8.0]);
        let (t, m) = best_threshold(&scored);
        let boxes = scored
            .iter()
            .filter(|(_, q)| q.is_some_and(|q| q >= 0.5))
            .count();
        println!(
            "candidates {candidates}, floor {min_candidate}, coarse weight {coarse_weight}: threshold {t:.2}, recall {:.3}, mean IoU {:.3}, false positives {:.3}; boxes with IoU >= 0.5 at any score {boxes}",
            m.recall, m.mean_iou, m.false_positive_rate
        );
        for t in [0.3, 0.4, 0.5, 0.6] {
            let m = metrics_at(&scored, t);
            println!(
                "   at {t}: recall {:.3}, false positives {:.3}",
                m.recall, m.false_positive_rate
            );
        }
    }
    Ok(())
}
