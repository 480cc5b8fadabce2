//! The stateful stream restorer: fed the camera's frames one at a time, with
//! their commanded pan positions, it restores each one and keeps what the
//! stream taught it (issue 13).
//!
//! Every pushed frame gets exactly one [`FrameOutput`], in push order. The
//! first frame of a chain waits for its partner, so that the first pair
//! restores both frames, as the pair pipeline does; every later frame is
//! restored on arrival.
//!
//! No I/O, no clocks, no randomness: the same frames pushed in the same order
//! give byte-identical outputs (`wiperd replay` and the daemon rely on it).

pub mod buffers;
mod fill;
pub mod glass;
mod masks;
mod models;
mod pair;
pub mod scene;

use crate::pipeline::{
    CameraModel, MIN_MOVER_FRACTION, Params, Pipeline, PipelineError, Restoration,
};
use image::{GrayImage, RgbImage};
use serde::Serialize;
use std::fmt;

pub use masks::movers_of;

/// Two commanded positions closer than this are the same position: the pan
/// unit did not move, and a pair of them has no parallax to tell glass from
/// scene.
pub const MIN_PAN_DEG: f64 = 0.5;
/// Largest pan between two frames the pipeline accepts, degrees.
pub const MAX_PAN_DEG: f64 = 45.0;

/// One captured frame, as pushed.
#[derive(Debug, Clone, Copy)]
pub struct StreamFrame<'a> {
    /// The raw captured frame (distorted, shaded), the camera's size.
    pub image: &'a RgbImage,
    /// The commanded pan position, degrees; `None` = unknown.
    pub position_deg: Option<f64>,
}

/// Why a frame was passed through unrestored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PassReason {
    /// A chain of one frame: no partner came before the chain ended.
    Alone,
    /// Its partner was taken at the same position (the pan unit did not move).
    NoPan,
    /// Its pan position is unknown.
    UnknownPosition,
    /// Its partner is too far away (45° or more).
    PanOutOfRange,
    /// The pipeline refused the pair.
    RestoreFailed,
}

impl PassReason {
    /// A stable snake_case code, for logs and reports.
    pub fn code(self) -> &'static str {
        match self {
            PassReason::Alone => "alone",
            PassReason::NoPan => "no_pan",
            PassReason::UnknownPosition => "unknown_position",
            PassReason::PanOutOfRange => "pan_out_of_range",
            PassReason::RestoreFailed => "restore_failed",
        }
    }
}

impl fmt::Display for PassReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PassReason::Alone => "no partner frame before the chain ended",
            PassReason::NoPan => "taken at the same position as its partner",
            PassReason::UnknownPosition => "its pan position is unknown",
            PassReason::PanOutOfRange => "its partner is 45 degrees or more away",
            PassReason::RestoreFailed => "the pipeline refused the pair",
        })
    }
}

/// Why a restored frame's noise was found and reported but not replaced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WithheldReason {
    /// The first pair of a chain: two frames cannot tell a drop from a
    /// person whose motion cancels the pan, so nothing is replaced until
    /// the glass model has seen more frames.
    ModelsYoung,
}

impl WithheldReason {
    /// A stable snake_case code, for logs and reports.
    pub fn code(self) -> &'static str {
        match self {
            WithheldReason::ModelsYoung => "models_young",
        }
    }
}

impl fmt::Display for WithheldReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            WithheldReason::ModelsYoung => {
                "first pair of a chain: noise reported, nothing replaced until the glass model has the evidence"
            }
        })
    }
}

/// What became of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameStatus {
    Restored,
    PassedThrough(PassReason),
}

/// Why the models were dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ResetReason {
    /// The camera was opened again.
    CameraReopened,
    /// The frame size or format changed.
    FormatChange,
    /// Two frames in a row at the same position: the pan unit did not move.
    PanDidNotMove,
    /// The exposure jumped (a light switched on or off).
    ExposureJump,
    /// The scene jumped (the camera was knocked or moved).
    SceneJump,
    /// Asked for by the caller for another reason.
    Requested,
}

impl ResetReason {
    /// A stable snake_case code, for logs and reports.
    pub fn code(self) -> &'static str {
        match self {
            ResetReason::CameraReopened => "camera_reopened",
            ResetReason::FormatChange => "format_change",
            ResetReason::PanDidNotMove => "pan_did_not_move",
            ResetReason::ExposureJump => "exposure_jump",
            ResetReason::SceneJump => "scene_jump",
            ResetReason::Requested => "requested",
        }
    }
}

impl fmt::Display for ResetReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ResetReason::CameraReopened => "the camera was opened again",
            ResetReason::FormatChange => "the frame format changed",
            ResetReason::PanDidNotMove => "the pan unit did not move between two frames",
            ResetReason::ExposureJump => "the exposure jumped",
            ResetReason::SceneJump => "the scene jumped (camera knocked or moved?)",
            ResetReason::Requested => "reset requested",
        })
    }
}

/// A moving object of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct MoverBox {
    /// `[x, y, w, h]` in the frame's corrected pixels.
    pub bbox: [u32; 4],
    pub pixels: u32,
}

/// Everything the restorer says about one frame. Images are in the frame's
/// corrected (undistorted, shading-corrected) pixels.
#[derive(Debug, Clone)]
pub struct FrameOutput {
    /// 0-based count of pushes since [`StreamRestorer::new`] (not reset by
    /// [`StreamRestorer::reset`]).
    pub index: u64,
    pub status: FrameStatus,
    /// The input, corrected.
    pub corrected: RgbImage,
    /// The restoration; equal to `corrected` where nothing was replaced.
    pub restored: RgbImage,
    /// Noise found and reported but nothing replaced, and why (`restored`
    /// is `corrected`).
    pub fills_withheld: Option<WithheldReason>,
    /// 255 = glass noise.
    pub noise: GrayImage,
    /// 255 = moving objects.
    pub moving: GrayImage,
    /// 255 = noise no view covered, inpainted.
    pub inpainted: GrayImage,
    pub movers: Vec<MoverBox>,
    /// Pan from the previous frame to this one, estimated, degrees.
    pub estimated_pan_deg: Option<f64>,
    /// Fraction of the frame's pixels that are glass noise.
    pub noise_fraction: f64,
    /// Frames of evidence in the glass model (0 = pair mode).
    pub model_age: u32,
    /// The models were dropped just before this frame, and why (for the
    /// caller's log). Resets by [`StreamRestorer::reset`] are reported too.
    pub reset: Option<ResetReason>,
}

/// What the caller acts on when a push is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamErrorKind {
    /// The frame does not fit the camera model: rebuild the restorer.
    WrongFormat,
    /// The frame's metadata is not usable.
    BadInput,
}

/// Why a frame was refused. A refused frame leaves the restorer as it was
/// (it gets no output, and the held frame stays held).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StreamError {
    #[error(
        "frame is {0}x{1} but the camera model is {2}x{3}: flush, then build a restorer for the new size"
    )]
    SizeMismatch(u32, u32, u32, u32),
    #[error("pan position must be a finite number of degrees, got {0}")]
    BadPosition(f64),
}

impl StreamError {
    pub fn kind(&self) -> StreamErrorKind {
        match self {
            StreamError::SizeMismatch(..) => StreamErrorKind::WrongFormat,
            StreamError::BadPosition(_) => StreamErrorKind::BadInput,
        }
    }
}

/// A frame kept for pairing: its raw image and where it was taken.
#[derive(Debug)]
struct Kept {
    image: RgbImage,
    position_deg: f64,
    index: u64,
}

/// The stateful restorer of one camera's stream.
#[derive(Debug)]
pub struct StreamRestorer {
    pipeline: Pipeline,
    /// The first frame of a chain, waiting for its partner (output pending).
    held: Option<Kept>,
    /// The previous frame of the chain (already output): the next frame's
    /// partner.
    last: Option<Kept>,
    /// The held frame belongs to a stream before a reset: the next push
    /// passes it through instead of pairing it.
    held_is_stale: bool,
    /// A reset not yet reported in an output.
    pending_reset: Option<ResetReason>,
    next_index: u64,
    restoration: Restoration,
    models: models::Models,
    corrected: RgbImage,
}

impl StreamRestorer {
    pub fn new(model: CameraModel, params: Params) -> Result<Self, PipelineError> {
        Ok(StreamRestorer {
            pipeline: Pipeline::new(model, params)?,
            held: None,
            last: None,
            held_is_stale: false,
            pending_reset: None,
            next_index: 0,
            restoration: Restoration::default(),
            models: models::Models::new(model.width, model.height, model.focal_px),
            corrected: RgbImage::default(),
        })
    }

    pub fn model(&self) -> &CameraModel {
        self.pipeline.model()
    }

    /// Takes one frame. Every pushed frame gets exactly one [`FrameOutput`],
    /// in push order, either from this call or a later push or flush. At
    /// most one frame is held.
    pub fn push(&mut self, frame: StreamFrame<'_>) -> Result<Vec<FrameOutput>, StreamError> {
        let m = *self.pipeline.model();
        if frame.image.dimensions() != (m.width, m.height) {
            return Err(StreamError::SizeMismatch(
                frame.image.width(),
                frame.image.height(),
                m.width,
                m.height,
            ));
        }
        if let Some(p) = frame.position_deg
            && !p.is_finite()
        {
            return Err(StreamError::BadPosition(p));
        }
        let index = self.next_index;
        self.next_index += 1;
        let mut outputs = Vec::new();
        if self.held_is_stale {
            outputs.extend(self.flush_held(PassReason::Alone));
        }
        let Some(position_deg) = frame.position_deg else {
            outputs.extend(self.flush_held(PassReason::Alone));
            self.last = None;
            outputs.push(self.passed_through(frame.image, index, PassReason::UnknownPosition));
            return Ok(outputs);
        };
        let this = Kept {
            image: frame.image.clone(),
            position_deg,
            index,
        };
        let Some(partner) = self.held.as_ref().or(self.last.as_ref()) else {
            self.held = Some(this);
            return Ok(outputs);
        };
        let pan = position_deg - partner.position_deg;
        if self.held.is_none() && self.models.ready_for(position_deg) {
            self.pipeline.correct_into(&this.image, &mut self.corrected);
            match self
                .models
                .restore(&mut self.corrected, position_deg, index)
            {
                Ok(out) => {
                    outputs.push(self.stamp(out));
                    self.last = Some(this);
                }
                Err(models::ModelBreak::Reset(why)) => {
                    // The models no longer describe the view: this frame
                    // starts a new chain, restored as its first pair.
                    self.reset_models(why);
                    self.last = None;
                    self.held = Some(this);
                }
            }
            return Ok(outputs);
        }
        if pan.abs() < MIN_PAN_DEG || pan.abs() >= MAX_PAN_DEG {
            // No usable partner: the chain breaks and this frame starts the next.
            let why = if pan.abs() < MIN_PAN_DEG {
                self.reset_models(ResetReason::PanDidNotMove);
                PassReason::NoPan
            } else {
                PassReason::PanOutOfRange
            };
            outputs.extend(self.flush_held(why));
            self.last = None;
            self.held = Some(this);
            return Ok(outputs);
        }
        let result =
            self.pipeline
                .restore_into(&partner.image, &this.image, pan, &mut self.restoration);
        match result {
            Ok(()) => {
                self.models
                    .start_from_pair(&self.restoration, partner.position_deg, position_deg);
                if let Some(held) = self.held.take() {
                    let out = pair::reference_output(&self.restoration, held.index);
                    outputs.push(self.stamp(out));
                }
                let out = pair::rotated_output(&self.restoration, m.focal_px, index);
                outputs.push(self.stamp(out));
            }
            Err(_) => {
                outputs.extend(self.flush_held(PassReason::RestoreFailed));
                outputs.push(self.passed_through(&this.image, index, PassReason::RestoreFailed));
            }
        }
        self.last = Some(this);
        Ok(outputs)
    }

    /// End of stream or a chain break: the outputs of frames still held.
    pub fn flush(&mut self) -> Vec<FrameOutput> {
        self.last = None;
        self.flush_held(PassReason::Alone).into_iter().collect()
    }

    /// Drops the models (camera reopened, format change, ...); the caller
    /// logs why. A frame still held is passed through by the next push or
    /// flush, never paired with a frame after the reset.
    pub fn reset(&mut self, why: ResetReason) {
        self.reset_models(why);
        self.last = None;
        self.held_is_stale = self.held.is_some();
    }

    /// New thresholds and search range (a configuration reload). Invalid
    /// parameters are refused, and the old ones kept.
    pub fn set_params(&mut self, params: Params) -> Result<(), PipelineError> {
        self.pipeline.set_params(params)
    }

    /// Bytes held by the stream models (scene per position, glass, and
    /// their scratch), not counting the pair pipeline's own buffers.
    pub fn model_bytes(&self) -> usize {
        self.models.bytes()
    }

    fn reset_models(&mut self, why: ResetReason) {
        self.models.clear();
        self.pending_reset = Some(why);
    }

    fn stamp(&mut self, mut out: FrameOutput) -> FrameOutput {
        out.reset = self.pending_reset.take();
        out
    }

    fn flush_held(&mut self, why: PassReason) -> Option<FrameOutput> {
        self.held_is_stale = false;
        let held = self.held.take()?;
        Some(self.passed_through(&held.image, held.index, why))
    }

    fn passed_through(&mut self, raw: &RgbImage, index: u64, why: PassReason) -> FrameOutput {
        let mut corrected = RgbImage::default();
        self.pipeline.correct_into(raw, &mut corrected);
        let (w, h) = corrected.dimensions();
        let out = FrameOutput {
            index,
            status: FrameStatus::PassedThrough(why),
            restored: corrected.clone(),
            fills_withheld: None,
            corrected,
            noise: GrayImage::new(w, h),
            moving: GrayImage::new(w, h),
            inpainted: GrayImage::new(w, h),
            movers: Vec::new(),
            estimated_pan_deg: None,
            noise_fraction: 0.0,
            model_age: 0,
            reset: None,
        };
        self.stamp(out)
    }
}

/// Smallest moving region reported, pixels, for a `w`×`h` frame.
fn min_mover_pixels(w: u32, h: u32) -> u32 {
    ((w as f64 * h as f64) * MIN_MOVER_FRACTION).ceil() as u32
}

#[cfg(test)]
mod tests;
