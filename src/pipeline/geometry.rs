//! Pixel geometry of the paper: the principal point, and the pan homography
//! (eq. 5–6).
//!
//! Pixel (x, y) has centred coordinates u = x − (W−1)/2, v = y − (H−1)/2.

use nalgebra::{Matrix3, Vector3};

/// The principal point of a `width`×`height` image: its centre.
pub fn principal_point(width: u32, height: u32) -> (f64, f64) {
    ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0)
}

/// The map from reference pixels to rotated-image pixels for a camera that
/// panned by θ about the vertical axis through its lens centre (eq. 5–6).
///
/// Stored as the homography `K·R_y(θ)ᵀ·K⁻¹` in *pixel* coordinates (principal
/// point folded in), so that the inner loops need one division per pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PanMap {
    /// Row-major 3×3 homography, reference pixel → rotated pixel.
    pub h: [f64; 9],
}

/// The pan map both ways: where a reference pixel's twin lies on the rotated
/// frame (`map`, M) and back (`inverse`, M⁻¹).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Twins {
    pub map: PanMap,
    pub inverse: PanMap,
}

impl Twins {
    /// Both maps for pan `theta_rad`, image distance `focal_px`, principal
    /// point `(cx, cy)`.
    pub fn new(theta_rad: f64, focal_px: f64, cx: f64, cy: f64) -> Twins {
        Twins {
            map: PanMap::new(theta_rad, focal_px, cx, cy),
            inverse: PanMap::inverse(theta_rad, focal_px, cx, cy),
        }
    }
}

impl PanMap {
    /// The map for pan `theta_rad`, image distance `focal_px`, principal
    /// point `(cx, cy)`.
    pub fn new(theta_rad: f64, focal_px: f64, cx: f64, cy: f64) -> PanMap {
        PanMap::from_matrix(&pixel_homography(theta_rad, focal_px, cx, cy))
    }

    /// The inverse map: rotated pixel → reference pixel (a pan by −θ).
    pub fn inverse(theta_rad: f64, focal_px: f64, cx: f64, cy: f64) -> PanMap {
        PanMap::new(-theta_rad, focal_px, cx, cy)
    }

    fn from_matrix(m: &Matrix3<f64>) -> PanMap {
        let mut h = [0.0; 9];
        for r in 0..3 {
            for c in 0..3 {
                h[r * 3 + c] = m[(r, c)];
            }
        }
        PanMap { h }
    }

    /// Maps pixel `(x, y)`; `None` where the ray points behind the camera.
    #[inline]
    pub fn apply(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let h = &self.h;
        let w = h[6] * x + h[7] * y + h[8];
        if w <= 1e-9 {
            return None;
        }
        Some((
            (h[0] * x + h[1] * y + h[2]) / w,
            (h[3] * x + h[4] * y + h[5]) / w,
        ))
    }
}

/// Eq. 5–6 in centred coordinates, as the paper writes them: the rotated-image
/// point `(u2, v2)` that sees what reference point `(u1, v1)` sees.
pub fn pan_eq56(u1: f64, v1: f64, theta_rad: f64, focal_px: f64) -> Option<(f64, f64)> {
    let t = theta_rad.tan();
    let den = focal_px - u1 * t;
    if den <= 1e-9 {
        return None;
    }
    let u2 = focal_px * (u1 + focal_px * t) / den;
    let v2 = focal_px * v1 * (1.0 + t * t).sqrt() / den;
    Some((u2, v2))
}

/// `K·R_y(θ)ᵀ·K⁻¹` with `K` the pinhole intrinsics (focal `f`, principal
/// point `(cx, cy)`), and `R_y(θ) = [[cosθ,0,−sinθ],[0,1,0],[sinθ,0,cosθ]]`.
pub fn pixel_homography(theta_rad: f64, focal_px: f64, cx: f64, cy: f64) -> Matrix3<f64> {
    let k = Matrix3::new(focal_px, 0.0, cx, 0.0, focal_px, cy, 0.0, 0.0, 1.0);
    let k_inv = Matrix3::new(
        1.0 / focal_px,
        0.0,
        -cx / focal_px,
        0.0,
        1.0 / focal_px,
        -cy / focal_px,
        0.0,
        0.0,
        1.0,
    );
    let (s, c) = theta_rad.sin_cos();
    let r = Matrix3::new(c, 0.0, -s, 0.0, 1.0, 0.0, s, 0.0, c);
    k * r.transpose() * k_inv
}

/// Applies a 3×3 homography to a pixel, for tests and one-off mappings.
pub fn apply_homography(m: &Matrix3<f64>, x: f64, y: f64) -> (f64, f64) {
    let p = m * Vector3::new(x, y, 1.0);
    (p.x / p.z, p.y / p.z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn centre_maps_to_f_tan_theta() {
        // At u1 = 0, u2 = f·tanθ: for θ > 0 the scene shows further right.
        let th = 5f64.to_radians();
        let (u2, v2) = pan_eq56(0.0, 0.0, th, 560.0).unwrap();
        assert!((u2 - 560.0 * th.tan()).abs() < 1e-9);
        assert!(v2.abs() < 1e-12);
        assert!(u2 > 0.0);
    }

    #[test]
    fn inverse_undoes_forward() {
        let (cx, cy) = principal_point(640, 480);
        let th = 5.3f64.to_radians();
        let fwd = PanMap::new(th, 560.0, cx, cy);
        let inv = PanMap::inverse(th, 560.0, cx, cy);
        for &(x, y) in &[(0.0, 0.0), (100.5, 300.0), (639.0, 479.0), (320.0, 10.0)] {
            let (x2, y2) = fwd.apply(x, y).unwrap();
            let (x1, y1) = inv.apply(x2, y2).unwrap();
            assert!((x1 - x).abs() < 1e-9 && (y1 - y).abs() < 1e-9);
        }
    }

    proptest! {
        /// Eq. 5–6 and the homography K·R_y(θ)ᵀ·K⁻¹ are the same map.
        #[test]
        fn eq56_agrees_with_homography(
            u1 in -400.0f64..400.0, v1 in -300.0f64..300.0,
            deg in -30.0f64..30.0, f in 300.0f64..1500.0,
        ) {
            let th = deg.to_radians();
            let (cx, cy) = (319.5, 239.5);
            if let Some((u2, v2)) = pan_eq56(u1, v1, th, f) {
                let m = pixel_homography(th, f, cx, cy);
                let (x2, y2) = apply_homography(&m, u1 + cx, v1 + cy);
                prop_assert!((x2 - cx - u2).abs() < 1e-6 * (1.0 + u2.abs()));
                prop_assert!((y2 - cy - v2).abs() < 1e-6 * (1.0 + v2.abs()));
                let p = PanMap::new(th, f, cx, cy).apply(u1 + cx, v1 + cy).unwrap();
                prop_assert!((p.0 - x2).abs() < 1e-6 && (p.1 - y2).abs() < 1e-6);
            }
        }
    }
}
