//! The camera model calibration fits: a pinhole of image distance `f` with
//! one radial coefficient `k1` (OpenCV's normalised convention, as
//! [`crate::pipeline::distortion`]), principal point at the image centre,
//! turning about the vertical axis through the lens centre.
//!
//! At pan φ the ideal normalised point (x, y) looks along R_y(φ)·(x, y, 1)
//! (the paper's convention: φ > 0 turns left, the scene moves right). So the
//! point seen at (xa, ya) from pan φa is seen from pan φb along
//! R_y(φa − φb)·(xa, ya, 1).

use crate::pipeline::distortion::{distort, undistort};

/// Intrinsics in pixels of one pyramid level's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lens {
    pub focal_px: f64,
    pub k1: f64,
    /// Principal point, pixels.
    pub cx: f64,
    pub cy: f64,
}

impl Lens {
    /// The ideal normalised point the lens shows at pixel `(px, py)`.
    pub fn ideal(&self, px: f64, py: f64) -> Option<(f64, f64)> {
        undistort(
            (px - self.cx) / self.focal_px,
            (py - self.cy) / self.focal_px,
            self.k1,
        )
    }

    /// The pixel where the lens shows the ideal normalised point `(x, y)`.
    pub fn pixel(&self, x: f64, y: f64) -> (f64, f64) {
        let (xd, yd) = distort(x, y, self.k1);
        (xd * self.focal_px + self.cx, yd * self.focal_px + self.cy)
    }

    /// Where the scene point seen at pixel `(px, py)` from pan `from_rad`
    /// shows from pan `to_rad`; `None` behind the camera or where the lens
    /// model has no inverse.
    pub fn transfer(&self, from_rad: f64, to_rad: f64, px: f64, py: f64) -> Option<(f64, f64)> {
        let (x, y) = self.ideal(px, py)?;
        let (s, c) = (from_rad - to_rad).sin_cos();
        // R_y(α)·(x, y, 1) with R_y(α) = [[c, 0, −s], [0, 1, 0], [s, 0, c]].
        let (dx, dz) = (c * x - s, s * x + c);
        if dz <= 1e-6 {
            return None;
        }
        let (xb, yb) = (dx / dz, y / dz);
        // Beyond the fold of the lens curve the model means nothing.
        if 1.0 + 3.0 * self.k1 * (xb * xb + yb * yb) <= 0.0 {
            return None;
        }
        Some(self.pixel(xb, yb))
    }

    /// The same lens on a frame downscaled by `scale` (2 per pyramid level):
    /// pixel p at full size is (p + ½)/scale − ½ there.
    pub fn scaled(&self, scale: f64) -> Lens {
        Lens {
            focal_px: self.focal_px / scale,
            k1: self.k1,
            cx: (self.cx + 0.5) / scale - 0.5,
            cy: (self.cy + 0.5) / scale - 0.5,
        }
    }
}

/// Full-size pixel → pixel of a frame downscaled by `scale`.
pub fn to_level(p: f64, scale: f64) -> f64 {
    (p + 0.5) / scale - 0.5
}

/// Pixel of a frame downscaled by `scale` → full-size pixel.
pub fn from_level(p: f64, scale: f64) -> f64 {
    (p + 0.5) * scale - 0.5
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::geometry::{pan_eq56, principal_point};
    use proptest::prelude::*;

    fn lens(f: f64, k1: f64) -> Lens {
        let (cx, cy) = principal_point(640, 480);
        Lens {
            focal_px: f,
            k1,
            cx,
            cy,
        }
    }

    proptest! {
        /// Without distortion, from pan 0 to pan θ is eq. 5–6.
        #[test]
        fn transfer_without_distortion_is_eq56(
            u in -300.0f64..300.0, v in -220.0f64..220.0,
            deg in -12.0f64..12.0, f in 400.0f64..900.0,
        ) {
            let l = lens(f, 0.0);
            let th = deg.to_radians();
            let (x2, y2) = l.transfer(0.0, th, u + l.cx, v + l.cy).unwrap();
            let (u2, v2) = pan_eq56(u, v, th, f).unwrap();
            prop_assert!((x2 - l.cx - u2).abs() < 1e-6 && (y2 - l.cy - v2).abs() < 1e-6);
        }

        /// There and back is the identity, with distortion, between any pans.
        #[test]
        fn transfer_round_trips(
            px in 40.0f64..600.0, py in 40.0f64..440.0,
            a in -10.0f64..10.0, b in -10.0f64..10.0, k1 in -0.12f64..0.05,
        ) {
            let l = lens(560.0, k1);
            let (ra, rb) = (a.to_radians(), b.to_radians());
            let (qx, qy) = l.transfer(ra, rb, px, py).unwrap();
            let (x, y) = l.transfer(rb, ra, qx, qy).unwrap();
            prop_assert!((x - px).abs() < 1e-6 && (y - py).abs() < 1e-6);
        }
    }

    #[test]
    fn a_scaled_lens_maps_scaled_pixels() {
        let l = lens(560.0, -0.08);
        let half = l.scaled(2.0);
        let (x, y) = l.transfer(0.0, 0.1, 500.0, 100.0).unwrap();
        let (xh, yh) = half
            .transfer(0.0, 0.1, to_level(500.0, 2.0), to_level(100.0, 2.0))
            .unwrap();
        assert!((from_level(xh, 2.0) - x).abs() < 1e-9);
        assert!((from_level(yh, 2.0) - y).abs() < 1e-9);
        // The principal point stays the image centre of the smaller frame.
        assert!((half.cx - 159.5).abs() < 1e-12 && (half.cy - 119.5).abs() < 1e-12);
    }
}
