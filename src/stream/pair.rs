//! Pair mode: a [`Restoration`] of two frames as the two frames' outputs.
//! The warm-up path, and the baseline the stream models are measured
//! against.

use super::masks::{fraction_set, movers_of, uncovered, warp_nearest};
use super::{FrameOutput, FrameStatus};
use crate::pipeline::Restoration;
use crate::pipeline::geometry::{PanMap, principal_point};
use image::{GrayImage, RgbImage};

/// The pair's first frame (the reference), `index` its push count.
pub fn reference_output(r: &Restoration, focal_px: f64, index: u64) -> FrameOutput {
    let (w, h) = r.corrected_reference.dimensions();
    let (cx, cy) = principal_point(w, h);
    let to_rotated = PanMap::new(r.pan_deg.to_radians(), focal_px, cx, cy);
    let images = [&r.corrected_reference, &r.restored_reference];
    output(
        index,
        images,
        &r.noise_reference,
        r.moving.clone(),
        &to_rotated,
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
    let images = [&r.corrected_rotated, &r.restored_rotated];
    output(
        index,
        images,
        &r.noise_rotated,
        moving,
        &to_reference,
        Some(r.pan_deg),
    )
}

/// One frame's output: its `[corrected, restored]` images, noise and moving
/// masks (its own pixels), and the map to the other frame's pixels (for
/// what the other view cannot cover).
fn output(
    index: u64,
    [corrected, restored]: [&RgbImage; 2],
    noise: &GrayImage,
    moving: GrayImage,
    to_other: &PanMap,
    estimated_pan_deg: Option<f64>,
) -> FrameOutput {
    let (w, h) = noise.dimensions();
    let mut inpainted = GrayImage::new(w, h);
    uncovered(noise, to_other, w as usize, h as usize, &mut inpainted);
    FrameOutput {
        index,
        status: FrameStatus::Restored,
        corrected: corrected.clone(),
        restored: restored.clone(),
        noise: noise.clone(),
        movers: movers_of(&moving),
        moving,
        inpainted,
        estimated_pan_deg,
        noise_fraction: fraction_set(noise),
        model_age: 0,
        reset: None,
    }
}
