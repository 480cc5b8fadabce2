//! What the restore stage runs: a [`FrameRestorer`], fed the captured
//! stream, and today's implementation, [`PairedStream`], which pairs each
//! frame with the one before it and restores the pair through a
//! [`PairRestorer`] (the [`Pipeline`], or a fake in tests).

use super::cycle::{Job, PairJob, Pairing, StreamItem, Unpaired};
use super::output::{OutFrame, Role};
use super::progress::PairReport;
use super::records::{RestoredAs, fraction_set, movers_in, restored, unrestored};
use crate::pipeline::{FrameSide, Params, Pipeline, PipelineError, RegionKind, Restoration};
use image::RgbImage;
use std::sync::Arc;
use wiperd_hal::Frame;

/// Frames to write together, and what became of them.
#[derive(Debug)]
pub struct Batch {
    /// In capture order; each captured frame appears in exactly one batch.
    pub frames: Vec<OutFrame>,
    pub outcome: Outcome,
}

/// What became of a batch's frames.
#[derive(Debug)]
pub enum Outcome {
    /// Restored; the report goes to the log, the calibration check and the
    /// progress line.
    Restored(PairReport),
    /// Written as captured, each record saying why (no partner, ...).
    Unrestored,
    /// The restoration failed: written as captured, and the error logged.
    Failed(PipelineError),
}

/// Turns the captured stream into frames to write.
///
/// # Contract
/// - [`push`](Self::push) is called with every item the restore stage
///   receives, in capture order: each [`StreamItem::Frame`] with its
///   commanded position (`position_deg: None` when the pan unit did not
///   confirm its move, so the position is unknown), the device-reported
///   position where there is one, and its cycle number; and each
///   [`StreamItem::Break`]: the camera was lost, frames were dropped before
///   reaching the stage (restoration was behind), or the stream ends
///   (shutdown or the cycle limit; nothing follows). A frame before a
///   break and one after it are not consecutive.
/// - Every frame pushed must come out exactly once, in some later or the
///   same call's [`Batch`], restored or unrestored with a reason
///   ([`Unpaired`]), in capture order. A restorer may hold frames (the
///   pairing holds one, waiting for its partner); at a break it must give
///   out every frame it holds that has not come out yet.
/// - A batch's frames carry their [`OutFrame::raw`] (the captured frame)
///   so that `output.raw` can keep the original.
/// - `push` runs on the restore stage's own thread and may take the CPU
///   time it needs; the stage counts what it takes (the watchdog stops when
///   one call takes longer than twice its interval).
/// - [`set_params`](Self::set_params) comes between pushes, from a config
///   reload; on error the old parameters stay.
pub trait FrameRestorer: Send + 'static {
    /// One item of the stream; appends what it gives out to `out`.
    fn push(&mut self, item: StreamItem<Arc<Frame>>, out: &mut Vec<Batch>);
    /// New thresholds from a config reload.
    fn set_params(&mut self, params: Params) -> Result<(), PipelineError>;
}

/// The two frames of a pair to restore.
#[derive(Debug, Clone, Copy)]
pub struct PairImages<'a> {
    pub reference: &'a RgbImage,
    pub rotated: &'a RgbImage,
    /// Where the angle search starts (rotated minus reference), degrees.
    pub seed_deg: f64,
}

/// Restores one pair: the [`Pipeline`]; tests use fakes.
pub trait PairRestorer: Send + 'static {
    /// Restores into `out`, which is kept from pair to pair so its frames
    /// are not allocated again.
    fn restore_into(
        &mut self,
        pair: PairImages<'_>,
        out: &mut Restoration,
    ) -> Result<(), PipelineError>;
    fn set_params(&mut self, params: Params) -> Result<(), PipelineError>;
}

impl PairRestorer for Pipeline {
    fn restore_into(
        &mut self,
        pair: PairImages<'_>,
        out: &mut Restoration,
    ) -> Result<(), PipelineError> {
        Pipeline::restore_into(self, pair.reference, pair.rotated, pair.seed_deg, out)
    }

    /// Only the thresholds change: the correction tables stay.
    fn set_params(&mut self, params: Params) -> Result<(), PipelineError> {
        Pipeline::set_params(self, params)
    }
}

/// Today's restorer: each frame pairs with the one before it (see
/// [`Pairing`]); each pair is restored on its own.
#[derive(Debug)]
pub struct PairedStream<R> {
    restorer: R,
    pairing: Pairing<Arc<Frame>>,
    /// Restored into pair after pair; the frames written are copied out.
    restoration: Restoration,
}

impl<R: PairRestorer> PairedStream<R> {
    pub fn new(restorer: R) -> Self {
        PairedStream {
            restorer,
            pairing: Pairing::new(),
            restoration: Restoration::default(),
        }
    }

    fn run(&mut self, job: Job<Arc<Frame>>) -> Batch {
        let pair = match job {
            Job::Unrestored { frame, why } => {
                return Batch {
                    frames: vec![unrestored(&frame, why)],
                    outcome: Outcome::Unrestored,
                };
            }
            Job::Pair(pair) => pair,
        };
        let images = PairImages {
            reference: &pair.reference.frame.image,
            rotated: &pair.rotated.frame.image,
            seed_deg: pair.seed_deg,
        };
        match self.restorer.restore_into(images, &mut self.restoration) {
            Ok(()) => pair_batch(&self.restoration, &pair),
            Err(e) => {
                let mut frames = Vec::new();
                if pair.write_reference {
                    frames.push(unrestored(&pair.reference, Unpaired::RestoreFailed));
                }
                frames.push(unrestored(&pair.rotated, Unpaired::RestoreFailed));
                Batch {
                    frames,
                    outcome: Outcome::Failed(e),
                }
            }
        }
    }
}

impl<R: PairRestorer> FrameRestorer for PairedStream<R> {
    fn push(&mut self, item: StreamItem<Arc<Frame>>, out: &mut Vec<Batch>) {
        let jobs = match item {
            StreamItem::Frame(captured) => self.pairing.push(captured),
            StreamItem::Break(why) => self
                .pairing
                .break_chain(why.unpaired())
                .into_iter()
                .collect(),
        };
        for job in jobs {
            out.push(self.run(job));
        }
    }

    fn set_params(&mut self, params: Params) -> Result<(), PipelineError> {
        self.restorer.set_params(params)
    }
}

/// The frames a restored pair writes: its newer one, and its reference
/// when no earlier pair wrote it.
fn pair_batch(r: &Restoration, pair: &PairJob<Arc<Frame>>) -> Batch {
    let noise_rot = fraction_set(&r.noise_rotated);
    let what = |noise_fraction| RestoredAs {
        commanded_pan_deg: pair.commanded_deg,
        estimated_pan_deg: r.pan_deg,
        noise_fraction,
    };
    let mut frames = Vec::new();
    if pair.write_reference {
        frames.push(restored(
            &pair.reference,
            Role::Reference,
            &r.restored_reference,
            &r.noise_reference,
            what(fraction_set(&r.noise_reference)),
            movers_in(r, FrameSide::Reference),
        ));
    }
    frames.push(restored(
        &pair.rotated,
        Role::Rotated,
        &r.restored_rotated,
        &r.noise_rotated,
        what(noise_rot),
        movers_in(r, FrameSide::Rotated),
    ));
    Batch {
        frames,
        outcome: Outcome::Restored(PairReport {
            cycle: pair.rotated.cycle,
            commanded_deg: pair.commanded_deg,
            seed_deg: pair.seed_deg,
            estimated_deg: r.pan_deg,
            noise_fraction: noise_rot,
            movers: r
                .regions
                .iter()
                .filter(|x| x.kind == RegionKind::Moving)
                .count(),
            ms: r.timings.total,
        }),
    }
}
