//! The stages against fake hardware. Time is tokio's paused clock where
//! the test waits.

use super::*;
use crate::daemon::output::{FrameRecord, ImageFormat, LOG_NAME, Role, Writer};
use crate::daemon::restorer::{PairImages, PairRestorer, PairedStream};
use crate::daemon::retention::Limits;
use crate::pipeline::{PipelineError, Restoration, StageTimings, Thresholds};
use image::{GrayImage, RgbImage};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::time::UNIX_EPOCH;
use wiperd_hal::{Camera, ErrorKind, MoveDone, MoveEvidence, PanAxis, Timestamp};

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
    /// Requests a stop while taking the frame of this sequence number,
    /// which is then never delivered (0: never).
    stop_at: AtomicU64,
    stop: Mutex<Option<tokio::sync::oneshot::Sender<()>>>,
    /// Says the shutdown future has resolved.
    stopped: Mutex<Option<std::sync::mpsc::Receiver<()>>>,
}

impl CameraScript {
    /// A script that stops the run while taking frame `at`; and the
    /// shutdown future it resolves.
    fn stopping_at(at: u64) -> (Arc<Self>, impl Future<Output = ()> + Send + 'static) {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let (ack_tx, ack_rx) = std::sync::mpsc::channel();
        let script = CameraScript {
            stop_at: AtomicU64::new(at),
            stop: Mutex::new(Some(tx)),
            stopped: Mutex::new(Some(ack_rx)),
            ..CameraScript::default()
        };
        // On a current-thread runtime the stop request follows in the same
        // poll, before the capture task can see the frame.
        (Arc::new(script), async move {
            let _ = rx.await;
            let _ = ack_tx.send(());
        })
    }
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
            let _ = self
                .script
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
        if self.sequence == self.script.stop_at.load(Ordering::SeqCst) {
            if let Some(stop) = self.script.stop.lock().unwrap().take() {
                let _ = stop.send(());
            }
            // The frame comes back only once the stop is requested.
            if let Some(stopped) = self.script.stopped.lock().unwrap().take() {
                let _ = stopped.recv_timeout(Duration::from_secs(10));
            }
        }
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
/// the seed, optionally slowly; counts its restorations.
#[derive(Default)]
struct FakeRestorer {
    scale: f64,
    delay: Duration,
    restorations: Arc<AtomicU64>,
}

impl PairRestorer for FakeRestorer {
    fn restore_into(
        &mut self,
        pair: PairImages<'_>,
        out: &mut Restoration,
    ) -> Result<(), PipelineError> {
        let PairImages {
            reference,
            rotated,
            seed_deg,
        } = pair;
        std::thread::sleep(self.delay);
        self.restorations.fetch_add(1, Ordering::SeqCst);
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
            restored_reference: inverted(reference),
            restored_rotated: inverted(rotated),
            noise_reference: noise.clone(),
            noise_rotated: noise,
            moving: GrayImage::new(w, h),
            common_view: GrayImage::new(w, h),
            regions: Vec::new(),
            timings: StageTimings::default(),
        };
        Ok(())
    }
    fn set_params(&mut self, _params: Params) -> Result<(), PipelineError> {
        Ok(())
    }
}

/// What the fake "restores": the frame inverted, so that restored and
/// captured frames differ.
fn inverted(image: &RgbImage) -> RgbImage {
    let mut out = image.clone();
    image::imageops::invert(&mut out);
    out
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
            raw: false,
            save: crate::daemon::output::SaveMode::All,
            keyframe_interval: Duration::from_secs(60),
        },
    }
}

/// One run against the fakes.
struct Setup {
    camera: Arc<CameraScript>,
    pan: Arc<PanScript>,
    restorer: FakeRestorer,
    cycles: Option<u64>,
    live: Live,
    restore_queue: usize,
    watchers: Watchers,
}

impl Setup {
    fn new(restorer: FakeRestorer, cycles: Option<u64>) -> Self {
        Setup {
            camera: Default::default(),
            pan: Default::default(),
            restorer,
            cycles,
            live: live(),
            restore_queue: ServiceSettings::default().restore_queue,
            watchers: Watchers::default(),
        }
    }
}

async fn run(
    camera: Arc<CameraScript>,
    pan: Arc<PanScript>,
    restorer: FakeRestorer,
    cycles: u64,
    prepare: impl FnOnce(&Path),
) -> Run {
    let setup = Setup {
        camera,
        pan,
        ..Setup::new(restorer, Some(cycles))
    };
    run_with(setup, prepare, std::future::pending()).await
}

async fn run_with(
    setup: Setup,
    prepare: impl FnOnce(&Path),
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Run {
    let dir = tempfile::tempdir().unwrap();
    prepare(dir.path());
    let writer = Writer::open(dir.path(), setup.live.output).unwrap();
    let rig = Rig {
        camera: Box::new(FakeCamera {
            script: setup.camera,
            sequence: 0,
            dead: false,
        }),
        pan: Box::new(FakePan {
            script: setup.pan,
            target: 0.0,
        }),
    };
    let settings = ServiceSettings {
        cycles: setup.cycles,
        restore_queue: setup.restore_queue,
        watchers: setup.watchers,
        ..ServiceSettings::default()
    };
    let (_live_tx, live_rx) = watch::channel(setup.live);
    let summary = serve(
        rig,
        Box::new(PairedStream::new(setup.restorer)),
        writer,
        settings,
        live_rx,
        shutdown,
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

use super::super::observe::Watchers;

fn fast() -> FakeRestorer {
    FakeRestorer {
        scale: 1.0,
        ..FakeRestorer::default()
    }
}

fn slow(delay: Duration) -> FakeRestorer {
    FakeRestorer {
        scale: 1.0,
        delay,
        ..FakeRestorer::default()
    }
}

fn cycles_of(records: &[FrameRecord]) -> Vec<u64> {
    records.iter().map(|x| x.cycle).collect()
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
            .all(|x| x.reason.as_deref() == Some("pan unit not answering") && x.role == Role::Raw)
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

/// Without a cycle limit a slow restorer makes capture drop frames, not
/// wait: the run reaches its 31st frame while restoration is far behind.
/// Every captured frame is written once or counted as dropped. A gap of
/// dropped frames breaks the chain, so the pair after it writes both its
/// frames: more frames are written than restorations were run (pair
/// Jobs, dropped whole, wrote at most one frame per restoration).
#[tokio::test]
async fn slow_restoration_drops_frames_instead_of_stalling_capture() {
    let restorer = slow(Duration::from_millis(150));
    let restorations = restorer.restorations.clone();
    let (camera, stop) = CameraScript::stopping_at(32);
    let setup = Setup {
        camera,
        ..Setup::new(restorer, None)
    };
    let r = run_with(setup, |_| {}, stop).await;
    let s = r.summary;
    assert_eq!(s.captured, 31, "{s:?}");
    assert!(s.dropped > 0, "{s:?}");
    let restorations = restorations.load(Ordering::SeqCst);
    assert!(
        restorations < 31,
        "{restorations} restorations: capture waited"
    );
    assert_eq!(
        s.written_restored + s.written_unrestored + s.dropped,
        s.captured,
        "{s:?}"
    );
    assert_eq!(
        r.records.len() as u64,
        s.written_restored + s.written_unrestored
    );
    assert!(
        s.written_restored + s.written_unrestored >= restorations + 2,
        "{restorations} restorations wrote {s:?}"
    );
    let cycles = cycles_of(&r.records);
    assert!(cycles.windows(2).all(|w| w[0] < w[1]), "{cycles:?}");
}

/// `--cycles N` waits for a slow restorer instead of dropping, and ends
/// only when every stage is done: every frame of its pairs is written.
/// Time is paused: the old one-second-plus-drain join timeout would have
/// passed at once.
#[tokio::test(start_paused = true)]
async fn cycle_limit_writes_every_frame_however_slow_the_restorer() {
    let r = run(
        Default::default(),
        Default::default(),
        slow(Duration::from_millis(100)),
        6,
        |_| {},
    )
    .await;
    assert_eq!(r.summary.pairs, 6);
    assert_eq!(r.summary.dropped, 0, "{:?}", r.summary);
    assert_eq!(r.summary.written_restored, 7, "{:?}", r.summary);
    assert_eq!(cycles_of(&r.records), (0..7).collect::<Vec<_>>());
    assert!(r.records.iter().all(|x| x.restored));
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
    assert!(
        r.records
            .iter()
            .all(|x| x.file.as_deref().unwrap().starts_with("2030-01-02/"))
    );
    assert_eq!(r.records.len() as u64, r.summary.written_restored);
}

#[tokio::test]
async fn persistent_angle_gap_raises_one_calibration_warning() {
    let off = FakeRestorer {
        scale: 1.3,
        ..FakeRestorer::default()
    };
    let r = run(Default::default(), Default::default(), off, 12, |_| {}).await;
    assert_eq!(r.summary.calibration_warnings, 1);
    let ok = run(Default::default(), Default::default(), fast(), 12, |_| {}).await;
    assert_eq!(ok.summary.calibration_warnings, 0);
}

/// A run without a cycle limit, stopped while taking frame `at`, with the
/// pan unit silent or not.
async fn run_stopped_at(at: u64, pan_silent: bool) -> Run {
    let (camera, stop) = CameraScript::stopping_at(at);
    let pan = Arc::new(PanScript::default());
    pan.silent.store(pan_silent, Ordering::SeqCst);
    let setup = Setup {
        camera,
        pan,
        // Room for every frame: a busy test machine must not make this
        // run drop one.
        restore_queue: 64,
        ..Setup::new(fast(), None)
    };
    run_with(setup, |_| {}, stop).await
}

/// A stop request ends the run: what was captured is written (the frame
/// in flight when the stop came is not taken), the summary says so.
#[tokio::test]
async fn shutdown_future_stops_the_daemon() {
    let r = run_stopped_at(6, false).await;
    let want = Summary {
        captured: 5,
        pairs: 4,
        written_restored: 5,
        ..Summary::default()
    };
    assert_eq!(r.summary, want);
    assert_eq!(cycles_of(&r.records), (0..5).collect::<Vec<_>>());
    assert!(r.records.iter().all(|x| x.restored));
}

/// With the pan unit silent, a stop writes the frame still waiting for
/// its partner, unrestored, saying why.
#[tokio::test(start_paused = true)]
async fn shutdown_writes_the_held_frame_unrestored() {
    let r = run_stopped_at(3, true).await;
    let want = Summary {
        captured: 2,
        written_unrestored: 2,
        ptz_lost: 1,
        ..Summary::default()
    };
    assert_eq!(r.summary, want);
    let reasons: Vec<Option<&str>> = r.records.iter().map(|x| x.reason.as_deref()).collect();
    assert_eq!(
        reasons,
        vec![
            Some("pan unit not answering"),
            Some("stopped before the paired frame was taken")
        ]
    );
}

/// `output.raw`: each frame also kept as captured, named in its line.
#[tokio::test]
async fn raw_output_keeps_each_captured_frame_beside_its_restoration() {
    let mut setup = Setup::new(fast(), Some(3));
    setup.live.output.raw = true;
    let r = run_with(setup, |_| {}, std::future::pending()).await;
    assert_eq!(r.records.len(), 4);
    let dir = r._dir.path();
    for rec in &r.records {
        let raw_file = rec.raw_file.as_deref().expect("a raw_file");
        assert!(raw_file.ends_with("-raw.png"), "{raw_file}");
        assert_eq!(
            raw_file.split('/').next(),
            rec.file.as_deref().unwrap().split('/').next()
        );
        let raw = image::open(dir.join(raw_file)).unwrap().to_rgb8();
        let written = image::open(dir.join(rec.file.as_deref().unwrap()))
            .unwrap()
            .to_rgb8();
        // The fake camera paints frame n with red n; the fake restorer inverts.
        assert_eq!(raw.get_pixel(0, 0).0, [rec.sequence as u8, 0, 0]);
        assert_eq!(written, inverted(&raw));
    }
}

#[tokio::test]
async fn watchers_see_every_written_frame_with_its_noise_mask() {
    let watchers = Watchers::new(16);
    let mut frames = watchers.frames();
    let latest = watchers.latest();
    let setup = Setup {
        watchers,
        ..Setup::new(fast(), Some(3))
    };
    let r = run_with(setup, |_| {}, std::future::pending()).await;
    let mut seen = Vec::new();
    while let Ok(f) = frames.try_recv() {
        seen.push(f);
    }
    let records: Vec<FrameRecord> = seen.iter().map(|f| f.record.clone()).collect();
    assert_eq!(
        records, r.records,
        "the watchers see what frames.jsonl says"
    );
    for f in &seen {
        let noise = f.noise.as_ref().expect("restored frames carry their mask");
        assert_eq!(noise.get_pixel(0, 0).0, [255]);
        let raw = f.raw.as_ref().unwrap();
        assert_eq!(
            *f.image,
            inverted(&raw.image),
            "the image is the one written"
        );
    }
    let newest = latest.borrow().as_ref().map(|f| f.record.cycle);
    assert_eq!(newest, r.records.last().map(|x| x.cycle));
}

/// `output.save = "events"`: the watchers (the web view) are shown every
/// frame, without a `file` while its image is not saved, and are told which
/// frame's image is the newest on disk once the pre-roll saves it.
#[tokio::test]
async fn events_mode_watchers_see_which_frame_is_the_newest_saved() {
    use crate::daemon::observe::SavedFrame;
    use crate::daemon::output::{SaveMode, Saved};
    let watchers = Watchers::new(64);
    let mut frames = watchers.frames();
    let mut setup = Setup {
        watchers: watchers.clone(),
        ..Setup::new(fast(), Some(12))
    };
    setup.live.output.save = SaveMode::Events;
    assert_eq!(watchers.newest_saved(), None);
    let r = run_with(setup, |_| {}, std::future::pending()).await;
    // No movers: only the first frame, the keyframe, is saved, once the
    // pre-roll is past it.
    let saved: Vec<&FrameRecord> = r.records.iter().filter(|x| x.file.is_some()).collect();
    assert_eq!(saved.len(), 1, "{:?}", r.records);
    assert_eq!(saved[0].saved, Some(Saved::Keyframe));
    assert!(r.records.len() > crate::daemon::saving::PRE_ROLL_FRAMES + 1);
    assert_eq!(watchers.newest_saved(), SavedFrame::of(saved[0]));
    let mut seen = Vec::new();
    while let Ok(f) = frames.try_recv() {
        seen.push(f.record.clone());
    }
    let unsaved_lines: Vec<FrameRecord> = r
        .records
        .iter()
        .map(|x| FrameRecord {
            file: None,
            saved: None,
            raw_file: None,
            ..x.clone()
        })
        .collect();
    assert_eq!(
        seen, unsaved_lines,
        "shown when taken, before the pre-roll decided: no file yet"
    );
}
