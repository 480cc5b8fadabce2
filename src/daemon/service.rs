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
use super::hardware::{CameraSource, DeviceError, PanUnit, Rig};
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
use wiperd_hal::{ErrorKind, Frame, MoveDone, Timestamp};

/// Restores a pair; the real one is [`Pipeline`], tests use fakes.
pub trait Restorer: Send + 'static {
    /// `seed_deg`: where the angle search starts (rotated minus reference).
    fn restore(&mut self, reference: &RgbImage, rotated: &RgbImage, seed_deg: f64) -> Result<Restoration, String>;
    /// New thresholds from a config reload.
    fn set_params(&mut self, params: Params);
}

impl Restorer for Pipeline {
    fn restore(&mut self, reference: &RgbImage, rotated: &RgbImage, seed_deg: f64) -> Result<Restoration, String> {
        Pipeline::restore(self, reference, rotated, seed_deg).map_err(|e| e.to_string())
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
            drain_timeout: Duration::from_secs(3),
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
        RateLimit { period, last: None, suppressed: 0 }
    }

    /// `Some(suppressed since the last one)` when this one may be logged.
    fn allow(&mut self, now: Instant) -> Option<u64> {
        if self.last.is_some_and(|t| now.duration_since(t) < self.period) {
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
                restore_stage(restorer, job_rx, batch_tx, live, counters, busy, epoch, search_range);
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
            .spawn(move || write_stage(writer, batch_rx, live, counters, notifier, progress, stop_requested))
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
    if tokio::time::timeout(drain_timeout + Duration::from_secs(1), joined).await.is_err() {
        warn!("stages did not finish in time; exiting anyway");
    }
    counters.summary()
}

/// The capture stage's state.
struct Capture {
    camera: Arc<Mutex<Box<dyn CameraSource>>>,
    pan: Arc<Mutex<Box<dyn PanUnit>>>,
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
    f: impl FnOnce(&mut D) -> Result<T, DeviceError> + Send + 'static,
) -> Result<T, DeviceError> {
    let device = device.clone();
    tokio::task::spawn_blocking(move || {
        let mut guard = device.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        f(guard.as_mut())
    })
    .await
    .unwrap_or_else(|e| Err(DeviceError::new(ErrorKind::Other, format!("device thread failed: {e}"))))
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
            let slice = self.settings.notifier.watchdog_interval().unwrap_or(d).min(until - now);
            if self.or_stop(tokio::time::sleep(slice)).await.is_none() {
                return false;
            }
        }
    }

    /// `WATCHDOG=1` while capture runs and restoration is not stuck.
    fn ping(&mut self) {
        let Some(interval) = self.settings.notifier.watchdog_interval() else { return };
        let now = Instant::now();
        if self.last_ping.is_some_and(|t| now.duration_since(t) < interval / 2) {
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
                    warn!(event = "dropped", stage = "restore", total = n, since_last = more, "restoration is behind: dropped the {what}");
                }
            }
            Err(mpsc::error::TrySendError::Closed(_)) => {
                warn!("restoration stage has stopped");
            }
        }
    }

    /// Moves to `deg` and waits for the move to finish; reopens the port
    /// first if it was lost.
    async fn pan_to(&self, deg: f64, reopen: bool) -> Option<Result<MoveDone, DeviceError>> {
        self.or_stop(on_device(&self.pan, move |pan: &mut dyn PanUnit| {
            if reopen {
                pan.reopen()?;
            }
            pan.move_to(deg)?;
            pan.wait_done()
        }))
        .await
    }

    async fn discard_before_now(&self) {
        let now = Timestamp::now();
        let _ = on_device(&self.camera, move |camera: &mut dyn CameraSource| {
            camera.discard_before(now);
            Ok(())
        })
        .await;
    }

    /// Reopens the camera with backoff until it works; false on shutdown.
    async fn recover_camera(&mut self) -> bool {
        let (first, max) = self.settings.backoff;
        let mut backoff = Backoff::new(first, max);
        loop {
            if !self.pause(backoff.next_delay()).await {
                return false;
            }
            match self.or_stop(on_device(&self.camera, |camera: &mut dyn CameraSource| camera.reopen())).await {
                None => return false,
                Some(Ok(())) => {
                    bump(&self.counters.camera_found);
                    info!(event = "camera_found", "camera is back");
                    return true;
                }
                Some(Err(e)) => debug!(error = %e, "camera still gone"),
            }
        }
    }

    async fn run(&mut self) {
        let mut live = *self.live.borrow_and_update();
        let mut alternation = Alternation::new(self.settings.home_deg, live.angle_deg);
        let mut pairing: Pairing<Arc<Frame>> = Pairing::new();
        let (first, max) = self.settings.backoff;
        let mut pan_backoff = Backoff::new(first, max);
        let mut pan_retry_at = tokio::time::Instant::now();
        let mut pan_gone = false;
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
                pan_gone = e.kind == ErrorKind::Disconnected;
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
            let frame = match self.or_stop(on_device(&self.camera, |c: &mut dyn CameraSource| c.next_frame())).await {
                None => break,
                Some(Ok(frame)) => frame,
                Some(Err(e)) => {
                    bump(&self.counters.camera_lost);
                    warn!(event = "camera_lost", kind = %e.kind, error = %e, "camera lost: reopening with backoff");
                    if let Some(job) = pairing.break_chain(Unpaired::CameraLost) {
                        self.dispatch(job);
                    }
                    if !self.recover_camera().await {
                        break;
                    }
                    continue;
                }
            };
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
                        warn!(event = "ptz_lost", kind = %e.kind, error = %e, "pan unit not answering: capturing unrestored frames until it does");
                    } else {
                        debug!(error = %e, "pan unit still not answering");
                    }
                    pan_ok = false;
                    pan_gone = e.kind == ErrorKind::Disconnected;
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
            Some(Mover { bbox, pixels: r.pixels, frame: MoverFrame::from(frame) })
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
    OutFrame { image: captured.frame.image.clone(), wall_time: captured.frame.wall_time, record: rec }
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
    let mut dropped_log = RateLimit::new(Duration::from_secs(10));
    while let Some(job) = jobs.blocking_recv() {
        if live.has_changed().unwrap_or(false) {
            let params = live.borrow_and_update().params;
            restorer.set_params(params);
            calibration.set_search_range(params.search_range_deg);
        }
        let batch = match job {
            Job::Unrestored { frame, why } => Batch { frames: vec![unrestored(&frame, why)], report: None },
            Job::Pair { reference, rotated, commanded_deg, seed_deg, write_reference } => {
                busy.store((Instant::now().duration_since(epoch).as_millis() as u64).max(1), Ordering::Relaxed);
                let result = restorer.restore(&reference.frame.image, &rotated.frame.image, seed_deg);
                busy.store(0, Ordering::Relaxed);
                match result {
                    Ok(r) => pair_batch(&r, &reference, &rotated, commanded_deg, seed_deg, write_reference, &mut calibration, &counters),
                    Err(e) => {
                        bump(&counters.restore_failures);
                        warn!(cycle = rotated.cycle, error = %e, "restoration failed: writing the frames unrestored");
                        let mut frames = Vec::new();
                        if write_reference {
                            frames.push(unrestored(&reference, Unpaired::RestoreFailed));
                        }
                        frames.push(unrestored(&rotated, Unpaired::RestoreFailed));
                        Batch { frames, report: None }
                    }
                }
            }
        };
        match batches.try_send(batch) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(batch)) => {
                let n = counters.dropped.fetch_add(batch.frames.len() as u64, Ordering::Relaxed);
                if let Some(more) = dropped_log.allow(Instant::now()) {
                    warn!(event = "dropped", stage = "write", total = n + batch.frames.len() as u64, since_last = more, "the disk is behind: dropped {} frame(s)", batch.frames.len());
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
    let moving_regions = r.regions.iter().filter(|x| x.kind == RegionKind::Moving).count();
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
        OutFrame { image: image.clone(), wall_time: captured.frame.wall_time, record: rec }
    };
    let mut frames = Vec::new();
    if write_reference {
        frames.push(full(reference, Role::Reference, &r.restored_reference, noise_ref, movers_ref));
    }
    frames.push(full(rotated, Role::Rotated, &r.restored_rotated, noise_rot, movers_rot));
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
        if stop_requested.lock().unwrap().is_some_and(|deadline| Instant::now() >= deadline) {
            abandoned += batch.frames.len() as u64;
            continue;
        }
        let mut wrote = 0;
        for frame in batch.frames {
            let restored = frame.record.restored;
            match writer.write(frame) {
                Ok(rec) => {
                    wrote += 1;
                    bump(if restored { &counters.written_restored } else { &counters.written_unrestored });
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
        warn!(event = "dropped", stage = "write", frames = abandoned, "stopping: abandoned frames not yet written");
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
