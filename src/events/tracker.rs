//! Movers tracked across frames into events.
//!
//! A frame's boxes are in its own pixels, and the camera pans between
//! frames: a pan of θ from home moves the scene by about f·tan θ pixels
//! horizontally (a point at reference x shows at x + f·tan θ in the
//! rotated frame, see [`crate::pipeline::geometry::pan_eq56`]). So every
//! box is first taken back to home pixels ("world" boxes), then matched to
//! the tracks by overlap, the boxes grown by a margin because a mover walks
//! between frames and the track predicted on by its velocity.

use super::{Event, EventKind, EventMessage, LABEL, Snapshot};

/// How movers become events.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerSettings {
    /// Image distance f, pixels (the camera model's).
    pub focal_px: f64,
    /// An event ends once unseen this long, seconds.
    pub end_after_s: f64,
    /// Frames a mover must be seen in before it is an event: a blob seen
    /// once (a drop the restorer misjudged) is not.
    pub confirm_frames: u32,
    /// Boxes are grown by this fraction of their size on each side before
    /// their overlap is measured.
    pub grow: f64,
    /// Intersection over union (of the grown boxes) that matches a box to
    /// a track.
    pub min_overlap: f64,
    /// An update is sent once the centre moved this far since the last
    /// report, as a fraction of the box's larger side...
    pub update_move: f64,
    /// ...or its area changed by this factor.
    pub update_area: f64,
    /// Movers of fewer pixels are ignored.
    pub min_pixels: u32,
    /// A mover becomes an event once it travelled this far from where it
    /// was first seen, as a fraction of its box's larger side: what the
    /// restorer misjudges as moving (a flickering drop edge) stays put.
    pub min_travel: f64,
}

impl Default for TrackerSettings {
    fn default() -> Self {
        TrackerSettings {
            focal_px: 560.0,
            end_after_s: 10.0,
            confirm_frames: 2,
            grow: 0.5,
            min_overlap: 0.05,
            update_move: 0.5,
            update_area: 1.5,
            min_pixels: 16,
            min_travel: 0.75,
        }
    }
}

/// A written frame, as the tracker needs it.
#[derive(Debug, Clone, Copy)]
pub struct FrameMovers<'a> {
    /// Unix seconds.
    pub time: f64,
    pub cycle: u64,
    /// The frame's file, relative to the output directory.
    pub file: &'a str,
    pub width: u32,
    pub height: u32,
    /// The frame's pan from home, degrees (positive: left).
    pub pan_deg: f64,
    /// The movers' `[x, y, w, h]` boxes and pixel counts, in its pixels.
    pub movers: &'a [([u32; 4], u32)],
    pub lens_coverage: Option<f64>,
}

/// A frame's pan from home: the commanded position's, scaled by what the
/// images said the pair's pan was (the pan unit may miss its angle).
pub fn frame_pan_deg(
    position_deg: Option<f64>,
    home_deg: f64,
    commanded_pan_deg: Option<f64>,
    estimated_pan_deg: Option<f64>,
) -> f64 {
    let from_home = position_deg.map_or(0.0, |p| p - home_deg);
    match (commanded_pan_deg, estimated_pan_deg) {
        (Some(c), Some(e)) if c.abs() > 1e-6 && e.is_finite() && (e / c) > 0.0 => {
            from_home * (e / c)
        }
        _ => from_home,
    }
}

/// How far a frame's pixels are shifted from home pixels: `f·tan θ`.
pub fn pan_shift_px(focal_px: f64, pan_deg: f64) -> f64 {
    focal_px * pan_deg.to_radians().tan()
}

/// A box in floating pixels: `x0, y0, x1, y1`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl Rect {
    /// From `[x, y, w, h]`.
    pub fn from_xywh(b: [u32; 4]) -> Rect {
        Rect {
            x0: b[0] as f64,
            y0: b[1] as f64,
            x1: b[0] as f64 + b[2] as f64,
            y1: b[1] as f64 + b[3] as f64,
        }
    }

    pub fn shifted(self, dx: f64, dy: f64) -> Rect {
        Rect {
            x0: self.x0 + dx,
            y0: self.y0 + dy,
            x1: self.x1 + dx,
            y1: self.y1 + dy,
        }
    }

    /// Grown by `fraction` of its width and height on each side.
    pub fn grown(self, fraction: f64) -> Rect {
        let (gx, gy) = (self.width() * fraction, self.height() * fraction);
        Rect {
            x0: self.x0 - gx,
            y0: self.y0 - gy,
            x1: self.x1 + gx,
            y1: self.y1 + gy,
        }
    }

    pub fn width(&self) -> f64 {
        (self.x1 - self.x0).max(0.0)
    }

    pub fn height(&self) -> f64 {
        (self.y1 - self.y0).max(0.0)
    }

    pub fn area(&self) -> f64 {
        self.width() * self.height()
    }

    pub fn centre(&self) -> (f64, f64) {
        ((self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0)
    }

    /// Intersection over union; 0 for two empty boxes.
    pub fn iou(&self, other: &Rect) -> f64 {
        let w = (self.x1.min(other.x1) - self.x0.max(other.x0)).max(0.0);
        let h = (self.y1.min(other.y1) - self.y0.max(other.y0)).max(0.0);
        let inter = w * h;
        let union = self.area() + other.area() - inter;
        if union <= 0.0 { 0.0 } else { inter / union }
    }
}

/// How good a view of a mover a box is: its share of the frame, weighed
/// down the further its centre is from the frame's (1 at the centre, 0 in
/// a corner). Larger and more central is better.
pub fn snapshot_score(b: [u32; 4], width: u32, height: u32) -> f64 {
    let r = Rect::from_xywh(b);
    let (w, h) = (width.max(1) as f64, height.max(1) as f64);
    let (cx, cy) = r.centre();
    let d = ((cx - w / 2.0).powi(2) + (cy - h / 2.0).powi(2)).sqrt();
    let half_diagonal = (w * w + h * h).sqrt() / 2.0;
    let centrality = (1.0 - d / half_diagonal).clamp(0.0, 1.0);
    r.area() / (w * h) * centrality
}

/// `[x, y, w, h]` to Frigate's `[x1, y1, x2, y2]`.
pub fn corners(b: [u32; 4]) -> [u32; 4] {
    [
        b[0],
        b[1],
        b[0].saturating_add(b[2]),
        b[1].saturating_add(b[3]),
    ]
}

/// Where an event's snapshot files go, relative to the output directory.
pub fn snapshot_paths(id: &str) -> (String, String) {
    (
        format!("{SNAPSHOT_DIR}/{id}-crop.jpg"),
        format!("{SNAPSHOT_DIR}/{id}-frame.jpg"),
    )
}

/// The snapshots' directory under the output directory.
pub const SNAPSHOT_DIR: &str = "events";

/// A snapshot to write: the event's best view improved in this frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SnapshotWanted {
    pub event_id: String,
    /// `[x, y, w, h]` in the frame's pixels.
    pub bbox: [u32; 4],
    pub snapshot: Snapshot,
}

/// What one frame changed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Step {
    /// In order: ends, then news and updates.
    pub messages: Vec<EventMessage>,
    /// Snapshots to write before the messages go out.
    pub snapshots: Vec<SnapshotWanted>,
    /// The start times (Unix seconds) of the events followed in this
    /// frame: confirmed, and seen in it. With `output.save = "events"`
    /// these are the frames saved, from each event's start on.
    pub followed: Vec<f64>,
}

#[derive(Debug, Clone)]
struct Track {
    /// Where it was first seen, world pixels.
    origin: (f64, f64),
    /// Its largest box side so far.
    largest_side: f64,
    world: Rect,
    /// World pixels per second.
    velocity: (f64, f64),
    last_seen: f64,
    seen: u32,
    /// The world box and the event at the last report (`None` until the
    /// track is confirmed).
    reported: Option<(Rect, Event)>,
    /// The event as it stands.
    event: Event,
    best_score: f64,
}

/// Associates movers across frames into events.
#[derive(Debug, Clone)]
pub struct Tracker {
    settings: TrackerSettings,
    camera: String,
    tracks: Vec<Track>,
    next_serial: u64,
}

impl Tracker {
    pub fn new(camera: &str, settings: TrackerSettings) -> Self {
        Tracker {
            settings,
            camera: camera.to_string(),
            tracks: Vec::new(),
            next_serial: 0,
        }
    }

    /// Tracks under way (confirmed or not).
    pub fn active(&self) -> usize {
        self.tracks.len()
    }

    /// Takes one frame's movers; says which events began, changed or ended.
    pub fn step(&mut self, frame: FrameMovers<'_>) -> Step {
        let s = self.settings;
        let mut step = Step::default();
        // Ends first: an event unseen for long enough is over, whatever
        // this frame shows.
        step.messages.extend(self.end_unseen(frame.time));

        let shift = pan_shift_px(s.focal_px, frame.pan_deg);
        let boxes: Vec<([u32; 4], Rect)> = frame
            .movers
            .iter()
            .filter(|(b, pixels)| *pixels >= s.min_pixels && b[2] > 0 && b[3] > 0)
            .map(|(b, _)| (*b, Rect::from_xywh(*b).shifted(-shift, 0.0)))
            .collect();

        // Every (track, box) pair that overlaps enough, best first; greedy.
        let mut pairs = Vec::new();
        for (t, track) in self.tracks.iter().enumerate() {
            let dt = (frame.time - track.last_seen).max(0.0);
            let predicted = track
                .world
                .shifted(track.velocity.0 * dt, track.velocity.1 * dt)
                .grown(s.grow);
            for (b, (_, world)) in boxes.iter().enumerate() {
                let iou = predicted.iou(&world.grown(s.grow));
                if iou >= s.min_overlap {
                    pairs.push((iou, t, b));
                }
            }
        }
        pairs.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut track_taken = vec![false; self.tracks.len()];
        let mut box_taken = vec![false; boxes.len()];
        for (_, t, b) in pairs {
            if track_taken[t] || box_taken[b] {
                continue;
            }
            track_taken[t] = true;
            box_taken[b] = true;
            let (pixels, world) = boxes[b];
            if let Some(m) = self.see(t, pixels, world, &frame, &mut step.snapshots) {
                step.messages.push(m);
            }
            self.note_followed(t, &mut step.followed);
        }
        for (b, (pixels, world)) in boxes.iter().enumerate() {
            if box_taken[b] {
                continue;
            }
            self.start(*pixels, *world, &frame);
            let t = self.tracks.len() - 1;
            if let Some(m) = self.confirm_or_update(t, &frame, &mut step.snapshots) {
                step.messages.push(m);
            }
            self.note_followed(t, &mut step.followed);
        }
        step
    }

    fn note_followed(&self, t: usize, followed: &mut Vec<f64>) {
        let track = &self.tracks[t];
        if track.reported.is_some() {
            followed.push(track.event.start_time);
        }
    }

    /// Ends every event (at shutdown).
    pub fn finish(&mut self) -> Vec<EventMessage> {
        self.end_unseen(f64::INFINITY)
    }

    /// A snapshot that could not be written: the event has none from it.
    pub fn snapshot_failed(&mut self, event_id: &str) {
        if let Some(track) = self.tracks.iter_mut().find(|t| t.event.id == event_id) {
            track.event.snapshot = None;
            track.event.has_snapshot = false;
            track.best_score = 0.0;
        }
    }

    /// Events reported and not ended.
    pub fn reported(&self) -> usize {
        self.tracks.iter().filter(|t| t.reported.is_some()).count()
    }

    /// Ends the events unseen for `end_after_s` at `now` (Unix seconds),
    /// for when no frame comes.
    pub fn expire(&mut self, now: f64) -> Vec<EventMessage> {
        self.end_unseen(now)
    }

    fn end_unseen(&mut self, now: f64) -> Vec<EventMessage> {
        let end_after = self.settings.end_after_s;
        let mut ended = Vec::new();
        self.tracks.retain(|track| {
            if now - track.last_seen <= end_after {
                return true;
            }
            // A track never confirmed was never an event.
            if let Some((_, before)) = &track.reported {
                let before = before.clone();
                let mut after = track.event.clone();
                after.end_time = Some(track.last_seen);
                ended.push(EventMessage {
                    kind: EventKind::End,
                    before: Some(before),
                    after,
                });
            }
            false
        });
        ended
    }

    fn start(&mut self, pixels: [u32; 4], world: Rect, frame: &FrameMovers<'_>) {
        let serial = self.next_serial;
        self.next_serial += 1;
        let id = format!("{:.3}-{serial}", frame.time);
        let event = Event {
            id,
            camera: self.camera.clone(),
            label: LABEL.to_string(),
            bbox: corners(pixels),
            area: pixels[2] as u64 * pixels[3] as u64,
            start_time: frame.time,
            end_time: None,
            frame_time: frame.time,
            cycle: frame.cycle,
            frame_file: frame.file.to_string(),
            frames: 1,
            has_snapshot: false,
            snapshot: None,
            lens_coverage: frame.lens_coverage,
        };
        self.tracks.push(Track {
            origin: world.centre(),
            largest_side: world.width().max(world.height()),
            world,
            velocity: (0.0, 0.0),
            last_seen: frame.time,
            seen: 1,
            reported: None,
            event,
            best_score: 0.0,
        });
    }

    /// Track `t` seen again at `world` (`pixels` in the frame).
    fn see(
        &mut self,
        t: usize,
        pixels: [u32; 4],
        world: Rect,
        frame: &FrameMovers<'_>,
        snapshots: &mut Vec<SnapshotWanted>,
    ) -> Option<EventMessage> {
        let track = &mut self.tracks[t];
        let dt = frame.time - track.last_seen;
        if dt > 1e-6 {
            let (c0, c1) = (track.world.centre(), world.centre());
            let v = ((c1.0 - c0.0) / dt, (c1.1 - c0.1) / dt);
            // Smoothed: one box that grew on one side is not a sprint.
            track.velocity = if track.seen == 1 {
                v
            } else {
                (
                    0.5 * track.velocity.0 + 0.5 * v.0,
                    0.5 * track.velocity.1 + 0.5 * v.1,
                )
            };
        }
        track.world = world;
        track.largest_side = track.largest_side.max(world.width().max(world.height()));
        track.last_seen = frame.time;
        track.seen += 1;
        track.event.bbox = corners(pixels);
        track.event.area = pixels[2] as u64 * pixels[3] as u64;
        track.event.frame_time = frame.time;
        track.event.cycle = frame.cycle;
        track.event.frame_file = frame.file.to_string();
        track.event.frames = track.seen;
        track.event.lens_coverage = frame.lens_coverage;
        self.confirm_or_update(t, frame, snapshots)
    }

    /// After track `t` took this frame's box: its snapshot, and the message
    /// it is worth (new once confirmed, update once changed enough).
    fn confirm_or_update(
        &mut self,
        t: usize,
        frame: &FrameMovers<'_>,
        snapshots: &mut Vec<SnapshotWanted>,
    ) -> Option<EventMessage> {
        let s = self.settings;
        let track = &mut self.tracks[t];
        let [x1, y1, x2, y2] = track.event.bbox;
        let pixels = [x1, y1, x2 - x1, y2 - y1];
        let score = snapshot_score(pixels, frame.width, frame.height);
        let (c, o) = (track.world.centre(), track.origin);
        let travelled = ((c.0 - o.0).powi(2) + (c.1 - o.1).powi(2)).sqrt();
        let confirmed = track.reported.is_some()
            || (track.seen >= s.confirm_frames.max(1)
                && travelled >= s.min_travel * track.largest_side);
        if confirmed && score > track.best_score {
            track.best_score = score;
            let (crop, whole) = snapshot_paths(&track.event.id);
            let snapshot = Snapshot {
                crop,
                frame: whole,
                frame_time: frame.time,
                bbox: track.event.bbox,
                score,
            };
            track.event.snapshot = Some(snapshot.clone());
            track.event.has_snapshot = true;
            snapshots.push(SnapshotWanted {
                event_id: track.event.id.clone(),
                bbox: pixels,
                snapshot,
            });
        }
        let Some((reported_world, _)) = &track.reported else {
            if !confirmed {
                return None;
            }
            track.reported = Some((track.world, track.event.clone()));
            return Some(EventMessage {
                kind: EventKind::New,
                before: None,
                after: track.event.clone(),
            });
        };
        if !changed_enough(reported_world, &track.world, &s) {
            return None;
        }
        let after = track.event.clone();
        let (_, before) = track
            .reported
            .replace((track.world, after.clone()))
            .expect("reported above");
        Some(EventMessage {
            kind: EventKind::Update,
            before: Some(before),
            after,
        })
    }
}

/// Whether a box moved or changed size enough since it was last reported.
pub fn changed_enough(reported: &Rect, now: &Rect, s: &TrackerSettings) -> bool {
    let (a, b) = (reported.centre(), now.centre());
    let moved = ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
    let side = reported.width().max(reported.height()).max(1.0);
    let ratio = (now.area().max(1.0) / reported.area().max(1.0)).max(1e-9);
    moved >= s.update_move * side || ratio >= s.update_area || 1.0 / ratio >= s.update_area
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const F: f64 = 560.0;

    fn settings() -> TrackerSettings {
        TrackerSettings {
            focal_px: F,
            end_after_s: 3.0,
            ..TrackerSettings::default()
        }
    }

    /// A frame showing `boxes` (home pixels) from pan `pan_deg`.
    fn frame(time: f64, pan_deg: f64, movers: &[([u32; 4], u32)]) -> FrameMovers<'_> {
        FrameMovers {
            time,
            cycle: time as u64,
            file: "f.png",
            width: 640,
            height: 480,
            pan_deg,
            movers,
            lens_coverage: Some(0.01),
        }
    }

    /// `[x, y, w, h]` of a home-pixel box seen from `pan_deg`.
    fn seen_from(home: [f64; 4], pan_deg: f64) -> [u32; 4] {
        let x = home[0] + pan_shift_px(F, pan_deg);
        [
            x.round() as u32,
            home[1] as u32,
            home[2] as u32,
            home[3] as u32,
        ]
    }

    fn kinds(messages: &[EventMessage]) -> Vec<EventKind> {
        messages.iter().map(|m| m.kind).collect()
    }

    #[test]
    fn the_pan_shift_is_f_tan_theta() {
        assert!((pan_shift_px(F, 5.0) - F * 5f64.to_radians().tan()).abs() < 1e-9);
        assert!(pan_shift_px(F, 5.0) > 48.0 && pan_shift_px(F, 5.0) < 49.5);
        assert_eq!(pan_shift_px(F, 0.0), 0.0);
        assert!(pan_shift_px(F, -5.0) < 0.0);
    }

    #[test]
    fn the_frame_pan_follows_the_estimate() {
        // Commanded 5, the images say 4: a frame at +5 is really at +4.
        assert!((frame_pan_deg(Some(5.0), 0.0, Some(5.0), Some(4.0)) - 4.0).abs() < 1e-12);
        assert_eq!(frame_pan_deg(Some(0.0), 0.0, Some(5.0), Some(4.0)), 0.0);
        assert_eq!(frame_pan_deg(Some(7.0), 2.0, None, None), 5.0);
        // An estimate of the other sign is not believed.
        assert_eq!(frame_pan_deg(Some(5.0), 0.0, Some(5.0), Some(-4.0)), 5.0);
        assert_eq!(frame_pan_deg(None, 0.0, Some(5.0), Some(5.0)), 0.0);
    }

    #[test]
    fn a_slow_mover_seen_across_pans_is_one_event() {
        // A 20-px-wide person walking 12 px a frame: the 49-px pan shift
        // moves the box right off itself, so without compensation every
        // pan would start a new event.
        let mut t = Tracker::new("cam", settings());
        let mut all = Vec::new();
        for i in 0..10 {
            let pan = if i % 2 == 0 { 0.0 } else { 5.0 };
            let home = [300.0 + 12.0 * i as f64, 200.0, 20.0, 60.0];
            let movers = [(seen_from(home, pan), 1000)];
            all.extend(t.step(frame(i as f64 * 0.5, pan, &movers)).messages);
        }
        assert_eq!(all.first().map(|m| m.kind), Some(EventKind::New));
        assert_eq!(all.iter().filter(|m| m.kind == EventKind::New).count(), 1);
        assert_eq!(t.active(), 1);
        let end = t.step(frame(10.0, 0.0, &[])).messages;
        assert_eq!(kinds(&end), vec![EventKind::End]);
        assert_eq!(end[0].after.id, all[0].after.id);
        assert_eq!(end[0].after.end_time, Some(4.5));
        assert_eq!(end[0].after.frames, 10);
    }

    #[test]
    fn a_blob_that_flickers_in_place_is_no_event() {
        // Seen in every frame, but jittering about one place.
        let mut t = Tracker::new("cam", settings());
        let mut all = Vec::new();
        for i in 0..30 {
            let x = if i % 2 == 0 { 436 } else { 452 };
            all.extend(
                t.step(frame(i as f64 * 0.3, 0.0, &[([x, 314, 24, 84], 1200)]))
                    .messages,
            );
        }
        assert!(all.is_empty(), "{all:?}");
        assert_eq!(t.active(), 1);
    }

    #[test]
    fn without_compensation_the_same_mover_would_split() {
        // The check above would be vacuous if the boxes overlapped anyway.
        let home = [300.0, 200.0, 20.0, 60.0];
        let a = Rect::from_xywh(seen_from(home, 0.0)).grown(0.5);
        let b = Rect::from_xywh(seen_from(home, 5.0)).grown(0.5);
        assert!(a.iou(&b) < settings().min_overlap);
    }

    #[test]
    fn a_walker_gives_new_then_updates_then_end() {
        let mut t = Tracker::new("cam", settings());
        let mut all = Vec::new();
        // 60 px/s, a frame every half second, alternating pans.
        for i in 0..20 {
            let time = i as f64 * 0.5;
            let pan = if i % 2 == 0 { 0.0 } else { 5.0 };
            let home = [100.0 + 60.0 * time, 200.0, 24.0, 70.0];
            let movers = [(seen_from(home, pan), 1200)];
            all.extend(t.step(frame(time, pan, &movers)).messages);
        }
        all.extend(t.step(frame(20.0, 0.0, &[])).messages);
        let k = kinds(&all);
        assert_eq!(k.first(), Some(&EventKind::New));
        assert_eq!(k.last(), Some(&EventKind::End));
        assert!(k.iter().filter(|&&k| k == EventKind::Update).count() >= 3);
        assert_eq!(k.iter().filter(|&&k| k == EventKind::New).count(), 1);
        let id = &all[0].after.id;
        assert!(all.iter().all(|m| &m.after.id == id));
        // An update's `before` is the event as last reported.
        for pair in all.windows(2) {
            if pair[1].kind == EventKind::Update {
                assert_eq!(pair[1].before.as_ref(), Some(&pair[0].after));
            }
        }
    }

    #[test]
    fn a_followed_event_names_its_start_in_every_frame_it_is_seen_in() {
        let mut t = Tracker::new("cam", settings());
        let mut followed = Vec::new();
        for i in 0..6u32 {
            let movers = [([50 + 20 * i, 100, 20, 50], 800)];
            followed.push(t.step(frame(1.0 + i as f64, 0.0, &movers)).followed);
        }
        // Unconfirmed until it travelled 0.75 of its 50-px side (two
        // steps of 20 px), then followed, named by its first sighting's
        // time: the two frames before are the pre-roll to save.
        assert!(followed[..2].iter().all(Vec::is_empty), "{followed:?}");
        assert!(
            followed[2..].iter().all(|f| f == &vec![1.0]),
            "{followed:?}"
        );
        // Unseen: not followed, though the event is not over yet.
        assert!(t.step(frame(7.0, 0.0, &[])).followed.is_empty());
        assert_eq!(t.reported(), 1);
    }

    #[test]
    fn a_blob_seen_once_is_no_event() {
        let mut t = Tracker::new("cam", settings());
        let mut all = t.step(frame(0.0, 0.0, &[([50, 50, 10, 10], 80)])).messages;
        all.extend(t.step(frame(1.0, 5.0, &[([400, 300, 12, 9], 80)])).messages);
        all.extend(t.step(frame(10.0, 0.0, &[])).messages);
        assert!(all.is_empty(), "{all:?}");
        assert_eq!(t.active(), 0);
    }

    #[test]
    fn tiny_movers_are_ignored() {
        let mut t = Tracker::new("cam", settings());
        for i in 0..5 {
            let step = t.step(frame(i as f64, 0.0, &[([50, 50, 3, 3], 9)]));
            assert!(step.messages.is_empty());
        }
        assert_eq!(t.active(), 0);
    }

    #[test]
    fn two_movers_apart_are_two_events() {
        let mut t = Tracker::new("cam", settings());
        let mut all = Vec::new();
        for i in 0..5 {
            let movers = [
                ([50 + 20 * i, 100, 20, 50], 800),
                ([500 - 20 * i, 100, 20, 50], 800),
            ];
            all.extend(t.step(frame(i as f64, 0.0, &movers)).messages);
        }
        assert_eq!(kinds(&all[..2]), vec![EventKind::New, EventKind::New]);
        assert_ne!(all[0].after.id, all[1].after.id);
        assert!(all[2..].iter().all(|m| m.kind == EventKind::Update));
    }

    #[test]
    fn the_snapshot_is_the_largest_most_central_view() {
        let edge = snapshot_score([0, 0, 40, 80], 640, 480);
        let centre = snapshot_score([300, 200, 40, 80], 640, 480);
        let small = snapshot_score([310, 230, 10, 20], 640, 480);
        assert!(centre > edge && centre > small);
        // Walking from the left edge across the middle to the right edge.
        let mut t = Tracker::new("cam", settings());
        let mut wanted = Vec::new();
        for i in 0..20u32 {
            let b = [20 + 30 * i, 200, 40, 80];
            wanted.extend(t.step(frame(i as f64 * 0.2, 0.0, &[(b, 3200)])).snapshots);
        }
        let best = wanted.last().unwrap();
        // Centre x 310 is the nearest of the path to the frame's 320.
        assert_eq!(best.bbox, [290, 200, 40, 80]);
        assert_eq!(best.snapshot.crop, snapshot_paths(&best.event_id).0);
        assert!(
            wanted
                .windows(2)
                .all(|w| w[1].snapshot.score > w[0].snapshot.score)
        );
    }

    #[test]
    fn finish_ends_every_event() {
        let mut t = Tracker::new("cam", settings());
        for i in 0..5 {
            t.step(frame(i as f64, 0.0, &[([50 + 20 * i, 100, 20, 50], 800)]));
        }
        assert_eq!(t.reported(), 1);
        let end = t.finish();
        assert_eq!(kinds(&end), vec![EventKind::End]);
        assert_eq!(t.active(), 0);
    }

    proptest! {
        #[test]
        fn iou_is_symmetric_and_bounded(
            a in (0u32..500, 0u32..500, 1u32..200, 1u32..200),
            b in (0u32..500, 0u32..500, 1u32..200, 1u32..200),
        ) {
            let ra = Rect::from_xywh([a.0, a.1, a.2, a.3]);
            let rb = Rect::from_xywh([b.0, b.1, b.2, b.3]);
            let (x, y) = (ra.iou(&rb), rb.iou(&ra));
            prop_assert!((x - y).abs() < 1e-12);
            prop_assert!((0.0..=1.0).contains(&x));
            prop_assert!((ra.iou(&ra) - 1.0).abs() < 1e-12);
        }

        #[test]
        fn one_walker_at_any_speed_and_pan_is_one_event(
            // 6 to 20 px a frame either way, staying in the frame.
            speed_px in 6.0f64..20.0,
            leftward in proptest::bool::ANY,
            pan_deg in -8.0f64..8.0,
            x0 in 230.0f64..380.0,
            interval in 0.2f64..0.6,
        ) {
            let mut t = Tracker::new("cam", settings());
            let mut all = Vec::new();
            for i in 0..12 {
                let time = i as f64 * interval;
                let pan = if i % 2 == 0 { 0.0 } else { pan_deg };
                let step_px = if leftward { -speed_px } else { speed_px };
                let home = [x0 + step_px * i as f64, 200.0, 24.0, 70.0];
                let movers = [(seen_from(home, pan), 1200)];
                all.extend(t.step(frame(time, pan, &movers)).messages);
            }
            all.extend(t.finish());
            let news = all.iter().filter(|m| m.kind == EventKind::New).count();
            let ends = all.iter().filter(|m| m.kind == EventKind::End).count();
            prop_assert_eq!(news, 1);
            prop_assert_eq!(ends, 1);
        }
    }
}
