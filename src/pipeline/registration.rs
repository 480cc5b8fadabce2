//! Stages 3 and 4: positional registration (eq. 5–6) and chromatic
//! registration (eq. 7).
//!
//! The rotated image is resampled into reference coordinates through the pan
//! map; the "common field of view" is the set of reference pixels whose
//! mapped position falls inside the rotated image (and, with lens distortion,
//! inside the part of it the correction could fill).

use super::geometry::PanMap;
use super::simd::{F4, fill_rgb_row};
use multiversion::multiversion;

/// Bilinear sample of an interleaved RGB f32 image at `(x, y)`; `None`
/// outside `[0, w−1] × [0, h−1]`.
#[inline]
pub fn sample_bilinear(data: &[f32], w: u32, h: u32, x: f32, y: f32) -> Option<[f32; 3]> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32) {
        return None;
    }
    let x0 = (x as u32).min(w.saturating_sub(2));
    let y0 = (y as u32).min(h.saturating_sub(2));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let stride = 3 * w as usize;
    let i = 3 * (y0 as usize * w as usize + x0 as usize);
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let top = data[i + c] + fx * (data[i + 3 + c] - data[i + c]);
        let bot = data[i + stride + c] + fx * (data[i + stride + 3 + c] - data[i + stride + c]);
        *o = top + fy * (bot - top);
    }
    Some(out)
}

/// The rotated frame to register onto the reference, and what is known of
/// both frames' pixels.
#[derive(Debug, Clone, Copy)]
pub struct WarpSource<'a> {
    /// The rotated frame, interleaved RGB, `width`×`height`.
    pub rotated: &'a [f32],
    /// The rotated pixels that hold data.
    pub rot_valid: &'a [u8],
    /// One byte per rotated pixel, carried along by nearest neighbour.
    pub rot_flags: &'a [u8],
    /// The reference pixels that hold data.
    pub ref_valid: &'a [u8],
    pub width: u32,
    pub height: u32,
    /// Reference → rotated.
    pub map: &'a PanMap,
    /// Chromatic registration, when the gain is already known; 1 otherwise.
    pub gain: f32,
}

/// Where [`warp_into_reference`] writes, in reference pixels.
#[derive(Debug)]
pub struct Warped<'a> {
    /// The transformed image, interleaved RGB.
    pub out: &'a mut [f32],
    /// 255 in the common field of view, 0 elsewhere.
    pub common: &'a mut [u8],
    /// The carried `rot_flags` (0 outside the common view).
    pub flags: &'a mut [u8],
}

/// Positional registration: resamples the rotated image in reference
/// coordinates through `src.map` and multiplies it by `src.gain`, marking
/// the common field of view and carrying the rotated pixels' flags.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn warp_into_reference<'a>(src: &WarpSource<'a>, dst: Warped<'a>) {
    let WarpSource {
        rotated,
        rot_valid,
        rot_flags,
        ref_valid,
        width: w,
        height: h,
        map,
        gain,
    } = *src;
    let Warped {
        out,
        common,
        flags: flags_out,
    } = dst;
    let (w, h) = (w as usize, h as usize);
    let gain = F4::splat(gain);
    let row_px = 3 * w;
    let (xmax, ymax) = ((w - 1) as f32, (h - 1) as f32);
    let (mut xs, mut ys) = (vec![0.0f32; w], vec![0.0f32; w]);
    let mut taps = vec![0u32; w];
    for y in 0..h {
        map_row(map, y, 0, 1, &mut xs, &mut ys);
        // A row's taps first, in a loop of plain arithmetic that the
        // compiler vectorises: the top-left source pixel, or NO_TAP where the
        // position is outside the rotated frame or the reference pixel holds
        // no data; `xs`, `ys` become the bilinear fractions. On the last row
        // or column the taps step back one pixel (weight 1 on the far tap),
        // so all four exist.
        let valid_row = &ref_valid[y * w..(y + 1) * w];
        for (((sx, sy), tap), &valid) in xs.iter_mut().zip(&mut ys).zip(&mut taps).zip(valid_row) {
            let inside = *sx >= 0.0 && *sy >= 0.0 && *sx <= xmax && *sy <= ymax;
            let x0 = (*sx as i32).min(w as i32 - 2);
            let y0 = (*sy as i32).min(h as i32 - 2);
            *tap = if inside && valid != 0 {
                (y0 * w as i32 + x0) as u32
            } else {
                NO_TAP
            };
            *sx -= x0 as f32;
            *sy -= y0 as f32;
        }
        let out_row = &mut out[y * row_px..(y + 1) * row_px];
        let common_row = &mut common[y * w..(y + 1) * w];
        let flags_row = &mut flags_out[y * w..(y + 1) * w];
        fill_rgb_row(out_row, |x| {
            let j = taps[x] as usize;
            if taps[x] == NO_TAP || rot_valid[j] == 0 {
                common_row[x] = 0;
                flags_row[x] = 0;
                return [0.0; 4];
            }
            let (fx, fy) = (xs[x], ys[x]);
            flags_row[x] = rot_flags[j + (fy >= 0.5) as usize * w + (fx >= 0.5) as usize];
            common_row[x] = 255;
            (bilinear4(rotated, 3 * j, row_px, fx, fy) * gain).to_array()
        });
    }
}

/// No tap: the position falls outside the image (or holds no data). Shared
/// by the loops that find a row's taps before sampling (warp, S(θ)).
pub(super) const NO_TAP: u32 = u32::MAX;

/// Bilinear interpolation of an interleaved RGB f32 image between the four
/// pixels whose top-left one starts at sample `j` (rows `stride` samples
/// apart), at fractions `fx`, `fy`: R, G, B in the first three lanes.
#[inline(always)]
pub fn bilinear4(data: &[f32], j: usize, stride: usize, fx: f32, fy: f32) -> F4 {
    // Four samples per pixel, read from one bounds-checked block, where the
    // image has them: all but its bottom-right pixel, which has three.
    let Some(block) = data.get(j..j + stride + 7) else {
        return bilinear_last(data, j, stride, fx, fy);
    };
    let px = |k: usize| F4::load(&block[k..k + 4]);
    let (fx, fy) = (F4::splat(fx), F4::splat(fy));
    let top = px(0).lerp(px(3), fx);
    let bot = px(stride).lerp(px(stride + 3), fx);
    top.lerp(bot, fy)
}

/// [`bilinear4`] where the image's bottom-right pixel is a tap: it has
/// three samples, not four. Kept out of line, so that the hot loops do not
/// prepare this path's addresses for every pixel.
#[cold]
#[inline(never)]
fn bilinear_last(data: &[f32], j: usize, stride: usize, fx: f32, fy: f32) -> F4 {
    let at = |k: usize| data[j + k];
    let lerp = |a: f32, b: f32, t: f32| a + t * (b - a);
    let c = |c: usize| {
        let top = lerp(at(c), at(3 + c), fx);
        lerp(top, lerp(at(stride + c), at(stride + 3 + c), fx), fy)
    };
    F4::load(&[c(0), c(1), c(2), 0.0])
}

/// The mapped positions of pixels `(x0 + k·stride, y)` of row `y`, for
/// `k < xs.len()`, into `xs` and `ys`. Kept apart from the sampling loops so
/// that it vectorises: a row of the homography is affine over a row of
/// pixels, one division per pixel, f32 (positions stay within 10⁻⁴ px).
/// Positions behind the camera come out NaN, which every range test rejects.
pub fn map_row(map: &PanMap, y: usize, x0: usize, stride: usize, xs: &mut [f32], ys: &mut [f32]) {
    let hm = &map.h;
    let (xf, yf) = (x0 as f64, y as f64);
    let (ax, bx) = (
        (hm[0] * stride as f64) as f32,
        (hm[0] * xf + hm[1] * yf + hm[2]) as f32,
    );
    let (ay, by) = (
        (hm[3] * stride as f64) as f32,
        (hm[3] * xf + hm[4] * yf + hm[5]) as f32,
    );
    let (aw, bw) = (
        (hm[6] * stride as f64) as f32,
        (hm[6] * xf + hm[7] * yf + hm[8]) as f32,
    );
    for (k, (sx, sy)) in xs.iter_mut().zip(ys.iter_mut()).enumerate() {
        // Through i32, which converts to f32 four at a time (u64 does not).
        let kf = k as i32 as f32;
        let den = aw * kf + bw;
        let inv = if den > 1e-9 { 1.0 / den } else { f32::NAN };
        *sx = (ax * kf + bx) * inv;
        *sy = (ay * kf + by) * inv;
    }
}

/// Chromatic registration (eq. 7): the gain A1/A2 that brings the
/// transformed image to the reference's brightness over the common view,
/// A being the mean brightness (mean over the three channels). Both means
/// come from one pass; rows are summed in f32 and added up in f64.
#[multiversion(targets("x86_64+avx2+fma"))]
pub fn chromatic_gain(reference: &[f32], transformed: &[f32], common: &[u8]) -> f32 {
    let (mut a1, mut a2) = (0.0f64, 0.0f64);
    let chunk = 1024;
    for ((r, t), c) in reference
        .chunks(3 * chunk)
        .zip(transformed.chunks(3 * chunk))
        .zip(common.chunks(chunk))
    {
        let (mut s1, mut s2) = (0.0f32, 0.0f32);
        for ((r, t), &c) in r.chunks_exact(3).zip(t.chunks_exact(3)).zip(c) {
            let m = (c != 0) as u8 as f32;
            s1 += m * (r[0] + r[1] + r[2]);
            s2 += m * (t[0] + t[1] + t[2]);
        }
        a1 += s1 as f64;
        a2 += s2 as f64;
    }
    if a2 <= 1e-9 { 1.0 } else { (a1 / a2) as f32 }
}

#[cfg(test)]
mod tests {
    use super::super::geometry::principal_point;
    use super::*;

    fn textured(w: u32, h: u32, shift: f64) -> Vec<f32> {
        let mut v = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                let xf = x as f64 - shift;
                let s =
                    120.0 + 60.0 * (xf * 0.21).sin() + 40.0 * (y as f64 * 0.17 + xf * 0.05).cos();
                v.extend_from_slice(&[s as f32, (s * 0.8) as f32, (255.0 - s) as f32]);
            }
        }
        v
    }

    #[test]
    fn bilinear_interpolates_linearly() {
        // A 2×2 image: sampling the centre averages the four pixels.
        let d = [
            0.0, 0.0, 0.0, 10.0, 20.0, 30.0, 20.0, 40.0, 60.0, 30.0, 60.0, 90.0,
        ];
        assert_eq!(
            sample_bilinear(&d, 2, 2, 0.5, 0.5),
            Some([15.0, 30.0, 45.0])
        );
        assert_eq!(
            sample_bilinear(&d, 2, 2, 1.0, 0.0),
            Some([10.0, 20.0, 30.0])
        );
        assert_eq!(sample_bilinear(&d, 2, 2, 1.01, 0.0), None);
    }

    /// Warps `img` with every pixel valid and flagged 255; returns the
    /// transformed image, the common view and the carried flags.
    fn warp_all_valid(img: &[f32], w: u32, h: u32, map: &PanMap) -> (Vec<f32>, Vec<u8>, Vec<u8>) {
        let ones = vec![255u8; (w * h) as usize];
        let mut out = vec![0.0; img.len()];
        let mut common = vec![0u8; ones.len()];
        let mut flags = vec![0u8; ones.len()];
        let src = WarpSource {
            rotated: img,
            rot_valid: &ones,
            rot_flags: &ones,
            ref_valid: &ones,
            width: w,
            height: h,
            map,
            gain: 1.0,
        };
        let dst = Warped {
            out: &mut out,
            common: &mut common,
            flags: &mut flags,
        };
        warp_into_reference(&src, dst);
        (out, common, flags)
    }

    #[test]
    fn zero_pan_registers_to_itself_with_full_common_view() {
        let (w, h) = (40, 30);
        let img = textured(w, h, 0.0);
        let (cx, cy) = principal_point(w, h);
        let (out, common, flags) = warp_all_valid(&img, w, h, &PanMap::new(0.0, 50.0, cx, cy));
        assert!(flags.iter().all(|&f| f == 255));
        assert!(common.iter().all(|&c| c == 255));
        assert!(img.iter().zip(&out).all(|(a, b)| (a - b).abs() < 1e-3));
    }

    #[test]
    fn common_view_is_where_the_rotated_frame_sees() {
        // θ > 0: reference pixel x maps to about x + f·tanθ, so the right-hand
        // strip of the reference has no counterpart.
        let (w, h, f) = (200u32, 100u32, 150.0);
        let th = 10f64.to_radians();
        let img = textured(w, h, 0.0);
        let (cx, cy) = principal_point(w, h);
        let (_, common, _) = warp_all_valid(&img, w, h, &PanMap::new(th, f, cx, cy));
        let row = (h / 2 * w) as usize;
        let last_in = (0..w as usize)
            .rev()
            .find(|&x| common[row + x] == 255)
            .unwrap();
        let expect = {
            // Solve u2 = W−1−cx for u1 on the centre row: u1 = f(u2 − f t)/(f + u2 t).
            let t = th.tan();
            let u2 = (w - 1) as f64 - cx;
            f * (u2 - f * t) / (f + u2 * t) + cx
        };
        assert!(
            (last_in as f64 - expect).abs() <= 1.0,
            "{last_in} vs {expect}"
        );
        assert_eq!(common[row], 255);
    }

    #[test]
    fn gain_restores_brightness() {
        let a = vec![100.0f32; 30];
        let b = vec![88.0f32; 30];
        let mask = vec![255u8; 10];
        let g = chromatic_gain(&a, &b, &mask);
        assert!((g - 100.0 / 88.0).abs() < 1e-6);
    }
}
