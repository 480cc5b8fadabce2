//! The restore stage: feeds the captured stream to the restorer, logs each
//! restored pair, watches the calibration, and hands the frames to write on.

use super::super::counters::Counters;
use super::super::cycle::{Calibration, StreamItem};
use super::super::lens_check::LensCheck;
use super::super::rate_limit::RateLimit;
use super::super::restorer::{Batch, FrameRestorer, Outcome};
use super::Shared;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tracing::{info, warn};
use wiperd_hal::Frame;

/// Since when the restorer has been working on its current item, if it is:
/// the capture stage stops pinging the watchdog when one item takes too long.
#[derive(Debug, Default)]
pub struct BusySince(Mutex<Option<Instant>>);

impl BusySince {
    fn set(&self, since: Option<Instant>) {
        *self.0.lock().unwrap_or_else(|p| p.into_inner()) = since;
    }

    /// How long the current item has taken so far; zero when idle.
    pub fn busy_for(&self, now: Instant) -> Duration {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .map_or(Duration::ZERO, |since| now.saturating_duration_since(since))
    }
}

/// What the restore stage works with, besides its restorer.
#[derive(Debug)]
pub struct RestoreContext {
    pub items: mpsc::Receiver<StreamItem<Arc<Frame>>>,
    pub batches: mpsc::Sender<Batch>,
    pub shared: Shared,
    pub busy: Arc<BusySince>,
    /// Wait for the writer instead of dropping (a run with a cycle limit).
    pub lossless: bool,
    /// The configured f to check against the frames, once.
    pub lens_check_focal_px: Option<f64>,
}

/// Runs until the capture stage hangs up and the queue is empty.
pub fn run(mut restorer: Box<dyn FrameRestorer>, mut ctx: RestoreContext) {
    let mut calibration = Calibration::new(6, ctx.shared.live.borrow().params.search_range_deg);
    let mut dropped_log = RateLimit::new(Duration::from_secs(10));
    let mut out = Vec::new();
    let mut abandoned = 0u64;
    let mut lens = ctx.lens_check_focal_px.map(LensCheck::new);
    while let Some(item) = ctx.items.blocking_recv() {
        if let (Some(lens), StreamItem::Frame(c)) = (&mut lens, &item)
            && let Some(issue) = lens.offer(&c.frame, c.position_deg)
        {
            ctx.shared.counters.bump(|s| &mut s.calibration_warnings);
            warn!(event = "calibration_warning", "{}", issue.message());
        }
        if ctx.shared.live.has_changed().unwrap_or(false) {
            let params = ctx.shared.live.borrow_and_update().params;
            match restorer.set_params(params) {
                Ok(()) => calibration.set_search_range(params.search_range_deg),
                Err(e) => warn!(error = %e, "pipeline: keeping the old thresholds"),
            }
        }
        // Past the drain deadline frames are not restored any more; breaks
        // still are, so that held frames reach the writer's count.
        if matches!(item, StreamItem::Frame(_)) && ctx.shared.shutdown.past_deadline(Instant::now())
        {
            abandoned += 1;
            continue;
        }
        ctx.busy.set(Some(Instant::now()));
        restorer.push(item, &mut out);
        ctx.busy.set(None);
        for batch in out.drain(..) {
            note(&batch, &mut calibration, &ctx.shared.counters);
            if !hand_on(batch, &ctx, &mut dropped_log) {
                return;
            }
        }
    }
    ctx.shared.abandoned("restore", "restored", abandoned);
}

/// Logs a batch's outcome and feeds the calibration check.
fn note(batch: &Batch, calibration: &mut Calibration, counters: &Counters) {
    match &batch.outcome {
        Outcome::Restored(r) => {
            info!(
                cycle = r.cycle,
                commanded_deg = r.commanded_deg,
                estimated_deg = r.estimated_deg,
                noise_pct = 100.0 * r.noise_fraction,
                movers = r.movers,
                ms = r.ms,
                "pair restored"
            );
            counters.observe_pair(r.ms / 1000.0, r.commanded_deg, r.estimated_deg);
            if let Some(issue) = calibration.observe(r.commanded_deg, r.seed_deg, r.estimated_deg) {
                counters.bump(|s| &mut s.calibration_warnings);
                warn!(event = "calibration_warning", "{}", issue.message());
            }
        }
        Outcome::Failed(e) => {
            counters.bump(|s| &mut s.restore_failures);
            let cycle = batch.frames.last().map(|f| f.record.cycle);
            warn!(cycle, error = %e, "restoration failed: writing the frames unrestored");
        }
        Outcome::Unrestored => {}
    }
}

/// Sends a batch to the writer; false when the writer has stopped.
fn hand_on(batch: Batch, ctx: &RestoreContext, dropped_log: &mut RateLimit) -> bool {
    if ctx.lossless {
        return ctx.batches.blocking_send(batch).is_ok();
    }
    match ctx.batches.try_send(batch) {
        Ok(()) => true,
        Err(mpsc::error::TrySendError::Full(batch)) => {
            let n = batch.frames.len() as u64;
            let total = ctx.shared.counters.add(n, |s| &mut s.dropped);
            if let Some(more) = dropped_log.allow(Instant::now()) {
                warn!(
                    event = "dropped",
                    stage = "write",
                    total,
                    since_last = more,
                    "the disk is behind: dropped {n} frame(s)"
                );
            }
            true
        }
        Err(mpsc::error::TrySendError::Closed(_)) => false,
    }
}
