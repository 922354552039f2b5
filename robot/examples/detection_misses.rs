//! The detection stage's misses, one line per trolley at 1-8 m that the stage gets wrong, and
//! what the coarse candidates and the refiner said about it:
//! `cargo run -p robot --release --example detection_misses -- [WEIGHTS_DIR] [calibration|held-out] [N]`
//! (default the shipped weights, the calibration set, 300 images).
//!
//! Per trolley: range, whether its box is cut by the image's edge, the best coarse cell's
//! confidence and IoU, the best IoU of the top three candidates and of their refined boxes,
//! the refiner's verification and IoU on the best candidate, the IoU after a second refinement
//! pass, the keypoints' mean confidence and the score; then the share of trolleys each fix
//! would reach (a second pass, the best of three candidates) and the misses by cause. With
//! `DUMP_DIR` set, the false positives' views and crops are written there as PNG. The score is
//! the shipped chain's: the stage's (`COARSE_WEIGHT`) verified by the keypoints
//! (`KEYPOINT_WEIGHT`) against `REFINED_THRESHOLD`.

use robot::perception::learned::nets::{
    self, Detection, decode_candidates, decode_refinements, refine_priors,
};
use robot::perception::learned::train::{CALIBRATION_SEED, HELD_OUT_SEED, detector_samples};
use robot::perception::learned::{
    COARSE_WEIGHT, CROP_MARGIN, ChainConfig, FLIP_TEST, KEYPOINT_WEIGHT, LearnedChain,
    REFINED_THRESHOLD, REFINER_FILE, candle_core::Device, crop_viewport, iou, shipped_weights_dir,
    stage_score, verified_score,
};
use robot::perception::render::{Image, SceneSampler};

fn main() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .map_or_else(shipped_weights_dir, std::path::PathBuf::from);
    let set = args.next().unwrap_or_else(|| "calibration".into());
    let n: usize = args
        .next()
        .map_or(Ok(300), |s| s.parse())
        .map_err(|e| format!("N: {e}"))?;
    let (sampler, seed) = match set.as_str() {
        "calibration" => (SceneSampler::calibration(), CALIBRATION_SEED),
        "held-out" => (SceneSampler::default(), HELD_OUT_SEED),
        other => return Err(format!("unknown set {other} (calibration or held-out)")),
    };
    let dev = Device::Cpu;
    let e = |e: robot::perception::learned::LearnedError| e.to_string();
    // the networks' frozen forms, as the chain runs them
    let chain = LearnedChain::load(&dir, ChainConfig::default()).map_err(e)?;
    let (det, keypoints) = (&chain.frozen().detector, &chain.frozen().keypoints);
    let Some(refiner) = &chain.frozen().refiner else {
        return Err(format!("no {REFINER_FILE} in {}", dir.display()));
    };
    // the keypoint network's mean confidence on the crop around a refined box (the shipped
    // chain's third verifier)
    let kp_mean = |s: &robot::perception::render::Scene, b: &Detection| -> Result<f64, String> {
        let crop = crop_viewport(&b.bbox, CROP_MARGIN);
        let image = s.render(&crop, crop.samples(2));
        let kps = nets::predict_keypoints(
            keypoints,
            &nets::batch(&[&image], &dev).map_err(e)?,
            FLIP_TEST,
        )
        .map_err(e)?;
        Ok(kps[0].iter().map(|k| k.confidence).sum::<f64>() / kps[0].len() as f64)
    };
    let samples = detector_samples(&sampler, seed, n);
    let refine = |s: &robot::perception::render::Scene,
                  boxes: &[Detection]|
     -> Result<Vec<Detection>, String> {
        let b: Vec<_> = boxes.iter().map(|d| d.bbox).collect();
        let crops: Vec<Image> = b
            .iter()
            .map(|bb| {
                let vp = refiner.viewport(bb);
                s.render(&vp, vp.samples(2))
            })
            .collect();
        let refs: Vec<&Image> = crops.iter().collect();
        let x = nets::batch(&refs, &dev).map_err(e)?;
        let out = refiner
            .forward_flip(&x, &refine_priors(&b, &dev).map_err(e)?, false)
            .map_err(|e| e.to_string())?;
        decode_refinements(&out, &b).map_err(e)
    };
    let (mut pos, mut hits, mut hits2, mut hits_top3, mut fp, mut empties) = (0, 0, 0, 0, 0, 0);
    let mut hits_top3r = 0;
    let mut bins = [[0usize; 4]; 7];
    // misses by cause: the best coarse cell is not on the trolley (IoU < 0.3) but one of the
    // top three is (IoU >= 0.5) / none is; the refined box fits (IoU >= 0.5) but the score is
    // below the threshold; the refined box does not fit and the score is low; the score is
    // above the threshold but the refined box does not fit
    let mut causes = [0usize; 5];
    println!(
        "range trunc | coarse conf IoU | top3 IoU refined | verif IoU | pass2 IoU | keypoints score"
    );
    for s in &samples {
        let raw = det
            .forward(&nets::batch(&[&s.image], &dev).map_err(e)?)
            .map_err(|e| e.to_string())?;
        let cands = decode_candidates(&raw, 3, 0.0)
            .map_err(e)?
            .into_iter()
            .next()
            .unwrap_or_default();
        let Some(best) = cands.first().copied() else {
            continue;
        };
        let rs = refine(&s.scene, &cands)?;
        let r = rs[0];
        let kp = kp_mean(&s.scene, &r)?;
        let score = verified_score(
            stage_score(best.confidence, r.confidence, COARSE_WEIGHT),
            &[kp],
            KEYPOINT_WEIGHT,
        );
        let Some(truth) = s.bbox else {
            empties += 1;
            if score >= REFINED_THRESHOLD {
                fp += 1;
                if let Ok(dump) = std::env::var("DUMP_DIR") {
                    // the false positive's view (full image at 1/2) and its refiner crop
                    let half = robot::perception::render::Viewport {
                        u0: 0.0,
                        v0: 0.0,
                        scale: 2.0,
                        width: 640,
                        height: 360,
                    };
                    let vp = refiner.viewport(&best.bbox);
                    for (name, image) in [
                        ("view", s.scene.render(&half, 1)),
                        ("crop", s.scene.render(&vp, vp.samples(2))),
                    ] {
                        std::fs::write(format!("{dump}/fp{fp}_{name}.png"), image.to_png()?)
                            .map_err(|e| e.to_string())?;
                    }
                }
                println!(
                    "FALSE POSITIVE coarse {:.2} verif {:.2} keypoints {kp:.2} score {score:.2}",
                    best.confidence, r.confidence
                );
            }
            continue;
        };
        if !(1.0..=8.0).contains(&s.range) {
            continue;
        }
        pos += 1;
        let bin = ((s.range - 1.0) as usize).min(6);
        bins[bin][0] += 1;
        let r2 = refine(&s.scene, &[r])?[0];
        let top3 = cands
            .iter()
            .map(|c| iou(&truth, &c.bbox))
            .fold(0.0, f64::max);
        // the best refined box of the top three candidates
        let top3r = rs.iter().map(|c| iou(&truth, &c.bbox)).fold(0.0, f64::max);
        hits_top3r += usize::from(top3r >= 0.5);
        let (qc, qr, qr2) = (
            iou(&truth, &best.bbox),
            iou(&truth, &r.bbox),
            iou(&truth, &r2.bbox),
        );
        let ok = score >= REFINED_THRESHOLD && qr >= 0.5;
        hits += usize::from(ok);
        hits2 += usize::from(score >= REFINED_THRESHOLD && qr2 >= 0.5);
        hits_top3 += usize::from(top3 >= 0.5);
        if !ok {
            let low = score < REFINED_THRESHOLD;
            let cause = if qc < 0.3 {
                usize::from(top3 < 0.5)
            } else if qr >= 0.5 {
                2
            } else if low {
                3
            } else {
                4
            };
            causes[cause] += 1;
            let edge = 0.5;
            let trunc = truth.u_min <= edge
                || truth.v_min <= edge
                || truth.u_max >= 1280.0 - edge
                || truth.v_max >= 720.0 - edge;
            if score < REFINED_THRESHOLD {
                bins[bin][2] += 1;
            } else {
                bins[bin][3] += 1;
            }
            println!(
                "{:.2} {} | {:.2} {:.2} | {:.2} {top3r:.2} | {:.2} {:.2} | {:.2} | {kp:.2} {score:.2}  w {:.0} h {:.0}",
                s.range,
                if trunc { "T" } else { "-" },
                best.confidence,
                qc,
                top3,
                r.confidence,
                qr,
                qr2,
                truth.width(),
                truth.height()
            );
        } else {
            bins[bin][1] += 1;
        }
    }
    println!(
        "{set}, {n} images: {hits} of {pos} trolleys at 1-8 m (recall {:.3}); with a second pass {hits2}; a candidate of the top 3 with IoU >= 0.5: {hits_top3}, a refined one: {hits_top3r}; false positives {fp} of {empties} empty images",
        hits as f64 / pos.max(1) as f64
    );
    println!(
        "misses by cause: best cell off the trolley {} (a top-3 candidate on it) + {} (none); refined box fits, score too low {}; box poor and score low {}; score above the threshold, box poor {}",
        causes[0], causes[1], causes[2], causes[3], causes[4]
    );
    for (i, b) in bins.iter().enumerate() {
        println!(
            "  {}-{} m: {} of {} ({} below the threshold, {} poor boxes)",
            i + 1,
            i + 2,
            b[1],
            b[0],
            b[2],
            b[3]
        );
    }
    Ok(())
}
