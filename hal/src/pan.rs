//! The pan capability: one rotational degree of freedom.
//!
//! Angles are in degrees with the paper's sign convention: positive is
//! counter-clockwise seen from above (the camera turns left). Drivers whose
//! device turns the other way apply their configured direction sign.

use crate::error::Result;
use std::time::Duration;

/// How the driver knows a move finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MoveEvidence {
    /// The device said so (VISCA Completion).
    Completion,
    /// The device's reported position reached the target.
    PositionFeedback,
    /// The device says nothing; a settle time computed from speed elapsed.
    SettleTime,
}

/// A finished move.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoveDone {
    /// How the end of the move is known.
    pub evidence: MoveEvidence,
    /// The pan position after the move, where the device reports one.
    pub position_deg: Option<f64>,
}

/// A pan axis.
///
/// Blocking by design; every call waits at most the driver's timeouts. A move
/// command returns once the device has accepted it; [`PanAxis::wait_done`]
/// then blocks until it finishes. Object-safe, so the daemon holds a
/// `Box<dyn PanAxis>`.
pub trait PanAxis: Send {
    /// Starts a move to an absolute pan angle (degrees).
    fn move_to(&mut self, deg: f64) -> Result<()>;

    /// Starts a move by a relative angle (degrees).
    fn move_by(&mut self, delta_deg: f64) -> Result<()>;

    /// Stops any motion.
    fn stop(&mut self) -> Result<()>;

    /// Moves to the home (zero) position.
    fn home(&mut self) -> Result<()> {
        self.move_to(0.0)
    }

    /// The current pan angle where the device can report it, `None` where it
    /// cannot.
    fn position(&mut self) -> Result<Option<f64>>;

    /// The longest the move last started may take to finish and settle, by
    /// the driver's settings: what to give [`PanAxis::wait_done`] when the
    /// caller has no deadline of its own.
    fn move_wait(&self) -> Duration;

    /// Blocks until the last move has finished, at most `timeout`.
    fn wait_done(&mut self, timeout: Duration) -> Result<MoveDone>;

    /// Closes the port and opens it again, with the handshake of the first
    /// open (after a USB adapter came back). On failure the unit stays
    /// closed and every call fails with `Disconnected` until a reopen
    /// succeeds.
    fn reopen(&mut self) -> Result<()>;
}
