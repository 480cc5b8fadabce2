//! The daemon's hardware: the HAL's [`Camera`] and [`PanAxis`] as trait
//! objects (so tests can drive the cycle with fakes), and the builders of
//! the real rig and the simulated one.

use super::config::Config;
use crate::Failure;
use std::net::SocketAddr;
use std::sync::Arc;
use wiperd_hal::ptz::open_pan;
use wiperd_hal::sim::camera::{CameraFaults, SimCamera, SimCameraOptions};
use wiperd_hal::sim::ptz::{SimPtz, SimPtzOptions, SimWire};
use wiperd_hal::sim::scene::Scene;
use wiperd_hal::transport::Scheme;
use wiperd_hal::v4l2::V4l2Camera;
use wiperd_hal::{Camera, PanAxis};

/// The camera and pan unit.
pub struct Rig {
    pub camera: Box<dyn Camera>,
    pub pan: Box<dyn PanAxis>,
}

impl std::fmt::Debug for Rig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig").finish_non_exhaustive()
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
    // A URL's host is resolved and connected to here.
    let mut camera = V4l2Camera::open(device, &config.camera.capture)
        .map_err(|e| unavailable(&e, "check --device"))?;
    camera
        .start()
        .map_err(|e| unavailable(&e, "check --device"))?;
    let pan = open_pan(ptz, &config.ptz)
        .map_err(|e| unavailable(&e, "check --ptz, --protocol and [ptz]"))?;
    let format = camera.format();
    let size = (format.width, format.height);
    Ok((
        Rig {
            camera: Box::new(camera),
            pan: Box::new(pan),
        },
        size,
    ))
}

fn unavailable(e: &wiperd_hal::Error, hint: &str) -> Failure {
    Failure::new(Failure::UNAVAILABLE, format!("{e}; {hint}"))
}

/// Builds the simulated rig of `--simulate`: the scene's camera, and a
/// simulated pan unit on a pseudo-terminal driven by the real serial driver.
pub fn open_simulated(config: &Config) -> Result<(Rig, SimHandles), Failure> {
    open_simulated_on(config, None)
}

/// [`open_simulated`] with the pan unit on `wire` (`--ptz-protocol`): a pty
/// for `ptz.protocol` where `None`, else that protocol on a pty, or a
/// network unit on a loopback socket, driven over the real transport.
pub fn open_simulated_on(
    config: &Config,
    wire: Option<SimWire>,
) -> Result<(Rig, SimHandles), Failure> {
    let sim = &config.simulate;
    let scene = Arc::new(
        Scene::new(sim.scene.clone())
            .map_err(|e| Failure::new(Failure::CONFIG, format!("simulate.scene: {e}")))?,
    );
    // The simulated dome reports its position (as many do), so the driver
    // knows where it is from the start instead of waiting out a half turn.
    let mut ptz = config.ptz.clone();
    ptz.position_feedback = true;
    if let Some(wire) = wire {
        ptz.protocol = wire.protocol();
    }
    let ptz = &ptz;
    let options = SimPtzOptions {
        protocol: ptz.protocol,
        address: ptz.address,
        speed_deg_s: ptz.speed_deg_s,
        position_feedback: ptz.position_feedback,
        units_per_degree: ptz.visca_units_per_degree(wire.is_some_and(SimWire::is_network)),
        direction_sign: ptz.direction_sign,
        start_deg: config.pan.home_deg,
        ..SimPtzOptions::default()
    };
    let served = match wire {
        // Any free port: several simulated daemons may run at once.
        Some(SimWire::Net(scheme)) => {
            let listen = match scheme {
                Scheme::ViscaIp => SocketAddr::from(([127, 0, 0, 2], 0)),
                _ => SocketAddr::from(([127, 0, 0, 1], 0)),
            };
            SimPtz::serve_net(options, scheme, listen)
        }
        Some(SimWire::Pty(_)) | None => SimPtz::spawn(options),
    };
    let sim_ptz = Arc::new(served.map_err(|e| {
        Failure::new(
            Failure::UNAVAILABLE,
            format!("cannot start the simulated pan unit: {e}"),
        )
    })?);
    let pan =
        open_pan(&sim_ptz.address(), ptz).map_err(|e| unavailable(&e, "simulated pan unit"))?;
    let camera_options = SimCameraOptions {
        fps: sim.fps,
        pan_error_deg: sim.pan_error_deg,
        timeout_ms: config.camera.capture.timeout_ms,
        seed: sim.scene.seed,
        ..SimCameraOptions::default()
    };
    let mut camera = SimCamera::new(scene.clone(), sim_ptz.pan_source(), camera_options);
    let camera_faults = camera.faults();
    camera
        .start()
        .map_err(|e| unavailable(&e, "simulated camera"))?;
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
