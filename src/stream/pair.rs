//! Pair mode: a [`Restoration`] of two frames as the two frames' outputs.
//! The warm-up path, and the baseline the stream models are measured
//! against.

use super::masks::{fraction_set, movers_of, uncovered, warp_nearest};
use super::{FrameOutput, FrameStatus};
use crate::pipeline::Restoration;
use crate::pipeline::geometry::{PanMap, principal_point};
use image::GrayImage;

/// The pair's first frame (the reference), `index` its push count.
pub fn reference_output(r: &Restoration, focal_px: f64, index: u64) -> FrameOutput {
    let (w, h) = r.corrected_reference.dimensions();
    let (cx, cy) = principal_point(w, h);
    let to_rotated = PanMap::new(r.pan_deg.to_radians(), focal_px, cx, cy);
    let mut inpainted = GrayImage::new(w, h);
    uncovered(
        &r.noise_reference,
        &to_rotated,
        w as usize,
        h as usize,
        &mut inpainted,
    );
    FrameOutput {
        index,
        status: FrameStatus::Restored,
        corrected: r.corrected_reference.clone(),
        restored: r.restored_reference.clone(),
        noise: r.noise_reference.clone(),
        movers: movers_of(&r.moving),
        moving: r.moving.clone(),
        inpainted,
        estimated_pan_deg: None,
        noise_fraction: fraction_set(&r.noise_reference),
        model_age: 0,
        reset: None,
    }
}

/// The pair's second frame (the rotated one): its masks in its own pixels.
pub fn rotated_output(r: &Restoration, focal_px: f64, index: u64) -> FrameOutput {
    let (w, h) = r.corrected_rotated.dimensions();
    let (cx, cy) = principal_point(w, h);
    let theta = r.pan_deg.to_radians();
    let to_reference = PanMap::inverse(theta, focal_px, cx, cy);
    let mut moving = GrayImage::new(w, h);
    warp_nearest(
        &r.moving,
        &to_reference,
        w as usize,
        h as usize,
        &mut moving,
    );
    let mut inpainted = GrayImage::new(w, h);
    uncovered(
        &r.noise_rotated,
        &to_reference,
        w as usize,
        h as usize,
        &mut inpainted,
    );
    FrameOutput {
        index,
        status: FrameStatus::Restored,
        corrected: r.corrected_rotated.clone(),
        restored: r.restored_rotated.clone(),
        noise: r.noise_rotated.clone(),
        movers: movers_of(&moving),
        moving,
        inpainted,
        estimated_pan_deg: Some(r.pan_deg),
        noise_fraction: fraction_set(&r.noise_rotated),
        model_age: 0,
        reset: None,
    }
}
