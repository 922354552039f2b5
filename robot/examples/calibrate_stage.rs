//! The detection stage's settings on the calibration set (never the held-out set): the coarse
//! detector alone, then the stage (coarse candidates, the refiner) jointly over the candidate
//! count, the coarse floor (candidates below it are not refined) and the coarse weight of the
//! combined score, each with its calibrated threshold (the middle of those maximising recall
//! minus false-positive rate) and the recall and false-positive rate at a few fixed thresholds,
//! for the refiner alone, with its test-time flip, and as a cascade (a second pass on the
//! first pass's box, its box and verification score; or its box and the geometric mean of both
//! passes' verifications):
//! `cargo run -p robot --release --example calibrate_stage -- [WEIGHTS_DIR] [IMAGES] [FP_CAP]
//! [SECOND_SET]` (default the shipped weights, 300 images; `IMAGES` more images of the same
//! seeds extend the set; `FP_CAP` a second false-positive cap for the choice below;
//! `SECOND_SET` a number above 0 takes the images of another calibration set instead, drawn
//! alike from the base seed `CALIBRATION_SEED + SECOND_SET` and disjoint from the first, to
//! confirm there a choice made on the first).
//!
//! Then the keypoint network as a third verifier ([`verified_score`] with the mean keypoint
//! confidence on the crop around the refined box of the candidate with the best stage score,
//! 1-3 candidates), and the setting with the most recall at no more false positives than the
//! stage without it (and than `FP_CAP`), per budget of 1-3 candidates; for comparison also the keypoints run on every candidate (over the
//! inference budget), marked "keypoint-rescored" (not a candidate for the choice).
//!
//! The detector and the refiner run once on the best three candidates of every image (their
//! frozen forms, as the chain runs them); each setting then only recombines their outputs (as
//! `train::stage_detections` would compute them).

use robot::perception::camera::BoundingBox;
use robot::perception::learned::nets::{
    self, Detection, decode_candidates, decode_detections, decode_refinements, refine_priors,
};
use robot::perception::learned::train::{
    CALIBRATION_SEED, best_threshold, detector_samples, metrics_at, score_detections,
};
use robot::perception::learned::{
    CANDIDATE_FLOOR, CROP_MARGIN, ChainConfig, DETECTION_THRESHOLD, FLIP_TEST, LearnedChain,
    REFINER_FILE, UNVERIFIED_COARSE_WEIGHT, candle_core::Device, crop_viewport,
    shipped_weights_dir, stage_score, verified_score,
};
use robot::perception::render::{Image, SceneSampler};

/// A coarse candidate of one image, what the refiner made of it in each of [`MODES`], and the
/// keypoint network's mean confidence on the crop around its one-pass refined box (as the
/// chain would take it).
struct Candidate {
    coarse: Detection,
    refined: [Detection; MODES.len()],
    keypoint_mean: f64,
}

/// Per image, as `train::stage_detections` does: of the first `candidates` candidates whose
/// coarse confidence is at least `floor`, the detection of the one `rank` ranks highest (`rank`
/// gives the ranking score and the detection); without one, the coarse box with confidence 0.
fn choose(
    coarse: &[Detection],
    refined: &[Vec<Candidate>],
    candidates: usize,
    floor: f64,
    rank: impl Fn(&Candidate) -> (f64, Detection),
) -> Vec<Detection> {
    coarse
        .iter()
        .zip(refined)
        .map(|(c, cands)| {
            cands
                .iter()
                .take(candidates)
                .filter(|cand| cand.coarse.confidence >= floor)
                .map(&rank)
                .max_by(|a, b| a.0.total_cmp(&b.0))
                .map_or(
                    Detection {
                        confidence: 0.0,
                        ..*c
                    },
                    |(_, d)| d,
                )
        })
        .collect()
}

/// The refiner's modes compared.
const MODES: [&str; 4] = [
    "one pass",
    "test-time flip",
    "cascade",
    "cascade, both verifications",
];

/// Weights of the keypoints' mean confidence in the keypoint-verified score.
const KP_WEIGHTS: [f64; 5] = [0.25, 0.4, 0.5, 0.6, 0.75];
/// Their labels.
const KP_MODES: [&str; 5] = [
    "keypoint-verified 0.25",
    "keypoint-verified 0.4",
    "keypoint-verified 0.5",
    "keypoint-verified 0.6",
    "keypoint-verified 0.75",
];

/// Labels of the keypoint rescoring of every candidate (over the inference budget).
const KP_RESCORED: [&str; 5] = [
    "keypoint-rescored 0.25",
    "keypoint-rescored 0.4",
    "keypoint-rescored 0.5",
    "keypoint-rescored 0.6",
    "keypoint-rescored 0.75",
];

/// Candidates refined per image (the largest count of the grid).
const MAX_CANDIDATES: usize = 3;

fn main() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .map_or_else(shipped_weights_dir, std::path::PathBuf::from);
    let n: usize = args
        .next()
        .map_or(Ok(300), |s| s.parse())
        .map_err(|e| format!("IMAGES: {e}"))?;
    let extra_cap: Option<f64> = args
        .next()
        .map(|s| s.parse::<f64>())
        .transpose()
        .map_err(|e| format!("FP_CAP: {e}"))?;
    let second_set: u64 = args
        .next()
        .map_or(Ok(0), |s| s.parse())
        .map_err(|e| format!("SECOND_SET: {e}"))?;
    if let Some(c) = extra_cap
        && !(0.0..=1.0).contains(&c)
    {
        return Err(format!("FP_CAP must be in [0, 1], got {c}"));
    }
    let dev = Device::Cpu;
    let e = |e: robot::perception::learned::LearnedError| e.to_string();
    let chain = LearnedChain::load(&dir, ChainConfig::default()).map_err(e)?;
    let (det, keypoints) = (&chain.frozen().detector, &chain.frozen().keypoints);
    let Some(refiner) = &chain.frozen().refiner else {
        return Err(format!("no {REFINER_FILE} in {}", dir.display()));
    };
    let base = CALIBRATION_SEED
        .checked_add(second_set)
        .ok_or_else(|| format!("SECOND_SET {second_set} is too large"))?;
    let calib = detector_samples(&SceneSampler::calibration(), base, n);
    // per image: the coarse best cell, and the best three candidates with their refinements
    // and keypoint confidences (none without a candidate)
    let mut coarse = Vec::with_capacity(n);
    let mut refined: Vec<Vec<Candidate>> = Vec::with_capacity(n);
    for s in &calib {
        let raw = det
            .forward(&nets::batch(&[&s.image], &dev).map_err(e)?)
            .map_err(|e| e.to_string())?;
        coarse.push(decode_detections(&raw).map_err(e)?[0]);
        let cands = decode_candidates(&raw, MAX_CANDIDATES, 0.0)
            .map_err(e)?
            .into_iter()
            .next()
            .unwrap_or_default();
        if cands.is_empty() {
            refined.push(Vec::new());
            continue;
        }
        // The refiner's full-resolution crops around boxes, as the chain renders them.
        let refiner_crops = |boxes: &[BoundingBox]| -> Vec<Image> {
            boxes
                .iter()
                .map(|b| {
                    let vp = refiner.viewport(b);
                    s.scene.render(&vp, vp.samples(2))
                })
                .collect()
        };
        let boxes: Vec<_> = cands.iter().map(|c| c.bbox).collect();
        let crops = refiner_crops(&boxes);
        let refs: Vec<&Image> = crops.iter().collect();
        let (x, prior) = (
            nets::batch(&refs, &dev).map_err(e)?,
            refine_priors(&boxes, &dev).map_err(e)?,
        );
        let mut r = Vec::new();
        for flip in [false, true] {
            let out = refiner
                .forward_flip(&x, &prior, flip)
                .map_err(|e| e.to_string())?;
            r.push(decode_refinements(&out, &boxes).map_err(e)?);
        }
        let kimgs: Vec<Image> = r[0]
            .iter()
            .map(|d| {
                let crop = crop_viewport(&d.bbox, CROP_MARGIN);
                s.scene.render(&crop, crop.samples(2))
            })
            .collect();
        let krefs: Vec<&Image> = kimgs.iter().collect();
        let kps =
            nets::predict_keypoints(keypoints, &nets::batch(&krefs, &dev).map_err(e)?, FLIP_TEST)
                .map_err(e)?;
        let kp_mean: Vec<f64> = kps
            .iter()
            .map(|k| k.iter().map(|k| k.confidence).sum::<f64>() / k.len() as f64)
            .collect();
        // the cascade: the first pass's boxes refined again
        let boxes2: Vec<_> = r[0].iter().map(|d| d.bbox).collect();
        let crops2 = refiner_crops(&boxes2);
        let refs2: Vec<&Image> = crops2.iter().collect();
        let out = refiner
            .forward_flip(
                &nets::batch(&refs2, &dev).map_err(e)?,
                &refine_priors(&boxes2, &dev).map_err(e)?,
                false,
            )
            .map_err(|e| e.to_string())?;
        let second = decode_refinements(&out, &boxes2).map_err(e)?;
        refined.push(
            cands
                .into_iter()
                .zip(kp_mean)
                .enumerate()
                .map(|(i, (c, keypoint_mean))| {
                    let both = Detection {
                        confidence: (r[0][i].confidence * second[i].confidence).sqrt(),
                        ..second[i]
                    };
                    Candidate {
                        coarse: c,
                        refined: [r[0][i], r[1][i], second[i], both],
                        keypoint_mean,
                    }
                })
                .collect(),
        );
    }
    let scored = score_detections(&calib, &coarse, [1.0, 8.0]);
    let m = metrics_at(&scored, DETECTION_THRESHOLD);
    println!(
        "coarse detector at {DETECTION_THRESHOLD}: recall@IoU0.5 {:.3}, mean IoU {:.3}, false positives {:.3} ({} trolleys at 1-8 m, {} empty images)",
        m.recall, m.mean_iou, m.false_positive_rate, m.positives, m.empties
    );
    let mut rows = Vec::new();
    for (mode, candidates) in
        (0..MODES.len()).flat_map(|f| (1..=MAX_CANDIDATES).map(move |c| (f, c)))
    {
        for floor in [0.02, 0.05, 0.1, 0.2] {
            for weight in [0.0, 0.3, 0.4, 0.5, 0.6, 0.7] {
                // as train::stage_detections: the best combined score of the refined
                // candidates above the floor, the coarse box with confidence 0 without one
                let dets = choose(&coarse, &refined, candidates, floor, |c| {
                    let r = c.refined[mode];
                    let score = stage_score(c.coarse.confidence, r.confidence, weight);
                    (
                        score,
                        Detection {
                            confidence: score,
                            ..r
                        },
                    )
                });
                let scored = score_detections(&calib, &dets, [1.0, 8.0]);
                let (t, m) = best_threshold(&scored);
                rows.push((MODES[mode], candidates, floor, weight, t, m, scored));
            }
        }
    }
    // the keypoint network as a third verifier: of the best `candidates` candidates above the
    // floor the one with the best stage score (one pass), its score times the keypoints' mean
    // confidence to the power k (the score's geometric weighting); the keypoints run once
    for candidates in 1..=MAX_CANDIDATES {
        for floor in [0.02, 0.05, 0.1] {
            for weight in [0.3, 0.5, 0.7] {
                for (label, k) in KP_MODES.iter().zip(KP_WEIGHTS) {
                    let dets = choose(&coarse, &refined, candidates, floor, |c| {
                        let r = c.refined[0];
                        let stage = stage_score(c.coarse.confidence, r.confidence, weight);
                        let confidence = verified_score(stage, &[c.keypoint_mean], k);
                        (stage, Detection { confidence, ..r })
                    });
                    let scored = score_detections(&calib, &dets, [1.0, 8.0]);
                    let (t, m) = best_threshold(&scored);
                    rows.push((label, candidates, floor, weight, t, m, scored));
                }
            }
        }
    }
    // for comparison (over the inference budget: the keypoints once per candidate): the best
    // keypoint-verified score of the best `candidates` candidates
    for candidates in 2..=MAX_CANDIDATES {
        for weight in [0.5, 0.7] {
            for (label, k) in KP_RESCORED.iter().zip(KP_WEIGHTS) {
                let dets = choose(&coarse, &refined, candidates, CANDIDATE_FLOOR, |c| {
                    let r = c.refined[0];
                    let stage = stage_score(c.coarse.confidence, r.confidence, weight);
                    let confidence = verified_score(stage, &[c.keypoint_mean], k);
                    (confidence, Detection { confidence, ..r })
                });
                let scored = score_detections(&calib, &dets, [1.0, 8.0]);
                let (t, m) = best_threshold(&scored);
                rows.push((label, candidates, CANDIDATE_FLOOR, weight, t, m, scored));
            }
        }
    }
    for (mode, candidates, floor, weight, t, m, scored) in &rows {
        let fixed: Vec<String> = [0.4, 0.5, 0.6]
            .iter()
            .map(|&t| {
                let m = metrics_at(scored, t);
                format!("{t}: {:.3} / {:.3}", m.recall, m.false_positive_rate)
            })
            .collect();
        println!(
            "{mode}, candidates {candidates}, floor {floor}, coarse weight {weight}: threshold {t:.2}, recall {:.3}, mean IoU {:.3}, false positives {:.3} (recall / false positives at {})",
            m.recall,
            m.mean_iou,
            m.false_positive_rate,
            fixed.join(", ")
        );
    }
    // the most recall at no more false positives than the stage had before the keypoint
    // verification (one pass, one candidate, the shipped floor, round four's weight, its
    // calibrated threshold; without that row, no cap)
    let cap = rows
        .iter()
        .find(|r| {
            r.0 == MODES[0] && r.1 == 1 && r.2 == CANDIDATE_FLOOR && r.3 == UNVERIFIED_COARSE_WEIGHT
        })
        .map_or(1.0, |r| r.5.false_positive_rate);
    // an optional second cap (the third argument), e.g. the shipped chain's false-positive
    // rate, and the choice per candidate budget (the refiner runs once per candidate)
    let caps: Vec<(f64, &str)> = std::iter::once((cap, "the stage's without the keypoints"))
        .chain(extra_cap.map(|c| (c, "given")))
        .collect();
    for (cap, what) in caps {
        let capped = |scored: &robot::perception::learned::train::Scored| {
            (5..=95)
                .map(|i| f64::from(i) / 100.0)
                .map(|t| (t, metrics_at(scored, t)))
                .find(|(_, m)| m.false_positive_rate <= cap + 1e-12)
        };
        for max_candidates in (1..=MAX_CANDIDATES).rev() {
            let mut best_capped: Option<(f64, String)> = None;
            for (mode, candidates, floor, weight, _, _, scored) in &rows {
                if mode.starts_with("keypoint-rescored") || *candidates > max_candidates {
                    continue;
                }
                if let Some((t, m)) = capped(scored)
                    && best_capped.as_ref().is_none_or(|b| m.recall > b.0 + 1e-12)
                {
                    best_capped = Some((
                        m.recall,
                        format!(
                            "{mode}, candidates {candidates}, floor {floor}, coarse weight {weight}, threshold {t:.2}: recall {:.3}, mean IoU {:.3}, false positives {:.3}",
                            m.recall, m.mean_iou, m.false_positive_rate
                        ),
                    ));
                }
            }
            if let Some((_, text)) = best_capped {
                println!(
                    "most recall at false positives <= {cap:.3} ({what}), at most {max_candidates} candidates: {text}"
                );
            }
        }
    }
    let best = rows
        .iter()
        .map(|r| r.5.recall - r.5.false_positive_rate)
        .fold(f64::NEG_INFINITY, f64::max);
    println!("best recall minus false positives {best:.3}, reached by:");
    for (mode, candidates, floor, weight, t, m, _) in &rows {
        if m.recall - m.false_positive_rate >= best - 1e-12 {
            println!(
                "  {mode}, candidates {candidates}, floor {floor}, coarse weight {weight}, threshold {t:.2}: recall {:.3}, false positives {:.3}",
                m.recall, m.false_positive_rate
            );
        }
    }
    Ok(())
}
