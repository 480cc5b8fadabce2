//! Simulated hardware: a pan-tilt rig that renders a real photograph with
//! ground truth ([`scene`], [`camera`]), and Pelco-D / VISCA pan units that
//! speak their protocol over a pseudo-terminal or a loopback socket ([`ptz`]).

pub mod camera;
pub mod ptz;
mod ptz_net;
pub mod rng;
pub mod scene;
pub mod sequence;

use crate::time::Timestamp;
use std::sync::Mutex;

/// Where the simulated camera learns the physical pan angle at an instant:
/// a simulated pan unit, or a fixed angle in tests.
pub trait PanSource: Send + Sync {
    /// The physical pan angle, degrees (paper convention), at `t`.
    fn pan_deg_at(&self, t: Timestamp) -> f64;
}

/// A pan angle set by hand.
#[derive(Debug, Default)]
pub struct FixedPan(Mutex<f64>);

impl FixedPan {
    /// Starts at `deg` degrees (paper convention).
    pub fn new(deg: f64) -> Self {
        FixedPan(Mutex::new(deg))
    }

    /// Moves to `deg` degrees at once; later frames see the new angle.
    pub fn set(&self, deg: f64) {
        *self.0.lock().unwrap() = deg;
    }
}

impl PanSource for FixedPan {
    fn pan_deg_at(&self, _t: Timestamp) -> f64 {
        *self.0.lock().unwrap()
    }
}
