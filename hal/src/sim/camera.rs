//! A simulated camera: renders a [`Scene`] at the pan a [`PanSource`] reports,
//! paced in real time like a streaming V4L2 device.
//!
//! Frames are exposed on a fixed grid (`1/fps` apart from the camera's
//! creation). Like a driver with a few queued buffers, a caller that falls
//! behind gets up to [`QUEUED_FRAMES`] old frames (exposed at the pan of their
//! own instant) before fresh ones, which is why a caller must
//! [`Camera::discard_before`] the end of a pan move.

use super::PanSource;
use super::rng::{Rng, derive_seed};
use super::scene::{Scene, Truth};
use crate::camera::{Camera, Frame, FrameFormat, PixelFormat};
use crate::error::{Error, ErrorKind, Result};
use crate::time::Timestamp;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, SystemTime};

/// How many exposed frames the simulated driver keeps for a slow reader.
pub const QUEUED_FRAMES: u64 = 4;

/// Options of a simulated camera.
#[derive(Debug, Clone, PartialEq)]
pub struct SimCameraOptions {
    /// Frames per second.
    pub fps: f64,
    /// Mechanical offset added to the physical pan angle, degrees, so that
    /// the true angle differs from the commanded one.
    pub pan_error_deg: f64,
    /// Each frame's brightness gain is drawn in 1 ± this.
    pub brightness_jitter: f32,
    /// How long `next_frame` waits before a `Timeout` error.
    pub timeout_ms: u64,
    /// Seeds the per-frame gain and sensor noise.
    pub seed: u64,
}

impl Default for SimCameraOptions {
    fn default() -> Self {
        SimCameraOptions {
            fps: 30.0,
            pan_error_deg: 0.0,
            brightness_jitter: 0.0,
            timeout_ms: 2000,
            seed: 1,
        }
    }
}

/// What went wrong with a simulated camera: the source of the [`Error`]
/// its [`Camera`] methods return.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum SimCameraError {
    /// Unplugged by [`CameraFaults::unplug`].
    #[error("unplugged (replug it and reopen the camera)")]
    Disconnected,
    /// No frame within the timeout, milliseconds.
    #[error("no frame within {0} ms")]
    Timeout(u64),
    /// `next_frame` before `start`.
    #[error("not streaming (call start() first)")]
    NotStreaming,
}

impl From<SimCameraError> for Error {
    fn from(e: SimCameraError) -> Error {
        let kind = match e {
            SimCameraError::Disconnected => ErrorKind::Disconnected,
            SimCameraError::Timeout(_) => ErrorKind::Timeout,
            SimCameraError::NotStreaming => ErrorKind::Other,
        };
        Error::with_source(kind, "simulated camera", e)
    }
}

#[derive(Debug, Default)]
struct FaultState {
    unplugged: AtomicBool,
    stalled: AtomicBool,
}

/// A handle to inject faults into a simulated camera (and the cameras
/// reopened from it). Cloning shares the state.
#[derive(Debug, Clone, Default)]
pub struct CameraFaults(Arc<FaultState>);

impl CameraFaults {
    /// Pulls the cable: every call fails with `Disconnected` until replugged
    /// and reopened.
    pub fn unplug(&self) {
        self.0.unplugged.store(true, Ordering::SeqCst);
    }

    /// Plugs the cable back in. The camera that was unplugged stays dead, as a
    /// V4L2 file descriptor would: reopen it.
    pub fn replug(&self) {
        self.0.unplugged.store(false, Ordering::SeqCst);
    }

    /// While stalled, `next_frame` waits its timeout and fails with `Timeout`.
    pub fn stall(&self, stalled: bool) {
        self.0.stalled.store(stalled, Ordering::SeqCst);
    }

    /// Whether [`CameraFaults::unplug`] is in force.
    pub fn is_unplugged(&self) -> bool {
        self.0.unplugged.load(Ordering::SeqCst)
    }

    /// Whether [`CameraFaults::stall`] is on.
    pub fn is_stalled(&self) -> bool {
        self.0.stalled.load(Ordering::SeqCst)
    }
}

/// A simulated camera on a pan unit. Implements [`Camera`].
pub struct SimCamera {
    scene: Arc<Scene>,
    pan: Arc<dyn PanSource>,
    opts: SimCameraOptions,
    faults: CameraFaults,
    /// Scene time zero and the frame grid's origin.
    epoch: Timestamp,
    /// Index on the frame grid of the next frame to deliver.
    next_slot: u64,
    streaming: bool,
    /// Set when an unplug was seen: this instance never works again.
    dead: bool,
    discard_before: Option<Timestamp>,
    /// Pan, scene time and gain of the frame last returned; its truth is
    /// rendered only when asked for, which halves the cost of a frame.
    last_render: Option<(f64, f64, f32)>,
}

impl std::fmt::Debug for SimCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimCamera")
            .field("opts", &self.opts)
            .field("next_slot", &self.next_slot)
            .field("streaming", &self.streaming)
            .field("dead", &self.dead)
            .finish_non_exhaustive()
    }
}

impl SimCamera {
    /// A camera looking at `scene`; `pan` says where the physical angle
    /// comes from. Invalid options (fps not in 0.1..=1000, jitter not in
    /// 0..1) are clamped into range.
    pub fn new(scene: Arc<Scene>, pan: Arc<dyn PanSource>, opts: SimCameraOptions) -> SimCamera {
        let mut opts = opts;
        opts.fps = if opts.fps.is_finite() {
            opts.fps.clamp(0.1, 1000.0)
        } else {
            30.0
        };
        opts.brightness_jitter = if opts.brightness_jitter.is_finite() {
            opts.brightness_jitter.clamp(0.0, 0.9)
        } else {
            0.0
        };
        if !opts.pan_error_deg.is_finite() {
            opts.pan_error_deg = 0.0;
        }
        SimCamera {
            scene,
            pan,
            opts,
            faults: CameraFaults::default(),
            epoch: Timestamp::now(),
            next_slot: 0,
            streaming: false,
            dead: false,
            discard_before: None,
            last_render: None,
        }
    }

    /// The same camera with a fault handle shared with others (for example
    /// the daemon's test harness).
    pub fn with_faults(mut self, faults: CameraFaults) -> SimCamera {
        self.faults = faults;
        self
    }

    /// The fault-injection handle of this camera.
    pub fn faults(&self) -> CameraFaults {
        self.faults.clone()
    }

    /// The truth of the frame last returned by `next_frame` (rendered on
    /// request: about as costly as a frame).
    pub fn last_truth(&self) -> Option<Truth> {
        self.last_render
            .map(|(pan, time_s, gain)| self.scene.truth(pan, time_s, gain))
    }

    /// The scene this camera renders.
    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }

    /// The options it was opened with.
    pub fn options(&self) -> &SimCameraOptions {
        &self.opts
    }

    fn slot_time(&self, slot: u64) -> Timestamp {
        self.epoch + Duration::from_secs_f64(slot as f64 / self.opts.fps)
    }

    /// The first grid slot at or after `t`.
    fn slot_at(&self, t: Timestamp) -> u64 {
        (t.since(self.epoch).as_secs_f64() * self.opts.fps - 1e-9)
            .ceil()
            .max(0.0) as u64
    }

    fn check_plugged(&mut self) -> Result<(), SimCameraError> {
        if self.faults.is_unplugged() {
            self.dead = true;
        }
        if self.dead {
            Err(SimCameraError::Disconnected)
        } else {
            Ok(())
        }
    }

    /// Renders the frame exposed at grid slot `slot`.
    fn render_slot(&mut self, slot: u64) -> Frame {
        let timestamp = self.slot_time(slot);
        let pan = self.pan.pan_deg_at(timestamp) + self.opts.pan_error_deg;
        let mut rng = Rng::new(derive_seed(self.opts.seed, slot));
        let gain = 1.0 + self.opts.brightness_jitter * (2.0 * rng.next_f64() as f32 - 1.0);
        let time_s = timestamp.since(self.epoch).as_secs_f64();
        let image = self.scene.render_image(pan, time_s, gain, rng.next_u64());
        self.last_render = Some((pan, time_s, gain));
        let age = Timestamp::now().since(timestamp);
        Frame {
            image,
            timestamp,
            wall_time: SystemTime::now()
                .checked_sub(age)
                .unwrap_or_else(SystemTime::now),
            sequence: slot,
        }
    }
}

impl Camera for SimCamera {
    fn start(&mut self) -> Result<()> {
        self.check_plugged()?;
        if !self.streaming {
            self.streaming = true;
            // Buffers start filling now, not at creation.
            self.next_slot = self.next_slot.max(self.slot_at(Timestamp::now()));
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<()> {
        self.check_plugged()?;
        self.streaming = false;
        Ok(())
    }

    fn next_frame(&mut self) -> Result<Frame> {
        self.check_plugged()?;
        if !self.streaming {
            return Err(SimCameraError::NotStreaming.into());
        }
        let timeout = Duration::from_millis(self.opts.timeout_ms);
        if self.faults.is_stalled() {
            std::thread::sleep(timeout);
            self.check_plugged()?;
            // Frames exposed during the stall were lost.
            self.next_slot = self.next_slot.max(self.slot_at(Timestamp::now()));
            return Err(SimCameraError::Timeout(self.opts.timeout_ms).into());
        }
        let now = Timestamp::now();
        // A slow reader finds only the last few exposed frames queued.
        let newest_exposed = self
            .slot_at(now + Duration::from_nanos(1))
            .saturating_sub(1);
        let mut slot = self
            .next_slot
            .max((newest_exposed + 1).saturating_sub(QUEUED_FRAMES));
        if let Some(t) = self.discard_before {
            slot = slot.max(self.slot_at(t));
        }
        let due = self.slot_time(slot);
        let wait = due.since(now);
        if wait > timeout {
            std::thread::sleep(timeout);
            return Err(SimCameraError::Timeout(self.opts.timeout_ms).into());
        }
        if !wait.is_zero() {
            std::thread::sleep(wait);
        }
        self.check_plugged()?;
        self.next_slot = slot + 1;
        Ok(self.render_slot(slot))
    }

    fn discard_before(&mut self, instant: Timestamp) {
        self.discard_before = Some(self.discard_before.map_or(instant, |t| t.max(instant)));
    }

    fn format(&self) -> FrameFormat {
        let cfg = self.scene.config();
        FrameFormat {
            width: cfg.width,
            height: cfg.height,
            pixel_format: PixelFormat::Rgb3,
            fps: self.opts.fps,
        }
    }

    /// Opens the camera again after a disconnect: same scene, pan source,
    /// options, fault handle and clock (walkers do not jump); streaming.
    /// Fails while the fault handle has it unplugged.
    fn reopen(&mut self) -> Result<()> {
        if self.faults.is_unplugged() {
            return Err(SimCameraError::Disconnected.into());
        }
        self.next_slot = self.slot_at(Timestamp::now());
        self.streaming = false;
        self.dead = false;
        self.discard_before = None;
        self.last_render = None;
        self.start()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::FixedPan;
    use crate::sim::scene::SceneConfig;

    fn small_scene() -> Arc<Scene> {
        Arc::new(
            Scene::new(SceneConfig {
                width: 160,
                height: 120,
                focal_px: 140.0,
                drops: 1,
                mud: 1,
                radius_px: (3.0, 6.0),
                ..SceneConfig::default()
            })
            .unwrap(),
        )
    }

    #[test]
    fn frames_are_on_the_grid_and_sequenced() {
        let mut cam = SimCamera::new(
            small_scene(),
            Arc::new(FixedPan::new(1.0)),
            SimCameraOptions {
                fps: 100.0,
                ..SimCameraOptions::default()
            },
        );
        cam.start().unwrap();
        let a = cam.next_frame().unwrap();
        let b = cam.next_frame().unwrap();
        assert_eq!(b.sequence, a.sequence + 1);
        let dt = b.timestamp.since(a.timestamp).as_secs_f64();
        assert!((dt - 0.01).abs() < 1e-6, "{dt}");
        assert_eq!(cam.last_truth().unwrap().pan_deg, 1.0);
        assert_eq!(cam.format().width, 160);
    }

    #[test]
    fn shareable_across_threads() {
        fn send_sync<T: Send + Sync>() {}
        fn send<T: Send>() {}
        send_sync::<Scene>();
        send_sync::<CameraFaults>();
        send::<SimCamera>();
    }

    #[test]
    fn not_started_is_an_error() {
        let mut cam = SimCamera::new(
            small_scene(),
            Arc::new(FixedPan::new(0.0)),
            SimCameraOptions::default(),
        );
        let e = cam.next_frame().unwrap_err();
        let cause = std::error::Error::source(&e).and_then(|s| s.downcast_ref());
        assert_eq!(cause, Some(&SimCameraError::NotStreaming), "{e}");
    }

    #[test]
    fn stall_times_out() {
        // Frames 10 ms apart: one is always due within the timeout once the
        // stall ends (at 30 fps the next could be 33 ms off).
        let options = SimCameraOptions {
            fps: 100.0,
            timeout_ms: 30,
            ..SimCameraOptions::default()
        };
        let mut cam = SimCamera::new(small_scene(), Arc::new(FixedPan::new(0.0)), options);
        cam.start().unwrap();
        cam.faults().stall(true);
        let e = cam.next_frame().unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Timeout);
        cam.faults().stall(false);
        assert!(cam.next_frame().is_ok());
    }
}
