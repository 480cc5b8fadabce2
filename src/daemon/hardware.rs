//! The daemon's view of the hardware: a camera it can reopen and a pan unit
//! it can reopen, as object-safe traits over the HAL's [`Camera`] and
//! [`PanAxis`], so tests can drive the cycle with fakes; and the builders of
//! the real rig and the simulated one.

use super::config::Config;
use crate::Failure;
use std::sync::Arc;
use std::time::Duration;
use wiperd_hal::ptz::{PanDriver, PtzSettings, open_pan};
use wiperd_hal::sim::camera::{CameraFaults, SimCamera, SimCameraOptions};
use wiperd_hal::sim::ptz::{SimPtz, SimPtzOptions};
use wiperd_hal::sim::scene::Scene;
use wiperd_hal::v4l2::{V4l2Camera, V4l2Settings};
use wiperd_hal::{Camera, ErrorKind, Frame, HalError, MoveDone, PanAxis, Timestamp};

/// A hardware failure, driver-independent.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct DeviceError {
    pub kind: ErrorKind,
    pub message: String,
}

impl DeviceError {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        DeviceError {
            kind,
            message: message.into(),
        }
    }

    fn from_hal<E: HalError>(e: E) -> Self {
        DeviceError {
            kind: e.kind(),
            message: e.to_string(),
        }
    }
}

/// A camera the daemon can reopen after it was lost. Blocking; every call
/// returns within the driver's timeout.
pub trait CameraSource: Send + 'static {
    fn next_frame(&mut self) -> Result<Frame, DeviceError>;
    fn discard_before(&mut self, instant: Timestamp);
    /// Opens the device again and starts streaming.
    fn reopen(&mut self) -> Result<(), DeviceError>;
}

/// A pan unit the daemon can reopen. Blocking, bounded by the driver's
/// timeouts.
pub trait PanUnit: Send + 'static {
    fn move_to(&mut self, deg: f64) -> Result<(), DeviceError>;
    fn wait_done(&mut self) -> Result<MoveDone, DeviceError>;
    /// Opens the port again (after a USB adapter came back).
    fn reopen(&mut self) -> Result<(), DeviceError>;
}

/// The camera and pan unit.
pub struct Rig {
    pub camera: Box<dyn CameraSource>,
    pub pan: Box<dyn PanUnit>,
}

impl std::fmt::Debug for Rig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig").finish_non_exhaustive()
    }
}

/// A V4L2 camera by path.
#[derive(Debug)]
pub struct V4l2Source {
    path: String,
    settings: V4l2Settings,
    camera: Option<V4l2Camera>,
}

impl V4l2Source {
    pub fn open(path: &str, settings: &V4l2Settings) -> Result<Self, DeviceError> {
        let mut source = V4l2Source {
            path: path.to_string(),
            settings: settings.clone(),
            camera: None,
        };
        source.reopen()?;
        Ok(source)
    }
}

impl V4l2Source {
    /// The negotiated frame size.
    pub fn size(&self) -> (u32, u32) {
        self.camera
            .as_ref()
            .map_or((self.settings.width, self.settings.height), |c| {
                let f = c.format();
                (f.width, f.height)
            })
    }
}

impl CameraSource for V4l2Source {
    fn next_frame(&mut self) -> Result<Frame, DeviceError> {
        let camera = self.camera.as_mut().ok_or_else(|| {
            DeviceError::new(
                ErrorKind::Disconnected,
                format!("camera {}: not open", self.path),
            )
        })?;
        camera.next_frame().map_err(|e| {
            let e = DeviceError::from_hal(e);
            if e.kind == ErrorKind::Disconnected {
                self.camera = None;
            }
            e
        })
    }

    fn discard_before(&mut self, instant: Timestamp) {
        if let Some(camera) = &mut self.camera {
            camera.discard_before(instant);
        }
    }

    fn reopen(&mut self) -> Result<(), DeviceError> {
        // Close the old descriptor first: some drivers refuse a second open.
        self.camera = None;
        let mut camera =
            V4l2Camera::open(&self.path, &self.settings).map_err(DeviceError::from_hal)?;
        camera.start().map_err(DeviceError::from_hal)?;
        self.camera = Some(camera);
        Ok(())
    }
}

/// The simulated camera; reopening works once the fault handle replugs it.
#[derive(Debug)]
pub struct SimSource {
    camera: SimCamera,
}

impl SimSource {
    pub fn new(mut camera: SimCamera) -> Result<Self, DeviceError> {
        camera.start().map_err(DeviceError::from_hal)?;
        Ok(SimSource { camera })
    }

    /// The truth of the frame last returned.
    pub fn camera(&self) -> &SimCamera {
        &self.camera
    }
}

impl CameraSource for SimSource {
    fn next_frame(&mut self) -> Result<Frame, DeviceError> {
        self.camera.next_frame().map_err(DeviceError::from_hal)
    }

    fn discard_before(&mut self, instant: Timestamp) {
        self.camera.discard_before(instant);
    }

    fn reopen(&mut self) -> Result<(), DeviceError> {
        let mut camera = self.camera.reopen().map_err(DeviceError::from_hal)?;
        camera.start().map_err(DeviceError::from_hal)?;
        self.camera = camera;
        Ok(())
    }
}

/// A Pelco-D or VISCA unit on a serial port, through the HAL's driver.
#[derive(Debug)]
pub struct SerialPan {
    path: String,
    settings: PtzSettings,
    driver: Option<PanDriver>,
    /// False until a move finished since the port was opened: a driver
    /// without position feedback then assumes the longest possible move.
    position_known: bool,
}

impl SerialPan {
    pub fn open(path: &str, settings: &PtzSettings) -> Result<Self, DeviceError> {
        let driver = open_pan(path, settings).map_err(DeviceError::from_hal)?;
        Ok(SerialPan {
            path: path.to_string(),
            settings: settings.clone(),
            driver: Some(driver),
            position_known: false,
        })
    }

    fn driver(&mut self) -> Result<&mut PanDriver, DeviceError> {
        let path = &self.path;
        self.driver.as_mut().ok_or_else(|| {
            DeviceError::new(
                ErrorKind::Disconnected,
                format!("pan unit {path}: not open"),
            )
        })
    }

    fn forget_if_gone(&mut self, e: DeviceError) -> DeviceError {
        if e.kind == ErrorKind::Disconnected {
            self.driver = None;
        }
        e
    }
}

impl PanUnit for SerialPan {
    fn move_to(&mut self, deg: f64) -> Result<(), DeviceError> {
        let result = self.driver()?.move_to(deg).map_err(DeviceError::from_hal);
        result.map_err(|e| self.forget_if_gone(e))
    }

    fn wait_done(&mut self) -> Result<MoveDone, DeviceError> {
        let mut timeout = self.settings.move_timeout();
        if !self.position_known {
            // Half a turn at the configured speed, plus settling and margin.
            let half_turn = Duration::from_secs_f64(180.0 / self.settings.speed_deg_s);
            timeout = timeout.max(half_turn + self.settings.settle() + Duration::from_secs(1));
        }
        let result = self
            .driver()?
            .wait_done(timeout)
            .map_err(DeviceError::from_hal);
        self.position_known = result.is_ok();
        result.map_err(|e| self.forget_if_gone(e))
    }

    fn reopen(&mut self) -> Result<(), DeviceError> {
        self.driver = None;
        self.position_known = false;
        self.driver = Some(open_pan(&self.path, &self.settings).map_err(DeviceError::from_hal)?);
        Ok(())
    }
}

/// Handles on the simulated rig, for fault injection in tests.
pub struct SimHandles {
    pub camera_faults: CameraFaults,
    pub ptz: Arc<SimPtz>,
    pub scene: Arc<Scene>,
}

impl std::fmt::Debug for SimHandles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimHandles")
            .field("ptz", &self.ptz)
            .finish_non_exhaustive()
    }
}

/// Opens the real camera and pan unit named in the config. Returns the
/// frame size the camera negotiated too.
pub fn open_real(config: &Config) -> Result<(Rig, (u32, u32)), Failure> {
    let usage = || {
        Failure::new(
            Failure::USAGE,
            "--device and --ptz are required (or camera.device and pan.device in the config); \
             try --simulate to run without hardware",
        )
    };
    let device = config.camera.device.as_deref().ok_or_else(usage)?;
    let ptz = config.pan.device.as_deref().ok_or_else(usage)?;
    let camera = V4l2Source::open(device, &config.camera.capture)
        .map_err(|e| unavailable(&e, "check --device"))?;
    let pan = SerialPan::open(ptz, &config.ptz)
        .map_err(|e| unavailable(&e, "check --ptz, --protocol and [ptz]"))?;
    let size = camera.size();
    Ok((
        Rig {
            camera: Box::new(camera),
            pan: Box::new(pan),
        },
        size,
    ))
}

fn unavailable(e: &DeviceError, hint: &str) -> Failure {
    Failure::new(Failure::UNAVAILABLE, format!("{e}; {hint}"))
}

/// Builds the simulated rig of `--simulate`: the scene's camera, and a
/// simulated pan unit on a pseudo-terminal driven by the real serial driver.
pub fn open_simulated(config: &Config) -> Result<(Rig, SimHandles), Failure> {
    let sim = &config.simulate;
    let scene = Arc::new(
        Scene::new(sim.scene.clone())
            .map_err(|e| Failure::new(Failure::CONFIG, format!("simulate.scene: {e}")))?,
    );
    // The simulated dome reports its position (as many do), so the driver
    // knows where it is from the start instead of waiting out a half turn.
    let mut ptz = config.ptz.clone();
    ptz.position_feedback = true;
    let ptz = &ptz;
    let options = SimPtzOptions {
        protocol: ptz.protocol,
        address: ptz.address,
        speed_deg_s: ptz.speed_deg_s,
        position_feedback: ptz.position_feedback,
        units_per_degree: ptz.visca_units_per_degree(),
        direction_sign: ptz.direction_sign,
        start_deg: config.pan.home_deg,
        ..SimPtzOptions::default()
    };
    let sim_ptz = Arc::new(SimPtz::spawn(options).map_err(|e| {
        Failure::new(
            Failure::UNAVAILABLE,
            format!("cannot start the simulated pan unit: {e}"),
        )
    })?);
    let tty = sim_ptz.tty_path().to_string_lossy().into_owned();
    let pan = SerialPan::open(&tty, ptz).map_err(|e| unavailable(&e, "simulated pan unit"))?;
    let camera_options = SimCameraOptions {
        fps: sim.fps,
        pan_error_deg: sim.pan_error_deg,
        timeout_ms: config.camera.capture.timeout_ms,
        seed: sim.scene.seed,
        ..SimCameraOptions::default()
    };
    let camera = SimCamera::new(scene.clone(), sim_ptz.pan_source(), camera_options);
    let camera_faults = camera.faults();
    let camera = SimSource::new(camera).map_err(|e| unavailable(&e, "simulated camera"))?;
    let handles = SimHandles {
        camera_faults,
        ptz: sim_ptz,
        scene,
    };
    Ok((
        Rig {
            camera: Box::new(camera),
            pan: Box::new(pan),
        },
        handles,
    ))
}
