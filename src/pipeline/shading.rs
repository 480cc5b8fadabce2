//! Stage 1: shading correction by the cos⁴ law (eq. 1–2).
//!
//! Irradiance falls off as cos⁴α with α = arctan(√(u²+v²)/f); L and D of
//! eq. 1 cancel, so correcting is a division by cos⁴α per pixel.

use super::geometry::principal_point;
use image::Rgb32FImage;

/// cos⁴α for the centred pixel `(u, v)` and image distance `f`.
///
/// cos α = f / √(f² + ρ²), hence cos⁴α = 1 / (1 + ρ²/f²)².
#[inline]
pub fn cos4(u: f64, v: f64, focal_px: f64) -> f64 {
    let q = 1.0 + (u * u + v * v) / (focal_px * focal_px);
    1.0 / (q * q)
}

/// Divides every pixel of `img` by cos⁴α: undoes the lens's vignetting.
pub fn correct_shading(img: &mut Rgb32FImage, focal_px: f64) {
    scale_by_cos4(img, focal_px, true);
}

/// Multiplies every pixel by cos⁴α: the forward model, for tests.
pub fn apply_shading(img: &mut Rgb32FImage, focal_px: f64) {
    scale_by_cos4(img, focal_px, false);
}

fn scale_by_cos4(img: &mut Rgb32FImage, focal_px: f64, divide: bool) {
    let (w, h) = img.dimensions();
    let (cx, cy) = principal_point(w, h);
    for (y, row) in img.as_mut().chunks_exact_mut(3 * w as usize).enumerate() {
        let v = y as f64 - cy;
        for (x, px) in row.chunks_exact_mut(3).enumerate() {
            let c = cos4(x as f64 - cx, v, focal_px);
            let g = if divide { 1.0 / c } else { c } as f32;
            px.iter_mut().for_each(|p| *p *= g);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cos4_matches_the_angle_definition() {
        let f = 560.0;
        for &(u, v) in &[
            (0.0f64, 0.0f64),
            (300.0, 0.0),
            (-200.0, 150.0),
            (320.0, 240.0),
        ] {
            let alpha = (u * u + v * v).sqrt().atan2(f);
            assert!((cos4(u, v, f) - alpha.cos().powi(4)).abs() < 1e-12);
        }
    }

    #[test]
    fn correction_undoes_vignetting() {
        let mut img = Rgb32FImage::from_pixel(64, 48, image::Rgb([100.0, 50.0, 200.0]));
        apply_shading(&mut img, 40.0);
        // The corner is noticeably darker than the centre before correction.
        assert!(img.get_pixel(0, 0)[0] < 70.0);
        correct_shading(&mut img, 40.0);
        for p in img.pixels() {
            assert!((p[0] - 100.0).abs() < 1e-3 && (p[2] - 200.0).abs() < 1e-3);
        }
    }
}
