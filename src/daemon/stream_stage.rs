//! The daemon's restorer on the stateful stream restorer
//! ([`crate::stream::StreamRestorer`]): every captured frame is pushed with
//! its commanded position, and every output becomes a frame to write.
//!
//! - A chain break (camera lost, frames dropped, the end) flushes the frame
//!   the restorer holds; a lost camera also drops the models (the camera
//!   comes back reopened: exposure and framing may have changed).
//! - A frame of another size (the driver renegotiated the format) flushes,
//!   rebuilds the restorer for the new size, and starts over.
//! - Restored frames are written restored (corrected geometry, as pairs
//!   are); frames the restorer passes through are written as captured, with
//!   its reason, as the pair restorer's unpaired frames are.
//!
//! Pushing the frames of a recording (`output.raw = true`) in the same
//! order gives the same outputs: `wiperd replay` does exactly that.

use super::cycle::{Captured, ChainBreak, StreamItem};
use super::output::{Mover, MoverFrame, OutFrame, Role};
use super::progress::PairReport;
use super::records::record;
use super::restorer::{Batch, FrameRestorer, Outcome};
use crate::pipeline::{CameraModel, Params, PipelineError};
use crate::stream::{
    FrameOutput, FrameStatus, ResetReason, StreamErrorKind, StreamFrame, StreamRestorer,
};
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;
use tracing::{info, warn};
use wiperd_hal::Frame;

/// The stream restorer behind the daemon's restorer trait.
#[derive(Debug)]
pub struct StreamStage {
    restorer: StreamRestorer,
    model: CameraModel,
    params: Params,
    /// Frames at this position are the pair's reference ("-ref" files).
    home_deg: f64,
    /// Pushed frames without an output yet, in push order (at most two: the
    /// held one and the one being pushed).
    pending: VecDeque<Captured<Arc<Frame>>>,
    /// The commanded position of the chain's previous frame.
    previous_deg: Option<f64>,
}

impl StreamStage {
    pub fn new(model: CameraModel, params: Params, home_deg: f64) -> Result<Self, PipelineError> {
        Ok(StreamStage {
            restorer: StreamRestorer::new(model, params)?,
            model,
            params,
            home_deg,
            pending: VecDeque::with_capacity(2),
            previous_deg: None,
        })
    }

    fn frame(&mut self, captured: Captured<Arc<Frame>>, out: &mut Vec<Batch>) {
        let started = Instant::now();
        let (w, h) = captured.frame.image.dimensions();
        if (w, h) != (self.model.width, self.model.height) {
            let flushed = self.restorer.flush();
            self.emit(flushed, started, out);
            info!(
                from = %format!("{}x{}", self.model.width, self.model.height),
                to = %format!("{w}x{h}"),
                "stream restorer: the frame size changed; starting over"
            );
            let model = CameraModel {
                width: w,
                height: h,
                ..self.model
            };
            match StreamRestorer::new(model, self.params) {
                Ok(r) => {
                    self.restorer = r;
                    self.model = model;
                    self.previous_deg = None;
                }
                Err(e) => {
                    warn!(error = %e, "stream restorer: cannot restore frames of this size; writing them as captured");
                    out.push(passed_through(&captured, "restoration failed"));
                    return;
                }
            }
        }
        let (frame, position_deg) = (captured.frame.clone(), captured.position_deg);
        self.pending.push_back(captured);
        let pushed = self.restorer.push(StreamFrame {
            image: &frame.image,
            position_deg,
        });
        match pushed {
            Ok(outputs) => self.emit(outputs, started, out),
            Err(e) => {
                // A refused frame leaves the restorer as it was: no output.
                let captured = self.pending.pop_back().expect("the frame just pushed");
                let wrong_format = e.kind() == StreamErrorKind::WrongFormat;
                warn!(error = %e, wrong_format, "stream restorer refused a frame; writing it as captured");
                out.push(passed_through(&captured, "restoration failed"));
            }
        }
    }

    /// Turns outputs into batches: one per output, in push order.
    fn emit(&mut self, outputs: Vec<FrameOutput>, started: Instant, out: &mut Vec<Batch>) {
        let ms = started.elapsed().as_secs_f64() * 1e3;
        for o in outputs {
            let Some(captured) = self.pending.pop_front() else {
                warn!(
                    index = o.index,
                    "stream restorer gave an output for no pending frame"
                );
                continue;
            };
            if let Some(why) = o.reset {
                info!(reason = why.code(), "stream models reset: {why}");
            }
            out.push(self.batch(&captured, o, ms));
        }
    }

    fn batch(&mut self, captured: &Captured<Arc<Frame>>, o: FrameOutput, ms: f64) -> Batch {
        // Rotated minus reference, as for pairs: from the chain's previous
        // frame, or for a chain's first frame to its partner (still pending).
        let partner = self.pending.front().and_then(|c| c.position_deg);
        let commanded = match (captured.position_deg, self.previous_deg, partner) {
            (Some(p), Some(q), _) => Some(p - q),
            (Some(p), None, Some(next)) => Some(next - p),
            _ => None,
        };
        self.previous_deg = captured.position_deg;
        if let FrameStatus::PassedThrough(why) = o.status {
            return passed_through(captured, &why.to_string());
        }
        let role = if captured.position_deg == Some(self.home_deg) {
            Role::Reference
        } else {
            Role::Rotated
        };
        let mut rec = record(captured, role);
        rec.restored = true;
        rec.commanded_pan_deg = commanded;
        rec.estimated_pan_deg = o.estimated_pan_deg;
        rec.noise_fraction = Some(o.noise_fraction);
        let side = if role == Role::Reference {
            MoverFrame::Reference
        } else {
            MoverFrame::Rotated
        };
        rec.movers = o
            .movers
            .iter()
            .map(|m| Mover {
                bbox: m.bbox,
                pixels: m.pixels,
                frame: side,
            })
            .collect();
        let outcome = match (commanded, o.estimated_pan_deg) {
            (Some(commanded_deg), Some(estimated_deg)) => Outcome::Restored(PairReport {
                cycle: captured.cycle,
                commanded_deg,
                seed_deg: commanded_deg,
                estimated_deg,
                noise_fraction: o.noise_fraction,
                movers: o.movers.len(),
                ms,
            }),
            _ => Outcome::Unrestored,
        };
        Batch {
            frames: vec![OutFrame {
                image: Arc::new(o.restored),
                wall_time: captured.frame.wall_time,
                record: rec,
                raw: Some(captured.frame.clone()),
                noise: Some(Arc::new(o.noise)),
            }],
            outcome,
        }
    }
}

/// A frame written as captured, with the restorer's reason.
fn passed_through(captured: &Captured<Arc<Frame>>, why: &str) -> Batch {
    let mut rec = record(captured, Role::Raw);
    rec.reason = Some(why.to_string());
    Batch {
        frames: vec![OutFrame {
            image: Arc::new(captured.frame.image.clone()),
            wall_time: captured.frame.wall_time,
            record: rec,
            raw: Some(captured.frame.clone()),
            noise: None,
        }],
        outcome: Outcome::Unrestored,
    }
}

impl FrameRestorer for StreamStage {
    fn push(&mut self, item: StreamItem<Arc<Frame>>, out: &mut Vec<Batch>) {
        match item {
            StreamItem::Frame(captured) => self.frame(captured, out),
            StreamItem::Break(why) => {
                let started = Instant::now();
                let flushed = self.restorer.flush();
                self.emit(flushed, started, out);
                self.previous_deg = None;
                if why == ChainBreak::CameraLost {
                    self.restorer.reset(ResetReason::CameraReopened);
                }
            }
        }
    }

    fn set_params(&mut self, params: Params) -> Result<(), PipelineError> {
        // The restorer refuses bad values and keeps its old ones.
        self.restorer.set_params(params)?;
        self.params = params;
        Ok(())
    }
}
