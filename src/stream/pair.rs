//! Pair mode: a [`Restoration`] of two frames as the two frames' outputs,
//! the warm-up path. Its noise and moving masks are reported, its fills
//! withheld: the frames go out as corrected
//! ([`WithheldReason::ModelsYoung`]).

use super::masks::{fraction_set, movers_of, warp_nearest};
use super::{FrameOutput, FrameStatus, WithheldReason};
use crate::pipeline::Restoration;
use crate::pipeline::geometry::{PanMap, principal_point};
use image::{GrayImage, RgbImage};

/// The pair's first frame (the reference), `index` its push count.
pub fn reference_output(r: &Restoration, index: u64) -> FrameOutput {
    output(
        index,
        &r.corrected_reference,
        &r.noise_reference,
        r.moving.clone(),
        None,
    )
}

/// The pair's second frame (the rotated one): its masks in its own pixels.
pub fn rotated_output(r: &Restoration, focal_px: f64, index: u64) -> FrameOutput {
    let (w, h) = r.corrected_rotated.dimensions();
    let (cx, cy) = principal_point(w, h);
    let to_reference = PanMap::inverse(r.pan_deg.to_radians(), focal_px, cx, cy);
    let mut moving = GrayImage::new(w, h);
    warp_nearest(
        &r.moving,
        &to_reference,
        w as usize,
        h as usize,
        &mut moving,
    );
    output(
        index,
        &r.corrected_rotated,
        &r.noise_rotated,
        moving,
        Some(r.pan_deg),
    )
}

/// One frame's output: its corrected image (passed through), its noise and
/// moving masks (its own pixels).
fn output(
    index: u64,
    corrected: &RgbImage,
    noise: &GrayImage,
    moving: GrayImage,
    estimated_pan_deg: Option<f64>,
) -> FrameOutput {
    let (w, h) = noise.dimensions();
    FrameOutput {
        index,
        status: FrameStatus::Restored,
        corrected: corrected.clone(),
        restored: corrected.clone(),
        fills_withheld: Some(WithheldReason::ModelsYoung),
        noise: noise.clone(),
        movers: movers_of(&moving),
        moving,
        inpainted: GrayImage::new(w, h),
        estimated_pan_deg,
        noise_fraction: fraction_set(noise),
        model_age: 0,
        reset: None,
    }
}
