//! Stage 2: lens-distortion correction with one radial coefficient (eq. 3–4).
//!
//! `k1` is OpenCV's normalised coefficient: for an ideal point x = u/f,
//! y = v/f the lens shows it at x_d = x·(1 + k1·r²), y_d = y·(1 + k1·r²),
//! r² = x² + y². Correction resamples the observed image at the distorted
//! position of every ideal pixel, so only the forward model is needed there;
//! the inverse serves tests and callers mapping observed points.

use super::geometry::principal_point;
use super::registration::sample_bilinear;
use image::{GrayImage, Rgb32FImage};

/// Where the lens shows the ideal normalised point `(x, y)`.
#[inline]
pub fn distort(x: f64, y: f64, k1: f64) -> (f64, f64) {
    let s = 1.0 + k1 * (x * x + y * y);
    (x * s, y * s)
}

/// The ideal normalised point the lens shows at `(xd, yd)`, by Newton's
/// method on the radius; `None` where the model folds over (no inverse).
pub fn undistort(xd: f64, yd: f64, k1: f64) -> Option<(f64, f64)> {
    let rd = (xd * xd + yd * yd).sqrt();
    if rd == 0.0 || k1 == 0.0 {
        return Some((xd, yd));
    }
    // Solve r·(1 + k1·r²) = rd for r.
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
    if !(r.is_finite() && r >= 0.0) || 1.0 + 3.0 * k1 * r * r <= 0.0 {
        return None;
    }
    let s = r / rd;
    Some((xd * s, yd * s))
}

/// Resamples an observed image into ideal (undistorted) geometry. Returns the
/// corrected image and the mask of pixels whose source lies inside the input.
pub fn undistort_image(src: &Rgb32FImage, focal_px: f64, k1: f64) -> (Rgb32FImage, GrayImage) {
    let (w, h) = src.dimensions();
    let (cx, cy) = principal_point(w, h);
    let mut out = Rgb32FImage::new(w, h);
    let mut valid = GrayImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (xd, yd) = distort((x as f64 - cx) / focal_px, (y as f64 - cy) / focal_px, k1);
            let (sx, sy) = (xd * focal_px + cx, yd * focal_px + cy);
            if let Some(rgb) = sample_bilinear(src.as_raw(), w, h, sx as f32, sy as f32) {
                out.put_pixel(x, y, image::Rgb(rgb));
                valid.put_pixel(x, y, image::Luma([255]));
            }
        }
    }
    (out, valid)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn undistort_inverts_distort(x in -0.7f64..0.7, y in -0.55f64..0.55, k1 in -0.25f64..0.25) {
            let (xd, yd) = distort(x, y, k1);
            let (xu, yu) = undistort(xd, yd, k1).unwrap();
            prop_assert!((xu - x).abs() < 1e-9 && (yu - y).abs() < 1e-9);
        }
    }

    #[test]
    fn barrel_distortion_pulls_points_inward() {
        let (xd, _) = distort(0.5, 0.0, -0.06);
        assert!((xd - 0.5 * (1.0 - 0.06 * 0.25)).abs() < 1e-12);
    }

    #[test]
    fn straight_line_becomes_straight_again() {
        // Render a vertical edge in ideal geometry, distort it, correct it:
        // the edge must be back at the same column on every row.
        let (w, h, f, k1) = (160u32, 120u32, 100.0, -0.15);
        let (cx, cy) = principal_point(w, h);
        let edge = 120.0;
        let observed = Rgb32FImage::from_fn(w, h, |x, y| {
            // Observed pixel → ideal point → which side of the edge.
            let (xu, _) = undistort((x as f64 - cx) / f, (y as f64 - cy) / f, k1).unwrap();
            let v = if xu * f + cx < edge { 0.0 } else { 255.0 };
            image::Rgb([v, v, v])
        });
        let (corrected, valid) = undistort_image(&observed, f, k1);
        for y in 10..h - 10 {
            let row: Vec<f32> = (0..w).map(|x| corrected.get_pixel(x, y)[0]).collect();
            let crossing = row.iter().position(|&v| v > 127.0).unwrap() as f64;
            assert!(
                (crossing - edge).abs() <= 1.0,
                "row {y}: edge at {crossing}"
            );
            assert_eq!(valid.get_pixel(80, y)[0], 255);
        }
    }
}
