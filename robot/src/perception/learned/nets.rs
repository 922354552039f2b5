//! The three networks (candle, CPU, f32), their frozen forms and their decoders. Each network's
//! frozen form ([`FrozenDetector`], [`FrozenRefiner`], [`FrozenKeypoints`]) repeats its forward
//! pass on [`super::infer`]'s kernels; [`DetectorPass`], [`RefinerPass`] and [`KeypointPass`]
//! let the evaluations run either.
//!
//! - [`DetectorNet`]: a small single-class YOLO-style grid detector on the 320 x 192 downsampled
//!   image, folded 2 x 2 into channels. Stride-16 grid of 20 x 12 cells fed by stride-16 and
//!   stride-32 features and a global context vector; per cell an objectness logit, the centre
//!   offset in the cell and the log box size. The answer is the most confident cell, or "no
//!   trolley" below a threshold.
//! - [`RefineNet`]: the detection stage's second step on a 48 x 48 or 64 x 64 crop of the full-resolution
//!   image around a coarse candidate box: the box in crop coordinates and a verification score
//!   (two-stage detectors' refinement head).
//! - [`KeypointNet`]: a one-stack hourglass on the 64 x 64 crop (folded to 16 x 16) predicting
//!   six 32 x 32 heatmap logits; a spatial softmax turns each into a distribution, decoded by a local soft-argmax
//!   (sub-pixel) with the probability mass around the peak as the keypoint's confidence.

use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Linear, VarBuilder, conv2d, linear};

use super::LearnedError;
use super::infer::{Conv, Dense, Map, Then};
use crate::perception::camera::BoundingBox;
use crate::perception::model::KEYPOINT_COUNT;
use crate::perception::render::{CROP_SIZE, DETECTOR_VIEWPORT, Image, Viewport, square_viewport};

/// The detector's fold of its image into channels (space to depth) before its first convolution.
pub const DETECTOR_FOLD: usize = 2;
/// Detector grid stride (detector-image px).
pub const GRID_STRIDE: usize = 16;
/// Detector grid width (cells).
pub const GRID_W: usize = DETECTOR_VIEWPORT.width / GRID_STRIDE;
/// Detector grid height (cells).
pub const GRID_H: usize = DETECTOR_VIEWPORT.height / GRID_STRIDE;
/// Reference box size of the log-size encoding (detector-image px; 256 full-image px).
pub const BOX_REF: f64 = 64.0;
/// Heatmap side (px); one heatmap pixel is two crop pixels.
pub const HEATMAP: usize = CROP_SIZE / 2;

fn conv(
    vb: VarBuilder<'_>,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
) -> candle_core::Result<Conv2d> {
    conv2d(
        cin,
        cout,
        k,
        Conv2dConfig {
            padding: k / 2,
            stride,
            ..Conv2dConfig::default()
        },
        vb,
    )
}

/// Stacks images into a `[B, 3, H, W]` tensor.
///
/// # Errors
/// Images of different sizes, or a candle error.
pub fn batch(images: &[&Image], device: &Device) -> Result<Tensor, LearnedError> {
    let Some(first) = images.first() else {
        return Err(LearnedError::Input("empty batch".into()));
    };
    let (w, h) = (first.width, first.height);
    let mut data = Vec::with_capacity(images.len() * 3 * w * h);
    for im in images {
        if im.width != w || im.height != h {
            return Err(LearnedError::Input(
                "images of different sizes in one batch".into(),
            ));
        }
        data.extend(im.data.iter().map(|v| v - 0.5));
    }
    Ok(Tensor::from_vec(data, (images.len(), 3, h, w), device)?)
}

/// A detector's forward pass: the candle network (trained, and the oracle) or its
/// [`FrozenDetector`] (what the chain runs).
pub trait DetectorPass {
    /// Images `[B, 3, 192, 320]` → `[B, 5, 12, 20]` (see [`DetectorNet::forward`]).
    ///
    /// # Errors
    /// A tensor of the wrong shape.
    fn detector_pass(&self, x: &Tensor) -> candle_core::Result<Tensor>;
}

/// A refiner's forward pass: the candle network or its [`FrozenRefiner`].
pub trait RefinerPass {
    /// The crop side (px).
    fn crop_size(&self) -> usize;
    /// See [`RefineNet::forward_flip`].
    ///
    /// # Errors
    /// Crops of another size than the network's, priors that do not fit them.
    fn refiner_pass(&self, x: &Tensor, prior: &Tensor, flip: bool) -> candle_core::Result<Tensor>;
}

/// A keypoint network's forward pass: the candle network or its [`FrozenKeypoints`].
pub trait KeypointPass {
    /// Crops `[B, 3, 64, 64]` → heatmap logits `[B, 6, 32, 32]` (see [`KeypointNet::forward`]).
    ///
    /// # Errors
    /// A tensor of the wrong shape.
    fn keypoint_pass(&self, x: &Tensor) -> candle_core::Result<Tensor>;
}

impl KeypointPass for KeypointNet {
    fn keypoint_pass(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward(x)
    }
}

impl KeypointPass for FrozenKeypoints {
    fn keypoint_pass(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward(x)
    }
}

impl DetectorPass for DetectorNet {
    fn detector_pass(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward(x)
    }
}

impl DetectorPass for FrozenDetector {
    fn detector_pass(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward(x)
    }
}

impl RefinerPass for RefineNet {
    fn crop_size(&self) -> usize {
        self.size
    }
    fn refiner_pass(&self, x: &Tensor, prior: &Tensor, flip: bool) -> candle_core::Result<Tensor> {
        self.forward_flip(x, prior, flip)
    }
}

impl RefinerPass for FrozenRefiner {
    fn crop_size(&self) -> usize {
        self.size
    }
    fn refiner_pass(&self, x: &Tensor, prior: &Tensor, flip: bool) -> candle_core::Result<Tensor> {
        self.forward_flip(x, prior, flip)
    }
}

/// Detector width at strides 16 and 32 (channels).
const DET_CH: usize = 32;
/// Detector width after its first convolution (channels).
pub const DET_CH1: usize = 16;

/// The single-class grid detector.
#[derive(Debug)]
pub struct DetectorNet {
    c1: Conv2d,
    c2: Conv2d,
    c3: Conv2d,
    c4: Conv2d,
    c5: Conv2d,
    c6: Conv2d,
    c7: Conv2d,
    ctx: Conv2d,
    lat: Conv2d,
    c8: Conv2d,
    head: Conv2d,
}

impl DetectorNet {
    /// The network with its parameters taken from (or created in) `vb`.
    ///
    /// # Errors
    /// A missing or mis-shaped parameter.
    pub fn new(vb: &VarBuilder<'_>) -> candle_core::Result<Self> {
        Ok(Self {
            c1: conv(
                vb.pp("c1"),
                3 * DETECTOR_FOLD * DETECTOR_FOLD,
                DET_CH1,
                3,
                2,
            )?,
            c2: conv(vb.pp("c2"), DET_CH1, 16, 3, 2)?,
            c3: conv(vb.pp("c3"), 16, 16, 3, 1)?,
            c4: conv(vb.pp("c4"), 16, DET_CH, 3, 2)?,
            c5: conv(vb.pp("c5"), DET_CH, DET_CH, 3, 1)?,
            c6: conv(vb.pp("c6"), DET_CH, DET_CH, 3, 2)?,
            c7: conv(vb.pp("c7"), DET_CH, DET_CH, 3, 1)?,
            ctx: conv(vb.pp("ctx"), DET_CH, DET_CH, 1, 1)?,
            lat: conv(vb.pp("lat"), DET_CH, DET_CH, 1, 1)?,
            c8: conv(vb.pp("c8"), DET_CH, DET_CH, 3, 1)?,
            head: conv(vb.pp("head"), DET_CH, 5, 1, 1)?,
        })
    }

    /// `[B, 3, 192, 320]` → `[B, 5, 12, 20]`: objectness logit, centre offsets (logits), log sizes.
    ///
    /// # Errors
    /// A candle error (wrong input shape).
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = self
            .c1
            .forward(&space_to_depth(x, DETECTOR_FOLD)?)?
            .relu()?;
        let x = self.c2.forward(&x)?.relu()?;
        let x = self.c3.forward(&x)?.relu()?;
        let stride16 = self.c4.forward(&x)?.relu()?;
        let stride16 = self.c5.forward(&stride16)?.relu()?;
        let stride32 = self.c6.forward(&stride16)?.relu()?;
        let stride32 = self.c7.forward(&stride32)?.relu()?;
        let g = self
            .ctx
            .forward(&stride32.mean_keepdim(3)?.mean_keepdim(2)?)?
            .relu()?;
        let up = stride32.upsample_nearest2d(GRID_H, GRID_W)?;
        let y = (self.lat.forward(&stride16)? + up)?.broadcast_add(&g)?;
        let y = self.c8.forward(&y.relu()?)?.relu()?;
        self.head.forward(&y)
    }
}

/// The inference form of a [`DetectorNet`] ([`super::infer`]): the same forward pass, several
/// times faster than candle's on the CPU, without gradients.
#[derive(Clone, Debug)]
pub struct FrozenDetector {
    stem: [Conv; 7],
    ctx: Conv,
    lat: Conv,
    c8: Conv,
    head: Conv,
}

impl FrozenDetector {
    /// The frozen copy of `net`'s current weights.
    ///
    /// # Errors
    /// A tensor error.
    pub fn new(net: &DetectorNet) -> candle_core::Result<Self> {
        Ok(Self {
            stem: [
                Conv::from_candle(&net.c1)?,
                Conv::from_candle(&net.c2)?,
                Conv::from_candle(&net.c3)?,
                Conv::from_candle(&net.c4)?,
                Conv::from_candle(&net.c5)?,
                Conv::from_candle(&net.c6)?,
                Conv::from_candle(&net.c7)?,
            ],
            ctx: Conv::from_candle(&net.ctx)?,
            lat: Conv::from_candle(&net.lat)?,
            c8: Conv::from_candle(&net.c8)?,
            head: Conv::from_candle(&net.head)?,
        })
    }

    /// [`DetectorNet::forward`], on images of any size that is a multiple of 32 px (candle's
    /// only on the 320 x 192 image).
    ///
    /// # Errors
    /// A tensor that is not `[B, 3, H, W]`, a size that is not a multiple of 32 px.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        let m = 2 * GRID_STRIDE;
        if c != 3 || h % m != 0 || w % m != 0 || h == 0 || w == 0 {
            return Err(candle_core::Error::Msg(format!(
                "detector images must be 3 x H x W with H and W multiples of {m}, got {c}x{h}x{w}"
            )));
        }
        let outs = Map::from_nchw(x)?
            .iter()
            .map(|m| self.forward_map(m))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Map::to_nchw(&outs, x.device())
    }

    fn forward_map(&self, x: &Map) -> candle_core::Result<Map> {
        let [c1, c2, c3, c4, c5, c6, c7] = &self.stem;
        let x = c1.run(&x.space_to_depth(DETECTOR_FOLD), Then::Relu)?;
        let x = c3.run(&c2.run(&x, Then::Relu)?, Then::Relu)?;
        let stride16 = c5.run(&c4.run(&x, Then::Relu)?, Then::Relu)?;
        let stride32 = c7.run(&c6.run(&stride16, Then::Relu)?, Then::Relu)?;
        let means = Map {
            h: 1,
            w: 1,
            c: stride32.c,
            data: stride32.channel_means(),
        };
        let g = self.ctx.run(&means, Then::Relu)?;
        let y = self
            .lat
            .run(&stride16, Then::Linear)?
            .plus(&stride32.upsample(2))?
            .add_per_channel(&g.data)
            .relu();
        self.head.run(&self.c8.run(&y, Then::Relu)?, Then::Linear)
    }
}

/// One detection (full-image pixels).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    /// The box, clipped to the image.
    pub bbox: BoundingBox,
    /// Confidence in `[0, 1]` (sigmoid of the best cell's objectness).
    pub confidence: f64,
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Decodes the detector output `[B, 5, 12, 20]` into the best cell's box per image.
///
/// # Errors
/// A candle error (wrong shape).
pub fn decode_detections(out: &Tensor) -> Result<Vec<Detection>, LearnedError> {
    let v: Vec<Vec<Vec<f32>>> = out.flatten_from(2)?.to_vec3()?;
    let mut dets = Vec::with_capacity(v.len());
    for img in &v {
        let obj = &img[0];
        let mut best = 0;
        for (i, o) in obj.iter().enumerate() {
            if *o > obj[best] {
                best = i;
            }
        }
        dets.push(cell_detection(img, best));
    }
    Ok(dets)
}

/// The best `k` cells of each image of the detector output `[B, 5, 12, 20]` as candidate
/// boxes, most confident first; a cell whose box overlaps an already chosen one by IoU > 0.4 is
/// skipped (non-maximum suppression), cells below `min_confidence` are left out.
///
/// # Errors
/// A candle error (wrong shape).
pub fn decode_candidates(
    out: &Tensor,
    k: usize,
    min_confidence: f64,
) -> Result<Vec<Vec<Detection>>, LearnedError> {
    let v: Vec<Vec<Vec<f32>>> = out.flatten_from(2)?.to_vec3()?;
    let mut all = Vec::with_capacity(v.len());
    for img in &v {
        let mut order: Vec<usize> = (0..img[0].len()).collect();
        order.sort_by(|&a, &b| img[0][b].total_cmp(&img[0][a]));
        let mut chosen: Vec<Detection> = Vec::with_capacity(k);
        for &cell in &order {
            if chosen.len() >= k {
                break;
            }
            let d = cell_detection(img, cell);
            if d.confidence < min_confidence {
                break;
            }
            if chosen.iter().any(|c| super::iou(&c.bbox, &d.bbox) > 0.4) {
                continue;
            }
            chosen.push(d);
        }
        all.push(chosen);
    }
    Ok(all)
}

/// The detection of grid cell `cell` of one image's flattened output `[5][cells]`.
fn cell_detection(img: &[Vec<f32>], cell: usize) -> Detection {
    let scale = DETECTOR_VIEWPORT.scale;
    let (wmax, hmax) = (1280.0, 720.0);
    let (gx, gy) = ((cell % GRID_W) as f64, (cell / GRID_W) as f64);
    let s = GRID_STRIDE as f64;
    let cx = (gx + sigmoid(f64::from(img[1][cell]))) * s;
    let cy = (gy + sigmoid(f64::from(img[2][cell]))) * s;
    let w = BOX_REF * f64::from(img[3][cell]).clamp(-6.0, 6.0).exp();
    let h = BOX_REF * f64::from(img[4][cell]).clamp(-6.0, 6.0).exp();
    Detection {
        bbox: BoundingBox {
            u_min: ((cx - 0.5 * w) * scale).clamp(0.0, wmax),
            v_min: ((cy - 0.5 * h) * scale).clamp(0.0, hmax),
            u_max: ((cx + 0.5 * w) * scale).clamp(0.0, wmax),
            v_max: ((cy + 0.5 * h) * scale).clamp(0.0, hmax),
        },
        confidence: sigmoid(f64::from(img[0][cell])),
    }
}

/// Side of the refinement crop of round four's refiner (px); [`RefineNet::with_size`] makes
/// others.
pub const REFINE_SIZE: usize = 48;
/// The refinement crop sides a [`RefineNet`] can have (px).
pub const REFINE_SIZES: [usize; 2] = [48, 64];
/// Side of the refinement crop relative to the candidate box's larger side.
pub const REFINE_MARGIN: f64 = 1.5;

/// The side of the refinement crop around a candidate box in full-image px: [`REFINE_MARGIN`]
/// times its larger side, at least 16 px (the same for every crop size).
#[must_use]
pub fn refine_side(bbox: &BoundingBox) -> f64 {
    (bbox.width().max(bbox.height()) * REFINE_MARGIN).max(16.0)
}

/// The square refinement crop around a candidate box: centred on it, [`refine_side`] across,
/// `size` px (the refiner's [`RefineNet::size`]).
#[must_use]
pub fn refine_viewport(bbox: &BoundingBox, size: usize) -> Viewport {
    square_viewport(bbox, REFINE_MARGIN, size)
}

/// Width of the refiner at a quarter of its crop side (channels).
const REF_CH: usize = 32;
/// Width of the refiner at an eighth and a sixteenth of its crop side (channels).
const REF_CH2: usize = 64;

/// Hidden units of the refiner's head.
const REF_HIDDEN: usize = 64;

/// The box refiner and verifier: the crop (48 x 48 or 64 x 64) folded 4 x 4 into 48 channels
/// (12 x 12 or 16 x 16), four convolutions down to a sixteenth of the crop side, a hidden layer
/// that also sees the candidate box's size in the crop ([`refine_prior`]) and five outputs: the
/// verification logit and the correction of the candidate box (R-CNN's box deltas): the centre
/// shift in crop sides and the log ratios of the width and height to the candidate's. Zero
/// corrections keep the candidate box.
#[derive(Debug)]
pub struct RefineNet {
    c1: Conv2d,
    c2: Conv2d,
    c3: Conv2d,
    c4: Conv2d,
    fc: Linear,
    out: Linear,
    size: usize,
}

impl RefineNet {
    /// The 48 x 48 network ([`REFINE_SIZE`]) with its parameters taken from (or created in)
    /// `vb`.
    ///
    /// # Errors
    /// A missing or mis-shaped parameter.
    pub fn new(vb: &VarBuilder<'_>) -> candle_core::Result<Self> {
        Self::with_size(vb, REFINE_SIZE)
    }

    /// The network on `size` x `size` crops (one of [`REFINE_SIZES`]) with its parameters
    /// taken from (or created in) `vb`.
    ///
    /// # Errors
    /// A size not in [`REFINE_SIZES`], a missing or mis-shaped parameter.
    pub fn with_size(vb: &VarBuilder<'_>, size: usize) -> candle_core::Result<Self> {
        if !REFINE_SIZES.contains(&size) {
            return Err(candle_core::Error::Msg(format!(
                "refiner crop side {size} is not one of {REFINE_SIZES:?}"
            )));
        }
        let cells = (size / 16) * (size / 16);
        Ok(Self {
            c1: conv(vb.pp("c1"), 48, REF_CH, 3, 1)?,
            c2: conv(vb.pp("c2"), REF_CH, REF_CH, 3, 1)?,
            c3: conv(vb.pp("c3"), REF_CH, REF_CH2, 3, 2)?,
            c4: conv(vb.pp("c4"), REF_CH2, REF_CH2, 3, 2)?,
            fc: linear(REF_CH2 * cells + 2, REF_HIDDEN, vb.pp("fc"))?,
            out: linear(REF_HIDDEN, 5, vb.pp("out"))?,
            size,
        })
    }

    /// The crop side the network was made for (px).
    #[must_use]
    pub fn size(&self) -> usize {
        self.size
    }

    /// The crop of this network around a candidate box ([`refine_viewport`] at its size).
    #[must_use]
    pub fn viewport(&self, bbox: &BoundingBox) -> Viewport {
        refine_viewport(bbox, self.size)
    }

    /// Crops `[B, 3, S, S]` (`S` its [`RefineNet::size`]) and their candidates'
    /// [`refine_prior`] `[B, 2]` → `[B, 5]`: verification logit, centre shifts, log size
    /// ratios.
    ///
    /// # Errors
    /// A candle error (wrong input shape).
    pub fn forward(&self, x: &Tensor, prior: &Tensor) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        if (h, w) != (self.size, self.size) {
            return Err(candle_core::Error::Msg(format!(
                "refiner crops must be {0}x{0}, got {w}x{h}",
                self.size
            )));
        }
        let x = space_to_depth(x, 4)?;
        let x = self.c1.forward(&x)?.relu()?;
        let x = self.c2.forward(&x)?.relu()?;
        let x = self.c3.forward(&x)?.relu()?;
        let x = self.c4.forward(&x)?.relu()?;
        let x = Tensor::cat(&[&x.flatten_from(1)?, prior], 1)?;
        let x = self.fc.forward(&x)?.relu()?;
        self.out.forward(&x)
    }

    /// [`RefineNet::forward`] with the test-time flip when `flip`: the network also sees the
    /// crops mirrored (the candidates are centred, so their priors are the same), and the
    /// mirrored outputs, their horizontal centre shift negated back, are averaged with the
    /// first (the verification logits too). The result is exactly mirror-symmetric.
    ///
    /// # Errors
    /// As [`RefineNet::forward`].
    pub fn forward_flip(
        &self,
        x: &Tensor,
        prior: &Tensor,
        flip: bool,
    ) -> candle_core::Result<Tensor> {
        if !flip {
            return self.forward(x, prior);
        }
        let b = x.dim(0)?;
        let both = self.forward(
            &Tensor::cat(&[x, &x.flip(&[3])?], 0)?,
            &Tensor::cat(&[prior, prior], 0)?,
        )?;
        let sign = Tensor::new(&MIRROR_SIGN, x.device())?.unsqueeze(0)?;
        let mirrored = both.narrow(0, b, b)?.broadcast_mul(&sign)?;
        (both.narrow(0, 0, b)? + mirrored)? * 0.5
    }
}

/// The inference form of a [`RefineNet`] ([`super::infer`]).
#[derive(Clone, Debug)]
pub struct FrozenRefiner {
    convs: [Conv; 4],
    fc: Dense,
    out: Dense,
    size: usize,
}

impl FrozenRefiner {
    /// The frozen copy of `net`'s current weights.
    ///
    /// # Errors
    /// A tensor error.
    pub fn new(net: &RefineNet) -> candle_core::Result<Self> {
        Ok(Self {
            convs: [
                Conv::from_candle(&net.c1)?,
                Conv::from_candle(&net.c2)?,
                Conv::from_candle(&net.c3)?,
                Conv::from_candle(&net.c4)?,
            ],
            fc: Dense::from_candle(&net.fc)?,
            out: Dense::from_candle(&net.out)?,
            size: net.size,
        })
    }

    /// The crop side (px), as [`RefineNet::size`].
    #[must_use]
    pub fn size(&self) -> usize {
        self.size
    }

    /// The crop around a candidate box, as [`RefineNet::viewport`].
    #[must_use]
    pub fn viewport(&self, bbox: &BoundingBox) -> Viewport {
        refine_viewport(bbox, self.size)
    }

    /// [`RefineNet::forward_flip`].
    ///
    /// # Errors
    /// Crops of another size than the network's, a prior that is not `[B, 2]`.
    pub fn forward_flip(
        &self,
        x: &Tensor,
        prior: &Tensor,
        flip: bool,
    ) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        if (h, w) != (self.size, self.size) {
            return Err(candle_core::Error::Msg(format!(
                "refiner crops must be {0}x{0}, got {w}x{h}",
                self.size
            )));
        }
        let priors: Vec<Vec<f32>> = prior.to_vec2()?;
        let maps = Map::from_nchw(x)?;
        if priors.len() != maps.len() || priors.iter().any(|p| p.len() != 2) {
            return Err(candle_core::Error::Msg(format!(
                "{} refiner crops with priors of shape {:?}",
                maps.len(),
                prior.dims()
            )));
        }
        let mut out = Vec::with_capacity(5 * maps.len());
        for (m, p) in maps.iter().zip(&priors) {
            let mut o = self.forward_map(m, p)?;
            if flip {
                let mirrored = self.forward_map(&m.mirrored(), p)?;
                for ((a, b), s) in o.iter_mut().zip(mirrored).zip(MIRROR_SIGN) {
                    *a = 0.5 * (*a + s * b);
                }
            }
            out.extend(o);
        }
        Tensor::from_vec(out, (maps.len(), 5), x.device())
    }

    fn forward_map(&self, x: &Map, prior: &[f32]) -> candle_core::Result<Vec<f32>> {
        let mut y = x.space_to_depth(4);
        for c in &self.convs {
            y = c.run(&y, Then::Relu)?;
        }
        let mut flat = y.flatten_chw();
        flat.extend_from_slice(prior);
        let hidden: Vec<f32> = self
            .fc
            .run(&flat)?
            .into_iter()
            .map(|v| v.max(0.0))
            .collect();
        self.out.run(&hidden)
    }
}

/// What mirroring a crop does to the refiner's outputs (verification, centre shifts, log size
/// ratios): only the horizontal centre shift changes sign.
const MIRROR_SIGN: [f32; 5] = [1.0, -1.0, 1.0, 1.0, 1.0];

/// The crop side of a refiner whose hidden layer takes `inputs` values (the flattened last
/// feature map and the two prior values), `None` when no crop side of [`REFINE_SIZES`] fits.
#[must_use]
pub fn refine_size_for_inputs(inputs: usize) -> Option<usize> {
    REFINE_SIZES
        .into_iter()
        .find(|s| REF_CH2 * (s / 16) * (s / 16) + 2 == inputs)
}

/// The refiner's second input for a candidate box: the log of its width and height in sides
/// of its crop ([`refine_side`]).
#[must_use]
pub fn refine_prior(cand: &BoundingBox) -> [f64; 2] {
    let side = refine_side(cand);
    [
        (cand.width().max(0.5) / side).ln(),
        (cand.height().max(0.5) / side).ln(),
    ]
}

/// The [`refine_prior`] of the candidates as a `[B, 2]` tensor.
///
/// # Errors
/// An empty list, or a candle error.
pub fn refine_priors(cands: &[BoundingBox], device: &Device) -> Result<Tensor, LearnedError> {
    if cands.is_empty() {
        return Err(LearnedError::Input("empty batch".into()));
    }
    let v: Vec<f32> = cands
        .iter()
        .flat_map(|c| refine_prior(c).map(|p| p as f32))
        .collect();
    Ok(Tensor::from_vec(v, (cands.len(), 2), device)?)
}

/// Decodes the refiner output `[B, 5]` for the candidate boxes whose crops
/// ([`refine_viewport`]) it saw: the corrected box in full-image pixels (clipped to the image)
/// and the verification score as the confidence.
///
/// # Errors
/// A candle error (wrong shape), or a candidate count that differs from the batch.
pub fn decode_refinements(
    out: &Tensor,
    cands: &[BoundingBox],
) -> Result<Vec<Detection>, LearnedError> {
    let v: Vec<Vec<f32>> = out.to_vec2()?;
    if v.len() != cands.len() {
        return Err(LearnedError::Input(format!(
            "{} refiner outputs for {} candidates",
            v.len(),
            cands.len()
        )));
    }
    let (wmax, hmax) = (1280.0, 720.0);
    Ok(v.iter()
        .zip(cands)
        .map(|(o, c)| {
            let side = refine_side(c);
            let cx = 0.5 * (c.u_min + c.u_max) + side * f64::from(o[1]).clamp(-2.0, 2.0);
            let cy = 0.5 * (c.v_min + c.v_max) + side * f64::from(o[2]).clamp(-2.0, 2.0);
            let w = c.width().max(0.5) * f64::from(o[3]).clamp(-4.0, 4.0).exp();
            let h = c.height().max(0.5) * f64::from(o[4]).clamp(-4.0, 4.0).exp();
            Detection {
                bbox: BoundingBox {
                    u_min: (cx - 0.5 * w).clamp(0.0, wmax),
                    v_min: (cy - 0.5 * h).clamp(0.0, hmax),
                    u_max: (cx + 0.5 * w).clamp(0.0, wmax),
                    v_max: (cy + 0.5 * h).clamp(0.0, hmax),
                },
                confidence: sigmoid(f64::from(o[0])),
            }
        })
        .collect())
}

/// The refiner's training targets for a candidate box and the true box: the centre shift in
/// sides of the candidate's crop and the log ratios of the true width and height to the
/// candidate's (as [`decode_refinements`] reads them).
#[must_use]
pub fn refine_target(cand: &BoundingBox, truth: &BoundingBox) -> [f64; 4] {
    let side = refine_side(cand);
    [
        (0.5 * (truth.u_min + truth.u_max - cand.u_min - cand.u_max)) / side,
        (0.5 * (truth.v_min + truth.v_max - cand.v_min - cand.v_max)) / side,
        (truth.width().max(0.5) / cand.width().max(0.5)).ln(),
        (truth.height().max(0.5) / cand.height().max(0.5)).ln(),
    ]
}

/// A residual block: two 3x3 convolutions and the identity.
#[derive(Debug)]
struct Res {
    a: Conv2d,
    b: Conv2d,
}

impl Res {
    fn new(vb: &VarBuilder<'_>, c: usize) -> candle_core::Result<Self> {
        Ok(Self {
            a: conv(vb.pp("a"), c, c, 3, 1)?,
            b: conv(vb.pp("b"), c, c, 3, 1)?,
        })
    }
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let y = self.a.forward(x)?.relu()?;
        (self.b.forward(&y)? + x)?.relu()
    }
}

/// Width of the hourglass at 16 x 16 (channels).
const HG_CH16: usize = 32;
/// Width of the hourglass at 8 x 8 and below (channels).
const HG_CH8: usize = 64;
/// Side of the hourglass's top resolution (the crop folded 4 x 4 into channels).
const HG_TOP: usize = CROP_SIZE / 4;

/// Space to depth: `[B, C, H, W]` → `[B, C * f * f, H / f, W / f]`.
pub(super) fn space_to_depth(x: &Tensor, f: usize) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape(vec![b, c, h / f, f, w / f, f])?
        .permute(vec![0, 1, 3, 5, 2, 4])?
        .reshape((b, c * f * f, h / f, w / f))
}

/// Depth to space: `[B, C * f * f, H, W]` → `[B, C, H * f, W * f]`.
fn depth_to_space(x: &Tensor, f: usize) -> candle_core::Result<Tensor> {
    let (b, cff, h, w) = x.dims4()?;
    let c = cff / (f * f);
    x.reshape(vec![b, c, f, f, h, w])?
        .permute(vec![0, 1, 4, 2, 5, 3])?
        .reshape((b, c, h * f, w * f))
}

/// The one-stack hourglass keypoint network. The 64 x 64 crop is folded 4 x 4 into channels
/// (space to depth) so that every convolution runs at 16 x 16 or below, where candle's CPU
/// convolutions are several times cheaper per multiply than at 32 x 32 or 64 x 64; the
/// hourglass goes 16 → 8 → 4 → 2 and back with skip connections, and the head unfolds
/// 2 x 2 sub-cells per keypoint into 32 x 32 heatmaps (depth to space).
#[derive(Debug)]
pub struct KeypointNet {
    stem: Conv2d,
    down8: Conv2d,
    res8: Res,
    res4: Res,
    res2: Res,
    up4: Res,
    up8: Res,
    lat16: Conv2d,
    up16: Res,
    h1: Conv2d,
    h2: Conv2d,
}

impl KeypointNet {
    /// The network with its parameters taken from (or created in) `vb`.
    ///
    /// # Errors
    /// A missing or mis-shaped parameter.
    pub fn new(vb: &VarBuilder<'_>) -> candle_core::Result<Self> {
        Ok(Self {
            stem: conv(vb.pp("stem"), 48, HG_CH16, 3, 1)?,
            down8: conv(vb.pp("down8"), HG_CH16, HG_CH8, 3, 2)?,
            res8: Res::new(&vb.pp("res8"), HG_CH8)?,
            res4: Res::new(&vb.pp("res4"), HG_CH8)?,
            res2: Res::new(&vb.pp("res2"), HG_CH8)?,
            up4: Res::new(&vb.pp("up4"), HG_CH8)?,
            up8: Res::new(&vb.pp("up8"), HG_CH8)?,
            lat16: conv(vb.pp("lat16"), HG_CH8, HG_CH16, 1, 1)?,
            up16: Res::new(&vb.pp("up16"), HG_CH16)?,
            h1: conv(vb.pp("h1"), HG_CH16, HG_CH16, 1, 1)?,
            h2: conv(vb.pp("h2"), HG_CH16, KEYPOINT_COUNT * 4, 1, 1)?,
        })
    }

    /// `[B, 3, 64, 64]` → heatmap logits `[B, 6, 32, 32]`.
    ///
    /// # Errors
    /// A candle error (wrong input shape).
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = space_to_depth(x, 4)?;
        let f16 = self.stem.forward(&x)?.relu()?;
        let f8 = self.res8.forward(&self.down8.forward(&f16)?.relu()?)?;
        let f4 = self.res4.forward(&f8.max_pool2d(2)?)?;
        let f2 = self.res2.forward(&f4.max_pool2d(2)?)?;
        let u4 = self
            .up4
            .forward(&(f4 + f2.upsample_nearest2d(HG_TOP / 4, HG_TOP / 4)?)?)?;
        let u8 = self
            .up8
            .forward(&(f8 + u4.upsample_nearest2d(HG_TOP / 2, HG_TOP / 2)?)?)?;
        let l16 = self
            .lat16
            .forward(&u8.upsample_nearest2d(HG_TOP, HG_TOP)?)?;
        let u16 = self.up16.forward(&(f16 + l16)?)?;
        let y = self.h1.forward(&u16)?.relu()?;
        depth_to_space(&self.h2.forward(&y)?, 2)
    }
}

/// The inference form of a [`KeypointNet`] ([`super::infer`]).
#[derive(Clone, Debug)]
pub struct FrozenKeypoints {
    stem: Conv,
    down8: Conv,
    res: [[Conv; 2]; 6],
    lat16: Conv,
    h1: Conv,
    h2: Conv,
}

impl FrozenKeypoints {
    /// The frozen copy of `net`'s current weights.
    ///
    /// # Errors
    /// A tensor error.
    pub fn new(net: &KeypointNet) -> candle_core::Result<Self> {
        let res = |r: &Res| -> candle_core::Result<[Conv; 2]> {
            Ok([Conv::from_candle(&r.a)?, Conv::from_candle(&r.b)?])
        };
        Ok(Self {
            stem: Conv::from_candle(&net.stem)?,
            down8: Conv::from_candle(&net.down8)?,
            res: [
                res(&net.res8)?,
                res(&net.res4)?,
                res(&net.res2)?,
                res(&net.up4)?,
                res(&net.up8)?,
                res(&net.up16)?,
            ],
            lat16: Conv::from_candle(&net.lat16)?,
            h1: Conv::from_candle(&net.h1)?,
            h2: Conv::from_candle(&net.h2)?,
        })
    }

    /// [`KeypointNet::forward`].
    ///
    /// # Errors
    /// A tensor of another shape than `[B, 3, 64, 64]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (_, c, h, w) = x.dims4()?;
        if (c, h, w) != (3, CROP_SIZE, CROP_SIZE) {
            return Err(candle_core::Error::Msg(format!(
                "keypoint crops must be 3x{0}x{0}, got {c}x{h}x{w}",
                CROP_SIZE
            )));
        }
        let outs = Map::from_nchw(x)?
            .iter()
            .map(|m| self.forward_map(m))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Map::to_nchw(&outs, x.device())
    }

    fn forward_map(&self, x: &Map) -> candle_core::Result<Map> {
        let residual =
            |[a, b]: &[Conv; 2], x: &Map| b.run(&a.run(x, Then::Relu)?, Then::AddRelu(x));
        let [res8, res4, res2, up4, up8, up16] = &self.res;
        let f16 = self.stem.run(&x.space_to_depth(4), Then::Relu)?;
        let f8 = residual(res8, &self.down8.run(&f16, Then::Relu)?)?;
        let f4 = residual(res4, &f8.max_pool2())?;
        let f2 = residual(res2, &f4.max_pool2())?;
        let u4 = residual(up4, &f4.plus(&f2.upsample(2))?)?;
        let u8 = residual(up8, &f8.plus(&u4.upsample(2))?)?;
        // a 1 x 1 convolution commutes with the upsampling: run it on the smaller map
        let l16 = self.lat16.run(&u8, Then::Linear)?.upsample(2);
        let u16 = residual(up16, &f16.plus(&l16)?)?;
        let y = self.h1.run(&u16, Then::Relu)?;
        Ok(self.h2.run(&y, Then::Linear)?.depth_to_space(2))
    }
}

/// One decoded keypoint in crop pixels (continuous, pixel edges at integers).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CropKeypoint {
    /// Position in the crop `[x, y]`.
    pub xy: [f64; 2],
    /// Probability mass of the spatial softmax within 2 heatmap pixels of the peak.
    pub confidence: f64,
}

/// Heatmap coordinate (cell index units, cell centres at integers) to crop pixels.
#[must_use]
pub fn heatmap_to_crop(h: f64) -> f64 {
    (h + 0.5) * (CROP_SIZE / HEATMAP) as f64
}

/// Crop pixels to heatmap coordinates.
#[must_use]
pub fn crop_to_heatmap(c: f64) -> f64 {
    c / (CROP_SIZE / HEATMAP) as f64 - 0.5
}

/// Decodes heatmap logits `[B, 6, 32, 32]`: spatial softmax per keypoint, the peak, then the
/// probability-weighted mean over the 5 x 5 window around it.
///
/// # Errors
/// A candle error (wrong shape).
pub fn decode_keypoints(
    logits: &Tensor,
) -> Result<Vec<[CropKeypoint; KEYPOINT_COUNT]>, LearnedError> {
    decode_probabilities(&candle_nn::ops::softmax_last_dim(&logits.flatten_from(2)?)?)
}

/// The heatmap distributions `[B, 6, 32 * 32]` of the crops `x` `[B, 3, 64, 64]`. With
/// `flip_test` (test-time flip, as the stacked-hourglass paper evaluates) the network also sees
/// each crop mirrored; that heatmap, mirrored back with the left/right keypoints swapped, is
/// averaged with the first.
///
/// # Errors
/// A candle error (wrong input shape).
pub fn keypoint_probabilities(
    net: &impl KeypointPass,
    x: &Tensor,
    flip_test: bool,
) -> candle_core::Result<Tensor> {
    if !flip_test {
        return candle_nn::ops::softmax_last_dim(&net.keypoint_pass(x)?.flatten_from(2)?);
    }
    let b = x.dim(0)?;
    let both = Tensor::cat(&[x, &x.flip(&[3])?], 0)?;
    let logits = net.keypoint_pass(&both)?;
    let (_, k, h, w) = logits.dims4()?;
    let probs =
        candle_nn::ops::softmax_last_dim(&logits.flatten_from(2)?)?.reshape((2 * b, k, h, w))?;
    let partner: Vec<u32> = FLIP_PARTNER.iter().map(|&p| p as u32).collect();
    let partner = Tensor::new(partner.as_slice(), x.device())?;
    let mirrored = probs
        .narrow(0, b, b)?
        .flip(&[3])?
        .index_select(&partner, 1)?;
    ((probs.narrow(0, 0, b)? + mirrored)? * 0.5)?.flatten_from(2)
}

/// Runs `net` on the crops `x` `[B, 3, 64, 64]` (with the test-time flip when `flip_test`, see
/// [`keypoint_probabilities`]) and decodes the keypoints.
///
/// # Errors
/// A candle error (wrong input shape).
pub fn predict_keypoints(
    net: &impl KeypointPass,
    x: &Tensor,
    flip_test: bool,
) -> Result<Vec<[CropKeypoint; KEYPOINT_COUNT]>, LearnedError> {
    decode_probabilities(&keypoint_probabilities(net, x, flip_test)?)
}

/// Left/right partner of each keypoint (for the horizontal flip): the model's rear-left/right,
/// front-left/right and handle-left/right pairs, mirrored in the trolley's plane of symmetry.
pub const FLIP_PARTNER: [usize; KEYPOINT_COUNT] = [1, 0, 3, 2, 5, 4];

/// Decodes heatmap distributions `[B, 6, 32 * 32]` as [`decode_keypoints`] does.
///
/// # Errors
/// A candle error (wrong shape).
pub fn decode_probabilities(
    probs: &Tensor,
) -> Result<Vec<[CropKeypoint; KEYPOINT_COUNT]>, LearnedError> {
    let v: Vec<Vec<Vec<f32>>> = probs.to_dtype(DType::F32)?.to_vec3()?;
    let n = HEATMAP as i64;
    let mut out = Vec::with_capacity(v.len());
    for img in &v {
        let mut kps = [CropKeypoint {
            xy: [0.0; 2],
            confidence: 0.0,
        }; KEYPOINT_COUNT];
        for (k, p) in img.iter().enumerate().take(KEYPOINT_COUNT) {
            let mut best = 0;
            for (i, q) in p.iter().enumerate() {
                if *q > p[best] {
                    best = i;
                }
            }
            let (bx, by) = ((best % HEATMAP) as i64, (best / HEATMAP) as i64);
            let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
            for dy in -2..=2 {
                for dx in -2..=2 {
                    let (x, y) = (bx + dx, by + dy);
                    if x < 0 || y < 0 || x >= n || y >= n {
                        continue;
                    }
                    let w = f64::from(p[(y * n + x) as usize]);
                    sx += w * x as f64;
                    sy += w * y as f64;
                    sw += w;
                }
            }
            let (hx, hy) = if sw > 0.0 {
                (sx / sw, sy / sw)
            } else {
                (bx as f64, by as f64)
            };
            kps[k] = CropKeypoint {
                xy: [heatmap_to_crop(hx), heatmap_to_crop(hy)],
                confidence: sw.clamp(0.0, 1.0),
            };
        }
        out.push(kps);
    }
    Ok(out)
}

/// Mean over `[B, K]` of the spatial-softmax cross-entropy between the heatmap logits
/// `[B, K, H, W]` and the target distributions `[B, K, H * W]`, weighted by `mask` `[B, K]`.
///
/// # Errors
/// A candle error (mismatched shapes).
pub fn spatial_softmax_loss(
    logits: &Tensor,
    target: &Tensor,
    mask: &Tensor,
) -> candle_core::Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(&logits.flatten_from(2)?, D::Minus1)?;
    let ce = (target * logp)?.sum(D::Minus1)?.neg()?;
    let total = mask.sum_all()?.maximum(1.0)?;
    (ce * mask)?.sum_all()?.div(&total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refiner_output_at_the_target_decodes_to_the_true_box() {
        let truth = BoundingBox {
            u_min: 400.0,
            v_min: 300.0,
            u_max: 560.0,
            v_max: 420.0,
        };
        // a coarse box too small and shifted
        let cand = BoundingBox {
            u_min: 430.0,
            v_min: 290.0,
            u_max: 540.0,
            v_max: 380.0,
        };
        for size in REFINE_SIZES {
            let vp = refine_viewport(&cand, size);
            assert_eq!((vp.width, vp.height), (size, size));
            assert!((vp.scale * size as f64 - 1.5 * 110.0).abs() < 1e-9);
        }
        assert!((refine_side(&cand) - 1.5 * 110.0).abs() < 1e-9);
        let p = refine_prior(&cand);
        assert!((p[0] - (1.0f64 / 1.5).ln()).abs() < 1e-9, "{p:?}");
        let t = refine_target(&cand, &truth);
        let out = Tensor::new(
            &[[3.0f32, t[0] as f32, t[1] as f32, t[2] as f32, t[3] as f32]],
            &Device::Cpu,
        )
        .unwrap();
        let d = decode_refinements(&out, &[cand]).unwrap();
        assert_eq!(d.len(), 1);
        assert!(super::super::iou(&d[0].bbox, &truth) > 0.999, "{d:?}");
        assert!((d[0].confidence - sigmoid(3.0)).abs() < 1e-6);
        // one output for two crops is an error
        assert!(decode_refinements(&out, &[cand, cand]).is_err());
        // zero corrections keep the candidate
        let zero = Tensor::zeros((1, 5), DType::F32, &Device::Cpu).unwrap();
        let d = decode_refinements(&zero, &[cand]).unwrap();
        assert!(super::super::iou(&d[0].bbox, &cand) > 0.999, "{d:?}");
    }

    #[test]
    fn candidates_are_the_best_cells_without_overlapping_boxes() {
        // objectness -10 everywhere but three cells: two neighbours with the same box size
        // (overlapping boxes) and one far away
        let cells = GRID_W * GRID_H;
        let mut v = vec![0f32; 5 * cells];
        for o in &mut v[..cells] {
            *o = -10.0;
        }
        let (a, b, far) = (5 * GRID_W + 5, 5 * GRID_W + 6, 2 * GRID_W + 16);
        v[a] = 2.0;
        v[b] = 1.5;
        v[far] = 0.5;
        let out = Tensor::from_vec(v, (1, 5, GRID_H, GRID_W), &Device::Cpu).unwrap();
        let c = decode_candidates(&out, 3, 0.01).unwrap();
        assert_eq!(c.len(), 1);
        let conf: Vec<f64> = c[0].iter().map(|d| d.confidence).collect();
        // the neighbour is suppressed; the third best cell (objectness -10) is below the floor
        assert_eq!(conf.len(), 2, "{conf:?}");
        assert!((conf[0] - sigmoid(2.0)).abs() < 1e-6 && (conf[1] - sigmoid(0.5)).abs() < 1e-6);
        // the best candidate is the best cell of decode_detections
        assert_eq!(decode_detections(&out).unwrap()[0], c[0][0]);
        // k bounds the count, and a floor above every confidence leaves none
        assert_eq!(decode_candidates(&out, 1, 0.0).unwrap()[0].len(), 1);
        assert!(decode_candidates(&out, 3, 0.99).unwrap()[0].is_empty());
    }

    #[test]
    fn depth_to_space_undoes_space_to_depth() {
        let x = Tensor::arange(0f32, 2.0 * 3.0 * 8.0 * 8.0, &Device::Cpu)
            .unwrap()
            .reshape((2, 3, 8, 8))
            .unwrap();
        let folded = space_to_depth(&x, 4).unwrap();
        assert_eq!(folded.dims4().unwrap(), (2, 48, 2, 2));
        // channel c * 16 + dy * 4 + dx at (j, i) is pixel (4 j + dy, 4 i + dx) of channel c
        let v: Vec<Vec<Vec<Vec<f32>>>> = (0..2)
            .map(|b| folded.get(b).unwrap().to_vec3::<f32>().unwrap())
            .collect();
        let at = |b: usize, c: usize, y: usize, x: usize| ((b * 3 + c) * 8 + y) * 8 + x;
        assert_eq!(v[1][2 * 16 + 3 * 4 + 1][1][0] as usize, at(1, 2, 4 + 3, 1));
        let back = depth_to_space(&space_to_depth(&x, 2).unwrap(), 2).unwrap();
        let d = (back - &x).unwrap().abs().unwrap().sum_all().unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
    }
}
