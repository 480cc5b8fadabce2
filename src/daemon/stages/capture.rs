//! The capture stage: carries out the [`CaptureCore`]'s actions on the
//! hardware (each call on a blocking thread, raced against shutdown),
//! feeds their results back, logs and counts its events, hands frames and
//! chain breaks to the restore stage, and pings the watchdog.

use super::super::capture_core::{Action, CaptureCore, CoreSettings, Event, LogEvent};
use super::super::counters::Counters;
use super::super::cycle::{ChainBreak, StreamItem};
use super::super::hardware::Rig;
use super::super::notify::Notifier;
use super::super::rate_limit::RateLimit;
use super::super::service::Live;
use super::super::shutdown::Shutdown;
use super::restore::BusySince;
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};
use tracing::{debug, error, info, warn};
use wiperd_hal::{Camera, Error as DeviceError, ErrorKind, Frame, PanAxis, Timestamp};

type Item = StreamItem<Arc<Frame>>;

/// What the capture stage works with.
#[derive(Debug)]
pub struct CaptureContext {
    pub rig: Rig,
    pub core: CoreSettings,
    pub live: watch::Receiver<Live>,
    pub items: mpsc::Sender<Item>,
    pub counters: Arc<Counters>,
    pub shutdown: Shutdown,
    pub notifier: Arc<Notifier>,
    pub busy: Arc<BusySince>,
    /// Wait for the restore stage instead of dropping (a cycle limit).
    pub lossless: bool,
}

/// Runs until the cycle limit or a stop request.
pub async fn run(ctx: CaptureContext) {
    let mut core = CaptureCore::new(ctx.core);
    let mut stage = Stage {
        camera: Arc::new(Mutex::new(ctx.rig.camera)),
        pan: Arc::new(Mutex::new(ctx.rig.pan)),
        live: ctx.live,
        counters: ctx.counters.clone(),
        shutdown: ctx.shutdown,
        notifier: ctx.notifier,
        busy: ctx.busy,
        last_ping: None,
        dispatch: Dispatch {
            items: ctx.items,
            counters: ctx.counters,
            lossless: ctx.lossless,
            pending_break: None,
            ended: false,
            dropped_log: RateLimit::new(Duration::from_secs(10)),
        },
    };
    let origin = tokio::time::Instant::now();
    let mut actions = core.start();
    loop {
        let mut event = None;
        for action in actions {
            match stage.carry_out(action, origin).await {
                Step::Next => {}
                Step::Wait(e) => event = Some(e),
                Step::Finish => return,
            }
        }
        if stage.live.has_changed().unwrap_or(false) {
            let live = *stage.live.borrow_and_update();
            core.set_live(live.angle_deg, live.interval);
        }
        let event = event.unwrap_or(Event::StopRequested);
        actions = core.handle(event, origin.elapsed());
    }
}

/// What carrying out one action gave.
enum Step {
    /// Done; go on with the next action.
    Next,
    /// The result the core waits for.
    Wait(Event<Arc<Frame>, DeviceError>),
    Finish,
}

struct Stage {
    camera: Arc<Mutex<Box<dyn Camera>>>,
    pan: Arc<Mutex<Box<dyn PanAxis>>>,
    live: watch::Receiver<Live>,
    counters: Arc<Counters>,
    shutdown: Shutdown,
    notifier: Arc<Notifier>,
    busy: Arc<BusySince>,
    last_ping: Option<Instant>,
    dispatch: Dispatch,
}

/// Runs `f` on a blocking thread with the device locked.
async fn on_device<D: ?Sized + Send + 'static, T: Send + 'static>(
    device: &Arc<Mutex<Box<D>>>,
    f: impl FnOnce(&mut D) -> Result<T, DeviceError> + Send + 'static,
) -> Result<T, DeviceError> {
    let device = device.clone();
    tokio::task::spawn_blocking(move || {
        let mut guard = device
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        f(guard.as_mut())
    })
    .await
    .unwrap_or_else(|e| {
        Err(DeviceError::new(
            ErrorKind::Other,
            format!("device thread failed: {e}"),
        ))
    })
}

impl Stage {
    async fn carry_out(
        &mut self,
        action: Action<Arc<Frame>, DeviceError>,
        origin: tokio::time::Instant,
    ) -> Step {
        let wait = |e: Option<Event<Arc<Frame>, DeviceError>>| {
            Step::Wait(e.unwrap_or(Event::StopRequested))
        };
        match action {
            Action::Dispatch {
                item,
                completes_pair,
            } => {
                if matches!(item, StreamItem::Frame(_)) {
                    self.counters.bump(|s| &mut s.captured);
                }
                if completes_pair {
                    self.counters.bump(|s| &mut s.pairs);
                }
                self.dispatch.send(item).await;
                self.ping();
                Step::Next
            }
            Action::Log(event) => {
                self.log(event);
                Step::Next
            }
            Action::DiscardStale => {
                let now = Timestamp::now();
                let _ = on_device(&self.camera, move |c| {
                    c.discard_before(now);
                    Ok(())
                })
                .await;
                Step::Next
            }
            Action::Finish => {
                self.dispatch.flush().await;
                Step::Finish
            }
            Action::Capture => {
                let result = self
                    .or_stop(on_device(&self.camera, |c| c.next_frame()))
                    .await;
                wait(result.map(|r| match r {
                    Ok(frame) => Event::FrameCaptured(Arc::new(frame)),
                    Err(e) => Event::CameraFailed(e),
                }))
            }
            Action::ReopenCamera => {
                let result = self.or_stop(on_device(&self.camera, |c| c.reopen())).await;
                wait(result.map(Event::CameraReopened))
            }
            Action::PanTo { deg, reopen } => {
                let result = self
                    .or_stop(on_device(&self.pan, move |pan| {
                        if reopen {
                            pan.reopen()?;
                        }
                        pan.move_to(deg)?;
                        let wait = pan.move_wait();
                        pan.wait_done(wait)
                    }))
                    .await;
                wait(result.map(|r| match r {
                    Ok(done) => Event::PanDone {
                        reported_deg: done.position_deg,
                    },
                    Err(e) => Event::PanFailed {
                        disconnected: e.kind() == ErrorKind::Disconnected,
                        error: e,
                    },
                }))
            }
            Action::SleepUntil(at) => wait(
                self.pause_until(origin + at)
                    .await
                    .then_some(Event::TimerFired),
            ),
        }
    }

    fn log(&self, event: LogEvent<DeviceError>) {
        let c = &self.counters;
        match event {
            LogEvent::CameraLost(e) => {
                c.bump(|s| &mut s.camera_lost);
                warn!(event = "camera_lost", kind = %e.kind(), error = %e, "camera lost: reopening with backoff");
            }
            LogEvent::CameraReopened => debug!("camera reopened"),
            LogEvent::CameraStillGone(e) => debug!(error = %e, "camera still gone"),
            LogEvent::CameraFound => {
                c.bump(|s| &mut s.camera_found);
                info!(event = "camera_found", "camera is back");
            }
            LogEvent::PanLost(e) if e.kind() == ErrorKind::InvalidInput => {
                // The unit may answer; the settings ask it for a move it
                // cannot make in the wait allowed (a slow dome's first
                // move home, say).
                c.bump(|s| &mut s.ptz_lost);
                error!(event = "ptz_lost", kind = %e.kind(), error = %e, "the pan unit cannot make its move with these settings: raise ptz.move_timeout_ms (or ptz.speed_deg_s); capturing unrestored frames meanwhile");
            }
            LogEvent::PanLost(e) => {
                c.bump(|s| &mut s.ptz_lost);
                warn!(event = "ptz_lost", kind = %e.kind(), error = %e, "pan unit not answering: capturing unrestored frames until it does");
            }
            LogEvent::PanStillSilent(e) => debug!(error = %e, "pan unit still not answering"),
            LogEvent::PanFound => {
                c.bump(|s| &mut s.ptz_found);
                info!(event = "ptz_found", "pan unit answers again");
            }
        }
    }

    /// Awaits `f` unless shutdown comes first (`None`).
    async fn or_stop<T>(&self, f: impl Future<Output = T>) -> Option<T> {
        tokio::select! {
            biased;
            _ = self.shutdown.requested() => None,
            v = f => Some(v),
        }
    }

    /// Sleeps until `until`, pinging the watchdog; false if shutdown came
    /// first.
    async fn pause_until(&mut self, until: tokio::time::Instant) -> bool {
        loop {
            self.ping();
            let now = tokio::time::Instant::now();
            if now >= until {
                return !self.shutdown.is_requested();
            }
            let slice = self
                .notifier
                .watchdog_interval()
                .unwrap_or(until - now)
                .min(until - now);
            if self.or_stop(tokio::time::sleep(slice)).await.is_none() {
                return false;
            }
        }
    }

    /// `WATCHDOG=1` while capture runs and restoration is not stuck.
    fn ping(&mut self) {
        let Some(interval) = self.notifier.watchdog_interval() else {
            return;
        };
        let now = Instant::now();
        if self
            .last_ping
            .is_some_and(|t| now.duration_since(t) < interval / 2)
        {
            return;
        }
        // The watchdog timeout is twice the interval: an item taking longer
        // than that is a stalled pipeline, and systemd should restart us.
        if self.busy.busy_for(now) > 2 * interval {
            return;
        }
        self.notifier.watchdog();
        self.last_ping = Some(now);
    }
}

/// Hands items to the restore stage. Without a cycle limit a full queue
/// drops the frame (and the restorer is told of the gap before the next
/// frame that gets through); with one it waits.
struct Dispatch {
    items: mpsc::Sender<Item>,
    counters: Arc<Counters>,
    lossless: bool,
    /// A break the restore stage has not been told of yet (its queue was
    /// full); goes ahead of the next frame.
    pending_break: Option<ChainBreak>,
    /// The stream's end was dispatched.
    ended: bool,
    dropped_log: RateLimit,
}

impl Dispatch {
    async fn send(&mut self, item: Item) {
        if self.lossless {
            let _ = self.items.send(item).await;
            return;
        }
        match item {
            // The end: sent by `flush`, after what is pending, waiting for room.
            StreamItem::Break(ChainBreak::Shutdown) => self.ended = true,
            StreamItem::Break(why) => {
                self.note_break(why);
                if let Some(why) = self.pending_break.take()
                    && let Err(mpsc::error::TrySendError::Full(_)) =
                        self.items.try_send(StreamItem::Break(why))
                {
                    self.pending_break = Some(why);
                }
            }
            StreamItem::Frame(captured) => {
                let cycle = captured.cycle;
                if !self.try_send_with_pending(StreamItem::Frame(captured)) {
                    self.dropped(cycle);
                }
            }
        }
    }

    /// Sends `item`, preceded by the pending break if there is one (both
    /// or neither: a break alone would take the slot its frame needs);
    /// false when the queue has no room.
    fn try_send_with_pending(&mut self, item: Item) -> bool {
        let Some(why) = self.pending_break else {
            return !matches!(
                self.items.try_send(item),
                Err(mpsc::error::TrySendError::Full(_))
            );
        };
        match self.items.try_reserve_many(2) {
            Ok(mut permits) => {
                if let (Some(first), Some(second)) = (permits.next(), permits.next()) {
                    first.send(StreamItem::Break(why));
                    second.send(item);
                }
                self.pending_break = None;
                true
            }
            Err(mpsc::error::TrySendError::Full(())) => false,
            // The restore stage has stopped: nothing to tell.
            Err(mpsc::error::TrySendError::Closed(())) => true,
        }
    }

    /// Remembers a break; a gap of dropped frames grows.
    fn note_break(&mut self, why: ChainBreak) {
        self.pending_break = Some(match (self.pending_break, why) {
            (Some(ChainBreak::Dropped(a)), ChainBreak::Dropped(b)) => ChainBreak::Dropped(a + b),
            // The frame before the gap takes the first reason.
            (Some(first), _) => first,
            (None, why) => why,
        });
    }

    fn dropped(&mut self, cycle: u64) {
        self.note_break(ChainBreak::Dropped(1));
        let n = self.counters.bump(|s| &mut s.dropped);
        if let Some(more) = self.dropped_log.allow(Instant::now()) {
            warn!(
                event = "dropped",
                stage = "restore",
                total = n,
                since_last = more,
                "restoration is behind: dropped the frame of cycle {cycle}"
            );
        }
    }

    /// The end: what is pending goes, waiting for room.
    async fn flush(&mut self) {
        if let Some(why) = self.pending_break.take() {
            let _ = self.items.send(StreamItem::Break(why)).await;
        }
        if self.ended {
            let _ = self
                .items
                .send(StreamItem::Break(ChainBreak::Shutdown))
                .await;
        }
    }
}
