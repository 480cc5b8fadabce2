//! The events stage (issue 15): takes the frames from the write stage
//! with what the tracker (run there, see [`EventsFeed`]) made of them,
//! judges the lens, and says so: `events.jsonl` and snapshot JPEGs under
//! the output directory, [`Watchers::publish_event`] /
//! [`Watchers::publish_lens`], MQTT and hooks.
//!
//! It never holds capture up: the frames reach it through a bounded queue
//! (a frame without news is skipped when it is full, counted as `lagged`;
//! one with news waits, in the write stage, which has its own bounded
//! queue); MQTT and hooks have bounded queues too.

pub mod config;
pub mod hooks;
pub mod mqtt;

use super::observe::{Observed, Watchers};
use super::output::{self, ImageFormat, OutFrame};
use super::records::fraction_set;
use crate::events::lens::{LensJudge, LensSample, LensSettings, count_blobs};
use crate::events::tracker::{self, FrameMovers, SNAPSHOT_DIR, Step, Tracker, TrackerSettings};
use crate::events::{EventKind, EventMessage, LensHealth};
use config::{HooksConfig, MqttConfig};
use hooks::{HookKind, Hooks};
use image::{GrayImage, RgbImage};
use mqtt::Mqtt;
use std::io::{self, BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tracing::{info, warn};

/// The events log's file name under the output directory.
pub const EVENTS_LOG: &str = "events.jsonl";

/// Held while `events.jsonl` is appended to or rewritten: the events stage
/// appends, and the writer's retention trims it from another thread.
pub static EVENTS_LOG_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn lock_events_log() -> std::sync::MutexGuard<'static, ()> {
    EVENTS_LOG_LOCK
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// What the events stage needs.
#[derive(Debug, Clone)]
pub struct EventsSettings {
    pub camera: String,
    pub tracker: TrackerSettings,
    pub lens: LensSettings,
    pub home_deg: f64,
    /// The output directory.
    pub dir: PathBuf,
    pub jpeg_quality: u8,
    /// No frame for this long: the camera is lost.
    pub camera_lost_after: Duration,
    pub hooks: HooksConfig,
    pub mqtt: Option<MqttConfig>,
    /// How often the restored frame goes to MQTT (the HA camera).
    pub frame_every: Duration,
}

impl EventsSettings {
    pub fn from_config(config: &super::config::Config, focal_px: f64) -> Self {
        EventsSettings {
            camera: config.events.camera.clone(),
            tracker: config.events.tracker(focal_px),
            lens: config.lens.settings(),
            home_deg: config.pan.home_deg,
            dir: config.output.dir.clone(),
            jpeg_quality: config.output.jpeg_quality,
            camera_lost_after: Duration::from_secs_f64(config.events.camera_lost_after_s),
            hooks: config.hooks.clone(),
            mqtt: config.mqtt.enabled.then(|| config.mqtt.clone()),
            frame_every: Duration::from_secs(5),
        }
    }
}

enum Input {
    /// A frame as the write stage took it, with what the tracker made of
    /// it there.
    Frame(Arc<Observed>, Step),
    Tick(SystemTime),
}

/// The write stage's end of the events: the tracker, and the queue to the
/// events stage's thread.
///
/// The tracker runs in the write stage, synchronously (it is arithmetic
/// on a few boxes, no I/O), so that what `output.save = "events"` saves
/// and what the events say come from one tracking of every frame: the
/// events stage, which may skip frames under load, only says and writes
/// what the tracker decided. A frame with news (messages, snapshots) is
/// handed over waiting if the queue is full (the news is never lost; the
/// write stage's own queue absorbs the wait); one without is dropped
/// instead, counted.
#[derive(Debug)]
pub struct EventsFeed {
    tracker: Arc<Mutex<Tracker>>,
    home_deg: f64,
    tx: Option<SyncSender<Input>>,
    skipped: u64,
    said: Option<Instant>,
}

impl EventsFeed {
    /// A tracker for a run without an events stage (the saving still
    /// follows events).
    pub fn standalone(camera: &str, settings: TrackerSettings, home_deg: f64) -> Self {
        EventsFeed {
            tracker: Arc::new(Mutex::new(Tracker::new(camera, settings))),
            home_deg,
            tx: None,
            skipped: 0,
            said: None,
        }
    }

    /// Whether an events stage takes the frames.
    pub fn connected(&self) -> bool {
        self.tx.is_some()
    }

    /// Tracks a restored frame's movers; `file` is where its image is (or
    /// would be) saved.
    pub fn track(&self, frame: &OutFrame, file: &str) -> Step {
        let record = &frame.record;
        if !record.restored {
            return Step::default();
        }
        let pan_deg = tracker::frame_pan_deg(
            record.position_deg,
            self.home_deg,
            record.commanded_pan_deg,
            record.estimated_pan_deg,
        );
        let movers: Vec<([u32; 4], u32)> =
            record.movers.iter().map(|m| (m.bbox, m.pixels)).collect();
        lock(&self.tracker).step(FrameMovers {
            time: unix_seconds(frame.wall_time),
            cycle: record.cycle,
            file,
            width: frame.image.width(),
            height: frame.image.height(),
            pan_deg,
            movers: &movers,
            lens_coverage: frame_coverage(frame.noise.as_deref(), record.noise_fraction),
        })
    }

    /// Hands a frame and its step to the events stage.
    pub fn send(&mut self, frame: Arc<Observed>, step: Step) {
        let Some(tx) = &self.tx else {
            return;
        };
        let news = !step.messages.is_empty() || !step.snapshots.is_empty();
        let input = Input::Frame(frame, step);
        let sent = if news {
            tx.send(input).map_err(|_| ())
        } else {
            match tx.try_send(input) {
                Err(TrySendError::Full(_)) => {
                    self.skipped += 1;
                    note_skipped(&mut self.said, self.skipped);
                    Ok(())
                }
                other => other.map_err(|_| ()),
            }
        };
        if sent.is_err() {
            // The events stage is gone (stopping): nobody to tell.
            self.tx = None;
        }
    }
}

fn lock(tracker: &Mutex<Tracker>) -> std::sync::MutexGuard<'_, Tracker> {
    tracker
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A frame's glass-noise coverage: from its mask where it has one, its
/// record's fraction otherwise.
pub fn frame_coverage(noise: Option<&GrayImage>, noise_fraction: Option<f64>) -> Option<f64> {
    noise.map(fraction_set).or(noise_fraction)
}

/// The running stage; [`finish`](Self::finish) ends it.
#[derive(Debug)]
pub struct EventsStage {
    feed: EventsFeed,
    stop: tokio::sync::oneshot::Sender<()>,
    feeder: tokio::task::JoinHandle<()>,
    worker: std::thread::JoinHandle<()>,
    mqtt_task: Option<tokio::task::JoinHandle<()>>,
}

/// Frames waiting for the stage's thread before new ones without news are
/// skipped.
const QUEUE: usize = 4;

/// Starts the stage on the current tokio runtime.
pub fn start(settings: EventsSettings, watchers: &Watchers) -> Result<EventsStage, String> {
    let (mqtt, mqtt_task) = match &settings.mqtt {
        Some(cfg) => {
            let (m, task) = Mqtt::start(cfg, &settings.camera)
                .map_err(|e| format!("{e}; check [mqtt] in the config file"))?;
            info!(broker = %format!("{}:{}", cfg.host, cfg.port), prefix = %cfg.prefix, "MQTT on");
            (Some(m), Some(task))
        }
        None => (None, None),
    };
    let (tx, rx) = sync_channel::<Input>(QUEUE);
    let tracker = Arc::new(Mutex::new(Tracker::new(&settings.camera, settings.tracker)));
    let feed = EventsFeed {
        tracker: tracker.clone(),
        home_deg: settings.home_deg,
        tx: Some(tx.clone()),
        skipped: 0,
        said: None,
    };
    let (stop, mut stopped) = tokio::sync::oneshot::channel::<()>();
    // Ticks end events when no frame comes (the camera is lost).
    let feeder = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        loop {
            tokio::select! {
                _ = tick.tick() => {}
                _ = &mut stopped => break,
            }
            match tx.try_send(Input::Tick(SystemTime::now())) {
                Ok(()) | Err(TrySendError::Full(_)) => {}
                Err(TrySendError::Disconnected(_)) => break,
            }
        }
        // The sender goes: once the write stage's goes too, the worker
        // ends its events and stops.
    });
    let watchers = watchers.clone();
    let worker = std::thread::Builder::new()
        .name("wiperd-events".into())
        .spawn(move || Worker::new(settings, watchers, mqtt, tracker).run(rx))
        .map_err(|e| format!("cannot start the events thread: {e}"))?;
    Ok(EventsStage {
        feed,
        stop,
        feeder,
        worker,
        mqtt_task,
    })
}

fn note_skipped(said: &mut Option<Instant>, total: u64) {
    let now = Instant::now();
    if said.is_none_or(|t| now.duration_since(t) >= Duration::from_secs(60)) {
        *said = Some(now);
        warn!(
            event = "events_lagged",
            total, "the events stage is behind: skipping frames (capture goes on)"
        );
    }
}

impl EventsStage {
    /// The write stage's end (once per run: the stage ends after the
    /// write stage drops it).
    pub fn feed(&self) -> EventsFeed {
        EventsFeed {
            tracker: self.feed.tracker.clone(),
            home_deg: self.feed.home_deg,
            tx: self.feed.tx.clone(),
            skipped: 0,
            said: None,
        }
    }

    /// Ends open events, says `offline`, and waits (at most `timeout`).
    pub async fn finish(self, timeout: Duration) {
        drop(self.feed);
        let _ = self.stop.send(());
        let worker = self.worker;
        let mqtt_task = self.mqtt_task;
        let done = async move {
            let _ = self.feeder.await;
            let _ = tokio::task::spawn_blocking(move || worker.join()).await;
            if let Some(task) = mqtt_task {
                let _ = task.await;
            }
        };
        if tokio::time::timeout(timeout, done).await.is_err() {
            warn!("the events stage did not finish in time");
        }
    }
}

fn unix_seconds(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The camera's state, as `<prefix>/<camera>/state` says it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CameraState {
    Running,
    CameraLost,
    PanUnitLost,
}

impl CameraState {
    fn as_str(self) -> &'static str {
        match self {
            CameraState::Running => "running",
            CameraState::CameraLost => "camera_lost",
            CameraState::PanUnitLost => "pan_unit_lost",
        }
    }
}

/// The lens health last sent over MQTT, to send only what changed.
#[derive(Debug, Default)]
struct LensSent {
    last: Option<(LensHealth, Instant)>,
}

impl LensSent {
    fn worth_sending(&self, h: &LensHealth, now: Instant) -> bool {
        match &self.last {
            None => true,
            Some((last, at)) => {
                // Blob counts flicker frame to frame; the coverage and the
                // state are what matter, and a refresh now and then.
                last.needs_cleaning != h.needs_cleaning
                    || (last.coverage - h.coverage).abs() >= 0.005
                    || now.duration_since(*at) >= Duration::from_secs(30)
            }
        }
    }
}

struct Worker {
    settings: EventsSettings,
    watchers: Watchers,
    mqtt: Option<Mqtt>,
    hooks: Hooks,
    tracker: Arc<Mutex<Tracker>>,
    lens: LensJudge,
    lens_sent: LensSent,
    state: CameraState,
    last_frame: Instant,
    last_frame_sent: Option<Instant>,
    motion: bool,
    write_failed: Option<Instant>,
}

impl Worker {
    fn new(
        settings: EventsSettings,
        watchers: Watchers,
        mqtt: Option<Mqtt>,
        tracker: Arc<Mutex<Tracker>>,
    ) -> Worker {
        let lens = LensJudge::new(&settings.camera, settings.lens);
        let hooks = Hooks::start(settings.hooks.clone());
        let _ = output::repair_log(&settings.dir.join(EVENTS_LOG));
        if let Some(m) = &mqtt {
            m.state(CameraState::Running.as_str());
            m.motion(false);
        }
        Worker {
            settings,
            watchers,
            mqtt,
            hooks,
            tracker,
            lens,
            lens_sent: LensSent::default(),
            state: CameraState::Running,
            last_frame: Instant::now(),
            last_frame_sent: None,
            motion: false,
            write_failed: None,
        }
    }

    fn run(mut self, inputs: Receiver<Input>) {
        while let Ok(input) = inputs.recv() {
            match input {
                Input::Frame(frame, step) => self.frame(&frame, step),
                Input::Tick(now) => self.tick(now),
            }
        }
        let ended = lock(&self.tracker).finish();
        self.say(ended, &[]);
        if let Some(m) = &self.mqtt {
            m.motion(false);
            if m.dropped() > 0 {
                info!(
                    event = "mqtt_summary",
                    dropped = m.dropped(),
                    "MQTT messages dropped in this run: {}",
                    m.dropped()
                );
            }
            m.close();
        }
        self.hooks.finish();
    }

    fn tick(&mut self, now: SystemTime) {
        let ended = lock(&self.tracker).expire(unix_seconds(now));
        self.say(ended, &[]);
        if self.state != CameraState::CameraLost
            && self.last_frame.elapsed() >= self.settings.camera_lost_after
        {
            self.set_state(CameraState::CameraLost);
        }
    }

    fn set_state(&mut self, state: CameraState) {
        if state == self.state {
            return;
        }
        let was = self.state;
        self.state = state;
        warn!(
            event = "camera_state",
            state = state.as_str(),
            "camera state: {}",
            state.as_str()
        );
        if let Some(m) = &self.mqtt {
            m.state(state.as_str());
        }
        let env = vec![
            ("WIPERD_CAMERA".to_string(), self.settings.camera.clone()),
            ("WIPERD_STATE".to_string(), state.as_str().to_string()),
        ];
        if state == CameraState::CameraLost {
            self.hooks.fire(HookKind::CameraLost, env);
        } else if was == CameraState::CameraLost {
            self.hooks.fire(HookKind::CameraFound, env);
        }
    }

    fn frame(&mut self, frame: &Observed, step: Step) {
        self.last_frame = Instant::now();
        let record = &frame.record;
        let pan_unit_silent =
            record.reason.as_deref() == Some(super::cycle::Unpaired::PanSilent.reason());
        self.set_state(if pan_unit_silent {
            CameraState::PanUnitLost
        } else {
            CameraState::Running
        });
        let time = unix_seconds(frame.wall_time);
        self.judge_lens(frame, time);
        if !record.restored {
            return;
        }
        let mut failed = Vec::new();
        for wanted in &step.snapshots {
            match self.write_snapshot(&frame.image, wanted) {
                Ok(crop) => {
                    if let Some(m) = &self.mqtt {
                        m.snapshot(crop);
                    }
                }
                Err(e) => {
                    lock(&self.tracker).snapshot_failed(&wanted.event_id);
                    failed.push(wanted.event_id.clone());
                    self.write_failure(&format!("snapshot of event {}: {e}", wanted.event_id));
                }
            }
        }
        self.say(step.messages, &failed);
        if let Some(m) = &self.mqtt
            && self
                .last_frame_sent
                .is_none_or(|t| t.elapsed() >= self.settings.frame_every)
        {
            self.last_frame_sent = Some(Instant::now());
            if let Ok(jpeg) =
                output::encode(&frame.image, ImageFormat::Jpeg, self.settings.jpeg_quality)
            {
                m.frame(jpeg);
            }
        }
    }

    /// The lens from this frame's mask (or fraction); its coverage.
    fn judge_lens(&mut self, frame: &Observed, time: f64) {
        let sample = match (&frame.noise, frame.record.noise_fraction) {
            (Some(mask), _) => {
                let blobs = count_blobs(mask.as_raw(), mask.width() as usize, &self.settings.lens);
                LensSample {
                    time,
                    coverage: fraction_set(mask),
                    drops: blobs.drops,
                    mud: blobs.mud,
                    from_mask: true,
                }
            }
            (None, Some(fraction)) => LensSample {
                time,
                coverage: fraction,
                drops: 0,
                mud: 0,
                from_mask: false,
            },
            (None, None) => return,
        };
        let (health, flipped) = self.lens.observe(sample);
        if flipped {
            let kind = if health.needs_cleaning {
                warn!(
                    event = "lens_dirty",
                    coverage = health.coverage,
                    drops = health.drops,
                    mud = health.mud,
                    "the lens needs cleaning: {:.1} % of the view is covered",
                    health.coverage * 100.0
                );
                HookKind::LensDirty
            } else {
                info!(
                    event = "lens_clean",
                    coverage = health.coverage,
                    "the lens is clean again"
                );
                HookKind::LensClean
            };
            self.hooks.fire(kind, hooks::lens_env(&health));
        }
        let now = Instant::now();
        if let Some(m) = &self.mqtt
            && self.lens_sent.worth_sending(&health, now)
        {
            m.lens(&health);
            self.lens_sent.last = Some((health.clone(), now));
        }
        self.watchers.publish_lens(health);
    }

    /// Writes an event's crop and whole frame; the crop's JPEG.
    fn write_snapshot(
        &self,
        image: &RgbImage,
        wanted: &tracker::SnapshotWanted,
    ) -> io::Result<Vec<u8>> {
        let dir = self.settings.dir.join(SNAPSHOT_DIR);
        std::fs::create_dir_all(&dir)?;
        let crop = crop_with_margin(image, wanted.bbox, 0.25);
        let q = self.settings.jpeg_quality;
        let crop_jpeg = output::encode(&crop, ImageFormat::Jpeg, q).map_err(io::Error::other)?;
        let frame_jpeg = output::encode(image, ImageFormat::Jpeg, q).map_err(io::Error::other)?;
        output::write_atomically(&self.settings.dir.join(&wanted.snapshot.crop), &crop_jpeg)?;
        output::write_atomically(&self.settings.dir.join(&wanted.snapshot.frame), &frame_jpeg)?;
        Ok(crop_jpeg)
    }

    fn write_failure(&mut self, what: &str) {
        let now = Instant::now();
        if self
            .write_failed
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(60))
        {
            self.write_failed = Some(now);
            warn!(
                event = "events_write_failed",
                "cannot write {what} (disk full or read-only?); events go on"
            );
        }
    }

    /// Logs, publishes and hooks each message.
    fn say(&mut self, messages: Vec<EventMessage>, failed_snapshots: &[String]) {
        for mut message in messages {
            if failed_snapshots.contains(&message.after.id) {
                message.after.snapshot = None;
                message.after.has_snapshot = false;
            }
            let mut line = serde_json::to_vec(&message).unwrap_or_default();
            line.push(b'\n');
            let appended = {
                let _log = lock_events_log();
                output::append_to_log(&self.settings.dir.join(EVENTS_LOG), &line)
            };
            if let Err(e) = appended {
                self.write_failure(&format!("{EVENTS_LOG}: {e}"));
            }
            info!(event = "mover", kind = message.kind.as_str(), id = %message.after.id, r#box = ?message.after.bbox, "event {} {}", message.after.id, message.kind.as_str());
            if let Some(m) = &self.mqtt {
                m.event(&message);
            }
            match message.kind {
                EventKind::New => self
                    .hooks
                    .fire(HookKind::EventStart, hooks::event_env(&message.after)),
                EventKind::End => self
                    .hooks
                    .fire(HookKind::EventEnd, hooks::event_env(&message.after)),
                EventKind::Update => {}
            }
            self.watchers.publish_event(message);
        }
        let motion = lock(&self.tracker).reported() > 0;
        if motion != self.motion {
            self.motion = motion;
            if let Some(m) = &self.mqtt {
                m.motion(motion);
            }
        }
    }
}

/// The box grown by `margin` of its size each side, clipped to the image.
pub fn crop_with_margin(image: &RgbImage, b: [u32; 4], margin: f64) -> RgbImage {
    let (w, h) = image.dimensions();
    let (mx, my) = ((b[2] as f64 * margin) as u32, (b[3] as f64 * margin) as u32);
    let x0 = b[0].saturating_sub(mx).min(w.saturating_sub(1));
    let y0 = b[1].saturating_sub(my).min(h.saturating_sub(1));
    let x1 = (b[0] + b[2] + mx).min(w).max(x0 + 1);
    let y1 = (b[1] + b[3] + my).min(h).max(y0 + 1);
    image::imageops::crop_imm(image, x0, y0, x1 - x0, y1 - y0).to_image()
}

/// Removes from `events.jsonl` the events whose last frame is older than
/// `oldest` (Unix seconds), and the snapshots of those that ended. Only the
/// writer's retention calls it (`output.retention`: by bytes, free space
/// and age, one policy for everything wiperd writes). Lines are appended in
/// frame order (an end line carries its event's last sighting, a little
/// earlier), so the first line stands for the oldest: when it is not too
/// old, nothing is read further and the rest waits for the next pass.
pub fn trim_events(dir: &Path, oldest: f64) -> io::Result<()> {
    #[derive(serde::Deserialize)]
    struct Line {
        #[serde(rename = "type")]
        kind: EventKind,
        after: LineEvent,
    }
    #[derive(serde::Deserialize)]
    struct LineEvent {
        frame_time: f64,
        snapshot: Option<crate::events::Snapshot>,
    }
    let log = dir.join(EVENTS_LOG);
    let _log = lock_events_log();
    let file = match std::fs::File::open(&log) {
        Ok(file) => file,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e),
    };
    let mut first = None;
    for line in io::BufReader::new(file).split(b'\n') {
        if let Ok(l) = serde_json::from_slice::<Line>(&line?) {
            first = Some(l.after.frame_time);
            break;
        }
    }
    if first.is_none_or(|t| t >= oldest) {
        return Ok(());
    }
    let file = std::fs::File::open(&log)?;
    let mut gone = Vec::new();
    output::write_atomically_with(&log, |out| {
        let mut out = io::BufWriter::new(out);
        for line in io::BufReader::new(file).split(b'\n') {
            let line = line?;
            match serde_json::from_slice::<Line>(&line) {
                Ok(l) if l.after.frame_time < oldest => {
                    if l.kind == EventKind::End
                        && let Some(s) = l.after.snapshot
                    {
                        gone.push(s);
                    }
                }
                _ => {
                    out.write_all(&line)?;
                    out.write_all(b"\n")?;
                }
            }
        }
        out.flush()
    })?;
    for s in gone {
        let _ = std::fs::remove_file(dir.join(s.crop));
        let _ = std::fs::remove_file(dir.join(s.frame));
    }
    Ok(())
}
