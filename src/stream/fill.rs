//! Fills of the glass noise from the other position's last frame (step 5 of
//! [`super::models::Models::restore`]), free functions over flat buffers.
//!
//! The source is the other position's last frame, not its model: one
//! resampling, sharp (the model is blurred by every registration), and a
//! cubic one ([`cubic`]): a bilinear sample blurs the texture it falls in.

use crate::pipeline::geometry::PanMap;

/// A fill source is at least this far from the glass, pixels: a drop's
/// soft rim, beyond the mask, is no source. (Wider, the fills that would
/// have come from clean scene are inpainted instead: guesses, worse.)
pub const SOURCE_MARGIN_PX: u32 = 1;

/// The view fills are taken from.
pub struct View<'a> {
    /// The other position's last frame, corrected RGB8.
    pub last: &'a [u8],
    /// Its brightness times this is the frame's.
    pub scale: f32,
    /// The frame's pixels to the view's.
    pub to_view: &'a PanMap,
    /// 1 where the view's pixel is no source: on or near its glass.
    pub unusable: &'a [u8],
    /// 1 where the view saw a moving object.
    pub moving: &'a [u8],
}

/// The glass is filled from the view this far around, pixels: a drop's
/// soft rim reaches beyond the mask, and the view's pixels there are
/// right. Inpainting, a guess, stays within the pipeline's
/// [`crate::pipeline::FILL_DILATION_PX`].
pub const FILL_RING_PX: u32 = 5;

/// What became of the pixels to fill.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FillCounts {
    /// Taken from the view.
    pub filled: usize,
    /// No view covers them: marked for inpainting.
    pub unknown: usize,
    /// Kept as the camera saw them: the view saw a moving object at that
    /// scene point, so the frame may be seeing it too.
    pub kept: usize,
}

/// Fills the pixels of `to_fill` (1) in `restored` (RGB8, `w`×`h`) from
/// `view`; pixels no usable view pixel covers are set in `unknown` (which
/// is otherwise left as it is).
pub fn fill_from_view(
    restored: &mut [u8],
    to_fill: &[u8],
    view: &View<'_>,
    (w, h): (usize, usize),
    unknown: &mut [u8],
) -> FillCounts {
    let (xmax, ymax) = ((w - 1) as f64, (h - 1) as f64);
    let mut counts = FillCounts::default();
    for (i, _) in to_fill.iter().enumerate().filter(|&(_, &f)| f != 0) {
        let source = view
            .to_view
            .apply((i % w) as f64, (i / w) as f64)
            .filter(|&(sx, sy)| sx >= 0.0 && sy >= 0.0 && sx <= xmax && sy <= ymax);
        let Some((sx, sy)) = source else {
            unknown[i] = 1;
            counts.unknown += 1;
            continue;
        };
        let s = sy.round() as usize * w + sx.round() as usize;
        if view.moving[s] != 0 {
            counts.kept += 1;
            continue;
        }
        if view.unusable[s] != 0 {
            unknown[i] = 1;
            counts.unknown += 1;
            continue;
        }
        let rgb = cubic(view.last, (w, h), sx as f32, sy as f32);
        for (o, v) in restored[3 * i..3 * i + 3].iter_mut().zip(rgb) {
            *o = crate::pipeline::to_u8(v * view.scale);
        }
        counts.filled += 1;
    }
    counts
}

/// Keys' cubic convolution weights (a = -1/2) of the taps at offsets -1,
/// 0, 1 and 2 from a sample at fraction `t` (0..1) past tap 0. They sum to
/// 1 and reproduce any quadratic exactly.
fn cubic_weights(t: f32) -> [f32; 4] {
    let near = |d: f32| (1.5 * d - 2.5) * d * d + 1.0;
    let far = |d: f32| ((-0.5 * d + 2.5) * d - 4.0) * d + 2.0;
    [far(1.0 + t), near(t), near(1.0 - t), far(2.0 - t)]
}

/// The cubic RGB sample of `src` (RGB8, `w`×`h`) at `(x, y)` inside the
/// frame, taps beyond its edge clamped to it. A fill is the view resampled
/// once: a bilinear sample averages the texture it falls between (the
/// frame saw it sharp), the cubic one keeps it to within its curvature.
pub fn cubic(src: &[u8], (w, h): (usize, usize), x: f32, y: f32) -> [f32; 3] {
    let (x0, y0) = (x.floor(), y.floor());
    let (wx, wy) = (cubic_weights(x - x0), cubic_weights(y - y0));
    let (x0, y0) = (x0 as isize - 1, y0 as isize - 1);
    let mut out = [0f32; 3];
    for (dy, &ky) in wy.iter().enumerate() {
        let yy = (y0 + dy as isize).clamp(0, h as isize - 1) as usize;
        for (dx, &kx) in wx.iter().enumerate() {
            let xx = (x0 + dx as isize).clamp(0, w as isize - 1) as usize;
            let p = 3 * (yy * w + xx);
            for (o, &v) in out.iter_mut().zip(&src[p..p + 3]) {
                *o += ky * kx * f32::from(v);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::geometry::principal_point;

    /// A smooth colour ramp of the ray's azimuth, seen at pan `theta`.
    fn ramp(w: usize, h: usize, f: f64, theta: f64) -> Vec<u8> {
        let (cx, _) = principal_point(w as u32, h as u32);
        (0..w * h)
            .flat_map(|i| {
                let az = ((i % w) as f64 - cx) / f;
                let az = az.atan() - theta;
                let v = 100.0 + 300.0 * az + 0.5 * (i / w) as f64;
                [v as u8, (v * 0.7) as u8, (220.0 - v) as u8]
            })
            .collect()
    }

    /// [`fill_from_view`] of `frame` (`w` wide) from `last`, `theta` away
    /// (radians, focal length `f`) and `scale` brighter, with the view's
    /// glass `unusable` and its moving objects `moving`: the counts and the
    /// pixels left to inpaint.
    fn fill_with(
        frame: &mut [u8],
        to_fill: &[u8],
        (last, scale, theta): (&[u8], f32, f64),
        (unusable, moving): (&[u8], &[u8]),
        (w, f): (usize, f64),
    ) -> (FillCounts, Vec<u8>) {
        let h = to_fill.len() / w;
        let (cx, cy) = principal_point(w as u32, h as u32);
        let view = View {
            last,
            scale,
            to_view: &PanMap::new(theta, f, cx, cy),
            unusable,
            moving,
        };
        let mut unknown = vec![0u8; w * h];
        let counts = fill_from_view(frame, to_fill, &view, (w, h), &mut unknown);
        (counts, unknown)
    }

    #[test]
    fn a_drop_is_filled_from_a_shifted_view_within_three_levels() {
        let (w, h, f) = (80usize, 60usize, 200.0);
        let theta = 3f64.to_radians();
        let clean = ramp(w, h, f, 0.0);
        // The other view, darker by half.
        let other: Vec<u8> = ramp(w, h, f, theta)
            .iter()
            .map(|&v| (v as f32 * 0.5).round() as u8)
            .collect();
        let mut frame = clean.clone();
        let mut to_fill = vec![0u8; w * h];
        for y in 20..30 {
            for x in 30..42 {
                to_fill[y * w + x] = 1;
                frame[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&[250, 250, 250]);
            }
        }
        let none = vec![0u8; w * h];
        let (counts, unknown) = fill_with(
            &mut frame,
            &to_fill,
            (&other, 2.0, theta),
            (&none, &none),
            (w, f),
        );
        assert_eq!(counts.filled, 120);
        assert!(unknown.iter().all(|&u| u == 0));
        for (i, (a, b)) in frame.iter().zip(&clean).enumerate() {
            // The ramp is quantised, then halved and doubled: a level or so each time.
            assert!(
                (*a as i16 - *b as i16).abs() <= 3,
                "pixel {}: {a} vs {b}",
                i / 3
            );
        }
    }

    #[test]
    fn the_cubic_sample_is_the_pixel_on_it_and_any_quadratic_between() {
        let (w, h) = (9usize, 7usize);
        // A quadratic in x and y (per channel), within 0..255.
        let q = |x: f32, y: f32, c: usize| {
            40.0 + 2.0 * x * x + 3.0 * y + x * y + 10.0 * c as f32 - y * y
        };
        let mut src = vec![0u8; 3 * w * h];
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    src[3 * (y * w + x) + c] = q(x as f32, y as f32, c) as u8;
                }
            }
        }
        assert!((0..w * h).all(|i| {
            let rgb = cubic(&src, (w, h), (i % w) as f32, (i / w) as f32);
            (0..3).all(|c| rgb[c] == f32::from(src[3 * i + c]))
        }));
        // Two taps from every edge, the quadratic exactly (its values are
        // whole numbers at the pixels, so the frame holds it unquantised).
        for &(x, y) in &[(2.5f32, 2.5f32), (3.25, 2.75), (4.9, 3.1), (5.0, 4.5)] {
            let rgb = cubic(&src, (w, h), x, y);
            for (c, v) in rgb.into_iter().enumerate() {
                assert!(
                    (v - q(x, y, c)).abs() < 1e-3,
                    "({x}, {y}) {c}: {v} vs {}",
                    q(x, y, c)
                );
            }
        }
        assert!((cubic_weights(0.3).iter().sum::<f32>() - 1.0).abs() < 1e-6);
        // A fraction past the edge clamps to it instead of reading past it.
        let edge = cubic(&src, (w, h), 0.0, (h - 1) as f32);
        assert_eq!(edge[0], f32::from(src[3 * (h - 1) * w]));
    }

    #[test]
    fn a_mover_in_the_view_keeps_the_pixel_and_no_source_marks_it_unknown() {
        let (w, h, f) = (40usize, 30usize, 100.0);
        // A pan of 10 px to the left: pixel x sees what the view shows at
        // about x − 10, so the frame's first columns have no source.
        let theta = -(10.0f64 / f).atan();
        let other = vec![90u8; 3 * w * h];
        let mut frame = vec![200u8; 3 * w * h];
        let mut to_fill = vec![0u8; w * h];
        let row = 15 * w;
        let (near_edge, middle, beside, on_glass) = (row + 2, row + 20, row + 30, row + 35);
        for i in [near_edge, middle, beside, on_glass] {
            to_fill[i] = 1;
        }
        // The view's object at the source of `beside`, its glass at that
        // of `on_glass`.
        let (mut moving, mut glass) = (vec![0u8; w * h], vec![0u8; w * h]);
        for dx in -1..=1 {
            moving[(row as isize + 20 + dx) as usize] = 1;
            glass[(row as isize + 25 + dx) as usize] = 1;
        }
        let (counts, unknown) = fill_with(
            &mut frame,
            &to_fill,
            (&other, 1.0, theta),
            (&glass, &moving),
            (w, f),
        );
        assert_eq!(
            counts,
            FillCounts {
                filled: 1,
                unknown: 2,
                kept: 1
            }
        );
        assert_eq!(unknown[near_edge], 1);
        assert_eq!(unknown[on_glass], 1);
        assert_eq!(unknown.iter().filter(|&&u| u != 0).count(), 2);
        assert_eq!(&frame[3 * middle..3 * middle + 3], &[90, 90, 90]);
        assert_eq!(&frame[3 * beside..3 * beside + 3], &[200, 200, 200]);
        assert_eq!(&frame[3 * on_glass..3 * on_glass + 3], &[200, 200, 200]);
    }
}
