//! Inference time of the learned chain per frame: detector on the 320 x 192 image, the refiner
//! on the crops of its best candidates, the keypoint network on the 64 x 64 crop (rendering
//! excluded), as the chain runs them (their frozen forms), and each network through candle for
//! comparison: `cargo bench -p robot --bench learned_inference`.

use criterion::{Criterion, criterion_group, criterion_main};
use robot::perception::learned::candle_core::Device;
use robot::perception::learned::nets::{batch, predict_keypoints, refine_priors};
use robot::perception::learned::{LearnedChain, crop_viewport};
use robot::perception::render::{DETECTOR_RAYS, DETECTOR_VIEWPORT, Image, SceneSampler, Viewport};

fn bench(c: &mut Criterion) {
    let Ok(chain) = LearnedChain::shipped() else {
        eprintln!("learned_inference: the shipped weights could not be loaded");
        return;
    };
    let sampler = SceneSampler {
        range: [3.0, 8.0],
        empty_rate: 0.0,
        ..SceneSampler::default()
    };
    let scene = sampler.sample(5);
    let small = scene.render(&DETECTOR_VIEWPORT, DETECTOR_RAYS);
    // the refiner's crops, rendered once: the timed runs look them up
    let mut rendered: Vec<(Viewport, Image)> = Vec::new();
    let Ok(det) = chain.detect_stage(&small, &mut |vp| {
        let image = scene.render(vp, vp.samples(2));
        rendered.push((*vp, image.clone()));
        image
    }) else {
        eprintln!("learned_inference: the detection stage failed");
        return;
    };
    // the nearest of the rendered crops (the detector's output may differ in the last bits
    // between calls); counted when none is within a pixel
    let misses = std::cell::Cell::new(0usize);
    let lookup = |vp: &Viewport| {
        let near = rendered
            .iter()
            .find(|(v, _)| (v.u0 - vp.u0).abs() < 1.0 && (v.v0 - vp.v0).abs() < 1.0);
        near.map_or_else(
            || {
                misses.set(misses.get() + 1);
                scene.render(vp, vp.samples(2))
            },
            |(_, im)| im.clone(),
        )
    };
    let crop = crop_viewport(&det.bbox, chain.config.crop_margin);
    let image = scene.render(&crop, crop.samples(2));
    eprintln!(
        "learned_inference: {} refiner crops per frame (refining: {})",
        rendered.len(),
        chain.refining()
    );
    c.bench_function("detection stage + keypoints per frame", |b| {
        b.iter(|| {
            let det = chain.detect_stage(std::hint::black_box(&small), &mut |vp| lookup(vp));
            let kps = chain.keypoints_in(std::hint::black_box(&image), &crop);
            (det.is_ok(), kps.is_ok())
        });
    });
    c.bench_function("detection stage (detector + refiner)", |b| {
        b.iter(|| {
            chain
                .detect_stage(std::hint::black_box(&small), &mut |vp| lookup(vp))
                .is_ok()
        })
    });
    if misses.get() > 0 {
        eprintln!(
            "learned_inference: {} refiner crops rendered inside the timing (not found)",
            misses.get()
        );
    }
    let boxes: Vec<_> = rendered
        .iter()
        .map(|(vp, _)| {
            // the candidate box a refiner viewport was made from: centred, 1 / REFINE_MARGIN
            let side = vp.scale * vp.width as f64 / robot::perception::learned::nets::REFINE_MARGIN;
            let (cu, cv) = (
                vp.u0 + 0.5 * vp.scale * vp.width as f64,
                vp.v0 + 0.5 * vp.scale * vp.height as f64,
            );
            robot::perception::camera::BoundingBox {
                u_min: cu - 0.5 * side,
                v_min: cv - 0.5 * side,
                u_max: cu + 0.5 * side,
                v_max: cv + 0.5 * side,
            }
        })
        .collect();
    let crops: Vec<&Image> = rendered.iter().map(|(_, im)| im).collect();
    if !crops.is_empty() {
        c.bench_function("refiner", |b| {
            b.iter(|| chain.refine(std::hint::black_box(&crops), &boxes).is_ok())
        });
        // what more candidates would cost: the first crop repeated, refined as one batch
        for n in [2usize, 3] {
            let many: Vec<&Image> = std::iter::repeat_n(crops[0], n).collect();
            let many_boxes = vec![boxes[0]; n];
            c.bench_function(&format!("refiner, batch of {n}"), |b| {
                b.iter(|| {
                    chain
                        .refine(std::hint::black_box(&many), &many_boxes)
                        .is_ok()
                })
            });
        }
    }
    c.bench_function("detector", |b| {
        b.iter(|| chain.detect(std::hint::black_box(&small)).is_ok())
    });
    c.bench_function("keypoints", |b| {
        b.iter(|| {
            chain
                .keypoints_in(std::hint::black_box(&image), &crop)
                .is_ok()
        })
    });
    // the same passes through candle's networks, which the chain ran before its frozen forms
    let device = Device::Cpu;
    let (Ok(x_small), Ok(x_crop)) = (batch(&[&small], &device), batch(&[&image], &device)) else {
        eprintln!("learned_inference: the input tensors could not be made");
        return;
    };
    c.bench_function("detector, candle", |b| {
        b.iter(|| {
            chain
                .detector
                .forward(std::hint::black_box(&x_small))
                .is_ok()
        })
    });
    c.bench_function("keypoints, candle", |b| {
        b.iter(|| {
            predict_keypoints(
                &chain.keypoints,
                std::hint::black_box(&x_crop),
                chain.config.flip_test,
            )
            .is_ok()
        })
    });
    if let (Some(refiner), Some((_, first))) = (&chain.refiner, rendered.first()) {
        let (Ok(x), Ok(prior)) = (
            batch(&[first], &device),
            refine_priors(&boxes[..1], &device),
        ) else {
            return;
        };
        c.bench_function("refiner, candle", |b| {
            b.iter(|| {
                refiner
                    .forward_flip(std::hint::black_box(&x), &prior, chain.config.refine_flip)
                    .is_ok()
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
