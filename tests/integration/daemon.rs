//! Integration tests: the daemon end to end on simulated hardware (the
//! simulated camera, a simulated pan unit on a pty driven by the real serial
//! driver, the real pipeline), in process and as the `wiperd` binary; each
//! fault: camera gone and back, pan unit silent, output unwritable, SIGTERM.

use image::{GrayImage, RgbImage};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::watch;
use wiperd::daemon::config::Config;
use wiperd::daemon::hardware::{self, Rig};
use wiperd::daemon::output::{
    FrameRecord, ImageFormat, LOG_NAME, MoverFrame, Role, SaveMode, Saved, Writer,
};
use wiperd::daemon::restorer::PairedStream;
use wiperd::daemon::saving::PRE_ROLL_FRAMES;
use wiperd::daemon::service::{self, Live, ServiceSettings, Summary};
use wiperd::pipeline::Pipeline;
use wiperd_hal::ptz::open_pan;
use wiperd_hal::sim::camera::{SimCamera, SimCameraOptions};
use wiperd_hal::sim::ptz::{Fault, SimPtz, SimPtzOptions};
use wiperd_hal::sim::scene::{Scene, Truth};
use wiperd_hal::{Camera, Frame, FrameFormat, Timestamp};

const WIPERD: &str = env!("CARGO_BIN_EXE_wiperd");

/// A small, fast simulated rig: 320x240, a quick pan unit, no lens
/// distortion or shading so raw frames and the truth share geometry.
fn sim_config(output: &Path) -> Config {
    let mut c = Config::default();
    c.output.dir = output.to_path_buf();
    c.output.retention.min_free_bytes = 0;
    // These tests look at every frame, losslessly.
    c.output.save = SaveMode::All;
    c.output.format = ImageFormat::Png;
    let s = &mut c.simulate.scene;
    s.width = 320;
    s.height = 240;
    s.focal_px = 280.0;
    s.k1 = 0.0;
    s.shading = false;
    s.radius_px = (4.0, 10.0);
    s.walker_speed_px_s = 40.0;
    c.camera.capture.timeout_ms = 300;
    c.ptz.speed_deg_s = 200.0;
    c.ptz.settle_ms = 20;
    c.ptz.reply_timeout_ms = 400;
    c.ptz.move_timeout_ms = 1000;
    c.validate().unwrap();
    c
}

/// The same settings as a config file for the binary.
pub(crate) const SIM_TOML: &str = r#"
[camera]
timeout_ms = 300
[ptz]
speed_deg_s = 200.0
settle_ms = 20
reply_timeout_ms = 400
move_timeout_ms = 1000
[output]
save = "all"
format = "png"
[output.retention]
min_free_bytes = 0
[simulate.scene]
width = 320
height = 240
focal_px = 280.0
k1 = 0.0
shading = false
radius_px = [4.0, 10.0]
walker_speed_px_s = 40.0
"#;

fn read_log(dir: &Path) -> Vec<FrameRecord> {
    let text = std::fs::read_to_string(dir.join(LOG_NAME)).unwrap_or_default();
    assert!(
        text.is_empty() || text.ends_with('\n'),
        "the log ends in a partial line"
    );
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad log line {l:?}: {e}")))
        .collect()
}

/// Every image file under the output directory, relative.
fn image_files(dir: &Path) -> Vec<String> {
    let mut files = Vec::new();
    for day in std::fs::read_dir(dir).unwrap().flatten() {
        // Day folders; `events/` holds the event snapshots (issue 15).
        if day.file_type().unwrap().is_dir() && day.file_name() != "events" {
            for f in std::fs::read_dir(day.path()).unwrap().flatten() {
                files.push(format!(
                    "{}/{}",
                    day.file_name().to_string_lossy(),
                    f.file_name().to_string_lossy()
                ));
            }
        }
    }
    files.sort();
    files
}

/// The log and the files agree, and nothing temporary is left.
fn check_output_consistent(dir: &Path) -> Vec<FrameRecord> {
    let records = read_log(dir);
    let files = image_files(dir);
    assert!(
        files.iter().all(|f| !f.ends_with(".tmp")),
        "temporary files left: {files:?}"
    );
    // Saved images, and raw frames kept beside them (`output.raw`).
    let mut logged: Vec<String> = records
        .iter()
        .flat_map(|r| {
            [
                r.file.clone(),
                r.raw_file.clone().filter(|f| r.file.as_ref() != Some(f)),
            ]
        })
        .flatten()
        .collect();
    logged.sort();
    assert_eq!(logged, files, "log and files differ");
    let mut sorted = files.clone();
    sorted.sort_by_key(|f| f.rsplit('/').next().unwrap().to_string());
    assert_eq!(sorted, files, "file names do not sort by capture time");
    records
}

/// A simulated camera that keeps each frame and its truth by sequence.
struct TruthTap {
    inner: SimCamera,
    seen: Arc<Mutex<HashMap<u64, (RgbImage, Truth)>>>,
}

impl Camera for TruthTap {
    fn start(&mut self) -> wiperd_hal::Result<()> {
        self.inner.start()
    }
    fn stop(&mut self) -> wiperd_hal::Result<()> {
        self.inner.stop()
    }
    fn format(&self) -> FrameFormat {
        self.inner.format()
    }
    fn next_frame(&mut self) -> wiperd_hal::Result<Frame> {
        let frame = self.inner.next_frame()?;
        let truth = self.inner.last_truth().expect("a frame has truth");
        self.seen
            .lock()
            .unwrap()
            .insert(frame.sequence, (frame.image.clone(), truth));
        Ok(frame)
    }
    fn discard_before(&mut self, instant: Timestamp) {
        self.inner.discard_before(instant)
    }
    fn reopen(&mut self) -> wiperd_hal::Result<()> {
        self.inner.reopen()
    }
}

type Seen = Arc<Mutex<HashMap<u64, (RgbImage, Truth)>>>;

/// The simulated rig with a truth tap, as `--simulate` builds it.
fn tapped_rig(
    config: &Config,
) -> (
    Rig,
    Seen,
    Arc<SimPtz>,
    wiperd_hal::sim::camera::CameraFaults,
) {
    let scene = Arc::new(Scene::new(config.simulate.scene.clone()).unwrap());
    let ptz = Arc::new(
        SimPtz::spawn(SimPtzOptions {
            speed_deg_s: config.ptz.speed_deg_s,
            ..SimPtzOptions::default()
        })
        .unwrap(),
    );
    let mut settings = config.ptz.clone();
    settings.position_feedback = true;
    let pan = open_pan(&ptz.tty_path().to_string_lossy(), &settings).unwrap();
    let mut camera = SimCamera::new(
        scene,
        ptz.pan_source(),
        SimCameraOptions {
            timeout_ms: config.camera.capture.timeout_ms,
            ..SimCameraOptions::default()
        },
    );
    let faults = camera.faults();
    let seen: Seen = Arc::default();
    let camera = TruthTap {
        inner: {
            camera.start().unwrap();
            camera
        },
        seen: seen.clone(),
    };
    (
        Rig {
            camera: Box::new(camera),
            pan: Box::new(pan),
        },
        seen,
        ptz,
        faults,
    )
}

async fn serve(
    config: &Config,
    rig: Rig,
    cycles: Option<u64>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Summary {
    let pipeline =
        Pipeline::new(config.simulated_camera_model(), config.pipeline.params()).unwrap();
    let writer = Writer::open(&config.output.dir, config.output.settings()).unwrap();
    let settings = ServiceSettings {
        cycles,
        backoff: (Duration::from_millis(200), Duration::from_millis(800)),
        ..ServiceSettings::default()
    };
    let (_tx, rx) = watch::channel(Live::from_config(config));
    service::serve(
        rig,
        Box::new(PairedStream::new(pipeline)),
        writer,
        settings,
        rx,
        shutdown,
    )
    .await
}

/// Runs the service in the background until the returned sender fires.
fn serve_until_stopped(
    config: &Config,
    rig: Rig,
) -> (
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Summary>,
) {
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let config = config.clone();
    let run = tokio::spawn(async move {
        serve(&config, rig, None, async move {
            let _ = stop_rx.await;
        })
        .await
    });
    (stop_tx, run)
}

fn mean_error(a: &RgbImage, b: &RgbImage, mask: &GrayImage) -> (f64, usize) {
    let mut sum = 0.0;
    let mut n = 0;
    for (x, y, m) in mask.enumerate_pixels() {
        if m.0[0] > 0 {
            let (p, q) = (a.get_pixel(x, y).0, b.get_pixel(x, y).0);
            sum += (0..3)
                .map(|c| (p[c] as f64 - q[c] as f64).abs())
                .sum::<f64>()
                / 3.0;
            n += 1;
        }
    }
    (sum, n)
}

fn bbox_hits(mask: &GrayImage, [x, y, w, h]: [u32; 4]) -> bool {
    (y..(y + h).min(mask.height()))
        .any(|yy| (x..(x + w).min(mask.width())).any(|xx| mask.get_pixel(xx, yy).0[0] > 0))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restored_frames_match_the_simulators_truth() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = sim_config(dir.path());
    // A brisk walker: it moves clearly between the two frames of a pair.
    config.simulate.scene.walker_speed_px_s = 200.0;
    config.simulate.scene.walkers = 3;
    let (rig, seen, _ptz, _faults) = tapped_rig(&config);
    let summary = serve(&config, rig, Some(8), std::future::pending()).await;
    assert_eq!(summary.pairs, 8);
    let records = check_output_consistent(dir.path());
    // On a loaded machine a pan reply can time out, giving a frame or two
    // unrestored; the restored ones are what is checked.
    let records: Vec<FrameRecord> = records.into_iter().filter(|r| r.restored).collect();
    assert!(
        records.len() >= 7,
        "{} restored frames, {summary:?}",
        records.len()
    );

    let seen = seen.lock().unwrap();
    let (mut restored_err, mut raw_err, mut pixels) = (0.0, 0.0, 0);
    let (mut movers, mut movers_on_truth) = (0, 0);
    for rec in &records {
        let (raw, truth) = &seen[&rec.sequence];
        let restored = image::open(dir.path().join(rec.file.as_deref().unwrap()))
            .unwrap()
            .to_rgb8();
        assert_eq!(restored.dimensions(), (320, 240));
        // Where drops and mud are, away from the walker (whose pixels the
        // other frame cannot supply either).
        let mut noise = truth.noise.clone();
        for (p, m) in noise.pixels_mut().zip(truth.moving.pixels()) {
            if m.0[0] > 0 {
                p.0[0] = 0;
            }
        }
        let (r, n) = mean_error(&restored, &truth.clean, &noise);
        let (w, _) = mean_error(raw, &truth.clean, &noise);
        restored_err += r;
        raw_err += w;
        pixels += n;
        // The reported noise fraction is near the truth's.
        let truth_fraction =
            truth.noise.pixels().filter(|p| p.0[0] > 0).count() as f64 / (320.0 * 240.0);
        let fraction = rec.noise_fraction.unwrap();
        assert!(
            fraction < 3.0 * truth_fraction + 0.01,
            "noise fraction {fraction} vs truth {truth_fraction}"
        );
        let expected_side = if rec.role == Role::Rotated {
            MoverFrame::Rotated
        } else {
            MoverFrame::Reference
        };
        for m in &rec.movers {
            // ("unknown" movers may sit where the walker is in the other
            // frame; they are not checked.)
            // Walkers are 150+ pixels here; smaller movers are speckle at drop
            // edges, a matter of the pipeline's judgment, not counted.
            if m.frame == expected_side && m.pixels >= 150 {
                movers += 1;
                if !bbox_hits(&truth.moving, m.bbox) {
                    eprintln!(
                        "cycle {} {:?}: mover {:?} ({} px) not on a walker",
                        rec.cycle, rec.role, m.bbox, m.pixels
                    );
                }
                movers_on_truth += usize::from(bbox_hits(&truth.moving, m.bbox));
            }
        }
    }
    assert!(pixels > 500, "the scene has drops: {pixels} pixels");
    let (restored_err, raw_err) = (restored_err / pixels as f64, raw_err / pixels as f64);
    eprintln!("noise pixels: raw error {raw_err:.1}, restored error {restored_err:.1} grey levels");
    assert!(
        restored_err < 0.6 * raw_err,
        "restored {restored_err:.1} vs raw {raw_err:.1}"
    );
    eprintln!("movers: {movers_on_truth} of {movers} on a walker");
    assert!(movers > 0, "the walker was never reported");
    assert!(
        movers_on_truth * 10 >= movers * 9,
        "{movers_on_truth} of {movers} movers on a walker"
    );
    // Estimated pans near the commanded ±5°.
    for rec in &records {
        let (cmd, est) = (
            rec.commanded_pan_deg.unwrap(),
            rec.estimated_pan_deg.unwrap(),
        );
        assert_eq!(cmd.abs(), 5.0);
        assert!(
            (est - cmd).abs() < 0.3,
            "estimated {est} for commanded {cmd}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_unplugged_and_back_is_reopened() {
    let dir = tempfile::tempdir().unwrap();
    let config = sim_config(dir.path());
    let (rig, _seen, _ptz, faults) = tapped_rig(&config);
    let (stop_tx, run) = serve_until_stopped(&config, rig);
    wait_for_records(dir.path(), 3, Duration::from_secs(10)).await;
    faults.unplug();
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let during = read_log(dir.path()).len();
    faults.replug();
    let back = wait_for_records(dir.path(), during + 3, Duration::from_secs(10)).await;
    let _ = stop_tx.send(());
    let summary = run.await.unwrap();
    assert!(
        summary.camera_lost >= 1 && summary.camera_found >= 1,
        "{summary:?}"
    );
    assert!(back >= during + 3);
    let records = check_output_consistent(dir.path());
    assert!(
        records.iter().rev().take(2).all(|r| r.restored),
        "restoring again after the camera came back"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_pan_unit_marks_frames_unrestored_and_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let config = sim_config(dir.path());
    let (rig, _seen, ptz, _faults) = tapped_rig(&config);
    let (stop_tx, run) = serve_until_stopped(&config, rig);
    wait_for_records(dir.path(), 3, Duration::from_secs(10)).await;
    ptz.set_fault(Fault::Silent);
    let silent_at = read_log(dir.path()).len();
    // Unrestored frames arrive while it is silent.
    wait_until(Duration::from_secs(10), || {
        read_log(dir.path()).iter().any(|r| !r.restored)
    })
    .await;
    ptz.set_fault(Fault::None);
    wait_until(Duration::from_secs(10), || {
        let records = read_log(dir.path());
        let last_unrestored = records.iter().rposition(|r| !r.restored).unwrap_or(0);
        records[last_unrestored..]
            .iter()
            .filter(|r| r.restored)
            .count()
            >= 2
    })
    .await;
    let _ = stop_tx.send(());
    let summary = run.await.unwrap();
    assert!(
        summary.ptz_lost >= 1 && summary.ptz_found >= 1,
        "{summary:?}"
    );
    let records = check_output_consistent(dir.path());
    let unrestored: Vec<_> = records[silent_at..]
        .iter()
        .filter(|r| !r.restored)
        .collect();
    assert!(!unrestored.is_empty());
    for r in unrestored {
        assert_eq!(r.reason.as_deref(), Some("pan unit not answering"));
        assert_eq!(r.role, Role::Raw);
        assert!(r.estimated_pan_deg.is_none());
    }
    // Every captured frame written once: cycles strictly increase.
    assert!(records.windows(2).all(|w| w[0].cycle < w[1].cycle));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unwritable_output_is_survived_and_writing_resumes() {
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("out");
    let aside = root.path().join("aside");
    let config = sim_config(&out);
    let (rig, _seen, _ptz, _faults) = tapped_rig(&config);
    let (stop_tx, run) = serve_until_stopped(&config, rig);
    wait_for_records(&out, 2, Duration::from_secs(10)).await;
    // The output directory becomes unwritable even for root: a plain file
    // takes its place (the real directory kept aside, untouched).
    std::fs::rename(&out, &aside).unwrap();
    std::fs::write(&out, b"not a directory").unwrap();
    let before: Vec<(String, Vec<u8>)> = image_files(&aside)
        .into_iter()
        .map(|f| (f.clone(), std::fs::read(aside.join(&f)).unwrap()))
        .collect();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    std::fs::remove_file(&out).unwrap();
    std::fs::rename(&aside, &out).unwrap();
    let n = read_log(&out).len();
    wait_for_records(&out, n + 2, Duration::from_secs(10)).await;
    let _ = stop_tx.send(());
    let summary = run.await.unwrap();
    assert!(summary.write_failures > 0, "{summary:?}");
    check_output_consistent(&out);
    for (f, bytes) in before {
        assert_eq!(std::fs::read(out.join(&f)).unwrap(), bytes, "{f} changed");
    }
}

async fn wait_until(timeout: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < timeout, "timed out");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Waits until the log holds `n` records; returns how many it holds.
async fn wait_for_records(dir: &Path, n: usize, timeout: Duration) -> usize {
    let mut count = 0;
    wait_until(timeout, || {
        count = read_log(dir).len();
        count >= n
    })
    .await;
    count
}

fn write_config(dir: &Path, extra: &str) -> PathBuf {
    let path = dir.join("wiperd.toml");
    std::fs::write(&path, format!("{SIM_TOML}\n{extra}")).unwrap();
    path
}

#[test]
fn simulate_cycles_10_writes_restored_frames_and_exits_0() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let config = write_config(dir.path(), "");
    let started = Instant::now();
    let result = Command::new(WIPERD)
        .args(["--simulate", "--cycles", "10", "--output"])
        .arg(&out)
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(
        result.status.success(),
        "exit {:?}: {stderr}",
        result.status
    );
    assert!(started.elapsed() < Duration::from_secs(30));
    let records = check_output_consistent(&out);
    let restored = records.iter().filter(|r| r.restored).count();
    assert!(restored >= 10, "{restored} restored frames");
    for r in &records {
        assert!(
            r.time.ends_with('Z') && r.time.len() == 24,
            "time {}",
            r.time
        );
        let img = image::open(out.join(r.file.as_deref().unwrap())).unwrap();
        assert_eq!((img.width(), img.height()), (320, 240));
    }
    assert!(stderr.contains("pair restored"), "{stderr}");
    assert!(
        !stderr.contains('\u{1b}'),
        "colour codes in a non-terminal log"
    );
}

#[test]
fn invalid_config_exits_78_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    for (text, key) in [
        ("[pan]\nangle_deg = 90\n", "pan.angle_deg"),
        ("[ptz]\nbaud = 1234\n", "ptz.baud"),
        ("[output]\nformatt = \"png\"\n", "output.formatt"),
    ] {
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, text).unwrap();
        let result = Command::new(WIPERD)
            .arg("--simulate")
            .arg("--config")
            .arg(&path)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&result.stderr);
        assert_eq!(result.status.code(), Some(78), "{stderr}");
        assert!(stderr.contains(key), "{stderr}");
        assert!(stderr.contains(&path.display().to_string()), "{stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
    }
}

#[test]
fn missing_devices_are_a_usage_error() {
    let dir = tempfile::tempdir().unwrap();
    let result = Command::new(WIPERD)
        .arg("--output")
        .arg(dir.path())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert_eq!(result.status.code(), Some(64), "{stderr}");
    assert!(
        stderr.contains("--device") && stderr.contains("--simulate"),
        "{stderr}"
    );
}

/// `wiperd --simulate` writing to `out` as `config` says, stdout discarded.
fn spawn_simulated(out: &Path, config: &Path, stderr: Stdio) -> std::process::Child {
    Command::new(WIPERD)
        .args(["--simulate", "--output"])
        .arg(out)
        .arg("--config")
        .arg(config)
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .unwrap()
}

/// Waits until `out`'s log has `n` lines; fails once `give_up` has passed
/// since `start` (a run that writes nothing, not a speed check).
fn wait_for_lines(out: &Path, n: usize, start: Instant, give_up: Duration) {
    while read_log(out).len() < n {
        assert!(start.elapsed() < give_up, "no frames written");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn sigterm_stops_within_5_s_leaving_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let config = write_config(dir.path(), "");
    let mut child = spawn_simulated(&out, &config, Stdio::piped());
    wait_for_lines(&out, 3, Instant::now(), Duration::from_secs(20));
    // Writes happen every cycle; signal right when one is likely under way.
    std::thread::sleep(Duration::from_millis(37));
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let signalled = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if signalled.elapsed() > Duration::from_secs(5) {
            let _ = child.kill();
            panic!("still running 5 s after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(status.code(), Some(0));
    check_output_consistent(&out);
}

#[test]
fn sighup_reloads_the_pan_angle() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let config = write_config(dir.path(), "");
    let mut child = spawn_simulated(&out, &config, Stdio::null());
    let start = Instant::now();
    let wait = |n: usize| wait_for_lines(&out, n, start, Duration::from_secs(30));
    wait(2);
    std::fs::write(&config, format!("{SIM_TOML}\n[pan]\nangle_deg = 3.0\n")).unwrap();
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGHUP) };
    let n = read_log(&out).len();
    wait(n + 4);
    // SAFETY: as above.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert_eq!(child.wait().unwrap().code(), Some(0));
    let records = read_log(&out);
    assert!(
        records[..2]
            .iter()
            .all(|r| r.commanded_pan_deg.map(f64::abs) == Some(5.0))
    );
    let last = records.last().unwrap();
    assert_eq!(last.commanded_pan_deg.map(f64::abs), Some(3.0), "{last:?}");
}

#[test]
fn hardware_builder_opens_the_simulated_rig() {
    let dir = tempfile::tempdir().unwrap();
    let config = sim_config(dir.path());
    let (mut rig, handles) = hardware::open_simulated(&config).unwrap();
    let frame = rig.camera.next_frame().unwrap();
    assert_eq!(frame.image.dimensions(), (320, 240));
    rig.pan.move_to(2.0).unwrap();
    let wait = rig.pan.move_wait();
    let done = rig.pan.wait_done(wait).unwrap();
    assert!((handles.ptz.pan_deg() - 2.0).abs() < 0.1);
    assert!(done.position_deg.is_some_and(|p| (p - 2.0).abs() < 0.1));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_timing_out_is_lost_then_found() {
    let dir = tempfile::tempdir().unwrap();
    let config = sim_config(dir.path());
    let (rig, _seen, _ptz, faults) = tapped_rig(&config);
    let (stop_tx, run) = serve_until_stopped(&config, rig);
    wait_for_records(dir.path(), 2, Duration::from_secs(10)).await;
    faults.stall(true);
    tokio::time::sleep(Duration::from_millis(1500)).await;
    faults.stall(false);
    let n = read_log(dir.path()).len();
    wait_for_records(dir.path(), n + 3, Duration::from_secs(10)).await;
    let _ = stop_tx.send(());
    let summary = run.await.unwrap();
    // One loss and one return, however many timeouts and reopens between.
    assert_eq!(
        (summary.camera_lost, summary.camera_found),
        (1, 1),
        "{summary:?}"
    );
    check_output_consistent(dir.path());
}

#[test]
fn systemd_hears_ready_watchdog_status_and_stopping() {
    use std::os::unix::net::UnixDatagram;
    let dir = tempfile::tempdir().unwrap();
    let socket_path = dir.path().join("notify");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    let config = write_config(dir.path(), "");
    let mut child = Command::new(WIPERD)
        .args(["--simulate", "--cycles", "6", "--output"])
        .arg(dir.path().join("out"))
        .arg("--config")
        .arg(&config)
        .env("NOTIFY_SOCKET", &socket_path)
        .env("WATCHDOG_USEC", "200000")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut messages = Vec::new();
    let mut buf = [0u8; 512];
    while let Ok(n) = socket.recv(&mut buf) {
        let m = String::from_utf8_lossy(&buf[..n]).into_owned();
        let done = m == "STOPPING=1";
        messages.push(m);
        if done {
            break;
        }
    }
    assert!(child.wait().unwrap().success());
    assert_eq!(
        messages.first().map(String::as_str),
        Some("READY=1"),
        "{messages:?}"
    );
    assert!(messages.iter().any(|m| m == "WATCHDOG=1"), "{messages:?}");
    assert!(
        messages
            .iter()
            .any(|m| m.starts_with("STATUS=cycle ") && m.contains("wrote")),
        "{messages:?}"
    );
    assert_eq!(messages.last().map(String::as_str), Some("STOPPING=1"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_network_pan_unit_that_drops_its_connection_is_lost_then_found() {
    use wiperd_hal::sim::ptz::SimWire;
    use wiperd_hal::transport::Scheme;
    let dir = tempfile::tempdir().unwrap();
    let config = sim_config(dir.path());
    let wire = SimWire::Net(Scheme::ViscaTcp);
    let (rig, handles) = hardware::open_simulated_on(&config, Some(wire)).unwrap();
    assert!(handles.ptz.address().starts_with("visca-tcp://127.0.0.1:"));
    let (stop_tx, run) = serve_until_stopped(&config, rig);
    wait_for_records(dir.path(), 2, Duration::from_secs(10)).await;
    // A power cycle: the connection drops; the camera is back at once.
    handles.ptz.reboot();
    let n = read_log(dir.path()).len();
    wait_until(Duration::from_secs(10), || {
        read_log(dir.path())[n..]
            .iter()
            .filter(|r| r.restored)
            .count()
            >= 2
    })
    .await;
    let _ = stop_tx.send(());
    let summary = run.await.unwrap();
    assert!(
        summary.ptz_lost >= 1 && summary.ptz_found >= 1,
        "{summary:?}"
    );
    check_output_consistent(dir.path());
}

/// Unix seconds of a log line's RFC 3339 time (`2026-12-13T00:15:30.123Z`).
fn unix_of(time: &str) -> f64 {
    let format = time::format_description::well_known::Rfc3339;
    time::OffsetDateTime::parse(time, &format)
        .map(|t| t.unix_timestamp_nanos() as f64 / 1e9)
        .unwrap_or_else(|e| panic!("{time}: {e}"))
}

/// Runs the simulator for `cycles` pairs with `scene` and `output`
/// settings; the output directory's log lines and events.
fn run_events_mode(
    dir: &Path,
    output: &str,
    scene: &str,
    cycles: u32,
) -> (PathBuf, Vec<FrameRecord>, Vec<serde_json::Value>) {
    let out = dir.join("out");
    let toml = SIM_TOML
        .replace(
            "[output]\nsave = \"all\"\n",
            &format!("[output]\n{output}\n"),
        )
        .replace(
            "[simulate.scene]\n",
            &format!("[simulate.scene]\n{scene}\n"),
        );
    let config = dir.join("wiperd.toml");
    std::fs::write(&config, toml).unwrap();
    let result = Command::new(WIPERD)
        .args(["--simulate", "--cycles", &cycles.to_string(), "--output"])
        .arg(&out)
        .arg("--config")
        .arg(&config)
        .stdout(Stdio::null())
        .output()
        .unwrap();
    assert!(
        result.status.success(),
        "{}",
        String::from_utf8_lossy(&result.stderr)
    );
    let records = check_output_consistent(&out);
    let events = std::fs::read_to_string(out.join("events.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (out, records, events)
}

#[test]
fn save_events_keeps_a_walkers_frames_from_its_first_sighting_and_keyframes() {
    let dir = tempfile::tempdir().unwrap();
    let (out, records, events) = run_events_mode(
        dir.path(),
        "save = \"events\"\nkeyframe_interval_s = 3600.0\nraw = true",
        "walkers = 1",
        40,
    );
    assert!(records.len() >= 40, "{} lines", records.len());
    // Every frame has its line; only some have an image.
    // (The walker is in view for most of the run: the rain-only test
    // below shows the frames not saved.)
    let saved: Vec<&FrameRecord> = records.iter().filter(|r| r.file.is_some()).collect();
    // The first frame is saved, a keyframe (an hour apart: the only one)
    // or an event's; every other saved frame is an event's.
    assert!(records[0].file.is_some(), "{:?}", records[0]);
    let keyframes = saved
        .iter()
        .filter(|r| r.saved == Some(Saved::Keyframe))
        .count();
    assert!(keyframes <= 1, "{keyframes} keyframes");
    assert!(saved.iter().all(|r| r.saved.is_some()));
    // Raw frames follow the same decision.
    for r in &records {
        assert_eq!(r.raw_file.is_some(), r.file.is_some(), "{r:?}");
        if let Some(raw) = &r.raw_file {
            assert!(out.join(raw).exists(), "{raw}");
        }
    }
    let news: Vec<&serde_json::Value> = events.iter().filter(|e| e["type"] == "new").collect();
    assert!(!news.is_empty(), "no event in {} frames", records.len());
    let mut pre_rolled = 0;
    for new in news {
        let start = new["after"]["start_time"].as_f64().unwrap();
        let confirmed = new["after"]["frame_time"].as_f64().unwrap();
        let at = |t: f64| {
            records
                .iter()
                .position(|r| (unix_of(&r.time) - t).abs() < 0.0015)
                .expect("a line at an event's time")
        };
        let (first, confirming) = (at(start), at(confirmed));
        // The frames from the first sighting to the confirmation waited in
        // the pre-roll and were saved with the event, as the event's: all
        // of them when the confirmation came within the pre-roll (the
        // walker's, in a few frames); a track confirmed later (a mover
        // that stood still first) keeps only the pre-roll's last frames,
        // the older ones decided before (memory stays bounded).
        let held = first.max(confirming.saturating_sub(PRE_ROLL_FRAMES));
        for r in &records[held..=confirming] {
            assert_eq!(r.saved, Some(Saved::Event), "{r:?}");
        }
        pre_rolled += confirming - held;
        // The frame an event names is saved.
        let named = new["after"]["frame_file"].as_str().unwrap();
        assert!(out.join(named).exists(), "{named}");
    }
    assert!(pre_rolled > 0, "no frame saved from before a confirmation");
    for e in &events {
        let named = e["after"]["frame_file"].as_str().unwrap();
        assert!(
            saved.iter().any(|r| r.file.as_deref() == Some(named)),
            "{named} not saved"
        );
    }
}

#[test]
fn save_events_without_movers_saves_only_keyframes_spaced_as_set() {
    let dir = tempfile::tempdir().unwrap();
    let (_, records, events) = run_events_mode(
        dir.path(),
        "save = \"events\"\nkeyframe_interval_s = 1.0",
        "walkers = 0\ndrops = 12\nmud = 6",
        40,
    );
    assert!(events.is_empty(), "{events:?}");
    let keyframes: Vec<f64> = records
        .iter()
        .filter(|r| r.file.is_some())
        .map(|r| {
            assert_eq!(r.saved, Some(Saved::Keyframe), "{r:?}");
            unix_of(&r.time)
        })
        .collect();
    let span = unix_of(&records.last().unwrap().time) - unix_of(&records[0].time);
    assert!(span > 2.0, "the run took {span} s");
    // By the frames' own times: never closer than the interval, and one in
    // every interval the run lasted.
    assert!(keyframes.windows(2).all(|w| w[1] - w[0] >= 1.0 - 0.0015));
    assert!(
        keyframes.len() >= span.floor() as usize,
        "{keyframes:?} in {span} s"
    );
    assert!(keyframes.len() < records.len() / 2);
    // The lines of unsaved frames keep what the frames said.
    assert!(
        records
            .iter()
            .filter(|r| r.file.is_none())
            .all(|r| r.saved.is_none() && r.raw_file.is_none())
    );
    assert!(records.iter().any(|r| r.file.is_none() && r.restored));
}
