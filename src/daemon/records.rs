//! The `frames.jsonl` record and the [`OutFrame`] of each frame to write,
//! built from a captured frame and, when restored, its restoration.

use super::cycle::{Captured, Unpaired};
use super::output::{FrameRecord, Mover, MoverFrame, OutFrame, Role};
use crate::pipeline::{FrameSide, RegionKind, Restoration};
use image::{GrayImage, RgbImage};
use std::sync::Arc;
use wiperd_hal::Frame;

/// Fraction of a mask's pixels that are set.
pub fn fraction_set(mask: &GrayImage) -> f64 {
    let n = mask.as_raw().len().max(1);
    mask.as_raw().iter().filter(|&&v| v > 0).count() as f64 / n as f64
}

/// The moving objects seen in one frame of the pair, in that frame's pixels.
pub fn movers_in(restoration: &Restoration, side: FrameSide) -> Vec<Mover> {
    restoration
        .regions
        .iter()
        .filter(|r| r.kind == RegionKind::Moving)
        .filter_map(|r| {
            let frame = r.frame.unwrap_or(FrameSide::Unknown);
            let bbox = match (side, frame) {
                (FrameSide::Reference, FrameSide::Reference | FrameSide::Unknown) => Some(r.bbox),
                (FrameSide::Rotated, FrameSide::Rotated) => Some(r.bbox_rotated.unwrap_or(r.bbox)),
                (FrameSide::Rotated, FrameSide::Unknown) => r.bbox_rotated,
                _ => None,
            }?;
            Some(Mover {
                bbox,
                pixels: r.pixels,
                frame: MoverFrame::from(frame),
            })
        })
        .collect()
}

/// The record of a captured frame, before restoration fills it in.
pub fn record(captured: &Captured<Arc<Frame>>, role: Role) -> FrameRecord {
    FrameRecord {
        time: String::new(),
        cycle: captured.cycle,
        sequence: captured.frame.sequence,
        role,
        file: None,
        saved: None,
        raw_file: None,
        restored: false,
        reason: None,
        position_deg: captured.position_deg,
        commanded_pan_deg: None,
        estimated_pan_deg: None,
        noise_fraction: None,
        movers: Vec::new(),
    }
}

/// A frame written as captured, with the reason.
pub fn unrestored(captured: &Captured<Arc<Frame>>, why: Unpaired) -> OutFrame {
    let mut rec = record(captured, Role::Raw);
    rec.reason = Some(why.reason().to_string());
    OutFrame {
        image: Arc::new(captured.frame.image.clone()),
        wall_time: captured.frame.wall_time,
        record: rec,
        raw: Some(captured.frame.clone()),
        noise: None,
    }
}

/// What a restoration says about one of its frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RestoredAs {
    pub commanded_pan_deg: f64,
    pub estimated_pan_deg: f64,
    pub noise_fraction: f64,
}

/// A restored frame: `image` is its restoration, `noise` the glass noise
/// found in it.
pub fn restored(
    captured: &Captured<Arc<Frame>>,
    role: Role,
    image: &RgbImage,
    noise: &GrayImage,
    what: RestoredAs,
    movers: Vec<Mover>,
) -> OutFrame {
    let mut rec = record(captured, role);
    rec.restored = true;
    rec.commanded_pan_deg = Some(what.commanded_pan_deg);
    rec.estimated_pan_deg = Some(what.estimated_pan_deg);
    rec.noise_fraction = Some(what.noise_fraction);
    rec.movers = movers;
    OutFrame {
        image: Arc::new(image.clone()),
        wall_time: captured.frame.wall_time,
        record: rec,
        raw: Some(captured.frame.clone()),
        noise: Some(Arc::new(noise.clone())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fraction_counts_set_pixels() {
        let mut m = GrayImage::new(10, 10);
        for x in 0..10 {
            m.put_pixel(x, 0, image::Luma([255]));
        }
        assert!((fraction_set(&m) - 0.1).abs() < 1e-12);
    }
}
