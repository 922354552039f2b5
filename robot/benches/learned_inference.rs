//! Inference time of the learned chain per frame: detector on the 160 x 96 image plus the
//! keypoint network on the 64 x 64 crop (rendering excluded):
//! `cargo bench -p robot --bench learned_inference`.

use criterion::{Criterion, criterion_group, criterion_main};
use robot::perception::learned::{LearnedChain, crop_viewport};
use robot::perception::render::{DETECTOR_VIEWPORT, SceneSampler};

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
    let small = scene.render(&DETECTOR_VIEWPORT, 2);
    let Some(bbox) = scene.annotate().bbox else {
        eprintln!("learned_inference: the benchmark scene has no trolley in view");
        return;
    };
    let crop = crop_viewport(&bbox, chain.config.crop_margin);
    let image = scene.render(&crop, crop.samples(2));
    c.bench_function("detector + keypoints per frame", |b| {
        b.iter(|| {
            let det = chain.detect(std::hint::black_box(&small));
            let kps = chain.keypoints_in(std::hint::black_box(&image), &crop);
            (det.is_ok(), kps.is_ok())
        });
    });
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
}

criterion_group!(benches, bench);
criterion_main!(benches);
