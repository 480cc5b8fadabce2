//! The valid range of every calibration number and tunable, in one place.
//!
//! `wiperd restore`'s flags, the daemon's config and [`super::Pipeline`]
//! check their values here, so each rule and its message exist once. An
//! [`Invalid`] says which value is wrong ([`Param`]) and why; the caller names
//! it as the user wrote it, a flag ([`Param::flag`]) or a config key
//! ([`Invalid::named`]), e.g. `--focal-px: must be 85.7 to 36667 pixels ...`
//! and `camera.focal_px: must be 85.7 to 36667 pixels ...`.
//!
//! The ranges are those a real camera can have (deploy/README.md, "Limits"):
//! - frames of [`MIN_SIDE`] to [`MAX_SIDE`] pixels a side and at most
//!   [`MAX_PIXELS`] pixels (4K UHD fits), which bounds the pipeline's memory;
//! - a focal length giving a horizontal field of view of [`MIN_FOV_DEG`] to
//!   [`MAX_FOV_DEG`] degrees (a long telephoto to a wide surveillance lens);
//!   the pinhole model the paper uses has no meaning for a fisheye;
//! - |k1| at most [`MAX_ABS_K1`], and a lens curve r·(1 + k1·r²) that still
//!   rises at the frame's corners (otherwise two points of the scene land on
//!   one pixel, which no lens does);
//! - T1 a positive RGB distance up to the largest one (255·√3), T2 an
//!   existence rate in (0, 1], a search half-width in (0, [`MAX_SEARCH_RANGE_DEG`]]
//!   and a commanded pan below [`MAX_PAN_DEG`].

use serde::{Deserialize, Serialize};

/// Smallest frame side, pixels.
pub const MIN_SIDE: u32 = 16;
/// Largest frame side, pixels.
pub const MAX_SIDE: u32 = 8192;
/// Most pixels in a frame: 2²³, 4K UHD (3840×2160) and a little more. The
/// pipeline holds about 100 bytes per pixel (two frames in float, their
/// pyramid, correction tables, masks and labels; `restore` peaks at 36 MB
/// for 640×480 and 94 MB for 1280×720), so a frame at this limit needs
/// about 0.9 GB.
pub const MAX_PIXELS: u64 = 1 << 23;
/// Narrowest horizontal field of view, degrees.
pub const MIN_FOV_DEG: f64 = 1.0;
/// Widest horizontal field of view, degrees.
pub const MAX_FOV_DEG: f64 = 150.0;
/// Largest |k1| (OpenCV's normalised convention).
pub const MAX_ABS_K1: f64 = 1.0;
/// Largest T1: the RGB distance between black and white, 255·√3.
pub const MAX_T1: f32 = 441.673;
/// Largest half-width of the angle search, degrees.
pub const MAX_SEARCH_RANGE_DEG: f64 = 10.0;
/// A commanded pan must be below this in magnitude, degrees: beyond it the
/// two views share too little for the method.
pub const MAX_PAN_DEG: f64 = 45.0;

/// The camera's intrinsic model, as the paper's README defines it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    /// Image distance f, pixels.
    pub focal_px: f64,
    /// Radial distortion, OpenCV's normalised convention (0 = none).
    pub k1: f64,
    /// Correct cos⁴ shading.
    pub shading: bool,
}

/// Tunable parameters. `None` thresholds are chosen from the image pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Params {
    /// T1: RGB distance above which a pixel differs (eq. 11). `None`: automatic.
    pub t1: Option<f32>,
    /// T2: existence-rate threshold of the noise judgment. `None`: automatic.
    pub t2: Option<f32>,
    /// Half-width of the angle search around the commanded angle, degrees.
    pub search_range_deg: f64,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            t1: None,
            t2: None,
            search_range_deg: 1.0,
        }
    }
}

/// A value with a valid range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Param {
    Width,
    Height,
    FocalPx,
    K1,
    T1,
    T2,
    SearchRangeDeg,
    PanDeg,
}

impl Param {
    /// The config key (within its section) and the field's name.
    pub fn key(self) -> &'static str {
        match self {
            Param::Width => "width",
            Param::Height => "height",
            Param::FocalPx => "focal_px",
            Param::K1 => "k1",
            Param::T1 => "t1",
            Param::T2 => "t2",
            Param::SearchRangeDeg => "search_range_deg",
            Param::PanDeg => "pan_deg",
        }
    }

    /// The command-line flag, e.g. `--focal-px`.
    pub fn flag(self) -> String {
        format!("--{}", self.key().replace('_', "-"))
    }
}

/// A value outside its range. Displays as `key: reason`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {reason}", .param.key())]
pub struct Invalid {
    pub param: Param,
    /// What the value must be, and what it was: "must be ..., got ...".
    pub reason: String,
}

impl Invalid {
    fn new(param: Param, reason: String) -> Self {
        Invalid { param, reason }
    }

    /// The message with the value named as the user wrote it: a flag
    /// (`--k1`) or a config key with its section (`camera.k1`).
    pub fn named(&self, name: &str) -> String {
        format!("{name}: {}", self.reason)
    }

    /// The message naming the command-line flag.
    pub fn for_flag(&self) -> String {
        self.named(&self.param.flag())
    }
}

/// A number as a person reads it: `1e308`, not 309 digits.
pub fn show(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 || !v.is_finite() || (1e-4..1e15).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// The focal lengths, pixels, that give a `width`-pixel frame a horizontal
/// field of view from [`MAX_FOV_DEG`] down to [`MIN_FOV_DEG`].
pub fn focal_range(width: u32) -> (f64, f64) {
    let f = |fov_deg: f64| width as f64 / (2.0 * (fov_deg.to_radians() / 2.0).tan());
    (f(MAX_FOV_DEG), f(MIN_FOV_DEG))
}

/// Checks a frame size.
pub fn check_frame_size(width: u32, height: u32) -> Result<(), Invalid> {
    for (param, side) in [(Param::Width, width), (Param::Height, height)] {
        if !(MIN_SIDE..=MAX_SIDE).contains(&side) {
            return Err(Invalid::new(
                param,
                format!("must be {MIN_SIDE} to {MAX_SIDE} pixels, got {side}"),
            ));
        }
    }
    let pixels = width as u64 * height as u64;
    if pixels > MAX_PIXELS {
        return Err(Invalid::new(
            Param::Height,
            format!(
                "a {width}x{height} frame has {pixels} pixels, more than the {MAX_PIXELS} accepted (4K UHD, 3840x2160, fits)"
            ),
        ));
    }
    Ok(())
}

/// Checks a commanded pan angle, degrees.
pub fn check_pan_deg(deg: f64) -> Result<(), Invalid> {
    if deg.is_finite() && deg.abs() < MAX_PAN_DEG {
        Ok(())
    } else {
        Err(Invalid::new(
            Param::PanDeg,
            format!(
                "must be a finite angle below {MAX_PAN_DEG} degrees either way, got {}",
                show(deg)
            ),
        ))
    }
}

impl CameraModel {
    /// Checks the size, then the focal length for that width, then k1 for
    /// that focal length.
    pub fn validate(&self) -> Result<(), Invalid> {
        check_frame_size(self.width, self.height)?;
        let (lo, hi) = focal_range(self.width);
        let f = self.focal_px;
        if !(f.is_finite() && (lo..=hi).contains(&f)) {
            return Err(Invalid::new(
                Param::FocalPx,
                format!(
                    "must be {lo:.1} to {hi:.0} pixels for a frame {} pixels wide (a horizontal field of view of {MIN_FOV_DEG} to {MAX_FOV_DEG} degrees), got {}",
                    self.width,
                    show(f)
                ),
            ));
        }
        let k1 = self.k1;
        if !(k1.is_finite() && k1.abs() <= MAX_ABS_K1) {
            return Err(Invalid::new(
                Param::K1,
                format!(
                    "must be between -{MAX_ABS_K1} and {MAX_ABS_K1}, got {}",
                    show(k1)
                ),
            ));
        }
        // r_d = r·(1 + k1·r²) peaks at r_d = (2/3)/√(−3·k1) for k1 < 0; the
        // corner's distorted radius must stay below that peak.
        let corner = self.corner_radius();
        if k1 < 0.0 && -k1 * corner * corner >= 4.0 / 27.0 {
            let limit = 4.0 / 27.0 / (corner * corner);
            return Err(Invalid::new(
                Param::K1,
                format!(
                    "must be above -{limit:.3} at focal_px {} on a {}x{} frame (the lens curve must still rise at the corners), got {}",
                    show(f),
                    self.width,
                    self.height,
                    show(k1)
                ),
            ));
        }
        Ok(())
    }

    /// The frame corner's distance from the principal point, in units of f.
    fn corner_radius(&self) -> f64 {
        let (hw, hh) = (
            (self.width as f64 - 1.0) / 2.0,
            (self.height as f64 - 1.0) / 2.0,
        );
        hw.hypot(hh) / self.focal_px
    }
}

impl Params {
    /// Checks T1, T2 and the search range.
    pub fn validate(&self) -> Result<(), Invalid> {
        if let Some(t) = self.t1
            && !(t.is_finite() && t > 0.0 && t <= MAX_T1)
        {
            return Err(Invalid::new(
                Param::T1,
                format!(
                    "must be an RGB distance above 0 and at most {MAX_T1} (or left out for automatic), got {}",
                    show(t as f64)
                ),
            ));
        }
        if let Some(t) = self.t2
            && !(t.is_finite() && t > 0.0 && t <= 1.0)
        {
            return Err(Invalid::new(
                Param::T2,
                format!(
                    "must be an existence rate above 0 and at most 1 (or left out for automatic), got {}",
                    show(t as f64)
                ),
            ));
        }
        let r = self.search_range_deg;
        if !(r.is_finite() && r > 0.0 && r <= MAX_SEARCH_RANGE_DEG) {
            return Err(Invalid::new(
                Param::SearchRangeDeg,
                format!(
                    "must be above 0 and at most {MAX_SEARCH_RANGE_DEG} degrees, got {}",
                    show(r)
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn model(width: u32, height: u32, focal_px: f64, k1: f64) -> CameraModel {
        CameraModel {
            width,
            height,
            focal_px,
            k1,
            shading: false,
        }
    }

    fn refused(m: CameraModel) -> Param {
        m.validate().expect_err("refused").param
    }

    #[test]
    fn the_focal_range_is_the_field_of_view_range() {
        let (lo, hi) = focal_range(640);
        // 2·atan(w / 2f) at the two ends.
        let fov = |f: f64| (2.0 * (320.0 / f).atan()).to_degrees();
        assert!((fov(lo) - MAX_FOV_DEG).abs() < 1e-9);
        assert!((fov(hi) - MIN_FOV_DEG).abs() < 1e-9);
        assert!(model(640, 480, lo, 0.0).validate().is_ok());
        assert!(model(640, 480, hi, 0.0).validate().is_ok());
        assert!(model(640, 480, 560.0, -0.06).validate().is_ok());
    }

    #[test]
    fn impossible_calibrations_are_refused_by_name() {
        for f in [
            1.0,
            0.001,
            5e-324,
            0.0,
            -560.0,
            f64::NAN,
            f64::INFINITY,
            1e7,
        ] {
            assert_eq!(refused(model(640, 480, f, 0.0)), Param::FocalPx, "{f}");
        }
        for k1 in [1e308, -1.5, f64::NAN] {
            assert_eq!(refused(model(640, 480, 560.0, k1)), Param::K1, "{k1}");
        }
        assert_eq!(refused(model(15, 480, 560.0, 0.0)), Param::Width);
        assert_eq!(refused(model(640, 9000, 560.0, 0.0)), Param::Height);
        // Each side allowed, but too many pixels: refused before any memory.
        assert_eq!(refused(model(8192, 8192, 5000.0, 0.0)), Param::Height);
        assert!(model(3840, 2160, 3000.0, 0.0).validate().is_ok());
    }

    #[test]
    fn a_lens_curve_that_folds_inside_the_frame_is_refused() {
        // Corner at r = 1 (f = half diagonal): the fold is at k1 = −4/27.
        let (w, h) = (641u32, 481u32);
        let f = 400.0; // (320, 240) → 400
        assert!(model(w, h, f, -0.148).validate().is_ok());
        let e = model(w, h, f, -0.149).validate().unwrap_err();
        assert_eq!(e.param, Param::K1);
        assert!(e.reason.contains("-0.148"), "{}", e.reason);
        // The curve itself: just past the limit, r_d stops rising before r
        // reaches the corner's ideal radius.
        let k1 = -0.149f64;
        let peak_r = 1.0 / (-3.0 * k1).sqrt();
        let peak = peak_r * (1.0 + k1 * peak_r * peak_r);
        assert!(peak < 1.0);
    }

    #[test]
    fn messages_name_the_flag_or_the_key_and_print_numbers_shortly() {
        let e = model(640, 480, 1.0, 0.0).validate().unwrap_err();
        let m = e.for_flag();
        assert!(
            m.starts_with("--focal-px: must be 85.7 to 36668 pixels"),
            "{m}"
        );
        assert!(
            e.named("camera.focal_px")
                .starts_with("camera.focal_px: must be")
        );
        let e = model(640, 480, 560.0, 1e308).validate().unwrap_err();
        assert!(e.for_flag().ends_with("got 1e308"), "{}", e.for_flag());
        assert_eq!(Param::SearchRangeDeg.flag(), "--search-range-deg");
        assert_eq!(show(5e-324), "5e-324");
        assert_eq!(show(560.0), "560");
    }

    #[test]
    fn tunables_have_one_range() {
        let p = |t1, t2, r| Params {
            t1,
            t2,
            search_range_deg: r,
        };
        assert!(p(Some(30.0), Some(0.5), 1.0).validate().is_ok());
        assert!(p(None, Some(1.0), 10.0).validate().is_ok());
        for (bad, param) in [
            (p(Some(0.0), None, 1.0), Param::T1),
            (p(Some(500.0), None, 1.0), Param::T1),
            (p(Some(f32::NAN), None, 1.0), Param::T1),
            (p(None, Some(1.5), 1.0), Param::T2),
            (p(None, Some(0.0), 1.0), Param::T2),
            (p(None, None, 0.0), Param::SearchRangeDeg),
            (p(None, None, 10.5), Param::SearchRangeDeg),
        ] {
            assert_eq!(bad.validate().unwrap_err().param, param, "{bad:?}");
        }
        assert!(check_pan_deg(0.0).is_ok() && check_pan_deg(-44.9).is_ok());
        for bad in [45.0, -50.0, f64::NAN] {
            assert_eq!(check_pan_deg(bad).unwrap_err().param, Param::PanDeg);
        }
    }

    proptest! {
        /// Whatever is accepted can be built: a valid size, a focal inside
        /// the field-of-view range and a lens curve that rises to the corner.
        #[test]
        fn accepted_models_are_physical(
            w in 1u32..10_000, h in 1u32..10_000,
            f in prop::num::f64::ANY, k1 in prop::num::f64::ANY,
        ) {
            let m = model(w, h, f, k1);
            if m.validate().is_ok() {
                prop_assert!(w as u64 * h as u64 <= MAX_PIXELS);
                let (lo, hi) = focal_range(w);
                prop_assert!(f >= lo && f <= hi);
                let corner = m.corner_radius();
                // The derivative 1 + 3·k1·r² of r ↦ r(1 + k1·r²) stays
                // positive up to the ideal radius that reaches the corner.
                let mut r = corner;
                for _ in 0..60 {
                    let g = r * (1.0 + k1 * r * r) - corner;
                    r -= g / (1.0 + 3.0 * k1 * r * r);
                }
                prop_assert!(1.0 + 3.0 * k1 * r * r > 0.0, "k1 {k1} corner {corner}");
            }
        }
    }
}
