//! Which frames' images are saved (`output.save`), with no I/O.
//!
//! With `save = "events"` a frame's image is saved when an event is
//! followed in it, or when it is the keyframe of its
//! `output.keyframe_interval_s`. An event is only confirmed a few frames
//! after its mover was first seen (the tracker wants two sightings and
//! some travel), so the frames not yet decided wait in a pre-roll of
//! [`PRE_ROLL_FRAMES`]; when an event is followed, the waiting frames
//! from its first sighting on are saved with it (those still waiting: an
//! event confirmed more than [`PRE_ROLL_FRAMES`] frames after its first
//! sighting, a mover that stood still before it walked, keeps the last
//! ones). Frames leave in the order they came, so `frames.jsonl` stays in
//! capture order.

use super::output::{SaveMode, Saved};
use std::collections::VecDeque;

/// Frames held back, undecided, with `save = "events"`: enough for the
/// tracker's confirmation (two sightings and 0.75 of the mover's size of
/// travel: 3 to 5 frames for the simulator's walkers), and bounded: at
/// 1280×720 each holds a 2.76 MB restored image, 22 MB in all (twice
/// that with `output.raw`, which keeps the captured frame too).
pub const PRE_ROLL_FRAMES: usize = 8;

/// What becomes of a frame's image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// Saved; `Some(why)` with `save = "events"`.
    Save(Option<Saved>),
    /// Not saved: only its log line is written.
    Skip,
}

/// The save decision over a stream of frames (`T`: whatever the caller
/// needs to write one).
#[derive(Debug)]
pub struct SaveDecider<T> {
    waiting: VecDeque<(f64, T, Option<Saved>)>,
    capacity: usize,
    last_keyframe: Option<f64>,
}

impl<T> SaveDecider<T> {
    pub fn new(capacity: usize) -> Self {
        SaveDecider {
            waiting: VecDeque::new(),
            capacity: capacity.max(1),
            last_keyframe: None,
        }
    }

    /// Frames waiting for their decision.
    pub fn waiting(&self) -> usize {
        self.waiting.len()
    }

    /// Takes the next frame, captured at `time` (seconds), in which the
    /// events starting at `followed` (their first sightings' times) were
    /// followed. Returns the frames decided now, in order, with their fate.
    pub fn offer(
        &mut self,
        mode: SaveMode,
        keyframe_interval_s: f64,
        time: f64,
        followed: &[f64],
        frame: T,
    ) -> Vec<(T, Fate)> {
        if mode == SaveMode::All {
            // A reload from "events" to "all": what waits goes first.
            let mut out = self.flush();
            out.push((frame, Fate::Save(None)));
            return out;
        }
        let keyframe = self
            .last_keyframe
            .is_none_or(|k| time - k >= keyframe_interval_s || time < k);
        if keyframe {
            self.last_keyframe = Some(time);
        }
        let mut why = keyframe.then_some(Saved::Keyframe);
        let earliest = followed.iter().copied().reduce(f64::min);
        let Some(start) = earliest else {
            self.waiting.push_back((time, frame, why));
            let over = self.waiting.len().saturating_sub(self.capacity);
            return self.waiting.drain(..over).map(decided).collect();
        };
        why = Some(Saved::Event);
        let mut out: Vec<(T, Fate)> = self
            .waiting
            .drain(..)
            .map(|(t, f, w)| {
                let w = if t >= start { Some(Saved::Event) } else { w };
                decided((t, f, w))
            })
            .collect();
        out.push((frame, Fate::Save(why)));
        out
    }

    /// Every waiting frame, with the fate it has so far (at the end of a
    /// run, or when the mode changes).
    pub fn flush(&mut self) -> Vec<(T, Fate)> {
        self.waiting.drain(..).map(decided).collect()
    }
}

fn decided<T>((_, frame, why): (f64, T, Option<Saved>)) -> (T, Fate) {
    match why {
        Some(why) => (frame, Fate::Save(Some(why))),
        None => (frame, Fate::Skip),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Offers frames `0..n` at `dt` seconds apart; `followed(i)` the
    /// events followed in frame `i`. Returns every frame's fate, by index.
    fn run(
        n: usize,
        dt: f64,
        interval: f64,
        capacity: usize,
        followed: impl Fn(usize) -> Vec<f64>,
    ) -> Vec<Fate> {
        let mut d = SaveDecider::new(capacity);
        let mut out = Vec::new();
        for i in 0..n {
            out.extend(d.offer(SaveMode::Events, interval, i as f64 * dt, &followed(i), i));
        }
        out.extend(d.flush());
        let order: Vec<usize> = out.iter().map(|(i, _)| *i).collect();
        assert_eq!(
            order,
            (0..n).collect::<Vec<_>>(),
            "frames left out of order"
        );
        out.into_iter().map(|(_, fate)| fate).collect()
    }

    fn saved(fates: &[Fate]) -> Vec<usize> {
        (0..fates.len())
            .filter(|&i| fates[i] != Fate::Skip)
            .collect()
    }

    #[test]
    fn without_events_only_keyframes_are_saved_as_spaced() {
        // 2 frames a second for a minute, a keyframe every 10 s.
        let fates = run(120, 0.5, 10.0, PRE_ROLL_FRAMES, |_| vec![]);
        assert_eq!(saved(&fates), vec![0, 20, 40, 60, 80, 100]);
        assert!(
            saved(&fates)
                .iter()
                .all(|&i| fates[i] == Fate::Save(Some(Saved::Keyframe)))
        );
    }

    #[test]
    fn an_event_is_saved_from_its_first_sighting() {
        // A mover first seen in frame 30 (t = 15 s), confirmed in frame 33,
        // followed to frame 40, then gone.
        let fates = run(60, 0.5, 1000.0, PRE_ROLL_FRAMES, |i| {
            if (33..=40).contains(&i) {
                vec![15.0]
            } else {
                vec![]
            }
        });
        let events: Vec<usize> = (0..60)
            .filter(|&i| fates[i] == Fate::Save(Some(Saved::Event)))
            .collect();
        assert_eq!(events, (30..=40).collect::<Vec<_>>());
        assert_eq!(fates[0], Fate::Save(Some(Saved::Keyframe)));
        assert_eq!(saved(&fates).len(), 1 + 11);
    }

    #[test]
    fn the_pre_roll_is_bounded() {
        // First seen 20 frames before it is confirmed: only the last
        // `capacity` of those are still there to save.
        let fates = run(
            40,
            0.5,
            1000.0,
            4,
            |i| if i == 30 { vec![5.0] } else { vec![] },
        );
        assert_eq!(saved(&fates), vec![0, 26, 27, 28, 29, 30]);
    }

    #[test]
    fn save_all_saves_every_frame_and_flushes_what_waits() {
        let mut d = SaveDecider::new(4);
        let mut out = d.offer(SaveMode::Events, 10.0, 0.0, &[], 0);
        out.extend(d.offer(SaveMode::Events, 10.0, 1.0, &[], 1));
        assert!(out.is_empty());
        out.extend(d.offer(SaveMode::All, 10.0, 2.0, &[], 2));
        assert_eq!(
            out,
            vec![
                (0, Fate::Save(Some(Saved::Keyframe))),
                (1, Fate::Skip),
                (2, Fate::Save(None))
            ]
        );
        assert_eq!(d.waiting(), 0);
    }

    proptest! {
        #[test]
        fn keyframes_are_never_closer_than_the_interval(
            gaps in proptest::collection::vec(0.01f64..3.0, 1..200),
            interval in 0.5f64..20.0,
        ) {
            let mut d = SaveDecider::new(PRE_ROLL_FRAMES);
            let mut t = 0.0;
            let mut out = Vec::new();
            for (i, gap) in gaps.iter().enumerate() {
                t += gap;
                out.extend(d.offer(SaveMode::Events, interval, t, &[], (i, t)));
            }
            out.extend(d.flush());
            prop_assert_eq!(out.len(), gaps.len());
            let keys: Vec<f64> = out
                .iter()
                .filter(|(_, f)| *f == Fate::Save(Some(Saved::Keyframe)))
                .map(|((_, t), _)| *t)
                .collect();
            prop_assert!(!keys.is_empty());
            for w in keys.windows(2) {
                prop_assert!(w[1] - w[0] >= interval - 1e-9);
                // ...and no longer than the interval plus one frame's gap.
                prop_assert!(w[1] - w[0] < interval + 3.0);
            }
        }
    }
}
