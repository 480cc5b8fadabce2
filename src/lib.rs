//! wiperd: adherent-noise removal for pan-tilt surveillance cameras, after the
//! "Virtual Wiper" method of Yamashita et al.
//!
//! - [`calibrate`]: f, k1 and the pans from the pan itself (no I/O), and
//!   [`calibrate_cmd`], `wiperd calibrate` around it.
//! - [`pipeline`]: the restoration algorithm, image in, image out, no I/O.
//! - [`restore`]: the offline `wiperd restore` command around it.
//! - [`eval`]: `wiperd eval` and `wiperd simulate-pair`, quality against the
//!   simulator's ground truth.
//! - [`ptz_cmd`]: `wiperd ptz` and `wiperd simulate-ptz`, for installers.
//! - [`stream`]: the stateful restorer of a stream of frames.
//! - [`daemon`]: the long-running service.
//! - [`events`]: movers tracked into events, lens health (no I/O).
//! - [`memory`]: the allocator setting for processes that restore frames.
//!
//! Hardware lives in the `wiperd-hal` crate.

pub mod calibrate;
pub mod calibrate_cmd;
pub mod daemon;
pub mod eval;
pub mod events;
pub mod failure;
pub mod memory;
pub mod pipeline;
pub mod ptz_cmd;
pub mod replay;
pub mod restore;
pub mod stream;
pub mod web;

pub use failure::Failure;
