//! What happened during a run: one [`Summary`] of counts, which the stages
//! bump through a shared [`Counters`] and `serve` returns at the end, and
//! the distributions the metrics show ([`Histogram`]s of restore time and
//! pan angle error).

use std::sync::Mutex;

/// The counts of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Summary {
    pub captured: u64,
    pub pairs: u64,
    pub written_restored: u64,
    pub written_unrestored: u64,
    pub dropped: u64,
    pub write_failures: u64,
    pub restore_failures: u64,
    pub camera_lost: u64,
    pub camera_found: u64,
    pub ptz_lost: u64,
    pub ptz_found: u64,
    pub calibration_warnings: u64,
}

/// A [`Summary`] the stages share. A lock, not atomics: a handful of
/// updates per frame do not contend, and one type is kept, not two.
#[derive(Debug, Default)]
pub struct Counters {
    summary: Mutex<Summary>,
    distributions: Mutex<Distributions>,
}

/// What the restore stage measures per restored pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Distributions {
    /// Restoration time per pair, seconds.
    pub restore_seconds: Histogram,
    /// |estimated − commanded| pan per pair, degrees.
    pub angle_error_deg: Histogram,
    /// The last pair's estimated − commanded pan, degrees (signed).
    pub last_angle_error_deg: Option<f64>,
}

impl Default for Distributions {
    fn default() -> Self {
        Distributions {
            restore_seconds: Histogram::new(&RESTORE_SECONDS_BOUNDS),
            angle_error_deg: Histogram::new(&ANGLE_ERROR_DEG_BOUNDS),
            last_angle_error_deg: None,
        }
    }
}

/// Restore-time buckets, seconds: a 320x240 pair takes tens of
/// milliseconds, a 1280x720 one on a slow board seconds.
pub const RESTORE_SECONDS_BOUNDS: [f64; 10] =
    [0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];
/// Angle-error buckets, degrees: the search's step is a few hundredths,
/// its range a degree or two.
pub const ANGLE_ERROR_DEG_BOUNDS: [f64; 8] = [0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0];

/// A cumulative histogram as Prometheus keeps one: a count per upper
/// bound (`le`), plus the count and sum of every observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    /// Upper bounds, ascending; `+Inf` is implied.
    pub bounds: Vec<f64>,
    /// Observations at or below each bound (cumulative).
    pub cumulative: Vec<u64>,
    pub count: u64,
    pub sum: f64,
}

impl Histogram {
    pub fn new(bounds: &[f64]) -> Self {
        Histogram {
            bounds: bounds.to_vec(),
            cumulative: vec![0; bounds.len()],
            count: 0,
            sum: 0.0,
        }
    }

    /// Counts `value`; a NaN is not counted (it would poison the sum).
    pub fn observe(&mut self, value: f64) {
        if value.is_nan() {
            return;
        }
        for (bound, n) in self.bounds.iter().zip(&mut self.cumulative) {
            if value <= *bound {
                *n += 1;
            }
        }
        self.count += 1;
        self.sum += value;
    }
}

impl Counters {
    /// Records a restored pair's time and its pan angle error.
    pub fn observe_pair(&self, restore_seconds: f64, commanded_deg: f64, estimated_deg: f64) {
        let mut d = self.distributions.lock().unwrap_or_else(|p| p.into_inner());
        d.restore_seconds.observe(restore_seconds);
        let error = estimated_deg - commanded_deg;
        d.angle_error_deg.observe(error.abs());
        d.last_angle_error_deg = error.is_finite().then_some(error);
    }

    pub fn distributions(&self) -> Distributions {
        self.distributions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Adds `n` to the count `which` picks; returns the new value.
    pub fn add(&self, n: u64, which: impl FnOnce(&mut Summary) -> &mut u64) -> u64 {
        let mut summary = self.summary.lock().unwrap_or_else(|p| p.into_inner());
        let count = which(&mut summary);
        *count += n;
        *count
    }

    /// Adds one; returns the new value.
    pub fn bump(&self, which: impl FnOnce(&mut Summary) -> &mut u64) -> u64 {
        self.add(1, which)
    }

    pub fn summary(&self) -> Summary {
        *self.summary.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Summary {
    /// Whether the camera is up: every loss was followed by a recovery
    /// (the camera is open when the stages start).
    pub fn camera_up(&self) -> bool {
        self.camera_found >= self.camera_lost
    }

    /// Whether the pan unit answers, as [`camera_up`](Self::camera_up).
    pub fn ptz_up(&self) -> bool {
        self.ptz_found >= self.ptz_lost
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bumps_the_picked_count_only() {
        let c = Counters::default();
        assert_eq!(c.bump(|s| &mut s.captured), 1);
        assert_eq!(c.add(3, |s| &mut s.dropped), 3);
        assert_eq!(c.bump(|s| &mut s.captured), 2);
        let want = Summary {
            captured: 2,
            dropped: 3,
            ..Summary::default()
        };
        assert_eq!(c.summary(), want);
    }

    #[test]
    fn a_histogram_counts_each_value_in_every_bucket_at_or_above_it() {
        let mut h = Histogram::new(&[1.0, 2.0, 5.0]);
        for v in [0.5, 1.0, 1.5, 3.0, 7.0, f64::NAN] {
            h.observe(v);
        }
        assert_eq!(h.cumulative, vec![2, 3, 4]);
        assert_eq!(h.count, 5);
        assert!((h.sum - 13.0).abs() < 1e-12);
    }

    #[test]
    fn a_pair_records_its_time_and_signed_and_absolute_angle_error() {
        let c = Counters::default();
        c.observe_pair(0.03, 5.0, 4.96);
        let d = c.distributions();
        assert_eq!(d.restore_seconds.count, 1);
        assert!((d.last_angle_error_deg.unwrap() + 0.04).abs() < 1e-9);
        // |−0.04| is above 0.02 and at or below 0.05.
        let le = |b: f64| {
            d.angle_error_deg.cumulative
                [ANGLE_ERROR_DEG_BOUNDS.iter().position(|&x| x == b).unwrap()]
        };
        assert_eq!((le(0.02), le(0.05)), (0, 1));
    }

    #[test]
    fn up_means_every_loss_was_followed_by_a_recovery() {
        let mut s = Summary::default();
        assert!(s.camera_up() && s.ptz_up());
        s.camera_lost = 2;
        s.camera_found = 1;
        s.ptz_lost = 1;
        s.ptz_found = 1;
        assert!(!s.camera_up() && s.ptz_up());
    }

    proptest::proptest! {
        #[test]
        fn histogram_buckets_are_monotone_and_bounded_by_the_count(values in proptest::collection::vec(-1.0f64..20.0, 0..50)) {
            let mut h = Histogram::new(&RESTORE_SECONDS_BOUNDS);
            for v in &values { h.observe(*v); }
            proptest::prop_assert!(h.cumulative.windows(2).all(|w| w[0] <= w[1]));
            proptest::prop_assert!(h.cumulative.iter().all(|&n| n <= h.count));
            let below_last = values.iter().filter(|&&v| v <= 10.0).count() as u64;
            proptest::prop_assert_eq!(*h.cumulative.last().unwrap(), below_last);
        }
    }
}
