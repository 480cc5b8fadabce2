//! What the page plots and shows besides the frame: lens coverage over the
//! last day, one point a minute (bounded: at most a day of minutes), and
//! the frame rate over the last few frames. Pure: the caller gives times.

use std::collections::VecDeque;
use std::time::Duration;

/// Seconds between two points of the coverage history.
pub const STEP_S: u64 = 60;
/// How far back the history goes, seconds.
pub const SPAN_S: u64 = 24 * 3600;

/// Lens coverage (fraction of the glass covered) over time.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CoverageHistory {
    /// `(unix seconds at the start of its minute, coverage)`, oldest first.
    points: VecDeque<(u64, f64)>,
}

impl CoverageHistory {
    /// Records coverage at `unix_s`: the minute's point takes the latest
    /// value; points older than a day go.
    pub fn record(&mut self, unix_s: u64, coverage: f64) {
        if !coverage.is_finite() {
            return;
        }
        let minute = unix_s - unix_s % STEP_S;
        match self.points.back_mut() {
            Some(last) if last.0 == minute => last.1 = coverage,
            // A clock set back: the older minute replaces what came "after".
            Some(last) if last.0 > minute => {
                while self.points.back().is_some_and(|p| p.0 >= minute) {
                    self.points.pop_back();
                }
                self.points.push_back((minute, coverage));
            }
            _ => self.points.push_back((minute, coverage)),
        }
        while self.points.front().is_some_and(|p| p.0 + SPAN_S <= minute) {
            self.points.pop_front();
        }
    }

    pub fn points(&self) -> impl Iterator<Item = (u64, f64)> + '_ {
        self.points.iter().copied()
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Frames per second over the last [`FpsMeter::WINDOW`] frames.
#[derive(Debug, Clone, Default)]
pub struct FpsMeter {
    /// Arrival times since some origin, oldest first.
    times: VecDeque<Duration>,
}

impl FpsMeter {
    pub const WINDOW: usize = 16;

    pub fn frame(&mut self, at: Duration) {
        if self.times.len() == Self::WINDOW {
            self.times.pop_front();
        }
        self.times.push_back(at);
    }

    /// `None` until two frames came.
    pub fn fps(&self) -> Option<f64> {
        let (first, last) = (self.times.front()?, self.times.back()?);
        let span = last.saturating_sub(*first).as_secs_f64();
        (span > 0.0).then(|| (self.times.len() - 1) as f64 / span)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn one_point_a_minute_holding_the_latest_value() {
        let mut h = CoverageHistory::default();
        h.record(120, 0.1);
        h.record(150, 0.2);
        h.record(185, 0.3);
        assert_eq!(h.points().collect::<Vec<_>>(), vec![(120, 0.2), (180, 0.3)]);
    }

    #[test]
    fn a_clock_set_back_drops_the_points_after_it() {
        let mut h = CoverageHistory::default();
        for m in 0..5 {
            h.record(m * 60, 0.1);
        }
        h.record(130, 0.5);
        assert_eq!(h.points().last(), Some((120, 0.5)));
        assert_eq!(h.len(), 3);
    }

    #[test]
    fn fps_is_frames_over_time_between_the_first_and_last() {
        let mut m = FpsMeter::default();
        assert_eq!(m.fps(), None);
        for i in 0..40 {
            m.frame(Duration::from_millis(250 * i));
        }
        // 16 frames over 15 intervals of 0.25 s.
        assert!((m.fps().unwrap() - 4.0).abs() < 1e-9);
    }

    proptest! {
        #[test]
        fn the_history_stays_within_a_day_and_in_order(steps in proptest::collection::vec(0u64..400, 1..3000)) {
            let mut h = CoverageHistory::default();
            let mut t = 1_000_000u64;
            for s in steps {
                t += s;
                h.record(t, 0.5);
            }
            prop_assert!(h.len() as u64 <= SPAN_S / STEP_S);
            let pts: Vec<_> = h.points().collect();
            prop_assert!(pts.windows(2).all(|w| w[0].0 < w[1].0));
            prop_assert!(pts.iter().all(|p| p.0 + SPAN_S > t - t % STEP_S));
        }
    }
}
