//! The running daemon: [`serve`] wires the three [stages](super::stages)
//! together with bounded channels and one [`Shutdown`] token, and returns
//! the run's [`Summary`].

use super::capture_core::CoreSettings;
use super::counters::Counters;
pub use super::counters::Summary;
use super::cycle::StreamItem;
use super::hardware::Rig;
use super::notify::Notifier;
use super::observe::Watchers;
use super::output::{self, OutputSettings};
use super::restorer::{Batch, FrameRestorer};
use super::shutdown::Shutdown;
use super::stages::{Shared, capture, restore, write};
use crate::pipeline::Params;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tracing::warn;
use wiperd_hal::Frame;

/// Settings that a config reload (SIGHUP) changes while running.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Live {
    pub angle_deg: f64,
    pub interval: Duration,
    pub params: Params,
    pub output: OutputSettings,
}

impl Live {
    pub fn from_config(config: &super::config::Config) -> Self {
        Live {
            angle_deg: config.pan.angle_deg,
            interval: Duration::from_millis(config.pan.interval_ms),
            params: config.pipeline.params(),
            output: config.output.settings(),
        }
    }
}

/// Fixed for the run.
#[derive(Debug)]
pub struct ServiceSettings {
    pub home_deg: f64,
    /// Stop after this many pairs. Such a run waits for a slow stage
    /// instead of dropping work, and ends once every stage has finished.
    pub cycles: Option<u64>,
    /// Print a line per pair on stdout.
    pub progress: bool,
    /// Frames (and chain breaks) waiting for restoration before new ones
    /// are dropped.
    pub restore_queue: usize,
    /// Batches of frames waiting for the disk before new ones are dropped.
    pub write_queue: usize,
    pub notifier: Arc<Notifier>,
    /// First and longest wait between reopen attempts.
    pub backoff: (Duration, Duration),
    /// How long the stages may take to finish after a stop request
    /// (`service.stop_timeout_s`).
    pub drain_timeout: Duration,
    /// Shown every frame written (events, the web view).
    pub watchers: Watchers,
    /// The run's counts; created here so that the web view reads them too.
    pub counters: Arc<Counters>,
    /// Check this configured f against the frames' own estimate, once.
    pub lens_check_focal_px: Option<f64>,
    /// The tracker and the events stage, for the write stage.
    pub events: Option<super::events_stage::EventsFeed>,
}

impl Default for ServiceSettings {
    fn default() -> Self {
        ServiceSettings {
            home_deg: 0.0,
            cycles: None,
            progress: false,
            // Three frames: what two queued pairs held before the restore
            // stage was fed the stream.
            restore_queue: 3,
            write_queue: 16,
            notifier: Arc::new(Notifier::disabled()),
            backoff: (Duration::from_millis(500), Duration::from_secs(10)),
            drain_timeout: Duration::from_secs(2),
            watchers: Watchers::default(),
            counters: Arc::new(Counters::default()),
            lens_check_focal_px: None,
            events: None,
        }
    }
}

/// Runs the daemon until `shutdown` resolves or the cycle limit is reached.
/// After a stop request the stages have `settings.drain_timeout` to write
/// what they hold; after the cycle limit they finish whatever it takes.
pub async fn serve(
    rig: Rig,
    restorer: Box<dyn FrameRestorer>,
    writer: output::Writer,
    settings: ServiceSettings,
    live: watch::Receiver<Live>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Summary {
    let counters = settings.counters.clone();
    let stop = Shutdown::new();
    {
        let stop = stop.clone();
        let drain = settings.drain_timeout;
        tokio::spawn(async move {
            shutdown.await;
            stop.request(drain);
        });
    }
    let lossless = settings.cycles.is_some();
    let (item_tx, item_rx) = mpsc::channel::<StreamItem<Arc<Frame>>>(settings.restore_queue.max(1));
    let (batch_tx, batch_rx) = mpsc::channel::<Batch>(settings.write_queue.max(1));
    let busy = Arc::new(restore::BusySince::default());

    let shared = Shared {
        live: live.clone(),
        counters: counters.clone(),
        shutdown: stop.clone(),
    };
    let restore_ctx = restore::RestoreContext {
        items: item_rx,
        batches: batch_tx,
        shared: shared.clone(),
        busy: busy.clone(),
        lossless,
        lens_check_focal_px: settings.lens_check_focal_px,
    };
    let restore_thread = std::thread::Builder::new()
        .name("wiperd-restore".into())
        .spawn(move || restore::run(restorer, restore_ctx))
        .expect("spawning a thread");
    let write_ctx = write::WriteContext {
        batches: batch_rx,
        shared,
        notifier: settings.notifier.clone(),
        progress: settings.progress,
        watchers: settings.watchers.clone(),
        events: settings.events,
        home_deg: settings.home_deg,
    };
    let write_thread = std::thread::Builder::new()
        .name("wiperd-write".into())
        .spawn(move || write::run(writer, write_ctx))
        .expect("spawning a thread");

    let angle_deg = live.borrow().angle_deg;
    let interval = live.borrow().interval;
    capture::run(capture::CaptureContext {
        rig,
        core: CoreSettings {
            home_deg: settings.home_deg,
            angle_deg,
            interval,
            cycles: settings.cycles,
            backoff: settings.backoff,
        },
        live,
        items: item_tx,
        counters: counters.clone(),
        shutdown: stop.clone(),
        notifier: settings.notifier.clone(),
        busy,
        lossless,
    })
    .await;

    // The capture stage is done and its sender gone: the restorer ends
    // after its queue, and the writer after the restorer. Without a stop
    // request that takes what it takes; with one, the drain time (and a
    // second of grace) and no more.
    let joined = tokio::task::spawn_blocking(move || {
        let _ = restore_thread.join();
        let _ = write_thread.join();
    });
    let deadline_passed = async {
        stop.requested().await;
        let left = stop.deadline().map_or(Duration::ZERO, |d| {
            d.saturating_duration_since(std::time::Instant::now())
        });
        tokio::time::sleep(left + Duration::from_secs(1)).await;
    };
    tokio::select! {
        _ = joined => {}
        _ = deadline_passed => warn!("stages did not finish in time; exiting anyway"),
    }
    counters.summary()
}

/// The stages against fake hardware: pairing, faults, back-pressure,
/// write failures, stopping.
#[cfg(test)]
#[path = "service_tests.rs"]
mod tests;
