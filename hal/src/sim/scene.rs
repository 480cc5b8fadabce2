//! A pan-tilt camera looking at a photograph, with ground truth.
//!
//! Geometry (pixel coordinates (u, v) from the principal point
//! ((W-1)/2, (H-1)/2), focal length f in pixels):
//!
//! - The distant scene is the photo, treated as the image plane of a virtual
//!   pinhole at pan 0 with focal `fp` photo pixels, centred on the photo.
//! - At physical pan φ the ideal pixel (u, v) looks along d = R_y(φ)·(u, v, f),
//!   R_y(φ) = [[cos φ, 0, −sin φ], [0, 1, 0], [sin φ, 0, cos φ]], and sees photo
//!   pixel (fp·X/Z, fp·Y/Z). Between pan 0 and pan θ this is exactly the
//!   paper's eq. 5–6 (θ > 0: camera turns left, content moves right).
//! - The lens distorts radially (OpenCV k1: x_d = x·(1 + k1·r²)) and shades by
//!   cos⁴α at the observed pixel.
//! - Drops and mud are fixed to the camera in ideal (undistorted) pixels, so
//!   the truth noise mask is the same for every frame whatever the pan.
//!   Truth rule: a pixel is noise where the noise opacity is at least 0.5.
//! - Walkers move on the photo plane (in the world), so where they appear
//!   depends on both pan and time. Truth rule: a pixel is moving where the
//!   walker's coverage is at least 0.5 (drawn whole, even behind mud).
//!
//! Everything that depends only on the camera (the distortion/shading table,
//! the drop and mud layers) is computed once in [`Scene::new`]; a frame is then
//! the pan mapping, bilinear sampling and compositing.

use super::rng::{Rng, derive_seed};
use image::{GrayImage, RgbImage};
use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

/// The photographs compiled into the simulator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Photo {
    /// Temple and trees, 640x427.
    China,
    /// Launch site, 640x427.
    Rocket,
    /// Autumn leaves, 1600x1000.
    FallenLeaf,
}

impl Photo {
    /// Every embedded photo.
    pub const ALL: [Photo; 3] = [Photo::China, Photo::Rocket, Photo::FallenLeaf];

    /// The name used on the command line and in configuration files.
    pub fn name(self) -> &'static str {
        match self {
            Photo::China => "china",
            Photo::Rocket => "rocket",
            Photo::FallenLeaf => "fallen-leaf",
        }
    }

    /// Width and height of the embedded JPEG.
    pub fn size(self) -> (u32, u32) {
        match self {
            Photo::China | Photo::Rocket => (640, 427),
            Photo::FallenLeaf => (1600, 1000),
        }
    }

    fn jpeg(self) -> &'static [u8] {
        match self {
            Photo::China => include_bytes!("../../scenes/china.jpg"),
            Photo::Rocket => include_bytes!("../../scenes/rocket.jpg"),
            Photo::FallenLeaf => include_bytes!("../../scenes/fallenleaf.jpg"),
        }
    }
}

impl fmt::Display for Photo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown photo name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown photo {0:?}: use china, rocket or fallen-leaf")]
pub struct UnknownPhoto(pub String);

impl FromStr for Photo {
    type Err = UnknownPhoto;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "china" => Ok(Photo::China),
            "rocket" => Ok(Photo::Rocket),
            "fallen-leaf" | "fallenleaf" | "fallen_leaf" => Ok(Photo::FallenLeaf),
            _ => Err(UnknownPhoto(s.to_string())),
        }
    }
}

/// What to simulate. Missing keys in a configuration file take the defaults.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneConfig {
    /// The world the camera looks at.
    pub photo: Photo,
    /// Frame width, pixels, 64..=4096.
    pub width: u32,
    /// Frame height, pixels, 48..=4096.
    pub height: u32,
    /// Image distance f, pixels.
    pub focal_px: f64,
    /// Radial distortion, OpenCV's normalised convention (0 = none).
    pub k1: f64,
    /// Apply cos⁴ shading.
    pub shading: bool,
    /// Number of water drops on the glass.
    pub drops: u32,
    /// Number of mud blobs on the glass.
    pub mud: u32,
    /// Range of drop and mud radii, pixels.
    pub radius_px: (f32, f32),
    /// Number of people walking through the scene.
    pub walkers: u32,
    /// Walking speed, photo pixels per second (0: they stand still).
    pub walker_speed_px_s: f32,
    /// Standard deviation of the sensor noise, grey levels.
    pub noise_sigma: f32,
    /// The largest pan angle (either side) the photo must cover, degrees.
    pub max_pan_deg: f64,
    /// Seeds the drops, mud and walkers (sensor noise is seeded per frame).
    pub seed: u64,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            photo: Photo::China,
            width: 640,
            height: 480,
            focal_px: 560.0,
            k1: -0.06,
            shading: true,
            drops: 6,
            mud: 4,
            radius_px: (6.0, 20.0),
            walkers: 1,
            walker_speed_px_s: 60.0,
            noise_sigma: 1.5,
            max_pan_deg: 8.0,
            seed: 1,
        }
    }
}

/// Why a scene cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SceneError {
    /// Width and height asked for, pixels.
    #[error("frame size {0}x{1} is not supported: use 64x48 to 4096x4096")]
    BadSize(u32, u32),
    /// Focal length asked for, pixels (valid: above 1, up to 1e5).
    #[error("focal length must be above 1 and at most 100000 pixels, got {0}")]
    BadFocal(f64),
    /// k1 asked for: not finite, beyond ±10, or folding the frame corners.
    #[error(
        "k1 = {0} is not a usable distortion for this frame (must be finite and keep the frame corners on the monotonic part of the lens curve)"
    )]
    BadK1(f64),
    /// Max pan asked for, degrees (valid: 0..=60).
    #[error("max pan must be a finite number of degrees from 0 to 60, got {0}")]
    BadPan(f64),
    /// The photo is too narrow for the asked pan at this focal length.
    #[error(
        "photo {photo} cannot cover a pan of ±{asked_deg}° at focal {focal_px} px: it covers at most ±{limit_deg:.1}°; ask for a smaller max pan or a longer focal length"
    )]
    PanBeyondPhoto {
        /// The photo asked for.
        photo: Photo,
        /// [`SceneConfig::max_pan_deg`], degrees.
        asked_deg: f64,
        /// Largest pan the photo covers, degrees.
        limit_deg: f64,
        /// [`SceneConfig::focal_px`], pixels.
        focal_px: f64,
    },
    /// Radius range asked for, pixels (valid: 1 <= min <= max <= 200).
    #[error("radius range must be positive and ordered, from 1 to 200 px, got {0}..{1}")]
    BadRadius(f32, f32),
    /// More than 200 drops, 200 mud blobs or 16 walkers.
    #[error("too many blobs or walkers: at most 200 drops, 200 mud blobs and 16 walkers")]
    TooMany,
    /// Setting name, its maximum, and the value asked for.
    #[error("{0} must be a finite number from 0 to {1}, got {2}")]
    BadValue(&'static str, f32, f32),
    /// The photo and the decoder's message (a build defect, not user input).
    #[error("cannot decode the embedded photo {0}: {1}")]
    Photo(Photo, String),
}

/// Everything the simulator knows about a frame.
#[derive(Debug, Clone)]
pub struct Truth {
    /// The ideal frame: no distortion, shading, sensor noise, drops or mud;
    /// walkers in place; the frame's brightness gain applied.
    pub clean: RgbImage,
    /// 255 where adherent noise (drop or mud) is, ideal pixels. The same for
    /// every frame of a scene.
    pub noise: GrayImage,
    /// 255 where a walker is, ideal pixels.
    pub moving: GrayImage,
    /// The physical pan angle the frame was rendered at, degrees.
    pub pan_deg: f64,
}

/// A rendered frame and its truth.
#[derive(Debug, Clone)]
pub struct SimFrame {
    /// What the camera delivers: distorted, shaded, noisy, drops and mud on it.
    pub image: RgbImage,
    /// The ground truth of that frame.
    pub truth: Truth,
}

/// Kind of an adherent-noise blob.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlobKind {
    /// A water drop: refracts the scene behind it.
    Drop,
    /// A mud blob: nearly opaque (alpha up to 0.97).
    Mud,
}

/// Where an adherent-noise blob is, for tests and tools: centre in ideal
/// pixel coordinates (x right, y down, from the top-left pixel) and radius.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blob {
    /// Drop or mud.
    pub kind: BlobKind,
    /// Centre, ideal pixels from the left.
    pub x: f64,
    /// Centre, ideal pixels from the top.
    pub y: f64,
    /// Ideal pixels.
    pub radius: f64,
}

/// A pan-tilt camera and the world it looks at. Immutable once built, so one
/// scene may be shared (`Arc<Scene>`) by several cameras and threads.
#[derive(Clone)]
pub struct Scene {
    cfg: SceneConfig,
    /// RGB plus a pad byte: a quarter of the memory of floats, which keeps
    /// the photo in cache.
    photo: Vec<[u8; 4]>,
    photo_w: usize,
    photo_h: usize,
    photo_cx: f64,
    photo_cy: f64,
    /// The virtual focal length of the photo, photo pixels.
    photo_focal: f64,
    /// Per observed pixel: the ideal (undistorted) point it sees.
    lut_u: Vec<f32>,
    lut_v: Vec<f32>,
    /// Per observed pixel: cos⁴ shading factor (1 without shading).
    lut_shade: Vec<f32>,
    /// Adherent-noise layers on observed pixels, in compositing order.
    layers: Vec<Layer>,
    noise_mask: GrayImage,
    blobs: Vec<Blob>,
    walkers: Vec<Walker>,
}

impl fmt::Debug for Scene {
    // The tables are megabytes: show what identifies the scene.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Scene")
            .field("cfg", &self.cfg)
            .field("photo_size", &(self.photo_w, self.photo_h))
            .field("photo_focal", &self.photo_focal)
            .field("blobs", &self.blobs)
            .field("walkers", &self.walkers.len())
            .finish_non_exhaustive()
    }
}

#[derive(Debug, Clone, Copy)]
struct Layer {
    pixel: u32,
    alpha: f32,
    kind: LayerKind,
}

#[derive(Debug, Clone, Copy)]
enum LayerKind {
    Mud([f32; 3]),
    /// A drop shows the scene around ideal point (u, v), blurred by `spread`,
    /// attenuated toward its rim, plus a specular highlight.
    Drop {
        u: f32,
        v: f32,
        spread: f32,
        attenuation: f32,
        highlight: f32,
    },
}

/// Blob geometry in ideal pixel coordinates (from the principal point).
#[derive(Debug, Clone)]
enum Shape {
    Drop(DropShape),
    Mud(MudShape),
}

#[derive(Debug, Clone)]
struct DropShape {
    cu: f64,
    cv: f64,
    /// Semi-axes along the drop's own axes.
    a: f64,
    b: f64,
    cos_t: f64,
    sin_t: f64,
    /// Minification of the refracted view.
    k: f64,
}

#[derive(Debug, Clone)]
struct MudShape {
    cu: f64,
    cv: f64,
    r: f64,
    /// (harmonic, amplitude, phase) of the edge's radius modulation.
    harmonics: [(f64, f64, f64); 4],
    colour: [f32; 3],
    texture_seed: u64,
}

const DROP_EDGE_PX: f64 = 1.2;
const MUD_EDGE_PX: f64 = 1.5;

impl Shape {
    fn bounds(&self) -> (f64, f64, f64) {
        match self {
            Shape::Drop(d) => (d.cu, d.cv, d.a.max(d.b) + DROP_EDGE_PX + 1.0),
            Shape::Mud(m) => {
                let amp: f64 = m.harmonics.iter().map(|h| h.1).sum();
                (m.cu, m.cv, m.r * (1.0 + amp) + MUD_EDGE_PX + 1.0)
            }
        }
    }

    /// Opacity and layer at ideal point (u, v); `None` outside.
    fn layer_at(&self, u: f64, v: f64) -> Option<(f32, LayerKind)> {
        match self {
            Shape::Drop(d) => {
                let (du, dv) = (u - d.cu, v - d.cv);
                // Into the drop's frame, normalised by the semi-axes.
                let qx = (du * d.cos_t + dv * d.sin_t) / d.a;
                let qy = (-du * d.sin_t + dv * d.cos_t) / d.b;
                let rho = (qx * qx + qy * qy).sqrt();
                let scale = d.a.min(d.b);
                let alpha = ((1.0 - rho) * scale / DROP_EDGE_PX + 0.5).clamp(0.0, 1.0);
                if alpha <= 0.0 {
                    return None;
                }
                // Refraction: an inverted, minified view of the scene around
                // the drop, stronger toward the edge (a lens, not a mirror).
                let bend = d.k * (1.0 + 0.35 * rho * rho);
                let su = d.cu - bend * du;
                let sv = d.cv - bend * dv;
                let rim = smoothstep(0.55, 1.0, rho);
                let attenuation = 0.92 - 0.5 * rim;
                let (hx, hy) = (qx + 0.35, qy + 0.4);
                let highlight = (1.0 - (hx * hx + hy * hy).sqrt() / 0.22).clamp(0.0, 1.0);
                Some((
                    alpha as f32,
                    LayerKind::Drop {
                        u: su as f32,
                        v: sv as f32,
                        spread: (1.5 * d.k + 2.0) as f32,
                        attenuation: attenuation as f32,
                        highlight: (highlight * highlight) as f32,
                    },
                ))
            }
            Shape::Mud(m) => {
                let (du, dv) = (u - m.cu, v - m.cv);
                let dist = (du * du + dv * dv).sqrt();
                let ang = dv.atan2(du);
                let edge = m.r
                    * (1.0
                        + m.harmonics
                            .iter()
                            .map(|&(n, amp, ph)| amp * (n * ang + ph).cos())
                            .sum::<f64>());
                let alpha = ((edge - dist) / MUD_EDGE_PX + 0.5).clamp(0.0, 1.0);
                if alpha <= 0.0 {
                    return None;
                }
                // Texture: blotches at two scales plus fine grain, a little
                // darker toward the middle where the mud is thicker.
                let seed = m.texture_seed;
                let blotch = value_noise(seed, du, dv, 5.0) - 0.5;
                let detail = value_noise(seed ^ 0x5555, du, dv, 1.8) - 0.5;
                let grain = hash_unit(seed ^ 0xaaaa, u.round() as i64, v.round() as i64) - 0.5;
                let core = 1.0 - 0.15 * (1.0 - (dist / edge.max(1e-6)).min(1.0));
                let f = ((1.0 + 0.35 * blotch + 0.2 * detail + 0.1 * grain) * core) as f32;
                let c = [m.colour[0] * f, m.colour[1] * f, m.colour[2] * f];
                Some(((alpha * 0.97) as f32, LayerKind::Mud(c)))
            }
        }
    }

    fn blob(&self, cx: f64, cy: f64) -> Blob {
        match self {
            Shape::Drop(d) => Blob {
                kind: BlobKind::Drop,
                x: d.cu + cx,
                y: d.cv + cy,
                radius: d.a.max(d.b),
            },
            Shape::Mud(m) => Blob {
                kind: BlobKind::Mud,
                x: m.cu + cx,
                y: m.cv + cy,
                radius: m.r,
            },
        }
    }
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Smooth noise in [0, 1): [`hash_unit`] on a lattice of `cell` pixels,
/// interpolated with a smoothstep.
fn value_noise(seed: u64, x: f64, y: f64, cell: f64) -> f64 {
    let (gx, gy) = (x / cell, y / cell);
    let (x0, y0) = (gx.floor(), gy.floor());
    let (fx, fy) = (smoothstep(0.0, 1.0, gx - x0), smoothstep(0.0, 1.0, gy - y0));
    let (x0, y0) = (x0 as i64, y0 as i64);
    let h = |dx, dy| hash_unit(seed, x0 + dx, y0 + dy);
    let top = h(0, 0) + (h(1, 0) - h(0, 0)) * fx;
    let bottom = h(0, 1) + (h(1, 1) - h(0, 1)) * fx;
    top + (bottom - top) * fy
}

/// A deterministic value in [0, 1) for an integer lattice point.
fn hash_unit(seed: u64, x: i64, y: i64) -> f64 {
    let h = super::rng::mix64(
        seed ^ (x as u64).wrapping_mul(0x9e37_79b9) ^ (y as u64).wrapping_mul(0x85eb_ca6b) << 20,
    );
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// A scripted walker path (see [`Scene::with_walker_paths`]), in ideal
/// camera pixels at pan 0 from the principal point, near the frame centre
/// (the photo's perspective stretches it slightly toward the edges).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WalkerPath {
    /// The body's axis at time 0.
    pub x_px: f64,
    /// Where the feet are (down positive).
    pub feet_px: f64,
    /// Feet to head, pixels.
    pub height_px: f64,
    /// Walking velocity, pixels per second (positive: to the right).
    pub velocity_px_s: f64,
}

/// A person walking on the photo plane. Lengths in photo pixels.
#[derive(Debug, Clone)]
struct Walker {
    /// Horizontal position at time 0, from the photo centre.
    x0: f64,
    /// Feet height, from the photo centre (down positive).
    feet_y: f64,
    height: f64,
    /// +1 walks right, -1 left (at time 0).
    dir: f64,
    speed: f64,
    /// Walks back and forth within ±range.
    range: f64,
    shirt: [f32; 3],
    trousers: [f32; 3],
    skin: [f32; 3],
    hair: [f32; 3],
    stripe_period: f64,
    /// Gait phase at time 0, radians.
    phase: f64,
}

/// A walker at an instant.
#[derive(Debug, Clone, Copy)]
struct Pose {
    x: f64,
    top: f64,
    height: f64,
    facing: f64,
    swing: f64,
    w: usize,
    /// Bounding box in photo pixels from the photo centre: x0, x1, y0, y1.
    bbox: [f64; 4],
}

impl Walker {
    fn pose(&self, index: usize, t: f64) -> Pose {
        // Back and forth along [-range, range]: fold the straight path.
        let period = 4.0 * self.range;
        let travelled = self.dir * self.speed * t;
        let s = (self.x0 + self.range + travelled).rem_euclid(period);
        let (x, facing) = if s <= 2.0 * self.range {
            (s - self.range, self.dir)
        } else {
            (3.0 * self.range - s, -self.dir)
        };
        let stride = 0.75 * self.height;
        let swing = (2.0 * PI * (self.speed * t).abs() / stride + self.phase).sin();
        let (top, h) = (self.feet_y - self.height, self.height);
        let bbox = [x - 0.31 * h, x + 0.31 * h, top - 0.03 * h, top + 1.03 * h];
        Pose {
            x,
            top,
            height: h,
            facing,
            swing,
            w: index,
            bbox,
        }
    }
}

/// Distance from p to the segment a–b.
fn segment_distance(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (abx, aby) = (b.0 - a.0, b.1 - a.1);
    let (apx, apy) = (p.0 - a.0, p.1 - a.1);
    let len2 = abx * abx + aby * aby;
    let t = if len2 > 0.0 {
        ((apx * abx + apy * aby) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (dx, dy) = (apx - t * abx, apy - t * aby);
    (dx * dx + dy * dy).sqrt()
}

fn scale3(c: [f32; 3], f: f64) -> [f32; 3] {
    let f = f as f32;
    [c[0] * f, c[1] * f, c[2] * f]
}

impl Walker {
    /// Colour and coverage of the walker at photo point (px, py) (from the
    /// photo centre), or `None` where it is not.
    fn shade(&self, pose: &Pose, px: f64, py: f64) -> Option<([f32; 3], f32)> {
        let h = pose.height;
        let x = (px - pose.x) / h * pose.facing; // +x: the way they face
        let y = (py - pose.top) / h;
        if !(-0.3..=0.3).contains(&x) || !(-0.02..=1.02).contains(&y) {
            return None;
        }
        let aa = 1.0 / h; // one photo pixel, in body units
        let coverage = |d: f64| ((0.5 - d / aa).clamp(0.0, 1.0)) as f32;
        let sw = pose.swing;
        // Parts front to back: near arm, head, torso, near leg, far leg, far arm.
        let near_arm = segment_distance((x, y), (0.02, 0.2), (0.02 + 0.12 * sw, 0.5)) - 0.03;
        let far_arm = segment_distance((x, y), (-0.02, 0.2), (-0.02 - 0.12 * sw, 0.5)) - 0.028;
        let head = ((x - 0.01) * (x - 0.01) + (y - 0.075) * (y - 0.075)).sqrt() - 0.062;
        let torso = segment_distance((x, y), (0.0, 0.21), (0.0, 0.45)) - 0.1;
        let near_leg = segment_distance((x, y), (0.03, 0.53), (0.03 + 0.16 * sw, 0.97)) - 0.038;
        let far_leg = segment_distance((x, y), (-0.03, 0.53), (-0.03 - 0.16 * sw, 0.97)) - 0.036;
        let parts = [
            (near_arm, 0u8),
            (head, 1),
            (torso, 2),
            (near_leg, 3),
            (far_leg, 4),
            (far_arm, 5),
        ];
        let mut total = 0.0f32;
        let mut colour = [0.0f32; 3];
        for (d, part) in parts {
            let a = coverage(d);
            if a <= 0.0 {
                continue;
            }
            let c = self.part_colour(part, x, y, pose);
            // Front-to-back "under" compositing.
            let w = a * (1.0 - total);
            for k in 0..3 {
                colour[k] += w * c[k];
            }
            total += w;
            if total >= 0.999 {
                break;
            }
        }
        if total <= 0.0 {
            return None;
        }
        Some((
            [colour[0] / total, colour[1] / total, colour[2] / total],
            total,
        ))
    }

    fn part_colour(&self, part: u8, x: f64, y: f64, pose: &Pose) -> [f32; 3] {
        // Light from the upper left: a cylinder's shading across each part.
        let across = |centre: f64, half: f64| {
            let s = ((x - centre) / half).clamp(-1.0, 1.0);
            0.78 + 0.22 * (1.0 - s * s).sqrt() - 0.1 * s
        };
        match part {
            0 | 5 => {
                let c = if y > 0.46 {
                    self.skin
                } else {
                    scale3(self.shirt, 0.85)
                };
                let depth = if part == 5 { 0.7 } else { 1.0 };
                scale3(c, depth * across(0.02 * pose.facing.signum(), 0.05))
            }
            1 => {
                if y < 0.045 || (x < -0.025 && y < 0.09) {
                    self.hair
                } else {
                    scale3(self.skin, across(0.01, 0.06))
                }
            }
            2 => {
                let stripe = if ((y / self.stripe_period).floor() as i64) % 2 == 0 {
                    1.0
                } else {
                    0.72
                };
                let belt = if (0.49..0.52).contains(&y) { 0.35 } else { 1.0 };
                scale3(
                    self.shirt,
                    stripe * belt * across(0.0, 0.11) * (1.05 - 0.25 * y),
                )
            }
            _ => {
                let depth = if part == 4 { 0.75 } else { 1.0 };
                let shoe = y > 0.93;
                let c = if shoe {
                    [35.0, 30.0, 28.0]
                } else {
                    self.trousers
                };
                // A seam and a knee crease give the legs texture.
                let crease = if (0.72..0.74).contains(&y) { 0.8 } else { 1.0 };
                scale3(c, depth * crease * (0.85 + 0.15 * (1.0 - y)))
            }
        }
        .map(|v| v.min(255.0))
    }
}

const SHIRTS: [[f32; 3]; 6] = [
    [210.0, 35.0, 40.0],
    [40.0, 80.0, 215.0],
    [235.0, 200.0, 30.0],
    [200.0, 40.0, 190.0],
    [30.0, 190.0, 200.0],
    [250.0, 120.0, 20.0],
];
const TROUSERS: [[f32; 3]; 4] = [
    [30.0, 35.0, 80.0],
    [25.0, 25.0, 28.0],
    [150.0, 125.0, 80.0],
    [90.0, 20.0, 30.0],
];
const SKINS: [[f32; 3]; 4] = [
    [225.0, 180.0, 150.0],
    [190.0, 140.0, 100.0],
    [140.0, 95.0, 65.0],
    [95.0, 65.0, 45.0],
];
const HAIRS: [[f32; 3]; 3] = [
    [30.0, 22.0, 15.0],
    [110.0, 70.0, 35.0],
    [200.0, 170.0, 110.0],
];

/// Mean colour of the photo rows from `top` (photo pixels from the top) over
/// `height` rows.
fn band_mean(photo: &[[u8; 4]], w: usize, h: usize, top: f64, height: f64) -> [f32; 3] {
    let y0 = (top.max(0.0) as usize).min(h - 1);
    let y1 = ((top + height).max(0.0) as usize).clamp(y0 + 1, h);
    let mut sum = [0.0f64; 3];
    for p in &photo[y0 * w..y1 * w] {
        for k in 0..3 {
            sum[k] += p[k] as f64;
        }
    }
    let n = ((y1 - y0) * w) as f64;
    [
        (sum[0] / n) as f32,
        (sum[1] / n) as f32,
        (sum[2] / n) as f32,
    ]
}

fn colour_distance(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (0..3).map(|k| (a[k] - b[k]) * (a[k] - b[k])).sum()
}

fn pick<T: Copy>(rng: &mut Rng, items: &[T]) -> T {
    items[(rng.next_u64() % items.len() as u64) as usize]
}

/// Solves r·(1 + k1·r²) = r_d for the ideal radius r (normalised), Newton
/// from r = r_d. `None` where the lens curve is not monotonic up to r.
fn undistort_radius(rd: f64, k1: f64) -> Option<f64> {
    let mut r = rd;
    for _ in 0..30 {
        let g = r * (1.0 + k1 * r * r) - rd;
        let dg = 1.0 + 3.0 * k1 * r * r;
        if dg <= 1e-6 {
            return None;
        }
        let step = g / dg;
        r -= step;
        if step.abs() < 1e-13 {
            break;
        }
    }
    let dg = 1.0 + 3.0 * k1 * r * r;
    ((r * (1.0 + k1 * r * r) - rd).abs() < 1e-9 && dg > 1e-6 && r >= 0.0).then_some(r)
}

/// Adds a blob's layers on observed pixels (through the lens table `lut`)
/// and its truth on ideal pixels to `mask`.
fn rasterise(shape: &Shape, lut: (&[f32], &[f32]), layers: &mut Vec<Layer>, mask: &mut GrayImage) {
    let (w, h) = (mask.width() as usize, mask.height() as usize);
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let (bu, bv, br) = shape.bounds();
    for j in 0..h {
        for i in 0..w {
            let idx = j * w + i;
            let (u, v) = (lut.0[idx] as f64, lut.1[idx] as f64);
            if (u - bu).abs() <= br && (v - bv).abs() <= br {
                if let Some((alpha, kind)) = shape.layer_at(u, v) {
                    layers.push(Layer {
                        pixel: idx as u32,
                        alpha,
                        kind,
                    });
                }
            }
            let (iu, iv) = (i as f64 - cx, j as f64 - cy);
            if (iu - bu).abs() <= br
                && (iv - bv).abs() <= br
                && shape.layer_at(iu, iv).is_some_and(|(a, _)| a >= 0.5)
            {
                mask.put_pixel(i as u32, j as u32, image::Luma([255]));
            }
        }
    }
}

/// The largest |X/Z| and |Y/Z| seen by ideal points within ±u_max, ±v_max
/// over pans within ±pan (radians).
fn ray_extent(u_max: f64, v_max: f64, f: f64, pan: f64) -> Option<(f64, f64)> {
    let half = (u_max / f).atan();
    let worst = half + pan;
    if worst >= PI / 2.0 - 1e-3 {
        return None;
    }
    let x = worst.tan();
    let y = v_max / ((u_max * u_max + f * f).sqrt() * worst.cos());
    Some((x, y))
}

impl SceneConfig {
    /// Checks the values that need no photo decoding.
    pub fn validate(&self) -> Result<(), SceneError> {
        let c = self;
        if !(64..=4096).contains(&c.width) || !(48..=4096).contains(&c.height) {
            return Err(SceneError::BadSize(c.width, c.height));
        }
        if !c.focal_px.is_finite() || c.focal_px <= 1.0 || c.focal_px > 1e5 {
            return Err(SceneError::BadFocal(c.focal_px));
        }
        if !c.k1.is_finite() || c.k1.abs() > 10.0 {
            return Err(SceneError::BadK1(c.k1));
        }
        if !c.max_pan_deg.is_finite() || !(0.0..=60.0).contains(&c.max_pan_deg) {
            return Err(SceneError::BadPan(c.max_pan_deg));
        }
        let (r0, r1) = c.radius_px;
        if !(r0.is_finite() && r1.is_finite() && r0 >= 1.0 && r1 >= r0 && r1 <= 200.0) {
            return Err(SceneError::BadRadius(r0, r1));
        }
        if c.drops > 200 || c.mud > 200 || c.walkers > 16 {
            return Err(SceneError::TooMany);
        }
        if !(c.noise_sigma.is_finite() && (0.0..=64.0).contains(&c.noise_sigma)) {
            return Err(SceneError::BadValue("noise_sigma", 64.0, c.noise_sigma));
        }
        if !(c.walker_speed_px_s.is_finite() && (0.0..=10_000.0).contains(&c.walker_speed_px_s)) {
            return Err(SceneError::BadValue(
                "walker_speed_px_s",
                10_000.0,
                c.walker_speed_px_s,
            ));
        }
        Ok(())
    }
}

impl Scene {
    /// Builds the scene: decodes the photo, fits it to the pan range, and
    /// precomputes the lens table and the drop and mud layers.
    pub fn new(cfg: SceneConfig) -> Result<Scene, SceneError> {
        Scene::build(cfg, None)
    }

    /// Like [`Scene::new`] but looking at `photo` instead of an embedded one
    /// (`cfg.photo` is then only a label). For tests with synthetic targets.
    pub fn with_photo(cfg: SceneConfig, photo: RgbImage) -> Result<Scene, SceneError> {
        if photo.width() < 16 || photo.height() < 16 {
            return Err(SceneError::Photo(
                cfg.photo,
                format!("{}x{} is too small", photo.width(), photo.height()),
            ));
        }
        Scene::build(cfg, Some(photo))
    }

    fn build(cfg: SceneConfig, custom: Option<RgbImage>) -> Result<Scene, SceneError> {
        cfg.validate()?;
        let (w, h) = (cfg.width as usize, cfg.height as usize);
        let f = cfg.focal_px;
        let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);

        // Lens table: observed pixel -> ideal point, and cos⁴ at the observed pixel.
        let mut lut_u = Vec::with_capacity(w * h);
        let mut lut_v = Vec::with_capacity(w * h);
        let mut lut_shade = Vec::with_capacity(w * h);
        let (mut u_max, mut v_max) = (cx, cy);
        for j in 0..h {
            for i in 0..w {
                let (ud, vd) = (i as f64 - cx, j as f64 - cy);
                let (xd, yd) = (ud / f, vd / f);
                let rd = (xd * xd + yd * yd).sqrt();
                let scale = if rd > 0.0 && cfg.k1 != 0.0 {
                    undistort_radius(rd, cfg.k1).ok_or(SceneError::BadK1(cfg.k1))? / rd
                } else {
                    1.0
                };
                let (u, v) = (ud * scale, vd * scale);
                u_max = u_max.max(u.abs());
                v_max = v_max.max(v.abs());
                lut_u.push(u as f32);
                lut_v.push(v as f32);
                let cos2 = 1.0 / (1.0 + rd * rd);
                lut_shade.push(if cfg.shading {
                    (cos2 * cos2) as f32
                } else {
                    1.0
                });
            }
        }

        // Fit the photo: the largest virtual focal that still covers every ray.
        let (pw0, ph0) = custom.as_ref().map_or(cfg.photo.size(), |p| p.dimensions());
        let pan = cfg.max_pan_deg.to_radians();
        let fit = |pw: f64, ph: f64| -> Option<f64> {
            let (ex, ey) = ray_extent(u_max, v_max, f, pan)?;
            // Keep one photo pixel for bilinear interpolation at the border.
            Some((((pw - 1.0) / 2.0 - 1.0) / ex).min(((ph - 1.0) / 2.0 - 1.0) / ey))
        };
        let limit_deg = || {
            // Largest pan the photo covers without upsampling by more than MAX_UPSAMPLE.
            let (mut lo, mut hi) = (0.0f64, 80.0f64);
            for _ in 0..50 {
                let mid = 0.5 * (lo + hi);
                let ok = ray_extent(u_max, v_max, f, mid.to_radians()).is_some_and(|(ex, ey)| {
                    let fp = (((pw0 as f64 - 1.0) / 2.0 - 1.0) / ex)
                        .min(((ph0 as f64 - 1.0) / 2.0 - 1.0) / ey);
                    fp >= f / MAX_UPSAMPLE
                });
                if ok { lo = mid } else { hi = mid }
            }
            lo
        };
        let beyond = || SceneError::PanBeyondPhoto {
            photo: cfg.photo,
            asked_deg: cfg.max_pan_deg,
            limit_deg: limit_deg(),
            focal_px: f,
        };
        let fp0 = fit(pw0 as f64, ph0 as f64).ok_or_else(beyond)?;
        if fp0 < f / MAX_UPSAMPLE {
            return Err(beyond());
        }
        let decoded = match custom {
            Some(p) => p,
            None => image::load_from_memory_with_format(cfg.photo.jpeg(), image::ImageFormat::Jpeg)
                .map_err(|e| SceneError::Photo(cfg.photo, e.to_string()))?
                .to_rgb8(),
        };
        // A photo much larger than needed would alias when minified by
        // bilinear sampling: shrink it so one photo pixel is about one camera pixel.
        let decoded = if fp0 > f * 1.05 {
            let s = f / fp0;
            let nw = ((pw0 as f64 * s).round() as u32).max(8);
            let nh = ((ph0 as f64 * s).round() as u32).max(8);
            image::imageops::resize(&decoded, nw, nh, image::imageops::FilterType::Triangle)
        } else {
            decoded
        };
        let (pw, ph) = (decoded.width() as usize, decoded.height() as usize);
        let photo_focal = fit(pw as f64, ph as f64).ok_or_else(beyond)?;
        let photo: Vec<[u8; 4]> = decoded.pixels().map(|p| [p[0], p[1], p[2], 0]).collect();

        // Adherent noise, in ideal coordinates from the principal point.
        let mut rng = Rng::new(derive_seed(cfg.seed, 1));
        let mut shapes = Vec::new();
        let (r0, r1) = (cfg.radius_px.0 as f64, cfg.radius_px.1 as f64);
        let place = |rng: &mut Rng, r: f64| {
            // Keep the blob inside the frame.
            let mx = (cx - r - 2.0).max(0.0);
            let my = (cy - r - 2.0).max(0.0);
            (rng.range(-mx, mx), rng.range(-my, my))
        };
        for _ in 0..cfg.drops {
            let r = rng.range(r0, r1);
            let (cu, cv) = place(&mut rng, r);
            let ecc = rng.range(0.85, 1.0);
            let t = rng.range(0.0, PI);
            shapes.push(Shape::Drop(DropShape {
                cu,
                cv,
                a: r,
                b: r * ecc,
                cos_t: t.cos(),
                sin_t: t.sin(),
                k: rng.range(3.0, 6.0),
            }));
        }
        for _ in 0..cfg.mud {
            let r = rng.range(r0, r1);
            let (cu, cv) = place(&mut rng, r);
            // Lobes: low harmonics make the outline lumpy, higher ones ragged.
            let mut harmonics = [(0.0, 0.0, 0.0); 4];
            for (hmc, n) in harmonics.iter_mut().zip([2.0f64, 3.0, 5.0, 8.0]) {
                *hmc = (n, rng.range(0.06, 0.18) * 2.0 / n, rng.range(0.0, 2.0 * PI));
            }
            let brown = rng.next_f64();
            let level = rng.range(55.0, 115.0) as f32;
            // Between brown and grey.
            let colour = [
                level * (1.0 + 0.25 * brown as f32),
                level * (1.0 + 0.02 * brown as f32),
                level * (1.0 - 0.3 * brown as f32),
            ];
            shapes.push(Shape::Mud(MudShape {
                cu,
                cv,
                r,
                harmonics,
                colour,
                texture_seed: rng.next_u64(),
            }));
        }

        // Layers on observed pixels (through the lens table) and the truth mask
        // on ideal pixels.
        let mut layers = Vec::new();
        let mut noise_mask = GrayImage::new(cfg.width, cfg.height);
        for shape in &shapes {
            rasterise(shape, (&lut_u, &lut_v), &mut layers, &mut noise_mask);
        }
        let blobs = shapes.iter().map(|s| s.blob(cx, cy)).collect();

        // Walkers, in photo pixels from the photo centre.
        let mut rng = Rng::new(derive_seed(cfg.seed, 2));
        let to_photo = photo_focal / f;
        let half_view = cx * to_photo;
        let walkers = (0..cfg.walkers)
            .map(|n| {
                let height = rng.range(75.0, 105.0) * (h as f64 / 480.0) * to_photo;
                let feet = rng.range(0.28, 0.45) * h as f64 * to_photo;
                let range = 0.8 * half_view;
                // Shirts that stand out from the band of photo they walk
                // across: the farthest colours from its mean, in turn.
                let band_mean = band_mean(
                    &photo,
                    pw,
                    ph,
                    (ph as f64 - 1.0) / 2.0 + feet - height,
                    height,
                );
                let mut shirts = SHIRTS;
                shirts.sort_by(|a, b| {
                    colour_distance(b, &band_mean).total_cmp(&colour_distance(a, &band_mean))
                });
                let _ = rng.next_u64(); // keeps the stream of the other draws
                Walker {
                    x0: rng.range(-0.6, 0.6) * range,
                    feet_y: feet,
                    height,
                    dir: if rng.next_f64() < 0.5 { -1.0 } else { 1.0 },
                    speed: cfg.walker_speed_px_s as f64 * rng.range(0.85, 1.15),
                    range,
                    shirt: shirts[n as usize % 3],
                    trousers: pick(&mut rng, &TROUSERS),
                    skin: pick(&mut rng, &SKINS),
                    hair: pick(&mut rng, &HAIRS),
                    stripe_period: rng.range(0.035, 0.06),
                    phase: rng.range(0.0, 2.0 * PI),
                }
            })
            .collect();

        Ok(Scene {
            photo,
            photo_w: pw,
            photo_h: ph,
            photo_cx: (pw as f64 - 1.0) / 2.0,
            photo_cy: (ph as f64 - 1.0) / 2.0,
            photo_focal,
            lut_u,
            lut_v,
            lut_shade,
            layers,
            noise_mask,
            blobs,
            walkers,
            cfg,
        })
    }

    /// The configuration the scene was built from.
    pub fn config(&self) -> &SceneConfig {
        &self.cfg
    }

    /// This scene with one more water drop on the glass, centred at ideal
    /// pixel (x, y) (from the top-left pixel), of `radius` pixels: a drop
    /// that lands. Its refraction strength comes from `seed`.
    pub fn with_extra_drop(&self, x: f64, y: f64, radius: f64, seed: u64) -> Scene {
        let mut scene = self.clone();
        let (w, h) = (self.cfg.width as f64, self.cfg.height as f64);
        let (cx, cy) = ((w - 1.0) / 2.0, (h - 1.0) / 2.0);
        let mut rng = Rng::new(seed);
        let radius = if radius.is_finite() {
            radius.clamp(1.0, 200.0)
        } else {
            8.0
        };
        let shape = Shape::Drop(DropShape {
            cu: x - cx,
            cv: y - cy,
            a: radius,
            b: radius * rng.range(0.85, 1.0),
            cos_t: 1.0,
            sin_t: 0.0,
            k: rng.range(3.0, 6.0),
        });
        rasterise(
            &shape,
            (&scene.lut_u, &scene.lut_v),
            &mut scene.layers,
            &mut scene.noise_mask,
        );
        scene.blobs.push(shape.blob(cx, cy));
        scene
    }

    /// This scene with clearer water: each drop's darkening and highlight
    /// scaled by `strength` (1: as built, 0: only the refraction is left), so
    /// that drops on a dark texture are barely visible.
    pub fn with_drop_strength(mut self, strength: f32) -> Scene {
        let s = if strength.is_finite() {
            strength.clamp(0.0, 1.0)
        } else {
            1.0
        };
        for layer in &mut self.layers {
            if let LayerKind::Drop {
                attenuation,
                highlight,
                ..
            } = &mut layer.kind
            {
                *attenuation = 1.0 - (1.0 - *attenuation) * s;
                *highlight *= s;
            }
        }
        self
    }

    /// This scene with its walkers on scripted paths instead of their seeded
    /// ones: walker n follows `paths[n]` (colours stay as seeded). Walkers
    /// beyond `paths` keep their paths; paths beyond the walkers are ignored.
    pub fn with_walker_paths(mut self, paths: &[WalkerPath]) -> Scene {
        let to_photo = self.photo_focal / self.cfg.focal_px;
        for (walker, path) in self.walkers.iter_mut().zip(paths) {
            walker.x0 = path.x_px * to_photo;
            walker.feet_y = path.feet_px * to_photo;
            walker.height = path.height_px.clamp(4.0, 4.0 * self.cfg.height as f64) * to_photo;
            walker.dir = if path.velocity_px_s < 0.0 { -1.0 } else { 1.0 };
            walker.speed = path.velocity_px_s.abs() * to_photo;
            // Far beyond the photo: a scripted walker does not turn back.
            walker.range = 1e6;
        }
        self
    }

    /// The photo's virtual focal length, photo pixels: a photo pixel spans
    /// `focal_px / photo_focal_px()` camera pixels near the centre.
    pub fn photo_focal_px(&self) -> f64 {
        self.photo_focal
    }

    /// The drops and mud blobs, in ideal pixel coordinates.
    pub fn blobs(&self) -> &[Blob] {
        &self.blobs
    }

    /// The adherent-noise truth mask (the same in every frame).
    pub fn noise_mask(&self) -> &GrayImage {
        &self.noise_mask
    }

    /// Bilinear sample of the photo at photo pixel (x, y) from the photo
    /// centre, clamped to its border.
    #[inline]
    fn sample_photo(&self, x: f32, y: f32) -> [f32; 3] {
        // max/min (not clamp) so that NaN lands on the border instead of panicking.
        let x = (x + self.photo_cx as f32)
            .max(0.0)
            .min(self.photo_w as f32 - 1.001);
        let y = (y + self.photo_cy as f32)
            .max(0.0)
            .min(self.photo_h as f32 - 1.001);
        let (x0, y0) = (x as usize, y as usize);
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let i = y0 * self.photo_w + x0;
        let rows = &self.photo[i..i + self.photo_w + 2];
        let (a, b) = (rows[0], rows[1]);
        let (c, d) = (rows[self.photo_w], rows[self.photo_w + 1]);
        let mut out = [0.0; 3];
        for k in 0..3 {
            let (a, b, c, d) = (a[k] as f32, b[k] as f32, c[k] as f32, d[k] as f32);
            let top = a + (b - a) * fx;
            let bottom = c + (d - c) * fx;
            out[k] = top + (bottom - top) * fy;
        }
        out
    }

    /// The photo point (from its centre) the ideal point (u, v) sees at pan
    /// (cos φ, sin φ).
    #[inline]
    fn project(&self, u: f64, v: f64, cos: f64, sin: f64) -> (f32, f32) {
        let f = self.cfg.focal_px;
        let x = u * cos - f * sin;
        // A ray behind the photo plane only happens far beyond the pan range;
        // clamping keeps it finite and the sample on the photo's border.
        let z = (u * sin + f * cos).max(1e-3);
        let k = self.photo_focal / z;
        ((x * k) as f32, (v * k) as f32)
    }

    /// Scene colour (photo and walkers, before gain) at photo point (px, py)
    /// from the photo centre, and the walker coverage there.
    #[inline(always)]
    fn scene_at(&self, px: f32, py: f32, poses: &[Pose]) -> ([f32; 3], f32) {
        self.scene_at_each(px, py, poses, |_, _| ())
    }

    /// [`Scene::scene_at`], telling `per_walker` each walker's coverage
    /// (walker index, coverage) where it is not zero.
    #[inline(always)]
    fn scene_at_each(
        &self,
        px: f32,
        py: f32,
        poses: &[Pose],
        mut per_walker: impl FnMut(usize, f32),
    ) -> ([f32; 3], f32) {
        let mut c = self.sample_photo(px, py);
        let mut moving = 0.0f32;
        for pose in poses {
            let (x, y) = (px as f64, py as f64);
            let b = &pose.bbox;
            if x < b[0] || x > b[1] || y < b[2] || y > b[3] {
                continue;
            }
            if let Some((wc, a)) = self.walkers[pose.w].shade(pose, x, y) {
                for k in 0..3 {
                    c[k] += (wc[k] - c[k]) * a;
                }
                moving = moving.max(a);
                per_walker(pose.w, a);
            }
        }
        (c, moving)
    }

    /// Renders the frame the camera sees at physical pan `pan_deg`, at scene
    /// time `time_s` (walker positions), with global brightness `gain`;
    /// `noise_seed` varies the sensor noise per frame. Pans beyond the
    /// configured range render the photo's border colours instead of failing.
    pub fn render(&self, pan_deg: f64, time_s: f64, gain: f32, noise_seed: u64) -> SimFrame {
        SimFrame {
            image: self.render_image(pan_deg, time_s, gain, noise_seed),
            truth: self.truth(pan_deg, time_s, gain),
        }
    }

    /// Sanitised render inputs: angle (radians), time, gain, walker poses.
    fn setup(&self, pan_deg: f64, time_s: f64, gain: f32) -> (f64, f64, f32, Vec<Pose>) {
        let pan = if pan_deg.is_finite() {
            pan_deg.to_radians()
        } else {
            0.0
        };
        let time_s = if time_s.is_finite() { time_s } else { 0.0 };
        let gain = if gain.is_finite() { gain.max(0.0) } else { 1.0 };
        let poses = self
            .walkers
            .iter()
            .enumerate()
            .map(|(n, wk)| wk.pose(n, time_s))
            .collect();
        (pan, time_s, gain, poses)
    }

    /// Only the camera's frame of [`Scene::render`] (half the work: no truth).
    pub fn render_image(&self, pan_deg: f64, time_s: f64, gain: f32, noise_seed: u64) -> RgbImage {
        let (w, h) = (self.cfg.width as usize, self.cfg.height as usize);
        let (pan, _, gain, poses) = self.setup(pan_deg, time_s, gain);
        let (sin, cos) = pan.sin_cos();

        // Scene radiance at every observed pixel.
        let mut radiance = vec![[0.0f32; 3]; w * h];
        for ((px, &u), &v) in radiance.iter_mut().zip(&self.lut_u).zip(&self.lut_v) {
            let (x, y) = self.project(u as f64, v as f64, cos, sin);
            *px = self.scene_at(x, y, &poses).0;
        }
        // Drops and mud on the glass.
        for layer in &self.layers {
            let top = match layer.kind {
                LayerKind::Mud(c) => c,
                LayerKind::Drop {
                    u,
                    v,
                    spread,
                    attenuation,
                    highlight,
                } => {
                    let (u, v, s) = (u as f64, v as f64, spread as f64);
                    let (x, y) = self.project(u, v, cos, sin);
                    let mut acc = self.scene_at(x, y, &poses).0;
                    for (du, dv) in BLUR_TAPS {
                        let (x, y) = self.project(u + du * s, v + dv * s, cos, sin);
                        let c = self.scene_at(x, y, &poses).0;
                        for k in 0..3 {
                            acc[k] += c[k];
                        }
                    }
                    let n = (BLUR_TAPS.len() + 1) as f32;
                    let mut c = [0.0; 3];
                    for k in 0..3 {
                        c[k] = acc[k] / n * attenuation + 230.0 * highlight;
                    }
                    // Water and the glass behind it tint slightly blue.
                    c[2] *= 1.04;
                    c
                }
            };
            let px = &mut radiance[layer.pixel as usize];
            for k in 0..3 {
                px[k] += (top[k] - px[k]) * layer.alpha;
            }
        }
        // Shading, sensor noise, quantisation. One 64-bit draw gives two
        // noise samples, each the sum of four 8-bit uniforms (variance
        // 4·(2¹⁶−1)/12 in byte units).
        let mut rng = Rng::new(noise_seed);
        let sigma = self.cfg.noise_sigma;
        const BYTE_SUM_SCALE: f32 = 1.0 / 147.801; // 1 / sqrt(4 * (256² − 1) / 12)
        let noise_scale = sigma * BYTE_SUM_SCALE;
        let mut image = RgbImage::new(self.cfg.width, self.cfg.height);
        let mut pending: Option<f32> = None;
        let mut noise = move || -> f32 {
            if let Some(n) = pending.take() {
                return n;
            }
            let r = rng.next_u64();
            let sum = |x: u64| {
                ((x & 0xff) + ((x >> 8) & 0xff) + ((x >> 16) & 0xff) + ((x >> 24) & 0xff)) as f32
            };
            pending = Some((sum(r >> 32) - 510.0) * noise_scale);
            (sum(r) - 510.0) * noise_scale
        };
        for ((out, px), &shade) in image
            .as_mut()
            .chunks_exact_mut(3)
            .zip(&radiance)
            .zip(&self.lut_shade)
        {
            let g = gain * shade;
            for k in 0..3 {
                let n = if sigma > 0.0 { noise() } else { 0.0 };
                out[k] = (px[k] * g + n + 0.5).max(0.0) as u8;
            }
        }

        image
    }

    /// Only the truth of [`Scene::render`].
    pub fn truth(&self, pan_deg: f64, time_s: f64, gain: f32) -> Truth {
        self.truth_impl(pan_deg, time_s, gain, None)
    }

    /// [`Scene::truth`] and one mask per walker (255 where that walker's
    /// coverage is at least 0.5, drawn whole like `moving`), in walker order.
    pub fn truth_with_people(
        &self,
        pan_deg: f64,
        time_s: f64,
        gain: f32,
    ) -> (Truth, Vec<GrayImage>) {
        let mut people = vec![GrayImage::new(self.cfg.width, self.cfg.height); self.walkers.len()];
        let truth = self.truth_impl(pan_deg, time_s, gain, Some(&mut people));
        (truth, people)
    }

    fn truth_impl(
        &self,
        pan_deg: f64,
        time_s: f64,
        gain: f32,
        mut people: Option<&mut [GrayImage]>,
    ) -> Truth {
        let (w, h) = (self.cfg.width as usize, self.cfg.height as usize);
        let (pan, _, gain, poses) = self.setup(pan_deg, time_s, gain);
        let (sin, cos) = pan.sin_cos();
        // Truth on the ideal grid. Along a column the projection's x and
        // scale do not depend on v: compute them once per column.
        let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
        let f = self.cfg.focal_px;
        let columns: Vec<(f32, f32)> = (0..w)
            .map(|i| {
                let u = i as f64 - cx;
                let z = (u * sin + f * cos).max(1e-3);
                let k = self.photo_focal / z;
                (((u * cos - f * sin) * k) as f32, k as f32)
            })
            .collect();
        let mut clean = RgbImage::new(self.cfg.width, self.cfg.height);
        let mut moving = GrayImage::new(self.cfg.width, self.cfg.height);
        for ((j, row), mrow) in clean
            .as_mut()
            .chunks_exact_mut(3 * w)
            .enumerate()
            .zip(moving.as_mut().chunks_exact_mut(w))
        {
            let v = (j as f64 - cy) as f32;
            for (i, ((out, m), &(x, k))) in row
                .chunks_exact_mut(3)
                .zip(mrow.iter_mut())
                .zip(&columns)
                .enumerate()
            {
                let (c, cover) = self.scene_at_each(x, v * k, &poses, |n, a| {
                    if let Some(people) = people.as_deref_mut()
                        && a >= 0.5
                    {
                        people[n].as_mut()[j * w + i] = 255;
                    }
                });
                for k in 0..3 {
                    out[k] = (c[k] * gain + 0.5) as u8;
                }
                if cover >= 0.5 {
                    *m = 255;
                }
            }
        }
        Truth {
            clean,
            noise: self.noise_mask.clone(),
            moving,
            pan_deg,
        }
    }
}

/// The photo may be upsampled by at most this factor to cover a pan range.
/// 640-pixel photos need about 2.7 at 1280x720.
const MAX_UPSAMPLE: f64 = 4.0;

/// Blur taps of a drop's refracted view, in units of its spread: two rings.
const BLUR_TAPS: [(f64, f64); 12] = [
    (1.0, 0.0),
    (0.5, 0.866),
    (-0.5, 0.866),
    (-1.0, 0.0),
    (-0.5, -0.866),
    (0.5, -0.866),
    (0.433, 0.25),
    (0.0, 0.5),
    (-0.433, 0.25),
    (-0.433, -0.25),
    (0.0, -0.5),
    (0.433, -0.25),
];

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn tiny_scene() -> &'static Scene {
        static SCENE: std::sync::OnceLock<Scene> = std::sync::OnceLock::new();
        SCENE.get_or_init(|| {
            Scene::new(SceneConfig {
                width: 96,
                height: 72,
                focal_px: 90.0,
                radius_px: (2.0, 5.0),
                walkers: 2,
                ..SceneConfig::default()
            })
            .unwrap()
        })
    }

    #[test]
    fn photo_names_round_trip() {
        for p in Photo::ALL {
            assert_eq!(p.to_string().parse::<Photo>().unwrap(), p);
        }
        assert_eq!("FallenLeaf".parse::<Photo>().unwrap(), Photo::FallenLeaf);
        assert!("mars".parse::<Photo>().is_err());
    }

    #[test]
    fn embedded_photo_sizes_match() {
        for p in Photo::ALL {
            let img = image::load_from_memory(p.jpeg()).unwrap();
            assert_eq!((img.width(), img.height()), p.size(), "{p}");
        }
    }

    #[test]
    fn undistort_inverts_distortion() {
        for k1 in [-0.2, -0.06, 0.0, 0.05, 0.3] {
            for i in 0..50 {
                let r = i as f64 * 0.02;
                let rd = r * (1.0 + k1 * r * r);
                let back = undistort_radius(rd, k1).unwrap();
                assert!((back - r).abs() < 1e-9, "k1 {k1} r {r} back {back}");
            }
        }
        // Beyond the peak of a barrel curve there is no inverse.
        assert!(undistort_radius(2.0, -0.2).is_none());
    }

    #[test]
    fn ray_extent_grows_with_pan() {
        let (x0, y0) = ray_extent(320.0, 240.0, 560.0, 0.0).unwrap();
        assert!((x0 - 320.0 / 560.0).abs() < 1e-12);
        assert!(
            (y0 - 240.0
                / 560.0
                / (1.0 + (320.0f64 / 560.0).powi(2)).sqrt()
                / (320.0f64 / 560.0).atan().cos())
            .abs()
                < 1e-12
        );
        let (x1, y1) = ray_extent(320.0, 240.0, 560.0, 0.1).unwrap();
        assert!(x1 > x0 && y1 > y0);
        assert!(ray_extent(320.0, 240.0, 560.0, 1.2).is_none());
    }

    #[test]
    fn pan_beyond_photo_is_an_error() {
        let cfg = SceneConfig {
            max_pan_deg: 45.0,
            ..SceneConfig::default()
        };
        match Scene::new(cfg) {
            Err(SceneError::PanBeyondPhoto { limit_deg, .. }) => {
                assert!(limit_deg > 5.0 && limit_deg < 45.0)
            }
            other => panic!("expected PanBeyondPhoto, got {other:?}"),
        }
    }

    #[test]
    fn smoothstep_edges() {
        assert_eq!(smoothstep(0.0, 1.0, -1.0), 0.0);
        assert_eq!(smoothstep(0.0, 1.0, 2.0), 1.0);
        assert!((smoothstep(0.0, 1.0, 0.5) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn walker_bounces_within_range() {
        let w = Walker {
            x0: 0.0,
            feet_y: 0.0,
            height: 80.0,
            dir: 1.0,
            speed: 50.0,
            range: 100.0,
            shirt: SHIRTS[0],
            trousers: TROUSERS[0],
            skin: SKINS[0],
            hair: HAIRS[0],
            stripe_period: 0.05,
            phase: 0.0,
        };
        assert!((w.pose(0, 1.0).x - 50.0).abs() < 1e-9);
        // At t = 3 s it has walked 150 px: reached +100 and come back 50.
        let p = w.pose(0, 3.0);
        assert!((p.x - 50.0).abs() < 1e-9 && p.facing < 0.0, "{p:?}");
        for t in 0..100 {
            assert!(w.pose(0, t as f64 * 0.37).x.abs() <= 100.0 + 1e-9);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        #[test]
        fn segment_distance_is_nonnegative_and_zero_on_segment(t in 0f64..1.0, ax in -5f64..5.0, ay in -5f64..5.0, bx in -5f64..5.0, by in -5f64..5.0) {
            let p = (ax + t * (bx - ax), ay + t * (by - ay));
            prop_assert!(segment_distance(p, (ax, ay), (bx, by)) < 1e-9);
            prop_assert!(segment_distance((ax + 1.0, ay), (ax, ay), (bx, by)) >= 0.0);
        }

        #[test]
        fn any_render_inputs_give_a_frame(pan in prop_oneof![-90f64..90.0, Just(f64::NAN), Just(f64::INFINITY)],
                                          t in prop_oneof![-1e6f64..1e6, Just(f64::NAN)],
                                          gain in prop_oneof![-2f32..4.0, Just(f32::NAN)],
                                          seed in any::<u64>()) {
            let scene = tiny_scene();
            let frame = scene.render(pan, t, gain, seed);
            prop_assert_eq!(frame.image.dimensions(), (96, 72));
            prop_assert_eq!(frame.truth.clean.dimensions(), (96, 72));
            prop_assert_eq!(&frame.truth.noise, scene.noise_mask());
        }

        #[test]
        fn bad_configs_are_errors_not_panics(w in 0u32..5000, h in 0u32..5000, f in -10f64..3000.0, k1 in -2f64..2.0, pan in -10f64..90.0) {
            let cfg = SceneConfig { width: w, height: h, focal_px: f, k1, max_pan_deg: pan, drops: 0, mud: 0, walkers: 0, ..SceneConfig::default() };
            // Only validation and fitting: skip the full build for big valid frames.
            if cfg.validate().is_ok() && (w as u64 * h as u64) < 20_000 {
                let _ = Scene::new(cfg);
            }
        }
    }
}
