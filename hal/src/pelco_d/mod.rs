//! Pelco-D: a pure codec ([`codec`]), the exchanges as state machines with
//! no I/O ([`exchange`]) and a driver over a serial port ([`PelcoD`]).
//!
//! Pelco-D is fire-and-forget: the dome acknowledges nothing. Where the dome
//! answers pan position queries (`position_feedback`), a move is finished
//! when the reported position reaches the target; otherwise it is finished
//! after a settle time computed from the distance and the configured speed.

pub mod codec;
mod driver;
pub mod exchange;

pub use driver::PelcoD;
