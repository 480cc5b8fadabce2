//! Image operations of the stream models, free functions over flat buffers
//! (interleaved RGB, one mask byte per pixel).

use crate::pipeline::geometry::PanMap;

/// Bilinear resampling of an interleaved RGB image through `to_src` (output
/// pixel → source pixel), times `scale`. Where the source point leaves the
/// frame, `out` is 0 and `valid` 0; elsewhere `valid` is 1.
pub fn warp_rgb<T: Copy + Into<f32>>(
    src: &[T],
    to_src: &PanMap,
    scale: f32,
    (w, h): (usize, usize),
    out: &mut [f32],
    valid: &mut [u8],
) {
    assert_eq!(src.len(), 3 * w * h);
    assert_eq!(out.len(), 3 * w * h);
    assert_eq!(valid.len(), w * h);
    let (xmax, ymax) = ((w - 1) as f64, (h - 1) as f64);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let o = &mut out[3 * i..3 * i + 3];
            match to_src.apply(x as f64, y as f64) {
                Some((sx, sy)) if sx >= 0.0 && sy >= 0.0 && sx <= xmax && sy <= ymax => {
                    let rgb = bilinear(src, w, sx as f32, sy as f32);
                    for c in 0..3 {
                        o[c] = rgb[c] * scale;
                    }
                    valid[i] = 1;
                }
                _ => {
                    o.fill(0.0);
                    valid[i] = 0;
                }
            }
        }
    }
}

/// The bilinear RGB sample of `src` (`w` wide) at `(x, y)`, inside the frame.
#[inline]
pub fn bilinear<T: Copy + Into<f32>>(src: &[T], w: usize, x: f32, y: f32) -> [f32; 3] {
    let h = src.len() / (3 * w);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let at = |xx: usize, yy: usize, c: usize| -> f32 { src[3 * (yy * w + xx) + c].into() };
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let top = at(x0, y0, c) + (at(x1, y0, c) - at(x0, y0, c)) * fx;
        let bottom = at(x0, y1, c) + (at(x1, y1, c) - at(x0, y1, c)) * fx;
        *o = top + (bottom - top) * fy;
    }
    out
}

/// The 3×3 box mean of `src` into `dst`, `tmp` as scratch (all `w·h`).
/// Border pixels average the neighbours that exist.
pub fn box3(src: &[f32], tmp: &mut [f32], dst: &mut [f32], w: usize, h: usize) {
    dst.copy_from_slice(src);
    box3_in_place(dst, tmp, w, h);
}

/// [`box3`] in place: `buf` becomes its own 3×3 box mean.
pub fn box3_in_place(buf: &mut [f32], tmp: &mut [f32], w: usize, h: usize) {
    assert!(buf.len() == w * h && tmp.len() == w * h);
    for (r, t) in buf.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
        for (x, o) in t.iter_mut().enumerate() {
            let (a, b) = (x.saturating_sub(1), (x + 1).min(w - 1));
            *o = (r[a..=b].iter().sum::<f32>()) / (b - a + 1) as f32;
        }
    }
    for y in 0..h {
        let (a, b) = (y.saturating_sub(1), (y + 1).min(h - 1));
        for x in 0..w {
            let mut s = 0.0;
            for yy in a..=b {
                s += tmp[yy * w + x];
            }
            buf[y * w + x] = s / (b - a + 1) as f32;
        }
    }
}

/// The median of `values` (reordered); `None` when empty.
pub fn median(values: &mut [f32]) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f32::total_cmp);
    Some(*m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn no_pan_warps_to_the_same_image() {
        let (w, h) = (7, 5);
        let src: Vec<u8> = (0..3 * w * h).map(|i| (i * 7 % 251) as u8).collect();
        let mut out = vec![0.0; 3 * w * h];
        let mut valid = vec![9; w * h];
        warp_rgb(
            &src,
            &PanMap::new(0.0, 20.0, 3.0, 2.0),
            2.0,
            (w, h),
            &mut out,
            &mut valid,
        );
        for (o, s) in out.iter().zip(&src) {
            assert!((o - 2.0 * *s as f32).abs() < 1e-3);
        }
        assert!(valid.iter().all(|&v| v == 1));
    }

    proptest! {
        #[test]
        fn bilinear_is_exact_on_planes(a in -3.0f32..3.0, b in -3.0f32..3.0, x in 0.0f32..9.0, y in 0.0f32..5.0) {
            // A linear ramp is reproduced exactly between the samples.
            let (w, h) = (10, 6);
            let src: Vec<f32> = (0..w * h)
                .flat_map(|i| {
                    let v = 100.0 + a * (i % w) as f32 + b * (i / w) as f32;
                    [v, v, v]
                })
                .collect();
            let got = bilinear(&src, w, x, y);
            prop_assert!((got[1] - (100.0 + a * x + b * y)).abs() < 1e-3);
        }

        #[test]
        fn box3_keeps_constants_and_the_mean_range(vals in proptest::collection::vec(0.0f32..100.0, 48)) {
            let (w, h) = (8, 6);
            let mut tmp = vec![0.0; w * h];
            let mut dst = vec![0.0; w * h];
            box3(&vals, &mut tmp, &mut dst, w, h);
            let (lo, hi) = vals.iter().fold((f32::MAX, f32::MIN), |(l, u), &v| (l.min(v), u.max(v)));
            for d in &dst {
                prop_assert!(*d >= lo - 1e-3 && *d <= hi + 1e-3);
            }
            box3(&[5.0; 48], &mut tmp, &mut dst, w, h);
            prop_assert!(dst.iter().all(|&d| (d - 5.0).abs() < 1e-5));
        }
    }

    #[test]
    fn median_is_the_middle_value() {
        assert_eq!(median(&mut [5.0, 1.0, 3.0]), Some(3.0));
        assert_eq!(median(&mut []), None);
    }
}
