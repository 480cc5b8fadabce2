//! What the run shows to whoever watches it (the event tracker, the web
//! view): every frame the write stage wrote, as written, handed over
//! without waiting. A watcher that falls behind loses frames, never the
//! capture: the latest frame is a [`watch`] slot, the stream of frames a
//! bounded [`broadcast`] whose slow receivers skip ahead (`Lagged`).

use super::output::FrameRecord;
use image::{GrayImage, RgbImage};
use std::sync::Arc;
use std::time::SystemTime;
use tokio::sync::{broadcast, watch};
use wiperd_hal::Frame;

/// A frame as the write stage wrote it.
#[derive(Debug)]
pub struct Observed {
    /// Its JSON line, as written (`file` and `raw_file` relative to the
    /// output directory).
    pub record: FrameRecord,
    pub wall_time: SystemTime,
    /// The frame as written: restored, or as captured when unrestored.
    pub image: Arc<RgbImage>,
    /// The frame as captured.
    pub raw: Option<Arc<Frame>>,
    /// Glass noise in `image`'s pixels (255 = noise); `None` when the frame
    /// was not restored.
    pub noise: Option<Arc<GrayImage>>,
}

/// The write stage's side of the watching: cheap to clone, never blocks.
#[derive(Debug, Clone)]
pub struct Watchers {
    latest: Arc<watch::Sender<Option<Arc<Observed>>>>,
    frames: broadcast::Sender<Arc<Observed>>,
}

impl Watchers {
    /// `backlog`: frames a slow watcher of [`frames`](Self::frames) may be
    /// behind before it skips ahead (each holds a frame's images).
    pub fn new(backlog: usize) -> Self {
        Watchers {
            latest: Arc::new(watch::Sender::new(None)),
            frames: broadcast::Sender::new(backlog.max(1)),
        }
    }

    /// Whether anyone watches: if not, the write stage skips the copies.
    pub fn watching(&self) -> bool {
        self.latest.receiver_count() > 0 || self.frames.receiver_count() > 0
    }

    /// Hands a written frame to every watcher.
    pub fn publish(&self, frame: Observed) {
        let frame = Arc::new(frame);
        self.latest.send_replace(Some(frame.clone()));
        // An error only says that nobody subscribes to the stream.
        let _ = self.frames.send(frame);
    }

    /// The latest written frame (`None` before the first).
    pub fn latest(&self) -> watch::Receiver<Option<Arc<Observed>>> {
        self.latest.subscribe()
    }

    /// Every written frame from now on, in order; a receiver that falls
    /// more than the backlog behind gets `Lagged(n)` and skips ahead.
    pub fn frames(&self) -> broadcast::Receiver<Arc<Observed>> {
        self.frames.subscribe()
    }
}

impl Default for Watchers {
    fn default() -> Self {
        Watchers::new(8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn observed(cycle: u64) -> Observed {
        let record: FrameRecord =
            serde_json::from_str(&format!(
                r#"{{"time":"","cycle":{cycle},"sequence":0,"role":"raw","file":"f","restored":false,"movers":[]}}"#
            ))
            .unwrap();
        Observed {
            record,
            wall_time: SystemTime::UNIX_EPOCH,
            image: Arc::new(RgbImage::new(1, 1)),
            raw: None,
            noise: None,
        }
    }

    #[test]
    fn nobody_watches_until_someone_subscribes() {
        let w = Watchers::new(2);
        assert!(!w.watching());
        let latest = w.latest();
        assert!(w.watching());
        drop(latest);
        assert!(!w.watching());
    }

    #[test]
    fn a_slow_watcher_skips_ahead_and_the_latest_is_always_the_newest() {
        let w = Watchers::new(2);
        let mut frames = w.frames();
        let latest = w.latest();
        for cycle in 0..5 {
            w.publish(observed(cycle));
        }
        assert_eq!(latest.borrow().as_ref().unwrap().record.cycle, 4);
        assert!(matches!(
            frames.try_recv(),
            Err(broadcast::error::TryRecvError::Lagged(3))
        ));
        assert_eq!(frames.try_recv().unwrap().record.cycle, 3);
        assert_eq!(frames.try_recv().unwrap().record.cycle, 4);
    }
}
