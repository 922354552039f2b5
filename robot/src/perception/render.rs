//! A deterministic synthetic camera: the trolley as a 3D model (tubes, wire-mesh panels, wheels,
//! handle) on a textured floor before a textured backdrop, with random lighting, people and
//! boxes as occluders and distractors, ray traced through the pinhole camera of
//! `shared/bench/perception.md`.
//!
//! Images are rendered through a [`Viewport`]: a window of the full 1280 x 720 image at some
//! scale, each output pixel the box-filtered mean of `samples x samples` rays over its footprint
//! in the full-resolution image. The detector's downsampled image and the keypoint network's
//! crop are two viewports of the same full-resolution image.
//!
//! Ground truth per scene ([`Annotation`]): the trolley's box (amodal, clipped to the image) and
//! the six keypoints with their visibility (in the image and not hidden by a solid object).

use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::camera::{BoundingBox, PinholeCamera};
use super::model::{
    BACK_PLANE_X, HANDLE_RADIUS, HANDLE_X, HANDLE_Z, KEYPOINT_COUNT, POST_RADIUS, PlanarPose,
    SensorMount, TROLLEY_KEYPOINTS, WHEEL_RADIUS,
};
use crate::noise::{standard_normal, uniform};

/// An RGB image, channel-major (`data[c * width * height + y * width + x]`), values in `[0, 1]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Width (px).
    pub width: usize,
    /// Height (px).
    pub height: usize,
    /// Channel-major RGB values.
    pub data: Vec<f32>,
}

impl Image {
    /// A black image.
    #[must_use]
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; 3 * width * height],
        }
    }

    /// The value of channel `c` at `(x, y)`.
    #[must_use]
    pub fn get(&self, c: usize, x: usize, y: usize) -> f32 {
        self.data[c * self.width * self.height + y * self.width + x]
    }

    /// Sets channel `c` at `(x, y)`.
    pub fn set(&mut self, c: usize, x: usize, y: usize, v: f32) {
        let i = c * self.width * self.height + y * self.width + x;
        self.data[i] = v;
    }

    /// The image mirrored left to right.
    #[must_use]
    pub fn flipped(&self) -> Image {
        let mut out = Image::new(self.width, self.height);
        for c in 0..3 {
            for y in 0..self.height {
                for x in 0..self.width {
                    out.set(c, self.width - 1 - x, y, self.get(c, x, y));
                }
            }
        }
        out
    }

    /// Encodes the image as an 8-bit RGB PNG.
    ///
    /// # Errors
    /// The PNG encoder's error, as text.
    pub fn to_png(&self) -> Result<Vec<u8>, String> {
        let mut buf = Vec::new();
        {
            let w = u32::try_from(self.width).map_err(|e| e.to_string())?;
            let h = u32::try_from(self.height).map_err(|e| e.to_string())?;
            let mut enc = png::Encoder::new(&mut buf, w, h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(|e| e.to_string())?;
            let mut px = Vec::with_capacity(3 * self.width * self.height);
            for y in 0..self.height {
                for x in 0..self.width {
                    for c in 0..3 {
                        px.push((self.get(c, x, y).clamp(0.0, 1.0) * 255.0).round() as u8);
                    }
                }
            }
            writer.write_image_data(&px).map_err(|e| e.to_string())?;
        }
        Ok(buf)
    }
}

/// A window of the full-resolution image: output pixel `(i, j)` covers full-image pixels
/// `[u0 + i * scale, u0 + (i + 1) * scale) x [v0 + j * scale, v0 + (j + 1) * scale)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Viewport {
    /// Left edge in full-image pixels.
    pub u0: f64,
    /// Top edge in full-image pixels.
    pub v0: f64,
    /// Full-image pixels per output pixel.
    pub scale: f64,
    /// Output width (px).
    pub width: usize,
    /// Output height (px).
    pub height: usize,
}

impl Viewport {
    /// Full-image coordinates of an output-image point (continuous, pixel edges at integers).
    #[must_use]
    pub fn to_full(&self, p: [f64; 2]) -> [f64; 2] {
        [self.u0 + p[0] * self.scale, self.v0 + p[1] * self.scale]
    }

    /// Output-image coordinates of a full-image point.
    #[must_use]
    pub fn from_full(&self, p: [f64; 2]) -> [f64; 2] {
        [(p[0] - self.u0) / self.scale, (p[1] - self.v0) / self.scale]
    }

    /// Rays per axis for a box filter at about one ray per full-image pixel, between 1 and `cap`.
    #[must_use]
    pub fn samples(&self, cap: usize) -> usize {
        (self.scale.ceil() as usize).clamp(1, cap.max(1))
    }
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    /// A tube between two points.
    Capsule {
        a: Vector3<f64>,
        b: Vector3<f64>,
        r: f64,
    },
    /// A flat disc (a wheel).
    Disc {
        c: Vector3<f64>,
        n: Vector3<f64>,
        r: f64,
    },
    /// A wire-mesh rectangle `o + s e1 + t e2`, `s, t` in `[0, 1]`, wires every `pitch` metres.
    Mesh {
        o: Vector3<f64>,
        e1: Vector3<f64>,
        e2: Vector3<f64>,
        pitch: f64,
        wire: f64,
    },
    /// An axis-aligned box (robot frame).
    Cuboid { lo: Vector3<f64>, hi: Vector3<f64> },
}

#[derive(Clone, Copy, Debug)]
struct Primitive {
    shape: Shape,
    colour: [f64; 3],
    /// Hides keypoints behind it (the wire mesh does not).
    solid: bool,
    /// Part of the target trolley.
    trolley: bool,
}

/// The textures and lights of one scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Look {
    /// Floor tile size (m).
    pub tile: f64,
    /// The two floor colours.
    pub floor: [[f64; 3]; 2],
    /// Backdrop distance from the camera (m).
    pub wall_distance: f64,
    /// Backdrop block size (m).
    pub wall_block: f64,
    /// Backdrop base colour.
    pub wall: [f64; 3],
    /// Direction towards the light (robot frame, unit).
    pub light: [f64; 3],
    /// Ambient and diffuse intensities.
    pub intensity: [f64; 2],
    /// Sensor noise (standard deviation per channel, in `[0, 1]` units).
    pub noise: f64,
    /// Colour of the trolley's frame (tubes and mesh).
    pub metal: [f64; 3],
    /// Texture hash seed.
    pub hash: u64,
}

/// A person or a box in the scene (robot frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Distractor {
    /// A standing person: a vertical tube of this radius and height at `(x, y)`.
    Person {
        /// Position (m).
        at: [f64; 2],
        /// Radius (m).
        radius: f64,
        /// Height (m).
        height: f64,
        /// Clothes colour.
        colour: [f64; 3],
    },
    /// A box (suitcase, crate) standing on the floor.
    Crate {
        /// Centre of the footprint (m).
        at: [f64; 2],
        /// Half extents `(x, y, full height)` (m).
        size: [f64; 3],
        /// Colour.
        colour: [f64; 3],
    },
}

/// One synthetic scene: the trolley's pose relative to the robot (or none), the look and the
/// distractors. Rendering and annotation are deterministic functions of the scene.
#[derive(Clone, Debug)]
pub struct Scene {
    /// The trolley in the robot frame (`None`: no trolley).
    pub trolley: Option<PlanarPose>,
    /// Textures and lights.
    pub look: Look,
    /// People and boxes.
    pub distractors: Vec<Distractor>,
    /// The camera.
    pub camera: PinholeCamera,
    /// The camera mount.
    pub mount: SensorMount,
    /// Seed of the sensor noise.
    pub noise_seed: u64,
    prims: Vec<Primitive>,
    robot_from_camera: Isometry3<f64>,
}

/// Ground truth of one scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Annotation {
    /// The trolley's amodal box clipped to the image (`None`: no trolley, or not in view).
    pub bbox: Option<BoundingBox>,
    /// Keypoint pixels (full image); meaningful only when projectable.
    pub keypoints: [[f64; 2]; KEYPOINT_COUNT],
    /// Per keypoint: in front of the camera and inside the image.
    pub in_image: [bool; KEYPOINT_COUNT],
    /// Per keypoint: in the image and not hidden by a solid object.
    pub visible: [bool; KEYPOINT_COUNT],
}

/// How scenes are drawn at random.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneSampler {
    /// Range of the camera-to-trolley distance (m).
    pub range: [f64; 2],
    /// Share of scenes without a trolley in view.
    pub empty_rate: f64,
    /// Largest number of distractors.
    pub max_distractors: usize,
    /// Share of scenes with a distractor placed on the line of sight (partial occlusion).
    pub occluder_rate: f64,
}

impl Default for SceneSampler {
    fn default() -> Self {
        Self {
            range: [1.0, 10.0],
            empty_rate: 0.1,
            max_distractors: 4,
            occluder_rate: 0.2,
        }
    }
}

fn rand_colour(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> [f64; 3] {
    [
        uniform(rng, lo, hi),
        uniform(rng, lo, hi),
        uniform(rng, lo, hi),
    ]
}

impl SceneSampler {
    /// The detector's training scenes: as [`SceneSampler::default`] with a quarter of them
    /// empty, for more negatives.
    #[must_use]
    pub fn detector_training() -> Self {
        Self {
            empty_rate: 0.25,
            ..Self::default()
        }
    }

    /// The detector's threshold calibration scenes: as [`SceneSampler::default`], half of them
    /// empty.
    #[must_use]
    pub fn calibration() -> Self {
        Self {
            empty_rate: 0.5,
            ..Self::default()
        }
    }

    /// A random scene, a deterministic function of `seed`.
    #[must_use]
    pub fn sample(&self, seed: u64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let camera = PinholeCamera::REFERENCE;
        let mount = SensorMount::CAMERA;
        let half_fov = (0.5 * camera.width / camera.fx).atan();
        let trolley = if rng.random::<f64>() < self.empty_rate {
            // empty: none at all, or one outside the field of view
            if rng.random::<bool>() {
                None
            } else {
                let r = uniform(&mut rng, 2.0, 10.0);
                let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
                let bearing = side * uniform(&mut rng, half_fov + 0.35, std::f64::consts::PI);
                Some(PlanarPose::new(
                    mount.x + r * bearing.cos(),
                    r * bearing.sin(),
                    uniform(&mut rng, -std::f64::consts::PI, std::f64::consts::PI),
                ))
            }
        } else {
            let r = uniform(&mut rng, self.range[0], self.range[1]);
            let bearing = uniform(&mut rng, -0.85 * half_fov, 0.85 * half_fov);
            Some(PlanarPose::new(
                mount.x + r * bearing.cos(),
                r * bearing.sin(),
                uniform(&mut rng, -std::f64::consts::PI, std::f64::consts::PI),
            ))
        };
        let l = Vector3::new(
            uniform(&mut rng, -1.0, 1.0),
            uniform(&mut rng, -1.0, 1.0),
            uniform(&mut rng, 0.3, 1.5),
        )
        .normalize();
        let bright = uniform(&mut rng, 0.5, 1.3);
        let look = Look {
            tile: uniform(&mut rng, 0.25, 1.2),
            floor: [
                rand_colour(&mut rng, 0.15, 0.8),
                rand_colour(&mut rng, 0.15, 0.8),
            ],
            wall_distance: uniform(&mut rng, 12.0, 30.0),
            wall_block: uniform(&mut rng, 0.4, 3.0),
            wall: rand_colour(&mut rng, 0.1, 0.9),
            light: [l.x, l.y, l.z],
            intensity: [
                bright * uniform(&mut rng, 0.25, 0.6),
                bright * uniform(&mut rng, 0.3, 0.8),
            ],
            noise: uniform(&mut rng, 0.0, 0.04),
            metal: if rng.random::<f64>() < 0.6 {
                let g = uniform(&mut rng, 0.45, 0.95);
                [g, g, g * uniform(&mut rng, 0.95, 1.05)]
            } else {
                rand_colour(&mut rng, 0.05, 0.95)
            },
            hash: rng.random(),
        };
        let n = rng.random_range(0..=self.max_distractors);
        let mut distractors = Vec::with_capacity(n + 1);
        for k in 0..n {
            // on the line of sight (between camera and trolley) or anywhere in front
            let (x, y) = match trolley {
                Some(t) if k == 0 && rng.random::<f64>() < self.occluder_rate => {
                    let s = uniform(&mut rng, 0.3, 0.8);
                    let off = uniform(&mut rng, 0.25, 0.7)
                        * if rng.random::<bool>() { 1.0 } else { -1.0 };
                    let (dx, dy) = (t.x - mount.x, t.y - mount.y);
                    let d = dx.hypot(dy).max(1e-6);
                    (mount.x + s * dx - off * dy / d, s * dy + off * dx / d)
                }
                _ => {
                    let r = uniform(&mut rng, 1.5, 14.0);
                    let b = uniform(&mut rng, -half_fov - 0.2, half_fov + 0.2);
                    (mount.x + r * b.cos(), r * b.sin())
                }
            };
            // keep distractors off the trolley itself
            if let Some(t) = trolley
                && (t.x - x).hypot(t.y - y) < 0.9
            {
                continue;
            }
            if (x - mount.x).hypot(y) < 0.6 {
                continue;
            }
            if rng.random::<f64>() < 0.6 {
                distractors.push(Distractor::Person {
                    at: [x, y],
                    radius: uniform(&mut rng, 0.15, 0.25),
                    height: uniform(&mut rng, 1.5, 1.9),
                    colour: rand_colour(&mut rng, 0.05, 0.9),
                });
            } else {
                distractors.push(Distractor::Crate {
                    at: [x, y],
                    size: [
                        uniform(&mut rng, 0.1, 0.4),
                        uniform(&mut rng, 0.1, 0.4),
                        uniform(&mut rng, 0.2, 0.9),
                    ],
                    colour: rand_colour(&mut rng, 0.05, 0.9),
                });
            }
        }
        Scene::new(trolley, look, distractors, camera, mount, rng.random())
    }
}

/// Height of the basket's front rim (m): the basket slopes from the back frame (0.95 m) down to
/// it.
pub const NOSE_Z: f64 = 0.55;

/// The trolley model as primitives in the trolley frame: wheels, chassis and basket tubes (the
/// rim sloping from the back frame down to the nose), the rear posts and handle, a bumper at
/// the nose, wire-mesh back, side, front and bottom panels.
fn trolley_primitives(metal: [f64; 3]) -> Vec<Primitive> {
    let v = Vector3::new;
    let tube = 0.012;
    let mut p = Vec::new();
    let mut push = |shape: Shape, colour: [f64; 3], solid: bool| {
        p.push(Primitive {
            shape,
            colour,
            solid,
            trolley: true,
        });
    };
    let tyre = [0.06, 0.06, 0.07];
    for hub in TROLLEY_KEYPOINTS.iter().take(4) {
        let c = Vector3::from(*hub);
        push(
            Shape::Disc {
                c,
                n: Vector3::y(),
                r: WHEEL_RADIUS,
            },
            tyre,
            true,
        );
        // the hub cap: a lighter small disc slightly outside
        let out = if c.y > 0.0 { 0.004 } else { -0.004 };
        push(
            Shape::Disc {
                c: c + v(0.0, out, 0.0),
                n: Vector3::y(),
                r: 0.035,
            },
            [0.75, 0.75, 0.7],
            true,
        );
        // the fork holding the wheel
        push(
            Shape::Capsule {
                a: c,
                b: v(c.x, c.y * 0.92, 0.22),
                r: tube,
            },
            metal,
            true,
        );
    }
    let (xr, xf) = (BACK_PLANE_X, 0.45);
    let (yr, yf) = (0.30, 0.25);
    let (zb, zt, zn) = (0.22, 0.95, NOSE_Z);
    // chassis: the bottom frame
    let corners = [v(xr, yr, zb), v(xf, yf, zb), v(xf, -yf, zb), v(xr, -yr, zb)];
    for i in 0..4 {
        push(
            Shape::Capsule {
                a: corners[i],
                b: corners[(i + 1) % 4],
                r: tube,
            },
            metal,
            true,
        );
    }
    // the top rim of the basket, sloping down from the back frame to the lower nose (as an
    // airport trolley's: without it the model is front/back symmetric but for the 5 cm handle
    // bend, and the keypoint network cannot tell a side view from its mirror image)
    let top = [v(xr, yr, zt), v(xf, yf, zn), v(xf, -yf, zn), v(xr, -yr, zt)];
    for i in 0..4 {
        push(
            Shape::Capsule {
                a: top[i],
                b: top[(i + 1) % 4],
                r: tube,
            },
            metal,
            true,
        );
    }
    // rear posts up to the handle, front posts up to the rim
    for s in [1.0, -1.0] {
        push(
            Shape::Capsule {
                a: v(xr, s * yr, 0.12),
                b: v(xr, s * yr, HANDLE_Z - 0.04),
                r: POST_RADIUS,
            },
            metal,
            true,
        );
        push(
            Shape::Capsule {
                a: v(xr, s * yr, HANDLE_Z - 0.04),
                b: v(HANDLE_X, s * 0.30, HANDLE_Z),
                r: POST_RADIUS,
            },
            metal,
            true,
        );
        push(
            Shape::Capsule {
                a: v(xf, s * yf, 0.12),
                b: v(xf, s * yf, zn),
                r: tube,
            },
            metal,
            true,
        );
    }
    // the nose: a dark plastic bumper across the front of the chassis
    push(
        Shape::Capsule {
            a: v(xf + 0.02, yf, zb + 0.03),
            b: v(xf + 0.02, -yf, zb + 0.03),
            r: 0.03,
        },
        [0.12, 0.12, 0.14],
        true,
    );
    // the handle bar (a coloured grip)
    let grip = [0.7, 0.12, 0.1];
    push(
        Shape::Capsule {
            a: v(HANDLE_X, 0.30, HANDLE_Z),
            b: v(HANDLE_X, -0.30, HANDLE_Z),
            r: HANDLE_RADIUS,
        },
        grip,
        true,
    );
    // wire-mesh panels: back, front, the two sides, the bottom
    let mesh = |o: Vector3<f64>, e1: Vector3<f64>, e2: Vector3<f64>| Shape::Mesh {
        o,
        e1,
        e2,
        pitch: 0.05,
        wire: 0.006,
    };
    push(
        mesh(v(xr, -yr, zb), v(0.0, 2.0 * yr, 0.0), v(0.0, 0.0, zt - zb)),
        metal,
        false,
    );
    push(
        mesh(v(xf, -yf, zb), v(0.0, 2.0 * yf, 0.0), v(0.0, 0.0, zn - zb)),
        metal,
        false,
    );
    // the sides: mesh up to the nose's height, the sloping rim above it open
    for s in [1.0, -1.0] {
        push(
            mesh(
                v(xr, s * yr, zb),
                v(xf - xr, s * (yf - yr), 0.0),
                v(0.0, 0.0, zn - zb),
            ),
            metal,
            false,
        );
    }
    push(
        mesh(v(xr, -yr, zb), v(xf - xr, 0.0, 0.0), v(0.0, 2.0 * yr, 0.0)),
        metal,
        false,
    );
    p
}

fn transform(iso: &Isometry3<f64>, shape: Shape) -> Shape {
    let pt = |p: Vector3<f64>| (iso * Point3::from(p)).coords;
    let vec = |d: Vector3<f64>| iso.rotation * d;
    match shape {
        Shape::Capsule { a, b, r } => Shape::Capsule {
            a: pt(a),
            b: pt(b),
            r,
        },
        Shape::Disc { c, n, r } => Shape::Disc {
            c: pt(c),
            n: vec(n),
            r,
        },
        Shape::Mesh {
            o,
            e1,
            e2,
            pitch,
            wire,
        } => Shape::Mesh {
            o: pt(o),
            e1: vec(e1),
            e2: vec(e2),
            pitch,
            wire,
        },
        c @ Shape::Cuboid { .. } => c,
    }
}

/// Ray (unit direction) against a capsule: the entry distance.
fn hit_capsule(
    ro: &Vector3<f64>,
    rd: &Vector3<f64>,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    r: f64,
) -> Option<f64> {
    let sphere = |c: &Vector3<f64>| {
        let oc = ro - c;
        let b2 = rd.dot(&oc);
        let h2 = b2 * b2 - (oc.dot(&oc) - r * r);
        (h2 > 0.0).then(|| -b2 - h2.sqrt()).filter(|&t| t > 0.0)
    };
    let ba = b - a;
    let oa = ro - a;
    let baba = ba.dot(&ba);
    let bard = ba.dot(rd);
    let baoa = ba.dot(&oa);
    let qa = baba - bard * bard;
    let qb = baba * rd.dot(&oa) - baoa * bard;
    let qc = baba * oa.dot(&oa) - baoa * baoa - r * r * baba;
    let h = qb * qb - qa * qc;
    if h < 0.0 {
        return None;
    }
    if qa < 1e-12 {
        // along the axis: one of the end caps
        return match (sphere(a), sphere(b)) {
            (Some(x), Some(y)) => Some(x.min(y)),
            (x, y) => x.or(y),
        };
    }
    let t = (-qb - h.sqrt()) / qa;
    let y = baoa + t * bard;
    if y > 0.0 && y < baba {
        return (t > 0.0).then_some(t);
    }
    sphere(if y <= 0.0 { a } else { b })
}

fn capsule_normal(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> Vector3<f64> {
    let ba = b - a;
    let h = ((p - a).dot(&ba) / ba.dot(&ba)).clamp(0.0, 1.0);
    let d = p - (a + ba * h);
    let n = d.norm();
    if n > 1e-12 { d / n } else { Vector3::z() }
}

fn hit_plane(
    ro: &Vector3<f64>,
    rd: &Vector3<f64>,
    o: &Vector3<f64>,
    n: &Vector3<f64>,
) -> Option<f64> {
    let den = rd.dot(n);
    if den.abs() < 1e-12 {
        return None;
    }
    let t = (o - ro).dot(n) / den;
    (t > 0.0).then_some(t)
}

fn hit_cuboid(
    ro: &Vector3<f64>,
    rd: &Vector3<f64>,
    lo: &Vector3<f64>,
    hi: &Vector3<f64>,
) -> Option<(f64, Vector3<f64>)> {
    let mut t0 = 0.0_f64;
    let mut t1 = f64::INFINITY;
    let mut axis = 0;
    for k in 0..3 {
        if rd[k].abs() < 1e-12 {
            if ro[k] < lo[k] || ro[k] > hi[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / rd[k];
        let (mut a, mut b) = ((lo[k] - ro[k]) * inv, (hi[k] - ro[k]) * inv);
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        if a > t0 {
            t0 = a;
            axis = k;
        }
        t1 = t1.min(b);
        if t0 > t1 {
            return None;
        }
    }
    if t0 <= 0.0 {
        return None;
    }
    let mut n = Vector3::zeros();
    n[axis] = -rd[axis].signum();
    Some((t0, n))
}

fn hash3(seed: u64, a: i64, b: i64, c: i64) -> f64 {
    let mut h = seed ^ 0x9e37_79b9_7f4a_7c15;
    for v in [a, b, c] {
        h ^= v as u64;
        h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
        h ^= h >> 31;
        h = h.wrapping_mul(0x94d0_49bb_1331_11eb);
        h ^= h >> 29;
    }
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Bounding sphere of the trolley in the trolley frame: centre and radius.
const TROLLEY_SPHERE: ([f64; 3], f64) = ([0.0, 0.0, 0.5], 0.85);

impl Scene {
    /// A scene from its parts.
    #[must_use]
    pub fn new(
        trolley: Option<PlanarPose>,
        look: Look,
        distractors: Vec<Distractor>,
        camera: PinholeCamera,
        mount: SensorMount,
        noise_seed: u64,
    ) -> Self {
        let mut prims = Vec::new();
        if let Some(t) = trolley {
            let iso = t.to_isometry();
            for p in trolley_primitives(look.metal) {
                prims.push(Primitive {
                    shape: transform(&iso, p.shape),
                    ..p
                });
            }
        }
        for d in &distractors {
            match *d {
                Distractor::Person {
                    at,
                    radius,
                    height,
                    colour,
                } => {
                    prims.push(Primitive {
                        shape: Shape::Capsule {
                            a: Vector3::new(at[0], at[1], radius),
                            b: Vector3::new(at[0], at[1], height - radius),
                            r: radius,
                        },
                        colour,
                        solid: true,
                        trolley: false,
                    });
                }
                Distractor::Crate { at, size, colour } => prims.push(Primitive {
                    shape: Shape::Cuboid {
                        lo: Vector3::new(at[0] - size[0], at[1] - size[1], 0.0),
                        hi: Vector3::new(at[0] + size[0], at[1] + size[1], size[2]),
                    },
                    colour,
                    solid: true,
                    trolley: false,
                }),
            }
        }
        Self {
            trolley,
            look,
            distractors,
            camera,
            mount,
            noise_seed,
            prims,
            robot_from_camera: mount.robot_from_camera(),
        }
    }

    /// The trolley-to-camera isometry (`None`: no trolley).
    #[must_use]
    pub fn camera_from_trolley(&self) -> Option<Isometry3<f64>> {
        self.trolley.map(|t| self.mount.camera_from_trolley(&t))
    }

    fn ray(&self, u: f64, v: f64) -> (Vector3<f64>, Vector3<f64>) {
        let d = Vector3::new(
            (u - self.camera.cx) / self.camera.fx,
            (v - self.camera.cy) / self.camera.fy,
            1.0,
        );
        let rd = (self.robot_from_camera.rotation * d).normalize();
        (self.robot_from_camera.translation.vector, rd)
    }

    /// The nearest primitive hit: distance, index, normal.
    fn trace(
        &self,
        ro: &Vector3<f64>,
        rd: &Vector3<f64>,
        solid_only: bool,
    ) -> Option<(f64, usize, Vector3<f64>)> {
        let mut best: Option<(f64, usize, Vector3<f64>)> = None;
        let skip_trolley = match self.trolley {
            Some(t) => {
                let (c, r) = TROLLEY_SPHERE;
                let (x, y) = t.transform_point(c[0], c[1]);
                let oc = ro - Vector3::new(x, y, c[2]);
                let b = oc.dot(rd);
                let disc = b * b - (oc.dot(&oc) - r * r);
                disc < 0.0 || -b + disc.max(0.0).sqrt() < 0.0
            }
            None => true,
        };
        for (i, p) in self.prims.iter().enumerate() {
            if (skip_trolley && p.trolley) || (solid_only && !p.solid) {
                continue;
            }
            let hit = match p.shape {
                Shape::Capsule { a, b, r } => hit_capsule(ro, rd, &a, &b, r).map(|t| {
                    let n = capsule_normal(&(ro + rd * t), &a, &b);
                    (t, n)
                }),
                Shape::Disc { c, n, r } => hit_plane(ro, rd, &c, &n).and_then(|t| {
                    ((ro + rd * t - c).norm() < r)
                        .then(|| (t, if rd.dot(&n) < 0.0 { n } else { -n }))
                }),
                Shape::Mesh {
                    o,
                    e1,
                    e2,
                    pitch,
                    wire,
                } => {
                    let n = e1.cross(&e2).normalize();
                    hit_plane(ro, rd, &o, &n).and_then(|t| {
                        let q = ro + rd * t - o;
                        let (l1, l2) = (e1.norm(), e2.norm());
                        let s = q.dot(&e1) / l1;
                        let w = q.dot(&e2) / l2;
                        if !(0.0..=l1).contains(&s) || !(0.0..=l2).contains(&w) {
                            return None;
                        }
                        let on = |x: f64| (x / pitch).fract() * pitch < wire;
                        (on(s) || on(w)).then(|| (t, if rd.dot(&n) < 0.0 { n } else { -n }))
                    })
                }
                Shape::Cuboid { lo, hi } => hit_cuboid(ro, rd, &lo, &hi),
            };
            if let Some((t, n)) = hit
                && best.is_none_or(|b| t < b.0)
            {
                best = Some((t, i, n));
            }
        }
        best
    }

    fn shade(&self, albedo: [f64; 3], n: &Vector3<f64>) -> [f64; 3] {
        let l = Vector3::from(self.look.light);
        let k = self.look.intensity[0] + self.look.intensity[1] * n.dot(&l).max(0.0);
        albedo.map(|a| a * k)
    }

    fn background(&self, ro: &Vector3<f64>, rd: &Vector3<f64>) -> [f64; 3] {
        let look = &self.look;
        let horiz = rd.x.hypot(rd.y).max(1e-9);
        let t_wall = look.wall_distance / horiz;
        if rd.z < 0.0 {
            let t = -ro.z / rd.z;
            if t < t_wall {
                let p = ro + rd * t;
                let (ix, iy) = (
                    (p.x / look.tile).floor() as i64,
                    (p.y / look.tile).floor() as i64,
                );
                let base = look.floor[((ix + iy).rem_euclid(2)) as usize];
                let jitter = 0.85 + 0.3 * hash3(look.hash, ix, iy, 1);
                let fx = (p.x / look.tile).fract().abs();
                let fy = (p.y / look.tile).fract().abs();
                let grout = if fx < 0.03 || fy < 0.03 { 0.6 } else { 1.0 };
                let mut shadow = 1.0;
                if let Some(tr) = self.trolley {
                    let local = tr.inverse().transform_point(p.x, p.y);
                    let dx = (local.0.abs() - 0.45).max(0.0);
                    let dy = (local.1.abs() - 0.3).max(0.0);
                    shadow = 1.0 - 0.45 * (-(dx * dx + dy * dy) / 0.02).exp();
                }
                let c = base.map(|b| b * jitter * grout * shadow);
                return self.shade(c, &Vector3::z());
            }
        }
        let p = ro + rd * t_wall;
        let az = p.y.atan2(p.x) * look.wall_distance;
        let (ia, iz) = (
            (az / look.wall_block).floor() as i64,
            (p.z / (0.5 * look.wall_block)).floor() as i64,
        );
        let h = hash3(look.hash, ia, iz, 2);
        let c = look.wall.map(|w| (w * (0.5 + h)).min(1.0));
        let n = Vector3::new(-rd.x, -rd.y, 0.0) / horiz;
        self.shade(c, &n)
    }

    fn radiance(&self, u: f64, v: f64) -> [f64; 3] {
        let (ro, rd) = self.ray(u, v);
        match self.trace(&ro, &rd, false) {
            Some((_, i, n)) => {
                let p = &self.prims[i];
                let mut c = self.shade(p.colour, &n);
                if matches!(p.shape, Shape::Capsule { .. }) && p.trolley {
                    // a metallic highlight
                    let l = Vector3::from(self.look.light);
                    let h = (l - rd).normalize();
                    let s = n.dot(&h).max(0.0).powi(16) * 0.5;
                    c = c.map(|x| x + s);
                }
                c
            }
            None => self.background(&ro, &rd),
        }
    }

    /// Renders the viewport with `samples x samples` rays per output pixel and the scene's
    /// sensor noise.
    #[must_use]
    pub fn render(&self, vp: &Viewport, samples: usize) -> Image {
        let n = samples.max(1);
        let mut img = Image::new(vp.width, vp.height);
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.noise_seed ^ (vp.u0.to_bits().rotate_left(17)) ^ vp.v0.to_bits(),
        );
        let inv = 1.0 / (n * n) as f64;
        for j in 0..vp.height {
            for i in 0..vp.width {
                let mut acc = [0.0; 3];
                for sy in 0..n {
                    for sx in 0..n {
                        let u = vp.u0 + (i as f64 + (sx as f64 + 0.5) / n as f64) * vp.scale;
                        let v = vp.v0 + (j as f64 + (sy as f64 + 0.5) / n as f64) * vp.scale;
                        if self.camera.contains([u, v]) {
                            let c = self.radiance(u, v);
                            for k in 0..3 {
                                acc[k] += c[k];
                            }
                        }
                    }
                }
                for (k, a) in acc.iter().enumerate() {
                    let noise = self.look.noise * standard_normal(&mut rng);
                    img.set(k, i, j, ((a * inv + noise).clamp(0.0, 1.0)) as f32);
                }
            }
        }
        img
    }

    /// The ground truth: box and keypoints with visibility.
    #[must_use]
    pub fn annotate(&self) -> Annotation {
        let mut ann = Annotation {
            bbox: None,
            keypoints: [[0.0; 2]; KEYPOINT_COUNT],
            in_image: [false; KEYPOINT_COUNT],
            visible: [false; KEYPOINT_COUNT],
        };
        let Some(iso) = self.camera_from_trolley() else {
            return ann;
        };
        let cam_origin = self.robot_from_camera.translation.vector;
        let robot_from_trolley = self
            .trolley
            .map(|t| t.to_isometry())
            .unwrap_or_else(Isometry3::identity);
        for (k, kp) in TROLLEY_KEYPOINTS.iter().enumerate() {
            let p = Point3::from(Vector3::from(*kp));
            if let Ok(uv) = self.camera.project(&(iso * p)) {
                ann.keypoints[k] = uv;
                if self.camera.contains(uv) {
                    ann.in_image[k] = true;
                    let target = (robot_from_trolley * p).coords;
                    let d = target - cam_origin;
                    let dist = d.norm();
                    let rd = d / dist;
                    // the keypoint's own part: the wheel disc it sits on, the handle's tube
                    let tol = if k < 4 { 0.02 } else { HANDLE_RADIUS + 0.02 };
                    let hidden = self
                        .trace_excluding_own(&cam_origin, &rd, k)
                        .is_some_and(|t| t < dist - tol);
                    ann.visible[k] = !hidden;
                }
            }
        }
        ann.bbox = trolley_box(&self.camera, &iso);
        ann
    }

    /// The nearest solid hit, ignoring the primitives keypoint `k` belongs to.
    fn trace_excluding_own(&self, ro: &Vector3<f64>, rd: &Vector3<f64>, k: usize) -> Option<f64> {
        let hub = self.trolley.map(|t| {
            let (x, y) = t.transform_point(TROLLEY_KEYPOINTS[k][0], TROLLEY_KEYPOINTS[k][1]);
            Vector3::new(x, y, TROLLEY_KEYPOINTS[k][2])
        })?;
        let mut best: Option<f64> = None;
        for p in &self.prims {
            if !p.solid {
                continue;
            }
            let t = match p.shape {
                Shape::Capsule { a, b, r } => {
                    // the tubes ending at the keypoint (handle, posts, wheel forks) are its own
                    if (a - hub).norm() < 0.05
                        || (b - hub).norm() < 0.05
                        || segment_point_distance(&hub, &a, &b) < 1e-6
                    {
                        continue;
                    }
                    hit_capsule(ro, rd, &a, &b, r)
                }
                Shape::Disc { c, n, r } => {
                    if (c - hub).norm() < 0.01 {
                        continue;
                    }
                    hit_plane(ro, rd, &c, &n).filter(|&t| (ro + rd * t - c).norm() < r)
                }
                Shape::Cuboid { lo, hi } => hit_cuboid(ro, rd, &lo, &hi).map(|h| h.0),
                Shape::Mesh { .. } => None,
            };
            if let Some(t) = t
                && best.is_none_or(|b| t < b)
            {
                best = Some(t);
            }
        }
        best
    }
}

/// The amodal box of the trolley at `camera_from_trolley` (points on every solid part and the
/// mesh corners, projected), clipped to the image; `None` when less than 4 x 4 px of it lies
/// inside.
#[must_use]
pub fn trolley_box(
    camera: &PinholeCamera,
    camera_from_trolley: &Isometry3<f64>,
) -> Option<BoundingBox> {
    let iso = camera_from_trolley;
    let mut pts: Vec<Point3<f64>> = Vec::new();
    let model = trolley_primitives([0.5; 3]);
    for prim in &model {
        match prim.shape {
            Shape::Capsule { a, b, r } => {
                for e in [a, b] {
                    for d in [
                        Vector3::x(),
                        -Vector3::x(),
                        Vector3::y(),
                        -Vector3::y(),
                        Vector3::z(),
                        -Vector3::z(),
                    ] {
                        pts.push(Point3::from(e + d * r));
                    }
                }
            }
            Shape::Disc { c, r, .. } => {
                for a in 0..12 {
                    let th = a as f64 * std::f64::consts::TAU / 12.0;
                    pts.push(Point3::from(c + Vector3::new(th.cos(), 0.0, th.sin()) * r));
                }
            }
            Shape::Mesh { o, e1, e2, .. } => {
                for p in [o, o + e1, o + e2, o + e1 + e2] {
                    pts.push(Point3::from(p));
                }
            }
            Shape::Cuboid { .. } => {}
        }
    }
    let (mut u0, mut v0, mut u1, mut v1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for p in &pts {
        let pc = iso * p;
        if pc.z < 0.05 {
            continue;
        }
        if let Ok(uv) = camera.project(&pc) {
            u0 = u0.min(uv[0]);
            v0 = v0.min(uv[1]);
            u1 = u1.max(uv[0]);
            v1 = v1.max(uv[1]);
        }
    }
    let (u0, v0) = (u0.max(0.0), v0.max(0.0));
    let (u1, v1) = (u1.min(camera.width), v1.min(camera.height));
    // in view: at least 4 px by 4 px of it inside the image
    if u1 - u0 >= 4.0 && v1 - v0 >= 4.0 {
        return Some(BoundingBox {
            u_min: u0,
            v_min: v0,
            u_max: u1,
            v_max: v1,
        });
    }
    None
}

fn segment_point_distance(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let ba = b - a;
    let h = ((p - a).dot(&ba) / ba.dot(&ba)).clamp(0.0, 1.0);
    (p - (a + ba * h)).norm()
}

/// The detector's viewport of the reference camera: the full image at 1/4 scale, 320 x 192 (the
/// bottom 12 rows lie below the image and stay black).
pub const DETECTOR_VIEWPORT: Viewport = Viewport {
    u0: 0.0,
    v0: 0.0,
    scale: 4.0,
    width: 320,
    height: 192,
};

/// Rays per axis and pixel of the detector's image: one per 4 x 4 full-image px, the rays the
/// 1/8-scale image of the first detectors took at 2 x 2 per pixel.
pub const DETECTOR_RAYS: usize = 1;

/// Side of the keypoint network's square crop (px).
pub const CROP_SIZE: usize = 64;

/// The keypoint crop around a box: [`square_viewport`] of [`CROP_SIZE`] px.
#[must_use]
pub fn crop_viewport(bbox: &BoundingBox, margin: f64) -> Viewport {
    square_viewport(bbox, margin, CROP_SIZE)
}

/// A square crop of `size` x `size` px around a box: centred on it, side `margin` times its
/// larger side (at least 16 full-image px).
#[must_use]
pub fn square_viewport(bbox: &BoundingBox, margin: f64, size: usize) -> Viewport {
    let side = (bbox.width().max(bbox.height()) * margin).max(16.0);
    let cu = 0.5 * (bbox.u_min + bbox.u_max);
    let cv = 0.5 * (bbox.v_min + bbox.v_max);
    Viewport {
        u0: cu - 0.5 * side,
        v0: cv - 0.5 * side,
        scale: side / size as f64,
        width: size,
        height: size,
    }
}

/// Default crop margin around the detected box.
pub const CROP_MARGIN: f64 = 1.2;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rendering_is_deterministic_for_a_seed() {
        let s = SceneSampler::default();
        let a = s.sample(7).render(&DETECTOR_VIEWPORT, 1);
        let b = s.sample(7).render(&DETECTOR_VIEWPORT, 1);
        let c = s.sample(8).render(&DETECTOR_VIEWPORT, 1);
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn the_trolley_is_drawn_inside_its_box_and_its_keypoints_project_as_the_camera_does() {
        let look = SceneSampler::default().sample(3).look;
        let pose = PlanarPose::new(4.0, 0.2, 0.7);
        let with = Scene::new(
            Some(pose),
            look,
            Vec::new(),
            PinholeCamera::REFERENCE,
            SensorMount::CAMERA,
            1,
        );
        let without = Scene::new(
            None,
            look,
            Vec::new(),
            PinholeCamera::REFERENCE,
            SensorMount::CAMERA,
            1,
        );
        let ann = with.annotate();
        let bbox = ann.bbox.expect("trolley in view");
        let iso = SensorMount::CAMERA.camera_from_trolley(&pose);
        for (k, kp) in TROLLEY_KEYPOINTS.iter().enumerate() {
            let uv = PinholeCamera::REFERENCE
                .project(&(iso * Point3::from(Vector3::from(*kp))))
                .expect("in front");
            assert!(
                (uv[0] - ann.keypoints[k][0]).abs() < 1e-9
                    && (uv[1] - ann.keypoints[k][1]).abs() < 1e-9
            );
            assert!(ann.in_image[k]);
            assert!(
                uv[0] > bbox.u_min
                    && uv[0] < bbox.u_max
                    && uv[1] > bbox.v_min
                    && uv[1] < bbox.v_max
            );
        }
        let vp = DETECTOR_VIEWPORT;
        let (a, b) = (
            with.render(&vp, DETECTOR_RAYS),
            without.render(&vp, DETECTOR_RAYS),
        );
        let mut inside = 0;
        let mut outside = 0;
        for y in 0..vp.height {
            for x in 0..vp.width {
                let differs = (0..3).any(|c| (a.get(c, x, y) - b.get(c, x, y)).abs() > 0.02);
                let [u, v] = vp.to_full([x as f64 + 0.5, y as f64 + 0.5]);
                let margin = 8.0;
                let in_box = u > bbox.u_min - margin
                    && u < bbox.u_max + margin
                    && v > bbox.v_min - margin
                    && v < bbox.v_max + margin;
                if differs && in_box {
                    inside += 1;
                } else if differs {
                    outside += 1;
                }
            }
        }
        // the contact shadow may spill a little past the box
        assert!(inside > 50, "{inside}");
        assert!(outside * 10 < inside, "{outside} vs {inside}");
    }

    #[test]
    fn a_person_in_front_hides_keypoints() {
        let look = SceneSampler::default().sample(3).look;
        let pose = PlanarPose::new(6.0, 0.0, 0.0);
        let person = Distractor::Person {
            at: [3.0, 0.0],
            radius: 0.3,
            height: 1.8,
            colour: [0.5, 0.2, 0.2],
        };
        let open = Scene::new(
            Some(pose),
            look,
            Vec::new(),
            PinholeCamera::REFERENCE,
            SensorMount::CAMERA,
            1,
        )
        .annotate();
        let hidden = Scene::new(
            Some(pose),
            look,
            vec![person],
            PinholeCamera::REFERENCE,
            SensorMount::CAMERA,
            1,
        )
        .annotate();
        // seen from behind, square on: the rear hubs and the handle ends are in sight
        assert!(
            open.visible[0] && open.visible[1] && open.visible[4] && open.visible[5],
            "{:?}",
            open.visible
        );
        // the person stands on the axis: the handle ends (+-0.3 m at 6 m, person 0.3 m at 3 m) are hidden
        assert!(
            !hidden.visible[4] && !hidden.visible[5],
            "{:?}",
            hidden.visible
        );
        assert_eq!(open.bbox, hidden.bbox);
    }

    #[test]
    fn a_trolley_behind_the_camera_has_no_box() {
        let look = SceneSampler::default().sample(3).look;
        let s = Scene::new(
            Some(PlanarPose::new(-4.0, 0.0, 0.0)),
            look,
            Vec::new(),
            PinholeCamera::REFERENCE,
            SensorMount::CAMERA,
            1,
        );
        let ann = s.annotate();
        assert!(ann.bbox.is_none());
        assert!(ann.in_image.iter().all(|v| !v));
    }
}
