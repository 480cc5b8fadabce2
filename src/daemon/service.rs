//! The running daemon: three stages joined by bounded channels.
//!
//! - capture (an async task; every hardware call on a blocking thread):
//!   capture, pan, capture, …, pairing frames (see [`super::cycle`]);
//! - restoration (a thread of its own: CPU work) through a [`Restorer`];
//! - writing (a thread of its own) through an [`output::Writer`].
//!
//! A full channel drops the new work (counted, logged as `dropped`) instead of
//! waiting, so a slow pair or a slow disk never stalls capture. Shutdown is
//! an injected future; the stages drain what they hold and stop.

use super::cycle::{Alternation, Backoff, Calibration, Captured, Job, Pairing, Unpaired};
use super::hardware::Rig;
use super::notify::Notifier;
use super::output::{self, FrameRecord, Mover, MoverFrame, OutFrame, OutputSettings, Role};
use crate::pipeline::{FrameSide, Params, Pipeline, RegionKind, Restoration};
use image::{GrayImage, RgbImage};
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};
use tracing::{debug, info, warn};
use wiperd_hal::{Camera, ErrorKind, Frame, MoveDone, PanAxis, Timestamp};

/// Restores a pair; the real one is [`Pipeline`], tests use fakes.
pub trait Restorer: Send + 'static {
    /// Restores into `out`, which the restore stage keeps from pair to pair
    /// so that its frames are not allocated again. `seed_deg`: where the
    /// angle search starts (rotated minus reference).
    fn restore_into(
        &mut self,
        reference: &RgbImage,
        rotated: &RgbImage,
        seed_deg: f64,
        out: &mut Restoration,
    ) -> Result<(), String>;
    /// New thresholds from a config reload.
    fn set_params(&mut self, params: Params);
}

impl Restorer for Pipeline {
    fn restore_into(
        &mut self,
        reference: &RgbImage,
        rotated: &RgbImage,
        seed_deg: f64,
        out: &mut Restoration,
    ) -> Result<(), String> {
        Pipeline::restore_into(self, reference, rotated, seed_deg, out).map_err(|e| e.to_string())
    }

    fn set_params(&mut self, params: Params) {
        match Pipeline::new(*self.model(), params) {
            Ok(p) => *self = p,
            Err(e) => warn!(error = %e, "pipeline: keeping the old thresholds"),
        }
    }
}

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
    /// Stop after this many pairs.
    pub cycles: Option<u64>,
    /// Print a line per pair on stdout.
    pub progress: bool,
    /// Pairs waiting for restoration before new ones are dropped.
    pub restore_queue: usize,
    /// Frames waiting for the disk before new ones are dropped.
    pub write_queue: usize,
    pub notifier: Arc<Notifier>,
    /// First and longest wait between reopen attempts.
    pub backoff: (Duration, Duration),
    /// How long the stages may take to finish after a shutdown request.
    pub drain_timeout: Duration,
}

impl Default for ServiceSettings {
    fn default() -> Self {
        ServiceSettings {
            home_deg: 0.0,
            cycles: None,
            progress: false,
            restore_queue: 2,
            write_queue: 16,
            notifier: Arc::new(Notifier::disabled()),
            backoff: (Duration::from_millis(500), Duration::from_secs(10)),
            drain_timeout: Duration::from_secs(2),
        }
    }
}

/// What happened during a run.
#[derive(Debug, Default)]
pub struct Counters {
    pub captured: AtomicU64,
    pub pairs: AtomicU64,
    pub written_restored: AtomicU64,
    pub written_unrestored: AtomicU64,
    pub dropped: AtomicU64,
    pub write_failures: AtomicU64,
    pub restore_failures: AtomicU64,
    pub camera_lost: AtomicU64,
    pub camera_found: AtomicU64,
    pub ptz_lost: AtomicU64,
    pub ptz_found: AtomicU64,
    pub calibration_warnings: AtomicU64,
}

/// A snapshot of [`Counters`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Summary {
    pub captured: u64,
    pub pairs: u64,
    pub written_restored: u64,
    pub written_unrestored: u64,
    pub dropped: u64,
    pub write_failures: u64,
    pub restore_failures: u64,
    pub camera_lost: u64,
    pub camera_found: u64,
    pub ptz_lost: u64,
    pub ptz_found: u64,
    pub calibration_warnings: u64,
}

impl Counters {
    pub fn summary(&self) -> Summary {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        Summary {
            captured: g(&self.captured),
            pairs: g(&self.pairs),
            written_restored: g(&self.written_restored),
            written_unrestored: g(&self.written_unrestored),
            dropped: g(&self.dropped),
            write_failures: g(&self.write_failures),
            restore_failures: g(&self.restore_failures),
            camera_lost: g(&self.camera_lost),
            camera_found: g(&self.camera_found),
            ptz_lost: g(&self.ptz_lost),
            ptz_found: g(&self.ptz_found),
            calibration_warnings: g(&self.calibration_warnings),
        }
    }
}

fn bump(c: &AtomicU64) -> u64 {
    c.fetch_add(1, Ordering::Relaxed) + 1
}

/// Lets a repeated warning through at most once per period, counting the
/// rest.
#[derive(Debug)]
struct RateLimit {
    period: Duration,
    last: Option<Instant>,
    suppressed: u64,
}

impl RateLimit {
    fn new(period: Duration) -> Self {
        RateLimit {
            period,
            last: None,
            suppressed: 0,
        }
    }

    /// `Some(suppressed since the last one)` when this one may be logged.
    fn allow(&mut self, now: Instant) -> Option<u64> {
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < self.period)
        {
            self.suppressed += 1;
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.suppressed))
    }

    fn reset(&mut self) {
        self.last = None;
        self.suppressed = 0;
    }
}

/// A batch for the writer: the frames of one pair (or one unrestored frame)
/// and what the progress line says about it.
#[derive(Debug)]
struct Batch {
    frames: Vec<OutFrame>,
    report: Option<PairReport>,
}

#[derive(Debug, Clone, Copy)]
struct PairReport {
    cycle: u64,
    commanded_deg: f64,
    estimated_deg: f64,
    noise_fraction: f64,
    movers: usize,
}

/// Runs the daemon until `shutdown` resolves or the cycle limit is reached.
pub async fn serve(
    rig: Rig,
    restorer: Box<dyn Restorer>,
    writer: output::Writer,
    settings: ServiceSettings,
    live: watch::Receiver<Live>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Summary {
    let counters = Arc::new(Counters::default());
    let (stop_tx, stop_rx) = watch::channel(false);
    let stop_requested = Arc::new(Mutex::new(None::<Instant>));
    {
        let stop_requested = stop_requested.clone();
        let drain = settings.drain_timeout;
        tokio::spawn(async move {
            shutdown.await;
            *stop_requested.lock().unwrap() = Some(Instant::now() + drain);
            let _ = stop_tx.send(true);
        });
    }
    let (job_tx, job_rx) = mpsc::channel::<Job<Arc<Frame>>>(settings.restore_queue.max(1));
    let (batch_tx, batch_rx) = mpsc::channel::<Batch>(settings.write_queue.max(1));
    let restorer_busy = Arc::new(AtomicU64::new(0));
    let epoch = Instant::now();

    let restore_thread = {
        let counters = counters.clone();
        let live = live.clone();
        let busy = restorer_busy.clone();
        let batch_tx = batch_tx.clone();
        let search_range = live.borrow().params.search_range_deg;
        std::thread::Builder::new()
            .name("wiperd-restore".into())
            .spawn(move || {
                restore_stage(
                    restorer,
                    job_rx,
                    batch_tx,
                    live,
                    counters,
                    busy,
                    epoch,
                    search_range,
                );
            })
            .expect("spawning a thread")
    };
    let write_thread = {
        let counters = counters.clone();
        let live = live.clone();
        let notifier = settings.notifier.clone();
        let progress = settings.progress;
        let stop_requested = stop_requested.clone();
        std::thread::Builder::new()
            .name("wiperd-write".into())
            .spawn(move || {
                write_stage(
                    writer,
                    batch_rx,
                    live,
                    counters,
                    notifier,
                    progress,
                    stop_requested,
                )
            })
            .expect("spawning a thread")
    };
    drop(batch_tx);

    let drain_timeout = settings.drain_timeout;
    let mut capture = Capture {
        camera: Arc::new(Mutex::new(rig.camera)),
        pan: Arc::new(Mutex::new(rig.pan)),
        settings,
        live,
        jobs: job_tx,
        counters: counters.clone(),
        stop: stop_rx,
        restorer_busy,
        epoch,
        dropped_log: RateLimit::new(Duration::from_secs(10)),
        last_ping: None,
    };
    capture.run().await;
    drop(capture);

    // The capture stage is done: its sender is gone, so the restorer ends
    // after its queue, and the writer after the restorer.
    let joined = tokio::task::spawn_blocking(move || {
        let _ = restore_thread.join();
        let _ = write_thread.join();
    });
    if tokio::time::timeout(drain_timeout + Duration::from_secs(1), joined)
        .await
        .is_err()
    {
        warn!("stages did not finish in time; exiting anyway");
    }
    counters.summary()
}

/// The capture stage's state.
struct Capture {
    camera: Arc<Mutex<Box<dyn Camera>>>,
    pan: Arc<Mutex<Box<dyn PanAxis>>>,
    settings: ServiceSettings,
    live: watch::Receiver<Live>,
    jobs: mpsc::Sender<Job<Arc<Frame>>>,
    counters: Arc<Counters>,
    stop: watch::Receiver<bool>,
    restorer_busy: Arc<AtomicU64>,
    epoch: Instant,
    dropped_log: RateLimit,
    last_ping: Option<Instant>,
}

/// Runs `f` on a blocking thread with the device locked.
async fn on_device<D: ?Sized + Send + 'static, T: Send + 'static>(
    device: &Arc<Mutex<Box<D>>>,
    f: impl FnOnce(&mut D) -> Result<T, wiperd_hal::Error> + Send + 'static,
) -> Result<T, wiperd_hal::Error> {
    let device = device.clone();
    tokio::task::spawn_blocking(move || {
        let mut guard = device
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        f(guard.as_mut())
    })
    .await
    .unwrap_or_else(|e| {
        Err(wiperd_hal::Error::new(
            ErrorKind::Other,
            format!("device thread failed: {e}"),
        ))
    })
}

impl Capture {
    fn stopping(&self) -> bool {
        *self.stop.borrow()
    }

    /// Awaits `f` unless shutdown comes first (`None`).
    async fn or_stop<T>(&self, f: impl Future<Output = T>) -> Option<T> {
        let mut stop = self.stop.clone();
        tokio::select! {
            biased;
            _ = stop.wait_for(|s| *s) => None,
            v = f => Some(v),
        }
    }

    /// Sleeps `d`, pinging the watchdog; false if shutdown came first.
    async fn pause(&mut self, d: Duration) -> bool {
        let until = tokio::time::Instant::now() + d;
        loop {
            self.ping();
            let now = tokio::time::Instant::now();
            if now >= until {
                return !self.stopping();
            }
            let slice = self
                .settings
                .notifier
                .watchdog_interval()
                .unwrap_or(d)
                .min(until - now);
            if self.or_stop(tokio::time::sleep(slice)).await.is_none() {
                return false;
            }
        }
    }

    /// `WATCHDOG=1` while capture runs and restoration is not stuck.
    fn ping(&mut self) {
        let Some(interval) = self.settings.notifier.watchdog_interval() else {
            return;
        };
        let now = Instant::now();
        if self
            .last_ping
            .is_some_and(|t| now.duration_since(t) < interval / 2)
        {
            return;
        }
        let busy_since = self.restorer_busy.load(Ordering::Relaxed);
        let elapsed = now.duration_since(self.epoch).as_millis() as u64;
        // The watchdog timeout is twice the interval: a pair taking longer
        // than that is a stalled pipeline, and systemd should restart us.
        if busy_since != 0 && elapsed.saturating_sub(busy_since) > 2 * interval.as_millis() as u64 {
            return;
        }
        self.settings.notifier.watchdog();
        self.last_ping = Some(now);
    }

    fn dispatch(&mut self, job: Job<Arc<Frame>>) {
        match self.jobs.try_send(job) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(job)) => {
                let n = bump(&self.counters.dropped);
                let what = match &job {
                    Job::Pair { rotated, .. } => format!("pair of cycle {}", rotated.cycle),
                    Job::Unrestored { frame, .. } => format!("frame of cycle {}", frame.cycle),
                };
                if let Some(more) = self.dropped_log.allow(Instant::now()) {
                    warn!(
                        event = "dropped",
                        stage = "restore",
                        total = n,
                        since_last = more,
                        "restoration is behind: dropped the {what}"
                    );
                }
            }
            Err(mpsc::error::TrySendError::Closed(_)) => {
                warn!("restoration stage has stopped");
            }
        }
    }

    /// Moves to `deg` and waits for the move to finish; reopens the port
    /// first if it was lost.
    async fn pan_to(&self, deg: f64, reopen: bool) -> Option<Result<MoveDone, wiperd_hal::Error>> {
        self.or_stop(on_device(&self.pan, move |pan| {
            if reopen {
                pan.reopen()?;
            }
            pan.move_to(deg)?;
            let wait = pan.move_wait();
            pan.wait_done(wait)
        }))
        .await
    }

    async fn discard_before_now(&self) {
        let now = Timestamp::now();
        let _ = on_device(&self.camera, move |camera| {
            camera.discard_before(now);
            Ok(())
        })
        .await;
    }

    async fn run(&mut self) {
        let mut live = *self.live.borrow_and_update();
        let mut alternation = Alternation::new(self.settings.home_deg, live.angle_deg);
        let mut pairing: Pairing<Arc<Frame>> = Pairing::new();
        let (first, max) = self.settings.backoff;
        let mut pan_backoff = Backoff::new(first, max);
        let mut pan_retry_at = tokio::time::Instant::now();
        let mut pan_gone = false;
        let mut camera_backoff = Backoff::new(first, max);
        let mut camera_down = false;
        let mut cycle: u64 = 0;
        let mut pairs: u64 = 0;
        let mut last_capture: Option<tokio::time::Instant> = None;

        // Start from home, so the first frame's position is known.
        let mut pan_ok = match self.pan_to(alternation.current(), false).await {
            None => return,
            Some(Ok(_)) => true,
            Some(Err(e)) => {
                bump(&self.counters.ptz_lost);
                warn!(event = "ptz_lost", error = %e, "pan unit not answering: capturing unrestored frames until it does");
                pan_gone = e.kind() == ErrorKind::Disconnected;
                pan_retry_at += pan_backoff.next_delay();
                false
            }
        };
        let mut reported: Option<f64> = None;
        self.discard_before_now().await;

        'run: loop {
            if self.stopping() {
                break;
            }
            if self.live.has_changed().unwrap_or(false) {
                live = *self.live.borrow_and_update();
                alternation.set_angle(live.angle_deg);
            }
            if let Some(last) = last_capture {
                let due = last + live.interval;
                let now = tokio::time::Instant::now();
                if due > now && !self.pause(due - now).await {
                    break;
                }
            }

            // Capture at the current position.
            last_capture = Some(tokio::time::Instant::now());
            let frame = match self
                .or_stop(on_device(&self.camera, |c| c.next_frame()))
                .await
            {
                None => break,
                Some(Ok(frame)) => frame,
                Some(Err(e)) => {
                    if !camera_down {
                        camera_down = true;
                        bump(&self.counters.camera_lost);
                        warn!(event = "camera_lost", kind = %e.kind(), error = %e, "camera lost: reopening with backoff");
                        if let Some(job) = pairing.break_chain(Unpaired::CameraLost) {
                            self.dispatch(job);
                        }
                    }
                    if !self.pause(camera_backoff.next_delay()).await {
                        break;
                    }
                    let reopened = self.or_stop(on_device(&self.camera, |c| c.reopen())).await;
                    match reopened {
                        None => break,
                        Some(Ok(())) => debug!("camera reopened"),
                        Some(Err(e)) => debug!(error = %e, "camera still gone"),
                    }
                    continue;
                }
            };
            if camera_down {
                // Back only once it delivers a frame again: a camera that
                // reopens but still times out stays lost, without a log flood.
                camera_down = false;
                camera_backoff.reset();
                bump(&self.counters.camera_found);
                info!(event = "camera_found", "camera is back");
            }
            bump(&self.counters.captured);
            let captured = Captured {
                frame: Arc::new(frame),
                position_deg: pan_ok.then(|| alternation.current()),
                reported_deg: if pan_ok { reported } else { None },
                cycle,
            };
            cycle += 1;
            for job in pairing.push(captured) {
                if matches!(job, Job::Pair { .. }) {
                    pairs += 1;
                    bump(&self.counters.pairs);
                }
                self.dispatch(job);
            }
            self.ping();
            if self.settings.cycles.is_some_and(|n| pairs >= n) {
                break;
            }

            // Pan to the other position, or, with the pan unit silent, wait
            // for the next retry (which also paces the unrestored frames).
            if !pan_ok {
                let now = tokio::time::Instant::now();
                if pan_retry_at > now && !self.pause(pan_retry_at - now).await {
                    break 'run;
                }
            }
            let target = alternation.other();
            match self.pan_to(target, pan_gone).await {
                None => break,
                Some(Ok(done)) => {
                    if !pan_ok {
                        bump(&self.counters.ptz_found);
                        info!(event = "ptz_found", "pan unit answers again");
                        pan_backoff.reset();
                    }
                    pan_ok = true;
                    pan_gone = false;
                    alternation.advance();
                    reported = done.position_deg;
                    // Frames exposed while the camera turned are useless.
                    self.discard_before_now().await;
                }
                Some(Err(e)) => {
                    if pan_ok {
                        bump(&self.counters.ptz_lost);
                        warn!(event = "ptz_lost", kind = %e.kind(), error = %e, "pan unit not answering: capturing unrestored frames until it does");
                    } else {
                        debug!(error = %e, "pan unit still not answering");
                    }
                    pan_ok = false;
                    pan_gone = e.kind() == ErrorKind::Disconnected;
                    pan_retry_at = tokio::time::Instant::now() + pan_backoff.next_delay();
                }
            }
        }
        if let Some(job) = pairing.break_chain(Unpaired::Shutdown) {
            self.dispatch(job);
        }
    }
}

/// Fraction of a mask's pixels that are set.
fn fraction_set(mask: &GrayImage) -> f64 {
    let n = mask.as_raw().len().max(1);
    mask.as_raw().iter().filter(|&&v| v > 0).count() as f64 / n as f64
}

/// The moving objects seen in one frame of the pair, in that frame's pixels.
fn movers_in(restoration: &Restoration, side: FrameSide) -> Vec<Mover> {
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

fn record(captured: &Captured<Arc<Frame>>, role: Role) -> FrameRecord {
    FrameRecord {
        time: String::new(),
        cycle: captured.cycle,
        sequence: captured.frame.sequence,
        role,
        file: String::new(),
        restored: false,
        reason: None,
        position_deg: captured.position_deg,
        commanded_pan_deg: None,
        estimated_pan_deg: None,
        noise_fraction: None,
        movers: Vec::new(),
    }
}

fn unrestored(captured: &Captured<Arc<Frame>>, why: Unpaired) -> OutFrame {
    let mut rec = record(captured, Role::Raw);
    rec.reason = Some(why.reason().to_string());
    OutFrame {
        image: captured.frame.image.clone(),
        wall_time: captured.frame.wall_time,
        record: rec,
    }
}

#[allow(clippy::too_many_arguments)]
fn restore_stage(
    mut restorer: Box<dyn Restorer>,
    mut jobs: mpsc::Receiver<Job<Arc<Frame>>>,
    batches: mpsc::Sender<Batch>,
    mut live: watch::Receiver<Live>,
    counters: Arc<Counters>,
    busy: Arc<AtomicU64>,
    epoch: Instant,
    search_range_deg: f64,
) {
    let mut calibration = Calibration::new(6, search_range_deg);
    // Restored into pair after pair; the frames written are copied out.
    let mut restoration = Restoration::default();
    let mut dropped_log = RateLimit::new(Duration::from_secs(10));
    while let Some(job) = jobs.blocking_recv() {
        if live.has_changed().unwrap_or(false) {
            let params = live.borrow_and_update().params;
            restorer.set_params(params);
            calibration.set_search_range(params.search_range_deg);
        }
        let batch = match job {
            Job::Unrestored { frame, why } => Batch {
                frames: vec![unrestored(&frame, why)],
                report: None,
            },
            Job::Pair {
                reference,
                rotated,
                commanded_deg,
                seed_deg,
                write_reference,
            } => {
                busy.store(
                    (Instant::now().duration_since(epoch).as_millis() as u64).max(1),
                    Ordering::Relaxed,
                );
                let result = restorer.restore_into(
                    &reference.frame.image,
                    &rotated.frame.image,
                    seed_deg,
                    &mut restoration,
                );
                busy.store(0, Ordering::Relaxed);
                match result {
                    Ok(()) => pair_batch(
                        &restoration,
                        &reference,
                        &rotated,
                        commanded_deg,
                        seed_deg,
                        write_reference,
                        &mut calibration,
                        &counters,
                    ),
                    Err(e) => {
                        bump(&counters.restore_failures);
                        warn!(cycle = rotated.cycle, error = %e, "restoration failed: writing the frames unrestored");
                        let mut frames = Vec::new();
                        if write_reference {
                            frames.push(unrestored(&reference, Unpaired::RestoreFailed));
                        }
                        frames.push(unrestored(&rotated, Unpaired::RestoreFailed));
                        Batch {
                            frames,
                            report: None,
                        }
                    }
                }
            }
        };
        match batches.try_send(batch) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(batch)) => {
                let n = counters
                    .dropped
                    .fetch_add(batch.frames.len() as u64, Ordering::Relaxed);
                if let Some(more) = dropped_log.allow(Instant::now()) {
                    warn!(
                        event = "dropped",
                        stage = "write",
                        total = n + batch.frames.len() as u64,
                        since_last = more,
                        "the disk is behind: dropped {} frame(s)",
                        batch.frames.len()
                    );
                }
            }
            Err(mpsc::error::TrySendError::Closed(_)) => break,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn pair_batch(
    r: &Restoration,
    reference: &Captured<Arc<Frame>>,
    rotated: &Captured<Arc<Frame>>,
    commanded_deg: f64,
    seed_deg: f64,
    write_reference: bool,
    calibration: &mut Calibration,
    counters: &Counters,
) -> Batch {
    let movers_ref = movers_in(r, FrameSide::Reference);
    let movers_rot = movers_in(r, FrameSide::Rotated);
    let noise_ref = fraction_set(&r.noise_reference);
    let noise_rot = fraction_set(&r.noise_rotated);
    let moving_regions = r
        .regions
        .iter()
        .filter(|x| x.kind == RegionKind::Moving)
        .count();
    info!(
        cycle = rotated.cycle,
        commanded_deg,
        estimated_deg = r.pan_deg,
        noise_pct = 100.0 * noise_rot,
        movers = moving_regions,
        ms = r.timings.total,
        "pair restored"
    );
    if let Some(issue) = calibration.observe(commanded_deg, seed_deg, r.pan_deg) {
        bump(&counters.calibration_warnings);
        warn!(event = "calibration_warning", "{}", issue.message());
    }
    let full = |captured: &Captured<Arc<Frame>>, role, image: &RgbImage, noise, movers| {
        let mut rec = record(captured, role);
        rec.restored = true;
        rec.commanded_pan_deg = Some(commanded_deg);
        rec.estimated_pan_deg = Some(r.pan_deg);
        rec.noise_fraction = Some(noise);
        rec.movers = movers;
        OutFrame {
            image: image.clone(),
            wall_time: captured.frame.wall_time,
            record: rec,
        }
    };
    let mut frames = Vec::new();
    if write_reference {
        frames.push(full(
            reference,
            Role::Reference,
            &r.restored_reference,
            noise_ref,
            movers_ref,
        ));
    }
    frames.push(full(
        rotated,
        Role::Rotated,
        &r.restored_rotated,
        noise_rot,
        movers_rot,
    ));
    Batch {
        frames,
        report: Some(PairReport {
            cycle: rotated.cycle,
            commanded_deg,
            estimated_deg: r.pan_deg,
            noise_fraction: noise_rot,
            movers: moving_regions,
        }),
    }
}

fn write_stage(
    mut writer: output::Writer,
    mut batches: mpsc::Receiver<Batch>,
    mut live: watch::Receiver<Live>,
    counters: Arc<Counters>,
    notifier: Arc<Notifier>,
    progress: bool,
    stop_requested: Arc<Mutex<Option<Instant>>>,
) {
    let mut failing = false;
    let mut failure_log = RateLimit::new(Duration::from_secs(60));
    let mut abandoned = 0u64;
    while let Some(batch) = batches.blocking_recv() {
        if live.has_changed().unwrap_or(false) {
            writer.set_settings(live.borrow_and_update().output);
        }
        // After a stop request, finish within the drain time; what is left
        // is abandoned (never half-written).
        if stop_requested
            .lock()
            .unwrap()
            .is_some_and(|deadline| Instant::now() >= deadline)
        {
            abandoned += batch.frames.len() as u64;
            continue;
        }
        let mut wrote = 0;
        for frame in batch.frames {
            let restored = frame.record.restored;
            match writer.write(frame) {
                Ok(rec) => {
                    wrote += 1;
                    bump(if restored {
                        &counters.written_restored
                    } else {
                        &counters.written_unrestored
                    });
                    if failing {
                        failing = false;
                        failure_log.reset();
                        info!(event = "write_resumed", file = %rec.file, "writing frames again");
                    }
                }
                Err(e) => {
                    let n = bump(&counters.write_failures);
                    failing = true;
                    if let Some(more) = failure_log.allow(Instant::now()) {
                        warn!(event = "write_failed", total = n, since_last = more, error = %e, "cannot write frames (disk full or read-only?): dropping them, still capturing");
                    }
                }
            }
        }
        if let Some(report) = batch.report {
            let line = format!(
                "cycle {}: pan {:+.2}° (cmd {:+.2}), noise {:.1}%, {} mover{}, wrote {} frame{}",
                report.cycle,
                report.estimated_deg,
                report.commanded_deg,
                100.0 * report.noise_fraction,
                report.movers,
                if report.movers == 1 { "" } else { "s" },
                wrote,
                if wrote == 1 { "" } else { "s" },
            );
            if progress {
                println!("{line}");
            }
            notifier.status(&line);
        }
    }
    if abandoned > 0 {
        warn!(
            event = "dropped",
            stage = "write",
            frames = abandoned,
            "stopping: abandoned frames not yet written"
        );
        counters.dropped.fetch_add(abandoned, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_limit_lets_one_through_per_period() {
        let mut r = RateLimit::new(Duration::from_secs(10));
        let t = Instant::now();
        assert_eq!(r.allow(t), Some(0));
        assert_eq!(r.allow(t + Duration::from_secs(1)), None);
        assert_eq!(r.allow(t + Duration::from_secs(2)), None);
        assert_eq!(r.allow(t + Duration::from_secs(11)), Some(2));
        r.reset();
        assert_eq!(r.allow(t + Duration::from_secs(12)), Some(0));
    }

    #[test]
    fn fraction_counts_set_pixels() {
        let mut m = GrayImage::new(10, 10);
        for x in 0..10 {
            m.put_pixel(x, 0, image::Luma([255]));
        }
        assert!((fraction_set(&m) - 0.1).abs() < 1e-12);
    }
}

/// The cycle against fake hardware: pairing, faults, back-pressure, write
/// failures. Time is tokio's paused clock where the test waits.
#[cfg(test)]
mod cycle_tests {
    use super::*;
    use crate::daemon::output::{ImageFormat, LOG_NAME, Writer};
    use crate::daemon::retention::Limits;
    use crate::pipeline::{StageTimings, Thresholds};
    use std::sync::atomic::{AtomicBool, AtomicU32};
    use std::time::{SystemTime, UNIX_EPOCH};
    use wiperd_hal::MoveEvidence;

    #[derive(Default)]
    struct CameraScript {
        /// next_frame calls still to fail.
        fail_frames: AtomicU32,
        /// reopen calls still to fail.
        fail_reopens: AtomicU32,
        reopen_times: Mutex<Vec<tokio::time::Instant>>,
        /// Wall time of frames: seconds since the epoch.
        wall_secs: AtomicU64,
        /// Frames after this sequence number are dated a day later (0: never).
        next_day_after: AtomicU64,
    }

    struct FakeCamera {
        script: Arc<CameraScript>,
        sequence: u64,
        dead: bool,
    }

    impl Camera for FakeCamera {
        fn start(&mut self) -> wiperd_hal::Result<()> {
            Ok(())
        }
        fn stop(&mut self) -> wiperd_hal::Result<()> {
            Ok(())
        }
        fn format(&self) -> wiperd_hal::FrameFormat {
            wiperd_hal::FrameFormat {
                width: 32,
                height: 24,
                pixel_format: wiperd_hal::PixelFormat::Rgb3,
                fps: 60.0,
            }
        }
        fn next_frame(&mut self) -> wiperd_hal::Result<Frame> {
            if self.dead || self.script.fail_frames.load(Ordering::SeqCst) > 0 {
                let _ =
                    self.script
                        .fail_frames
                        .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1));
                self.dead = true;
                return Err(wiperd_hal::Error::new(
                    ErrorKind::Disconnected,
                    "fake camera unplugged",
                ));
            }
            // A camera's frame rate: the stages downstream keep up with it.
            std::thread::sleep(Duration::from_millis(15));
            self.sequence += 1;
            let next_day = self.script.next_day_after.load(Ordering::SeqCst);
            let day = if next_day > 0 && self.sequence > next_day {
                86_400
            } else {
                0
            };
            let wall = UNIX_EPOCH
                + Duration::from_secs(self.script.wall_secs.load(Ordering::SeqCst) + day)
                + Duration::from_millis(self.sequence);
            Ok(Frame {
                image: RgbImage::from_pixel(32, 24, image::Rgb([self.sequence as u8, 0, 0])),
                timestamp: Timestamp::now(),
                wall_time: wall,
                sequence: self.sequence,
            })
        }
        fn discard_before(&mut self, _instant: Timestamp) {}
        fn reopen(&mut self) -> wiperd_hal::Result<()> {
            self.script
                .reopen_times
                .lock()
                .unwrap()
                .push(tokio::time::Instant::now());
            if self.script.fail_reopens.load(Ordering::SeqCst) > 0 {
                self.script.fail_reopens.fetch_sub(1, Ordering::SeqCst);
                return Err(wiperd_hal::Error::new(
                    ErrorKind::Disconnected,
                    "still unplugged",
                ));
            }
            self.dead = false;
            Ok(())
        }
    }

    #[derive(Default)]
    struct PanScript {
        /// Every move times out.
        silent: AtomicBool,
    }

    struct FakePan {
        script: Arc<PanScript>,
        target: f64,
    }

    impl PanAxis for FakePan {
        fn move_by(&mut self, delta_deg: f64) -> wiperd_hal::Result<()> {
            self.move_to(self.target + delta_deg)
        }
        fn stop(&mut self) -> wiperd_hal::Result<()> {
            Ok(())
        }
        fn position(&mut self) -> wiperd_hal::Result<Option<f64>> {
            Ok(Some(self.target))
        }
        fn move_wait(&self) -> Duration {
            Duration::from_secs(1)
        }
        fn move_to(&mut self, deg: f64) -> wiperd_hal::Result<()> {
            let s = &self.script;
            if s.silent.load(Ordering::SeqCst) {
                return Err(wiperd_hal::Error::new(
                    ErrorKind::Timeout,
                    "fake pan unit: no reply",
                ));
            }
            self.target = deg;
            Ok(())
        }
        fn wait_done(&mut self, _timeout: Duration) -> wiperd_hal::Result<MoveDone> {
            Ok(MoveDone {
                evidence: MoveEvidence::PositionFeedback,
                position_deg: Some(self.target),
            })
        }
        fn reopen(&mut self) -> wiperd_hal::Result<()> {
            Ok(())
        }
    }

    /// Restores nothing: hands the frames back, estimates `scale` times
    /// the seed, optionally slowly.
    struct FakeRestorer {
        scale: f64,
        delay: Duration,
    }

    impl Restorer for FakeRestorer {
        fn restore_into(
            &mut self,
            reference: &RgbImage,
            rotated: &RgbImage,
            seed_deg: f64,
            out: &mut Restoration,
        ) -> Result<(), String> {
            std::thread::sleep(self.delay);
            let (w, h) = reference.dimensions();
            let mut noise = GrayImage::new(w, h);
            noise.put_pixel(0, 0, image::Luma([255]));
            *out = Restoration {
                pan_deg: seed_deg * self.scale,
                thresholds: Thresholds {
                    t1: 30.0,
                    t1_low: 15.0,
                    t2: 0.5,
                },
                corrected_reference: reference.clone(),
                corrected_rotated: rotated.clone(),
                restored_reference: reference.clone(),
                restored_rotated: rotated.clone(),
                noise_reference: noise.clone(),
                noise_rotated: noise,
                moving: GrayImage::new(w, h),
                common_view: GrayImage::new(w, h),
                regions: Vec::new(),
                timings: StageTimings::default(),
            };
            Ok(())
        }
        fn set_params(&mut self, _params: Params) {}
    }

    struct Run {
        summary: Summary,
        records: Vec<FrameRecord>,
        _dir: tempfile::TempDir,
    }

    fn live() -> Live {
        Live {
            angle_deg: 5.0,
            interval: Duration::ZERO,
            params: Params::default(),
            output: OutputSettings {
                format: ImageFormat::Png,
                jpeg_quality: 90,
                limits: Limits::default(),
            },
        }
    }

    async fn run(
        camera: Arc<CameraScript>,
        pan: Arc<PanScript>,
        restorer: FakeRestorer,
        cycles: u64,
        prepare: impl FnOnce(&Path),
    ) -> Run {
        let dir = tempfile::tempdir().unwrap();
        prepare(dir.path());
        let writer = Writer::open(dir.path(), live().output).unwrap();
        let rig = Rig {
            camera: Box::new(FakeCamera {
                script: camera,
                sequence: 0,
                dead: false,
            }),
            pan: Box::new(FakePan {
                script: pan,
                target: 0.0,
            }),
        };
        let settings = ServiceSettings {
            cycles: Some(cycles),
            ..ServiceSettings::default()
        };
        let (_live_tx, live_rx) = watch::channel(live());
        let summary = serve(
            rig,
            Box::new(restorer),
            writer,
            settings,
            live_rx,
            std::future::pending(),
        )
        .await;
        let log = std::fs::read_to_string(dir.path().join(LOG_NAME)).unwrap_or_default();
        let records = log
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        Run {
            summary,
            records,
            _dir: dir,
        }
    }

    use std::path::Path;

    fn fast() -> FakeRestorer {
        FakeRestorer {
            scale: 1.0,
            delay: Duration::ZERO,
        }
    }

    #[tokio::test]
    async fn every_captured_frame_is_written_once_in_order() {
        let r = run(Default::default(), Default::default(), fast(), 6, |_| {}).await;
        assert_eq!(r.summary.captured, 7);
        assert_eq!(r.summary.pairs, 6);
        assert_eq!(r.summary.written_restored, 7);
        let cycles: Vec<u64> = r.records.iter().map(|x| x.cycle).collect();
        assert_eq!(cycles, (0..7).collect::<Vec<_>>());
        assert_eq!(r.records[0].role, Role::Reference);
        assert!(
            r.records[1..]
                .iter()
                .all(|x| x.role == Role::Rotated && x.restored)
        );
        let commanded: Vec<f64> = r
            .records
            .iter()
            .map(|x| x.commanded_pan_deg.unwrap())
            .collect();
        assert_eq!(commanded, vec![5.0, 5.0, -5.0, 5.0, -5.0, 5.0, -5.0]);
        let positions: Vec<f64> = r.records.iter().map(|x| x.position_deg.unwrap()).collect();
        assert_eq!(positions, vec![0.0, 5.0, 0.0, 5.0, 0.0, 5.0, 0.0]);
        assert!(
            r.records
                .iter()
                .all(|x| x.noise_fraction == Some(1.0 / (32.0 * 24.0)))
        );
    }

    #[tokio::test(start_paused = true)]
    async fn lost_camera_is_reopened_with_backoff() {
        let camera = Arc::new(CameraScript::default());
        camera.fail_frames.store(1, Ordering::SeqCst);
        camera.fail_reopens.store(2, Ordering::SeqCst);
        let start = tokio::time::Instant::now();
        let r = run(camera.clone(), Default::default(), fast(), 3, |_| {}).await;
        assert_eq!((r.summary.camera_lost, r.summary.camera_found), (1, 1));
        let times: Vec<u128> = camera
            .reopen_times
            .lock()
            .unwrap()
            .iter()
            .map(|t| t.duration_since(start).as_millis())
            .collect();
        // 0.5 s, then 1 s, then 2 s later: 500, 1500, 3500 ms.
        assert_eq!(times.len(), 3);
        for (got, want) in times.iter().zip([500u128, 1500, 3500]) {
            assert!(got.abs_diff(want) < 100, "reopen times {times:?}");
        }
        assert_eq!(r.summary.pairs, 3);
        assert_eq!(r.summary.written_restored, 4);
    }

    #[tokio::test(start_paused = true)]
    async fn silent_pan_unit_gives_unrestored_frames_then_recovers() {
        let pan = Arc::new(PanScript::default());
        // Silent from the start (home move included) for 5 s.
        pan.silent.store(true, Ordering::SeqCst);
        let handle = tokio::spawn(run(Default::default(), pan.clone(), fast(), 4, |_| {}));
        tokio::time::sleep(Duration::from_secs(5)).await;
        pan.silent.store(false, Ordering::SeqCst);
        let r = handle.await.unwrap();
        assert_eq!(r.summary.ptz_lost, 1);
        assert_eq!(r.summary.ptz_found, 1);
        assert!(r.summary.written_unrestored >= 2, "{:?}", r.summary);
        let unrestored: Vec<&FrameRecord> = r.records.iter().filter(|x| !x.restored).collect();
        assert!(
            unrestored
                .iter()
                .all(|x| x.reason.as_deref() == Some("pan unit not answering")
                    && x.role == Role::Raw)
        );
        assert_eq!(
            r.records.iter().filter(|x| x.restored).count() as u64,
            r.summary.written_restored
        );
        // Every captured frame written exactly once.
        let cycles: Vec<u64> = r.records.iter().map(|x| x.cycle).collect();
        assert_eq!(cycles, (0..r.summary.captured).collect::<Vec<_>>());
        // Unrestored frames were paced by the retry backoff, not taken at
        // the camera's rate: 5 s of silence gives a handful, not hundreds.
        assert!(r.summary.written_unrestored <= 6, "{:?}", r.summary);
    }

    #[tokio::test]
    async fn slow_restoration_drops_pairs_instead_of_stalling_capture() {
        let slow = FakeRestorer {
            scale: 1.0,
            delay: Duration::from_millis(150),
        };
        let started = Instant::now();
        let r = run(Default::default(), Default::default(), slow, 30, |_| {}).await;
        assert_eq!(r.summary.captured, 31);
        assert!(r.summary.dropped > 0, "{:?}", r.summary);
        // Capture did not wait for 30 restorations of 150 ms.
        assert!(started.elapsed() < Duration::from_secs(3));
        assert_eq!(
            r.records.len() as u64,
            r.summary.written_restored + r.summary.written_unrestored
        );
    }

    #[tokio::test]
    async fn write_failures_are_counted_and_writing_resumes() {
        let camera = Arc::new(CameraScript::default());
        // 2030-01-01: that day's folder is a file, so writes fail; from the
        // fifth frame on, frames are dated 2030-01-02 and writes work again.
        camera.wall_secs.store(1_893_456_000, Ordering::SeqCst);
        camera.next_day_after.store(4, Ordering::SeqCst);
        let r = run(camera, Default::default(), fast(), 10, |dir| {
            std::fs::write(dir.join("2030-01-01"), b"in the way").unwrap();
        })
        .await;
        assert_eq!(r.summary.write_failures, 4, "{:?}", r.summary);
        assert_eq!(r.summary.written_restored, 7, "{:?}", r.summary);
        assert!(r.records.iter().all(|x| x.file.starts_with("2030-01-02/")));
        assert_eq!(r.records.len() as u64, r.summary.written_restored);
    }

    #[tokio::test]
    async fn persistent_angle_gap_raises_one_calibration_warning() {
        let off = FakeRestorer {
            scale: 1.3,
            delay: Duration::ZERO,
        };
        let r = run(Default::default(), Default::default(), off, 12, |_| {}).await;
        assert_eq!(r.summary.calibration_warnings, 1);
        let ok = run(Default::default(), Default::default(), fast(), 12, |_| {}).await;
        assert_eq!(ok.summary.calibration_warnings, 0);
    }

    #[tokio::test]
    async fn shutdown_future_stops_the_daemon() {
        let dir = tempfile::tempdir().unwrap();
        let writer = Writer::open(dir.path(), live().output).unwrap();
        let rig = Rig {
            camera: Box::new(FakeCamera {
                script: Default::default(),
                sequence: 0,
                dead: false,
            }),
            pan: Box::new(FakePan {
                script: Default::default(),
                target: 0.0,
            }),
        };
        let (_tx, rx) = watch::channel(live());
        let shutdown = tokio::time::sleep(Duration::from_millis(200));
        let started = Instant::now();
        let summary = serve(
            rig,
            Box::new(fast()),
            writer,
            ServiceSettings::default(),
            rx,
            shutdown,
        )
        .await;
        assert!(started.elapsed() < Duration::from_secs(2));
        assert!(summary.captured > 0);
        let _ = SystemTime::now();
    }
}
