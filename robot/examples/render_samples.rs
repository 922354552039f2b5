//! Writes a few rendered detector images and keypoint crops as PNG files, with the true
//! keypoints marked on the crops: `cargo run -p robot --release --example render_samples -- DIR`.

use robot::perception::render::{
    CROP_MARGIN, DETECTOR_VIEWPORT, Image, SceneSampler, crop_viewport,
};

fn mark(img: &mut Image, p: [f64; 2], colour: [f32; 3]) {
    let (x, y) = (p[0].floor() as i64, p[1].floor() as i64);
    for (dx, dy) in [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)] {
        let (u, v) = (x + dx, y + dy);
        if u >= 0 && v >= 0 && (u as usize) < img.width && (v as usize) < img.height {
            for (c, val) in colour.iter().enumerate() {
                img.set(c, u as usize, v as usize, *val);
            }
        }
    }
}

fn main() -> Result<(), String> {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "render_samples".into());
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let sampler = SceneSampler::default();
    for i in 0..8u64 {
        let scene = sampler.sample(i);
        let ann = scene.annotate();
        let small = scene.render(&DETECTOR_VIEWPORT, 2);
        std::fs::write(format!("{dir}/det_{i}.png"), small.to_png()?).map_err(|e| e.to_string())?;
        if let Some(b) = ann.bbox {
            let vp = crop_viewport(&b, CROP_MARGIN);
            let mut crop = scene.render(&vp, vp.samples(3));
            for (k, p) in ann.keypoints.iter().enumerate() {
                let col = if ann.visible[k] {
                    [0.0, 1.0, 0.0]
                } else {
                    [1.0, 0.0, 1.0]
                };
                mark(&mut crop, vp.from_full(*p), col);
            }
            std::fs::write(format!("{dir}/crop_{i}.png"), crop.to_png()?)
                .map_err(|e| e.to_string())?;
        }
    }
    Ok(())
}
