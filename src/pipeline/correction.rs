//! Stages 1 and 2 fused: one resampling pass that corrects lens distortion
//! and shading together.
//!
//! The table depends only on the camera, so [`Correction`] is built once per
//! pipeline; applying it is one bilinear lookup per pixel. Tests check it
//! against [`super::shading`] and [`super::distortion`] run one after the other.

use super::CameraModel;
use super::distortion::distort;
use super::geometry::principal_point;
use super::shading::cos4;
use image::RgbImage;

/// Per corrected pixel: the top-left source tap and four bilinear weights with
/// the shading gain folded in. Pixels whose source falls outside the raw
/// frame have zero weights and are not `valid`.
#[derive(Debug, Clone)]
pub struct Correction {
    width: u32,
    height: u32,
    src: Vec<u32>,
    weights: Vec<[f32; 4]>,
    valid: Vec<u8>,
}

impl Correction {
    pub fn new(model: &CameraModel) -> Correction {
        let (w, h) = (model.width, model.height);
        let (cx, cy) = principal_point(w, h);
        let f = model.focal_px;
        let n = (w * h) as usize;
        let mut src = Vec::with_capacity(n);
        let mut weights = Vec::with_capacity(n);
        let mut valid = Vec::with_capacity(n);
        for y in 0..h {
            for x in 0..w {
                // The ideal pixel (x, y) is seen by the lens at (sx, sy).
                let (xd, yd) = distort((x as f64 - cx) / f, (y as f64 - cy) / f, model.k1);
                let (ud, vd) = (xd * f, yd * f);
                let (sx, sy) = (ud + cx, vd + cy);
                let inside = sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f64 && sy <= (h - 1) as f64;
                if !inside {
                    src.push(0);
                    weights.push([0.0; 4]);
                    valid.push(0);
                    continue;
                }
                // Shading is a property of the observed pixel: eq. 2 at (ud, vd).
                let gain = if model.shading {
                    1.0 / cos4(ud, vd, f)
                } else {
                    1.0
                };
                let x0 = (sx.floor() as u32).min(w.saturating_sub(2));
                let y0 = (sy.floor() as u32).min(h.saturating_sub(2));
                let (fx, fy) = (sx - x0 as f64, sy - y0 as f64);
                src.push(y0 * w + x0);
                weights.push([
                    (gain * (1.0 - fx) * (1.0 - fy)) as f32,
                    (gain * fx * (1.0 - fy)) as f32,
                    (gain * (1.0 - fx) * fy) as f32,
                    (gain * fx * fy) as f32,
                ]);
                valid.push(255);
            }
        }
        Correction {
            width: w,
            height: h,
            src,
            weights,
            valid,
        }
    }

    /// 255 where the corrected pixel has a source in the raw frame.
    pub fn valid(&self) -> &[u8] {
        &self.valid
    }

    /// Marks in `out` (one byte per corrected pixel) the pixels whose source
    /// is clipped in `raw`: a channel at or above `level`. Where the sensor
    /// clipped, brightness comparisons between frames mean nothing.
    pub fn clipped(&self, raw: &RgbImage, level: u8, out: &mut [u8]) {
        let data = raw.as_raw();
        for ((o, &s), &v) in out.iter_mut().zip(&self.src).zip(&self.valid) {
            let p = &data[3 * s as usize..3 * s as usize + 3];
            *o = (v != 0 && p[0].max(p[1]).max(p[2]) >= level) as u8;
        }
    }

    /// Corrects `raw` (RGB8, the camera's size) into `out` (interleaved RGB
    /// f32, 0–255 scale, `3·W·H` long).
    pub fn apply(&self, raw: &RgbImage, out: &mut [f32]) {
        assert_eq!(raw.dimensions(), (self.width, self.height));
        assert_eq!(out.len(), 3 * self.src.len());
        let data = raw.as_raw();
        let stride = 3 * self.width as usize;
        for ((o, &s), w) in out.chunks_exact_mut(3).zip(&self.src).zip(&self.weights) {
            let i = 3 * s as usize;
            // Invalid pixels have index 0 and zero weights: the taps stay in
            // bounds for any frame of at least 2×2 and produce 0.
            let top = &data[i..i + 6];
            let bot = &data[i + stride..i + stride + 6];
            for c in 0..3 {
                o[c] = w[0] * top[c] as f32
                    + w[1] * top[3 + c] as f32
                    + w[2] * bot[c] as f32
                    + w[3] * bot[3 + c] as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{distortion, shading};
    use super::*;
    use image::Rgb32FImage;

    #[test]
    fn fused_table_equals_shading_then_undistortion() {
        let model = CameraModel {
            width: 96,
            height: 72,
            focal_px: 84.0,
            k1: -0.08,
            shading: true,
        };
        let raw = RgbImage::from_fn(96, 72, |x, y| {
            image::Rgb([(x * 2) as u8, (y * 3) as u8, (40 + x + y) as u8])
        });
        let corr = Correction::new(&model);
        let mut fused = vec![0.0; 96 * 72 * 3];
        corr.apply(&raw, &mut fused);

        let mut stepwise = Rgb32FImage::from_fn(96, 72, |x, y| {
            let p = raw.get_pixel(x, y);
            image::Rgb([p[0] as f32, p[1] as f32, p[2] as f32])
        });
        shading::correct_shading(&mut stepwise, model.focal_px);
        let (stepwise, valid) = distortion::undistort_image(&stepwise, model.focal_px, model.k1);
        for (i, (a, b)) in fused.iter().zip(stepwise.as_raw()).enumerate() {
            if valid.as_raw()[i / 3] == 255 {
                // The fused table applies the gain at the interpolated source
                // point rather than per tap: equal to within a small fraction
                // of a grey level.
                assert!(
                    (a - b).abs() < 0.25,
                    "sample {i}: fused {a} vs stepwise {b}"
                );
            }
        }
        assert_eq!(corr.valid(), valid.as_raw().as_slice());
    }

    #[test]
    fn identity_model_copies_the_frame() {
        let model = CameraModel {
            width: 8,
            height: 6,
            focal_px: 10.0,
            k1: 0.0,
            shading: false,
        };
        let raw = RgbImage::from_fn(8, 6, |x, y| image::Rgb([x as u8 * 10, y as u8 * 20, 7]));
        let mut out = vec![0.0; 8 * 6 * 3];
        Correction::new(&model).apply(&raw, &mut out);
        for (a, &b) in out.iter().zip(raw.as_raw()) {
            assert!((a - b as f32).abs() < 1e-4);
        }
    }
}
