//! The daemon's three stages, joined by bounded channels (wired up by
//! [`super::service::serve`]):
//!
//! - [`capture`]: an async task carrying out the [`super::capture_core`]'s
//!   actions, every hardware call on a blocking thread;
//! - [`restore`]: a thread of its own (CPU work) running a
//!   [`super::restorer::FrameRestorer`];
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

use super::counters::Counters;
use super::service::Live;
use super::shutdown::Shutdown;
use std::sync::Arc;
use tokio::sync::watch;

/// What every stage thread shares: the live settings, the counts, the
/// shutdown token.
#[derive(Debug, Clone)]
pub struct Shared {
    pub live: watch::Receiver<Live>,
    pub counters: Arc<Counters>,
    pub shutdown: Shutdown,
}

impl Shared {
    /// Counts and logs the frames a stage gave up on at the drain deadline
    /// (`not_yet`: "restored", "written").
    fn abandoned(&self, stage: &'static str, not_yet: &str, frames: u64) {
        if frames == 0 {
            return;
        }
        tracing::warn!(
            event = "dropped",
            stage,
            frames,
            "stopping: abandoned frames not yet {not_yet}; raise service.stop_timeout_s to keep them"
        );
        self.counters.add(frames, |s| &mut s.dropped);
    }
}
