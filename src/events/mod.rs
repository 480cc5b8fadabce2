//! Events for the people who watch (issue 15), with no I/O: movers tracked
//! across frames into events ([`tracker`]), each event's best snapshot, and
//! the lens health ([`lens`]). The daemon's events stage feeds them the
//! written frames and writes, publishes and hooks what they say.
//!
//! The shapes follow Frigate's MQTT events (`type` new / update / end,
//! `before` / `after`, `box` as `[x1, y1, x2, y2]`, times as Unix seconds)
//! so that the tools people already run read them as they are.

pub mod lens;
pub mod tracker;

use serde::{Deserialize, Serialize};

/// The label of every event: wiperd sees that something moves, not what.
pub const LABEL: &str = "moving";

/// One tracked mover, from its first frame to its last.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// Unique for the output directory: `<start time>-<n>`.
    pub id: String,
    pub camera: String,
    /// Always [`LABEL`].
    pub label: String,
    /// `[x1, y1, x2, y2]` (exclusive ends) in the pixels of the latest frame
    /// it was seen in (`frame_file`).
    #[serde(rename = "box")]
    pub bbox: [u32; 4],
    /// Pixels of the box.
    pub area: u64,
    /// Unix seconds of the first frame it was seen in.
    pub start_time: f64,
    /// Unix seconds of the last frame it was seen in, once ended.
    pub end_time: Option<f64>,
    /// Unix seconds of the latest frame it was seen in.
    pub frame_time: f64,
    /// That frame's cycle, and its file relative to the output directory.
    pub cycle: u64,
    pub frame_file: String,
    /// Frames it was seen in.
    pub frames: u32,
    /// Whether [`snapshot`](Self::snapshot) is there (Frigate's key).
    pub has_snapshot: bool,
    pub snapshot: Option<Snapshot>,
    /// Fraction of the view covered by glass noise when last seen.
    pub lens_coverage: Option<f64>,
}

/// The best view of an event so far: the largest, most central box.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    /// JPEG of the box (with a margin), relative to the output directory.
    pub crop: String,
    /// JPEG of the whole restored frame, relative to the output directory.
    pub frame: String,
    /// Unix seconds of the frame.
    pub frame_time: f64,
    /// `[x1, y1, x2, y2]` in that frame.
    #[serde(rename = "box")]
    pub bbox: [u32; 4],
    /// The score that made it the best ([`tracker::snapshot_score`]).
    pub score: f64,
}

/// What happened to an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EventKind {
    /// First seen.
    New,
    /// Moved, or its box changed, enough to say so.
    Update,
    /// Unseen for `events.end_after_s`.
    End,
}

impl EventKind {
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::New => "new",
            EventKind::Update => "update",
            EventKind::End => "end",
        }
    }
}

/// One line of `events.jsonl` and one message on `<prefix>/<camera>/events`:
/// Frigate's `{"type", "before", "after"}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventMessage {
    #[serde(rename = "type")]
    pub kind: EventKind,
    /// The event as last reported (`None` for `new`).
    pub before: Option<Event>,
    pub after: Event,
}

/// The state of the glass in front of one camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LensHealth {
    pub camera: String,
    /// Unix seconds of the frame it was judged on.
    pub time: f64,
    /// Fraction of the view covered by glass noise in that frame.
    pub coverage: f64,
    /// Blobs of glass noise in it, small (drops) and large (mud).
    pub drops: u32,
    pub mud: u32,
    /// On once the coverage stayed above `lens.dirty_fraction` for
    /// `lens.dirty_after_s`; off once it stayed below a lower mark as long.
    pub needs_cleaning: bool,
    /// Unix seconds since which `needs_cleaning` has had its value.
    pub since: f64,
    /// Where the coverage came from: `"mask"` (the frame's noise mask) or
    /// `"noise_fraction"` (only the record's fraction).
    pub source: String,
}

/// An event with every field set, for tests elsewhere in the crate.
#[cfg(test)]
pub(crate) fn test_event(id: &str, frames: u32) -> Event {
    Event {
        id: id.into(),
        camera: "cam".into(),
        label: LABEL.into(),
        bbox: [1, 2, 3, 4],
        area: 4,
        start_time: 1.0,
        end_time: None,
        frame_time: 1.0,
        cycle: 1,
        frame_file: "f".into(),
        frames,
        has_snapshot: false,
        snapshot: None,
        lens_coverage: None,
    }
}
