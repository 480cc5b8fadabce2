//! Hardware abstraction for wiperd.
//!
//! This crate is the one place that touches hardware. The daemon sees the
//! [`Camera`] and [`PanAxis`] traits; drivers ([`v4l2`], [`pelco_d`], [`visca`])
//! and the simulated hardware ([`sim`]) implement them; the pan drivers reach
//! their unit over a [`transport`] (serial, or the network). Protocol codecs are pure
//! (bytes in, bytes out) and live beside their drivers.

#![warn(missing_docs)]

pub mod camera;
pub mod error;
pub mod exchange;
pub mod pan;
pub mod pelco_d;
pub mod ptz;
pub mod serial;
pub mod sim;
pub mod time;
pub mod transport;
pub mod v4l2;
pub mod visca;

pub use camera::{Camera, Frame, FrameFormat, PixelFormat};
pub use error::{Error, ErrorKind, Result};
pub use pan::{MoveDone, MoveEvidence, PanAxis};
pub use time::Timestamp;
