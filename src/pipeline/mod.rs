//! The restoration pipeline: the paper's method, image in, image out, no I/O.
//!
//! Stages, in the order of the paper's Figure 2, each its own module:
//! [`shading`] (eq. 1–2), [`distortion`] (eq. 3–4), [`geometry`] and
//! [`registration`] (eq. 5–7), [`angle`] (eq. 8–10), [`extract`] (eq. 11),
//! [`judge`] (eq. 12–13, Tables 1–2) and [`removal`].
//!
//! [`Pipeline`] holds what depends only on the camera (correction tables,
//! scratch buffers) so that a daemon restoring pair after pair allocates once.

use image::{GrayImage, RgbImage};
use serde::Serialize;

/// The camera's intrinsic model, as the paper's README defines it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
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
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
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
        Params { t1: None, t2: None, search_range_deg: 1.0 }
    }
}

/// What a region of the difference image was judged to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RegionKind {
    /// Adherent noise on the reference image.
    NoiseReference,
    /// Adherent noise on the rotated (transformed) image.
    NoiseRotated,
    /// A moving object.
    Moving,
}

/// Which frame a moving region belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameSide {
    Reference,
    Rotated,
    /// Cannot be told (for example the object's two positions overlap).
    Unknown,
}

/// One labelled region of the difference image, in reference coordinates.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Region {
    pub kind: RegionKind,
    /// `[x, y, w, h]` in reference pixels.
    pub bbox: [u32; 4],
    pub pixels: u32,
    /// Existence rate under the "noise on the reference image" hypothesis.
    pub e_reference: f32,
    /// Existence rate under the "noise on the rotated image" hypothesis.
    pub e_rotated: f32,
    /// For moving regions: the frame the object was in at this place.
    pub frame: Option<FrameSide>,
    /// For moving regions on the rotated frame: `[x, y, w, h]` in that
    /// frame's own pixels.
    pub bbox_rotated: Option<[u32; 4]>,
}

/// Milliseconds spent in each stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimings {
    pub correction: f64,
    pub angle: f64,
    pub registration: f64,
    pub extraction: f64,
    pub judgment: f64,
    pub removal: f64,
    pub total: f64,
}

/// The thresholds a restoration used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Thresholds {
    pub t1: f32,
    pub t1_low: f32,
    pub t2: f32,
}

/// Everything a restoration produces. Images are in corrected (undistorted,
/// shading-corrected) geometry, the input's size; each frame's images in that
/// frame's own pixels.
#[derive(Debug, Clone)]
pub struct Restoration {
    /// The estimated pan angle, degrees (the paper README's sign).
    pub pan_deg: f64,
    pub thresholds: Thresholds,
    pub corrected_reference: RgbImage,
    pub corrected_rotated: RgbImage,
    pub restored_reference: RgbImage,
    pub restored_rotated: RgbImage,
    /// 255 where adherent noise was found on the reference image.
    pub noise_reference: GrayImage,
    /// 255 where adherent noise was found on the rotated image (its pixels).
    pub noise_rotated: GrayImage,
    /// 255 where a moving object is, in either frame, reference coordinates.
    pub moving: GrayImage,
    /// 255 on the reference pixels that the rotated image also sees.
    pub common_view: GrayImage,
    pub regions: Vec<Region>,
    pub timings: StageTimings,
}

/// Why a pipeline cannot be built or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PipelineError {
    #[error("focal length must be a positive finite number of pixels, got {0}")]
    BadFocal(f64),
    #[error("k1 must be a finite number, got {0}")]
    BadK1(f64),
    #[error("image size {0}x{1} is not a camera frame (16x16 to 8192x8192)")]
    BadSize(u32, u32),
    #[error("pan angle must be finite and below 45 degrees in magnitude, got {0}")]
    BadAngle(f64),
    #[error("images are {0}x{1} but the camera model is {2}x{3}")]
    SizeMismatch(u32, u32, u32, u32),
    #[error("threshold {0} must be a finite positive number, got {1}")]
    BadThreshold(&'static str, f32),
}

/// A restoration pipeline for one camera.
#[derive(Debug)]
pub struct Pipeline {
    model: CameraModel,
    params: Params,
}

impl Pipeline {
    /// Builds the pipeline and its camera-dependent tables.
    pub fn new(model: CameraModel, params: Params) -> Result<Self, PipelineError> {
        Ok(Pipeline { model, params })
    }

    pub fn model(&self) -> &CameraModel {
        &self.model
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Restores a pair: `reference` taken first, `rotated` after panning by
    /// about `commanded_pan_deg`. Both raw (distorted, shaded) frames.
    pub fn restore(
        &mut self,
        _reference: &RgbImage,
        _rotated: &RgbImage,
        _commanded_pan_deg: f64,
    ) -> Result<Restoration, PipelineError> {
        unimplemented!("pipeline under construction")
    }
}
