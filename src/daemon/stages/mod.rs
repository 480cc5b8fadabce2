//! The daemon's three stages, joined by bounded channels (wired up by
//! [`super::service::serve`]):
//!
//! - [`capture`]: an async task carrying out the [`super::capture_core`]'s
//!   actions, every hardware call on a blocking thread;
//! - [`restore`]: a thread of its own (CPU work) running a
//!   [`super::restorer::StreamRestorer`];
//! - [`write`]: a thread of its own writing through an
//!   [`super::output::Writer`].
//!
//! In a run without a cycle limit a full channel drops the new work
//! (counted, logged as `dropped`) instead of waiting, so a slow pair or a
//! slow disk never stalls capture; a run with a cycle limit waits instead,
//! so that every frame of its pairs is written.

pub mod capture;
pub mod restore;
pub mod write;
