//! The write stage: writes each batch's frames (and their log lines),
//! counts what was written and what failed, prints the progress line.

use super::super::notify::Notifier;
use super::super::observe::{Observed, Watchers};
use super::super::output::Writer;
use super::super::progress::progress_line;
use super::super::rate_limit::RateLimit;
use super::super::restorer::{Batch, Outcome};
use super::Shared;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tracing::{info, warn};

/// What the write stage works with, besides its writer.
#[derive(Debug)]
pub struct WriteContext {
    pub batches: mpsc::Receiver<Batch>,
    pub shared: Shared,
    pub notifier: Arc<Notifier>,
    /// Print a line per pair on stdout.
    pub progress: bool,
    /// Shown every frame written.
    pub watchers: Watchers,
}

/// Runs until the restore stage hangs up and the queue is empty.
pub fn run(mut writer: Writer, mut ctx: WriteContext) {
    let mut failing = false;
    let mut failure_log = RateLimit::new(Duration::from_secs(60));
    let mut abandoned = 0u64;
    while let Some(batch) = ctx.batches.blocking_recv() {
        if ctx.shared.live.has_changed().unwrap_or(false) {
            writer.set_settings(ctx.shared.live.borrow_and_update().output);
        }
        // After a stop request, finish within the drain time; what is left
        // is abandoned (never half-written).
        if ctx.shared.shutdown.past_deadline(Instant::now()) {
            abandoned += batch.frames.len() as u64;
            continue;
        }
        let mut wrote = 0;
        for frame in batch.frames {
            let restored = frame.record.restored;
            // Shared, not copied, and only if somebody watches.
            let shown = ctx.watchers.watching().then(|| {
                (
                    frame.wall_time,
                    frame.image.clone(),
                    frame.raw.clone(),
                    frame.noise.clone(),
                )
            });
            match writer.write(frame) {
                Ok(rec) => {
                    wrote += 1;
                    if let Some((wall_time, image, raw, noise)) = shown {
                        ctx.watchers.publish(Observed {
                            record: rec.clone(),
                            wall_time,
                            image,
                            raw,
                            noise,
                        });
                    }
                    ctx.shared.counters.bump(|s| {
                        if restored {
                            &mut s.written_restored
                        } else {
                            &mut s.written_unrestored
                        }
                    });
                    if failing {
                        failing = false;
                        failure_log.reset();
                        info!(event = "write_resumed", file = %rec.file, "writing frames again");
                    }
                }
                Err(e) => {
                    let n = ctx.shared.counters.bump(|s| &mut s.write_failures);
                    failing = true;
                    if let Some(more) = failure_log.allow(Instant::now()) {
                        warn!(event = "write_failed", total = n, since_last = more, error = %e, "cannot write frames (disk full or read-only?): dropping them, still capturing");
                    }
                }
            }
        }
        if let Outcome::Restored(report) = &batch.outcome {
            let line = progress_line(report, wrote);
            if ctx.progress {
                println!("{line}");
            }
            ctx.notifier.status(&line);
        }
    }
    ctx.shared.abandoned("write", "written", abandoned);
}
