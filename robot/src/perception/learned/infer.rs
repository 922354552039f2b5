//! The inference kernels of the frozen networks ([`super::nets::FrozenDetector`] and its
//! siblings): feature maps stored channels-last, direct convolutions with the weights packed
//! once at load, bias, ReLU and residual sums fused into the convolution's pass.
//!
//! candle trains the networks and stays the oracle of their forward passes (the tests compare
//! the two); this is what the robot runs. candle's CPU convolution repacks its kernel and
//! builds an im2col matrix on every call, which costs several times the multiplications on
//! these small maps. Here a 3 x 3 convolution is, for each output pixel, a sum over the nine
//! taps and the input channels of an input value times a row of output channels: that row is
//! the loop the compiler vectorises, and a const-generic width keeps its accumulators in
//! registers.

use candle_core::Tensor;
use candle_nn::{Conv2d, Linear};

/// A feature map, channels-last: the value of channel `c` at row `y` and column `x` is
/// `data[(y * w + x) * c_count + c]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Map {
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// Channels.
    pub c: usize,
    /// The values.
    pub data: Vec<f32>,
}

impl Map {
    /// A map of zeros.
    #[must_use]
    pub fn zeros(h: usize, w: usize, c: usize) -> Self {
        Self {
            h,
            w,
            c,
            data: vec![0.0; h * w * c],
        }
    }

    /// The maps of a `[B, C, H, W]` tensor, one per batch entry.
    ///
    /// # Errors
    /// A tensor that is not four-dimensional or not `f32`.
    pub fn from_nchw(x: &Tensor) -> candle_core::Result<Vec<Self>> {
        let (b, c, h, w) = x.dims4()?;
        let flat: Vec<f32> = x.flatten_all()?.to_vec1()?;
        Ok((0..b)
            .map(|i| {
                let planes = &flat[i * c * h * w..(i + 1) * c * h * w];
                let mut m = Self::zeros(h, w, c);
                for (ch, plane) in planes.chunks_exact(h * w).enumerate() {
                    for (px, &v) in plane.iter().enumerate() {
                        m.data[px * c + ch] = v;
                    }
                }
                m
            })
            .collect())
    }

    /// The `[B, C, H, W]` tensor of maps of one shape.
    ///
    /// # Errors
    /// No maps, maps of different shapes.
    pub fn to_nchw(maps: &[Self], device: &candle_core::Device) -> candle_core::Result<Tensor> {
        let Some(first) = maps.first() else {
            return Err(candle_core::Error::Msg("no feature maps".into()));
        };
        let (h, w, c) = (first.h, first.w, first.c);
        let mut flat: Vec<f32> = Vec::with_capacity(maps.len() * h * w * c);
        for m in maps {
            if (m.h, m.w, m.c) != (h, w, c) {
                return Err(candle_core::Error::Msg(
                    "feature maps of different shapes".into(),
                ));
            }
            for ch in 0..c {
                flat.extend(m.data.iter().skip(ch).step_by(c));
            }
        }
        Tensor::from_vec(flat, (maps.len(), c, h, w), device)
    }

    /// The values in candle's flattening order of one batch entry (channel, row, column).
    #[must_use]
    pub fn flatten_chw(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.data.len());
        for ch in 0..self.c {
            out.extend(self.data.iter().skip(ch).step_by(self.c));
        }
        out
    }

    /// Element-wise sum with a map of the same shape.
    ///
    /// # Errors
    /// Maps of different shapes.
    pub fn plus(mut self, other: &Self) -> candle_core::Result<Self> {
        if (self.h, self.w, self.c) != (other.h, other.w, other.c) {
            return Err(candle_core::Error::Msg(format!(
                "sum of a {}x{}x{} and a {}x{}x{} map",
                self.h, self.w, self.c, other.h, other.w, other.c
            )));
        }
        for (a, b) in self.data.iter_mut().zip(&other.data) {
            *a += b;
        }
        Ok(self)
    }

    /// Adds `v[c]` to every pixel's channel `c`.
    #[must_use]
    pub fn add_per_channel(mut self, v: &[f32]) -> Self {
        for px in self.data.chunks_exact_mut(self.c) {
            for (a, b) in px.iter_mut().zip(v) {
                *a += b;
            }
        }
        self
    }

    /// ReLU in place.
    #[must_use]
    pub fn relu(mut self) -> Self {
        for a in &mut self.data {
            *a = a.max(0.0);
        }
        self
    }

    /// The mean over all pixels, per channel.
    #[must_use]
    pub fn channel_means(&self) -> Vec<f32> {
        let mut sum = vec![0.0f32; self.c];
        for px in self.data.chunks_exact(self.c) {
            for (s, v) in sum.iter_mut().zip(px) {
                *s += v;
            }
        }
        let n = (self.h * self.w) as f32;
        sum.iter().map(|s| s / n).collect()
    }

    /// Nearest-neighbour upsampling by `f` in both directions.
    #[must_use]
    pub fn upsample(&self, f: usize) -> Self {
        let mut out = Self::zeros(self.h * f, self.w * f, self.c);
        let c = self.c;
        for y in 0..out.h {
            for x in 0..out.w {
                let src = ((y / f) * self.w + x / f) * c;
                out.data[(y * out.w + x) * c..][..c].copy_from_slice(&self.data[src..src + c]);
            }
        }
        out
    }

    /// 2 x 2 max pooling with stride 2 (an odd last row or column dropped, as candle does).
    #[must_use]
    pub fn max_pool2(&self) -> Self {
        let mut out = Self::zeros(self.h / 2, self.w / 2, self.c);
        let c = self.c;
        for y in 0..out.h {
            for x in 0..out.w {
                let dst = &mut out.data[(y * out.w + x) * c..][..c];
                dst.fill(f32::NEG_INFINITY);
                for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let src = ((2 * y + dy) * self.w + 2 * x + dx) * c;
                    for (d, s) in dst.iter_mut().zip(&self.data[src..src + c]) {
                        *d = d.max(*s);
                    }
                }
            }
        }
        out
    }

    /// Space to depth by `f`, in candle's channel order of [`super::nets`]' fold: the channel
    /// `(c * f + fy) * f + fx` of output pixel `(y, x)` is channel `c` of input pixel
    /// `(y * f + fy, x * f + fx)`.
    #[must_use]
    pub fn space_to_depth(&self, f: usize) -> Self {
        let mut out = Self::zeros(self.h / f, self.w / f, self.c * f * f);
        for y in 0..out.h {
            for x in 0..out.w {
                let dst = (y * out.w + x) * out.c;
                for fy in 0..f {
                    for fx in 0..f {
                        let src = ((y * f + fy) * self.w + x * f + fx) * self.c;
                        for c in 0..self.c {
                            out.data[dst + (c * f + fy) * f + fx] = self.data[src + c];
                        }
                    }
                }
            }
        }
        out
    }

    /// Depth to space by `f`, the inverse of [`Map::space_to_depth`].
    #[must_use]
    pub fn depth_to_space(&self, f: usize) -> Self {
        let c_out = self.c / (f * f);
        let mut out = Self::zeros(self.h * f, self.w * f, c_out);
        for y in 0..self.h {
            for x in 0..self.w {
                let src = (y * self.w + x) * self.c;
                for fy in 0..f {
                    for fx in 0..f {
                        let dst = ((y * f + fy) * out.w + x * f + fx) * c_out;
                        for c in 0..c_out {
                            out.data[dst + c] = self.data[src + (c * f + fy) * f + fx];
                        }
                    }
                }
            }
        }
        out
    }

    /// The map mirrored left to right.
    #[must_use]
    pub fn mirrored(&self) -> Self {
        let mut out = self.clone();
        let c = self.c;
        for y in 0..self.h {
            for x in 0..self.w {
                let src = (y * self.w + (self.w - 1 - x)) * c;
                out.data[(y * self.w + x) * c..][..c].copy_from_slice(&self.data[src..src + c]);
            }
        }
        out
    }
}

/// What a convolution adds to its sum before it writes the output.
#[derive(Clone, Copy, Debug)]
pub enum Then<'a> {
    /// Nothing: the sum as it is.
    Linear,
    /// ReLU of the sum.
    Relu,
    /// ReLU of the sum plus a map of the output's shape (a residual block's end).
    AddRelu(&'a Map),
}

/// A square convolution with zero padding of half its size (candle's `Conv2d` as the networks
/// configure it), its kernel packed tap-major: the output-channel row of input channel `ci` at
/// tap `(ky, kx)` starts at `((ky * k + kx) * c_in + ci) * c_out`.
#[derive(Clone, Debug)]
pub struct Conv {
    k: usize,
    stride: usize,
    c_in: usize,
    c_out: usize,
    kernel: Vec<f32>,
    bias: Vec<f32>,
}

impl Conv {
    /// The packed copy of a candle convolution.
    ///
    /// # Errors
    /// A kernel that is not square, a padding that is not half its size, a stride of 0, a
    /// dilation or groups, a tensor error.
    pub fn from_candle(conv: &Conv2d) -> candle_core::Result<Self> {
        let (c_out, c_in, kh, kw) = conv.weight().dims4()?;
        let cfg = conv.config();
        if kh != kw
            || cfg.padding != kh / 2
            || cfg.stride == 0
            || cfg.dilation != 1
            || cfg.groups != 1
        {
            return Err(candle_core::Error::Msg(format!(
                "convolution {kh}x{kw}, padding {}, stride {}, dilation {}, groups {}: not supported",
                cfg.padding, cfg.stride, cfg.dilation, cfg.groups
            )));
        }
        let w: Vec<f32> = conv.weight().flatten_all()?.to_vec1()?;
        let k = kh;
        let mut kernel = vec![0.0; w.len()];
        for co in 0..c_out {
            for ci in 0..c_in {
                for ky in 0..k {
                    for kx in 0..k {
                        kernel[((ky * k + kx) * c_in + ci) * c_out + co] =
                            w[((co * c_in + ci) * k + ky) * k + kx];
                    }
                }
            }
        }
        let bias = match conv.bias() {
            Some(b) => b.to_vec1()?,
            None => vec![0.0; c_out],
        };
        Ok(Self {
            k,
            stride: cfg.stride,
            c_in,
            c_out,
            kernel,
            bias,
        })
    }

    /// The convolution of `x` (which must have [`Conv`]'s input channels), then `then`.
    ///
    /// # Errors
    /// An empty map, input channels that differ from the kernel's, a residual of another shape
    /// than the output.
    pub fn run(&self, x: &Map, then: Then<'_>) -> candle_core::Result<Map> {
        if x.h == 0 || x.w == 0 {
            return Err(candle_core::Error::Msg(format!(
                "convolution of an empty {}x{} map",
                x.h, x.w
            )));
        }
        if x.c != self.c_in {
            return Err(candle_core::Error::Msg(format!(
                "convolution of {} channels given {}",
                self.c_in, x.c
            )));
        }
        let pad = self.k / 2;
        let out_h = (x.h + 2 * pad - self.k) / self.stride + 1;
        let out_w = (x.w + 2 * pad - self.k) / self.stride + 1;
        let mut out = Map::zeros(out_h, out_w, self.c_out);
        match self.c_out {
            5 => self.run_block::<5>(x, &mut out, 0),
            8 => self.run_block::<8>(x, &mut out, 0),
            16 => self.run_block::<16>(x, &mut out, 0),
            24 => self.run_block::<24>(x, &mut out, 0),
            32 => self.run_block::<32>(x, &mut out, 0),
            // in two halves: 64 sums do not fit the registers
            64 => {
                self.run_block::<32>(x, &mut out, 0);
                self.run_block::<32>(x, &mut out, 32);
            }
            _ => self.run_rows_any(x, &mut out),
        }
        match then {
            Then::Linear => Ok(out),
            Then::Relu => Ok(out.relu()),
            Then::AddRelu(r) => Ok(out.plus(r)?.relu()),
        }
    }

    /// The input pixels (row, column) of output pixel `(oy, ox)` at each tap, `None` in the
    /// padding, calling `tap(tap_index, input_pixel)`.
    #[inline]
    fn for_taps(&self, x: &Map, oy: usize, ox: usize, mut tap: impl FnMut(usize, usize)) {
        let pad = self.k / 2;
        for ky in 0..self.k {
            let Some(iy) = (oy * self.stride + ky).checked_sub(pad) else {
                continue;
            };
            if iy >= x.h {
                continue;
            }
            for kx in 0..self.k {
                let Some(ix) = (ox * self.stride + kx).checked_sub(pad) else {
                    continue;
                };
                if ix >= x.w {
                    continue;
                }
                tap(ky * self.k + kx, iy * x.w + ix);
            }
        }
    }

    /// The sums for the `C` output channels from `c0` on, accumulated in an array the compiler
    /// keeps in registers.
    fn run_block<const C: usize>(&self, x: &Map, out: &mut Map, c0: usize) {
        let (ci, co) = (self.c_in, self.c_out);
        for oy in 0..out.h {
            for ox in 0..out.w {
                let mut acc = [0.0f32; C];
                acc.copy_from_slice(&self.bias[c0..c0 + C]);
                self.for_taps(x, oy, ox, |t, px| {
                    let input = &x.data[px * ci..(px + 1) * ci];
                    let rows = &self.kernel[t * ci * co..(t + 1) * ci * co];
                    for (&v, row) in input.iter().zip(rows.chunks_exact(co)) {
                        for (a, &w) in acc.iter_mut().zip(&row[c0..c0 + C]) {
                            *a += v * w;
                        }
                    }
                });
                out.data[(oy * out.w + ox) * co + c0..][..C].copy_from_slice(&acc);
            }
        }
    }

    /// [`Conv::run_block`] over all output channels, for a count without its own instance.
    fn run_rows_any(&self, x: &Map, out: &mut Map) {
        let (ci, co) = (self.c_in, self.c_out);
        let mut acc = vec![0.0f32; co];
        for oy in 0..out.h {
            for ox in 0..out.w {
                acc.copy_from_slice(&self.bias);
                self.for_taps(x, oy, ox, |t, px| {
                    let input = &x.data[px * ci..(px + 1) * ci];
                    let rows = &self.kernel[t * ci * co..(t + 1) * ci * co];
                    for (&v, row) in input.iter().zip(rows.chunks_exact(co)) {
                        for (a, &w) in acc.iter_mut().zip(row) {
                            *a += v * w;
                        }
                    }
                });
                out.data[(oy * out.w + ox) * co..][..co].copy_from_slice(&acc);
            }
        }
    }
}

/// A fully connected layer (candle's `Linear`): `y = W x + b`, `W` stored row by row.
#[derive(Clone, Debug)]
pub struct Dense {
    inputs: usize,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Dense {
    /// The copy of a candle linear layer.
    ///
    /// # Errors
    /// A tensor error.
    pub fn from_candle(linear: &Linear) -> candle_core::Result<Self> {
        let (outputs, inputs) = linear.weight().dims2()?;
        Ok(Self {
            inputs,
            weight: linear.weight().flatten_all()?.to_vec1()?,
            bias: match linear.bias() {
                Some(b) => b.to_vec1()?,
                None => vec![0.0; outputs],
            },
        })
    }

    /// `W x + b`.
    ///
    /// # Errors
    /// An input of another length than the layer's.
    pub fn run(&self, x: &[f32]) -> candle_core::Result<Vec<f32>> {
        if x.len() != self.inputs {
            return Err(candle_core::Error::Msg(format!(
                "layer of {} inputs given {}",
                self.inputs,
                x.len()
            )));
        }
        Ok(self
            .weight
            .chunks_exact(self.inputs)
            .zip(&self.bias)
            .map(|(row, b)| b + row.iter().zip(x).map(|(w, v)| w * v).sum::<f32>())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_to_space_undoes_space_to_depth() {
        let mut m = Map::zeros(8, 12, 3);
        for (i, v) in m.data.iter_mut().enumerate() {
            *v = i as f32;
        }
        let folded = m.space_to_depth(4);
        assert_eq!((folded.h, folded.w, folded.c), (2, 3, 48));
        assert_eq!(folded.depth_to_space(4), m);
    }

    /// A deterministic tensor of values in [-1, 1] (a sine of the index, phase-shifted by
    /// `seed`).
    fn pseudo_random(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| {
                ((i as f64 * 12.9898 + seed as f64 * 78.233).sin() * 43758.5453).fract() as f32
            })
            .collect();
        Tensor::from_vec(v, shape, &candle_core::Device::Cpu).unwrap()
    }

    /// A candle convolution with deterministic weights: `c_in -> c_out`, kernel `k`, stride `s`.
    fn test_conv(c_in: usize, c_out: usize, k: usize, s: usize, seed: u64) -> Conv2d {
        let w = (pseudo_random(&[c_out, c_in, k, k], seed) * 0.3).unwrap();
        let b = pseudo_random(&[c_out], seed + 1);
        let cfg = candle_nn::Conv2dConfig {
            padding: k / 2,
            stride: s,
            ..candle_nn::Conv2dConfig::default()
        };
        Conv2d::new(w, Some(b), cfg)
    }

    fn max_difference(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        let d: f32 = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        d
    }

    #[test]
    fn convolutions_match_candle_for_every_shape_the_kernels_handle() {
        // odd and even sizes, both strides, both kernel sides, channel counts with and without
        // their own const-generic instance, a batch of two
        use candle_core::Module;
        let dev = candle_core::Device::Cpu;
        let cases = [
            (3, 8, 3, 2, 15, 22),
            (8, 16, 3, 1, 7, 9),
            (16, 32, 3, 2, 12, 20),
            (32, 64, 3, 1, 4, 4),
            (64, 24, 1, 1, 5, 3),
            (7, 13, 3, 2, 9, 6),
            (5, 5, 1, 2, 6, 7),
        ];
        for (i, &(c_in, c_out, k, s, h, w)) in cases.iter().enumerate() {
            let conv = test_conv(c_in, c_out, k, s, 2 * i as u64);
            let x = pseudo_random(&[2, c_in, h, w], 100 + i as u64);
            let frozen = Conv::from_candle(&conv).unwrap();
            let maps = Map::from_nchw(&x).unwrap();
            let ours: Vec<Map> = maps
                .iter()
                .map(|m| frozen.run(m, Then::Linear).unwrap())
                .collect();
            let ours = Map::to_nchw(&ours, &dev).unwrap();
            let theirs = conv.forward(&x).unwrap();
            let d = max_difference(&theirs, &ours);
            assert!(d < 1e-4, "case {i}: {d}");
            // the fused endings: ReLU, and a residual's sum before it
            let relu = Map::to_nchw(&[frozen.run(&maps[0], Then::Relu).unwrap()], &dev).unwrap();
            let d = max_difference(&theirs.narrow(0, 0, 1).unwrap().relu().unwrap(), &relu);
            assert!(d < 1e-4, "case {i}, ReLU: {d}");
            let out0 = frozen.run(&maps[0], Then::Linear).unwrap();
            let summed = frozen.run(&maps[0], Then::AddRelu(&out0)).unwrap();
            let expected = out0.clone().plus(&out0).unwrap().relu();
            assert_eq!(summed, expected, "case {i}, residual");
            // a map of other channels is refused, as an empty map and a residual of another
            // shape
            assert!(frozen.run(&Map::zeros(0, w, c_in), Then::Linear).is_err());
            assert!(
                frozen
                    .run(&Map::zeros(h, w, c_in + 1), Then::Linear)
                    .is_err()
            );
            assert!(
                frozen
                    .run(&maps[0], Then::AddRelu(&Map::zeros(1, 1, c_out)))
                    .is_err()
            );
        }
    }

    #[test]
    fn convolutions_the_kernels_do_not_handle_are_refused() {
        assert!(Conv::from_candle(&test_conv(3, 8, 3, 1, 0)).is_ok());
        assert!(
            Conv::from_candle(&test_conv(3, 8, 3, 0, 0)).is_err(),
            "stride 0"
        );
        let (w, b) = (pseudo_random(&[8, 3, 3, 3], 0), pseudo_random(&[8], 1));
        let unpadded = Conv2d::new(
            w.clone(),
            Some(b.clone()),
            candle_nn::Conv2dConfig::default(),
        );
        assert!(Conv::from_candle(&unpadded).is_err(), "no padding");
        let dilated = candle_nn::Conv2dConfig {
            padding: 1,
            dilation: 2,
            ..candle_nn::Conv2dConfig::default()
        };
        assert!(
            Conv::from_candle(&Conv2d::new(w, Some(b), dilated)).is_err(),
            "dilation"
        );
    }

    #[test]
    fn pooling_upsampling_and_the_mirror_match_candle() {
        let dev = candle_core::Device::Cpu;
        for (h, w) in [(8, 8), (7, 9), (2, 3)] {
            let x = pseudo_random(&[1, 3, h, w], (h * w) as u64);
            let m = &Map::from_nchw(&x).unwrap()[0];
            let pooled = Map::to_nchw(&[m.max_pool2()], &dev).unwrap();
            assert_eq!(max_difference(&x.max_pool2d(2).unwrap(), &pooled), 0.0);
            let up = Map::to_nchw(&[m.upsample(2)], &dev).unwrap();
            let theirs = x.upsample_nearest2d(2 * h, 2 * w).unwrap();
            assert_eq!(max_difference(&theirs, &up), 0.0);
            let mirrored = Map::to_nchw(&[m.mirrored()], &dev).unwrap();
            assert_eq!(max_difference(&x.flip(&[3]).unwrap(), &mirrored), 0.0);
        }
        let means = Map {
            h: 1,
            w: 2,
            c: 2,
            data: vec![1.0, 2.0, 3.0, 6.0],
        }
        .channel_means();
        assert_eq!(means, vec![2.0, 4.0]);
    }

    #[test]
    fn dense_layers_match_candle() {
        use candle_core::Module;
        let layer = Linear::new(pseudo_random(&[5, 7], 1), Some(pseudo_random(&[5], 2)));
        let x = pseudo_random(&[1, 7], 3);
        let theirs: Vec<f32> = layer
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let input: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let ours = Dense::from_candle(&layer).unwrap().run(&input).unwrap();
        for (a, b) in theirs.iter().zip(&ours) {
            assert!((a - b).abs() < 1e-5, "{a} {b}");
        }
        assert!(
            Dense::from_candle(&layer)
                .unwrap()
                .run(&input[..6])
                .is_err()
        );
    }

    #[test]
    fn nchw_round_trip() {
        let t = Tensor::arange(0f32, 2.0 * 3.0 * 4.0 * 5.0, &candle_core::Device::Cpu)
            .unwrap()
            .reshape((2, 3, 4, 5))
            .unwrap();
        let maps = Map::from_nchw(&t).unwrap();
        assert_eq!(maps[1].data[(2 * 5 + 3) * 3 + 1], 60.0 + 20.0 + 13.0);
        let back = Map::to_nchw(&maps, &candle_core::Device::Cpu).unwrap();
        let diff: f32 = (back - &t)
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        assert_eq!(diff, 0.0);
    }
}
