//! The write stage: tracks each frame's movers, decides which images are
//! saved (`output.save`), writes them and every frame's log line, counts
//! what was written and what failed, shows the frames to the watchers and
//! the events stage, prints the progress line.

use super::super::events_stage::EventsFeed;
use super::super::notify::Notifier;
use super::super::observe::{Observed, SavedFrame, Watchers};
use super::super::output::{FrameRecord, OutFrame, SaveMode, Writer, rfc3339};
use super::super::progress::progress_line;
use super::super::rate_limit::RateLimit;
use super::super::restorer::{Batch, Outcome};
use super::super::saving::{Fate, PRE_ROLL_FRAMES, SaveDecider};
use super::Shared;
use crate::events::tracker::TrackerSettings;
use std::sync::Arc;
use std::time::{Duration, Instant, UNIX_EPOCH};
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
    /// Shown every frame taken.
    pub watchers: Watchers,
    /// The tracker and the events stage; `None`: a tracker of the default
    /// settings and no events stage.
    pub events: Option<EventsFeed>,
    pub home_deg: f64,
}

/// How writing goes: failures are logged once a minute, and the recovery.
struct WriteLog {
    failing: bool,
    failure_log: RateLimit,
}

/// Runs until the restore stage hangs up and the queue is empty.
pub fn run(mut writer: Writer, mut ctx: WriteContext) {
    let mut log = WriteLog {
        failing: false,
        failure_log: RateLimit::new(Duration::from_secs(60)),
    };
    let mut feed = ctx.events.take().unwrap_or_else(|| {
        EventsFeed::standalone("camera", TrackerSettings::default(), ctx.home_deg)
    });
    let mut decider = SaveDecider::<OutFrame>::new(PRE_ROLL_FRAMES);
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
        for mut frame in batch.frames {
            let settings = writer.settings();
            let planned = writer.planned_file(&frame.record, frame.wall_time);
            let step = feed.track(&frame, &planned);
            // Shared, not copied, and only if somebody watches.
            let mut shown = (ctx.watchers.watching() || feed.connected()).then(|| {
                let mut record = frame.record.clone();
                record.time = rfc3339(frame.wall_time);
                // `file` once it is saved, below: with save = "events" a
                // frame that waits in the pre-roll is shown without one (it
                // may be saved later; the watchers' newest saved frame says).
                record.file = None;
                Observed {
                    record,
                    wall_time: frame.wall_time,
                    image: frame.image.clone(),
                    raw: frame.raw.clone(),
                    noise: frame.noise.take(),
                }
            });
            // What waits in the pre-roll holds only what will be written.
            if !settings.raw {
                frame.raw = None;
            }
            let time = frame
                .wall_time
                .duration_since(UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64());
            let interval_s = settings.keyframe_interval.as_secs_f64();
            // The frame itself leaves now (last) when it is saved at once;
            // otherwise it waits and only older ones leave.
            let leaves_now = settings.save == SaveMode::All || !step.followed.is_empty();
            let decided = decider.offer(settings.save, interval_s, time, &step.followed, frame);
            let last = decided.len().saturating_sub(1);
            let mut this_one_failed = false;
            for (i, (f, fate)) in decided.into_iter().enumerate() {
                let is_this_one = leaves_now && i == last;
                match write_one(&mut writer, f, fate, &ctx, &mut log) {
                    Written::Saved(record) => {
                        wrote += 1;
                        if let Some(o) = shown.as_mut().filter(|_| is_this_one) {
                            o.record.file = record.file;
                            o.record.raw_file = record.raw_file;
                            o.record.saved = record.saved;
                        }
                    }
                    Written::Logged => {}
                    Written::Failed => this_one_failed |= is_this_one,
                }
            }
            if let Some(observed) = shown
                && !this_one_failed
            {
                let observed = Arc::new(observed);
                if ctx.watchers.watching() {
                    ctx.watchers.publish_arc(observed.clone());
                }
                feed.send(observed, step);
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
    for (f, fate) in decider.flush() {
        write_one(&mut writer, f, fate, &ctx, &mut log);
    }
    ctx.shared.abandoned("write", "written", abandoned);
}

enum Written {
    /// The image and its line (the line as written).
    Saved(Box<FrameRecord>),
    /// Only the line (the image is not saved).
    Logged,
    Failed,
}

fn write_one(
    writer: &mut Writer,
    mut frame: OutFrame,
    fate: Fate,
    ctx: &WriteContext,
    log: &mut WriteLog,
) -> Written {
    let restored = frame.record.restored;
    let result = match fate {
        Fate::Save(why) => {
            frame.record.saved = why;
            writer.write(frame).map(|r| Written::Saved(Box::new(r)))
        }
        Fate::Skip => writer
            .log_unsaved(frame.record, frame.wall_time)
            .map(|_| Written::Logged),
    };
    match result {
        Ok(written) => {
            if let Written::Saved(record) = &written {
                if let Some(saved) = SavedFrame::of(record) {
                    ctx.watchers.publish_saved(saved);
                }
                ctx.shared.counters.bump(|s| {
                    if restored {
                        &mut s.written_restored
                    } else {
                        &mut s.written_unrestored
                    }
                });
            }
            if log.failing {
                log.failing = false;
                log.failure_log.reset();
                info!(event = "write_resumed", "writing frames again");
            }
            written
        }
        Err(e) => {
            let n = ctx.shared.counters.bump(|s| &mut s.write_failures);
            log.failing = true;
            if let Some(more) = log.failure_log.allow(Instant::now()) {
                warn!(event = "write_failed", total = n, since_last = more, error = %e, "cannot write frames (disk full or read-only?): dropping them, still capturing");
            }
            Written::Failed
        }
    }
}
