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
use super::simd::F4;
use image::RgbImage;
use multiversion::multiversion;
use std::ops::Range;

/// Where one corrected pixel comes from, in 12 bytes (the table is streamed
/// once per pair, and at camera resolutions that traffic is the cost):
/// - `src`: the index of the top-left source pixel (bits 0–29), and which of
///   the four source pixels is the nearest, where clipping is judged (bit 30:
///   the right column, bit 31: the lower row);
/// - `fx`, `fy`: the bilinear fractions, in units of 1/65535;
/// - `gain`: the shading gain, 0 where the source falls outside the raw frame.
#[derive(Debug, Clone, Copy)]
struct Tap {
    src: u32,
    fx: u16,
    fy: u16,
    gain: f32,
}

const INDEX_BITS: u32 = (1 << 30) - 1;
const NEAREST_RIGHT: u32 = 1 << 30;
const NEAREST_BELOW: u32 = 1 << 31;
const FRACTION: f32 = 1.0 / 65535.0;

/// Per corrected pixel, its [`Tap`]. Pixels whose source falls outside the
/// raw frame have zero gain and are not `valid`.
#[derive(Debug, Clone)]
pub struct Correction {
    width: u32,
    height: u32,
    taps: Vec<Tap>,
    valid: Vec<u8>,
}

impl Correction {
    pub fn new(model: &CameraModel) -> Correction {
        let (w, h) = (model.width, model.height);
        let (cx, cy) = principal_point(w, h);
        let f = model.focal_px;
        let n = (w * h) as usize;
        let mut taps = Vec::with_capacity(n);
        let mut valid = Vec::with_capacity(n);
        for y in 0..h {
            for x in 0..w {
                // The ideal pixel (x, y) is seen by the lens at (sx, sy).
                let (xd, yd) = distort((x as f64 - cx) / f, (y as f64 - cy) / f, model.k1);
                let (ud, vd) = (xd * f, yd * f);
                let (sx, sy) = (ud + cx, vd + cy);
                let inside = sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f64 && sy <= (h - 1) as f64;
                if !inside {
                    taps.push(Tap {
                        src: 0,
                        fx: 0,
                        fy: 0,
                        gain: 0.0,
                    });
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
                let nearest = if fx >= 0.5 { NEAREST_RIGHT } else { 0 }
                    | if fy >= 0.5 { NEAREST_BELOW } else { 0 };
                taps.push(Tap {
                    src: (y0 * w + x0) | nearest,
                    fx: (fx * 65535.0).round() as u16,
                    fy: (fy * 65535.0).round() as u16,
                    gain: gain as f32,
                });
                valid.push(255);
            }
        }
        Correction {
            width: w,
            height: h,
            taps,
            valid,
        }
    }

    /// 255 where the corrected pixel has a source in the raw frame.
    pub fn valid(&self) -> &[u8] {
        &self.valid
    }

    /// Corrects each raw frame (RGB8, the camera's size) into its
    /// [`Corrected`] buffers, all frames in one pass over the table.
    /// Pixels without a source come out 0.
    pub fn apply<const N: usize>(
        &self,
        raws: [&RgbImage; N],
        outs: [Corrected<'_>; N],
        clip_level: u8,
    ) {
        self.apply_rows(raws, outs, clip_level, 0..self.height);
    }

    /// [`Self::apply`] for the corrected rows `rows` only, the buffers being
    /// whole frames: a caller can consume a band of rows while it is still
    /// in cache.
    pub fn apply_rows<const N: usize>(
        &self,
        raws: [&RgbImage; N],
        outs: [Corrected<'_>; N],
        clip_level: u8,
        rows: Range<u32>,
    ) {
        let n = self.taps.len();
        for (raw, out) in raws.iter().zip(&outs) {
            assert_eq!(raw.dimensions(), (self.width, self.height));
            assert_eq!(out.rgb.len(), 3 * n);
            assert_eq!(out.rgb8.len(), 3 * n);
            assert_eq!(out.clipped.len(), n);
        }
        assert!(rows.start <= rows.end && rows.end <= self.height);
        let w = self.width as usize;
        let pixels = rows.start as usize * w..rows.end as usize * w;
        correct(&self.taps, pixels, 3 * w, raws, outs, clip_level);
    }
}

/// [`Correction::apply_rows`]'s loop over the corrected `pixels`, compiled
/// also for AVX2 and FMA and chosen at run time (wider encodings, fused
/// multiply-adds, one-instruction byte widening), so that one binary runs on
/// any x86-64.
#[multiversion(targets("x86_64+avx2+fma"))]
fn correct<const N: usize>(
    taps: &[Tap],
    pixels: Range<usize>,
    stride: usize,
    raws: [&RgbImage; N],
    mut outs: [Corrected<'_>; N],
    clip_level: u8,
) {
    let data: [&[u8]; N] = std::array::from_fn(|f| raws[f].as_raw().as_slice());
    // Four lanes written per pixel: the fourth lands on the next pixel's
    // red, which that pixel then overwrites; the last pixel of the range
    // writes three, so that ranges can be corrected in any order.
    let Some(last) = pixels.end.checked_sub(1).filter(|&l| l >= pixels.start) else {
        return;
    };
    {
        // Windows on the range, one sample longer for the fourth lane, so
        // that each store's bounds follow from the loop's.
        let start = pixels.start;
        let count = last - start;
        let mut windows = outs.each_mut().map(|o| {
            (
                &mut o.rgb[3 * start..3 * start + 3 * count + 1],
                &mut o.rgb8[3 * start..3 * start + 3 * count + 1],
                &mut o.clipped[start..start + count],
            )
        });
        for (q, tap) in taps[start..start + count].iter().enumerate() {
            let at = Where::of(tap, stride);
            for (f, (rgb, rgb8, clipped)) in windows.iter_mut().enumerate() {
                let (v, peak) = at.sample(data[f], stride);
                rgb[3 * q..3 * q + 4].copy_from_slice(&v.to_array());
                rgb8[3 * q..3 * q + 4].copy_from_slice(&v.to_bytes());
                clipped[q] = (tap.gain != 0.0 && peak >= clip_level) as u8;
            }
        }
    }
    let tap = &taps[last];
    let at = Where::of(tap, stride);
    for f in 0..N {
        let (v, peak) = at.sample(data[f], stride);
        let out = &mut outs[f];
        out.rgb[3 * last..3 * last + 3].copy_from_slice(&v.to_array()[..3]);
        out.rgb8[3 * last..3 * last + 3].copy_from_slice(&v.to_bytes()[..3]);
        out.clipped[last] = (tap.gain != 0.0 && peak >= clip_level) as u8;
    }
}

/// One frame's corrected output.
#[derive(Debug)]
pub struct Corrected<'a> {
    /// Interleaved RGB f32, 0–255 scale, `3·W·H` long.
    pub rgb: &'a mut [f32],
    /// The same, rounded to RGB8.
    pub rgb8: &'a mut [u8],
    /// One byte per pixel: 1 where the nearest source pixel is clipped (a
    /// channel at or above the clip level). Where the sensor clipped,
    /// brightness comparisons between frames mean nothing.
    pub clipped: &'a mut [u8],
}

/// A tap unpacked, once for all the frames it is applied to.
#[derive(Clone, Copy)]
struct Where {
    /// First byte of the top-left source pixel.
    i: usize,
    /// Offset of the nearest source pixel from it, bytes.
    near: usize,
    fx: f32,
    fy: f32,
    gain: F4,
}

impl Where {
    #[inline(always)]
    fn of(tap: &Tap, stride: usize) -> Where {
        Where {
            i: 3 * (tap.src & INDEX_BITS) as usize,
            // Arithmetic, not a branch: which neighbour is nearest changes
            // from pixel to pixel without a pattern a predictor could learn.
            near: 3 * (tap.src & NEAREST_RIGHT != 0) as usize
                + stride * (tap.src & NEAREST_BELOW != 0) as usize,
            fx: tap.fx as f32 * FRACTION,
            fy: tap.fy as f32 * FRACTION,
            gain: F4::splat(tap.gain),
        }
    }

    /// The corrected pixel of frame `data`: bilinear between the four
    /// source pixels, on four lanes (R, G, B and a spare: the next pixel's
    /// red), times the shading gain; and the largest channel of the nearest
    /// source pixel. Invalid taps (index 0, zero gain) read in bounds and
    /// give 0.
    #[inline(always)]
    fn sample(&self, data: &[u8], stride: usize) -> (F4, u8) {
        let Where {
            i,
            near,
            fx,
            fy,
            gain,
        } = *self;
        // Four bytes per tap, from one bounds-checked block, where the frame
        // has them: all but its bottom-right pixel, which has three.
        let Some(block) = data.get(i..i + stride + 7) else {
            return self.sample_last(data, stride);
        };
        let bytes = |j: usize| -> [u8; 4] { block[j..j + 4].try_into().unwrap() };
        let px = |j: usize| F4::from_bytes(bytes(j));
        let (tx, ty) = (F4::splat(fx), F4::splat(fy));
        let top = px(0).lerp(px(3), tx);
        let bot = px(stride).lerp(px(stride + 3), tx);
        let p = bytes(near);
        (top.lerp(bot, ty) * gain, p[0].max(p[1]).max(p[2]))
    }

    /// [`Self::sample`] where the frame's bottom-right pixel is a tap: it
    /// has three bytes, not four. Kept out of line, so that the hot loop
    /// does not prepare this path's addresses for every pixel.
    #[cold]
    #[inline(never)]
    fn sample_last(&self, data: &[u8], stride: usize) -> (F4, u8) {
        let (i, near, fx, fy) = (self.i, self.near, self.fx, self.fy);
        let at = |k: usize| data[i + k] as f32;
        let lerp = |a: f32, b: f32, t: f32| a + t * (b - a);
        let c = |c: usize| {
            let top = lerp(at(c), at(3 + c), fx);
            lerp(top, lerp(at(stride + c), at(stride + 3 + c), fx), fy)
        };
        let p = &data[i + near..i + near + 3];
        let v = F4::load(&[c(0), c(1), c(2), 0.0]) * self.gain;
        (v, p[0].max(p[1]).max(p[2]))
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
        let mut fused8 = vec![0; 96 * 72 * 3];
        let mut clipped = vec![0; 96 * 72];
        let out = Corrected {
            rgb: &mut fused,
            rgb8: &mut fused8,
            clipped: &mut clipped,
        };
        corr.apply([&raw], [out], 250);
        assert!(
            fused
                .iter()
                .zip(&fused8)
                .all(|(&a, &b)| super::super::to_u8(a) == b)
        );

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
    fn bands_of_rows_equal_the_whole_frame() {
        let model = CameraModel {
            width: 40,
            height: 31,
            focal_px: 36.0,
            k1: -0.1,
            shading: true,
        };
        let raw = RgbImage::from_fn(40, 31, |x, y| {
            image::Rgb([(x * 6) as u8, (y * 8) as u8, (255 - x - y) as u8])
        });
        let corr = Correction::new(&model);
        let n = 40 * 31;
        let run = |bands: &[std::ops::Range<u32>]| {
            let (mut rgb, mut rgb8, mut clipped) = (vec![-1.0; 3 * n], vec![7; 3 * n], vec![9; n]);
            for rows in bands {
                let out = Corrected {
                    rgb: &mut rgb,
                    rgb8: &mut rgb8,
                    clipped: &mut clipped,
                };
                corr.apply_rows([&raw], [out], 240, rows.clone());
            }
            (rgb, rgb8, clipped)
        };
        // Uneven bands, out of order: every row written once, as a whole.
        let banded = run(&[10..31, 0..3, 3..10]);
        let whole = 0..31;
        assert_eq!(banded, run(std::slice::from_ref(&whole)));
        assert!(banded.0.iter().all(|&v| v >= 0.0));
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
        let (mut out, mut out8, mut clipped) =
            (vec![0.0; 8 * 6 * 3], vec![0; 8 * 6 * 3], vec![0; 8 * 6]);
        // The same frame twice: both outputs must be the frame.
        let (mut out_b, mut out8_b, mut clipped_b) = (out.clone(), out8.clone(), clipped.clone());
        let outs = [
            Corrected {
                rgb: &mut out,
                rgb8: &mut out8,
                clipped: &mut clipped,
            },
            Corrected {
                rgb: &mut out_b,
                rgb8: &mut out8_b,
                clipped: &mut clipped_b,
            },
        ];
        Correction::new(&model).apply([&raw, &raw], outs, 70);
        assert_eq!(out8, *raw.as_raw());
        assert_eq!((&out, &out8, &clipped), (&out_b, &out8_b, &clipped_b));
        for (a, &b) in out.iter().zip(raw.as_raw()) {
            assert!((a - b as f32).abs() < 1e-4);
        }
        // A channel at or above 70: x ≥ 7 or y ≥ 4.
        for (i, &c) in clipped.iter().enumerate() {
            assert_eq!(c != 0, i % 8 >= 7 || i / 8 >= 4, "pixel {i}");
        }
    }
}
