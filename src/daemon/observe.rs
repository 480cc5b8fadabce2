//! What the run shows to whoever watches it (the event tracker, the web
//! view): every frame the write stage wrote, as written, handed over
//! without waiting. A watcher that falls behind loses frames, never the
//! capture: the latest frame is a [`watch`] slot, the stream of frames a
//! bounded [`broadcast`] whose slow receivers skip ahead (`Lagged`).

use super::output::{FrameRecord, Saved};
use crate::events::{EventMessage, LensHealth};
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

/// The newest frame whose image was saved. With `output.save = "events"`
/// the latest frame shown may not be saved (yet: it may still be, from the
/// pre-roll, several frames later); this names the one on disk.
#[derive(Debug, Clone, PartialEq)]
pub struct SavedFrame {
    pub cycle: u64,
    pub sequence: u64,
    /// Relative to the output directory, as in `frames.jsonl`.
    pub file: String,
    /// Capture time, RFC 3339, as in `frames.jsonl`.
    pub time: String,
    /// Why it was saved (`None` with `save = "all"`).
    pub saved: Option<Saved>,
}

impl SavedFrame {
    /// The saved frame a written record names; `None` if its image was not
    /// saved.
    pub fn of(record: &FrameRecord) -> Option<SavedFrame> {
        Some(SavedFrame {
            cycle: record.cycle,
            sequence: record.sequence,
            file: record.file.clone()?,
            time: record.time.clone(),
            saved: record.saved,
        })
    }
}

/// The write stage's side of the watching: cheap to clone, never blocks.
#[derive(Debug, Clone)]
pub struct Watchers {
    latest: Arc<watch::Sender<Option<Arc<Observed>>>>,
    saved: Arc<watch::Sender<Option<SavedFrame>>>,
    frames: broadcast::Sender<Arc<Observed>>,
    /// What the events stage says: events as they begin, change and end,
    /// and the latest lens health.
    events: broadcast::Sender<Arc<EventMessage>>,
    lens: Arc<watch::Sender<Option<LensHealth>>>,
}

/// Events a slow watcher of [`Watchers::events`] may be behind before it
/// skips ahead (they are small).
const EVENT_BACKLOG: usize = 64;

impl Watchers {
    /// `backlog`: frames a slow watcher of [`frames`](Self::frames) may be
    /// behind before it skips ahead (each holds a frame's images).
    pub fn new(backlog: usize) -> Self {
        Watchers {
            latest: Arc::new(watch::Sender::new(None)),
            saved: Arc::new(watch::Sender::new(None)),
            frames: broadcast::Sender::new(backlog.max(1)),
            events: broadcast::Sender::new(EVENT_BACKLOG),
            lens: Arc::new(watch::Sender::new(None)),
        }
    }

    /// Whether anyone watches: if not, the write stage skips the copies.
    pub fn watching(&self) -> bool {
        self.latest.receiver_count() > 0 || self.frames.receiver_count() > 0
    }

    /// Hands a written frame to every watcher.
    pub fn publish(&self, frame: Observed) {
        self.publish_arc(Arc::new(frame));
    }

    /// [`publish`](Self::publish), for a frame shared with others.
    pub fn publish_arc(&self, frame: Arc<Observed>) {
        self.latest.send_replace(Some(frame.clone()));
        // An error only says that nobody subscribes to the stream.
        let _ = self.frames.send(frame);
    }

    /// The latest written frame (`None` before the first).
    pub fn latest(&self) -> watch::Receiver<Option<Arc<Observed>>> {
        self.latest.subscribe()
    }

    /// Says that `frame`'s image is now on disk (at once, or later from
    /// the pre-roll).
    pub fn publish_saved(&self, frame: SavedFrame) {
        self.saved.send_replace(Some(frame));
    }

    /// The newest frame whose image was saved (`None` before the first).
    pub fn newest_saved(&self) -> Option<SavedFrame> {
        self.saved.borrow().clone()
    }

    /// Every written frame from now on, in order; a receiver that falls
    /// more than the backlog behind gets `Lagged(n)` and skips ahead.
    pub fn frames(&self) -> broadcast::Receiver<Arc<Observed>> {
        self.frames.subscribe()
    }

    /// Hands an event's news to every watcher of [`events`](Self::events).
    pub fn publish_event(&self, message: EventMessage) {
        // An error only says that nobody subscribes.
        let _ = self.events.send(Arc::new(message));
    }

    /// Every event message from now on, in order; a receiver that falls
    /// behind gets `Lagged(n)` and skips ahead.
    pub fn events(&self) -> broadcast::Receiver<Arc<EventMessage>> {
        self.events.subscribe()
    }

    /// Replaces the lens health watchers see.
    pub fn publish_lens(&self, health: LensHealth) {
        self.lens.send_replace(Some(health));
    }

    /// The latest lens health (`None` before the first judged frame).
    pub fn lens(&self) -> watch::Receiver<Option<LensHealth>> {
        self.lens.subscribe()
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

    #[test]
    fn events_and_lens_reach_their_watchers_without_waiting() {
        use crate::events::EventKind;
        let w = Watchers::new(2);
        // Nobody listens: publishing neither blocks nor fails.
        let event = crate::events::test_event("1.000-0", 2);
        let message = EventMessage {
            kind: EventKind::New,
            before: None,
            after: event,
        };
        w.publish_event(message.clone());
        let mut events = w.events();
        let lens = w.lens();
        assert!(lens.borrow().is_none());
        w.publish_event(message.clone());
        assert_eq!(*events.try_recv().unwrap(), message);
        let json = serde_json::to_value(&message).unwrap();
        assert_eq!(json["type"], "new");
        assert_eq!(json["after"]["box"], serde_json::json!([1, 2, 3, 4]));
        w.publish_lens(LensHealth {
            camera: "cam".into(),
            time: 2.0,
            coverage: 0.1,
            drops: 3,
            mud: 1,
            needs_cleaning: false,
            since: 2.0,
            source: "mask".into(),
        });
        assert_eq!(lens.borrow().as_ref().unwrap().drops, 3);
    }
}
