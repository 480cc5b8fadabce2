//! The scene model of one pan position: what the camera sees there without
//! moving objects, at unit exposure, in the pixels of the last frame taken
//! there (each new frame is registered to it with a small angle search,
//! since the pan unit lands only within its repeatability).

use super::buffers::bilinear;
use crate::pipeline::geometry::PanMap;

/// Half-width of the search of a frame's angle around its position's
/// model, degrees: well beyond a pan unit's repeatability (±0.15°).
pub const REGISTRATION_RANGE_DEG: f64 = 0.4;
/// Sample spacing of the registration, pixels.
const REGISTRATION_STRIDE: usize = 4;
/// Learning rate of background pixels.
pub const LEARN_RATE: f32 = 0.3;
/// Learning rate of pixels that disagree with the model: a person standing
/// still becomes scene after some tens of frames, a passing one leaves no
/// trace.
pub const LEARN_RATE_FOREGROUND: f32 = 0.04;
/// Per-channel excess over the model's local range (levels, summed over
/// RGB) from which a pixel disagrees with the model.
pub const MOVING_L1: f32 = 40.0;

#[derive(Debug, Clone)]
pub struct SceneModel {
    /// Commanded position, degrees (identifies the model).
    pub position_deg: f64,
    /// Physical angle of the model's pixels, radians, relative to the
    /// stream's first frame.
    pub angle_rad: f64,
    /// Interleaved RGB at unit exposure.
    pub rgb: Vec<f32>,
    /// 1 where the model disagreed with the last frame (a moving object
    /// then, or one just gone): not a fill source.
    pub foreground: Vec<u8>,
    /// Frames learned.
    pub visits: u32,
    /// The last frame taken here, corrected RGB8, and its exposure: the
    /// glass as this position sees it, in sensor pixels.
    pub last: Vec<u8>,
    pub last_gain: f32,
}

impl SceneModel {
    /// A model from its first frame, corrected RGB8, divided by `gain`.
    pub fn new(position_deg: f64, angle_rad: f64, frame: &[u8], gain: f32) -> SceneModel {
        SceneModel {
            position_deg,
            angle_rad,
            rgb: frame.iter().map(|&v| v as f32 / gain).collect(),
            foreground: vec![0; frame.len() / 3],
            visits: 1,
            last: frame.to_vec(),
            last_gain: gain,
        }
    }

    pub fn bytes(&self) -> usize {
        self.rgb.len() * 4 + self.foreground.len() + self.last.len()
    }
}

/// Sum of R, G and B of RGB8 pixel `i`.
#[inline]
fn grey(frame: &[u8], i: usize) -> f32 {
    frame[3 * i] as f32 + frame[3 * i + 1] as f32 + frame[3 * i + 2] as f32
}

/// How well `frame` matches `model` seen from `delta_rad` further: the
/// residual of the best gain, Σc² − (Σcm)²/Σm², per sample, over samples
/// not excluded (`skip` 1) and inside the model. `None` if too few samples.
fn registration_score(
    frame: &[u8],
    model: &[f32],
    skip: &[u8],
    (w, h): (usize, usize),
    focal_px: f64,
    delta_rad: f64,
) -> Option<f64> {
    let (cx, cy) = crate::pipeline::geometry::principal_point(w as u32, h as u32);
    let to_model = PanMap::new(-delta_rad, focal_px, cx, cy);
    let (mut cc, mut cm, mut mm, mut n) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    let (xmax, ymax) = ((w - 1) as f64, (h - 1) as f64);
    for y in (REGISTRATION_STRIDE / 2..h).step_by(REGISTRATION_STRIDE) {
        for x in (REGISTRATION_STRIDE / 2..w).step_by(REGISTRATION_STRIDE) {
            let i = y * w + x;
            if skip[i] != 0 {
                continue;
            }
            let Some((sx, sy)) = to_model.apply(x as f64, y as f64) else {
                continue;
            };
            if !(sx >= 0.0 && sy >= 0.0 && sx <= xmax && sy <= ymax) {
                continue;
            }
            let m = bilinear(model, w, sx as f32, sy as f32);
            let (c, m) = (grey(frame, i) as f64, (m[0] + m[1] + m[2]) as f64);
            cc += c * c;
            cm += c * m;
            mm += m * m;
            n += 1;
        }
    }
    (n >= 64 && mm > 0.0).then(|| (cc - cm * cm / mm) / n as f64)
}

/// The angle of `frame` relative to `model` (radians, the pan convention of
/// [`PanMap`]): a one-pixel grid over ±[`REGISTRATION_RANGE_DEG`], then a
/// parabola through the best three of a half-pixel step around the best.
/// `None` when the frame and the model do not overlap.
pub fn register(
    frame: &[u8],
    model: &[f32],
    skip: &[u8],
    size: (usize, usize),
    focal_px: f64,
) -> Option<f64> {
    let step = 1.0 / focal_px;
    let half = (REGISTRATION_RANGE_DEG.to_radians() / step).ceil() as i32;
    let score = |d: f64| registration_score(frame, model, skip, size, focal_px, d);
    let mut best: Option<(f64, f64)> = None;
    for k in -half..=half {
        let d = k as f64 * step;
        if let Some(s) = score(d)
            && best.is_none_or(|(_, b)| s < b)
        {
            best = Some((d, s));
        }
    }
    let (d0, s0) = best?;
    let h = step / 2.0;
    let (Some(sl), Some(sr)) = (score(d0 - h), score(d0 + h)) else {
        return Some(d0);
    };
    Some(d0 + parabola_vertex(sl, s0, sr) * h)
}

/// The vertex of the parabola through (−1, a), (0, b), (1, c), clamped to
/// [−1, 1]; 0 when it is not a minimum.
pub fn parabola_vertex(a: f64, b: f64, c: f64) -> f64 {
    let curvature = a - 2.0 * b + c;
    if curvature <= 0.0 {
        return 0.0;
    }
    (0.5 * (a - c) / curvature).clamp(-1.0, 1.0)
}

/// The exposure of `frame` relative to `model_here` (the model resampled
/// into the frame's pixels): the median ratio of their sums of RGB over
/// samples that are inside the model and not skipped. `None` if too few.
pub fn exposure_gain(
    frame: &[u8],
    model_here: &[f32],
    valid: &[u8],
    skip: &[u8],
    w: usize,
) -> Option<f32> {
    let mut ratios = Vec::with_capacity(valid.len() / 16 + 1);
    let h = valid.len() / w;
    for y in (1..h).step_by(4) {
        for x in (1..w).step_by(4) {
            let i = y * w + x;
            if valid[i] == 0 || skip[i] != 0 {
                continue;
            }
            let m = model_here[3 * i] + model_here[3 * i + 1] + model_here[3 * i + 2];
            if m > 30.0 {
                ratios.push(grey(frame, i) / m);
            }
        }
    }
    if ratios.len() < 64 {
        return None;
    }
    super::buffers::median(&mut ratios)
}

/// Per pixel, how far `frame / gain` falls outside the model's range over
/// the 3×3 neighbourhood (per channel, summed): tolerant of the
/// registration's sub-pixel error at edges, blind to nothing else. 0 where
/// the model has no data.
pub fn disagreement<T: Copy + Into<f32>>(
    frame: &[u8],
    model_here: &[T],
    valid: Option<&[u8]>,
    gain: f32,
    (w, h): (usize, usize),
    out: &mut [f32],
) {
    let inv = 1.0 / gain;
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
        for x in 0..w {
            let i = y * w + x;
            let holds = |j: usize| valid.is_none_or(|v| v[j] != 0);
            if !holds(i) {
                out[i] = 0.0;
                continue;
            }
            let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
            let mut lo = [f32::MAX; 3];
            let mut hi = [f32::MIN; 3];
            for yy in y0..=y1 {
                for xx in x0..=x1 {
                    let j = yy * w + xx;
                    if !holds(j) {
                        continue;
                    }
                    for c in 0..3 {
                        let m: f32 = model_here[3 * j + c].into();
                        lo[c] = lo[c].min(m);
                        hi[c] = hi[c].max(m);
                    }
                }
            }
            let mut d = 0.0;
            for c in 0..3 {
                let v = frame[3 * i + c] as f32 * inv;
                d += (v - hi[c]).max(lo[c] - v).max(0.0);
            }
            out[i] = d * gain;
        }
    }
}

/// [`learn`]'s class of a pixel that is glass: learned as it is.
pub const LEARN_AS_GLASS: u8 = 2;

/// Learns `frame / gain` into the model resampled into the frame's pixels
/// (`model_here`, updated in place), per pixel by `learn_as`: 0 agrees with
/// the model (fast), 1 disagrees (slowly), [`LEARN_AS_GLASS`] taken as it
/// is; and taken as it is where the model had no data.
pub fn learn(model_here: &mut [f32], valid: &[u8], frame: &[u8], gain: f32, learn_as: &[u8]) {
    let inv = 1.0 / gain;
    for (i, (&v, &class)) in valid.iter().zip(learn_as).enumerate() {
        let rate = match (v, class) {
            (0, _) | (_, LEARN_AS_GLASS) => 1.0,
            (_, 0) => LEARN_RATE,
            _ => LEARN_RATE_FOREGROUND,
        };
        for c in 0..3 {
            let m = &mut model_here[3 * i + c];
            *m += rate * (frame[3 * i + c] as f32 * inv - *m);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A textured frame seen at pan `theta` (radians): a smooth pattern of
    /// the ray's azimuth and elevation.
    fn textured(w: usize, h: usize, f: f64, theta: f64) -> Vec<u8> {
        let (cx, cy) = crate::pipeline::geometry::principal_point(w as u32, h as u32);
        let mut out = vec![0u8; 3 * w * h];
        for y in 0..h {
            for x in 0..w {
                let az = ((x as f64 - cx) / f).atan() - theta;
                let el = (y as f64 - cy) / f;
                let v =
                    128.0 + 60.0 * (az * 40.0).sin() * (el * 23.0).cos() + 30.0 * (az * 97.0).cos();
                let i = 3 * (y * w + x);
                out[i] = v as u8;
                out[i + 1] = (v * 0.8) as u8;
                out[i + 2] = (255.0 - v) as u8;
            }
        }
        out
    }

    #[test]
    fn registration_finds_a_small_pan_to_a_tenth_of_a_pixel() {
        let (w, h, f) = (160, 120, 400.0);
        let model: Vec<f32> = textured(w, h, f, 0.0).iter().map(|&v| v as f32).collect();
        let skip = vec![0; w * h];
        // ±0.4° is ±2.8 px at this focal length.
        for px in [-2.6f64, 0.0, 0.7, 2.3] {
            let theta = (px / f).atan();
            let frame = textured(w, h, f, theta);
            let got = register(&frame, &model, &skip, (w, h), f).unwrap();
            assert!(
                ((got - theta) * f).abs() < 0.1,
                "{px} px: got {} px",
                got * f
            );
        }
    }

    #[test]
    fn the_model_agrees_with_itself_and_disagrees_with_an_object() {
        let (w, h, f) = (64, 48, 60.0);
        let mut frame = textured(w, h, f, 0.0);
        let model: Vec<f32> = frame.iter().map(|&v| v as f32 * 0.5).collect();
        let valid = vec![1; w * h];
        let mut out = vec![0.0; w * h];
        disagreement(&frame, &model, Some(&valid), 2.0, (w, h), &mut out);
        assert!(
            out.iter().all(|&d| d < 1.0),
            "an exposure of 2 is not motion"
        );
        for y in 20..30 {
            for x in 20..30 {
                frame[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&[255, 0, 255]);
            }
        }
        disagreement(&frame, &model, Some(&valid), 2.0, (w, h), &mut out);
        assert!(out[25 * w + 25] > MOVING_L1);
        assert_eq!(out[5 * w + 5], 0.0);
    }

    proptest! {
        #[test]
        fn the_parabola_vertex_is_found(v in -0.9f64..0.9, k in 0.1f64..10.0, c in -5.0f64..5.0) {
            let p = |x: f64| k * (x - v) * (x - v) + c;
            prop_assert!((parabola_vertex(p(-1.0), p(0.0), p(1.0)) - v).abs() < 1e-9);
        }

        #[test]
        fn learning_moves_toward_the_frame_and_never_past_it(m in 0.0f32..255.0, f in 0u8..=255, fg in 0u8..2) {
            let mut model = [m; 3];
            learn(&mut model, &[1], &[f; 3], 1.0, &[fg]);
            let (lo, hi) = (m.min(f as f32), m.max(f as f32));
            prop_assert!(model[0] >= lo - 1e-3 && model[0] <= hi + 1e-3);
        }
    }

    #[test]
    fn the_exposure_gain_is_the_ratio() {
        let (w, h) = (40, 40);
        let frame = vec![120u8; 3 * w * h];
        let model = vec![100.0f32; 3 * w * h];
        let g = exposure_gain(&frame, &model, &vec![1; w * h], &vec![0; w * h], w).unwrap();
        assert!((g - 1.2).abs() < 1e-5);
    }
}
